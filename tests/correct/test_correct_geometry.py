"""Rotation helpers: round trips and conventions."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from correct.geometry import (
    angles_from_matrix,
    apply,
    d_matrix_from_angles,
    matrix_from_angles,
    matrix_to_quat,
    quat_multiply,
    quat_normalize,
    quat_to_matrix,
    rot_x,
    rot_y,
    rot_z,
)


def _random_quats(rng: np.random.Generator, n: int) -> np.ndarray:
    return quat_normalize(rng.normal(size=(n, 4)))


def test_elementary_rotations_are_counter_clockwise() -> None:
    a = np.deg2rad(90.0)
    np.testing.assert_allclose(rot_z(a) @ [1.0, 0, 0], [0, 1, 0], atol=1e-15)
    np.testing.assert_allclose(rot_x(a) @ [0, 1.0, 0], [0, 0, 1], atol=1e-15)
    np.testing.assert_allclose(rot_y(a) @ [0, 0, 1.0], [1, 0, 0], atol=1e-15)


def test_paper_eq2_matches_product() -> None:
    a, c = np.deg2rad(2.45), np.deg2rad(3.77)
    ca, sa, cc, sc = np.cos(a), np.sin(a), np.cos(c), np.sin(c)
    eq2 = np.array(
        [[cc, -sc * ca, sc * sa], [sc, ca * cc, -cc * sa], [0.0, sa, ca]]
    )  # the paper's eq. (2)
    np.testing.assert_allclose(matrix_from_angles(a, c), eq2, atol=1e-16)


def test_quat_matrix_round_trip() -> None:
    rng = np.random.default_rng(1)
    q = _random_quats(rng, 5000)
    # include the Shepperd branches: near 180° about each axis, and identity
    q = np.concatenate([q, [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]])
    q = quat_normalize(q)
    r = quat_to_matrix(q)
    q2 = matrix_to_quat(r)
    # same rotation: q2 == ±q, and w >= 0
    assert np.all(q2[:, 0] >= 0.0)
    dots = np.abs(np.sum(q * q2, axis=1))
    np.testing.assert_allclose(dots, 1.0, atol=1e-12)
    np.testing.assert_allclose(quat_to_matrix(q2), r, atol=1e-13)
    np.testing.assert_allclose(
        r @ np.swapaxes(r, 1, 2), np.broadcast_to(np.eye(3), r.shape), atol=1e-13
    )


def test_matrix_to_quat_nan_rows() -> None:
    r = np.stack([np.eye(3), np.full((3, 3), np.nan)])
    q = matrix_to_quat(r)
    np.testing.assert_array_equal(q[0], [1, 0, 0, 0])
    assert np.all(np.isnan(q[1]))


def test_quat_multiply_composes_rotations() -> None:
    rng = np.random.default_rng(2)
    q1, q2 = _random_quats(rng, 200), _random_quats(rng, 200)
    r12 = quat_to_matrix(quat_multiply(q1, q2))
    np.testing.assert_allclose(r12, quat_to_matrix(q1) @ quat_to_matrix(q2), atol=1e-13)


def test_euler_zxy_round_trip() -> None:
    rng = np.random.default_rng(3)
    n = 5000
    a = rng.uniform(-np.pi / 2 + 1e-3, np.pi / 2 - 1e-3, n)
    c = rng.uniform(-np.pi, np.pi, n)
    b = rng.uniform(-np.pi, np.pi, n)
    r = matrix_from_angles(a, c, b)
    np.testing.assert_allclose(r, rot_z(c) @ rot_x(a) @ rot_y(b), atol=1e-15)
    a2, c2, b2 = angles_from_matrix(r)
    np.testing.assert_allclose(a2, a, atol=1e-9)
    np.testing.assert_allclose(c2, c, atol=1e-9)
    np.testing.assert_allclose(b2, b, atol=1e-9)


@settings(max_examples=200, deadline=None)
@given(
    st.floats(-1.5, 1.5),
    st.floats(-3.1, 3.1),
    st.floats(-3.1, 3.1),
)
def test_euler_round_trip_hypothesis(a: float, c: float, b: float) -> None:
    a2, c2, b2 = angles_from_matrix(matrix_from_angles(a, c, b))
    np.testing.assert_allclose([a2, c2, b2], [a, c, b], atol=1e-8)


def test_derivatives_match_finite_differences() -> None:
    a, c, b = 0.3, -0.7, 0.2
    h = 1e-6
    d_a, d_c, d_b = d_matrix_from_angles(a, c, b)
    num_a = (matrix_from_angles(a + h, c, b) - matrix_from_angles(a - h, c, b)) / (2 * h)
    num_c = (matrix_from_angles(a, c + h, b) - matrix_from_angles(a, c - h, b)) / (2 * h)
    num_b = (matrix_from_angles(a, c, b + h) - matrix_from_angles(a, c, b - h)) / (2 * h)
    np.testing.assert_allclose(d_a, num_a, atol=1e-9)
    np.testing.assert_allclose(d_c, num_c, atol=1e-9)
    np.testing.assert_allclose(d_b, num_b, atol=1e-9)


def test_apply_batched() -> None:
    rng = np.random.default_rng(4)
    r = quat_to_matrix(_random_quats(rng, 3))
    t = rng.normal(size=(3, 3))
    p = rng.normal(size=(3, 5, 3))
    expected = np.stack([p[i] @ r[i].T + t[i] for i in range(3)])
    np.testing.assert_allclose(apply(r, t, p), expected, atol=1e-14)
