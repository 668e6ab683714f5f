"""Blender's armature maths in numpy: rotations, pose-bone basis matrices and forward kinematics.

No bpy here, so it is unit-testable and fast. Conventions follow Blender: quaternions are (w, x, y, z);
an Euler order "XYZ" applies X first (matrix Rz @ Ry @ Rx); a pose bone's armature-space matrix is
    pose[b] = pose[parent] @ inv(rest[parent]) @ rest[b] @ basis[b],   basis = T(location) @ R @ S(scale)
with `rest` the bones' armature-space rest matrices (Bone.matrix_local). Bone flags that change this
(use_connect with location keys, inherit_rotation off, use_local_location off) are not modelled.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

EPS = 1e-12


@dataclass(frozen=True)
class RigRest:
    """An armature's rest pose as plain arrays.

    bone_names: (B,) names; parents: (B,) parent index or -1; rest: (B, 4, 4) armature-space rest
    matrices (Bone.matrix_local); object_matrix: (4, 4) the armature object's world matrix.
    """

    bone_names: tuple[str, ...]
    parents: tuple[int, ...]
    rest: np.ndarray
    object_matrix: np.ndarray

    def index(self, name: str) -> int:
        return self.bone_names.index(name)

    def topological_order(self) -> list[int]:
        """Bone indices with every parent before its children."""
        order: list[int] = []
        placed = [False] * len(self.parents)

        def place(bone: int) -> None:
            if placed[bone]:
                return
            parent = self.parents[bone]
            if parent >= 0:
                place(parent)
            placed[bone] = True
            order.append(bone)

        for bone in range(len(self.parents)):
            place(bone)
        return order


def normalize(vectors: np.ndarray) -> np.ndarray:
    """(..., N) vectors scaled to unit length (zero vectors stay zero)."""
    norm = np.linalg.norm(vectors, axis=-1, keepdims=True)
    return vectors / np.maximum(norm, EPS)


def cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(..., 3) x (..., 3) -> (..., 3); written out because np.cross costs more than the arithmetic."""
    out = np.empty(np.broadcast_shapes(a.shape, b.shape))
    out[..., 0] = a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1]
    out[..., 1] = a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2]
    out[..., 2] = a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]
    return out


def inverse_3x3(m: np.ndarray) -> np.ndarray:
    """(..., 3, 3) invertible matrices -> (..., 3, 3) inverses, by cofactors. Written out because a
    LAPACK call per tiny matrix (np.linalg.inv / solve) costs milliseconds on a busy machine."""
    m = np.asarray(m, dtype=np.float64)
    a, b, c = m[..., 0, 0], m[..., 0, 1], m[..., 0, 2]
    d, e, f = m[..., 1, 0], m[..., 1, 1], m[..., 1, 2]
    g, h, i = m[..., 2, 0], m[..., 2, 1], m[..., 2, 2]
    inv = np.empty(m.shape)
    inv[..., 0, 0], inv[..., 0, 1], inv[..., 0, 2] = e * i - f * h, c * h - b * i, b * f - c * e
    inv[..., 1, 0], inv[..., 1, 1], inv[..., 1, 2] = f * g - d * i, a * i - c * g, c * d - a * f
    inv[..., 2, 0], inv[..., 2, 1], inv[..., 2, 2] = d * h - e * g, b * g - a * h, a * e - b * d
    det = a * inv[..., 0, 0] + b * inv[..., 1, 0] + c * inv[..., 2, 0]
    return inv / det[..., None, None]


def affine_inverse(m: np.ndarray) -> np.ndarray:
    """(..., 4, 4) affine matrices (last row 0 0 0 1) -> (..., 4, 4) inverses."""
    m = np.asarray(m, dtype=np.float64)
    linear = inverse_3x3(m[..., :3, :3])
    out = np.zeros(m.shape)
    out[..., :3, :3] = linear
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", linear, m[..., :3, 3])
    out[..., 3, 3] = 1.0
    return out


def matrix_from_quaternion(q: np.ndarray) -> np.ndarray:
    """(..., 4) quaternions (w, x, y, z), normalised first as Blender does -> (..., 3, 3)."""
    q = normalize(np.asarray(q, dtype=np.float64))
    w, x, y, z = np.moveaxis(q, -1, 0)
    m = np.empty(q.shape[:-1] + (3, 3))
    m[..., 0, 0] = 1 - 2 * (y * y + z * z)
    m[..., 0, 1] = 2 * (x * y - w * z)
    m[..., 0, 2] = 2 * (x * z + w * y)
    m[..., 1, 0] = 2 * (x * y + w * z)
    m[..., 1, 1] = 1 - 2 * (x * x + z * z)
    m[..., 1, 2] = 2 * (y * z - w * x)
    m[..., 2, 0] = 2 * (x * z - w * y)
    m[..., 2, 1] = 2 * (y * z + w * x)
    m[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return m


def quaternion_from_matrix(m: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation matrices -> (..., 4) unit quaternions (w, x, y, z), w >= 0 where possible."""
    m = np.asarray(m, dtype=np.float64)
    trace = m[..., 0, 0] + m[..., 1, 1] + m[..., 2, 2]
    # Row k of this symmetric matrix is 4 q_k q, so the row of the largest diagonal entry (4 q_k^2)
    # divided by 2 sqrt of that entry gives q without dividing by a small component.
    k = np.empty(m.shape[:-2] + (4, 4))
    k[..., 0, 0] = 1 + trace
    k[..., 1, 1] = 1 + 2 * m[..., 0, 0] - trace
    k[..., 2, 2] = 1 + 2 * m[..., 1, 1] - trace
    k[..., 3, 3] = 1 + 2 * m[..., 2, 2] - trace
    k[..., 0, 1] = k[..., 1, 0] = m[..., 2, 1] - m[..., 1, 2]
    k[..., 0, 2] = k[..., 2, 0] = m[..., 0, 2] - m[..., 2, 0]
    k[..., 0, 3] = k[..., 3, 0] = m[..., 1, 0] - m[..., 0, 1]
    k[..., 1, 2] = k[..., 2, 1] = m[..., 0, 1] + m[..., 1, 0]
    k[..., 1, 3] = k[..., 3, 1] = m[..., 0, 2] + m[..., 2, 0]
    k[..., 2, 3] = k[..., 3, 2] = m[..., 1, 2] + m[..., 2, 1]
    diagonal = np.diagonal(k, axis1=-2, axis2=-1)
    best = np.argmax(diagonal, axis=-1)[..., None]
    row = np.take_along_axis(k, best[..., None], -2)[..., 0, :]
    q = row * (0.5 / np.sqrt(np.maximum(np.take_along_axis(diagonal, best, -1), EPS)))
    q = np.where(q[..., :1] < 0, -q, q)
    return normalize(q)


def continuous_hemispheres(q: np.ndarray) -> np.ndarray:
    """(T, ..., 4) quaternions with signs flipped so consecutive frames lie in the same hemisphere."""
    q = np.asarray(q, dtype=np.float64)
    if q.shape[0] < 2:
        return q.copy()
    # flipping frame t by the product of all sign changes up to t makes every neighbour dot >= 0
    steps = np.where(np.sum(q[1:] * q[:-1], axis=-1, keepdims=True) < 0, -1.0, 1.0)
    signs = np.concatenate([np.ones_like(steps[:1]), np.cumprod(steps, axis=0)], axis=0)
    return q * signs


def _axis_rotation(axis: str, angle: np.ndarray) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    one, zero = np.ones_like(angle), np.zeros_like(angle)
    rows = {
        "X": [[one, zero, zero], [zero, c, -s], [zero, s, c]],
        "Y": [[c, zero, s], [zero, one, zero], [-s, zero, c]],
        "Z": [[c, -s, zero], [s, c, zero], [zero, zero, one]],
    }[axis]
    return np.stack([np.stack(row, -1) for row in rows], -2)


def matrix_from_euler(angles: np.ndarray, order: str = "XYZ") -> np.ndarray:
    """(..., 3) Euler angles (x, y, z) in radians applied in `order` (first letter first) -> (..., 3, 3)."""
    angles = np.asarray(angles, dtype=np.float64)
    m = np.broadcast_to(np.eye(3), angles.shape[:-1] + (3, 3)).copy()
    for axis in order:
        m = _axis_rotation(axis, angles[..., "XYZ".index(axis)]) @ m
    return m


def matrix_from_axis_angle(axis_angle: np.ndarray) -> np.ndarray:
    """(..., 4) Blender axis-angle (angle, x, y, z) -> (..., 3, 3)."""
    axis_angle = np.asarray(axis_angle, dtype=np.float64)
    half = axis_angle[..., :1] / 2
    q = np.concatenate([np.cos(half), np.sin(half) * normalize(axis_angle[..., 1:])], -1)
    return matrix_from_quaternion(q)


def basis_matrices(location: np.ndarray, rotation: np.ndarray, scale: np.ndarray) -> np.ndarray:
    """(..., 3) location, (..., 3, 3) rotation, (..., 3) scale -> (..., 4, 4) T @ R @ S."""
    m = np.zeros(rotation.shape[:-2] + (4, 4))
    m[..., :3, :3] = rotation * np.asarray(scale)[..., None, :]
    m[..., :3, 3] = location
    m[..., 3, 3] = 1.0
    return m


def pose_matrices(rig: RigRest, basis: np.ndarray) -> np.ndarray:
    """(T, B, 4, 4) basis matrices -> (T, B, 4, 4) armature-space pose matrices (forward kinematics)."""
    pose = np.empty_like(basis, dtype=np.float64)
    rest = np.asarray(rig.rest, dtype=np.float64)
    for bone in rig.topological_order():
        parent = rig.parents[bone]
        if parent < 0:
            pose[:, bone] = rest[bone] @ basis[:, bone]
        else:
            relative = affine_inverse(rest[parent]) @ rest[bone]
            pose[:, bone] = pose[:, parent] @ relative @ basis[:, bone]
    return pose


def transform_points(matrix: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(4, 4) affine matrix applied to (..., 3) points."""
    return points @ matrix[:3, :3].T + matrix[:3, 3]
