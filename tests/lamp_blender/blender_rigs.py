"""Humanoid test armatures in other naming schemes, with non-zero bone rolls, other proportions and
rest poses, and unmapped in-between bones, as Mixamo and Rigify rigs have them; the SMPL-style
armature as earlier lamp_blender versions built it; generated-like motion without a backend."""

from __future__ import annotations

import numpy as np

from lamp_blender import bone_maps, retarget, skeleton_data


def _a_pose(heads: np.ndarray, degrees: float) -> np.ndarray:
    """Arms lowered by `degrees` about each shoulder (Blender Z-up heads)."""
    heads = heads.copy()
    for side, (shoulder, elbow, wrist) in ((1, (16, 18, 20)), (-1, (17, 19, 21))):
        angle = np.radians(degrees) * side
        turn = np.array([[np.cos(angle), 0, np.sin(angle)], [0, 1, 0], [-np.sin(angle), 0, np.cos(angle)]])
        for joint in (elbow, wrist):
            heads[joint] = heads[shoulder] + turn @ (heads[joint] - heads[shoulder])
    return heads


def humanoid_heads(seed: int, offsets=None, a_pose_degrees: float = 0.0) -> np.ndarray:
    """(22, 3) world rest heads (metres): t2m directions, bones rescaled by 0.9-1.15 each."""
    rng = np.random.default_rng(seed)
    offsets = skeleton_data.rest_offsets() if offsets is None else offsets
    offsets = offsets * rng.uniform(0.9, 1.15, size=(22, 1))
    return _a_pose(retarget.smpl_rest_heads(offsets), a_pose_degrees)


def build_armature(context, scheme: str, heads: np.ndarray, seed: int = 0, unit_scale: float = 1.0):
    """An armature object named by `scheme` ("mixamo" or "rigify") with heads at `heads` (metres in the
    world); bones in 1/unit_scale units inside an object scaled by unit_scale; random rolls."""
    import bpy

    rng = np.random.default_rng(seed)
    names = {
        "mixamo": tuple("mixamorig:" + n for n in bone_maps.MIXAMO),
        "rigify": tuple("DEF-" + n for n in bone_maps.RIGIFY),
    }[scheme]
    parents = {names[j]: (names[p] if p >= 0 else None) for j, p in enumerate(skeleton_data.PARENTS)}
    positions = {names[j]: heads[j] / unit_scale for j in range(22)}
    extra_tails = {}
    if scheme == "rigify":
        # a root bone at the origin, pelvis side bones the thighs hang from, split thighs and neck
        positions["root"] = np.zeros(3)
        extra_tails["root"] = np.array([0, 0.3, 0]) / unit_scale
        parents["root"] = None
        parents[names[0]] = "root"
        for side, hip, knee in ((".L", 1, 4), (".R", 2, 5)):
            pelvis_side = "DEF-pelvis" + side
            positions[pelvis_side] = positions[names[0]]
            extra_tails[pelvis_side] = positions[names[hip]] + np.array([0, -0.05, 0]) / unit_scale
            parents[pelvis_side] = names[0]
            parents[names[hip]] = pelvis_side
            split = "DEF-thigh" + side + ".001"
            positions[split] = (positions[names[hip]] + positions[names[knee]]) / 2
            parents[split] = names[hip]
            parents[names[knee]] = split
        positions["DEF-spine.005"] = (positions[names[12]] + positions[names[15]]) / 2
        parents["DEF-spine.005"] = names[12]
        parents[names[15]] = "DEF-spine.005"
    else:
        positions["mixamorig:HeadTop_End"] = positions[names[15]] + np.array([0, 0, 0.18]) / unit_scale
        parents["mixamorig:HeadTop_End"] = names[15]

    children: dict[str, list[str]] = {}
    for name, parent in parents.items():
        if parent is not None:
            children.setdefault(parent, []).append(name)

    armature = bpy.data.armatures.new(f"{scheme}_rig")
    obj = bpy.data.objects.new(f"{scheme}_rig", armature)
    context.scene.collection.objects.link(obj)
    obj.scale = (unit_scale,) * 3
    context.view_layer.objects.active = obj
    bpy.ops.object.mode_set(mode="EDIT")
    order = []

    def visit(name):
        if name in order:
            return
        if parents[name] is not None:
            visit(parents[name])
        order.append(name)

    for name in parents:
        visit(name)
    for name in order:
        bone = armature.edit_bones.new(name)
        head = positions[name]
        if name in extra_tails:
            tail = extra_tails[name]
        elif children.get(name):
            # point at the children's mean head (Mixamo/Rigify bones point along the limb)
            tail = np.mean([positions[c] for c in children[name]], axis=0)
            if np.linalg.norm(tail - head) < 1e-3 / unit_scale:
                tail = head + np.array([0, 0, 0.1]) / unit_scale
        else:
            parent_head = positions[parents[name]]
            tail = head + (head - parent_head) * 0.5
        bone.head, bone.tail = tuple(head), tuple(tail)
        bone.roll = float(rng.uniform(-np.pi, np.pi))
        if parents[name] is not None:
            bone.parent = armature.edit_bones[parents[name]]
    bpy.ops.object.mode_set(mode="OBJECT")
    return obj


def legacy_rest_offsets() -> np.ndarray:
    """(22, 3) the rest offsets of lamp_blender's earlier rig (before its bones ran along the limbs):
    t2m's schematic directions (the shoulders hanging from the collars, the head in front of the
    neck) with the measured pelvis and spine3 fans."""
    offsets = skeleton_data.rest_offsets()
    for joint, offset in skeleton_data.MEASURED_FAN_OFFSETS.items():
        offsets[joint] = offset
    return offsets


def legacy_smpl_rig_rest():
    """(RigRest, bone indices) of lamp_blender's earlier rig: identity rest rotations."""
    from lamp_blender.armature_math import RigRest

    rest = np.broadcast_to(np.eye(4), (skeleton_data.NUM_JOINTS, 4, 4)).copy()
    rest[:, :3, 3] = retarget.smpl_rest_heads(legacy_rest_offsets())
    return RigRest(skeleton_data.JOINT_NAMES, skeleton_data.PARENTS, rest, np.eye(4)), tuple(range(22))


def build_legacy_smpl_armature(context, name: str = "LaMP_SMPL"):
    """The SMPL-style armature exactly as earlier versions of lamp_blender built it
    (create_smpl_armature): every bone from its joint along +Y with roll 0 (identity rest
    orientations), half as long as the shortest bone to a child, unconnected, quaternion rotations,
    drawn by stick custom shapes."""
    import bpy

    from lamp_blender import rig

    heads = retarget.smpl_rest_heads(legacy_rest_offsets())
    children = retarget.children_of(skeleton_data.PARENTS)
    armature = bpy.data.armatures.new(name)
    obj = bpy.data.objects.new(name, armature)
    context.scene.collection.objects.link(obj)
    for other in context.view_layer.objects:
        other.select_set(False)
    context.view_layer.objects.active = obj
    obj.select_set(True)
    bpy.ops.object.mode_set(mode="EDIT")
    for joint, joint_name in enumerate(skeleton_data.JOINT_NAMES):
        bone = armature.edit_bones.new(joint_name)
        reach = [np.linalg.norm(heads[c] - heads[joint]) for c in children[joint]]
        length = max(0.03, 0.5 * (min(reach) if reach else skeleton_data.BONE_LENGTHS[joint]))
        bone.head = tuple(heads[joint])
        bone.tail = tuple(heads[joint] + np.array([0.0, length, 0.0]))
        bone.roll = 0.0
        parent = skeleton_data.PARENTS[joint]
        if parent >= 0:
            bone.parent = armature.edit_bones[skeleton_data.JOINT_NAMES[parent]]
    bpy.ops.object.mode_set(mode="OBJECT")
    for pose_bone in obj.pose.bones:
        pose_bone.rotation_mode = "QUATERNION"
    rig.add_stick_shapes(obj)
    return obj


def rig_skeleton(offsets=None):
    """backend's t2m Skeleton with the rest directions of lamp_blender's rig (`offsets`, default
    rig_rest_offsets()): motion made on it is rigid on the rig."""
    import dataclasses

    from backend.motion.skeleton import T2M

    directions = []
    for offset in skeleton_data.rig_rest_offsets() if offsets is None else offsets:
        norm = np.linalg.norm(offset)
        directions.append(tuple(float(c) for c in (offset / norm if norm > 0 else offset)))
    return dataclasses.replace(T2M, offset_directions=tuple(directions))


def generated_like_motion(num_frames: int, seed: int, stretch: float = 0.03, jitter: float = 0.002) -> np.ndarray:
    """(T, 22, 3) motion as the backend hands it out, without a model: a random smooth motion on the
    rig's skeleton, damaged as decoded motion is (each bone's length drifting by +-stretch, every
    joint jittering by `jitter` m), then fitted back onto the skeleton by the backend's own
    fit_to_skeleton (as generation does): t2m bone lengths, directions off by the damage."""
    from backend.motion.skeleton_fit import fit_to_skeleton
    from backend.motion.synthetic import random_motion

    clean = random_motion(rig_skeleton(), num_frames, seed=seed, joint_amplitude=0.6)
    rng = np.random.default_rng(seed)
    t = np.linspace(0, 2 * np.pi, num_frames)[:, None]
    factors = 1 + stretch * np.sin(t * rng.uniform(0.5, 2, 22) + rng.uniform(0, 2 * np.pi, 22))
    damaged = clean.copy()
    for joint, parent in enumerate(skeleton_data.PARENTS):
        if parent >= 0:
            damaged[:, joint] = damaged[:, parent] + (clean[:, joint] - clean[:, parent]) * factors[:, joint, None]
    damaged += rng.normal(scale=jitter, size=damaged.shape)
    return fit_to_skeleton(damaged).joints
