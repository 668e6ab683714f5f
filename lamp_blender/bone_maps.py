"""Which bone of a humanoid rig sits at each t2m joint, for the naming schemes lamp_blender knows.

A map lists, in t2m joint order, the bone whose head is at that joint. Resolving a rig tries the maps
in order and takes the first that finds all 22 bones.
"""

from __future__ import annotations

from dataclasses import dataclass

from . import skeleton_data

SMPL = skeleton_data.JOINT_NAMES

# SMPL-X / Meshcapade add-on names
SMPLX = (
    "pelvis",
    "left_hip",
    "right_hip",
    "spine1",
    "left_knee",
    "right_knee",
    "spine2",
    "left_ankle",
    "right_ankle",
    "spine3",
    "left_foot",
    "right_foot",
    "neck",
    "left_collar",
    "right_collar",
    "head",
    "left_shoulder",
    "right_shoulder",
    "left_elbow",
    "right_elbow",
    "left_wrist",
    "right_wrist",
)

# Mixamo, without the "mixamorig:" (or "mixamorig1:", ...) namespace prefix
MIXAMO = (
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
)

# Rigify's human metarig names; generated rigs prefix them with DEF- (deform) and ORG- (original)
RIGIFY = (
    "spine",
    "thigh.L",
    "thigh.R",
    "spine.001",
    "shin.L",
    "shin.R",
    "spine.002",
    "foot.L",
    "foot.R",
    "spine.003",
    "toe.L",
    "toe.R",
    "spine.004",
    "shoulder.L",
    "shoulder.R",
    "spine.006",
    "upper_arm.L",
    "upper_arm.R",
    "forearm.L",
    "forearm.R",
    "hand.L",
    "hand.R",
)


@dataclass(frozen=True)
class BoneMap:
    scheme: str  # "smpl", "smplx", "mixamo", "rigify-DEF", ...
    bones: tuple[str, ...]  # (22,) bone name of each t2m joint


class NotHumanoidError(ValueError):
    """The armature's bones match none of the known humanoid naming schemes."""


def _strip_namespace(name: str) -> str:
    return name.rsplit(":", 1)[-1]


def resolve_bone_map(bone_names) -> BoneMap:
    """The first known scheme whose 22 bones all exist among `bone_names`; NotHumanoidError otherwise."""
    names = list(bone_names)
    present = set(names)
    candidates: list[tuple[str, tuple[str, ...]]] = [("smpl", SMPL), ("smplx", SMPLX)]
    for prefix in ("DEF-", "ORG-", ""):
        candidates.append((f"rigify-{prefix.rstrip('-') or 'metarig'}", tuple(prefix + n for n in RIGIFY)))
    best_missing: list[str] = []
    for scheme, wanted in candidates:
        missing = [n for n in wanted if n not in present]
        if not missing:
            return BoneMap(scheme, wanted)
        if not best_missing or len(missing) < len(best_missing):
            best_missing = missing
    # Mixamo: match on the name after the namespace
    by_short: dict[str, str] = {}
    for name in names:
        by_short.setdefault(_strip_namespace(name), name)
    missing = [n for n in MIXAMO if n not in by_short]
    if not missing:
        return BoneMap("mixamo", tuple(by_short[n] for n in MIXAMO))
    if len(missing) < len(best_missing):
        best_missing = missing
    shown = ", ".join(best_missing[:5]) + (" ..." if len(best_missing) > 5 else "")
    raise NotHumanoidError(
        "not a humanoid rig LaMP knows (SMPL, SMPL-X, Mixamo or Rigify bone names); "
        f"closest scheme lacks {len(best_missing)} bones: {shown}"
    )
