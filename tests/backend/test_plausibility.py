"""Plausibility measures of motion (backend.motion.plausibility) on clips with known answers."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from backend.motion import quaternion as quat
from backend.motion.features import forward_kinematics
from backend.motion.plausibility import (
    _centred_mean,
    bone_cv,
    floating_cm,
    foot_skating_ratio,
    ground_penetration_cm,
    jitter,
    planted_foot_sliding,
    planted_speeds,
    plausibility,
    summarise,
)
from backend.motion.skeleton import T2M

FPS = 20.0
CMU = Path(__file__).resolve().parents[2] / ".." / "shared" / "data" / "cmu_kit14"
L_ANKLE, R_ANKLE, L_TOE, R_TOE = 7, 8, 10, 11


def _x_rotation(angle: np.ndarray) -> np.ndarray:
    angle = np.asarray(angle, dtype=np.float64)
    return quat.axis_angle_to_quaternion(np.stack([angle, np.zeros_like(angle), np.zeros_like(angle)], axis=-1))


def walk(half_cycles: int = 8, frames_per_half: int = 10, swing: float = 0.3, knee: float = 1.2) -> np.ndarray:
    """(T, 22, 3) a rigid forward-kinematics walk along +Z with the stance foot planted exactly.

    Each half cycle one leg is in stance (its thigh pitching from -swing to +swing, knee straight)
    while the other swings through (thigh from +swing to -swing, knee bent by up to `knee` radians,
    half of it taken up at the hip so the swing foot clears the floor). Every foot's global
    orientation stays horizontal (the foot bone's local rotation cancels the thigh's and shin's),
    and the body is translated so the stance ankle stays where it touched down, at y = 0: the
    stance ankle and toe do not move, the lowest joint is on the floor in every frame, and every
    bone keeps its length (the right leg's bones take the left leg's lengths).
    """
    n = half_cycles * frames_per_half + 1
    local = quat.identity((n, T2M.num_joints))
    stance_left = np.zeros(n, dtype=bool)
    for t in range(n):
        half, k = divmod(t, frames_per_half)
        if t == n - 1:  # the last frame closes the last half cycle
            half, k = half_cycles - 1, frames_per_half
        s = k / frames_per_half
        stance_left[t] = half % 2 == 0
        stance_angle = -swing + 2 * swing * s
        bend = knee * math.sin(math.pi * s)
        swing_thigh = swing - 2 * swing * s - bend / 2
        legs = {True: (1, 4, 7, 10), False: (2, 5, 8, 11)}  # hip, knee, ankle, toe
        for is_stance, (_, knee_j, ankle_j, toe_j) in ((True, legs[stance_left[t]]), (False, legs[not stance_left[t]])):
            thigh, shin = (stance_angle, 0.0) if is_stance else (swing_thigh, bend)
            local[t, knee_j] = _x_rotation(thigh)  # rotates the hip -> knee bone
            local[t, ankle_j] = _x_rotation(shin)  # the knee -> ankle bone, relative to the thigh
            local[t, toe_j] = _x_rotation(-(thigh + shin))  # keeps the foot horizontal
    lengths = np.array(T2M.bone_lengths)
    lengths[[2, 5, 8, 11]] = lengths[[1, 4, 7, 10]]  # legs of equal length: both feet reach the floor
    body = forward_kinematics(local, np.zeros((n, 3)), bone_lengths=lengths)
    joints = np.empty_like(body)
    anchor = previous_anchor = previous_ankle = None
    for t in range(n):
        ankle = L_ANKLE if stance_left[t] else R_ANKLE
        if anchor is None:
            anchor = body[t, ankle] * np.array([1.0, 0.0, 1.0])  # the first stance ankle on the floor
        elif stance_left[t] != stance_left[t - 1]:  # touch-down: the new stance ankle stays where it is
            anchor = body[t, ankle] + (previous_anchor - body[t, previous_ankle])
        joints[t] = body[t] + (anchor - body[t, ankle])
        previous_anchor, previous_ankle = anchor, ankle
    return joints


def standing(frames: int = 40) -> np.ndarray:
    """(T, 22, 3) the rest pose, feet flat on the floor (y = 0), held still."""
    rest = T2M.rest_joints()
    rest[:, 1] -= rest[:, 1].min()
    return np.repeat(rest[None], frames, axis=0)


def test_the_walk_is_a_walk():
    joints = walk()
    assert np.allclose(joints[:, :, 1].min(axis=1), 0.0, atol=1e-9)  # the lowest joint on the floor
    assert joints[-1, 0, 2] - joints[0, 0, 2] > 1.5  # it travels forward
    lengths = np.linalg.norm(joints[:, 1:] - joints[:, list(T2M.parents[1:])], axis=-1)
    assert np.allclose(lengths, lengths[0], atol=1e-9)
    # each foot spends time in the air (well above 2.5 cm) and on the floor
    for toe in (L_TOE, R_TOE):
        assert joints[:, toe, 1].max() > 0.1 and (joints[:, toe, 1] < 1e-9).mean() > 0.4


def test_a_walk_with_its_feet_planted_has_no_sliding_and_rigid_bones():
    joints = walk()
    assert planted_foot_sliding(joints) < 1e-6
    assert all(v < 1e-6 for v in planted_foot_sliding(joints, per_joint=True).values())
    assert bone_cv(joints) < 1e-9
    assert ground_penetration_cm(joints) == 0.0


def test_a_constant_drift_reads_as_its_speed():
    joints = walk()
    drift = np.array([0.2, 0.0, 0.0]) * np.arange(len(joints))[:, None] / FPS  # 0.2 m/s sideways
    assert planted_foot_sliding(joints + drift[:, None, :]) == pytest.approx(0.2, abs=1e-6)
    drift = np.array([0.12, 0.0, -0.16]) * np.arange(len(joints))[:, None] / FPS  # 0.2 m/s backwards-sideways
    assert planted_foot_sliding(joints + drift[:, None, :]) == pytest.approx(0.2, abs=1e-6)
    assert bone_cv(joints + drift[:, None, :]) < 1e-9


def test_sliding_counts_pairs_with_both_frames_planted_and_pools_the_joints():
    joints = standing(5)
    joints[:, L_TOE, 0] += np.array([0.0, 0.01, 0.02, 0.03, 0.04])  # 0.2 m/s while on the floor
    joints[3, R_TOE, 1] += 0.10  # up in frame 3 only: pairs (2, 3) and (3, 4) are not planted
    joints[3:, R_TOE, 0] += 0.5
    speeds = planted_speeds(joints, FPS)
    assert np.allclose(speeds[L_TOE], 0.2)
    assert len(speeds[R_TOE]) == 2 and np.allclose(speeds[R_TOE], 0.0)  # pairs (0, 1), (1, 2)
    assert planted_foot_sliding(joints, FPS) == 0.0  # 4 of the 14 pooled speeds are 0.2
    assert planted_foot_sliding(joints, FPS, per_joint=True)[L_TOE] == pytest.approx(0.2)
    assert planted_foot_sliding(joints, fps=40.0, per_joint=True)[L_TOE] == pytest.approx(0.4)


def test_planted_is_relative_to_each_joints_own_lowest_height():
    joints = walk()
    raised = joints + np.array([0.0, 0.3, 0.0])  # the floor is wherever the feet are
    drift = np.array([0.2, 0.0, 0.0]) * np.arange(len(joints))[:, None] / FPS
    assert planted_foot_sliding(raised + drift[:, None, :]) == pytest.approx(0.2, abs=1e-6)


def test_penetration_is_the_depth_below_the_floor():
    joints = walk()
    assert ground_penetration_cm(joints - np.array([0.0, 0.03, 0.0])) == pytest.approx(3.0, abs=1e-6)
    partly = joints.copy()
    partly[:10, :, 1] -= 0.05
    partly[10:20, :, 1] -= 0.01
    assert ground_penetration_cm(partly) == pytest.approx(3.0, abs=1e-6)  # mean over the 20 frames below
    assert ground_penetration_cm(joints + np.array([0.0, 0.1, 0.0])) == 0.0


def test_floating_is_the_height_above_five_cm_while_a_contact_is_claimed():
    joints = walk()
    contacts = np.ones((len(joints) - 1, 4))
    assert floating_cm(joints, contacts) == 0.0
    assert floating_cm(joints + np.array([0.0, 0.04, 0.0]), contacts) == 0.0  # within the tolerance
    assert floating_cm(joints + np.array([0.0, 0.12, 0.0]), contacts) == pytest.approx(7.0, abs=1e-6)
    assert floating_cm(joints + np.array([0.0, 0.12, 0.0]), np.zeros_like(contacts)) == 0.0
    raised = joints.copy()
    raised[:20, :, 1] += 0.15  # floats 10 cm over the tolerance in frames 0-19
    one = np.zeros_like(contacts)
    one[:40, 2] = 0.9  # one channel claims contact in frames 0-39
    assert floating_cm(raised, one) == pytest.approx(5.0, abs=1e-6)
    assert floating_cm(raised, np.concatenate([one, one[-1:]])) == pytest.approx(5.0, abs=1e-6)  # (T, 4)
    with pytest.raises(ValueError):
        floating_cm(joints, contacts[:-3])


def test_jitter_is_zero_for_constant_velocity_and_the_jerk_of_a_cubic():
    rest = standing(30)
    t = np.arange(30)[:, None, None] / FPS
    velocity = np.array([0.7, -0.2, 1.1])
    assert jitter(rest + velocity * t) == pytest.approx(0.0, abs=1e-6)
    direction = np.array([0.6, 0.0, 0.8])
    c = 0.25  # x(t) = c t^3 along `direction`: jerk 6c = 1.5 m/s^3 at every joint
    assert jitter(rest + direction * c * t**3) == pytest.approx(6 * c, rel=1e-6)
    assert jitter(rest + direction * c * t**3 + velocity * t, fps=FPS) == pytest.approx(6 * c, rel=1e-6)
    assert jitter(rest[:3]) == 0.0


def test_bone_cv_of_one_bone_stretched_by_a_sinusoid():
    joints = walk()  # 81 frames
    frames = len(joints) - 1
    amplitude = 0.1
    t = np.arange(frames)
    scale = 1.0 + amplitude * np.sin(2 * np.pi * 4 * t / frames)  # four whole periods
    stretched = joints[:frames].copy()
    head, neck = 15, 12  # a leaf bone
    stretched[:, head] = stretched[:, neck] + (stretched[:, head] - stretched[:, neck]) * scale[:, None]
    # that bone's mean length is unchanged and its std is amplitude / sqrt(2) of it; 20 bones are rigid
    assert bone_cv(stretched) == pytest.approx(amplitude / math.sqrt(2) / 21, rel=1e-9)


def test_skating_on_a_foot_sliding_at_one_metre_per_second_and_on_a_still_foot():
    still = standing(40)
    assert foot_skating_ratio(still) == 0.0
    # GMD's ratio is not zero for a walk whose planted feet do not move: the swing toe passes
    # under 5 cm faster than 0.5 m/s just after lift-off and before touch-down
    assert 0.1 < foot_skating_ratio(walk()) < 0.5
    t = np.arange(40)[:, None] / FPS
    sliding = still + (np.array([0.0, 0.0, 1.0]) * t)[:, None, :]  # the whole body slides at 1 m/s
    assert foot_skating_ratio(sliding) == 1.0
    one_foot = still.copy()
    one_foot[:, R_TOE] += np.array([0.6, 0.0, 0.8]) * t  # only the right toe, 1 m/s
    assert foot_skating_ratio(one_foot) == 1.0
    lifted = sliding + np.array([0.0, 0.06, 0.0])  # feet 6 cm up: not in contact
    assert foot_skating_ratio(lifted) == 0.0
    slow = still + (np.array([0.4, 0.0, 0.0]) * t)[:, None, :]  # below 0.5 m/s
    assert foot_skating_ratio(slow) == 0.0


def test_skating_window_counts_missing_neighbours_as_zero_and_needs_two_low_frames():
    still = standing(41)  # 40 frame pairs
    t = np.arange(41)[:, None] / FPS
    sliding = still + (np.array([0.7, 0.0, 0.0]) * t)[:, None, :]
    # at the ends the 5-pair mean sees 3 of 5 pairs: 0.42 m/s, not over 0.5; one pair in is 0.56
    assert foot_skating_ratio(sliding) == pytest.approx(38 / 40)
    hop = sliding.copy()
    hop[20:, :, 1] += 0.06  # off the floor from frame 20: pair (19, 20) has one low frame only
    assert foot_skating_ratio(hop) == pytest.approx(18 / 40)  # pairs 1..18


def test_the_centred_mean_is_scipys_uniform_filter():
    ndimage = pytest.importorskip("scipy.ndimage")
    values = np.random.default_rng(0).uniform(size=(2, 37))
    expected = ndimage.uniform_filter1d(values, 5, axis=-1, mode="constant", origin=0)
    assert np.allclose(_centred_mean(values, 5), expected)


def test_plausibility_and_summarise():
    joints = walk()
    result = plausibility(joints)
    assert set(result) == {"foot_sliding", "foot_skating", "penetration_cm", "floating_cm", "jitter", "bone_cv"}
    assert result["floating_cm"] is None and result["bone_cv"] < 1e-9 and result["jitter"] > 0
    assert plausibility(joints, np.ones((len(joints) - 1, 4)))["floating_cm"] == 0.0
    rows = [{"foot_sliding": 0.1, "floating_cm": None}, {"foot_sliding": 0.3, "floating_cm": 2.0}]
    summary = summarise(rows)
    assert summary["foot_sliding"] == pytest.approx([0.2, 1.96 * 0.1 / math.sqrt(2)])
    assert summary["floating_cm"] == [2.0, 0.0]
    assert summary["jitter"] == [None, None]
    assert set(summarise([result])) >= set(result)
    with pytest.raises(ValueError):
        plausibility(joints[:, :21])


@pytest.mark.skipif(not (CMU / "new_joints").is_dir(), reason="../shared/data/cmu_kit14 is absent")
def test_real_mocap_reads_plausible():
    names = sorted(p.stem for p in (CMU / "new_joints").glob("*.npy"))
    assert names
    for name in names:
        joints = np.load(CMU / "new_joints" / f"{name}.npy")
        contacts = np.load(CMU / "new_joint_vecs" / f"{name}.npy")[:, 259:263]
        result = plausibility(joints, contacts)
        assert 0.005 < result["foot_sliding"] < 0.25, name
        assert 0.0 <= result["foot_skating"] < 0.5, name
        assert result["penetration_cm"] < 1.0 and result["floating_cm"] < 5.0, name
        assert result["bone_cv"] < 0.01, name
