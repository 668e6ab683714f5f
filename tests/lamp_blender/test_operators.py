"""The backend-free operators, run through bpy.ops as a user (or a script) would.

In the bpy module an operator that reports an error raises RuntimeError carrying the report; that
is the user-facing message, so the tests check it and that nothing in the file changed."""

import numpy as np
import pytest

from backend.motion.synthetic import random_motion
from lamp_blender import skeleton_data
from tests.lamp_blender.fake_backend import RIG_SKELETON


def _snapshot(bpy):
    scene = bpy.context.scene
    return (
        sorted(bpy.data.objects.keys()),
        sorted(bpy.data.actions.keys()),
        sorted(bpy.data.armatures.keys()),
        scene.render.fps,
        scene.frame_end,
        [
            o.animation_data.action.name if o.animation_data and o.animation_data.action else None
            for o in bpy.data.objects
        ],
    )


def test_create_import_export_round_trip(bpy, tmp_path):
    assert bpy.ops.lamp.create_armature() == {"FINISHED"}
    obj = bpy.context.active_object
    assert obj.type == "ARMATURE" and len(obj.data.bones) == 22
    motions = np.stack([random_motion(RIG_SKELETON, 45, seed=s) for s in (1, 2)]).astype(np.float32)
    source = tmp_path / "two_walks.npy"
    np.save(source, motions)
    bpy.context.scene.render.fps = 24
    assert bpy.ops.lamp.import_joints(filepath=str(source)) == {"FINISHED"}
    assert {"two_walks_0", "two_walks_1"} <= set(bpy.data.actions.keys())
    assert all(bpy.data.actions[n].use_fake_user for n in ("two_walks_0", "two_walks_1"))
    assert obj.animation_data.action.name == "two_walks_0"
    scene = bpy.context.scene
    assert (scene.render.fps, scene.render.fps_base, scene.frame_start, scene.frame_end) == (20, 1.0, 1, 45)

    single = tmp_path / "one.npy"
    np.save(single, motions[1])
    assert bpy.ops.lamp.import_joints(filepath=str(single)) == {"FINISHED"}
    assert obj.animation_data.action.name == "one"
    exported = tmp_path / "exported.npy"
    assert bpy.ops.lamp.export_joints(filepath=str(exported)) == {"FINISHED"}
    back = np.load(exported)
    assert back.dtype == np.float32 and back.shape == (45, 22, 3)
    assert np.abs(back - motions[1]).max() < 1e-5


@pytest.mark.parametrize("operator", ["import_joints", "export_joints"])
def test_no_armature_selected_is_reported(bpy, tmp_path, operator):
    path = tmp_path / "m.npy"
    np.save(path, np.zeros((5, 22, 3), np.float32))
    mesh = bpy.data.meshes.new("cube")
    cube = bpy.data.objects.new("cube", mesh)
    bpy.context.scene.collection.objects.link(cube)
    bpy.context.view_layer.objects.active = cube
    before = _snapshot(bpy)
    with pytest.raises(RuntimeError, match="select an armature"):
        getattr(bpy.ops.lamp, operator)(filepath=str(path))
    assert _snapshot(bpy) == before
    assert np.all(np.load(path) == 0)  # export did not overwrite anything


def test_non_humanoid_armature_is_reported(bpy, tmp_path):
    path = tmp_path / "m.npy"
    np.save(path, random_motion("t2m", 10, seed=0))
    arm = bpy.data.armatures.new("crane")
    obj = bpy.data.objects.new("crane", arm)
    bpy.context.scene.collection.objects.link(obj)
    bpy.context.view_layer.objects.active = obj
    bpy.ops.object.mode_set(mode="EDIT")
    bone = arm.edit_bones.new("boom")
    bone.tail = (0, 0, 1)
    bpy.ops.object.mode_set(mode="OBJECT")
    before = _snapshot(bpy)
    with pytest.raises(RuntimeError, match="not a humanoid"):
        bpy.ops.lamp.import_joints(filepath=str(path))
    assert _snapshot(bpy) == before


@pytest.mark.parametrize(
    "content, message",
    [
        (np.zeros((10, 21, 3)), "expected joints of shape"),
        (np.zeros((3, 10, 22, 2)), "expected joints of shape"),
        (np.full((10, 22, 3), np.nan), "finite"),
        (None, "cannot read"),
    ],
    ids=["21-joints", "2d-points", "nan", "missing-file"],
)
def test_bad_joint_files_are_reported(bpy, tmp_path, content, message):
    bpy.ops.lamp.create_armature()
    path = tmp_path / "bad.npy"
    if content is not None:
        np.save(path, content)
    before = _snapshot(bpy)
    with pytest.raises(RuntimeError, match=message):
        bpy.ops.lamp.import_joints(filepath=str(path))
    assert _snapshot(bpy) == before


def test_export_without_action_is_reported(bpy, tmp_path):
    bpy.ops.lamp.create_armature()
    path = tmp_path / "out.npy"
    with pytest.raises(RuntimeError, match="no action"):
        bpy.ops.lamp.export_joints(filepath=str(path))
    assert not path.exists()
    assert list(tmp_path.iterdir()) == []  # no temporary file left behind


def test_create_armature_is_undoable_and_polls_object_mode(bpy):
    from lamp_blender import operators

    assert {"REGISTER", "UNDO"} <= set(operators.LAMP_OT_create_armature.bl_options)
    assert {"REGISTER", "UNDO"} <= set(operators.LAMP_OT_import_joints.bl_options)
    bpy.ops.lamp.create_armature()
    bpy.ops.object.mode_set(mode="EDIT")
    assert not bpy.ops.lamp.create_armature.poll()
    bpy.ops.object.mode_set(mode="OBJECT")
    assert skeleton_data.NUM_JOINTS == len(bpy.context.active_object.data.bones)


def test_create_armature_puts_it_at_the_3d_cursor_with_a_mannequin(bpy):
    bpy.context.scene.cursor.location = (1.5, 2.0, 0.0)
    assert bpy.ops.lamp.create_armature() == {"FINISHED"}
    obj = bpy.context.active_object
    np.testing.assert_allclose(np.array(obj.location), [1.5, 2.0, 0.0], atol=1e-6)
    assert [c.type for c in obj.children] == ["MESH"] and obj.children[0].modifiers[0].object == obj
