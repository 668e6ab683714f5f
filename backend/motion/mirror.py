"""Left-right mirroring of joints and of HumanML3D features.

HumanML3D's mirrored clips (the M<id> files) are made by mirroring the raw joints (negate X, swap
every left joint with its right counterpart) and then running the whole processing again:
`mirrored_features_from_joints` does exactly that.

`mirror_features` mirrors in feature space directly (length preserving, batched, an exact
involution): it negates the X components and the Y rotation, conjugates the 6D rotations by the
reflection, and swaps left and right joints and feet. It equals
`features_from_joints(mirror_joints(j))` exactly when the clip's and the target skeleton's bone
lengths are left-right symmetric. HumanML3D's target skeleton is not quite (left and right bones
differ by up to 7 mm and the legs by 1.2 %, which sets the root-trajectory scale), so on the t2m
skeleton the M-file recipe and the feature mirror differ by that asymmetry: use the former when the
joints are at hand (making a data set), the latter for augmenting features.
"""

from __future__ import annotations

import numpy as np

from backend.motion.features import FeatureLayout, features_from_joints, validate_features
from backend.motion.skeleton import Skeleton, get_skeleton

_REFLECT_X = np.array([-1.0, 1.0, 1.0])


def mirror_joints(joints: np.ndarray, skeleton: str | Skeleton = "t2m") -> np.ndarray:
    """(..., J, 3) joints mirrored through the YZ plane, left and right joints swapped."""
    skel = get_skeleton(skeleton)
    joints = np.asarray(joints, dtype=np.float64)
    if joints.ndim < 2 or joints.shape[-2:] != (skel.num_joints, 3):
        raise ValueError(
            f"joints must have shape (..., {skel.num_joints}, 3) for skeleton {skel.name!r}, got {joints.shape}"
        )
    return joints[..., skel.mirror_permutation(), :] * _REFLECT_X


def mirrored_features_from_joints(joints: np.ndarray, skeleton: str | Skeleton = "t2m") -> np.ndarray:
    """(T-1, D) HumanML3D's M-file features of joints (T, J, 3): mirror, then process."""
    return features_from_joints(mirror_joints(joints, skeleton), skeleton)


def _foot_contact_permutation(skel: Skeleton) -> np.ndarray:
    """Permutation of the 4 contact dims (left ankle, left toe, right ankle, right toe) under mirroring."""
    perm = skel.mirror_permutation()
    order = list(skel.left_foot) + list(skel.right_foot)
    mirrored = [int(perm[j]) for j in order]
    if sorted(mirrored) != sorted(order):
        raise ValueError(f"skeleton {skel.name!r}: mirror pairs do not swap the feet")
    return np.array([order.index(j) for j in mirrored])


def mirror_features(features: np.ndarray, skeleton: str | Skeleton = "t2m") -> np.ndarray:
    """(..., T, D) features of the mirrored motion, computed in feature space (see module docstring)."""
    skel = get_skeleton(skeleton)
    features = validate_features(features, skel)
    layout = FeatureLayout(skel.num_joints)
    perm = skel.mirror_permutation()
    lead = features.shape[:-1]
    out = np.empty_like(features)

    # a reflection turns a Y rotation by a into one by -a; the root's X velocity flips
    out[..., 0] = -features[..., 0]
    out[..., 1] = -features[..., 1]
    out[..., 2] = features[..., 2]
    out[..., 3] = features[..., 3]

    # joints 1..J-1 are stored; the permutation maps stored joint j to stored joint perm[j]
    non_root = perm[1:] - 1
    positions = features[..., layout.positions].reshape(lead + (skel.num_joints - 1, 3))
    out[..., layout.positions] = (positions[..., non_root, :] * _REFLECT_X).reshape(lead + (-1,))

    # R -> S R S with S = diag(-1, 1, 1): column 0 becomes -S c0, column 1 becomes S c1
    rotations = features[..., layout.rotations].reshape(lead + (skel.num_joints - 1, 6))
    rotations = rotations[..., non_root, :] * np.array([1.0, -1.0, -1.0, -1.0, 1.0, 1.0])
    out[..., layout.rotations] = rotations.reshape(lead + (-1,))

    velocities = features[..., layout.velocities].reshape(lead + (skel.num_joints, 3))
    out[..., layout.velocities] = (velocities[..., perm, :] * _REFLECT_X).reshape(lead + (-1,))

    contacts = features[..., layout.foot_contacts]
    out[..., layout.foot_contacts] = contacts[..., _foot_contact_permutation(skel)]
    return out
