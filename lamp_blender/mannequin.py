"""A body for lamp_blender's SMPL-style armature: a low-poly mannequin made procedurally.

One closed, smooth-shaded part per bone, sized for the t2m skeleton and scaled with the rig: tapered
capsules with elliptical sections for the trunk and the limbs, an ellipsoid head, mitten hands, feet
with toes. Each part lies wholly in the vertex group of its bone (an artist's wooden mannequin): the
parts of two bones that meet at a joint end in round caps of about the same size centred on it, so a
bend leaves no gap. mannequin_geometry is numpy (no bpy); add_mannequin makes the mesh object, a child
of the armature with an Armature modifier.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import retarget, skeleton_data
from .armature_math import cross, normalize

MARKER = "lamp_mannequin"  # custom property on the mesh object: which armature the body belongs to
MATERIAL_NAME = "LaMP Mannequin"
COLOR = (0.80, 0.68, 0.55, 1.0)  # a light wood
SEGMENTS = 20  # vertices around each part
CAP_RINGS = 4  # rings from a part's equator to its pole, at each end
TUBE_RING_SPACING = 0.06  # metres between the sections along a part (at the t2m skeleton's size)


@dataclass(frozen=True)
class Part:
    """A capsule from `start` to `end` (armature space) in the frame of bone `joint`: sections are
    ellipses with radii (along the bone's X, along its Z) `start_radii` at the start and `end_radii` at
    the end, closed by half-ellipsoids reaching `start_cap` and `end_cap` beyond the ends, the tube
    between in `tube_rings` steps."""

    joint: int
    start: np.ndarray
    end: np.ndarray
    start_radii: tuple[float, float]
    end_radii: tuple[float, float]
    start_cap: float
    end_cap: float
    tube_rings: int = 1  # sections along the tube between its ends


def body_parts(heads: np.ndarray) -> list[Part]:
    """The mannequin's 22 parts (one per t2m joint's bone) on a rig whose rest joints are `heads`
    (22, 3), Blender Z-up armature space. Sizes in metres at the t2m skeleton's size, scaled with it."""
    heads = np.asarray(heads, dtype=np.float64)
    tails, z_axes = retarget.smpl_bone_layout(heads)
    y_axes = normalize(tails - heads)
    s = retarget.skeleton_size(heads)
    j = {name: index for index, name in enumerate(skeleton_data.JOINT_NAMES)}
    parts = []

    def add(joint, start, end, start_radii, end_radii, start_cap=None, end_cap=None):
        start_radii = (start_radii[0] * s, start_radii[1] * s)
        end_radii = (end_radii[0] * s, end_radii[1] * s)
        start, end = np.asarray(start, dtype=np.float64), np.asarray(end, dtype=np.float64)
        parts.append(
            Part(
                j[joint],
                start,
                end,
                start_radii,
                end_radii,
                max(start_radii) if start_cap is None else start_cap * s,
                max(end_radii) if end_cap is None else end_cap * s,
                max(1, int(round(np.linalg.norm(end - start) / (TUBE_RING_SPACING * s)))),
            )
        )

    def along(joint, distance):
        return heads[j[joint]] + y_axes[j[joint]] * distance * s

    hip_centre = (heads[j["L_Hip"]] + heads[j["R_Hip"]]) / 2
    # the trunk: hips, belly, lower and upper chest, sections wider than deep; each part starts a
    # little wider than the one below ends (a clean step, no flicker of coinciding surfaces)
    add("Pelvis", hip_centre, heads[j["Spine1"]], (0.155, 0.105), (0.128, 0.09), 0.07, 0.03)
    add("Spine1", heads[j["Spine1"]], heads[j["Spine2"]], (0.14, 0.1), (0.138, 0.098), 0.03, 0.03)
    add("Spine2", heads[j["Spine2"]], heads[j["Spine3"]], (0.15, 0.107), (0.148, 0.104), 0.03, 0.03)
    add("Spine3", heads[j["Spine3"]], heads[j["Neck"]], (0.16, 0.113), (0.13, 0.075), 0.03, 0.05)
    add("Neck", heads[j["Neck"]], heads[j["Head"]], (0.05, 0.05), (0.045, 0.045))
    head_centre = along("Head", 0.035) + z_axes[j["Head"]] * 0.015 * s  # a little to the front
    add("Head", head_centre, head_centre, (0.075, 0.095), (0.075, 0.095), 0.11, 0.11)
    # limbs: round ends centred on the joints, the lower part's a little thinner than the upper's
    for side in ("L", "R"):
        add(f"{side}_Collar", heads[j[f"{side}_Collar"]], heads[j[f"{side}_Shoulder"]], (0.05, 0.05), (0.05, 0.05))
        add(f"{side}_Shoulder", heads[j[f"{side}_Shoulder"]], heads[j[f"{side}_Elbow"]], (0.047, 0.047), (0.04, 0.04))
        add(f"{side}_Elbow", heads[j[f"{side}_Elbow"]], heads[j[f"{side}_Wrist"]], (0.038, 0.038), (0.03, 0.03))
        # a mitten: thinner across the palm (the bone's X) than wide (its Z)
        add(
            f"{side}_Wrist",
            heads[j[f"{side}_Wrist"]],
            along(f"{side}_Wrist", 0.13),
            (0.024, 0.038),
            (0.018, 0.036),
            0.03,
            0.03,
        )
        add(f"{side}_Hip", heads[j[f"{side}_Hip"]], heads[j[f"{side}_Knee"]], (0.08, 0.08), (0.055, 0.055))
        add(f"{side}_Knee", heads[j[f"{side}_Knee"]], heads[j[f"{side}_Ankle"]], (0.052, 0.052), (0.04, 0.04))
        # the foot from the heel to the ball (its Z is up), its axis a little below the ankle
        ankle, ball = j[f"{side}_Ankle"], j[f"{side}_Foot"]
        add(
            f"{side}_Ankle",
            heads[ankle] - z_axes[ankle] * 0.01 * s,
            heads[ball],
            (0.042, 0.04),
            (0.048, 0.02),
            0.055,
            0.03,
        )
        add(f"{side}_Foot", heads[ball], along(f"{side}_Foot", 0.03), (0.046, 0.02), (0.04, 0.016), 0.02, 0.03)
    return parts


def capsule(
    part: Part, x_axis: np.ndarray, z_axis: np.ndarray, segments: int = SEGMENTS, cap_rings: int = CAP_RINGS
) -> tuple[np.ndarray, list[tuple[int, ...]]]:
    """(vertices (V, 3), faces: quads and pole triangles wound outwards) of `part`, its sections
    spanned by the unit x_axis and z_axis (perpendicular to each other and to the part's axis)."""
    axis = part.end - part.start
    length = float(np.linalg.norm(axis))
    y_axis = axis / length if length > 1e-9 else normalize(cross(z_axis, x_axis))
    # rings from the start pole to the end pole: (distance along the axis from start, radii scale, radii)
    rings = []
    for k in range(1, cap_rings + 1):
        angle = k / cap_rings * np.pi / 2  # from the pole
        rings.append((-part.start_cap * np.cos(angle), np.sin(angle), part.start_radii))
    for k in range(1, part.tube_rings):  # sections along the tube: where a limb bends, if skinned anew
        f = k / part.tube_rings
        radii = tuple((1 - f) * a + f * b for a, b in zip(part.start_radii, part.end_radii))
        rings.append((f * length, 1.0, radii))
    for k in range(cap_rings, 0, -1):
        if k == cap_rings and length <= 1e-9:
            continue  # an ellipsoid: one equator
        angle = k / cap_rings * np.pi / 2
        rings.append((length + part.end_cap * np.cos(angle), np.sin(angle), part.end_radii))
    theta = 2 * np.pi * np.arange(segments) / segments
    around = np.cos(theta)[:, None] * x_axis, np.sin(theta)[:, None] * z_axis
    vertices = [part.start - y_axis * part.start_cap]
    for distance, scale, (rx, rz) in rings:
        vertices.extend(part.start + y_axis * distance + scale * (rx * around[0] + rz * around[1]))
    vertices.append(part.start + y_axis * (length + part.end_cap))

    # (ring i, step j) -> index; going up the rings is +Y and around is X towards Z, so (+Y) x (X->Z)
    # turns outwards: each face runs ring i -> ring i+1 at step j, then back at step j+1
    def index(ring, step):
        return 1 + ring * segments + step % segments

    faces: list[tuple[int, ...]] = []
    last_ring = len(rings) - 1
    for step in range(segments):
        faces.append((0, index(0, step), index(0, step + 1)))
        for ring in range(last_ring):
            faces.append((index(ring, step), index(ring + 1, step), index(ring + 1, step + 1), index(ring, step + 1)))
        faces.append((index(last_ring, step), len(vertices) - 1, index(last_ring, step + 1)))
    return np.asarray(vertices), faces


def mannequin_geometry(heads: np.ndarray) -> tuple[np.ndarray, list[tuple[int, ...]], list[np.ndarray]]:
    """(vertices (V, 3), faces, vertex indices of each t2m joint's part (22 arrays)) of the mannequin on
    a rig whose rest joints are `heads` (22, 3), Blender Z-up armature space."""
    heads = np.asarray(heads, dtype=np.float64)
    tails, z_axes = retarget.smpl_bone_layout(heads)
    y_axes = normalize(tails - heads)
    x_axes = cross(y_axes, z_axes)
    vertices, faces = [], []
    groups = [np.zeros(0, dtype=np.int64) for _ in range(skeleton_data.NUM_JOINTS)]
    count = 0
    for part in body_parts(heads):
        x_axis, z_axis = x_axes[part.joint], z_axes[part.joint]
        axis = part.end - part.start
        if np.linalg.norm(axis) > 1e-9:  # sections perpendicular to the part, turned as the bone's
            y_axis = normalize(axis)
            z_axis = normalize(z_axis - (z_axis @ y_axis) * y_axis)
            x_axis = cross(y_axis, z_axis)
        part_vertices, part_faces = capsule(part, x_axis, z_axis)
        vertices.append(part_vertices)
        faces.extend(tuple(count + i for i in face) for face in part_faces)
        groups[part.joint] = np.concatenate([groups[part.joint], count + np.arange(len(part_vertices))])
        count += len(part_vertices)
    return np.concatenate(vertices), faces, groups


def _material(bpy):
    material = bpy.data.materials.get(MATERIAL_NAME)
    if material is None:
        material = bpy.data.materials.new(MATERIAL_NAME)
        material.diffuse_color = COLOR  # the viewport's (Solid: Material) and Workbench's colour
        material.roughness = 0.6
        if bpy.app.version < (5, 0, 0) and not material.use_nodes:
            material.use_nodes = True  # before 5.0 a new material has no nodes
        tree = material.node_tree
        shader = tree.nodes.get("Principled BSDF") if tree is not None else None
        if shader is not None:  # EEVEE and Cycles
            shader.inputs["Base Color"].default_value = COLOR
            shader.inputs["Roughness"].default_value = 0.6
    return material


def add_mannequin(context, obj, name: str | None = None):
    """A mannequin mesh object for humanoid armature `obj` (its 22 mapped bones' rest heads set the
    body): a child of the armature in its collections, deformed by an Armature modifier through
    vertex groups named after the bones, smooth shaded, not selected (the armature stays active)."""
    import bpy

    from . import rig

    bone_names = rig.humanoid_bone_map(obj).bones
    bones = obj.data.bones
    heads = np.array([bones[name].head_local for name in bone_names], dtype=np.float64)
    vertices, faces, groups = mannequin_geometry(heads)
    mesh = bpy.data.meshes.new(name or f"{obj.name}_Mannequin")
    mesh.from_pydata(vertices.tolist(), [], faces)
    mesh.polygons.foreach_set("use_smooth", np.ones(len(mesh.polygons), dtype=bool))
    mesh.materials.append(_material(bpy))
    mesh.update()
    body = bpy.data.objects.new(mesh.name, mesh)
    body[MARKER] = obj.name
    for collection in obj.users_collection:
        collection.objects.link(body)
    body.parent = obj  # vertices are in the armature's space: the identity under it
    for bone_name, indices in zip(bone_names, groups):
        group = body.vertex_groups.new(name=bone_name)
        group.add(indices.tolist(), 1.0, "REPLACE")
    modifier = body.modifiers.new("Armature", "ARMATURE")
    modifier.object = obj
    modifier.use_vertex_groups = True
    body.select_set(False)
    context.view_layer.objects.active = obj
    return body


def mannequins_of(obj) -> list:
    """The mannequin objects add_mannequin made for armature `obj`."""
    return [child for child in obj.children if MARKER in child.keys()]


def delete_mannequin(body) -> None:
    """Remove mannequin object `body`, and its mesh and material once unused."""
    import bpy

    mesh = body.data
    bpy.data.objects.remove(body)
    if mesh is not None and mesh.users == 0:
        materials = [m for m in mesh.materials if m is not None]
        bpy.data.meshes.remove(mesh)
        for material in materials:
            if material.users == 0:
                bpy.data.materials.remove(material)
