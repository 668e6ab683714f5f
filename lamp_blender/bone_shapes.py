"""The stick-figure look of lamp_blender's SMPL-style armature, as geometry (numpy, no bpy).

Each bone gets a custom shape: a wire mesh in the bone's own space with a line from its head to each
child joint (a short stick on along the limb for the end joints) and a small octahedron marking the
joint, so the pelvis and spine3 show all three of their children (a bone reaches one). Armatures of
earlier versions, whose bones all point +Y with roll 0 and would read as a cloud of cones, draw the
same way. A pose bone draws its shape with its pose
matrix, and a child's head is its parent's pose matrix applied to the rest offset, so the lines meet
the children's heads in every pose: the figure is the skeleton the motion moves.
"""

from __future__ import annotations

import numpy as np

END_STICK_M = 0.08  # head, hands and toes: no child joint to reach, a stick this long along the limb
JOINT_MARKER_M = 0.015  # half the size of the octahedron at each joint

_OCTAHEDRON = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], dtype=np.float64)
_OCTAHEDRON_EDGES = [(a, b) for a in range(6) for b in range(a + 1, 6) if a // 2 != b // 2]  # 12: not opposite


def stick_ends(heads: np.ndarray, parents: tuple[int, ...] | list[int], joint: int) -> np.ndarray:
    """(K, 3) armature-space offsets from `joint`'s head of the lines its shape draws: one to each child
    head, or for a joint without children END_STICK_M on along the direction from its parent.
    heads: (J, 3) rest joint positions."""
    heads = np.asarray(heads, dtype=np.float64)
    children = [c for c, p in enumerate(parents) if p == joint]
    if children:
        return heads[children] - heads[joint]
    parent = parents[joint]
    if parent < 0:  # a lone root: a stick upwards
        return np.array([[0.0, 0.0, END_STICK_M]])
    direction = heads[joint] - heads[parent]
    length = np.linalg.norm(direction)
    if length < 1e-9:
        return np.array([[0.0, 0.0, END_STICK_M]])
    return (direction / length * END_STICK_M)[None]


def stick_shape(
    heads: np.ndarray, parents: tuple[int, ...] | list[int], joint: int, rest_rotation: np.ndarray | None = None
) -> tuple[np.ndarray, list[tuple[int, int]]]:
    """(vertices (V, 3), edges) of `joint`'s custom shape in its bone's space: vertex 0 the head, then
    the stick ends, then the joint marker. rest_rotation: (3, 3) the bone's armature-space rest
    rotation (Bone.matrix_local's upper 3x3; default the identity)."""
    ends = stick_ends(heads, parents, joint)
    marker = _OCTAHEDRON * JOINT_MARKER_M
    armature_space = np.concatenate([np.zeros((1, 3)), ends, marker])
    rotation = np.eye(3) if rest_rotation is None else np.asarray(rest_rotation, dtype=np.float64)
    vertices = armature_space @ rotation  # row vectors: R^T v, armature space into bone space
    edges = [(0, 1 + k) for k in range(len(ends))]
    first_marker = 1 + len(ends)
    edges += [(first_marker + a, first_marker + b) for a, b in _OCTAHEDRON_EDGES]
    return vertices, edges
