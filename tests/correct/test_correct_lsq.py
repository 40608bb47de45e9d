"""Weighted 6-DOF least squares, outlier rejection and the 5-DOF paper model."""

from __future__ import annotations

import numpy as np
import pytest

from correct.errors import InputShapeError
from correct.geometry import apply, matrix_from_angles, quat_normalize, quat_to_matrix
from correct.schema import Method
from correct.solvers import lsq5, lsq6, lsq6_robust, two_point


def _random_poses(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
    return quat_to_matrix(quat_normalize(rng.normal(size=(n, 4)))), rng.normal(size=(n, 3)) * 50


def test_random_transforms_recovered_exactly() -> None:
    rng = np.random.default_rng(20)
    n, k = 1000, 5
    r, t = _random_poses(rng, n)
    nominal = rng.uniform(-300.0, 300.0, size=(n, k, 3))
    fit = lsq6(nominal, apply(r, t, nominal))
    assert fit.method is Method.LSQ6
    assert not fit.degenerate.any()
    np.testing.assert_allclose(fit.rotation, r, atol=1e-9)
    np.testing.assert_allclose(fit.translation, t, atol=1e-9)
    np.testing.assert_allclose(quat_to_matrix(fit.quat_wxyz), r, atol=1e-9)
    assert np.all(fit.quat_wxyz[:, 0] >= 0.0)
    np.testing.assert_allclose(matrix_from_angles(*fit.angles.T[[0, 1, 2]]), r, atol=1e-9)
    assert np.all(fit.fit_max_mm < 1e-9)


def test_three_coplanar_points_no_reflection() -> None:
    rng = np.random.default_rng(21)
    n = 500
    r, t = _random_poses(rng, n)
    nominal = rng.uniform(-100.0, 100.0, size=(n, 3, 3))
    fit = lsq6(nominal, apply(r, t, nominal))
    assert not fit.degenerate.any()
    np.testing.assert_allclose(np.linalg.det(fit.rotation), 1.0, atol=1e-12)
    np.testing.assert_allclose(fit.rotation, r, atol=1e-9)


def test_tilt_about_y_recovered_by_lsq6_not_two_point() -> None:
    a, c, b = np.deg2rad([0.8, -1.2, 1.5])
    r = matrix_from_angles(a, c, b)
    t = np.array([0.4, -0.3, 0.2])
    nominal = np.array([[[0, 0, 0], [400, 0, 0], [0, 300, 0], [400, 300, 20], [200, 150, 40.0]]])
    measured = nominal @ r.T + t
    fit = lsq6(nominal, measured)
    np.testing.assert_allclose(np.rad2deg(fit.angles[0]), [0.8, -1.2, 1.5], atol=1e-9)
    np.testing.assert_allclose(fit.translation[0], t, atol=1e-9)
    # The paper's model has no B: two points cannot represent the tilt.
    fit2 = two_point(nominal[:, [0, 2]], measured[:, [0, 2]])
    tilt_error = np.max(
        np.linalg.norm(apply(fit2.rotation, fit2.translation, nominal) - measured, axis=-1)
    )
    assert tilt_error > 1.0  # mm: 1.5° over 400 mm


def test_collinear_points_degenerate() -> None:
    line = np.linspace(0.0, 1.0, 4)[:, None] * np.array([100.0, 50.0, 10.0])
    nominal = np.stack([line, line.copy()])
    nominal[1, 2] += [0.0, 0.0, 5.0]  # second part: not collinear
    measured = nominal + np.array([0.1, 0.2, 0.3])
    fit = lsq6(nominal, measured)
    assert fit.degenerate.tolist() == [True, False]
    assert fit.reason[0].startswith("collinear points")
    assert np.all(np.isnan(fit.translation[0])) and np.all(np.isnan(fit.sigma[0]))
    np.testing.assert_allclose(fit.translation[1], [0.1, 0.2, 0.3], atol=1e-9)


def test_fewer_than_three_points_degenerate() -> None:
    nominal = np.array([[[0, 0, 0], [100, 0, 0], [0, 100, 0.0]]])
    fit = lsq6(nominal, nominal, mask=np.array([[True, True, False]]))
    assert fit.degenerate.tolist() == [True]
    assert "fewer than 3" in fit.reason[0]


def test_weights_downweight_noisy_point() -> None:
    rng = np.random.default_rng(22)
    nominal = rng.uniform(-100, 100, size=(1, 6, 3))
    measured = nominal.copy()
    measured[0, 0] += [0.05, 0.0, 0.0]  # consistent with its large sigma
    sigma = np.array([[1.0, 1e-3, 1e-3, 1e-3, 1e-3, 1e-3]])
    weighted = lsq6(nominal, measured, sigma)
    equal = lsq6(nominal, measured)
    assert np.abs(weighted.translation).max() < np.abs(equal.translation).max() / 100


def test_outlier_flagged_and_transform_recovered() -> None:
    rng = np.random.default_rng(23)
    n, k = 200, 6
    r, t = _random_poses(rng, n)
    nominal = rng.uniform(-200.0, 200.0, size=(n, k, 3))
    sigma = np.full((n, k), 0.002)
    measured = apply(r, t, nominal) + rng.normal(size=(n, k, 3)) * 0.002
    bad = rng.integers(0, k, size=n)
    direction = quat_normalize(rng.normal(size=(n, 4)))[:, 1:]
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    measured[np.arange(n), bad] += 2.0 * direction  # a planted 2 mm outlier per part
    fit = lsq6_robust(nominal, measured, sigma)
    expected = np.zeros((n, k), dtype=bool)
    expected[np.arange(n), bad] = True
    np.testing.assert_array_equal(fit.outlier, expected)
    np.testing.assert_array_equal(fit.n_outliers, 1)
    np.testing.assert_allclose(fit.rotation, r, atol=1e-4)
    np.testing.assert_allclose(fit.translation, t, atol=0.01)
    # the outlier's residual against the final fit shows it; the others fit
    np.testing.assert_allclose(fit.residual_mm[expected], 2.0, atol=0.02)
    assert np.all(fit.fit_max_mm < 0.02)


def test_no_false_outliers_on_clean_data() -> None:
    rng = np.random.default_rng(24)
    n, k = 300, 7
    r, t = _random_poses(rng, n)
    nominal = rng.uniform(-200.0, 200.0, size=(n, k, 3))
    measured = apply(r, t, nominal) + rng.normal(size=(n, k, 3)) * 0.001
    fit = lsq6_robust(nominal, measured, np.full((n, k), 0.001))
    assert fit.outlier.sum() == 0


def test_two_outliers_both_removed() -> None:
    rng = np.random.default_rng(25)
    nominal = rng.uniform(-200.0, 200.0, size=(1, 8, 3))
    measured = nominal + np.array([0.3, -0.2, 0.1])
    measured[0, 2] += [0.0, 0.0, 1.5]
    measured[0, 6] += [-1.0, 0.5, 0.0]
    fit = lsq6_robust(nominal, measured, np.full((1, 8), 0.001))
    assert np.flatnonzero(fit.outlier[0]).tolist() == [2, 6]
    np.testing.assert_allclose(fit.translation[0], [0.3, -0.2, 0.1], atol=1e-9)


def test_lsq5_matches_paper_model_on_all_points() -> None:
    rng = np.random.default_rng(26)
    n, k = 300, 5
    a = rng.uniform(-0.05, 0.05, n)
    c = rng.uniform(-0.05, 0.05, n)
    r = matrix_from_angles(a, c)
    t = rng.normal(size=(n, 3))
    nominal = rng.uniform(-200.0, 200.0, size=(n, k, 3))
    fit = lsq5(nominal, apply(r, t, nominal))
    assert fit.method is Method.LSQ5 and not fit.degenerate.any()
    np.testing.assert_allclose(fit.angles[:, 0], a, atol=1e-9)
    np.testing.assert_allclose(fit.angles[:, 1], c, atol=1e-9)
    np.testing.assert_array_equal(fit.angles[:, 2], 0.0)
    np.testing.assert_allclose(fit.translation, t, atol=1e-9)


def test_lsq5_collinear_points_use_two_point_start() -> None:
    line = np.linspace(0.0, 1.0, 3)[:, None] * np.array([50.0, 300.0, 0.0])
    nominal = line[None]
    r = matrix_from_angles(np.deg2rad(1.0), np.deg2rad(2.0))
    fit = lsq5(nominal, nominal @ r.T + [0.1, 0.2, 0.3])
    assert not fit.degenerate.any()
    np.testing.assert_allclose(np.rad2deg(fit.angles[0, :2]), [1.0, 2.0], atol=1e-9)


def test_lsq6_shape_errors() -> None:
    with pytest.raises(InputShapeError, match=r"measured: expected shape \(1, 4, 3\)"):
        lsq6(np.zeros((1, 4, 3)), np.zeros((1, 3, 3)))
    with pytest.raises(InputShapeError, match="finite"):
        lsq6(np.full((1, 4, 3), np.nan), np.zeros((1, 4, 3)))
    with pytest.raises(InputShapeError, match="mask"):
        lsq6(np.zeros((1, 4, 3)), np.zeros((1, 4, 3)), mask=np.ones((1, 3), dtype=bool))
