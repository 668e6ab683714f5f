"""Quaternion math for motion, vectorised over any leading dimensions.

Quaternions are (w, x, y, z) arrays of shape (..., 4), vectors (..., 3), rotation matrices
(..., 3, 3). A quaternion q rotates v as q v q^-1; `qmul(a, b)` is the rotation b followed by a.
The continuous 6D representation is HumanML3D's (`quaternion_to_cont6d`): the first two
*columns* of the rotation matrix, concatenated as [m00, m10, m20, m01, m11, m21].

Everything is float64 numpy; inputs are broadcast against each other.
"""

from __future__ import annotations

import numpy as np

_EPS = 1e-12


def _as_float(a: np.ndarray) -> np.ndarray:
    return np.asarray(a, dtype=np.float64)


def identity(shape: tuple[int, ...] = ()) -> np.ndarray:
    """(*shape, 4) identity quaternions."""
    q = np.zeros(tuple(shape) + (4,))
    q[..., 0] = 1.0
    return q


def qnormalize(q: np.ndarray) -> np.ndarray:
    """(..., 4) unit quaternions."""
    q = _as_float(q)
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def qinv(q: np.ndarray) -> np.ndarray:
    """(..., 4) conjugate, the inverse of a unit quaternion."""
    q = _as_float(q)
    return q * np.array([1.0, -1.0, -1.0, -1.0])


def qmul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(..., 4) Hamilton product a * b (apply b, then a)."""
    a, b = np.broadcast_arrays(_as_float(a), _as_float(b))
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack(
        (
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ),
        axis=-1,
    )


def qrot(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """(..., 3) vectors v rotated by unit quaternions q (shapes broadcast)."""
    q, v = _as_float(q), _as_float(v)
    qvec = q[..., 1:]
    uv = np.cross(qvec, v)
    uuv = np.cross(qvec, uv)
    return v + 2.0 * (q[..., :1] * uv + uuv)


def qbetween(v0: np.ndarray, v1: np.ndarray) -> np.ndarray:
    """(..., 4) shortest-arc rotation taking direction v0 to direction v1.

    Same construction as HumanML3D (w = |v0||v1| + v0.v1, xyz = v0 x v1, normalised), so w >= 0.
    Where HumanML3D would divide by zero we return a defined rotation instead: identity when a
    vector is zero, a half turn about an axis perpendicular to v0 when the two are opposite.
    """
    v0, v1 = np.broadcast_arrays(_as_float(v0), _as_float(v1))
    xyz = np.cross(v0, v1)
    n0 = np.linalg.norm(v0, axis=-1)
    n1 = np.linalg.norm(v1, axis=-1)
    w = n0 * n1 + np.sum(v0 * v1, axis=-1)
    q = np.concatenate([w[..., None], xyz], axis=-1)
    norm = np.linalg.norm(q, axis=-1)
    degenerate = norm <= _EPS * np.maximum(n0 * n1, _EPS)
    if np.any(degenerate):
        q = q.copy()
        zero = degenerate & ((n0 <= _EPS) | (n1 <= _EPS))
        opposite = degenerate & ~zero
        q[zero] = np.array([1.0, 0.0, 0.0, 0.0])
        if np.any(opposite):
            q[opposite] = np.concatenate(
                [np.zeros(v0[opposite].shape[:-1] + (1,)), _perpendicular(v0[opposite])], axis=-1
            )
        norm = np.linalg.norm(q, axis=-1)
    return q / norm[..., None]


def _perpendicular(v: np.ndarray) -> np.ndarray:
    """(..., 3) unit vectors perpendicular to (nonzero) v."""
    # the axis of v's smallest component is never parallel to v, whatever v's length
    helper = np.eye(3)[np.argmin(np.abs(v), axis=-1)]
    p = np.cross(v, helper)
    return p / np.linalg.norm(p, axis=-1, keepdims=True)


def quaternion_to_matrix(q: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation matrices of quaternions (normalised on the way, as HumanML3D does)."""
    q = _as_float(q)
    w, x, y, z = np.moveaxis(q, -1, 0)
    two_s = 2.0 / np.sum(q * q, axis=-1)
    m = np.stack(
        (
            1 - two_s * (y * y + z * z),
            two_s * (x * y - z * w),
            two_s * (x * z + y * w),
            two_s * (x * y + z * w),
            1 - two_s * (x * x + z * z),
            two_s * (y * z - x * w),
            two_s * (x * z - y * w),
            two_s * (y * z + x * w),
            1 - two_s * (x * x + y * y),
        ),
        axis=-1,
    )
    return m.reshape(q.shape[:-1] + (3, 3))


def matrix_to_quaternion(m: np.ndarray) -> np.ndarray:
    """(..., 4) unit quaternions (w >= 0) of rotation matrices (..., 3, 3).

    Picks the numerically largest of the four candidate components per matrix (Shepperd's method),
    so it is accurate for every rotation, including half turns.
    """
    m = _as_float(m)
    m00, m11, m22 = m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]
    trace = m00 + m11 + m22
    candidates = np.stack([trace, m00, m11, m22], axis=-1)
    best = np.argmax(candidates, axis=-1)
    q = np.empty(m.shape[:-2] + (4,))
    # w largest
    s = np.sqrt(np.maximum(1.0 + trace, _EPS)) * 2.0
    qw = np.stack(
        [
            0.25 * s,
            (m[..., 2, 1] - m[..., 1, 2]) / s,
            (m[..., 0, 2] - m[..., 2, 0]) / s,
            (m[..., 1, 0] - m[..., 0, 1]) / s,
        ],
        axis=-1,
    )
    s = np.sqrt(np.maximum(1.0 + m00 - m11 - m22, _EPS)) * 2.0
    qx = np.stack(
        [
            (m[..., 2, 1] - m[..., 1, 2]) / s,
            0.25 * s,
            (m[..., 0, 1] + m[..., 1, 0]) / s,
            (m[..., 0, 2] + m[..., 2, 0]) / s,
        ],
        axis=-1,
    )
    s = np.sqrt(np.maximum(1.0 - m00 + m11 - m22, _EPS)) * 2.0
    qy = np.stack(
        [
            (m[..., 0, 2] - m[..., 2, 0]) / s,
            (m[..., 0, 1] + m[..., 1, 0]) / s,
            0.25 * s,
            (m[..., 1, 2] + m[..., 2, 1]) / s,
        ],
        axis=-1,
    )
    s = np.sqrt(np.maximum(1.0 - m00 - m11 + m22, _EPS)) * 2.0
    qz = np.stack(
        [
            (m[..., 1, 0] - m[..., 0, 1]) / s,
            (m[..., 0, 2] + m[..., 2, 0]) / s,
            (m[..., 1, 2] + m[..., 2, 1]) / s,
            0.25 * s,
        ],
        axis=-1,
    )
    for index, cand in enumerate((qw, qx, qy, qz)):
        sel = best == index
        q[sel] = cand[sel]
    q = q * np.where(q[..., :1] < 0, -1.0, 1.0)
    return qnormalize(q)


def quaternion_to_cont6d(q: np.ndarray) -> np.ndarray:
    """(..., 6) HumanML3D continuous 6D: the first two columns of the rotation matrix."""
    m = quaternion_to_matrix(q)
    return np.concatenate([m[..., 0], m[..., 1]], axis=-1)


def cont6d_to_matrix(d6: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation matrices from continuous 6D (Gram-Schmidt as HumanML3D does)."""
    d6 = _as_float(d6)
    x_raw, y_raw = d6[..., 0:3], d6[..., 3:6]
    x = x_raw / np.linalg.norm(x_raw, axis=-1, keepdims=True)
    z = np.cross(x, y_raw)
    z = z / np.linalg.norm(z, axis=-1, keepdims=True)
    y = np.cross(z, x)
    return np.stack([x, y, z], axis=-1)


def cont6d_to_quaternion(d6: np.ndarray) -> np.ndarray:
    """(..., 4) quaternions (w >= 0) from continuous 6D."""
    return matrix_to_quaternion(cont6d_to_matrix(d6))


def qfix(q: np.ndarray) -> np.ndarray:
    """(T, ..., 4) quaternions with signs flipped so consecutive frames (axis 0) have dot >= 0."""
    q = _as_float(q)
    result = q.copy()
    if q.shape[0] < 2:
        return result
    flips = np.sum(q[1:] * q[:-1], axis=-1) < 0
    odd = (np.cumsum(flips, axis=0) % 2).astype(bool)
    result[1:][odd] *= -1.0
    return result


def y_rotation(angle: np.ndarray) -> np.ndarray:
    """(..., 4) rotations by `angle` radians about +Y (right-handed: +Z turns towards +X)."""
    angle = _as_float(angle)
    q = np.zeros(angle.shape + (4,))
    q[..., 0] = np.cos(angle / 2.0)
    q[..., 2] = np.sin(angle / 2.0)
    return q


def y_angle(q: np.ndarray) -> np.ndarray:
    """(...) angle in (-pi, pi] about +Y of rotations that are (close to) pure Y rotations."""
    q = _as_float(q)
    return 2.0 * np.arctan2(q[..., 2], q[..., 0])


def axis_angle_to_quaternion(axis_angle: np.ndarray) -> np.ndarray:
    """(..., 4) quaternions from rotation vectors (..., 3) (axis times angle in radians)."""
    axis_angle = _as_float(axis_angle)
    angle = np.linalg.norm(axis_angle, axis=-1, keepdims=True)
    # sinc keeps small angles exact: sin(a/2)/a -> 1/2
    scale = 0.5 * np.sinc(angle / (2.0 * np.pi))
    return np.concatenate([np.cos(angle / 2.0), axis_angle * scale], axis=-1)


def quaternion_to_euler(q: np.ndarray, order: str = "XYZ") -> np.ndarray:
    """(..., 3) Euler angles in radians, (x, y, z) angles, for intrinsic-to-the-parent order.

    `order` names the axes in the order they are applied to a vector: "XYZ" means
    R = Rz @ Ry @ Rx (Blender's XYZ Euler, and BVH channels written "Zrotation Yrotation Xrotation").
    """
    return matrix_to_euler(quaternion_to_matrix(q), order)


def matrix_to_euler(m: np.ndarray, order: str = "XYZ") -> np.ndarray:
    """(..., 3) (x, y, z) Euler angles of rotation matrices; see `quaternion_to_euler`."""
    return euler_solutions(m, order)[0]


def euler_solutions(m: np.ndarray, order: str = "XYZ") -> tuple[np.ndarray, np.ndarray]:
    """Both Euler decompositions (each (..., 3), (x, y, z) angles) of rotation matrices.

    For R = R_k @ R_j @ R_i (i applied first, `order` = i j k), the middle angle is
    asin(+-R[k, i]) and the two solutions differ by taking pi minus it.
    """
    order = order.upper()
    if sorted(order) != ["X", "Y", "Z"]:
        raise ValueError(f"Euler order must be a permutation of XYZ, got {order!r}")
    m = _as_float(m)
    i, j, k = ("XYZ".index(c) for c in order)
    # parity of the permutation (i, j, k): +1 for cyclic orders
    sign = 1.0 if (j - i) % 3 == 1 else -1.0
    sin_b = np.clip(-sign * m[..., k, i], -1.0, 1.0)
    b1 = np.arcsin(sin_b)
    b2 = np.pi - b1
    solutions = []
    for b in (b1, b2):
        cb = np.cos(b)
        gimbal = np.abs(cb) < 1e-9
        safe = np.where(gimbal, 1.0, cb)
        a = np.arctan2(sign * m[..., k, j] / safe, m[..., k, k] / safe)
        c = np.arctan2(sign * m[..., j, i] / safe, m[..., i, i] / safe)
        # at gimbal lock put the whole remaining rotation in the last angle
        a_g = np.zeros_like(a)
        c_g = np.arctan2(-sign * m[..., i, j], m[..., j, j])
        a = np.where(gimbal, a_g, a)
        c = np.where(gimbal, c_g, c)
        angles = np.empty(m.shape[:-2] + (3,))
        angles[..., i] = a
        angles[..., j] = b
        angles[..., k] = c
        solutions.append(angles)
    return solutions[0], solutions[1]


def euler_to_matrix(angles: np.ndarray, order: str = "XYZ") -> np.ndarray:
    """(..., 3, 3) rotation matrices from (x, y, z) Euler angles; see `quaternion_to_euler`."""
    angles = _as_float(angles)
    order = order.upper()
    if sorted(order) != ["X", "Y", "Z"]:
        raise ValueError(f"Euler order must be a permutation of XYZ, got {order!r}")
    mats = {}
    for axis, name in enumerate("XYZ"):
        a = angles[..., axis]
        c, s = np.cos(a), np.sin(a)
        m = np.zeros(a.shape + (3, 3))
        p, r = [(1, 2), (2, 0), (0, 1)][axis]
        m[..., axis, axis] = 1.0
        m[..., p, p] = c
        m[..., r, r] = c
        m[..., p, r] = -s
        m[..., r, p] = s
        mats[name] = m
    result = mats[order[0]]
    for name in order[1:]:
        result = mats[name] @ result
    return result
