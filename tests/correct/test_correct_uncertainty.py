"""First-order uncertainty against Monte Carlo."""

from __future__ import annotations

import numpy as np

from correct.geometry import apply, matrix_from_angles, quat_to_matrix
from correct.solvers import lsq6, two_point

TRIALS = 2000


def _ratio(empirical: np.ndarray, predicted: np.ndarray) -> np.ndarray:
    return empirical / predicted


def test_two_point_sigma_matches_monte_carlo() -> None:
    rng = np.random.default_rng(30)
    sigma = 0.01
    r = matrix_from_angles(np.deg2rad(2.45), np.deg2rad(3.77))
    pair = np.array([[-120.0, -150.0, 5.0], [180.0, 200.0, 40.0]])
    nominal = np.broadcast_to(pair, (TRIALS, 2, 3))
    measured = nominal @ r.T + [0.11, 0.23, 0.35] + rng.normal(size=nominal.shape) * sigma
    fit = two_point(nominal, measured, np.full((TRIALS, 2), sigma))
    assert not fit.degenerate.any()
    est = np.column_stack([fit.angles[:, :2], fit.translation])
    empirical = np.std(est, axis=0, ddof=1)
    predicted = fit.sigma[0, [0, 1, 3, 4, 5]]
    np.testing.assert_allclose(_ratio(empirical, predicted), 1.0, atol=0.10)
    assert np.isnan(fit.sigma[:, 2]).all()  # no B in the paper's model


def test_lsq6_sigma_matches_monte_carlo() -> None:
    rng = np.random.default_rng(31)
    k = 6
    sigma = rng.uniform(0.002, 0.02, size=k)
    r = quat_to_matrix([0.999, 0.01, -0.02, 0.03])
    t = np.array([1.0, -2.0, 0.5])
    base = rng.uniform(-200.0, 200.0, size=(k, 3))
    nominal = np.broadcast_to(base, (TRIALS, k, 3))
    measured = apply(np.broadcast_to(r, (TRIALS, 3, 3)), np.broadcast_to(t, (TRIALS, 3)), nominal)
    measured = measured + rng.normal(size=nominal.shape) * sigma[None, :, None]
    fit = lsq6(nominal, measured, np.broadcast_to(sigma, (TRIALS, k)))
    est = np.column_stack([fit.angles, fit.translation])
    empirical = np.std(est, axis=0, ddof=1)
    np.testing.assert_allclose(_ratio(empirical, fit.sigma[0]), 1.0, atol=0.10)


def test_unknown_sigma_gives_nan_sigmas() -> None:
    rng = np.random.default_rng(32)
    nominal = rng.uniform(-100, 100, size=(2, 4, 3))
    sigma = np.array([[0.01, 0.01, 0.01, 0.01], [0.01, 0.0, 0.01, 0.01]])
    fit = lsq6(nominal, nominal + 0.1, sigma)
    assert np.all(np.isfinite(fit.sigma[0])) and np.all(np.isnan(fit.sigma[1]))
    fit2 = two_point(nominal[:, :2], nominal[:, :2] + 0.1)
    assert np.all(np.isnan(fit2.sigma))
