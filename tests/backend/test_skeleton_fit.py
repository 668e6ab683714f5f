"""Fitting generated joints onto the rigid t2m skeleton (backend.motion.skeleton_fit)."""

from __future__ import annotations

import numpy as np
import pytest

from backend.motion.features import bone_lengths
from backend.motion.skeleton import T2M
from backend.motion.skeleton_fit import LIMBS, bend_direction, fit_to_skeleton, two_bone_ik, unit
from backend.motion.synthetic import random_motion
from tests.backend.gait_helpers import slide, stretch, walk

TARGET = np.asarray(T2M.bone_lengths)
PARENTS = np.asarray(T2M.parents)


def _stretched(seed: int = 0, spread: float = 0.15) -> np.ndarray:
    """A walk whose bones vary frame to frame as a generated one's do (here 15% std, i.i.d.)."""
    w = walk()
    return stretch(slide(w.joints, w.stance), spread=spread, seed=seed, smooth=False)


def _length_error(joints: np.ndarray, lengths: np.ndarray = TARGET) -> float:
    return float(np.abs(bone_lengths(joints)[:, 1:] - lengths[1:]).max())


@pytest.mark.parametrize("clip", ["random0", "random1", "walk"])
def test_a_rigid_clip_with_the_skeletons_lengths_comes_back_unchanged(clip):
    joints = walk().joints if clip == "walk" else random_motion("t2m", 80, seed=int(clip[-1]))
    assert _length_error(joints) < 1e-9  # the premise: these clips are rigid already
    fit = fit_to_skeleton(joints)
    assert np.abs(fit.joints - joints).max() < 1e-6
    assert fit.displacement.max() < 1e-6
    assert not fit.unreachable.any()
    assert max(fit.hand_p95, fit.foot_p95) < 1e-6


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_every_bone_takes_the_skeletons_length(seed):
    joints = _stretched(seed)
    assert np.std(bone_lengths(joints)[:, 20]) / TARGET[20] > 0.1  # forearms really do vary
    fit = fit_to_skeleton(joints)
    assert _length_error(fit.joints) < 1e-6


def test_given_bone_lengths_are_the_target():
    lengths = TARGET * np.random.default_rng(3).uniform(0.8, 1.2, size=TARGET.shape)
    fit = fit_to_skeleton(_stretched(), bone_lengths=lengths)
    assert _length_error(fit.joints, lengths) < 1e-6
    # a rigid clip of those lengths comes back unchanged too
    again = fit_to_skeleton(fit.joints, bone_lengths=lengths)
    assert np.abs(again.joints - fit.joints).max() < 1e-6


def test_bones_outside_the_limbs_keep_the_generated_direction():
    joints = _stretched()
    fit = fit_to_skeleton(joints)
    solved = {joint for middle_end in LIMBS.values() for joint in middle_end}
    for child in range(1, T2M.num_joints):
        if child in solved:
            continue
        parent = PARENTS[child]
        given = unit(joints[:, child] - joints[:, parent], np.zeros(3))
        fitted = unit(fit.joints[:, child] - fit.joints[:, parent], np.zeros(3))
        assert np.abs(given - fitted).max() < 1e-9, child
    # toes included: each continues from its (kept or moved) ankle with its own direction
    assert 10 not in solved and 11 not in solved


def test_reachable_effectors_stay_where_the_model_put_them():
    joints = _stretched(seed=4)
    fit = fit_to_skeleton(joints)
    reachable_count = 0
    for k, (root, (middle, end)) in enumerate(LIMBS.items()):
        distance = np.linalg.norm(joints[:, end] - fit.joints[:, root], axis=-1)
        longest, shortest = TARGET[middle] + TARGET[end], abs(TARGET[middle] - TARGET[end])
        reachable = (distance < longest - 1e-9) & (distance > shortest + 1e-9)
        reachable_count += reachable.sum()
        assert np.linalg.norm(fit.joints[reachable, end] - joints[reachable, end], axis=-1).max() < 1e-6
        assert not fit.unreachable[reachable, k].any()
        assert fit.unreachable[distance > longest + 1e-9, k].all()
    assert 0 < reachable_count < len(joints) * len(LIMBS)  # both cases occur in this clip


def test_an_unreachable_effector_lies_on_the_line_toward_it_at_full_reach():
    joints = random_motion("t2m", 30, seed=5)
    moved = joints.copy()
    # right wrist 40 cm beyond the arm's reach direction; left ankle 30 cm below where it was
    moved[:, 21] += 0.4 * unit(joints[:, 21] - joints[:, 17], np.zeros(3))
    moved[:, 7, 1] -= 0.3
    # left wrist almost onto its shoulder: closer than |upper - lower| allows
    moved[:, 20] = joints[:, 16] + 0.001 * unit(joints[:, 20] - joints[:, 16], np.zeros(3))
    fit = fit_to_skeleton(moved)
    for root, middle, end, reach in ((17, 19, 21, "far"), (1, 4, 7, "far"), (16, 18, 20, "near")):
        expected = TARGET[middle] + TARGET[end] if reach == "far" else abs(TARGET[middle] - TARGET[end])
        toward = unit(moved[:, end] - fit.joints[:, root], np.zeros(3))
        placed = fit.joints[:, end] - fit.joints[:, root]
        assert np.abs(np.linalg.norm(placed, axis=-1) - expected).max() < 1e-9
        assert np.abs(placed - expected * toward).max() < 1e-9
    assert fit.unreachable[:, [0, 2, 3]].all() and not fit.unreachable[:, 1].any()
    assert _length_error(fit.joints) < 1e-6


def test_elbows_and_knees_bend_toward_the_generated_ones():
    joints = _stretched(seed=6, spread=0.05)
    fit = fit_to_skeleton(joints)
    for root, (middle, end) in LIMBS.items():
        hint = np.zeros_like(joints[:, 0])
        fitted = bend_direction(fit.joints[:, root], fit.joints[:, middle], fit.joints[:, end], hint)
        given = bend_direction(fit.joints[:, root], joints[:, middle], fit.joints[:, end], hint)
        bent = np.linalg.norm(given, axis=-1) > 0.5  # the generated limb is not dead straight
        straight = np.linalg.norm(fitted, axis=-1) < 0.5  # the fitted one is (target at full reach)
        assert np.all(np.sum(fitted * given, axis=-1)[bent & ~straight] > 1 - 1e-9)


def test_kept_frames_come_back_bit_identical():
    joints = _stretched(seed=7)
    keep = np.zeros(len(joints), bool)
    keep[:20] = True
    keep[50:57] = True
    fit = fit_to_skeleton(joints, keep_frames=keep)
    assert np.array_equal(fit.joints[keep], joints[keep])
    assert np.all(fit.displacement[keep] == 0) and not fit.unreachable[keep].any()
    assert _length_error(fit.joints[~keep]) < 1e-6
    # kept frames of a float32 clip too (float64 out, the same values)
    fit32 = fit_to_skeleton(joints.astype(np.float32), keep_frames=keep)
    assert np.array_equal(fit32.joints[keep], joints.astype(np.float32)[keep].astype(np.float64))


def test_displacement_and_its_summary():
    joints = _stretched(seed=8)
    keep = np.zeros(len(joints), bool)
    keep[::3] = True
    fit = fit_to_skeleton(joints, keep_frames=keep)
    assert np.allclose(fit.displacement, np.linalg.norm(fit.joints - joints, axis=-1), atol=0, rtol=0)
    hands = fit.displacement[~keep][:, [20, 21]]
    feet = fit.displacement[~keep][:, [7, 8, 10, 11]]
    assert fit.hand_median == pytest.approx(np.median(hands))
    assert fit.hand_p95 == pytest.approx(np.percentile(hands, 95))
    assert fit.foot_median == pytest.approx(np.median(feet))
    assert fit.foot_p95 == pytest.approx(np.percentile(feet, 95))
    assert set(fit.summary()) >= {"hand_median", "hand_p95", "foot_median", "foot_p95"}
    everything_kept = fit_to_skeleton(joints, keep_frames=np.ones(len(joints), bool))
    assert everything_kept.hand_p95 == everything_kept.foot_p95 == 0.0


def test_degenerate_limbs_and_bones_give_finite_rigid_frames():
    joints = random_motion("t2m", 10, seed=9)
    bad = joints.copy()
    bad[0, 4] = bad[0, 1]  # a zero-length thigh
    bad[1, 18] = (bad[1, 16] + bad[1, 20]) / 2  # an elbow dead on the shoulder-wrist line
    bad[2, 20] = bad[2, 16]  # a wrist exactly on its shoulder
    bad[3, 12] = bad[3, 9]  # a zero-length neck
    bad[4] = bad[4, 0]  # every joint on the pelvis
    fit = fit_to_skeleton(bad)
    assert np.all(np.isfinite(fit.joints))
    assert _length_error(fit.joints) < 1e-6


def test_two_bone_ik_directly():
    rng = np.random.default_rng(10)
    root, target, pole = rng.normal(size=(3, 500, 3)) * 0.4
    upper, lower = 0.3, 0.25
    middle, end, reached = two_bone_ik(root, target, pole, upper, lower, np.tile([0.0, 0.0, 1.0], (500, 1)))
    assert np.abs(np.linalg.norm(middle - root, axis=-1) - upper).max() < 1e-12
    assert np.abs(np.linalg.norm(end - middle, axis=-1) - lower).max() < 1e-12
    assert np.array_equal(end[reached], target[reached]) and reached.any() and (~reached).any()
    # the middle joint is in the pole's plane, on its side of the root-target line (unless the limb is
    # straight: out of reach, or folded flat at |upper - lower|)
    hint = np.zeros_like(root)
    placed, wanted = bend_direction(root, middle, end, hint), bend_direction(root, pole, target, hint)
    bent = np.linalg.norm(placed, axis=-1) > 0.5
    assert bent.sum() == reached.sum() > 50
    assert np.all(np.sum(placed * wanted, axis=-1)[bent] > 1 - 1e-9)


def test_bad_arguments_are_refused():
    joints = random_motion("t2m", 10, seed=0)
    with pytest.raises(ValueError, match="shape"):
        fit_to_skeleton(joints[:, :21])
    with pytest.raises(ValueError, match="bone_lengths"):
        fit_to_skeleton(joints, bone_lengths=np.ones(21))
    with pytest.raises(ValueError, match="bone_lengths"):
        fit_to_skeleton(joints, bone_lengths=np.zeros(22))
    with pytest.raises(ValueError, match="keep_frames"):
        fit_to_skeleton(joints, keep_frames=np.ones(9, bool))
    with pytest.raises(ValueError, match="keep_frames"):
        fit_to_skeleton(joints, keep_frames=np.ones(10))
    nan = joints.copy()
    nan[3, 5, 1] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        fit_to_skeleton(nan)
