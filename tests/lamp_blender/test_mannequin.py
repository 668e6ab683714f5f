"""The mannequin body (lamp_blender.mannequin): its geometry in numpy, and in real Blender (bpy module)
its skinning to the SMPL-style rig, Automatic Weights on the rig, and the create operator's option."""

from collections import Counter

import numpy as np
import pytest

from backend.motion.synthetic import random_motion
from lamp_blender import bone_maps, mannequin, retarget, skeleton_data

from .blender_rigs import build_armature, generated_like_motion, humanoid_heads

NAMES = skeleton_data.JOINT_NAMES


@pytest.fixture
def rig(bpy):
    from lamp_blender import rig

    return rig


def _signed_volume(vertices, faces):
    """Volume enclosed by `faces` (positive when they are wound outwards), by fanning each face."""
    total = 0.0
    for face in faces:
        a = vertices[face[0]]
        for b, c in zip(face[1:-1], face[2:]):
            total += np.dot(a, np.cross(vertices[b], vertices[c])) / 6.0
    return total


def test_every_part_is_closed_wound_outwards_and_in_one_group():
    heads = retarget.smpl_rest_heads()
    vertices, faces, groups = mannequin.mannequin_geometry(heads)
    assert len(groups) == 22 and all(len(g) > 0 for g in groups)
    owner = np.full(len(vertices), -1)
    for joint, indices in enumerate(groups):
        assert np.all(owner[indices] == -1)  # no vertex in two parts
        owner[indices] = joint
    assert np.all(owner >= 0)
    assert 1500 < len(vertices) < 6000  # low-poly
    for joint, indices in enumerate(groups):
        members = set(indices.tolist())
        part_faces = [f for f in faces if f[0] in members]
        assert all(set(f) <= members for f in part_faces)
        directed = Counter((f[i], f[(i + 1) % len(f)]) for f in part_faces for i in range(len(f)))
        assert max(directed.values()) == 1  # consistently wound ...
        assert all(directed[(b, a)] == 1 for a, b in directed)  # ... and closed: every edge twice, opposite ways
        assert _signed_volume(vertices, part_faces) > 0, NAMES[joint]  # outwards, not inside out


def test_the_body_has_the_rigs_size_and_stands_on_the_floor():
    heads = retarget.smpl_rest_heads()
    vertices, _, groups = mannequin.mannequin_geometry(heads)
    tails, _ = retarget.smpl_bone_layout(heads)
    low, high = vertices.min(axis=0), vertices.max(axis=0)
    assert high[2] == pytest.approx(tails[NAMES.index("Head"), 2], abs=0.01)  # the top of the head
    assert -0.03 < low[2] <= 0.0  # the soles at the floor
    span = tails[NAMES.index("L_Wrist"), 0] - tails[NAMES.index("R_Wrist"), 0]
    assert high[0] - low[0] == pytest.approx(span, abs=0.02)  # fingertip to fingertip
    for joint, indices in enumerate(groups):  # every part hugs its bone
        head, tail = heads[joint], tails[joint]
        axis = (tail - head) / np.linalg.norm(tail - head)
        along = (vertices[indices] - head) @ axis
        radial = np.linalg.norm(vertices[indices] - head - along[:, None] * axis, axis=-1)
        assert radial.max() < 0.2, NAMES[joint]
    bigger = mannequin.mannequin_geometry(heads * 1.5)[0]  # scaled with the rig
    np.testing.assert_allclose(bigger, vertices * 1.5, atol=1e-9)


def test_a_new_armature_has_a_skinned_mannequin(bpy, rig):
    obj = rig.create_smpl_armature(bpy.context)
    bodies = mannequin.mannequins_of(obj)
    assert len(bodies) == 1
    body = bodies[0]
    assert body.type == "MESH" and body.parent == obj and body[mannequin.MARKER] == obj.name
    assert body.users_collection == obj.users_collection
    assert [m.type for m in body.modifiers] == ["ARMATURE"] and body.modifiers[0].object == obj
    assert body.modifiers[0].use_vertex_groups
    assert sorted(g.name for g in body.vertex_groups) == sorted(NAMES)  # named after the bones
    mesh = body.data
    assert all(p.use_smooth for p in mesh.polygons)
    assert all(len(v.groups) == 1 and v.groups[0].weight == 1.0 for v in mesh.vertices)  # one part each
    assert mesh.materials[0].name == mannequin.MATERIAL_NAME
    assert bpy.context.view_layer.objects.active == obj and obj.select_get() and not body.select_get()
    expected = mannequin.mannequin_geometry(retarget.smpl_rest_heads())[0]
    co = np.zeros(len(mesh.vertices) * 3)
    mesh.vertices.foreach_get("co", co)
    np.testing.assert_allclose(co.reshape(-1, 3), expected, atol=1e-6)


def _evaluated_vertices(bpy, obj):
    evaluated = obj.evaluated_get(bpy.context.evaluated_depsgraph_get())
    mesh = evaluated.to_mesh()
    co = np.zeros(len(mesh.vertices) * 3)
    mesh.vertices.foreach_get("co", co)
    evaluated.to_mesh_clear()
    matrix = np.array(evaluated.matrix_world)
    return co.reshape(-1, 3) @ matrix[:3, :3].T + matrix[:3, 3]


def test_the_mannequin_moves_with_the_bones_part_by_part(bpy, rig):
    obj = rig.create_smpl_armature(bpy.context)
    body = mannequin.mannequins_of(obj)[0]
    rest_vertices, _, groups = mannequin.mannequin_geometry(retarget.smpl_rest_heads())
    rig.write_action(obj, generated_like_motion(40, seed=3), "moving")
    for frame in (1, 20, 40):
        bpy.context.scene.frame_set(frame)
        posed = _evaluated_vertices(bpy, body)
        for joint, indices in enumerate(groups):  # each part rigidly with its bone
            bone = obj.pose.bones[NAMES[joint]]
            deform = np.array(bone.matrix) @ np.linalg.inv(np.array(bone.bone.matrix_local))
            expected = rest_vertices[indices] @ deform[:3, :3].T + deform[:3, 3]
            np.testing.assert_allclose(posed[indices], expected, atol=1e-5)
    assert np.abs(posed - rest_vertices).max() > 0.3


def test_automatic_weights_of_a_simple_mesh_weight_every_vertex(bpy, rig):
    """Ctrl+P > With Automatic Weights (bone heat) of a plain mesh of the body's shape, no groups:
    every vertex gets weights (summing to about 1), and skinned so the mesh follows a motion as the
    mannequin's rigid parts do to a couple of centimetres (they differ by design at the joints)."""
    obj = rig.create_smpl_armature(bpy.context)
    vertices, faces, _ = mannequin.mannequin_geometry(retarget.smpl_rest_heads())
    mesh = bpy.data.meshes.new("simple")
    mesh.from_pydata(vertices.tolist(), [], faces)
    mesh.update()
    simple = bpy.data.objects.new("simple", mesh)
    bpy.context.scene.collection.objects.link(simple)
    for other in bpy.context.view_layer.objects:
        other.select_set(False)
    simple.select_set(True)
    obj.select_set(True)
    bpy.context.view_layer.objects.active = obj
    assert bpy.ops.object.parent_set(type="ARMATURE_AUTO") == {"FINISHED"}
    assert simple.parent == obj and any(m.type == "ARMATURE" and m.object == obj for m in simple.modifiers)
    totals = np.array([sum(g.weight for g in v.groups) for v in mesh.vertices])
    assert totals.min() > 0.5 and np.abs(totals - 1).max() < 0.1
    assert {g.name for g in simple.vertex_groups} <= set(NAMES)
    body = mannequin.mannequins_of(obj)[0]
    rig.write_action(obj, generated_like_motion(40, seed=5), "moving")
    gaps = []
    for frame in (1, 10, 20, 30, 40):
        bpy.context.scene.frame_set(frame)
        gaps.append(np.linalg.norm(_evaluated_vertices(bpy, simple) - _evaluated_vertices(bpy, body), axis=-1))
    assert np.mean(gaps) < 0.02 and np.max(gaps) < 0.15


def test_the_create_operator_adds_the_mannequin_unless_told_not_to(bpy):
    assert bpy.ops.lamp.create_armature() == {"FINISHED"}
    obj = bpy.context.active_object
    assert obj.type == "ARMATURE" and len(mannequin.mannequins_of(obj)) == 1
    assert bpy.ops.lamp.create_armature(mannequin=False) == {"FINISHED"}
    bare = bpy.context.active_object
    assert bare != obj and bare.type == "ARMATURE" and mannequin.mannequins_of(bare) == []


def test_the_mannequin_is_saved_with_the_file(bpy, rig, tmp_path):
    obj = rig.create_smpl_armature(bpy.context)
    joints = random_motion("t2m", 20, seed=2)
    rig.write_action(obj, joints, "saved")
    bpy.context.scene.frame_set(10)
    before = _evaluated_vertices(bpy, mannequin.mannequins_of(obj)[0])
    path, name = tmp_path / "body.blend", obj.name
    bpy.ops.wm.save_as_mainfile(filepath=str(path))
    bpy.ops.wm.open_mainfile(filepath=str(path))
    obj = bpy.data.objects[name]
    bpy.context.scene.frame_set(10)
    np.testing.assert_allclose(_evaluated_vertices(bpy, mannequin.mannequins_of(obj)[0]), before, atol=1e-6)


def test_any_humanoid_armature_can_get_one(bpy):
    """add_mannequin reads the rig's mapped bones: a Mixamo-named armature of other proportions gets a
    body of its size with groups named after its bones."""
    heads = humanoid_heads(seed=3) * 1.1
    obj = build_armature(bpy.context, "mixamo", heads, seed=4)
    body = mannequin.add_mannequin(bpy.context, obj)
    assert {g.name for g in body.vertex_groups} == {f"mixamorig:{n}" for n in bone_maps.MIXAMO}
    co = np.array([v.co for v in body.data.vertices])
    np.testing.assert_allclose(co, mannequin.mannequin_geometry(heads)[0], atol=1e-5)
    assert 1.6 < np.ptp(co[:, 2]) < 2.4
