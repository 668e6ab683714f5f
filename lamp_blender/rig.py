"""The Blender side of the rig: build lamp_blender's SMPL-style armature, write joint motion onto any
humanoid armature as an action, and read an action back as joints.

The maths lives in retarget.py / armature_math.py (numpy); this module only moves arrays in and out of
Blender, with bulk `foreach_get` / `foreach_set` and no per-frame Python loop over Blender calls
(except reading a rig whose bones have constraints, which needs the depsgraph).
"""

from __future__ import annotations

import re

import bpy
import numpy as np

from . import action_compat, bone_shapes, retarget, skeleton_data
from .armature_math import (
    RigRest,
    basis_matrices,
    matrix_from_axis_angle,
    matrix_from_euler,
    matrix_from_quaternion,
    pose_matrices,
)
from .bone_maps import BoneMap, NotHumanoidError, resolve_bone_map

ARMATURE_NAME = "LaMP_SMPL"
SHAPE_PREFIX = "WGT-"  # the custom shape objects' names (Rigify's convention): WGT-<armature>.<bone>
SHAPE_WIRE_WIDTH = 2.0  # Blender 4.2+ draws custom shape wires this thick
# A rig whose legs are within this fraction of the t2m skeleton's is driven as t2m-proportioned
SAME_PROPORTIONS = 0.03
_BONE_PATH = re.compile(r'^pose\.bones\["((?:[^"\\]|\\.)*)"\]\.(\w+)$')
_CHANNEL_SIZES = {"location": 3, "rotation_quaternion": 4, "rotation_euler": 3, "rotation_axis_angle": 4, "scale": 3}
_CHANNEL_DEFAULTS = {
    "location": (0.0, 0.0, 0.0),
    "rotation_quaternion": (1.0, 0.0, 0.0, 0.0),
    "rotation_euler": (0.0, 0.0, 0.0),
    "rotation_axis_angle": (0.0, 0.0, 1.0, 0.0),
    "scale": (1.0, 1.0, 1.0),
}


class RigError(ValueError):
    """A rig or action lamp_blender cannot work with (message says why)."""


def create_smpl_armature(context, name: str = ARMATURE_NAME, offsets: np.ndarray | None = None, mannequin: bool = True):
    """A new SMPL-style armature object at the 3D cursor, active and selected: 22 bones named as SMPL's
    joints, each from its rest joint to its child (retarget.smpl_bone_layout: the spine chain, neck to
    head, collars to shoulders, feet to the balls, leaves on along their limb; Z axes to the front,
    mirrored left and right), in a T-pose of the t2m skeleton's proportions (Z-up, metres, feet on
    the floor), drawn as a stick figure (bone_shapes), with a mannequin body skinned to it unless
    mannequin=False (mannequin.add_mannequin). offsets: Y-up rest offsets (default the rig's own)."""
    heads = retarget.smpl_rest_heads(offsets)
    tails, z_axes = retarget.smpl_bone_layout(heads)
    targets = retarget.smpl_bone_targets()
    armature = bpy.data.armatures.new(name)
    obj = bpy.data.objects.new(name, armature)
    obj.location = tuple(context.scene.cursor.location)
    context.scene.collection.objects.link(obj)
    for other in context.view_layer.objects:
        if other is not None:  # None: an object just removed, until the view layer updates
            other.select_set(False)
    context.view_layer.objects.active = obj  # mode_set in background needs the object active
    obj.select_set(True)
    bpy.ops.object.mode_set(mode="EDIT")
    try:
        edit_bones = armature.edit_bones
        for joint, joint_name in enumerate(skeleton_data.JOINT_NAMES):
            bone = edit_bones.new(joint_name)
            bone.head = tuple(heads[joint])
            bone.tail = tuple(tails[joint])
            bone.align_roll(tuple(z_axes[joint]))
            parent = skeleton_data.PARENTS[joint]
            if parent >= 0:
                bone.parent = edit_bones[skeleton_data.JOINT_NAMES[parent]]
                bone.use_connect = targets[parent] == joint  # the parent's tail is this head
    finally:
        bpy.ops.object.mode_set(mode="OBJECT")
    for pose_bone in obj.pose.bones:
        pose_bone.rotation_mode = "QUATERNION"
    add_stick_shapes(obj)
    if mannequin:
        from . import mannequin as mannequin_body

        mannequin_body.add_mannequin(context, obj)
    return obj


def add_stick_shapes(obj) -> None:
    """Custom shapes that draw the SMPL-style armature `obj` as a skeleton: lines from each joint to its
    children and a marker per joint (bone_shapes). The shape objects are in no collection (only the
    bones use them), so they neither clutter the scene nor get exported; the bone matrices, and with
    them the retargeting, stay as they are."""
    rest = rig_rest(obj)
    names = skeleton_data.JOINT_NAMES
    heads = rest.rest[[rest.index(name) for name in names], :3, 3]
    obj.data.display_type = "STICK"  # what edit mode shows (custom shapes are for object and pose mode)
    for joint, name in enumerate(names):
        rotation = rest.rest[rest.index(name), :3, :3]
        vertices, edges = bone_shapes.stick_shape(heads, skeleton_data.PARENTS, joint, rotation)
        mesh = bpy.data.meshes.new(f"{SHAPE_PREFIX}{obj.name}.{name}")
        mesh.from_pydata(vertices.tolist(), edges, [])
        mesh.update()
        pose_bone = obj.pose.bones[name]
        pose_bone.custom_shape = bpy.data.objects.new(mesh.name, mesh)
        pose_bone.use_custom_shape_bone_size = False  # the shape is in metres, not bone lengths
        if hasattr(pose_bone, "custom_shape_wire_width"):  # Blender 4.2+
            pose_bone.custom_shape_wire_width = SHAPE_WIRE_WIDTH
    obj.show_in_front = True


def delete_armature(obj) -> None:
    """Remove armature object `obj`, its mannequin, and its armature data and stick-figure shapes
    once unused."""
    from . import mannequin as mannequin_body

    shapes = [pb.custom_shape for pb in obj.pose.bones if pb.custom_shape is not None]
    for body in mannequin_body.mannequins_of(obj):
        mannequin_body.delete_mannequin(body)
    armature = obj.data
    bpy.data.objects.remove(obj)
    if armature.users == 0:
        bpy.data.armatures.remove(armature)
    for shape in shapes:
        if shape.users == 0:
            mesh = shape.data
            bpy.data.objects.remove(shape)
            if mesh is not None and mesh.users == 0:
                bpy.data.meshes.remove(mesh)


def rig_rest(obj) -> RigRest:
    """The rest pose of armature object `obj` as arrays (its object matrix the world matrix)."""
    bones = obj.data.bones
    names = tuple(b.name for b in bones)
    index = {n: i for i, n in enumerate(names)}
    parents = tuple(index[b.parent.name] if b.parent is not None else -1 for b in bones)
    flat = np.zeros(len(bones) * 16, dtype=np.float32)
    bones.foreach_get("matrix_local", flat)
    rest = flat.reshape(-1, 4, 4).transpose(0, 2, 1).astype(np.float64)  # Blender flattens column-major
    return RigRest(names, parents, rest, np.array(obj.matrix_world, dtype=np.float64))


def motion_rest(obj) -> RigRest:
    """rig_rest of `obj` in the space LaMP motion lives in: the world's axes and scale, with the origin
    where the armature object stands. So a motion plays where the armature is (a new one: at the 3D
    cursor), and reading an action back gives the same joints wherever the armature is moved to (the
    motion features that captions and search use do not depend on where a motion is)."""
    rest = rig_rest(obj)
    matrix = rest.object_matrix.copy()
    matrix[:3, 3] = 0.0
    return RigRest(rest.bone_names, rest.parents, rest.rest, matrix)


def humanoid_bone_map(obj) -> BoneMap:
    """The bone map of armature `obj`; RigError if it is no armature or no humanoid rig LaMP knows."""
    if obj is None or obj.type != "ARMATURE":
        raise RigError("select an armature (the active object is not one)")
    try:
        return resolve_bone_map(b.name for b in obj.data.bones)
    except NotHumanoidError as error:
        raise RigError(f"armature '{obj.name}' is {error}") from None


def _validated_joints(joints) -> np.ndarray:
    joints = np.asarray(joints)
    if joints.ndim != 3 or joints.shape[1:] != (skeleton_data.NUM_JOINTS, 3) or joints.shape[0] < 1:
        raise RigError(f"joints must have shape (T, {skeleton_data.NUM_JOINTS}, 3), got {joints.shape}")
    if not np.all(np.isfinite(joints)):
        raise RigError("joints contain NaN or infinite values")
    return joints.astype(np.float64)


# Constraints that set a bone's rotation from elsewhere: keys on such a bone have no effect
OVERRIDING_CONSTRAINTS = frozenset(
    {
        "COPY_TRANSFORMS",
        "COPY_ROTATION",
        "CHILD_OF",
        "ARMATURE",
        "DAMPED_TRACK",
        "LOCKED_TRACK",
        "TRACK_TO",
        "IK",
        "SPLINE_IK",
        "STRETCH_TO",
        "ACTION",
    }
)


def overridden_bones(obj, bone_names) -> list[str]:
    """The bones among `bone_names` whose rotation an enabled constraint sets (a generated Rigify
    rig's DEF- and ORG- bones follow its controls this way)."""
    found = []
    for name in bone_names:
        for constraint in obj.pose.bones[name].constraints:
            if constraint.type in OVERRIDING_CONSTRAINTS and constraint.enabled and constraint.influence > 0:
                found.append(name)
                break
    return found


def motion_for_rig(obj, joints) -> tuple[BoneMap, retarget.RigMotion]:
    """Keyframe values that pose `obj` like `joints` (T, 22, 3), HumanML3D Y-up metres relative to
    the armature object's location (motion_rest). RigError when constraints drive the mapped bones:
    the keys would silently do nothing."""
    bone_map = humanoid_bone_map(obj)
    overridden = overridden_bones(obj, bone_map.bones)
    if overridden:
        shown = ", ".join(overridden[:3]) + (" ..." if len(overridden) > 3 else "")
        raise RigError(
            f"constraints drive {len(overridden)} of the bones LaMP would key on '{obj.name}' ({shown}), "
            "so its keys would have no effect: for a generated Rigify rig use its metarig (or a copy of "
            "the rig without constraints), then retarget or bake onto the controls"
        )
    joints = _validated_joints(joints)
    rig = motion_rest(obj)
    indices = [rig.index(name) for name in bone_map.bones]
    ratio = retarget.leg_length_ratio(rig, indices)
    if abs(ratio - 1.0) < SAME_PROPORTIONS:
        # t2m proportions (lamp_blender's own rig): follow positions, root unscaled
        motion = retarget.retarget_to_rig(joints, rig, indices)
    else:
        motion = retarget.retarget_to_rig(joints, rig, indices, root_scale=ratio, aim_at_positions=False)
    return bone_map, motion


def _key_fcurves(fcurves, frames: np.ndarray, values: np.ndarray) -> None:
    """One key per frame on each F-curve: values (T, C) for the C curves, frames (T,)."""
    co = np.empty((values.shape[1], len(frames), 2), dtype=np.float32)  # (curve, key, (frame, value))
    co[:, :, 0] = frames
    co[:, :, 1] = values.T
    for fcurve, keys in zip(fcurves, co):
        points = fcurve.keyframe_points
        points.add(len(frames))
        points.foreach_set("co", keys.ravel())
        fcurve.update()  # handles for the default (Bezier, auto-clamped) interpolation: no overshoot


def _rotation_channel(quaternions: np.ndarray, mode: str) -> tuple[str, np.ndarray]:
    """(T, 4) w-first unit quaternions -> (data path, (T, C) values) for a pose bone in `mode`:
    quaternion, axis-angle, or Euler angles of that order kept continuous from frame to frame."""
    if mode == "QUATERNION":
        return "rotation_quaternion", quaternions
    if mode == "AXIS_ANGLE":
        return "rotation_axis_angle", _continuous_axis_angles(quaternions)
    from mathutils import Quaternion

    eulers, previous = np.empty((len(quaternions), 3)), None
    for t, q in enumerate(quaternions):
        euler = Quaternion(q).to_euler(mode) if previous is None else Quaternion(q).to_euler(mode, previous)
        eulers[t], previous = euler, euler
    return "rotation_euler", eulers


def _continuous_axis_angles(quaternions: np.ndarray) -> np.ndarray:
    """(T, 4) w-first unit quaternions -> (T, 4) Blender axis-angle keys [angle, x, y, z] that
    interpolate: (angle, axis) or its equal (-angle, -axis), whichever keeps the axis closest to the
    previous frame's, the angle unwrapped, and the previous axis kept through a zero rotation."""
    w = np.clip(quaternions[:, 0], -1.0, 1.0)
    xyz = quaternions[:, 1:]
    keys = np.empty((len(quaternions), 4))
    norms = np.linalg.norm(xyz, axis=1)
    first = int(np.argmax(norms > 1e-9))  # a leading zero rotation takes the axis of the first real one
    previous_axis = xyz[first] / norms[first] if norms[first] > 1e-9 else np.array([0.0, 1.0, 0.0])
    previous_angle = 0.0
    for t in range(len(quaternions)):
        norm = float(np.linalg.norm(xyz[t]))
        angle = 2.0 * float(np.arctan2(norm, w[t]))  # in [0, 2 pi)
        axis = xyz[t] / norm if norm > 1e-9 else previous_axis
        if float(axis @ previous_axis) < 0.0:
            axis, angle = -axis, -angle
        angle += 2.0 * np.pi * np.round((previous_angle - angle) / (2.0 * np.pi))  # the nearest equal angle
        keys[t, 0], keys[t, 1:] = angle, axis
        previous_axis, previous_angle = axis, angle
    return keys


def _bone_path(bone_name: str, channel: str) -> str:
    return f'pose.bones["{bpy.utils.escape_identifier(bone_name)}"].{channel}'


def write_action(obj, joints, name: str, frame_start: int = 1, assign: bool = True):
    """A new action (fake user set) on armature `obj` posing it like `joints` (T, 22, 3; HumanML3D
    axes, relative to the armature object's location), one key per frame from `frame_start`;
    rotation keys on the 22 mapped bones (in each bone's rotation mode), location keys on the root
    bone.
    RigError (and nothing changed) for a bad armature or array."""
    bone_map, motion = motion_for_rig(obj, joints)
    return write_motion(obj, bone_map, motion, name, frame_start, assign)


def write_motion(
    obj, bone_map: BoneMap, motion: retarget.RigMotion, name: str, frame_start: int = 1, assign: bool = True
):
    """The action of write_action from already retargeted keyframe values."""
    action = action_compat.new_action(name, obj.name)
    frames = frame_start + np.arange(motion.quaternions.shape[0], dtype=np.float64)
    root = bone_map.bones[retarget.ROOT]
    channels, columns = [], []
    for bone, bone_name in enumerate(bone_map.bones):
        # keys in the bone's own rotation mode: the rig's other actions keep playing as they were
        mode = obj.pose.bones[bone_name].rotation_mode
        path, rotation = _rotation_channel(motion.quaternions[:, bone], mode)
        channels += [(_bone_path(bone_name, path), axis, bone_name) for axis in range(rotation.shape[1])]
        columns.append(rotation)
    channels += [(_bone_path(root, "location"), axis, root) for axis in range(3)]
    values = np.concatenate(columns + [motion.root_location], axis=1)
    _key_fcurves(action_compat.new_fcurves(action, channels), frames, values)
    action["lamp_fps"] = float(skeleton_data.FPS)  # one key per motion frame, whatever the scene plays at
    if assign:
        action_compat.assign(obj, action)
    return action


def _parse_path(data_path: str):
    match = _BONE_PATH.match(data_path)
    if match is None:
        return None
    bone = match.group(1).replace('\\"', '"').replace("\\\\", "\\")
    return bone, match.group(2)


def action_frames(action, source_fps: float = skeleton_data.FPS, max_frames: int | None = None) -> np.ndarray:
    """The (possibly fractional) frames of `action`, keyed at `source_fps`, at which to sample it at
    the motion rate (20 fps): every frame of its range for a 20 fps action, every 1.5th at 30 fps.
    At most `max_frames` of them, from the start."""
    if not source_fps > 0:
        raise RigError(f"the frame rate {source_fps} of action '{action.name}' is not a positive number")
    start, end = (int(round(x)) for x in action.frame_range)
    step = float(source_fps) / skeleton_data.FPS
    count = int(np.floor((end - start) / step + 1e-9)) + 1
    if max_frames is not None:
        count = min(count, int(max_frames))
    return start + step * np.arange(count, dtype=np.float64)


def source_fps(action, scene) -> float:
    """The rate `action` was keyed at: LaMP's own actions say so (lamp_fps), others play at the
    scene's rate."""
    if "lamp_fps" in action.keys():
        return float(action["lamp_fps"])
    return float(scene.render.fps) / float(scene.render.fps_base or 1.0)


def _fcurve_values(fcurve, frames: np.ndarray) -> np.ndarray:
    points = fcurve.keyframe_points
    count = len(points)
    if count == len(frames):
        co = np.zeros(count * 2, dtype=np.float32)
        points.foreach_get("co", co)
        co = co.reshape(-1, 2)
        if np.allclose(co[:, 0], frames):  # one key per frame: the keys are the values
            return co[:, 1].astype(np.float64)
    return np.array([fcurve.evaluate(f) for f in frames])


def _basis_from_action(obj, action, rig: RigRest, frames: np.ndarray) -> np.ndarray:
    """(T, B, 4, 4) pose-bone basis matrices of every bone, from the action's F-curves."""
    num_frames = len(frames)
    channels: dict[tuple[str, str], np.ndarray] = {}
    curves = action_compat.fcurves(action, obj)
    for fcurve in curves if curves is not None else ():
        parsed = _parse_path(fcurve.data_path)
        if parsed is None or parsed[1] not in _CHANNEL_SIZES or parsed[0] not in obj.pose.bones:
            continue
        key = parsed
        if key not in channels:
            channels[key] = np.tile(np.asarray(_CHANNEL_DEFAULTS[parsed[1]]), (num_frames, 1))
        if fcurve.array_index < _CHANNEL_SIZES[parsed[1]]:
            channels[key][:, fcurve.array_index] = _fcurve_values(fcurve, frames)
    basis = np.zeros((num_frames, len(rig.bone_names), 4, 4))
    for bone, name in enumerate(rig.bone_names):
        pose_bone = obj.pose.bones[name]

        def channel(kind: str) -> np.ndarray:
            found = channels.get((name, kind))
            return (
                found
                if found is not None
                else np.tile(np.asarray(getattr(pose_bone, kind), dtype=np.float64), (num_frames, 1))
            )

        mode = pose_bone.rotation_mode
        if mode == "QUATERNION":
            rotation = matrix_from_quaternion(channel("rotation_quaternion"))
        elif mode == "AXIS_ANGLE":
            rotation = matrix_from_axis_angle(channel("rotation_axis_angle"))
        else:
            rotation = matrix_from_euler(channel("rotation_euler"), mode)
        basis[:, bone] = basis_matrices(channel("location"), rotation, channel("scale"))
    return basis


def _animates_a_bone(obj, action) -> bool:
    curves = action_compat.fcurves(action, obj)
    for fcurve in curves if curves is not None else ():
        parsed = _parse_path(fcurve.data_path)
        if parsed is not None and parsed[0] in obj.pose.bones:
            return True
    return False


def _needs_depsgraph(obj) -> bool:
    """Constraints or drivers move bones beyond what the F-curves say."""
    has_drivers = obj.animation_data is not None and len(obj.animation_data.drivers) > 0
    return has_drivers or any(len(pb.constraints) for pb in obj.pose.bones)


def read_joints(
    obj, action=None, use_depsgraph: bool | None = None, fps: float | None = None, max_frames: int | None = None
) -> np.ndarray:
    """(T, 22, 3) float64 HumanML3D joints (Y-up, world units, relative to the armature object's
    location as motion_rest says, t2m order) of `action` (default the armature's active action) on
    humanoid armature `obj`, at the motion rate (20 fps) whatever the rate `fps` it was keyed at
    (default `source_fps`), at most `max_frames` of them from its start.
    RigError for an action that animates none of the armature's bones.

    Plain rigs: forward kinematics of the F-curve values in numpy. Rigs with constraints or drivers
    (or use_depsgraph=True): the evaluated pose, frame by frame (the action is assigned meanwhile).
    """
    bone_map = humanoid_bone_map(obj)
    action = action if action is not None else action_compat.active_action(obj)
    if action is None:
        raise RigError(f"armature '{obj.name}' has no action to read")
    if not _animates_a_bone(obj, action):
        raise RigError(f"the action '{action.name}' animates no bone of armature '{obj.name}'")
    rig = motion_rest(obj)
    indices = [rig.index(name) for name in bone_map.bones]
    fps = source_fps(action, bpy.context.scene) if fps is None else fps
    frames = action_frames(action, fps, max_frames)
    if use_depsgraph is None:
        use_depsgraph = _needs_depsgraph(obj)
    if not use_depsgraph:
        pose = pose_matrices(rig, _basis_from_action(obj, action, rig, frames))
        return retarget.joints_from_pose(rig, pose, indices)
    return _read_joints_evaluated(obj, action, rig, indices, frames)


def _read_joints_evaluated(obj, action, rig: RigRest, indices, frames: np.ndarray) -> np.ndarray:
    scene = bpy.context.scene
    previous_action = action_compat.active_action(obj)
    previous_slot = getattr(obj.animation_data, "action_slot", None) if obj.animation_data else None
    previous_frame = scene.frame_current
    origin = np.array(obj.matrix_world, dtype=np.float64)[:3, 3]  # motion_rest's origin
    action_compat.assign(obj, action)
    flat = np.zeros(len(rig.bone_names) * 16, dtype=np.float32)
    joints = np.zeros((len(frames), skeleton_data.NUM_JOINTS, 3))
    try:
        for t, frame in enumerate(frames):
            whole = int(np.floor(frame))
            scene.frame_set(whole, subframe=float(frame - whole))
            evaluated = obj.evaluated_get(bpy.context.evaluated_depsgraph_get())
            evaluated.pose.bones.foreach_get("matrix", flat)
            pose = flat.reshape(1, -1, 4, 4).transpose(0, 1, 3, 2).astype(np.float64)
            matrix = np.array(evaluated.matrix_world, dtype=np.float64)
            matrix[:3, 3] -= origin
            world = RigRest(rig.bone_names, rig.parents, rig.rest, matrix)
            joints[t] = retarget.joints_from_pose(world, pose, indices)[0]
    finally:
        obj.animation_data.action = previous_action
        if previous_action is not None and previous_slot is not None and action_compat.SLOTTED:
            obj.animation_data.action_slot = previous_slot
        scene.frame_set(previous_frame)
    return joints


def set_scene_rate(scene, num_frames: int, frame_start: int = 1) -> None:
    """Scene at the motion rate (20 fps: keys stay one per frame) and covering `num_frames`."""
    scene.render.fps = int(skeleton_data.FPS)
    scene.render.fps_base = 1.0
    scene.frame_start = frame_start
    scene.frame_end = frame_start + num_frames - 1
