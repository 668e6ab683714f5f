"""Quaternion, rotation-matrix, 6D and Euler helpers."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from backend.motion import quaternion as quat

finite = st.floats(-1.0, 1.0, allow_nan=False)
quaternions = arrays(np.float64, (8, 4), elements=finite).filter(lambda q: np.all(np.linalg.norm(q, axis=-1) > 0.1))
vectors = arrays(np.float64, (8, 3), elements=st.floats(-5.0, 5.0, allow_nan=False))


@settings(max_examples=60, deadline=None)
@given(quaternions, quaternions, vectors)
def test_quaternions_act_like_their_matrices(a, b, v):
    a, b = quat.qnormalize(a), quat.qnormalize(b)
    ma, mb = quat.quaternion_to_matrix(a), quat.quaternion_to_matrix(b)
    assert np.allclose(quat.quaternion_to_matrix(quat.qmul(a, b)), ma @ mb, atol=1e-9)
    assert np.allclose(quat.qrot(a, v), np.einsum("nij,nj->ni", ma, v), atol=1e-9)
    assert np.allclose(quat.qrot(quat.qinv(a), quat.qrot(a, v)), v, atol=1e-9)
    back = quat.matrix_to_quaternion(ma)
    assert np.allclose(np.abs(np.sum(back * a, axis=-1)), 1.0, atol=1e-9)


@settings(max_examples=60, deadline=None)
@given(quaternions)
def test_cont6d_is_the_first_two_matrix_columns_and_round_trips(q):
    q = quat.qnormalize(q)
    m = quat.quaternion_to_matrix(q)
    d6 = quat.quaternion_to_cont6d(q)
    assert np.allclose(d6[:, :3], m[:, :, 0]) and np.allclose(d6[:, 3:], m[:, :, 1])
    assert np.allclose(quat.cont6d_to_matrix(d6), m, atol=1e-9)
    assert np.allclose(np.abs(np.sum(quat.cont6d_to_quaternion(d6) * q, axis=-1)), 1.0, atol=1e-9)


@settings(max_examples=60, deadline=None)
@given(vectors, vectors)
def test_between_takes_one_direction_to_the_other(u, v):
    keep = (np.linalg.norm(u, axis=-1) > 1e-3) & (np.linalg.norm(v, axis=-1) > 1e-3)
    u, v = u[keep], v[keep]
    q = quat.qbetween(u, v)
    assert np.all(q[:, 0] >= 0)
    turned = quat.qrot(q, u)
    unit = lambda x: x / np.linalg.norm(x, axis=-1, keepdims=True)  # noqa: E731
    assert np.allclose(unit(turned), unit(v), atol=1e-7)


def test_between_handles_opposite_and_zero_vectors():
    q = quat.qbetween(np.array([[0.0, 1.0, 0.0]]), np.array([[0.0, -2.0, 0.0]]))
    assert np.allclose(quat.qrot(q, np.array([0.0, 1.0, 0.0])), [[0.0, -1.0, 0.0]])
    # opposite vectors of any length along any axis (hypothesis found (0.5, 0, 0) -> (-1, 0, 0))
    starts = np.array([[0.5, 0, 0], [3.0, 0, 0], [0, 0.2, 0], [0, 0, -4.0], [0.3, -0.3, 0.1]])
    q = quat.qbetween(starts, -2.0 * starts)
    assert np.all(np.isfinite(q)) and np.all(q[:, 0] >= 0)
    assert np.allclose(quat.qrot(q, starts), -starts)
    assert np.allclose(quat.qbetween(np.zeros(3), np.ones(3)), [1, 0, 0, 0])


@pytest.mark.parametrize("order", ["XYZ", "XZY", "YXZ", "YZX", "ZXY", "ZYX"])
def test_euler_solutions_rebuild_the_matrix(order):
    rng = np.random.default_rng(0)
    m = quat.quaternion_to_matrix(quat.qnormalize(rng.normal(size=(200, 4))))
    for angles in quat.euler_solutions(m, order):
        assert np.allclose(quat.euler_to_matrix(angles, order), m, atol=1e-9)
    # a rotation about one axis is that axis' angle
    only_y = quat.euler_to_matrix(np.array([0.0, 0.3, 0.0]), order)
    assert np.allclose(quat.matrix_to_euler(only_y, order), [0.0, 0.3, 0.0])


def test_qfix_makes_consecutive_frames_agree_and_keeps_rotations():
    rng = np.random.default_rng(1)
    q = quat.qnormalize(rng.normal(size=(30, 3, 4)) * 0.05 + [1, 0, 0, 0])
    flipped = q * np.where(rng.random((30, 3, 1)) < 0.5, -1.0, 1.0)
    fixed = quat.qfix(flipped)
    assert np.all(np.sum(fixed[1:] * fixed[:-1], axis=-1) >= 0)
    assert np.allclose(np.abs(fixed), np.abs(q))


def test_y_rotation_helpers():
    angles = np.linspace(-3.0, 3.0, 13)
    q = quat.y_rotation(angles)
    assert np.allclose(quat.y_angle(q), angles)
    # +Z turns towards +X for a positive angle
    assert np.allclose(quat.qrot(quat.y_rotation(np.array(np.pi / 2)), [0.0, 0.0, 1.0]), [1.0, 0.0, 0.0])
