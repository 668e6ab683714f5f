"""Name maps from common mocap skeletons onto the 22 joints of HumanML3D's t2m (SMPL) order.

Each map lists, per t2m joint, the source joint names whose mean position it takes (one name
for most, two where the source has no joint there: Bandai Namco's skeleton has a single spine
joint between hips and chest, so SMPL's spine2 is the midpoint of Spine and Chest). Names
match after removing a namespace prefix ("mixamorig:Hips" -> "Hips") and ignoring case.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from backend.motion.skeleton import get_skeleton

T2M_JOINTS = get_skeleton("t2m").joint_names


@dataclass(frozen=True)
class JointMap:
    name: str
    sources: tuple[tuple[str, ...], ...]  # per t2m joint, the source names averaged

    def required(self) -> set[str]:
        return {name for group in self.sources for name in group}

    def position(self, positions: np.ndarray, names: list[str], joint: int) -> np.ndarray:
        """(T, 3) the t2m joint `joint` from source positions (T, J, 3) with joint names `names`."""
        lookup = {plain_name(n): i for i, n in enumerate(names)}
        indices = [lookup[plain_name(n)] for n in self.sources[joint]]
        return positions[:, indices].mean(axis=1)


def plain_name(name: str) -> str:
    return name.rsplit(":", 1)[-1].lower()


def _map(name: str, groups: list[str | tuple[str, ...]]) -> JointMap:
    if len(groups) != len(T2M_JOINTS):
        raise AssertionError(f"{name}: {len(groups)} joints mapped, expected {len(T2M_JOINTS)}")
    return JointMap(name, tuple((g,) if isinstance(g, str) else tuple(g) for g in groups))


BANDAI_NAMCO = _map(
    "bandai-namco",
    [
        "Hips",
        "UpperLeg_L",
        "UpperLeg_R",
        "Spine",
        "LowerLeg_L",
        "LowerLeg_R",
        ("Spine", "Chest"),
        "Foot_L",
        "Foot_R",
        "Chest",
        "Toes_L",
        "Toes_R",
        "Neck",
        "Shoulder_L",
        "Shoulder_R",
        "Head",
        "UpperArm_L",
        "UpperArm_R",
        "LowerArm_L",
        "LowerArm_R",
        "Hand_L",
        "Hand_R",
    ],
)

# CMU's BVH conversions (cgspeed / the CMU tools): LowerBack, Spine, Spine1 up the back.
CMU = _map(
    "cmu",
    [
        "Hips",
        "LeftUpLeg",
        "RightUpLeg",
        "LowerBack",
        "LeftLeg",
        "RightLeg",
        "Spine",
        "LeftFoot",
        "RightFoot",
        "Spine1",
        "LeftToeBase",
        "RightToeBase",
        "Neck1",
        "LeftShoulder",
        "RightShoulder",
        "Head",
        "LeftArm",
        "RightArm",
        "LeftForeArm",
        "RightForeArm",
        "LeftHand",
        "RightHand",
    ],
)

MIXAMO = _map(
    "mixamo",
    [
        "Hips",
        "LeftUpLeg",
        "RightUpLeg",
        "Spine",
        "LeftLeg",
        "RightLeg",
        "Spine1",
        "LeftFoot",
        "RightFoot",
        "Spine2",
        "LeftToeBase",
        "RightToeBase",
        "Neck",
        "LeftShoulder",
        "RightShoulder",
        "Head",
        "LeftArm",
        "RightArm",
        "LeftForeArm",
        "RightForeArm",
        "LeftHand",
        "RightHand",
    ],
)

# The t2m skeleton's own names, as this project's BVH writer emits them.
T2M = _map("t2m", list(T2M_JOINTS))

JOINT_MAPS = (BANDAI_NAMCO, CMU, MIXAMO, T2M)


def find_joint_map(names: list[str]) -> JointMap | None:
    """The first known map all of whose joints are among `names`, or None."""
    present = {plain_name(n) for n in names}
    for joint_map in JOINT_MAPS:
        if {plain_name(n) for n in joint_map.required()} <= present:
            return joint_map
    return None


def missing_report(names: list[str]) -> str:
    """Which joints each known map lacks in `names` (for the error of a file no map fits)."""
    present = {plain_name(n) for n in names}
    parts = []
    for joint_map in JOINT_MAPS:
        missing = sorted(n for n in joint_map.required() if plain_name(n) not in present)
        shown = ", ".join(missing[:6]) + (f" and {len(missing) - 6} more" if len(missing) > 6 else "")
        parts.append(f"{joint_map.name} lacks {shown}")
    return "; ".join(parts)
