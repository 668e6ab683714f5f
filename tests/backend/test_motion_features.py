"""HumanML3D features both ways: against the real data HumanML3D's own code made, and invariants."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from backend.motion import quaternion as quat
from backend.motion.features import (
    bone_lengths,
    canonicalize_joints,
    extrapolate_last_frame,
    feature_layout,
    features_from_joints,
    foot_contacts,
    joints_from_features,
    joints_from_features_batch,
    process_joints,
    recover_root,
    uniform_skeleton,
)
from backend.motion.skeleton import KIT, T2M
from backend.motion.synthetic import random_motion

DATA = Path(__file__).resolve().parents[2] / ".." / "shared" / "data"
CMU = DATA / "cmu_kit14"
REF = DATA / "humanml3d_ref"


def _cmu_names() -> list[str]:
    if not (CMU / "all.txt").is_file():
        return []
    return [line.strip() for line in (CMU / "all.txt").read_text().splitlines() if line.strip()]


needs_cmu = pytest.mark.skipif(
    not _cmu_names(), reason="../shared/data/cmu_kit14 is absent (a fresh clone has no ../shared)"
)


@needs_cmu
@pytest.mark.parametrize("name", _cmu_names() or ["absent"])
def test_features_reproduce_humanml3d_on_real_clip(name):
    joints = np.load(CMU / "joints" / f"{name}.npy")
    expected = np.load(CMU / "new_joint_vecs" / f"{name}.npy")
    features = features_from_joints(joints, "t2m")
    assert features.shape == expected.shape == (len(joints) - 1, 263)
    per_dim = np.abs(features - expected).max(axis=0)
    worst = int(np.argmax(per_dim))
    assert per_dim.max() < 1e-3, f"{name}: dim {worst} differs by {per_dim[worst]:.2e}"


@needs_cmu
@pytest.mark.parametrize("name", _cmu_names() or ["absent"])
def test_recovery_reproduces_humanml3d_on_real_clip(name):
    features = np.load(CMU / "new_joint_vecs" / f"{name}.npy")
    expected = np.load(CMU / "new_joints" / f"{name}.npy")
    joints = joints_from_features(features, "t2m")
    assert joints.shape == expected.shape
    assert np.abs(joints - expected).max() < 1e-4


@needs_cmu
@pytest.mark.parametrize("name", ["CMU_02_09", "CMU_07_03"])
def test_canonical_joints_of_real_clip_match_humanml3d_new_joints(name):
    joints = np.load(CMU / "joints" / f"{name}.npy")
    expected = np.load(CMU / "new_joints" / f"{name}.npy")
    canonical = canonicalize_joints(joints, "t2m")
    assert np.abs(canonical[:-1] - expected).max() < 1e-3


@pytest.mark.skipif(
    not (REF / "new_joint_vecs" / "012314.npy").is_file(), reason="../shared/data/humanml3d_ref is absent"
)
def test_recovery_reproduces_humanml3d_reference_clip():
    features = np.load(REF / "new_joint_vecs" / "012314.npy")
    expected = np.load(REF / "new_joints" / "012314.npy")
    assert np.abs(joints_from_features(features) - expected).max() < 1e-4


@pytest.mark.parametrize("seed", range(4))
def test_round_trip_t2m(seed):
    joints = random_motion("t2m", 70, seed=seed)
    features = features_from_joints(joints, "t2m")
    recovered = joints_from_features(features, "t2m")
    canonical = canonicalize_joints(joints, "t2m")
    assert recovered.shape == (69, 22, 3)
    assert np.abs(recovered - canonical[:-1]).max() < 1e-4


@pytest.mark.parametrize("seed", range(3))
def test_round_trip_kit_in_millimetres(seed):
    joints = random_motion("kit", 50, seed=seed)
    features = features_from_joints(joints, "kit")
    assert features.shape == (49, 251)
    recovered = joints_from_features(features, "kit")
    assert np.abs(recovered - canonicalize_joints(joints, "kit")[:-1]).max() < 1e-4 * KIT.unit_scale


def test_last_frame_comes_back_from_the_velocities():
    joints = random_motion("t2m", 40, seed=7)
    features = features_from_joints(joints)
    assert np.abs(extrapolate_last_frame(features) - canonicalize_joints(joints)).max() < 1e-9


def _yaw_between(a: np.ndarray, b: np.ndarray) -> float:
    """Angle about +Y taking horizontal direction a to b."""
    return float(np.arctan2(np.cross(a, b)[1], np.dot(a, b)))


def test_canonical_joints_are_a_rigid_floor_origin_facing_transform():
    # on the target skeleton retargeting changes nothing, so canonicalisation is rigid: a Y rotation
    # and a translation, floored, the first root XZ at 0, the first frame facing +Z
    joints = random_motion("t2m", 60, seed=11)
    canonical = canonicalize_joints(joints)
    assert np.isclose(canonical[..., 1].min(), 0.0, atol=1e-12)
    assert np.allclose(canonical[0, 0, [0, 2]], 0.0, atol=1e-12)
    pair = lambda x: np.linalg.norm(x[:, :, None] - x[:, None, :], axis=-1)  # noqa: E731
    assert np.abs(pair(canonical) - pair(joints)).max() < 1e-9
    assert np.abs(np.diff(canonical[..., 1] - joints[..., 1], axis=0)).max() < 1e-9
    r_hip, l_hip, r_sh, l_sh = T2M.face_joints
    first = canonical[0]
    across = first[r_hip] - first[l_hip] + first[r_sh] - first[l_sh]
    forward = np.cross([0.0, 1.0, 0.0], across)
    assert abs(_yaw_between(forward, np.array([0.0, 0.0, 1.0]))) < 1e-9


def test_features_ignore_where_the_clip_starts_and_faces():
    joints = random_motion("t2m", 50, seed=5)
    turned = quat.qrot(quat.y_rotation(np.array(1.1)), joints) + np.array([3.0, 0.4, -2.0])
    assert np.abs(features_from_joints(turned) - features_from_joints(joints)).max() < 1e-9


def test_retargeting_restores_target_bone_lengths_and_scales_the_root():
    joints = random_motion("t2m", 30, seed=2)
    scaled = joints * 1.25
    retargeted = uniform_skeleton(scaled)
    assert np.abs(bone_lengths(retargeted) - np.asarray(T2M.bone_lengths)).max() < 1e-9
    assert np.abs(retargeted[:, 0] - joints[:, 0]).max() < 1e-9
    assert np.abs(features_from_joints(scaled) - features_from_joints(joints)).max() < 1e-9


def test_feature_blocks_mean_what_they_say():
    joints = random_motion("t2m", 40, seed=3)
    layout = feature_layout("t2m")
    motion = process_joints(joints)
    features = motion.features
    canonical = motion.canonical
    # root height, root-relative heights, joint velocities' norms are rotation invariant
    assert np.allclose(features[:, 3], canonical[:-1, 0, 1])
    heights = features[:, layout.positions].reshape(-1, 21, 3)[..., 1]
    assert np.allclose(heights, canonical[:-1, 1:, 1])
    speeds = np.linalg.norm(features[:, layout.velocities].reshape(-1, 22, 3), axis=-1)
    assert np.allclose(speeds, np.linalg.norm(np.diff(canonical, axis=0), axis=-1))
    # the 6D blocks are the first two columns of rotation matrices: unit, orthogonal
    six = features[:, layout.rotations].reshape(-1, 21, 6)
    assert np.allclose(np.linalg.norm(six[..., :3], axis=-1), 1.0)
    assert np.allclose(np.linalg.norm(six[..., 3:], axis=-1), 1.0)
    assert np.allclose(np.sum(six[..., :3] * six[..., 3:], axis=-1), 0.0, atol=1e-9)
    # root velocity is a half-angle: twice its sum is the heading change from frame 0 to the last
    rotation, positions = recover_root(features)
    assert np.allclose(positions, joints_from_features(features)[:, 0])
    assert np.allclose(np.linalg.norm(rotation, axis=-1), 1.0)


def test_foot_contacts_follow_humanml3d_definition():
    joints = np.repeat(T2M.rest_joints()[None], 6, axis=0)
    step = np.sqrt(T2M.contact_threshold)
    # left foot (ankle 7, toe 10) moves 0.9 x the threshold distance a frame: still in contact;
    # right foot (8, 11) moves 1.1 x: not in contact; then everything stops
    for t in range(1, 6):
        moving = min(t, 3)
        joints[t, [7, 10], 2] += 0.9 * step * moving
        joints[t, [8, 11], 0] += 1.1 * step * moving
    contacts = foot_contacts(joints, "t2m")
    assert contacts.shape == (5, 4)
    assert np.array_equal(contacts[:3], np.array([[1, 1, 0, 0]] * 3))
    assert np.array_equal(contacts[3:], np.ones((2, 4)))


def test_still_and_moving_feet_in_features():
    joints = random_motion("t2m", 40, seed=4, speed=0.0, joint_amplitude=0.0, max_turn=0.0)
    contacts = features_from_joints(joints)[:, feature_layout().foot_contacts]
    assert np.all(contacts == 1.0)
    running = random_motion("t2m", 40, seed=4, speed=3.0, joint_amplitude=0.0, max_turn=0.0)
    assert np.all(features_from_joints(running)[:, -4:] == 0.0)


def test_batched_recovery_matches_per_clip():
    clips = [features_from_joints(random_motion("t2m", 30, seed=s)) for s in range(3)]
    batch = joints_from_features(np.stack(clips))
    assert batch.shape == (3, 29, 22, 3)
    for clip, joints in zip(clips, batch):
        assert np.allclose(joints, joints_from_features(clip))
    ragged = joints_from_features_batch([clips[0][:10], clips[1]])
    assert [r.shape[0] for r in ragged] == [10, 29]


@pytest.mark.parametrize(
    "joints, message",
    [
        (np.zeros((10, 21, 3)), "shape"),
        (np.zeros((10, 22)), "shape"),
        (np.zeros((1, 22, 3)), "at least 2 frames"),
    ],
)
def test_bad_joints_are_rejected_clearly(joints, message):
    with pytest.raises(ValueError, match=message):
        features_from_joints(joints)


def test_nan_joints_are_rejected_with_their_position():
    joints = random_motion("t2m", 10, seed=0)
    joints[4, 7, 1] = np.nan
    with pytest.raises(ValueError, match="frame 4, joint 7"):
        features_from_joints(joints)


def test_bad_features_are_rejected_clearly():
    with pytest.raises(ValueError, match="263"):
        joints_from_features(np.zeros((10, 251)))
    with pytest.raises(ValueError, match="251"):
        joints_from_features(np.zeros((10, 263)), "kit")
    bad = np.zeros((5, 263))
    bad[2, 100] = np.inf
    with pytest.raises(ValueError, match="NaN or inf"):
        joints_from_features(bad)
    with pytest.raises(ValueError, match="unknown skeleton"):
        features_from_joints(np.zeros((5, 22, 3)), "smpl")


def _turning_in_place(frames: int = 100, total_turn: float = 1.5 * np.pi) -> tuple[np.ndarray, float]:
    turn = total_turn / (frames - 1)
    heading = np.arange(frames) * turn
    joints = quat.qrot(quat.y_rotation(heading)[:, None], T2M.rest_joints()[None]) + np.array([0.0, 1.0, 0.0])
    return joints, turn


def test_turning_past_180_degrees_recovers_exactly():
    joints, _ = _turning_in_place()
    motion = process_joints(joints)
    recovered = joints_from_features(motion.features)
    assert np.abs(recovered - motion.canonical[:-1]).max() < 1e-9


def test_turning_past_180_degrees_with_humanml3d_quirk():
    # HumanML3D's root quaternions all have w >= 0: where the facing passes -Z the frame-to-frame
    # quaternion flips sign and its arcsin half-angle has the wrong sign for that frame. Recovery is
    # exact before the crossing and off by twice that frame's turn after it, as with HumanML3D's files.
    joints, turn = _turning_in_place()
    motion = process_joints(joints, humanml3d_turn_quirk=True)
    recovered = joints_from_features(motion.features)
    canonical = motion.canonical[:-1]
    error = np.abs(recovered - canonical).max(axis=(1, 2))
    crossing = int(np.argmax(error > 1e-6))
    assert 60 < crossing < 75 and error[:crossing].max() < 1e-9
    hips = lambda x: x[:, 1] - x[:, 2]  # noqa: E731
    a, b = hips(recovered[crossing:]), hips(canonical[crossing:])
    offset = np.arctan2(np.cross(b, a)[:, 1], np.sum(a * b, axis=-1))
    assert np.ptp(offset) < 1e-9 and abs(abs(offset[0]) - 2 * turn) < 1e-3  # smoothing bends the turn a little


@settings(max_examples=15, deadline=None)
@given(
    seed=st.integers(0, 10_000),
    frames=st.integers(2, 90),
    amplitude=st.floats(0.0, 0.6),
    speed=st.floats(0.0, 3.0),
    skeleton=st.sampled_from(["t2m", "kit"]),
)
def test_round_trip_property(seed, frames, amplitude, speed, skeleton):
    joints = random_motion(skeleton, frames, seed=seed, joint_amplitude=amplitude, speed=speed, max_turn=np.pi / 3)
    recovered = joints_from_features(features_from_joints(joints, skeleton), skeleton)
    tolerance = 1e-4 * (1000.0 if skeleton == "kit" else 1.0)
    assert np.abs(recovered - canonicalize_joints(joints, skeleton)[:-1]).max() < tolerance
