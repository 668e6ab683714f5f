"""The rig in real Blender (bpy module): armature building, keys, reading actions back, other rigs."""

from pathlib import Path

import numpy as np
import pytest

from backend.motion.synthetic import random_motion
from lamp_blender import retarget, skeleton_data

from .blender_rigs import (
    build_armature,
    build_legacy_smpl_armature,
    generated_like_motion,
    humanoid_heads,
    legacy_rest_offsets,
    rig_skeleton,
)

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
    """Rewritten for issue 38 (it asserted identity rests, every bone +Y with roll 0, before): the
    bones run along the limbs, their rest frames are retarget.smpl_rig_rest's."""
    obj = rig.create_smpl_armature(bpy.context)
    assert sorted(b.name for b in obj.data.bones) == sorted(skeleton_data.JOINT_NAMES)
    bones = [obj.data.bones[name] for name in skeleton_data.JOINT_NAMES]
    expected, _ = retarget.smpl_rig_rest()
    for joint, bone in enumerate(bones):
        parent = skeleton_data.PARENTS[joint]
        assert (bone.parent.name if bone.parent else None) == (
            skeleton_data.JOINT_NAMES[parent] if parent >= 0 else None
        )
        np.testing.assert_allclose(np.array(bone.matrix_local), expected.rest[joint], atol=1e-6)
    heads = np.array([b.head_local for b in bones])
    np.testing.assert_allclose(heads, retarget.smpl_rest_heads(), atol=1e-6)
    assert heads[:, 2].min() == pytest.approx(0.0, abs=1e-6)  # Z-up, feet on the floor
    assert heads[1, 0] > 0  # left hip on +X, the character facing -Y like Blender's front view
    assert bpy.context.view_layer.objects.active == obj and obj.mode == "OBJECT"
    assert all(pb.rotation_mode == "QUATERNION" for pb in obj.pose.bones)


def test_bones_point_along_the_limbs(bpy, rig):
    """Each bone's head-to-tail direction is the direction from its joint to its child joint in the
    rest skeleton (to 1e-4); a bone whose child is its only one is connected to it; a leaf carries on
    along its parent bone."""
    obj = rig.create_smpl_armature(bpy.context, mannequin=False)
    rest_joints = retarget.smpl_rest_heads()
    children = retarget.children_of(skeleton_data.PARENTS)
    spine = {"Pelvis": "Spine1", "Spine3": "Neck"}
    for joint, name in enumerate(skeleton_data.JOINT_NAMES):
        bone = obj.data.bones[name]
        direction = np.array(bone.tail_local) - np.array(bone.head_local)
        direction /= np.linalg.norm(direction)
        kids = [skeleton_data.JOINT_NAMES[c] for c in children[joint]]
        if kids:
            child = spine.get(name, kids[0])
            assert len(kids) == 1 or name in spine
            expected = rest_joints[skeleton_data.JOINT_NAMES.index(child)] - rest_joints[joint]
            np.testing.assert_allclose(direction, expected / np.linalg.norm(expected), atol=1e-4)
            assert (
                np.linalg.norm(np.array(bone.tail_local) - rest_joints[skeleton_data.JOINT_NAMES.index(child)]) < 1e-5
            )
            assert obj.data.bones[child].use_connect
        else:
            parent = obj.data.bones[name].parent
            parent_direction = np.array(parent.tail_local) - np.array(parent.head_local)
            parent_direction /= np.linalg.norm(parent_direction)
            if name.endswith("Foot"):  # the toes lie level
                assert abs(direction[2]) < 1e-6 and direction[1] < -0.99
            else:  # head top, fingertips
                np.testing.assert_allclose(direction, parent_direction, atol=1e-4)
            assert 0.05 < bone.length < 0.2
    assert {b.name for b in obj.data.bones if not b.use_connect} == {"Pelvis", "L_Hip", "R_Hip", "L_Collar", "R_Collar"}


def test_pose_mode_x_mirror_poses_the_other_side_as_its_mirror_image(bpy, rig):
    """Copy Pose and Paste Flipped (what X-axis mirror does) put the mirror image of a pose of the
    left side on the right: every right bone's direction is the mirrored left one's (rest and posed)."""
    obj = rig.create_smpl_armature(bpy.context, mannequin=False)
    assert bpy.utils.flip_name("L_Wrist") == "R_Wrist"  # Blender pairs the bones by these names
    rng = np.random.default_rng(0)
    bpy.ops.object.mode_set(mode="POSE")
    for pose_bone in obj.pose.bones:
        pose_bone.rotation_quaternion = (1.0, 0.0, 0.0, 0.0)
        selectable = pose_bone if "select" in pose_bone.bl_rna.properties else pose_bone.bone  # 5.0 / 4.2
        selectable.select = pose_bone.name.startswith("L_")
    for name in ("L_Hip", "L_Knee", "L_Ankle", "L_Collar", "L_Shoulder", "L_Elbow", "L_Wrist"):
        q = rng.normal(size=4) * np.array([1.0, 0.4, 0.4, 0.4]) + np.array([2.0, 0, 0, 0])
        obj.pose.bones[name].rotation_quaternion = tuple(q / np.linalg.norm(q))
    bpy.ops.pose.copy()
    bpy.ops.pose.paste(flipped=True)
    bpy.ops.object.mode_set(mode="OBJECT")
    bpy.context.view_layer.update()
    mirror = np.array([-1.0, 1.0, 1.0])
    moved = 0.0
    for name in skeleton_data.JOINT_NAMES:
        if not name.startswith("L_"):
            continue
        left, right = obj.pose.bones[name], obj.pose.bones["R" + name[1:]]
        left_direction = np.array(left.tail) - np.array(left.head)
        right_direction = np.array(right.tail) - np.array(right.head)
        np.testing.assert_allclose(
            right_direction / np.linalg.norm(right_direction),
            mirror * left_direction / np.linalg.norm(left_direction),
            atol=1e-5,
        )
        np.testing.assert_allclose(
            np.array(right.matrix)[:3, :3], np.diag(mirror) @ np.array(left.matrix)[:3, :3] @ np.diag(mirror), atol=1e-5
        )
        moved = max(
            moved, float(np.abs(np.array(left.matrix)[:3, :3] - np.array(left.bone.matrix_local)[:3, :3]).max())
        )
    assert moved > 0.3  # the pose was far from the rest


def _world_heads(bpy, obj):
    """(22, 3) world-space heads of the SMPL bones in the evaluated pose."""
    evaluated = obj.evaluated_get(bpy.context.evaluated_depsgraph_get())
    matrix = np.array(evaluated.matrix_world)
    heads = np.array([evaluated.pose.bones[n].head for n in skeleton_data.JOINT_NAMES])
    return heads @ matrix[:3, :3].T + matrix[:3, 3]


def _parent_to_bone(bpy, mesh_obj, armature_obj, bone_name):
    """Ctrl+P > Bone as a user does it: the mesh selected, the armature active with the bone active."""
    for other in bpy.context.view_layer.objects:
        other.select_set(False)
    mesh_obj.select_set(True)
    armature_obj.select_set(True)
    bpy.context.view_layer.objects.active = armature_obj
    armature_obj.data.bones.active = armature_obj.data.bones[bone_name]
    assert bpy.ops.object.parent_set(type="BONE") == {"FINISHED"}
    assert mesh_obj.parent == armature_obj and mesh_obj.parent_bone == bone_name


@pytest.mark.parametrize("seed", [1, 2])
def test_a_mesh_parented_to_the_left_wrist_bone_follows_the_left_wrist_joint(bpy, rig, seed):
    """A prop placed on the left wrist joint and parented to the L_Wrist bone stays on the wrist joint
    of a generated-like motion to 1 cm in every frame; one parented with no offset sits at the bone's
    tail, the fingertips: on along the forearm, 16 cm past the wrist."""
    obj = rig.create_smpl_armature(bpy.context, mannequin=False)
    joints = generated_like_motion(80, seed=seed)
    wrist, elbow = skeleton_data.JOINT_NAMES.index("L_Wrist"), skeleton_data.JOINT_NAMES.index("L_Elbow")
    cube = bpy.data.meshes.new("watch")
    corners = [(x, y, z) for x in (-0.02, 0.02) for y in (-0.02, 0.02) for z in (-0.02, 0.02)]
    cube.from_pydata(corners, [], [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)])
    watch = bpy.data.objects.new("watch", cube)
    bpy.context.scene.collection.objects.link(watch)
    watch.location = tuple(_world_heads(bpy, obj)[wrist])  # a 4 cm cube centred on the wrist joint
    bpy.context.view_layer.update()
    _parent_to_bone(bpy, watch, obj, "L_Wrist")
    ring = bpy.data.objects.new("ring", bpy.data.meshes.new("ring"))
    bpy.context.scene.collection.objects.link(ring)
    ring.parent, ring.parent_type, ring.parent_bone = obj, "BONE", "L_Wrist"  # no inverse: at the tail
    rig.write_action(obj, joints, "generated")
    motion = retarget.z_up_from_y_up(joints)
    errors, tail_errors = [], []
    for frame in range(len(joints)):
        bpy.context.scene.frame_set(1 + frame)
        centre = np.mean([watch.matrix_world @ v.co for v in cube.vertices], axis=0)
        errors.append(np.linalg.norm(centre - motion[frame, wrist]))
        forearm = motion[frame, wrist] - motion[frame, elbow]
        fingertips = motion[frame, wrist] + forearm / np.linalg.norm(forearm) * obj.data.bones["L_Wrist"].length
        tail_errors.append(np.linalg.norm(np.array(ring.matrix_world.translation) - fingertips))
    assert max(errors) < 0.01
    assert max(tail_errors) < 0.01
    assert np.linalg.norm(motion[:, wrist] - motion[0, wrist], axis=-1).max() > 0.2  # the wrist travelled


def test_an_action_of_the_earlier_rig_still_plays_and_reads_back_the_same(bpy, rig, tmp_path):
    """An armature made by an earlier version (bones +Y, roll 0, the schematic rest) with an action
    keyed then: saved and reopened it plays as it did (Blender's evaluation is the motion) and reads
    back the same joints, so captions and search see the same motion; the same motion keyed on the
    new rig reads back the same too. A new armature beside it changes nothing of it."""
    from lamp_blender import motions

    old = build_legacy_smpl_armature(bpy.context)
    assert all(np.allclose(np.array(b.matrix_local)[:3, :3], np.eye(3)) for b in old.data.bones)
    joints = random_motion(rig_skeleton(legacy_rest_offsets()), 60, seed=11, joint_amplitude=0.7)  # rigid on it
    rig.write_action(old, joints, "made before")
    path = tmp_path / "earlier.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(path))
    bpy.ops.wm.open_mainfile(filepath=str(path))
    old = bpy.data.objects["LaMP_SMPL"]
    action = bpy.data.actions["made before"]
    new = rig.create_smpl_armature(bpy.context)
    assert new.name != old.name
    read = rig.read_joints(old, action)
    np.testing.assert_allclose(read, rig.read_joints(old, action, use_depsgraph=True), atol=1e-5)
    for frame in (1, 20, 60):  # what the viewport plays
        bpy.context.scene.frame_set(frame)
        np.testing.assert_allclose(_world_heads(bpy, old), retarget.z_up_from_y_up(read[frame - 1]), atol=1e-5)
    keyed_on_new = rig.create_smpl_armature(bpy.context, offsets=legacy_rest_offsets(), mannequin=False)
    rig.write_action(keyed_on_new, joints, "made now")
    np.testing.assert_allclose(
        motions.action_joints(old, action), motions.action_joints(keyed_on_new, bpy.data.actions["made now"]), atol=1e-5
    )
    assert np.abs(read - joints).max() < 1e-5


def test_a_new_armature_stands_at_the_3d_cursor_and_its_motion_plays_there(bpy, rig):
    """The armature goes at the 3D cursor; a motion plays from where the armature stands, and reads
    back as it was given wherever the armature is (captions and search ignore where a motion is)."""
    cursor = np.array([2.5, -1.0, 0.5])
    bpy.context.scene.cursor.location = tuple(cursor)
    obj = rig.create_smpl_armature(bpy.context)
    np.testing.assert_allclose(np.array(obj.location), cursor, atol=1e-6)
    body = obj.children[0]
    bpy.context.view_layer.update()
    low = np.min([body.matrix_world @ v.co for v in body.data.vertices], axis=0)
    assert low[2] == pytest.approx(cursor[2], abs=0.05)  # the mannequin stands on the cursor
    joints = random_motion(rig_skeleton(), 40, seed=3)
    rig.write_action(obj, joints, "here")
    for frame in (1, 40):
        bpy.context.scene.frame_set(frame)
        np.testing.assert_allclose(
            _world_heads(bpy, obj), retarget.z_up_from_y_up(joints[frame - 1]) + cursor, atol=1e-5
        )
    np.testing.assert_allclose(rig.read_joints(obj), joints, atol=1e-5)
    obj.location = (-4.0, 3.0, 0.0)  # moved afterwards: the action moves with it, reads the same
    bpy.context.view_layer.update()
    np.testing.assert_allclose(rig.read_joints(obj), joints, atol=1e-5)
    np.testing.assert_allclose(rig.read_joints(obj, use_depsgraph=True), joints, atol=1e-5)


def test_bvh_and_fbx_exports_follow_the_new_rest(bpy, rig, tmp_path):
    """Blender's BVH and FBX exporters, called as the batch calls them, write the motion: the BVH read
    back by the backend's BVH reader, the FBX imported into Blender and read back, are the keyed
    joints."""
    import addon_utils

    from backend.motion.bvh_read import read_bvh, smpl_joints

    for module in ("io_anim_bvh", "io_scene_fbx"):
        if module not in bpy.context.preferences.addons:
            addon_utils.enable(module, default_set=True)
    obj = rig.create_smpl_armature(bpy.context)
    joints = random_motion(rig_skeleton(), 30, seed=4, joint_amplitude=0.7)
    action = rig.write_action(obj, joints, "exported")
    rig.set_scene_rate(bpy.context.scene, len(joints))
    first, last = (int(round(f)) for f in action.frame_range)
    bpy.ops.export_anim.bvh(
        filepath=str(tmp_path / "exported.bvh"),
        frame_start=first,
        frame_end=last,
        rotate_mode="NATIVE",
        root_transform_only=True,
    )
    clip = read_bvh(tmp_path / "exported.bvh", unit="m", up="z")
    assert clip.fps == pytest.approx(20.0)
    np.testing.assert_allclose(smpl_joints(clip), joints, atol=1e-4)

    for other in bpy.context.view_layer.objects:
        other.select_set(other == obj)
    bpy.ops.export_scene.fbx(
        filepath=str(tmp_path / "exported.fbx"),
        use_selection=True,
        object_types={"ARMATURE"},
        add_leaf_bones=False,
        bake_anim=True,
        bake_anim_use_all_actions=False,
        bake_anim_use_nla_strips=False,
    )
    bpy.ops.wm.read_homefile(use_empty=True)
    rig.set_scene_rate(bpy.context.scene, len(joints))
    bpy.ops.import_scene.fbx(filepath=str(tmp_path / "exported.fbx"))
    imported = [o for o in bpy.data.objects if o.type == "ARMATURE"]
    assert len(imported) == 1
    np.testing.assert_allclose(rig.read_joints(imported[0], use_depsgraph=True), joints, atol=1e-4)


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
        ends.append(vertices[1 : 1 + count] @ matrix[:3, :3].T + matrix[:3, 3])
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


def test_deleting_the_armature_removes_its_shapes_and_mannequin(bpy, rig):
    obj = rig.create_smpl_armature(bpy.context)
    assert len(bpy.data.objects) == 24 and len(bpy.data.meshes) == 23 and len(bpy.data.materials) == 1
    rig.delete_armature(obj)
    assert len(bpy.data.objects) == 0 and len(bpy.data.meshes) == 0 and len(bpy.data.armatures) == 0
    assert len(bpy.data.materials) == 0
    bare = rig.create_smpl_armature(bpy.context, mannequin=False)
    assert len(bpy.data.objects) == 23 and len(bpy.data.meshes) == 22
    rig.delete_armature(bare)
    assert len(bpy.data.objects) == 0 and len(bpy.data.meshes) == 0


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
