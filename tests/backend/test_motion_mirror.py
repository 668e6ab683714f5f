"""Left-right mirroring of joints and features."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from backend.motion.features import feature_layout, features_from_joints
from backend.motion.mirror import mirror_features, mirror_joints, mirrored_features_from_joints
from backend.motion.skeleton import KIT, T2M, Skeleton
from backend.motion.synthetic import random_motion


def _symmetric(skel: Skeleton) -> Skeleton:
    """The skeleton with each left/right bone pair set to their mean length."""
    lengths = np.array(skel.bone_lengths)
    for left, right in skel.mirror_pairs:
        lengths[left] = lengths[right] = (lengths[left] + lengths[right]) / 2
    return dataclasses.replace(skel, name=skel.name, bone_lengths=tuple(lengths))


@pytest.mark.parametrize("skel", [T2M, KIT], ids=["t2m", "kit"])
def test_mirroring_joints_twice_is_identity(skel):
    joints = random_motion(skel, 20, seed=1)
    assert np.array_equal(mirror_joints(mirror_joints(joints, skel), skel), joints)


def test_mirror_joints_negates_x_and_swaps_sides():
    joints = random_motion("t2m", 5, seed=2)
    mirrored = mirror_joints(joints, "t2m")
    left_hip, right_hip = 1, 2
    assert np.allclose(mirrored[:, left_hip], joints[:, right_hip] * [-1, 1, 1])
    assert np.allclose(mirrored[:, 0], joints[:, 0] * [-1, 1, 1])
    # the mirrored rest pose is the rest pose: the skeleton's left joints sit at +X
    rest = T2M.rest_joints()
    symmetric_rest = _symmetric(T2M).rest_joints()
    assert np.allclose(mirror_joints(symmetric_rest, "t2m"), symmetric_rest)
    assert not np.allclose(mirror_joints(rest, "t2m"), rest)


@pytest.mark.parametrize("skel", [T2M, KIT], ids=["t2m", "kit"])
def test_mirroring_features_twice_is_identity(skel):
    features = features_from_joints(random_motion(skel, 30, seed=3), skel)
    twice = mirror_features(mirror_features(features, skel), skel)
    assert np.array_equal(twice, features)
    batch = np.stack([features, features[::-1]])
    assert np.array_equal(mirror_features(mirror_features(batch, skel), skel), batch)


@pytest.mark.parametrize("base", [T2M, KIT], ids=["t2m", "kit"])
@pytest.mark.parametrize("seed", range(3))
def test_mirrored_features_equal_features_of_mirrored_joints(base, seed):
    # exact when the bone lengths are left-right symmetric (KIT's are; t2m's target is not quite)
    skel = _symmetric(base)
    joints = random_motion(skel, 60, seed=seed)
    direct = mirror_features(features_from_joints(joints, skel), skel)
    via_joints = mirrored_features_from_joints(joints, skel)
    scale = skel.unit_scale
    layout = feature_layout(skel)
    assert np.abs(direct - via_joints)[:, : layout.foot_contacts.start].max() < 1e-9 * scale
    assert np.array_equal(direct[:, layout.foot_contacts], via_joints[:, layout.foot_contacts])


def test_feature_mirror_on_asymmetric_t2m_target_is_close_to_humanml3d_m_files():
    # HumanML3D's M-files mirror the raw joints and retarget again onto the (slightly asymmetric)
    # target skeleton; the feature mirror differs from that only by the bone-length asymmetry
    joints = random_motion("t2m", 60, seed=4)
    direct = mirror_features(features_from_joints(joints))
    via_joints = mirrored_features_from_joints(joints)
    layout = feature_layout("t2m")
    assert np.abs(direct - via_joints)[:, layout.positions].max() < 0.05
    assert np.abs(direct - via_joints)[:, layout.root_height].max() < 0.02


def test_mirror_swaps_foot_contacts():
    joints = np.repeat(T2M.rest_joints()[None], 4, axis=0)
    joints[:, [8, 11], 2] += np.arange(4)[:, None] * 0.2  # the right foot slides forward
    features = features_from_joints(joints)
    contacts = features[:, feature_layout().foot_contacts]
    assert np.all(contacts == [1, 1, 0, 0])
    assert np.all(mirror_features(features)[:, -4:] == [0, 0, 1, 1])


def test_mirror_rejects_wrong_shapes():
    with pytest.raises(ValueError, match="22, 3"):
        mirror_joints(np.zeros((4, 21, 3)), "t2m")
    with pytest.raises(ValueError, match="263"):
        mirror_features(np.zeros((4, 251)), "t2m")
