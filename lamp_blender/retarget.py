"""Joint positions <-> bone rotations for any humanoid rig, in numpy (no bpy).

Motion comes as global joint positions (T, 22, 3) in HumanML3D's frame (Y-up, metres, t2m joint order).
Blender is Z-up: (x, y, z) -> (x, -z, y). From positions only, each joint's rotation away from the rest
pose is recovered as
  - a swing (the smallest rotation, applied after the parent's) for joints with one child,
  - a Kabsch fit of the unit child directions for joints with several children (pelvis, spine3),
  - the parent's rotation for leaves (twist is not observable from 22 points).
Directions, not lengths, drive every rotation, so the bone-length drift of generated motion does not
bend the rig; only the root translation carries positions.

Those "global deltas" are then expressed as pose-bone basis rotations in each target bone's own rest
frame, so rigs with arbitrary bone rolls and rest orientations (Mixamo, Rigify) are posed correctly,
lamp_blender's own SMPL-style rig (smpl_rig_rest: each bone from its joint to its child, Z towards the
front) among them, and the armatures earlier versions built (every bone +Y, roll 0: identity rests).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import skeleton_data
from .armature_math import (
    RigRest,
    affine_inverse,
    basis_matrices,
    continuous_hemispheres,
    cross,
    inverse_3x3,
    matrix_from_quaternion,
    normalize,
    pose_matrices,
    quaternion_from_matrix,
    transform_points,
)

ROOT = 0


def z_up_from_y_up(points: np.ndarray) -> np.ndarray:
    """(..., 3) HumanML3D Y-up points -> Blender Z-up: (x, y, z) -> (x, -z, y)."""
    points = np.asarray(points, dtype=np.float64)
    return np.stack([points[..., 0], -points[..., 2], points[..., 1]], axis=-1)


def y_up_from_z_up(points: np.ndarray) -> np.ndarray:
    """(..., 3) Blender Z-up points -> HumanML3D Y-up (inverse of z_up_from_y_up)."""
    points = np.asarray(points, dtype=np.float64)
    return np.stack([points[..., 0], points[..., 2], -points[..., 1]], axis=-1)


def swing_matrices(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(..., 3) directions a, b -> (..., 3, 3) the smallest rotation taking a onto b.

    A zero-length b leaves a where it is; opposite directions turn by pi about an axis normal to a.
    """
    a = normalize(a)
    b_norm = np.linalg.norm(b, axis=-1, keepdims=True)
    b = np.where(b_norm > 1e-9, b / np.maximum(b_norm, 1e-12), a)
    v = cross(a, b)
    c = np.sum(a * b, axis=-1)
    skew = np.zeros(a.shape[:-1] + (3, 3))
    skew[..., 0, 1], skew[..., 0, 2] = -v[..., 2], v[..., 1]
    skew[..., 1, 0], skew[..., 1, 2] = v[..., 2], -v[..., 0]
    skew[..., 2, 0], skew[..., 2, 1] = -v[..., 1], v[..., 0]
    near_opposite = c < -1 + 1e-9
    factor = np.where(near_opposite, 0.0, 1.0 / np.maximum(1.0 + c, 1e-12))
    rotation = np.eye(3) + skew + skew @ skew * factor[..., None, None]
    if np.any(near_opposite):
        # pi about an axis normal to a: pick the world axis least aligned with a
        a_flip = a[near_opposite]
        helper = np.eye(3)[np.argmin(np.abs(a_flip), axis=-1)]
        axis = normalize(cross(a_flip, helper))
        rotation[near_opposite] = 2 * axis[..., :, None] * axis[..., None, :] - np.eye(3)
    return rotation


def kabsch_matrices(rest: np.ndarray, current: np.ndarray) -> np.ndarray:
    """(..., N, 3) rest and current vectors -> (..., 3, 3) rotation R minimising sum |R rest - current|^2."""
    covariance = np.swapaxes(current, -1, -2) @ rest  # (..., 3, 3) = sum current rest^T
    u, _, vt = np.linalg.svd(covariance)
    sign = np.sign(np.linalg.det(u @ vt))
    sign = np.where(sign == 0, 1.0, sign)
    d = np.ones(covariance.shape[:-1])
    d[..., 2] = sign
    return (u * d[..., None, :]) @ vt


def children_of(parents: tuple[int, ...] | list[int]) -> list[list[int]]:
    children: list[list[int]] = [[] for _ in parents]
    for joint, parent in enumerate(parents):
        if parent >= 0:
            children[parent].append(joint)
    return children


def global_deltas(
    joints: np.ndarray, rest_joints: np.ndarray, parents=skeleton_data.PARENTS, aim_at_positions: bool = True
) -> np.ndarray:
    """(T, J, 3) joint positions and (J, 3) rest positions (same axes) -> (T, J, 3, 3) rotations.

    delta[t, j] turns joint j's rest neighbourhood into its frame-t neighbourhood; parents precede
    children in `parents` (true of the t2m order). With aim_at_positions, each bone aims from where the
    rig's own (rigid) chain has put its joint at the motion's child joint, so differences between the
    motion's bone lengths or fan shapes and the rig's do not add up along a chain; otherwise each bone
    copies the motion's bone direction (the choice for rigs of other proportions). Both are exact on
    motion that is rigid on the rig's rest skeleton.
    """
    joints = np.asarray(joints, dtype=np.float64)
    rest_joints = np.asarray(rest_joints, dtype=np.float64)
    num_frames, num_joints = joints.shape[:2]
    children = children_of(parents)
    delta = np.zeros((num_frames, num_joints, 3, 3))
    rig_joints = joints.copy()  # where the rig's chain puts each joint; the root follows the motion
    # joints of one tree depth are independent: handle each depth at once (vectorised over joints)
    depth = [0] * num_joints
    for joint, parent in enumerate(parents):
        depth[joint] = depth[parent] + 1 if parent >= 0 else 0
    for level in range(max(depth) + 1):
        members = [j for j in range(num_joints) if depth[j] == level]
        for group in (
            [j for j in members if not children[j]],
            [j for j in members if len(children[j]) == 1],
            [j for j in members if len(children[j]) > 1],
        ):
            if group:
                _solve_joints(group, joints, rest_joints, parents, children, delta, rig_joints, aim_at_positions)
    return delta


def _solve_joints(group, joints, rest_joints, parents, children, delta, rig_joints, aim_at_positions) -> None:
    """Fill delta[:, group] for joints of one kind (leaf / one child / several) at one depth."""
    num_frames = joints.shape[0]
    group_parents = [parents[j] for j in group]
    if group_parents[0] >= 0:
        parent_delta = delta[:, group_parents]  # (T, n, 3, 3)
    else:
        parent_delta = np.broadcast_to(np.eye(3), (num_frames, len(group), 3, 3))
    origin = rig_joints[:, group] if aim_at_positions else joints[:, group]  # (T, n, 3)
    kids = [children[j] for j in group]
    if not kids[0]:
        delta[:, group] = parent_delta
        return
    if len(kids[0]) == 1:
        child = [k[0] for k in kids]
        rest_direction = rest_joints[child] - rest_joints[group]  # (n, 3)
        carried = np.einsum("tnij,nj->tni", parent_delta, rest_direction)  # where the parent alone puts it
        current = joints[:, child] - origin
        delta[:, group] = swing_matrices(carried, current) @ parent_delta
    else:
        for index, joint in enumerate(group):
            rest_vectors = rest_joints[kids[index]] - rest_joints[joint]
            current_vectors = joints[:, kids[index]] - origin[:, index, None]
            if not aim_at_positions:
                rest_vectors, current_vectors = normalize(rest_vectors), normalize(current_vectors)
            delta[:, joint] = kabsch_matrices(np.broadcast_to(rest_vectors, current_vectors.shape), current_vectors)
    owners = [joint for joint, joint_kids in zip(group, kids) for _ in joint_kids]
    all_kids = [kid for joint_kids in kids for kid in joint_kids]
    rest_offsets = rest_joints[all_kids] - rest_joints[owners]  # (k, 3)
    rig_joints[:, all_kids] = rig_joints[:, owners] + np.einsum("tkij,kj->tki", delta[:, owners], rest_offsets)


@dataclass(frozen=True)
class RigMotion:
    """Keyframe values for a rig: quaternions (T, 22, 4) (w, x, y, z) for the bones `bone_indices` (22,)
    (t2m joint order), and the location (T, 3) of the root joint's bone (pose-bone basis units)."""

    bone_indices: tuple[int, ...]
    quaternions: np.ndarray
    root_location: np.ndarray


def rest_heads_world(rig: RigRest, bone_indices) -> np.ndarray:
    """(22, 3) world-space (Z-up) rest head of each mapped bone."""
    heads = np.asarray(rig.rest, dtype=np.float64)[list(bone_indices)][:, :3, 3]
    return transform_points(np.asarray(rig.object_matrix, dtype=np.float64), heads)


# (upper, lower) leg joints whose bone lengths set a rig's size: HumanML3D's own retargeting scale
LEG_BONES = ((1, 4), (4, 7), (2, 5), (5, 8))  # hip-knee and knee-ankle, both sides


def leg_length_ratio(rig: RigRest, bone_indices) -> float:
    """Target rig's rest leg length (hip-knee-ankle, both sides, world units) over the t2m skeleton's."""
    target = rest_heads_world(rig, bone_indices)
    source = skeleton_data.rest_joints()

    def legs(heads):
        return sum(np.linalg.norm(heads[b] - heads[a]) for a, b in LEG_BONES)

    return float(legs(target) / legs(source))


def retarget_to_rig(
    joints: np.ndarray, rig: RigRest, bone_indices, root_scale: float = 1.0, aim_at_positions: bool = True
) -> RigMotion:
    """(T, 22, 3) HumanML3D joints (Y-up, metres) -> keyframe values that pose `rig` like them.

    bone_indices: (22,) the rig bone whose head sits at each t2m joint. The root bone's head follows
    the motion's root, scaled by `root_scale` (1 for a rig of t2m proportions; leg_length_ratio for
    others so the feet stay near the floor). aim_at_positions: see global_deltas (True for a rig of
    t2m proportions, False for others). Unmapped bones are assumed to stay at rest and follow
    their parents.
    """
    joints = np.asarray(joints, dtype=np.float64)
    if joints.ndim != 3 or joints.shape[1:] != (skeleton_data.NUM_JOINTS, 3):
        raise ValueError(f"joints must have shape (T, {skeleton_data.NUM_JOINTS}, 3), got {joints.shape}")
    bone_indices = tuple(int(b) for b in bone_indices)
    object_matrix = np.asarray(rig.object_matrix, dtype=np.float64)
    to_armature = affine_inverse(object_matrix)
    rest = np.asarray(rig.rest, dtype=np.float64)
    num_frames = joints.shape[0]

    world = z_up_from_y_up(joints)
    armature_joints = transform_points(to_armature, world)
    armature_rest = rest[list(bone_indices)][:, :3, 3]
    joint_delta = global_deltas(armature_joints, armature_rest, aim_at_positions=aim_at_positions)
    root_head = transform_points(to_armature, world[:, ROOT] * root_scale)

    joint_of_bone = {bone: joint for joint, bone in enumerate(bone_indices)}

    def nearest_mapped_ancestor(bone: int) -> int:
        bone = rig.parents[bone]
        while bone >= 0 and bone not in joint_of_bone:
            bone = rig.parents[bone]
        return joint_of_bone[bone] if bone >= 0 else -1

    # An unmapped bone keeps its rest basis and so carries its parent's delta; a mapped bone's basis
    # is its delta relative to the nearest mapped ancestor's, in its own rest frame:
    #   basis = rest^T @ parent_delta^T @ delta @ rest
    ancestors = [nearest_mapped_ancestor(bone) for bone in bone_indices]
    padded = np.concatenate([joint_delta, np.broadcast_to(np.eye(3), (num_frames, 1, 3, 3))], axis=1)
    parent_delta = padded[:, [a if a >= 0 else len(bone_indices) for a in ancestors]]
    rest_rotation = _orthonormal(rest[list(bone_indices), :3, :3])  # (22, 3, 3)
    basis_rotation = (
        np.swapaxes(rest_rotation, -1, -2) @ np.swapaxes(parent_delta, -1, -2) @ joint_delta @ rest_rotation
    )
    quaternions = quaternion_from_matrix(basis_rotation)

    # The root bone's location puts its head on the motion's root: solve chain @ [location, 1] = head,
    # chain being its parent's pose @ inv(parent rest) @ its rest.
    root_bone = bone_indices[ROOT]
    lineage = []
    bone = rig.parents[root_bone]
    while bone >= 0:
        lineage.insert(0, bone)
        bone = rig.parents[bone]
    parent_pose = None
    for bone in lineage:
        basis = np.broadcast_to(np.eye(4), (num_frames, 4, 4)).copy()
        if bone in joint_of_bone:
            basis[:, :3, :3] = basis_rotation[:, joint_of_bone[bone]]
        local = (
            rest[bone] if parent_pose is None else parent_pose @ affine_inverse(rest[rig.parents[bone]]) @ rest[bone]
        )
        parent_pose = local @ basis
    if parent_pose is None:  # a root bone without parents: one constant chain
        chain = rest[root_bone]
        root_location = (root_head - chain[:3, 3]) @ inverse_3x3(chain[:3, :3]).T
    else:
        chain = parent_pose @ affine_inverse(rest[lineage[-1]]) @ rest[root_bone]
        root_location = np.einsum("tij,tj->ti", inverse_3x3(chain[:, :3, :3]), root_head - chain[:, :3, 3])
    return RigMotion(bone_indices, continuous_hemispheres(quaternions), root_location)


def _orthonormal(matrices: np.ndarray) -> np.ndarray:
    """The rotation part of (N, 3, 3) matrices that may carry scale (those without keep their values)."""
    matrices = np.asarray(matrices, dtype=np.float64)
    gram = np.swapaxes(matrices, -1, -2) @ matrices
    scaled = np.abs(gram - np.eye(3)).max(axis=(-1, -2)) > 1e-9
    out = matrices.copy()
    if np.any(scaled):
        u, _, vt = np.linalg.svd(matrices[scaled])
        out[scaled] = u @ vt
    return out


def joints_from_pose(rig: RigRest, pose: np.ndarray, bone_indices) -> np.ndarray:
    """(T, B, 4, 4) armature-space pose matrices -> (T, 22, 3) HumanML3D joints (Y-up, world units)."""
    heads = pose[:, list(bone_indices)][..., :3, 3]
    return y_up_from_z_up(transform_points(np.asarray(rig.object_matrix, dtype=np.float64), heads))


def joints_from_rig_motion(rig: RigRest, motion: RigMotion) -> np.ndarray:
    """(T, 22, 3) joints that `motion` puts the rig in (forward kinematics; unmapped bones at rest)."""
    num_frames = motion.quaternions.shape[0]
    num_bones = len(rig.bone_names)
    location = np.zeros((num_frames, num_bones, 3))
    rotation = np.broadcast_to(np.eye(3), (num_frames, num_bones, 3, 3)).copy()
    indices = list(motion.bone_indices)
    rotation[:, indices] = matrix_from_quaternion(motion.quaternions)
    location[:, indices[ROOT]] = motion.root_location
    basis = basis_matrices(location, rotation, np.ones((num_frames, num_bones, 3)))
    return joints_from_pose(rig, pose_matrices(rig, basis), motion.bone_indices)


# The bone layout of lamp_blender's SMPL-style rig. Each bone runs from its joint to a child joint: the
# only child, or for the two joints with several children the next joint of the spine (pelvis ->
# spine1, spine3 -> neck). A joint without children gets a bone LEAF_LENGTHS long (metres at the t2m
# skeleton's size; scaled with it) that continues its parent bone's direction: to the top of the head,
# to the fingertips; the toes continue the foot level (FLAT_LEAVES): on a standing foot the toes lie
# flat while the foot slopes down from the ankle to the ball.
SPINE_CHILD = {0: 3, 9: 12}
LEAF_LENGTHS = {15: 0.14, 10: 0.06, 11: 0.06, 20: 0.16, 21: 0.16}
FLAT_LEAVES = frozenset({10, 11})
FORWARD = np.array([0.0, -1.0, 0.0])  # Blender's front view looks along +Y: the rig faces -Y
UP = np.array([0.0, 0.0, 1.0])
# A bone whose direction is within about 45 degrees of the front (the feet) turns its Z axis up
# instead of forwards
FORWARD_POINTING = 0.7


def smpl_bone_targets(parents=skeleton_data.PARENTS) -> tuple[int, ...]:
    """(J,) the child joint each joint's bone points at, -1 for the joints without children."""
    children = children_of(parents)
    targets = []
    for joint, kids in enumerate(children):
        if len(kids) == 1:
            targets.append(kids[0])
        elif kids:
            targets.append(SPINE_CHILD.get(joint, kids[0]))
        else:
            targets.append(-1)
    return tuple(targets)


def smpl_bone_layout(heads: np.ndarray, parents=skeleton_data.PARENTS) -> tuple[np.ndarray, np.ndarray]:
    """(tails (J, 3), z_axes (J, 3)) of the SMPL-style rig's bones from their Z-up rest heads (J, 3).

    Each Z axis is the unit vector perpendicular to its bone nearest the character's front (FORWARD),
    or nearest UP for a bone pointing (nearly) forwards or backwards. Both references lie in the
    mirror plane x = 0, so a left bone's axes are the mirror image of its right twin's (X negated):
    Blender's X-axis mirror in pose mode copies a pose onto the other side as its mirror image. X is
    then the bend axis of knees, elbows and the spine."""
    heads = np.asarray(heads, dtype=np.float64)
    targets = smpl_bone_targets(parents)
    size = skeleton_size(heads, parents)
    tails = np.empty_like(heads)
    for joint, target in enumerate(targets):  # parents come first: a leaf's parent bone is known
        if target >= 0:
            tails[joint] = heads[target]
        else:
            parent = parents[joint]
            direction = heads[joint] - heads[parent] if parent >= 0 else UP
            if np.linalg.norm(direction) < 1e-9:
                direction = tails[parent] - heads[parent]
            if joint in FLAT_LEAVES and np.linalg.norm(direction[:2]) > 1e-9:
                direction = np.array([direction[0], direction[1], 0.0])
            tails[joint] = heads[joint] + normalize(direction) * LEAF_LENGTHS.get(joint, 0.1) * size
    y_axes = normalize(tails - heads)
    forwardness = np.abs(y_axes @ FORWARD)
    reference = np.where(forwardness[:, None] > FORWARD_POINTING, UP, FORWARD)
    z_axes = normalize(reference - np.sum(reference * y_axes, axis=-1, keepdims=True) * y_axes)
    return tails, z_axes


def skeleton_size(heads: np.ndarray, parents=skeleton_data.PARENTS) -> float:
    """The size of the skeleton with rest heads (J, 3) relative to the t2m skeleton's (its summed
    bone lengths over t2m's; 1 for t2m's own)."""
    lengths = [np.linalg.norm(heads[j] - heads[p]) for j, p in enumerate(parents) if p >= 0]
    return float(sum(lengths) / sum(skeleton_data.BONE_LENGTHS))


def smpl_rest_matrices(heads: np.ndarray, parents=skeleton_data.PARENTS) -> np.ndarray:
    """(J, 4, 4) armature-space rest matrices (Bone.matrix_local) of the SMPL-style rig's bones:
    columns X = Y x Z, Y along the bone, Z of smpl_bone_layout, the head as translation."""
    heads = np.asarray(heads, dtype=np.float64)
    tails, z_axes = smpl_bone_layout(heads, parents)
    y_axes = normalize(tails - heads)
    rest = np.zeros((len(heads), 4, 4))
    rest[:, :3, 0] = cross(y_axes, z_axes)
    rest[:, :3, 1] = y_axes
    rest[:, :3, 2] = z_axes
    rest[:, :3, 3] = heads
    rest[:, 3, 3] = 1.0
    return rest


def smpl_rig_rest(offsets: np.ndarray | None = None) -> tuple[RigRest, tuple[int, ...]]:
    """The rest pose of the SMPL-style rig lamp_blender builds (smpl_rest_matrices: bones along the
    limbs, Z-up, lowest rest joint on the floor, object at the origin) from Y-up `offsets` (default
    skeleton_data.rig_rest_offsets()), and its bone indices."""
    rest = smpl_rest_matrices(smpl_rest_heads(offsets))
    rig = RigRest(skeleton_data.JOINT_NAMES, skeleton_data.PARENTS, rest, np.eye(4))
    return rig, tuple(range(skeleton_data.NUM_JOINTS))


def smpl_rest_heads(offsets: np.ndarray | None = None) -> np.ndarray:
    """(22, 3) Z-up rest joint positions of the SMPL-style rig (metres), lowest joint on the floor."""
    offsets = skeleton_data.rig_rest_offsets() if offsets is None else offsets
    heads = z_up_from_y_up(skeleton_data.rest_joints(offsets))
    heads[:, 2] -= heads[:, 2].min()
    return heads
