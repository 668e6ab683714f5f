"""The VQ evaluation metrics: MoMask's root-aligned MPJPE, global MPJPE, units of both skeletons."""

from __future__ import annotations

import numpy as np
import pytest

from backend.motion.features import joints_from_features
from backend.motion.skeleton import get_skeleton
from training.eval.vq_metrics import VQEvaluation, millimetres_per_unit, per_frame_mpjpe


def random_joints(frames: int = 12, joints: int = 22, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).normal(size=(frames, joints, 3))


def test_identical_joints_have_zero_error():
    joints = random_joints()
    assert np.all(per_frame_mpjpe(joints, joints) == 0)
    assert np.all(per_frame_mpjpe(joints, joints, root_aligned=False) == 0)


def test_root_alignment_removes_a_per_frame_translation_and_global_keeps_it():
    joints = random_joints()
    shift = np.random.default_rng(1).normal(size=(12, 1, 3))
    moved = joints + shift
    assert np.allclose(per_frame_mpjpe(joints, moved), 0, atol=1e-12)
    assert np.allclose(per_frame_mpjpe(joints, moved, root_aligned=False), np.linalg.norm(shift[:, 0], axis=-1))


def test_one_joint_off_by_d_gives_d_over_j_per_frame():
    joints = random_joints()
    moved = joints.copy()
    moved[:, 5] += np.array([0.0, 0.03, 0.04])  # 0.05 away
    assert np.allclose(per_frame_mpjpe(joints, moved), 0.05 / 22)


def test_shape_mismatch_is_an_error():
    with pytest.raises(ValueError, match="shape"):
        per_frame_mpjpe(random_joints(12), random_joints(10))


@pytest.mark.parametrize("name, offset_in_unit, expected_mm", [("t2m", 0.010, 10.0), ("kit", 10.0, 10.0)])
def test_millimetres_follow_the_skeleton_unit(name, offset_in_unit, expected_mm):
    skeleton = get_skeleton(name)
    frames = 8
    features = np.zeros((frames, skeleton.feature_dim))
    features[:, 3] = 0.9 * skeleton.unit_scale  # root height
    features[:, 4 : 4 + (skeleton.num_joints - 1) * 3] = np.tile(skeleton.rest_joints()[1:].reshape(-1), (frames, 1))
    perturbed = features.copy()
    perturbed[:, 4] += offset_in_unit  # joint 1, x, in the root frame: same distance globally
    error = per_frame_mpjpe(joints_from_features(features, skeleton), joints_from_features(perturbed, skeleton))
    assert np.allclose(error * millimetres_per_unit(skeleton), expected_mm / skeleton.num_joints)


def test_markdown_table_lists_every_figure():
    result = VQEvaluation(
        mpjpe_mm=21.5,
        global_mpjpe_mm=80.25,
        recon_l1=0.1234,
        codebook_usage=0.75,
        perplexity=300.4,
        codes_used=384,
        num_codes=512,
        clips=10,
        frames=800,
        split="test",
    )
    table = result.markdown()
    assert table.splitlines()[1] == "|---|---|"
    for text in ("21.50", "80.25", "0.1234", "75.0% (384 / 512)", "300.4", "10 / 800"):
        assert text in table
