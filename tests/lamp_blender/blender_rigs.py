"""Humanoid test armatures in other naming schemes, with non-zero bone rolls, other proportions and
rest poses, and unmapped in-between bones, as Mixamo and Rigify rigs have them."""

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
