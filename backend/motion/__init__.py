"""Motion math (numpy): skeletons, HumanML3D features both ways, rotations, mirroring,
normalisation, BVH writing."""

from __future__ import annotations

from backend.motion.bvh import write_bvh
from backend.motion.features import (
    FeatureLayout,
    canonicalize_joints,
    feature_layout,
    features_from_joints,
    foot_contacts,
    joints_from_features,
    process_joints,
    recover_root,
)
from backend.motion.mirror import mirror_features, mirror_joints, mirrored_features_from_joints
from backend.motion.normalize import Normalizer, mean_std
from backend.motion.skeleton import KIT, T2M, Skeleton, get_skeleton

__all__ = [
    "KIT",
    "T2M",
    "FeatureLayout",
    "Normalizer",
    "Skeleton",
    "canonicalize_joints",
    "feature_layout",
    "features_from_joints",
    "foot_contacts",
    "get_skeleton",
    "joints_from_features",
    "mean_std",
    "mirror_features",
    "mirror_joints",
    "mirrored_features_from_joints",
    "process_joints",
    "recover_root",
    "write_bvh",
]
