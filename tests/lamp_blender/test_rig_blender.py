"""The rig in real Blender (bpy module): armature building, keys, reading actions back, other rigs."""

from pathlib import Path

import numpy as np
import pytest

from backend.motion.synthetic import random_motion
from lamp_blender import retarget, skeleton_data

from .blender_rigs import build_armature, humanoid_heads

DATA = Path(__file__).resolve().parents[2] / ".." / "shared" / "data"


@pytest.fixture
def rig(bpy):
    from lamp_blender import rig

    return rig


def _directions(joints):
    parents = list(skeleton_data.PARENTS[1:])
    d = joints[:, 1:] - joints[:, parents]
    return d / np.linalg.norm(d, axis=-1, keepdims=True)


def _angles(a, b):
    return np.degrees(np.arccos(np.clip(np.sum(_directions(a) * _directions(b), axis=-1), -1, 1)))


def test_created_armature_is_smpl_style(bpy, rig):
    obj = rig.create_smpl_armature(bpy.context)
    assert sorted(b.name for b in obj.data.bones) == sorted(skeleton_data.JOINT_NAMES)
    bones = [obj.data.bones[name] for name in skeleton_data.JOINT_NAMES]
    for joint, bone in enumerate(bones):
        parent = skeleton_data.PARENTS[joint]
        assert (bone.parent.name if bone.parent else None) == (skeleton_data.JOINT_NAMES[parent] if parent >= 0 else None)
        np.testing.assert_allclose(np.array(bone.matrix_local)[:3, :3], np.eye(3), atol=1e-6)  # +Y, roll 0
    heads = np.array([b.head_local for b in bones])
    np.testing.assert_allclose(heads, retarget.smpl_rest_heads(), atol=1e-6)
    assert heads[:, 2].min() == pytest.approx(0.0, abs=1e-6)  # Z-up, feet on the floor
    assert heads[1, 0] > 0  # left hip on +X, the character facing -Y like Blender's front view
    assert bpy.context.view_layer.objects.active == obj and obj.mode == "OBJECT"


def test_written_action_reads_back_the_same_joints(bpy, rig):
    from lamp_blender import action_compat

    obj = rig.create_smpl_armature(bpy.context, offsets=skeleton_data.rest_offsets())
    joints = random_motion("t2m", 50, seed=3, joint_amplitude=0.7)
    action = rig.write_action(obj, joints, "walk")
    assert action.use_fake_user and action_compat.active_action(obj) == action
    curves = action_compat.fcurves(action, obj)
    assert len(curves) == 22 * 4 + 3
    assert all(len(c.keyframe_points) == 50 for c in curves)
    assert tuple(action.frame_range) == (1.0, 50.0)
    back = rig.read_joints(obj)
    assert np.abs(back - joints).max() < 1e-5
    evaluated = rig.read_joints(obj, use_depsgraph=True)  # Blender's own evaluation agrees
    assert np.abs(evaluated - joints).max() < 1e-5


def test_real_humanml3d_clip_through_blender(bpy, rig):
    path = DATA / "humanml3d_ref" / "new_joints" / "012314.npy"
    if not path.is_file():
        pytest.skip(f"reference data absent: {path}")
    joints = np.load(path)
    obj = rig.create_smpl_armature(bpy.context)
    rig.write_action(obj, joints, "serve")
    assert np.abs(rig.read_joints(obj) - joints).max() < 1e-5


def test_real_cmu_clip_through_blender(bpy, rig):
    path = DATA / "cmu_kit14" / "new_joints" / "CMU_07_03.npy"
    if not path.is_file():
        pytest.skip(f"reference data absent: {path}")
    joints = np.load(path)
    obj = rig.create_smpl_armature(bpy.context)
    rig.write_action(obj, joints, "walk")
    assert np.linalg.norm(rig.read_joints(obj) - joints, axis=-1).mean() < 0.02


def test_actions_survive_save_and_reload(bpy, rig, tmp_path):
    obj = rig.create_smpl_armature(bpy.context, offsets=skeleton_data.rest_offsets())
    first = random_motion("t2m", 30, seed=1)
    second = random_motion("t2m", 40, seed=2)
    rig.write_action(obj, first, "first", assign=False)
    rig.write_action(obj, second, "second")
    name = obj.name
    path = tmp_path / "saved.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(path))
    bpy.ops.wm.read_homefile(use_empty=True)
    bpy.ops.wm.open_mainfile(filepath=str(path))
    obj = bpy.data.objects[name]
    assert {"first", "second"} <= set(bpy.data.actions.keys())
    assert np.abs(rig.read_joints(obj, bpy.data.actions["first"]) - first).max() < 1e-5
    assert np.abs(rig.read_joints(obj) - second).max() < 1e-5


@pytest.mark.parametrize(
    "scheme, unit_scale, a_pose", [("mixamo", 0.01, 35.0), ("rigify", 1.0, 10.0)], ids=["mixamo-cm", "rigify"]
)
def test_other_rigs_follow_the_motion(bpy, rig, scheme, unit_scale, a_pose):
    heads = humanoid_heads(seed=7, a_pose_degrees=a_pose) * 1.2  # a taller character
    obj = build_armature(bpy.context, scheme, heads, seed=8, unit_scale=unit_scale)
    rests = np.array([np.array(b.matrix_local)[:3, :3] for b in obj.data.bones])
    assert np.abs(rests - np.eye(3)).max() > 0.5  # rest orientations far from identity
    joints = random_motion("t2m", 40, seed=9, joint_amplitude=0.7)
    rig.write_action(obj, joints, f"{scheme}_motion")
    back = rig.read_joints(obj)
    assert _angles(back, joints).max() < 5.0
    # the numpy forward kinematics agrees with Blender's evaluated pose on this rig
    assert np.abs(rig.read_joints(obj, use_depsgraph=True) - back).max() < 1e-4
    # the root travels scaled by the rig's leg length over the t2m one, so the feet stay near the floor
    rest = rig.rig_rest(obj)
    ratio = retarget.leg_length_ratio(rest, [rest.index(n) for n in rig.humanoid_bone_map(obj).bones])
    assert ratio > 1.1
    np.testing.assert_allclose(back[:, 0], joints[:, 0] * ratio, atol=1e-5)


def test_reading_a_rig_with_constraints_uses_blender_evaluation(bpy, rig):
    heads = humanoid_heads(seed=1)
    obj = build_armature(bpy.context, "mixamo", heads, seed=2)
    joints = random_motion("t2m", 20, seed=4)
    rig.write_action(obj, joints, "m")
    free = rig.read_joints(obj)
    # a constraint that holds the left forearm at its rest rotation: only the evaluated pose knows it
    constraint = obj.pose.bones["mixamorig:LeftForeArm"].constraints.new("LIMIT_ROTATION")
    constraint.use_limit_x = constraint.use_limit_y = constraint.use_limit_z = True
    constrained = rig.read_joints(obj)
    wrist = skeleton_data.JOINT_NAMES.index("L_Wrist")
    assert np.linalg.norm(constrained[:, wrist] - free[:, wrist], axis=-1).max() > 0.01
    others = [j for j in range(22) if j != wrist]
    assert np.abs(constrained[:, others] - free[:, others]).max() < 1e-4
    assert np.abs(rig.read_joints(obj, use_depsgraph=False) - free).max() < 1e-6


def test_non_humanoid_and_wrong_input_raise_rig_errors(bpy, rig):
    arm = bpy.data.armatures.new("tail")
    obj = bpy.data.objects.new("tail", arm)
    bpy.context.scene.collection.objects.link(obj)
    with pytest.raises(rig.RigError, match="not a humanoid"):
        rig.write_action(obj, np.zeros((5, 22, 3)), "x")
    smpl = rig.create_smpl_armature(bpy.context)
    with pytest.raises(rig.RigError, match="shape"):
        rig.write_action(smpl, np.zeros((5, 21, 3)), "x")
    with pytest.raises(rig.RigError, match="NaN"):
        rig.write_action(smpl, np.full((5, 22, 3), np.nan), "x")
    with pytest.raises(rig.RigError, match="no action"):
        rig.read_joints(smpl)
    assert len(bpy.data.actions) == 0


def _posed_heads_and_shape_ends(bpy, obj):
    """Armature-space (heads (22, 3), [per bone: the shape's stick ends (K, 3)]) of the evaluated pose."""
    from lamp_blender.bone_shapes import stick_ends

    evaluated = obj.evaluated_get(bpy.context.evaluated_depsgraph_get())
    heads, ends = [], []
    for joint, name in enumerate(skeleton_data.JOINT_NAMES):
        pose_bone = evaluated.pose.bones[name]
        matrix = np.array(pose_bone.matrix)
        vertices = np.array([v.co for v in pose_bone.custom_shape.data.vertices])
        count = len(stick_ends(np.zeros((22, 3)) + np.arange(22)[:, None], skeleton_data.PARENTS, joint))
        ends.append(vertices[1:1 + count] @ matrix[:3, :3].T + matrix[:3, 3])
        heads.append(np.array(pose_bone.head))
    return np.array(heads), ends


def test_the_armature_is_drawn_as_a_skeleton_whose_lines_meet_the_joints_in_every_pose(bpy, rig, tmp_path):
    obj = rig.create_smpl_armature(bpy.context)
    children = retarget.children_of(skeleton_data.PARENTS)
    shapes = [obj.pose.bones[n].custom_shape for n in skeleton_data.JOINT_NAMES]
    assert all(s is not None and s.type == "MESH" and not s.users_collection for s in shapes)  # in no collection
    assert not any(pb.use_custom_shape_bone_size for pb in obj.pose.bones)
    assert all(len(s.data.polygons) == 0 and len(s.data.edges) >= 13 for s in shapes)  # wire: sticks + marker

    rest_heads, rest_ends = _posed_heads_and_shape_ends(bpy, obj)
    for joint, ends in enumerate(rest_ends):
        if children[joint]:
            np.testing.assert_allclose(ends, rest_heads[children[joint]], atol=1e-5)
    joints = random_motion("t2m", 12, seed=5, joint_amplitude=0.8)
    rig.write_action(obj, joints, "moving")
    for frame in (1, 6, 12):
        bpy.context.scene.frame_set(frame)
        heads, ends = _posed_heads_and_shape_ends(bpy, obj)
        assert np.abs(heads - rest_heads).max() > 0.05  # it moved
        for joint, joint_ends in enumerate(ends):
            if children[joint]:  # every line ends on its child's posed head
                np.testing.assert_allclose(joint_ends, heads[children[joint]], atol=1e-4)
            else:  # end sticks keep their length and carry on along the limb
                parent = skeleton_data.PARENTS[joint]
                limb = heads[joint] - heads[parent]
                stick = joint_ends[0] - heads[joint]
                assert np.dot(limb, stick) / (np.linalg.norm(limb) * np.linalg.norm(stick)) > 0.999

    before = rig.read_joints(obj)
    path = tmp_path / "shapes.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(path))
    bpy.ops.wm.open_mainfile(filepath=str(path))
    reopened = bpy.data.objects[rig.ARMATURE_NAME]
    assert all(reopened.pose.bones[n].custom_shape is not None for n in skeleton_data.JOINT_NAMES)  # saved with it
    assert np.abs(rig.read_joints(reopened) - before).max() < 1e-6


def test_deleting_the_armature_removes_its_shapes(bpy, rig):
    obj = rig.create_smpl_armature(bpy.context)
    assert len(bpy.data.objects) == 23 and len(bpy.data.meshes) == 22
    rig.delete_armature(obj)
    assert len(bpy.data.objects) == 0 and len(bpy.data.meshes) == 0 and len(bpy.data.armatures) == 0


@pytest.mark.parametrize("mode", ["XYZ", "ZXY", "AXIS_ANGLE"])
def test_a_rig_keyed_in_another_rotation_mode_keeps_it_and_its_other_actions(bpy, rig, mode):
    from lamp_blender import action_compat

    heads = humanoid_heads(seed=1)
    obj = build_armature(bpy.context, "mixamo", heads, seed=2)
    own = random_motion("t2m", 20, seed=5, joint_amplitude=0.6)
    in_quaternions = rig.read_joints(obj, rig.write_action(obj, own, "quaternion keys"))  # the rig's proportions
    for pose_bone in obj.pose.bones:
        pose_bone.rotation_mode = mode
    theirs = random_motion("t2m", 20, seed=6, joint_amplitude=0.6)
    existing = rig.write_action(obj, theirs, "the rig's own action")
    before = rig.read_joints(obj, existing)
    mine = rig.write_action(obj, own, "written in the rig's mode")
    assert {pb.rotation_mode for pb in obj.pose.bones} == {mode}  # not switched to quaternions
    kinds = {c.data_path.rsplit(".", 1)[1] for c in action_compat.fcurves(mine, obj)}
    assert kinds == {"rotation_axis_angle" if mode == "AXIS_ANGLE" else "rotation_euler", "location"}
    for use_depsgraph in (False, True):
        assert np.abs(rig.read_joints(obj, mine, use_depsgraph=use_depsgraph) - in_quaternions).max() < 1e-4
    assert np.abs(rig.read_joints(obj, existing) - before).max() < 1e-9  # still plays as it did


def test_actions_keyed_at_other_rates_are_read_at_20_fps(bpy, rig):
    obj = rig.create_smpl_armature(bpy.context, offsets=skeleton_data.rest_offsets())
    joints = random_motion("t2m", 41, seed=3, joint_amplitude=0.7)
    at_20 = rig.write_action(obj, joints, "twenty")
    slow = rig.write_action(obj, joints, "keyed as if 40 fps")
    del slow["lamp_fps"]  # written by hand: the scene says how fast it plays
    scene = bpy.context.scene
    scene.render.fps, scene.render.fps_base = 40, 1.0
    read = rig.read_joints(obj, slow)  # 41 frames at 40 fps = 1 s = 21 frames at 20 fps
    assert read.shape == (21, 22, 3)
    np.testing.assert_allclose(read, joints[::2], atol=1e-5)
    scene.render.fps = 10  # 41 frames at 10 fps = 4 s: every half frame, read by evaluating the curves
    halves = rig.read_joints(obj, slow, max_frames=30)
    assert halves.shape == (30, 22, 3)
    np.testing.assert_allclose(halves[::2], joints[:15], atol=1e-5)
    np.testing.assert_allclose(rig.read_joints(obj, slow, use_depsgraph=True, max_frames=30), halves, atol=1e-4)
    assert rig.read_joints(obj, at_20).shape == (41, 22, 3)  # LaMP's own actions say they are 20 fps
    scene.render.fps = 20


def test_an_action_that_animates_no_bone_is_refused(bpy, rig):
    from lamp_blender import action_compat

    obj = rig.create_smpl_armature(bpy.context)
    camera_action = action_compat.new_action("camera move", obj.name)
    curves = action_compat.new_fcurves(camera_action, [("location", axis, "Object Transforms") for axis in range(3)])
    for curve in curves:
        curve.keyframe_points.insert(1, 0.0)
        curve.keyframe_points.insert(30, 2.0)
    with pytest.raises(rig.RigError, match="animates no bone"):
        rig.read_joints(obj, camera_action)


def test_a_rig_whose_mapped_bones_follow_constraints_is_refused_before_any_key(bpy, rig):
    """A generated Rigify rig: its DEF- bones copy the transforms of other bones, so keys on them
    would do nothing. Refused with the reason, nothing written."""
    heads = humanoid_heads(seed=1)
    obj = build_armature(bpy.context, "mixamo", heads, seed=2)
    driver_bone = obj.pose.bones["mixamorig:Spine"]
    for name in ("mixamorig:LeftArm", "mixamorig:LeftForeArm"):
        constraint = obj.pose.bones[name].constraints.new("COPY_TRANSFORMS")
        constraint.target, constraint.subtarget = obj, driver_bone.name
    actions = len(bpy.data.actions)
    with pytest.raises(rig.RigError, match="constraints drive 2 of the bones.*LeftArm"):
        rig.write_action(obj, random_motion("t2m", 20, seed=4), "refused")
    assert len(bpy.data.actions) == actions
    obj.pose.bones["mixamorig:LeftArm"].constraints[0].enabled = False
    obj.pose.bones["mixamorig:LeftForeArm"].constraints[0].influence = 0.0
    rig.write_action(obj, random_motion("t2m", 20, seed=4), "allowed")  # switched off: keys count again


def test_axis_angle_keys_interpolate_through_a_full_turn_and_a_zero_rotation(bpy, rig):
    angles = np.concatenate([np.linspace(0.0, 1.94 * np.pi, 40), np.linspace(1.94 * np.pi, 0.0, 40)])
    axis = np.array([0.3, -0.2, 0.93]) / np.linalg.norm([0.3, -0.2, 0.93])
    quaternions = np.concatenate([np.cos(angles / 2)[:, None], np.sin(angles / 2)[:, None] * axis], axis=1)
    keys = rig._continuous_axis_angles(quaternions)
    assert np.abs(np.diff(keys[:, 0])).max() < 0.2  # no jump of the angle (the naive one flips at 180 degrees)
    assert np.abs(np.diff(keys[:, 1:], axis=0)).max() < 1e-6  # one axis throughout, kept through the zero rotation
    back = np.concatenate([np.cos(keys[:, :1] / 2), np.sin(keys[:, :1] / 2) * keys[:, 1:]], axis=1)
    same = np.minimum(np.abs(back - quaternions).max(axis=1), np.abs(back + quaternions).max(axis=1))
    assert same.max() < 1e-9  # each key is the frame's rotation
