"""The two skeletons of the HumanML3D family of data sets.

t2m: HumanML3D's 22-joint SMPL-order skeleton (metres, Y-up, 20 fps, 263 feature dims).
kit: KIT-ML's 21-joint skeleton (12.5 fps, 251 feature dims; KIT stores millimetres).

A skeleton is plain data; every function that needs one takes it (or its name).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Skeleton:
    name: str
    joint_names: tuple[str, ...]
    parents: tuple[int, ...]  # -1 for the root
    offset_directions: tuple[tuple[float, float, float], ...]  # unit offset of each joint from its parent
    bone_lengths: tuple[float, ...]  # length of the bone ending at each joint (root: 0), in `unit`
    kinematic_chains: tuple[tuple[int, ...], ...]
    fps: float
    face_joints: tuple[int, int, int, int]  # r_hip, l_hip, r_shoulder, l_shoulder
    left_foot: tuple[int, int]  # ankle, toe
    right_foot: tuple[int, int]
    contact_threshold: float  # HumanML3D's squared-displacement threshold for a foot contact
    min_frames: int
    max_frames: int
    unit: str  # "m" or "mm"
    mirror_pairs: tuple[tuple[int, int], ...]  # (left joint, right joint)
    # The two bones (named by their child joint) whose summed length gives HumanML3D's
    # retargeting scale for the root trajectory (its `l_idx1, l_idx2`).
    scale_bones: tuple[int, int] | None = None

    @property
    def num_joints(self) -> int:
        return len(self.joint_names)

    @property
    def feature_dim(self) -> int:
        # root (4) + root-relative positions + 6D rotations + local velocities + foot contacts (4)
        j = self.num_joints
        return 4 + (j - 1) * 3 + (j - 1) * 6 + j * 3 + 4

    @property
    def offsets(self) -> np.ndarray:
        """(J, 3) rest offsets of every joint from its parent."""
        return np.asarray(self.offset_directions, dtype=np.float64) * np.asarray(self.bone_lengths)[:, None]

    @property
    def unit_scale(self) -> float:
        """Multiply metres by this to get the skeleton's unit."""
        return 1000.0 if self.unit == "mm" else 1.0

    def mirror_permutation(self) -> np.ndarray:
        """Joint permutation that swaps every left joint with its right counterpart."""
        perm = np.arange(self.num_joints)
        for left, right in self.mirror_pairs:
            perm[left], perm[right] = right, left
        return perm

    def rest_joints(self) -> np.ndarray:
        """(J, 3) global joint positions of the rest pose, root at the origin."""
        offsets = self.offsets
        joints = np.zeros((self.num_joints, 3))
        for j, p in enumerate(self.parents):
            if p >= 0:
                joints[j] = joints[p] + offsets[j]
        return joints


T2M = Skeleton(
    name="t2m",
    joint_names=(
        "Pelvis",
        "L_Hip",
        "R_Hip",
        "Spine1",
        "L_Knee",
        "R_Knee",
        "Spine2",
        "L_Ankle",
        "R_Ankle",
        "Spine3",
        "L_Foot",
        "R_Foot",
        "Neck",
        "L_Collar",
        "R_Collar",
        "Head",
        "L_Shoulder",
        "R_Shoulder",
        "L_Elbow",
        "R_Elbow",
        "L_Wrist",
        "R_Wrist",
    ),
    parents=(-1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19),
    offset_directions=(
        (0, 0, 0),
        (1, 0, 0),
        (-1, 0, 0),
        (0, 1, 0),
        (0, -1, 0),
        (0, -1, 0),
        (0, 1, 0),
        (0, -1, 0),
        (0, -1, 0),
        (0, 1, 0),
        (0, 0, 1),
        (0, 0, 1),
        (0, 1, 0),
        (1, 0, 0),
        (-1, 0, 0),
        (0, 0, 1),
        (0, -1, 0),
        (0, -1, 0),
        (0, -1, 0),
        (0, -1, 0),
        (0, -1, 0),
        (0, -1, 0),
    ),
    # HumanML3D's target skeleton (clip 000021), onto which every clip is retargeted: the
    # lengths measured from HumanML3D's own new_joints files (spread < 3e-7 m), one digit
    # finer than the rounded values, which cuts the feature error against HumanML3D ten-fold.
    bone_lengths=(
        0.0,
        0.103074,
        0.1098834,
        0.1315682,
        0.3936233,
        0.3901882,
        0.1431902,
        0.432433,
        0.4256434,
        0.0573647,
        0.1433818,
        0.1494191,
        0.2193601,
        0.1374868,
        0.1433828,
        0.1030392,
        0.131614,
        0.1229844,
        0.25684,
        0.2630919,
        0.2660117,
        0.2698764,
    ),
    kinematic_chains=(
        (0, 2, 5, 8, 11),
        (0, 1, 4, 7, 10),
        (0, 3, 6, 9, 12, 15),
        (9, 14, 17, 19, 21),
        (9, 13, 16, 18, 20),
    ),
    fps=20.0,
    face_joints=(2, 1, 17, 16),
    left_foot=(7, 10),
    right_foot=(8, 11),
    contact_threshold=0.002,
    min_frames=40,
    max_frames=196,
    unit="m",
    mirror_pairs=((1, 2), (4, 5), (7, 8), (10, 11), (13, 14), (16, 17), (18, 19), (20, 21)),
    scale_bones=(5, 8),
)

KIT = Skeleton(
    name="kit",
    joint_names=(
        "root",
        "BP",
        "BT",
        "BLN",
        "BUN",
        "RS",
        "RE",
        "RW",
        "LS",
        "LE",
        "LW",
        "RH",
        "RK",
        "RA",
        "RMrot",
        "RF",
        "LH",
        "LK",
        "LA",
        "LMrot",
        "LF",
    ),
    parents=(-1, 0, 1, 2, 3, 3, 5, 6, 3, 8, 9, 0, 11, 12, 13, 14, 0, 16, 17, 18, 19),
    offset_directions=(
        (0, 0, 0),
        (0, 1, 0),
        (0, 1, 0),
        (0, 1, 0),
        (0, 1, 0),
        (1, 0, 0),
        (0, -1, 0),
        (0, -1, 0),
        (-1, 0, 0),
        (0, -1, 0),
        (0, -1, 0),
        (1, 0, 0),
        (0, -1, 0),
        (0, -1, 0),
        (0, 0, 1),
        (0, 0, 1),
        (-1, 0, 0),
        (0, -1, 0),
        (0, -1, 0),
        (0, 0, 1),
        (0, 0, 1),
    ),
    # KIT's target skeleton is not reachable; these are plausible adult proportions in millimetres.
    bone_lengths=(
        0.0,
        110.0,
        200.0,
        200.0,
        160.0,
        190.0,
        290.0,
        250.0,
        190.0,
        290.0,
        250.0,
        95.0,
        420.0,
        410.0,
        60.0,
        110.0,
        95.0,
        420.0,
        410.0,
        60.0,
        110.0,
    ),
    kinematic_chains=((0, 11, 12, 13, 14, 15), (0, 16, 17, 18, 19, 20), (0, 1, 2, 3, 4), (3, 5, 6, 7), (3, 8, 9, 10)),
    fps=12.5,
    face_joints=(11, 16, 5, 8),
    left_foot=(19, 20),
    right_foot=(14, 15),
    contact_threshold=0.05,
    min_frames=24,
    max_frames=196,
    unit="mm",
    mirror_pairs=((8, 5), (9, 6), (10, 7), (16, 11), (17, 12), (18, 13), (19, 14), (20, 15)),
    scale_bones=(17, 18),
)

SKELETONS: dict[str, Skeleton] = {"t2m": T2M, "kit": KIT}


def get_skeleton(skeleton: str | Skeleton) -> Skeleton:
    """The skeleton named `skeleton` ("t2m" or "kit"); a Skeleton passes through."""
    if isinstance(skeleton, Skeleton):
        return skeleton
    try:
        return SKELETONS[skeleton]
    except KeyError:
        raise ValueError(f"unknown skeleton {skeleton!r}: expected one of {sorted(SKELETONS)}") from None
