"""The method family: lsq5, constrained best fits, conditioning, robust wrappers."""

from __future__ import annotations

import numpy as np
import pytest

from correct.errors import InputShapeError
from correct.geometry import apply, matrix_from_angles, quat_normalize, quat_to_matrix
from correct.schema import Method
from correct.solvers import (
    _CHUNK,
    PoseFit,
    lsq5,
    lsq6,
    lsq_constrained,
    robust,
    two_point,
)

PLATE = np.array(
    [[-200, -120, 0], [210, -110, 0], [190, 130, 0], [-180, 140, 0], [0, 0, 35.0]]
)  # a 400 x 260 mm plate with a boss


def _measure(nominal: np.ndarray, r: np.ndarray, t: np.ndarray) -> np.ndarray:
    return np.einsum("...ij,...kj->...ki", r, nominal) + t[..., None, :]


def _angle_errors(fit: PoseFit, a: np.ndarray, c: np.ndarray) -> np.ndarray:
    return np.abs(np.stack([fit.angles[:, 0] - a, fit.angles[:, 1] - c], axis=1))


# --------------------------------------------------------------------------- lsq5


def test_lsq5_two_points_exact_equals_two_point() -> None:
    rng = np.random.default_rng(40)
    n = 500
    nominal = rng.uniform(-250, 250, size=(n, 2, 3))
    nominal[:, :, 2] = rng.uniform(0, 40, size=(n, 2))
    a, c = rng.uniform(-0.05, 0.05, n), rng.uniform(-0.05, 0.05, n)
    measured = _measure(nominal, matrix_from_angles(a, c), rng.normal(size=(n, 3)))
    f2, f5 = two_point(nominal, measured), lsq5(nominal, measured)
    ok = f2.ok & f5.ok
    assert ok.sum() > 0.9 * n
    np.testing.assert_array_equal(f2.degenerate, f5.degenerate)
    np.testing.assert_allclose(f5.angles[ok], f2.angles[ok], atol=1e-10)
    np.testing.assert_allclose(f5.translation[ok], f2.translation[ok], atol=1e-8)
    assert f5.locked == ("B",) and f2.locked == ("B",)


def test_lsq5_uses_the_redundant_equation() -> None:
    """A steep pair: lsq5 (all 6 equations) beats the closed form (A from z alone)."""
    rng = np.random.default_rng(41)
    n, sigma = 4000, 0.005
    pair = np.array([[0.0, 0.0, 0.0], [50.0, 100.0, 200.0]])
    nominal = np.broadcast_to(pair, (n, 2, 3))
    a, c = np.deg2rad(0.8), np.deg2rad(-1.1)
    measured = _measure(nominal, matrix_from_angles(a, c)[None], np.array([[0.3, -0.2, 0.1]]))
    measured = measured + rng.normal(size=measured.shape) * sigma
    sig = np.full((n, 2), sigma)
    f2, f5 = two_point(nominal, measured, sig), lsq5(nominal, measured, sig)
    assert f2.ok.all() and f5.ok.all()
    e2 = np.sqrt(np.mean(_angle_errors(f2, a, c) ** 2, axis=0))
    e5 = np.sqrt(np.mean(_angle_errors(f5, a, c) ** 2, axis=0))
    assert np.all(e5 <= e2 * 1.001), (e5, e2)
    assert e5[0] < 0.6 * e2[0]  # the xy length, which two_point ignores, also sees A


def test_lsq5_undetermined_pair_is_degenerate() -> None:
    nominal = np.array([[[0.0, 0, 0], [300.0, 0, 0]]])
    fit = lsq5(nominal, nominal + 0.1)
    assert fit.degenerate.tolist() == [True]
    assert "A undetermined" in fit.reason[0]
    assert np.isnan(fit.translation).all() and np.isnan(fit.sigma).all()


# --------------------------------------------------------------------------- constrained


def test_z_rotation_closed_form() -> None:
    rng = np.random.default_rng(42)
    n = 300
    c = rng.uniform(-0.1, 0.1, n)
    t = rng.normal(size=(n, 3))
    nominal = PLATE[None] + rng.normal(size=(n, 5, 3))
    measured = _measure(nominal, matrix_from_angles(0.0, c), t)
    fit = lsq_constrained(nominal, measured, lock=("A", "B"))
    assert fit.method is Method.Z_ROTATION and fit.locked == ("A", "B")
    np.testing.assert_allclose(fit.angles[:, 1], c, atol=1e-12)
    np.testing.assert_array_equal(fit.angles[:, [0, 2]], 0.0)
    np.testing.assert_allclose(fit.translation, t, atol=1e-9)


def test_translation_only() -> None:
    rng = np.random.default_rng(43)
    t = rng.normal(size=(50, 3))
    nominal = np.broadcast_to(PLATE, (50, 5, 3))
    fit = lsq_constrained(nominal, nominal + t[:, None], np.full((50, 5), 0.01), lock="ACB")
    assert fit.method is Method.TRANSLATION
    np.testing.assert_allclose(fit.translation, t, atol=1e-12)
    np.testing.assert_array_equal(fit.rotation, np.broadcast_to(np.eye(3), (50, 3, 3)))
    # one point is enough; sigma of the mean of 5 points of 0.01 mm
    np.testing.assert_allclose(fit.sigma[:, 3:], 0.01 / np.sqrt(5), rtol=1e-12)
    assert np.isnan(fit.sigma[:, :3]).all()
    one = lsq_constrained(nominal[:, :1], nominal[:, :1] + t[:, None], lock="ACB")
    assert one.ok.all() and np.all(one.condition == 1.0)


def test_translation_lock_holds_the_axis() -> None:
    rng = np.random.default_rng(44)
    n = 100
    a, c, b = (rng.uniform(-0.02, 0.02, n) for _ in range(3))
    t = rng.normal(size=(n, 3))
    t[:, 2] = 0.0
    nominal = PLATE[None] + rng.normal(size=(n, 5, 3))
    measured = _measure(nominal, matrix_from_angles(a, c, b), t)
    fit = lsq_constrained(nominal, measured, lock=("pz",))
    assert fit.locked == ("pz",) and fit.ok.all()
    np.testing.assert_array_equal(fit.translation[:, 2], 0.0)
    np.testing.assert_allclose(fit.angles, np.stack([a, c, b], 1), atol=1e-10)
    np.testing.assert_allclose(fit.translation, t, atol=1e-8)
    # a locked axis forces the fit off the truth when the truth moves along it
    measured2 = measured + np.array([0.0, 0.0, 0.5])
    fit2 = lsq_constrained(nominal, measured2, lock=("pz",))
    assert np.all(fit2.fit_rms_mm > 0.4)


def test_b_lock_equals_lsq5_with_three_or_more_points() -> None:
    rng = np.random.default_rng(45)
    n = 200
    nominal = PLATE[None] + rng.normal(size=(n, 5, 3))
    r = matrix_from_angles(*rng.uniform(-0.03, 0.03, (3, n)))
    measured = _measure(nominal, r, rng.normal(size=(n, 3))) + rng.normal(size=(n, 5, 3)) * 0.01
    f5 = lsq5(nominal, measured)
    fl = lsq_constrained(nominal, measured, lock=("B",))
    np.testing.assert_allclose(fl.angles, f5.angles, atol=1e-12)
    np.testing.assert_allclose(fl.translation, f5.translation, atol=1e-9)
    assert fl.method is Method.LSQ5
    # and it is the least-squares minimum of its model: no direction lowers the cost
    cost = np.sum(f5.residual_mm**2, axis=1)
    for d in np.eye(2) * 1e-6:
        r2 = matrix_from_angles(f5.angles[:, 0] + d[0], f5.angles[:, 1] + d[1])
        moved = measured - _measure(nominal, r2, f5.translation)
        centred = moved - moved.mean(axis=1, keepdims=True)
        assert np.all(np.sum(centred**2, axis=(1, 2)) >= cost - 1e-9)


def test_tilt_about_y_lsq6_recovers_two_point_and_lsq5_cannot() -> None:
    a, c, b = np.deg2rad([0.5, -0.7, 1.2])
    nominal = PLATE[None]
    measured = _measure(nominal, matrix_from_angles(a, c, b)[None], np.array([[0.2, 0.1, -0.3]]))
    f6 = lsq6(nominal, measured)
    np.testing.assert_allclose(np.rad2deg(f6.angles[0]), [0.5, -0.7, 1.2], atol=1e-10)
    assert f6.fit_max_mm[0] < 1e-9
    for fit in (lsq5(nominal, measured), two_point(nominal[:, :2], measured[:, :2])):
        worst = np.max(
            np.linalg.norm(apply(fit.rotation, fit.translation, nominal) - measured, axis=-1)
        )
        assert worst > 1.0  # mm: 1.2° about y over a 400 mm plate


def test_lock_names_checked() -> None:
    with pytest.raises(InputShapeError, match="lock"):
        lsq_constrained(PLATE[None], PLATE[None], lock=("Z",))
    with pytest.raises(InputShapeError, match="start"):
        lsq_constrained(PLATE[None], PLATE[None], lock=("A",), start=np.zeros((2, 3)))


# --------------------------------------------------------------------------- degeneracy


def test_planted_bad_geometries() -> None:
    line = np.linspace(0.0, 1.0, 4)[:, None] * np.array([300.0, 40.0, 0.0])
    near_line = line.copy()
    near_line[2] += [0.0, 0.0, 0.05]  # 50 µm off a 300 mm line: defined, but barely
    good = PLATE[:4]
    nominal = np.stack([line, near_line, good])
    measured = nominal + np.array([0.1, 0.2, 0.3])
    for fit in (lsq6(nominal, measured), lsq_constrained(nominal, measured, lock=("pz",))):
        assert fit.degenerate.tolist() == [True, True, False]
        assert "collinear" in fit.reason[0] or "not determined" in fit.reason[0]
        assert fit.reason[1].startswith("ill-conditioned: condition number")
        assert np.isnan(fit.translation[:2]).all() and np.isnan(fit.quat_wxyz[:2]).all()
        assert fit.condition[2] < 10.0
    # without the gate the near-line is solved, with a sigma that shows why it is gated
    loose = lsq6(nominal, measured, np.full((3, 4), 0.001), max_condition=None)
    assert loose.ok[1] and loose.condition[1] > 1e6
    assert loose.sigma[1, :3].max() > 100 * loose.sigma[2, :3].max()


def test_ill_conditioned_pair_and_vertical_stack() -> None:
    # A pair almost along x: the closed form still finds A, but from a 0.1 mm lever.
    pair = np.array([[[0.0, 0.0, 0.0], [300.0, 0.1, 0.05]]])
    measured = _measure(pair, matrix_from_angles(0.001, 0.002)[None], np.zeros((1, 3)))
    for fit in (two_point(pair, measured), lsq5(pair, measured)):
        assert fit.degenerate.all() and "ill-conditioned" in fit.reason[0]
    assert two_point(pair, measured, max_condition=None).ok.all()
    # Points stacked along z cannot show a rotation about z.
    stack = np.array([[[10.0, 5.0, 0.0], [10.0, 5.0, 50.0], [10.0, 5.0, 90.0]]])
    fit = lsq_constrained(stack, stack + 0.1, lock=("A", "B"))
    assert fit.degenerate.all() and fit.reason[0]


def test_never_a_nan_offset_when_ok() -> None:
    rng = np.random.default_rng(46)
    n = 3000
    nominal = rng.uniform(-200, 200, size=(n, 3, 3))
    nominal[: n // 3, 2] = nominal[: n // 3, 0] + 1e-3 * rng.normal(size=(n // 3, 3))
    nominal[n // 3 : n // 2, :, 1:] = 0.0  # along x
    measured = nominal + rng.normal(size=nominal.shape) * 0.001
    for fit in (
        two_point(nominal[:, :2], measured[:, :2]),
        lsq5(nominal, measured),
        lsq6(nominal, measured),
        lsq_constrained(nominal, measured, lock=("A", "B")),
        lsq_constrained(nominal, measured, lock=("C", "pz")),
    ):
        ok = fit.ok
        assert np.isfinite(fit.translation[ok]).all() and np.isfinite(fit.angles[ok]).all()
        assert np.isfinite(fit.quat_wxyz[ok]).all() and np.isfinite(fit.fit_rms_mm[ok]).all()
        assert np.isnan(fit.translation[~ok]).all()
        assert all(r for r, d in zip(fit.reason, fit.degenerate, strict=True) if d)


# --------------------------------------------------------------------------- robust


@pytest.mark.parametrize("lock", [("B",), ("A", "B"), ("pz",)])
def test_robust_constrained_flags_exactly_the_planted_outlier(lock: tuple[str, ...]) -> None:
    rng = np.random.default_rng(47)
    n, k = 150, 6
    nominal = rng.uniform(-200, 200, size=(n, k, 3))
    c = rng.uniform(-0.02, 0.02, n)
    a = 0.0 if "A" in lock else rng.uniform(-0.02, 0.02, n)
    t = rng.normal(size=(n, 3))
    if "pz" in lock:
        t[:, 2] = 0.0
    measured = _measure(nominal, matrix_from_angles(a, c), t)
    measured = measured + rng.normal(size=measured.shape) * 0.002
    bad = rng.integers(0, k, size=n)
    measured[np.arange(n), bad] += [0.0, 1.5, -1.0]

    def solve(nom: np.ndarray, meas: np.ndarray, sig: np.ndarray, mask: np.ndarray) -> PoseFit:
        return lsq_constrained(nom, meas, sig, lock=lock, mask=mask)

    fit = robust(solve, nominal, measured, np.full((n, k), 0.002))
    expected = np.zeros((n, k), dtype=bool)
    expected[np.arange(n), bad] = True
    np.testing.assert_array_equal(fit.outlier, expected)
    np.testing.assert_allclose(fit.angles[:, 1], c, atol=6e-5)  # 2 µm noise, 6 points
    np.testing.assert_allclose(fit.translation, t, atol=0.01)
    np.testing.assert_allclose(fit.residual_mm[expected], np.hypot(1.5, 1.0), atol=0.05)


# --------------------------------------------------------------------------- internals


def test_horn_matches_svd_including_large_rotations() -> None:
    rng = np.random.default_rng(48)
    n = 2000
    q = quat_normalize(rng.normal(size=(n, 4)))
    q[:200, 0] = rng.uniform(0.0, 0.05, 200)  # near 180°: the adjugate fallback
    q = quat_normalize(q)
    r = quat_to_matrix(q)
    nominal = rng.uniform(-100, 100, size=(n, 5, 3))
    w = rng.uniform(0.001, 0.05, size=(n, 5))
    measured = apply(r, rng.normal(size=(n, 3)), nominal) + rng.normal(size=nominal.shape) * 0.01
    fit = lsq6(nominal, measured, w)
    # Reference: weighted Kabsch by SVD.
    wt = 1.0 / w**2
    cn = np.einsum("nk,nki->ni", wt, nominal) / wt.sum(1)[:, None]
    cm = np.einsum("nk,nki->ni", wt, measured) / wt.sum(1)[:, None]
    h = np.einsum("nk,nki,nkj->nij", wt, nominal - cn[:, None], measured - cm[:, None])
    u, _, vt = np.linalg.svd(h)
    d = np.sign(np.linalg.det(np.swapaxes(vt, 1, 2) @ np.swapaxes(u, 1, 2)))
    diag = np.ones((n, 3))
    diag[:, 2] = d
    r_ref = np.einsum("nji,nj,nkj->nik", vt, diag, u)
    np.testing.assert_allclose(fit.rotation, r_ref, atol=1e-10)
    np.testing.assert_allclose(quat_to_matrix(fit.quat_wxyz), fit.rotation, atol=1e-12)


def test_chunked_batches_equal_small_batches() -> None:
    rng = np.random.default_rng(49)
    n = _CHUNK + 123
    nominal = rng.uniform(-200, 200, size=(n, 4, 3))
    measured = nominal + rng.normal(size=(n, 3))[:, None] + rng.normal(size=(n, 4, 3)) * 0.01
    whole = lsq6(nominal, measured)
    tail = lsq6(nominal[-123:], measured[-123:])
    np.testing.assert_array_equal(whole.rotation[-123:], tail.rotation)
    np.testing.assert_array_equal(whole.residual_mm[-123:], tail.residual_mm)
    assert len(whole.reason) == n and whole.fitted.shape == (n, 4, 3)
