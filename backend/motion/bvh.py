"""Writing joint-position clips as BVH files (the hierarchy of a skeleton, Euler rotation channels).

The hierarchy is the skeleton's (joint names, parents), in its Y-up frame as BVH expects; Blender's
importer turns it into Z-up with its default axes (forward -Z, up Y), i.e. (x, y, z) -> (x, -z, y).
Leaves get an End Site half their bone's length along their rest direction.

Rest offsets: a bone that is its parent's only child points along the skeleton's rest direction, with
the clip's mean bone length ("clip") or the skeleton's target length ("target"). The children of a joint
with several children (pelvis, upper spine) keep their measured relative geometry, which need not be the
skeleton's axis-aligned one: their rest offsets are the clip's mean shape of that group (generalised
Procrustes, a few rounds of Kabsch alignment and averaging).

Rotations per frame (inverse kinematics of the positions): a joint with one child turns by the
shortest arc, in its parent's frame, from the child's rest offset to the child's current offset (so its
twist follows the parent's; twist is not observable from points); a joint with several children gets
the best-fit (Kabsch) rotation of its children's rest offsets onto their current offsets; a leaf keeps
its parent's rotation. The root also gets position channels (its absolute position), and by default
so do the children of multi-child joints (see `write_bvh`'s position_channels).

So a rigid clip (bone lengths and multi-child shapes constant, e.g. forward kinematics of the skeleton)
round-trips exactly; a clip whose bones stretch (model output) or whose pelvis/shoulder triangles
deform is reproduced to within those deformations.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from backend.files import atomic_write_text
from backend.motion import quaternion as quat
from backend.motion.features import bone_lengths as measure_bone_lengths
from backend.motion.features import validate_joints
from backend.motion.skeleton import Skeleton, get_skeleton

_PROCRUSTES_ROUNDS = 4


def _children(skel: Skeleton) -> list[list[int]]:
    children: list[list[int]] = [[] for _ in range(skel.num_joints)]
    for joint, parent in enumerate(skel.parents):
        if parent >= 0:
            children[parent].append(joint)
    return children


def _kabsch(rest: np.ndarray, current: np.ndarray) -> np.ndarray:
    """(T, 3, 3) rotations R minimising sum_k |R rest_k - current_tk|^2; rest (K, 3), current (T, K, 3)."""
    covariance = np.einsum("tki,kj->tij", current, rest)
    u, _, vt = np.linalg.svd(covariance)
    det = np.linalg.det(u @ vt)
    fix = np.ones(covariance.shape[:-1])
    fix[:, -1] = np.sign(det)
    fix[fix == 0] = 1.0
    return (u * fix[:, None, :]) @ vt


def rest_offsets(joints: np.ndarray, skeleton: str | Skeleton = "t2m", lengths: str = "clip") -> np.ndarray:
    """(J, 3) BVH rest offsets of each joint from its parent for joints (T, J, 3) (see module docstring)."""
    skel = get_skeleton(skeleton)
    if lengths == "clip":
        bone = measure_bone_lengths(joints, skel).mean(axis=0)
    elif lengths == "target":
        bone = np.asarray(skel.bone_lengths, dtype=np.float64)
    else:
        raise ValueError(f"lengths must be 'clip' or 'target', got {lengths!r}")
    directions = np.asarray(skel.offset_directions, dtype=np.float64)
    offsets = directions * bone[:, None]
    parents = np.asarray(skel.parents)
    for parent, kids in enumerate(_children(skel)):
        if len(kids) < 2:
            continue
        current = joints[:, kids] - joints[:, parent][:, None]
        shape = offsets[kids]
        for _ in range(_PROCRUSTES_ROUNDS):
            rotations = _kabsch(shape, current)
            shape = np.einsum("tji,tkj->ki", rotations, current) / len(joints)
        # keep the chosen bone lengths, take only the directions from the measured shape
        shape = shape / np.linalg.norm(shape, axis=-1, keepdims=True) * bone[kids][:, None]
        offsets[kids] = shape
    offsets[parents < 0] = 0.0
    return offsets


def global_rotations(joints: np.ndarray, offsets: np.ndarray, skeleton: str | Skeleton = "t2m") -> np.ndarray:
    """(T, J, 4) world rotation of every joint's frame, rest pose = identity (see module docstring)."""
    skel = get_skeleton(skeleton)
    children = _children(skel)
    rotations = np.zeros(joints.shape[:-1] + (4,))
    for joint in range(skel.num_joints):  # parents come before children in both skeletons
        parent = skel.parents[joint]
        inherited = quat.identity((len(joints),)) if parent < 0 else rotations[:, parent]
        kids = children[joint]
        if not kids:
            rotations[:, joint] = inherited
        elif len(kids) == 1:
            child = kids[0]
            target = quat.qrot(quat.qinv(inherited), joints[:, child] - joints[:, joint])
            swing = quat.qbetween(np.broadcast_to(offsets[child], target.shape), target)
            rotations[:, joint] = quat.qmul(inherited, swing)
        else:
            current = joints[:, kids] - joints[:, joint][:, None]
            rotations[:, joint] = quat.matrix_to_quaternion(_kabsch(offsets[kids], current))
        rotations[:, joint] = quat.qfix(rotations[:, joint])
    return rotations


def _continuous_euler(matrices: np.ndarray, order: str) -> np.ndarray:
    """(T, 3) Euler angles per frame, choosing among equivalent triples the one nearest the previous."""
    first, second = quat.euler_solutions(matrices, order)
    result = np.empty_like(first)
    previous = np.zeros(3)
    for t in range(len(matrices)):
        best, best_distance = None, np.inf
        for candidate in (first[t], second[t]):
            candidate = candidate + 2 * np.pi * np.round((previous - candidate) / (2 * np.pi))
            distance = np.sum((candidate - previous) ** 2)
            if distance < best_distance:
                best, best_distance = candidate, distance
        result[t] = best
        previous = best
    return result


def write_bvh(
    path: str | os.PathLike,
    joints: np.ndarray,
    skeleton: str | Skeleton = "t2m",
    fps: float | None = None,
    lengths: str = "clip",
    channel_order: str = "ZYX",
    scale: float | None = None,
    position_channels: str = "branches",
) -> Path:
    """Write joints (T, J, 3) (Y-up, skeleton units) as a BVH file at `path` (atomically); returns the path.

    fps: frame rate (the skeleton's by default). lengths: "clip" (mean measured bone lengths) or
    "target" (the skeleton's). channel_order: the rotation channels as listed in the file, e.g. "ZYX"
    (Zrotation Yrotation Xrotation: the X rotation applies first). scale: multiplies positions; by
    default converts the skeleton's unit to metres. position_channels: which joints get position
    channels besides rotations: "root" (the classic layout: exact for rigid clips), "branches" (also
    the children of multi-child joints, which keeps the measured deformation of the pelvis and
    shoulder triangles: exact for clips of constant bone lengths such as HumanML3D's), or "all"
    (every joint: exact for any clip, including ones whose bones stretch).
    """
    skel = get_skeleton(skeleton)
    joints = validate_joints(joints, skel, min_frames=1)
    fps = skel.fps if fps is None else float(fps)
    if not fps > 0:
        raise ValueError(f"fps must be positive, got {fps}")
    channel_order = channel_order.upper()
    if sorted(channel_order) != ["X", "Y", "Z"]:
        raise ValueError(f"channel_order must be a permutation of XYZ, got {channel_order!r}")
    if position_channels not in ("root", "branches", "all"):
        raise ValueError(f"position_channels must be 'root', 'branches' or 'all', got {position_channels!r}")
    scale = 1.0 / skel.unit_scale if scale is None else float(scale)
    joints = joints * scale

    offsets = rest_offsets(joints, skel, lengths)
    rotations = global_rotations(joints, offsets, skel)
    parents = np.asarray(skel.parents)
    local = rotations.copy()
    non_root = parents >= 0
    local[:, non_root] = quat.qmul(quat.qinv(rotations[:, parents[non_root]]), rotations[:, non_root])
    euler_order = channel_order[::-1]
    matrices = quat.quaternion_to_matrix(local)
    angles = np.stack([_continuous_euler(matrices[:, j], euler_order) for j in range(skel.num_joints)], axis=1)
    angles = np.degrees(angles)  # (T, J, 3) as (x, y, z)
    axis_index = ["XYZ".index(c) for c in channel_order]
    channel_names = " ".join(f"{c}rotation" for c in channel_order)

    children = _children(skel)
    has_position = parents < 0
    if position_channels == "all":
        has_position[:] = True
    elif position_channels == "branches":
        for kids in children:
            if len(kids) > 1:
                has_position[kids] = True
    # a position channel holds the joint's offset from its parent in the parent's rotated frame
    local_position = np.zeros_like(joints)
    local_position[:, ~non_root] = joints[:, ~non_root]
    local_position[:, non_root] = quat.qrot(
        quat.qinv(rotations[:, parents[non_root]]), joints[:, non_root] - joints[:, parents[non_root]]
    )
    order: list[int] = []
    lines = ["HIERARCHY"]

    def emit(joint: int, depth: int) -> None:
        pad = "  " * depth
        order.append(joint)
        if parents[joint] < 0:
            lines.append(f"{pad}ROOT {skel.joint_names[joint]}")
        else:
            lines.append(f"{pad}JOINT {skel.joint_names[joint]}")
        lines.append(f"{pad}{{")
        ox, oy, oz = offsets[joint]
        lines.append(f"{pad}  OFFSET {ox:.6f} {oy:.6f} {oz:.6f}")
        if has_position[joint]:
            lines.append(f"{pad}  CHANNELS 6 Xposition Yposition Zposition {channel_names}")
        else:
            lines.append(f"{pad}  CHANNELS 3 {channel_names}")
        if children[joint]:
            for child in children[joint]:
                emit(child, depth + 1)
        else:
            end = np.asarray(skel.offset_directions[joint], dtype=np.float64) * 0.5 * np.linalg.norm(offsets[joint])
            lines.append(f"{pad}  End Site")
            lines.append(f"{pad}  {{")
            lines.append(f"{pad}    OFFSET {end[0]:.6f} {end[1]:.6f} {end[2]:.6f}")
            lines.append(f"{pad}  }}")
        lines.append(f"{pad}}}")

    roots = [j for j in range(skel.num_joints) if parents[j] < 0]
    if len(roots) != 1:
        raise ValueError(f"skeleton {skel.name!r} must have exactly one root")
    emit(roots[0], 0)

    lines.append("MOTION")
    lines.append(f"Frames: {len(joints)}")
    lines.append(f"Frame Time: {1.0 / fps:.8f}")
    for t in range(len(joints)):
        values: list[float] = []
        for joint in order:
            if has_position[joint]:
                values.extend(local_position[t, joint])
            values.extend(angles[t, joint, axis_index])
        lines.append(" ".join(f"{v:.6f}" for v in values))
    text = "\n".join(lines) + "\n"

    path = Path(path)
    atomic_write_text(path, text, encoding="ascii")
    return path
