"""lamp_blender ships its own copy of the t2m skeleton (Blender has no `backend`): it must equal it."""

from pathlib import Path

import numpy as np
import pytest

from backend.motion.skeleton import T2M
from lamp_blender import skeleton_data

DATA = Path(__file__).resolve().parents[2] / ".." / "shared" / "data"


def test_copy_equals_backend_t2m():
    assert skeleton_data.JOINT_NAMES == T2M.joint_names
    assert skeleton_data.PARENTS == T2M.parents
    assert skeleton_data.OFFSET_DIRECTIONS == T2M.offset_directions
    assert skeleton_data.BONE_LENGTHS == T2M.bone_lengths
    assert skeleton_data.FPS == T2M.fps
    np.testing.assert_array_equal(skeleton_data.rest_offsets(), T2M.offsets)
    np.testing.assert_array_equal(skeleton_data.rest_joints(), T2M.rest_joints())


def test_the_rigs_t_pose_turns_only_single_child_bones():
    """REST_POSE_DIRECTIONS (the rig's T-pose) are unit and only set joints that are their parent's
    only child, so the measured fans keep their shapes; the rig's bone lengths stay t2m's."""
    offsets = skeleton_data.rig_rest_offsets()
    for joint, direction in skeleton_data.REST_POSE_DIRECTIONS.items():
        assert np.linalg.norm(direction) == pytest.approx(1.0, abs=1e-6)
        parent = skeleton_data.PARENTS[joint]
        assert skeleton_data.PARENTS.count(parent) == 1 and joint not in skeleton_data.MEASURED_FAN_OFFSETS
        np.testing.assert_allclose(offsets[joint], np.asarray(direction) * T2M.bone_lengths[joint], atol=1e-6)
    for joint, offset in skeleton_data.MEASURED_FAN_OFFSETS.items():
        np.testing.assert_array_equal(offsets[joint], offset)


def test_measured_fans_keep_bone_lengths():
    offsets = skeleton_data.rig_rest_offsets()
    lengths = np.linalg.norm(offsets, axis=-1)
    np.testing.assert_allclose(lengths, T2M.bone_lengths, atol=2e-6)


def test_measured_fans_match_real_humanml3d_clip():
    """The pelvis and spine3 fans of a real HumanML3D clip are rigid and equal the shipped ones."""
    path = DATA / "humanml3d_ref" / "new_joints" / "012314.npy"
    if not path.is_file():
        pytest.skip(f"reference data absent: {path}")
    joints = np.load(path).astype(np.float64)
    offsets = skeleton_data.rig_rest_offsets()
    for center, fan in ((0, (1, 2, 3)), (9, (12, 13, 14))):
        vectors = joints[:, list(fan)] - joints[:, [center]]
        # pairwise dot products are rotation invariant: compare the fan's shape, not its orientation
        measured = np.einsum("tik,tjk->tij", vectors, vectors)
        shipped = offsets[list(fan)] @ offsets[list(fan)].T
        assert np.abs(measured - shipped).max() < 1e-5
