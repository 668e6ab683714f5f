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
