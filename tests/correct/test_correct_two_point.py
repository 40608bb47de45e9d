"""The paper's closed-form two-point solution (Zhao & Xiao 2015)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from correct.errors import InputShapeError
from correct.geometry import matrix_from_angles
from correct.schema import Method
from correct.solvers import PoseFit, two_point

# The paper's case (section 4): A = 2.45°, C = 3.77°, P_off = [0.11, 0.23, 0.35] mm.
A_DEG, C_DEG = 2.45, 3.77
P_OFF = np.array([0.11, 0.23, 0.35])
R_PAPER = matrix_from_angles(np.deg2rad(A_DEG), np.deg2rad(C_DEG))


def _measure(nominal: np.ndarray, noise_mm: float = 0.0, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return nominal @ R_PAPER.T + P_OFF + rng.normal(size=nominal.shape) * noise_mm


def _errors(fit: PoseFit, ok: np.ndarray) -> tuple[float, float, float]:
    e_a = np.max(np.abs(np.rad2deg(fit.angles[ok, 0]) - A_DEG))
    e_c = np.max(np.abs(np.rad2deg(fit.angles[ok, 1]) - C_DEG))
    e_p = np.max(np.abs(fit.translation[ok] - P_OFF))
    return float(e_a), float(e_c), float(e_p)


def _bottom_plane_pairs(n: int, seed: int) -> np.ndarray:
    """Point pairs on the workpiece's bottom plane z = 0 (the paper's M-x'y' plane).

    A 500 mm x 500 mm part centred on its origin; pairs 50..500 mm apart whose
    y-difference — the lever that observes A through eq. (7) — is at least 150 mm.
    """
    rng = np.random.default_rng(seed)
    cand = rng.uniform(-250.0, 250.0, size=(20 * n, 2, 3))
    cand[..., 2] = 0.0
    d = cand[:, 1] - cand[:, 0]
    length = np.linalg.norm(d, axis=1)
    keep = (length >= 50.0) & (length <= 500.0) & (np.abs(d[:, 1]) >= 150.0)
    pairs = cand[keep][:n]
    assert pairs.shape[0] == n
    return pairs


def test_paper_case_exact_bottom_plane() -> None:
    nominal = _bottom_plane_pairs(1000, seed=10)
    fit = two_point(nominal, _measure(nominal))
    assert fit.method is Method.TWO_POINT
    assert not fit.degenerate.any()
    e_a, e_c, e_p = _errors(fit, fit.ok)
    assert e_a < 1e-9 and e_c < 1e-9 and e_p < 1e-9
    np.testing.assert_array_equal(fit.angles[:, 2], 0.0)
    assert np.all(fit.fit_max_mm < 1e-9)


def test_paper_case_exact_general_pairs() -> None:
    """Pairs anywhere in a 500 mm cube: every non-degenerate pair is exact.

    The degenerate ones are exactly those with two valid roots of eq. (8).
    """
    rng = np.random.default_rng(11)
    nominal = rng.uniform(-250.0, 250.0, size=(2000, 2, 3))
    fit = two_point(nominal, _measure(nominal))
    assert fit.ok.sum() > 1800
    e_a, e_c, e_p = _errors(fit, fit.ok)
    assert e_a < 1e-9 and e_c < 1e-9 and e_p < 1e-9
    for reason in np.asarray(fit.reason)[fit.degenerate]:
        assert "ambiguous" in reason
    assert np.all(np.isnan(fit.translation[fit.degenerate]))


def test_paper_case_with_01um_noise() -> None:
    """0.1 µm Gaussian noise (the paper's CMM accuracy) on every measured coordinate."""
    nominal = _bottom_plane_pairs(1000, seed=12)
    sigma = np.full(nominal.shape[:2], 1e-4)
    fit = two_point(nominal, _measure(nominal, 1e-4, seed=13), sigma)
    assert not fit.degenerate.any()
    e_a, e_c, e_p = _errors(fit, fit.ok)
    assert e_a < 0.001, e_a
    assert e_c < 0.001, e_c
    assert e_p < 0.001, e_p


def test_negative_angles_and_spurious_root_rejected() -> None:
    """Eq. (8)'s second root satisfies only the squared eq. (7); it is never chosen."""
    rng = np.random.default_rng(14)
    nominal = rng.uniform(-200.0, 200.0, size=(500, 2, 3))
    nominal[:, :, 2] = rng.uniform(0.0, 30.0, size=(500, 2))  # shallow features
    r = matrix_from_angles(np.deg2rad(-4.0), np.deg2rad(-8.0))
    measured = nominal @ r.T + [1.0, -2.0, 0.5]
    fit = two_point(nominal, measured)
    ok = fit.ok
    assert ok.sum() > 450
    np.testing.assert_allclose(np.rad2deg(fit.angles[ok, 0]), -4.0, atol=1e-9)
    np.testing.assert_allclose(np.rad2deg(fit.angles[ok, 1]), -8.0, atol=1e-9)


def test_difference_along_x_is_degenerate() -> None:
    nominal = np.array([[[0.0, 10.0, 0.0], [200.0, 10.0, 0.0]]])
    fit = two_point(nominal, _measure(nominal))
    assert fit.degenerate.tolist() == [True]
    assert "A undetermined" in fit.reason[0]
    assert np.all(np.isnan(fit.translation)) and np.all(np.isnan(fit.angles))
    assert np.isnan(fit.fit_rms_mm[0])


def test_vertical_pair_sign_ambiguous() -> None:
    nominal = np.array([[[20.0, 30.0, 0.0], [20.0, 30.0, 100.0]]])
    fit = two_point(nominal, _measure(nominal))
    assert fit.degenerate.tolist() == [True]
    assert "sign of A ambiguous" in fit.reason[0]
    assert "eq. (7)" in fit.reason[0]


def test_xz_plane_pair_sign_ambiguous() -> None:
    # d_nom in the x-z plane: z_m = z_o cos A fixes only |A|.
    nominal = np.array([[[0.0, 0.0, 0.0], [300.0, 0.0, 50.0]]])
    fit = two_point(nominal, _measure(nominal))
    assert fit.degenerate.tolist() == [True]
    assert "ambiguous" in fit.reason[0]


def test_coincident_points() -> None:
    nominal = np.array([[[5.0, 5.0, 5.0], [5.0, 5.0, 5.0]]])
    fit = two_point(nominal, _measure(nominal))
    assert fit.degenerate.tolist() == [True]
    assert "coincident" in fit.reason[0]


def test_shape_errors_quote_input() -> None:
    with pytest.raises(InputShapeError, match=r"2 points per part, received 3"):
        two_point(np.zeros((1, 3, 3)), np.zeros((1, 3, 3)))
    with pytest.raises(InputShapeError, match=r"shape \(4, 3\)"):
        two_point(np.zeros((4, 3)), np.zeros((4, 3)))
    with pytest.raises(InputShapeError, match="sigma_mm"):
        two_point(np.ones((1, 2, 3)), np.ones((1, 2, 3)), np.full((1, 2), -1.0))


def test_inputs_not_mutated() -> None:
    nominal = _bottom_plane_pairs(10, seed=15)
    measured = _measure(nominal)
    n0, m0 = nominal.copy(), measured.copy()
    two_point(nominal, measured)
    np.testing.assert_array_equal(nominal, n0)
    np.testing.assert_array_equal(measured, m0)


coords = hnp.arrays(np.float64, (1, 2, 3), elements=st.floats(-300, 300, width=64))


@settings(max_examples=300, deadline=None)
@given(coords, st.floats(-0.1, 0.1), st.floats(-0.2, 0.2), st.floats(0.0, 0.01))
def test_never_nan_with_ok_status(nominal: np.ndarray, a: float, c: float, noise: float) -> None:
    r = matrix_from_angles(a, c)
    rng = np.random.default_rng(0)
    measured = nominal @ r.T + P_OFF + rng.normal(size=nominal.shape) * noise
    fit = two_point(nominal, measured, np.full((1, 2), noise))
    if fit.ok[0]:
        assert np.all(np.isfinite(fit.angles)) and np.all(np.isfinite(fit.translation))
        assert np.all(np.isfinite(fit.quat_wxyz)) and np.isfinite(fit.fit_rms_mm[0])
        assert fit.reason[0] == ""
    else:
        assert np.all(np.isnan(fit.translation)) and fit.reason[0] != ""
