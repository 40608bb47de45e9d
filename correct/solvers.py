"""Pose-offset solvers: pure functions over batched point sets.

Every solver takes ``nominal`` (feature points in workpiece coordinates, ``p_M``) and
``measured`` (the same points measured in the ideal frame ``{O}``, ``p_O``), both of
shape ``(n_parts, k, 3)`` in mm, and returns a frozen :class:`PoseFit` describing
``p_O = R · p_M + t`` for each part (shared/CONTRACT.md).

A part whose geometry does not determine the pose is *degenerate*: its numbers are NaN
and ``reason`` says why. A NaN offset is never presented as a result.

Uncertainty is first-order: with residuals ``r_i = R(θ) p_M,i + t - p_O,i``, Jacobian
``J = ∂r/∂θ`` at the solution and ``W = diag(1/σ_i²)``, ``cov(θ) = (Jᵀ W J)⁻¹``. The
parameters are ``θ = (A, C, B, px, py, pz)`` (``B`` is absent for the 5-DOF paper model).
A point with ``sigma_mm = 0`` has an unknown uncertainty; a part with any such point in
its fit reports NaN sigmas (null in Arrow).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from correct.errors import InputShapeError
from correct.geometry import (
    angles_from_matrix,
    apply,
    d_matrix_from_angles,
    matrix_from_angles,
    matrix_to_quat,
)
from correct.schema import Method

__all__ = ["PoseFit", "lsq5", "lsq6", "lsq6_robust", "two_point"]

F64 = npt.NDArray[np.float64]
Bool = npt.NDArray[np.bool_]
Obj = npt.NDArray[np.object_]

# Parameter order of PoseFit.sigma.
SIGMA_ORDER = ("A", "C", "B", "px", "py", "pz")
# Known sigmas below this are raised to it when weighting, so 1/σ² stays finite.
_SIGMA_FLOOR_MM = 1e-9


@dataclass(frozen=True)
class PoseFit:
    """Pose offsets of ``n`` parts with ``k`` points each.

    Attributes (``n`` parts, ``k`` points):
        method: the solver that produced the fit.
        rotation: ``(n, 3, 3)`` ``R`` of ``p_O = R · p_M + t``; NaN where degenerate.
        translation: ``(n, 3)`` ``t = P_off`` in mm.
        angles: ``(n, 3)`` ``(A, C, B)`` in radians, ``R = Rz(C) · Rx(A) · Ry(B)``.
        quat_wxyz: ``(n, 4)`` the rotation as a scalar-first unit quaternion, ``w >= 0``.
        sigma: ``(n, 6)`` 1-σ of ``(A, C, B)`` [rad] and ``(px, py, pz)`` [mm]; NaN when a
            point's sigma is unknown or the parameter is not part of the model.
        degenerate: ``(n,)`` the geometry does not determine the pose.
        reason: ``n`` strings, ``""`` unless degenerate.
        fitted: ``(n, k, 3)`` ``R · p_M + t``.
        residual: ``(n, k, 3)`` ``measured - fitted``.
        residual_mm: ``(n, k)`` ``|residual|``.
        fit_rms_mm, fit_max_mm: ``(n,)`` over the points used in the fit.
        outlier: ``(n, k)`` points left out of the fit (outliers or masked).
    """

    method: Method
    rotation: F64
    translation: F64
    angles: F64
    quat_wxyz: F64
    sigma: F64
    degenerate: Bool
    reason: tuple[str, ...]
    fitted: F64
    residual: F64
    residual_mm: F64
    fit_rms_mm: F64
    fit_max_mm: F64
    outlier: Bool

    @property
    def n_parts(self) -> int:
        return int(self.degenerate.shape[0])

    @property
    def ok(self) -> Bool:
        """``(n,)`` the part has a solution."""
        return ~self.degenerate

    @property
    def n_outliers(self) -> npt.NDArray[np.int64]:
        return np.asarray(self.outlier.sum(axis=1), dtype=np.int64)


# --------------------------------------------------------------------------- input


def _check_points(
    nominal: npt.ArrayLike,
    measured: npt.ArrayLike,
    sigma_mm: npt.ArrayLike | None,
    *,
    min_k: int = 1,
    exact_k: int | None = None,
) -> tuple[F64, F64, F64]:
    nom = np.asarray(nominal, dtype=np.float64)
    meas = np.asarray(measured, dtype=np.float64)
    if nom.ndim != 3 or nom.shape[2] != 3:
        raise InputShapeError("nominal", "shape (n_parts, k, 3)", f"shape {nom.shape}")
    if meas.shape != nom.shape:
        raise InputShapeError("measured", f"shape {nom.shape} like nominal", f"shape {meas.shape}")
    k = nom.shape[1]
    if exact_k is not None and k != exact_k:
        raise InputShapeError("nominal", f"{exact_k} points per part", f"{k} (shape {nom.shape})")
    if k < min_k:
        raise InputShapeError("nominal", f"at least {min_k} points per part", f"{k}")
    if not (np.all(np.isfinite(nom)) and np.all(np.isfinite(meas))):
        bad = int(np.sum(~np.isfinite(nom)) + np.sum(~np.isfinite(meas)))
        raise InputShapeError("points", "finite coordinates", f"{bad} non-finite values")
    if sigma_mm is None:
        sig = np.zeros(nom.shape[:2])
    else:
        sig = np.asarray(sigma_mm, dtype=np.float64)
        if sig.shape != nom.shape[:2]:
            raise InputShapeError("sigma_mm", f"shape {nom.shape[:2]}", f"shape {sig.shape}")
        if not np.all(np.isfinite(sig)) or np.any(sig < 0.0):
            raise InputShapeError(
                "sigma_mm", "finite values >= 0 (0 = unknown)", f"min {np.nanmin(sig)!r}"
            )
    return nom, meas, sig


def _check_mask(mask: npt.ArrayLike | None, shape: tuple[int, ...]) -> Bool:
    if mask is None:
        return np.ones(shape, dtype=bool)
    m = np.asarray(mask)
    if m.shape != shape or m.dtype != np.bool_:
        raise InputShapeError("mask", f"bool array of shape {shape}", f"{m.dtype} {m.shape}")
    return m


# --------------------------------------------------------------------------- shared


def _sigma_known(sig: F64, used: Bool) -> Bool:
    """``(n,)`` every point used in the part's fit has a known (positive) sigma."""
    return np.asarray(np.all((sig > 0.0) | ~used, axis=1), dtype=bool)


def _jacobian(angles: F64, nominal: F64, n_params: int) -> F64:
    """``(n, k, 3, p)`` Jacobian of ``R(A, C, B) p_M + t`` w.r.t. ``(A, C[, B], t)``."""
    d_a, d_c, d_b = d_matrix_from_angles(angles[:, 0], angles[:, 1], angles[:, 2])
    n, k, _ = nominal.shape
    cols = [
        np.einsum("nij,nkj->nki", d_a, nominal),
        np.einsum("nij,nkj->nki", d_c, nominal),
    ]
    if n_params == 6:
        cols.append(np.einsum("nij,nkj->nki", d_b, nominal))
    eye = np.broadcast_to(np.eye(3), (n, k, 3, 3))
    return np.concatenate([np.stack(cols, axis=-1), eye], axis=-1)


def _inverse_spd(normal: F64) -> tuple[F64, Bool]:
    """Inverse of symmetric positive semi-definite ``(n, p, p)``; flags singular ones."""
    evals, evecs = np.linalg.eigh(normal)
    singular = evals[:, 0] <= 1e-12 * np.maximum(evals[:, -1], np.finfo(float).tiny)
    safe = np.where(singular[:, None], 1.0, evals)
    inv = np.einsum("npi,ni,nqi->npq", evecs, 1.0 / safe, evecs)
    return inv, singular


def _param_sigma(
    angles: F64, nominal: F64, sig: F64, used: Bool, valid: Bool, n_params: int
) -> F64:
    """First-order 1-σ of ``(A, C, B, px, py, pz)``: sqrt(diag((Jᵀ W J)⁻¹))."""
    n = angles.shape[0]
    out = np.full((n, 6), np.nan)
    rows = valid & _sigma_known(sig, used)
    if not np.any(rows):
        return out
    jac = _jacobian(angles[rows], nominal[rows], n_params)
    s = sig[rows]
    u = used[rows]
    w = np.where(u, 1.0 / np.maximum(s, _SIGMA_FLOOR_MM) ** 2, 0.0)
    normal = np.einsum("nkip,nk,nkiq->npq", jac, w, jac)
    finite = np.all(np.isfinite(normal), axis=(1, 2))
    normal[~finite] = np.eye(normal.shape[1])
    cov, singular = _inverse_spd(normal)
    singular |= ~finite
    diag = np.sqrt(np.maximum(np.einsum("npp->np", cov), 0.0))
    diag[singular] = np.inf  # a parameter the points do not observe
    cols = [0, 1, 2, 3, 4, 5] if n_params == 6 else [0, 1, 3, 4, 5]
    block = np.full((diag.shape[0], 6), np.nan)
    block[:, cols] = diag
    out[rows] = block
    return out


def _finish(
    method: Method,
    nominal: F64,
    measured: F64,
    sig: F64,
    used: Bool,
    rotation: F64,
    translation: F64,
    degenerate: Bool,
    reasons: Obj,
    n_params: int,
) -> PoseFit:
    rotation = np.where(degenerate[:, None, None], np.nan, rotation)
    translation = np.where(degenerate[:, None], np.nan, translation)
    a, c, b = angles_from_matrix(rotation)
    if n_params == 5:
        b = np.where(degenerate, np.nan, 0.0)
    angles = np.stack([a, c, b], axis=-1)
    fitted = apply(rotation, translation, nominal)
    residual = measured - fitted
    residual_mm = np.linalg.norm(residual, axis=-1)
    n_used = used.sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        fit_rms = np.sqrt(np.sum(np.where(used, residual_mm**2, 0.0), axis=1) / n_used)
    fit_max = np.max(np.where(used, residual_mm, -np.inf), axis=1, initial=-np.inf)
    fit_rms = np.where(degenerate | (n_used == 0), np.nan, fit_rms)
    fit_max = np.where(degenerate | (n_used == 0), np.nan, fit_max)
    sigma = _param_sigma(angles, nominal, sig, used, ~degenerate, n_params)
    return PoseFit(
        method=method,
        rotation=rotation,
        translation=translation,
        angles=angles,
        quat_wxyz=matrix_to_quat(rotation),
        sigma=sigma,
        degenerate=degenerate.copy(),
        reason=tuple(np.where(degenerate, reasons, "").tolist()),
        fitted=fitted,
        residual=residual,
        residual_mm=residual_mm,
        fit_rms_mm=fit_rms,
        fit_max_mm=fit_max,
        outlier=~used,
    )


def _no_reasons(n: int) -> Obj:
    return np.full(n, "", dtype=object)


def _flag(degenerate: Bool, reasons: Obj, where: Bool, reason: str) -> None:
    """Mark parts degenerate with ``reason`` unless they already have one (in place)."""
    reasons[where & ~degenerate] = reason
    degenerate |= where


# --------------------------------------------------------------------------- two-point


def two_point(
    nominal: npt.ArrayLike,
    measured: npt.ArrayLike,
    sigma_mm: npt.ArrayLike | None = None,
    *,
    max_small_angle_deg: float = 10.0,
    eq7_tol_mm: float = 1e-6,
) -> PoseFit:
    """The paper's closed-form two-point solution (Zhao & Xiao 2015, eqs. 4–9).

    Args:
        nominal: array-like, shape (n, 2, 3): the two feature points in workpiece
            coordinates, mm.
        measured: array-like, shape (n, 2, 3): the same points measured in ``{O}``, mm.
        sigma_mm: array-like, shape (n, 2), optional: 1-σ per point, 0 = unknown. It
            widens the tolerance of the eq. (7) root test and feeds the uncertainty.
        max_small_angle_deg: the paper treats ``A`` as a small angle in -10°..10°; used
            to choose between two roots that both satisfy eq. (7).
        eq7_tol_mm: absolute floor of the tolerance used to decide that a root satisfies
            eq. (7) and that two roots differ materially (the tolerance is the larger
            of this and 4 σ of the difference vector).

    Model ``R = Rz(C) · Rx(A)`` (eq. 2), ``B = 0``. Uncertainty: the 5-parameter
    ``(A, C, px, py, pz)`` covariance ``(Jᵀ W J)⁻¹`` at the closed-form solution. The
    closed form solves the z-equation of (6) exactly for ``A`` and the direction of the
    xy-equations for ``C``; to first order this is the least-squares solution of the
    equations it uses for the usual small angles, which the Monte Carlo test checks.
    """
    nom, meas, sig = _check_points(nominal, measured, sigma_mm, exact_k=2)
    n = nom.shape[0]
    # Eqs. (4)-(5): subtracting the point-1 equations from the point-2 equations
    # eliminates P_off: d_meas = R · d_nom.
    d_nom = nom[:, 1] - nom[:, 0]
    d_meas = meas[:, 1] - meas[:, 0]
    xo, yo, zo = d_nom[:, 0], d_nom[:, 1], d_nom[:, 2]
    xm, ym, zm = d_meas[:, 0], d_meas[:, 1], d_meas[:, 2]
    length = np.linalg.norm(d_nom, axis=1)
    tol = np.maximum.reduce(
        [np.full(n, eq7_tol_mm), 1e-12 * length, 4.0 * np.sqrt(np.sum(sig**2, axis=1))]
    )
    degenerate = np.zeros(n, dtype=bool)
    reasons = _no_reasons(n)
    _flag(degenerate, reasons, length <= tol, "coincident points: the nominal points coincide")

    rho2 = yo**2 + zo**2
    rho = np.sqrt(rho2)
    _flag(
        degenerate,
        reasons,
        rho <= tol,
        "A undetermined: the nominal points differ along x only (y_o² + z_o² ≈ 0)",
    )
    # Eq. (8): the roots of eq. (7) squared. Noise can push Δ slightly below zero
    # (|z_m| a hair longer than the (y, z) lever); clamp it to the double root.
    delta = np.maximum(4.0 * zo**2 * (yo**2 - zm**2 + zo**2), 0.0)
    denom = np.where(rho2 > 0.0, 2.0 * rho2, 1.0)
    sqrt_delta = np.sqrt(delta)
    sin_roots = np.clip(
        np.stack([(2.0 * zm * yo + sqrt_delta) / denom, (2.0 * zm * yo - sqrt_delta) / denom], 1),
        -1.0,
        1.0,
    )
    # Eq. (7) takes cos A = +sqrt(1 - sin²A). Squaring it adds a spurious root that
    # satisfies z_m = y_o sin A - z_o cos A instead; keep the roots that satisfy (7).
    cos_roots = np.sqrt(1.0 - sin_roots**2)
    eq7_residual = np.abs(yo[:, None] * sin_roots + zo[:, None] * cos_roots - zm[:, None])
    satisfies = eq7_residual <= tol[:, None]
    a_roots = np.arcsin(sin_roots)  # eq. (9)
    small = np.abs(a_roots) <= np.deg2rad(max_small_angle_deg)
    # Two roots differ materially when they move the lever's tip by more than tol.
    material = np.abs(a_roots[:, 0] - a_roots[:, 1]) * rho > tol
    both = satisfies[:, 0] & satisfies[:, 1] & material
    # Default: the root that best satisfies eq. (7) (also when neither does within
    # tol: the measured z-difference is then inconsistent with the model and the fit
    # residuals show it).
    pick = np.argmin(eq7_residual, axis=1)
    # Both roots satisfy (7): the paper's small-angle assumption decides.
    pick = np.where(both & small[:, 0] & ~small[:, 1], 0, pick)
    pick = np.where(both & small[:, 1] & ~small[:, 0], 1, pick)
    _flag(
        degenerate,
        reasons,
        both & small[:, 0] & small[:, 1],
        "sign of A ambiguous: both roots of eq. (8) satisfy eq. (7) and lie within "
        f"±{max_small_angle_deg:g}° (the nominal difference is near-vertical in the y-z plane)",
    )
    _flag(
        degenerate,
        reasons,
        both & ~small[:, 0] & ~small[:, 1],
        "A ambiguous: both roots of eq. (8) satisfy eq. (7), neither within "
        f"±{max_small_angle_deg:g}°",
    )
    a = np.take_along_axis(a_roots, pick[:, None], axis=1)[:, 0]

    # The x and y equations of (6): [x_m; y_m] = Rot(C) · [x_o; u], u = y_o cos A - z_o sin A.
    u = yo * np.cos(a) - zo * np.sin(a)
    _flag(
        degenerate,
        reasons,
        np.hypot(xo, u) <= tol,
        "C undetermined: the rotated nominal difference is along z (x_o² + u² ≈ 0)",
    )
    c = np.arctan2(xo * ym - u * xm, xo * xm + u * ym)
    rotation = matrix_from_angles(a, c, 0.0)
    # P_off: eq. (3) for both points, averaged.
    translation = np.mean(meas - np.einsum("nij,nkj->nki", rotation, nom), axis=1)
    used = np.ones((n, 2), dtype=bool)
    return _finish(
        Method.TWO_POINT, nom, meas, sig, used, rotation, translation, degenerate, reasons, 5
    )


# --------------------------------------------------------------------------- 6-DOF


def _weights(sig: F64, used: Bool) -> F64:
    """``1/σ²`` when every used point of the part has a known σ, else equal weights."""
    known = _sigma_known(sig, used)
    inv_var = 1.0 / np.where(sig > 0.0, np.maximum(sig, _SIGMA_FLOOR_MM), 1.0) ** 2
    return np.where(used, np.where(known[:, None], inv_var, 1.0), 0.0)


def _collinear(points: F64, w: F64, wsum: F64, floor: F64, tol_mm: float) -> Bool:
    """The weighted cloud's second principal spread is at most a tolerance."""
    centre = np.einsum("nk,nki->ni", w, points) / wsum[:, None]
    centred = points - centre[:, None, :]
    cov = np.einsum("nk,nki,nkj->nij", w, centred, centred) / wsum[:, None, None]
    evals = np.linalg.eigvalsh(cov)  # ascending
    spread = np.sqrt(np.maximum(evals, 0.0))
    thr = np.maximum.reduce([np.full(points.shape[0], tol_mm), 1e-9 * spread[:, 2], floor])
    return np.asarray(spread[:, 1] <= thr, dtype=bool)


def lsq6(
    nominal: npt.ArrayLike,
    measured: npt.ArrayLike,
    sigma_mm: npt.ArrayLike | None = None,
    *,
    mask: npt.ArrayLike | None = None,
    collinear_tol_mm: float = 1e-6,
) -> PoseFit:
    """Weighted 6-DOF least squares (Kabsch / Umeyama without scale).

    Args:
        nominal: array-like, shape (n, k, 3), workpiece coordinates, mm.
        measured: array-like, shape (n, k, 3), ``{O}``, mm.
        sigma_mm: array-like, shape (n, k), optional: 1-σ per point, 0 = unknown. The
            weights are ``1/σ²``; a part with any unknown σ among its used points is
            fitted with equal weights (mixing known and unknown σ has no scale to
            weigh the unknown ones by) and reports NaN sigmas.
        mask: bool array-like, shape (n, k), optional: points to use (default all).
        collinear_tol_mm: absolute floor of the collinearity test.

    Minimises ``Σ w_i |R p_M,i + t - p_O,i|²``. With the weighted centroids ``c_M``,
    ``c_O`` and ``H = Σ w_i (p_M,i - c_M)(p_O,i - c_O)ᵀ = U S Vᵀ``, the rotation is
    ``R = V diag(1, 1, d) Uᵀ`` with ``d = sign det(V Uᵀ)`` (Umeyama 1991, eq. 39, which
    rules out a reflection) and ``t = c_O - R c_M``.

    Degenerate (reason "collinear points") when fewer than 3 points are used or the
    nominal or the measured cloud's second principal spread is at most
    ``max(collinear_tol_mm, 1e-9 × first spread, 3 σ_max)``: the rotation about the
    line is then not determined.
    """
    nom, meas, sig = _check_points(nominal, measured, sigma_mm)
    n, k, _ = nom.shape
    used = _check_mask(mask, (n, k))
    w = _weights(sig, used)
    wsum = w.sum(axis=1)
    n_used = used.sum(axis=1)
    safe_wsum = np.where(wsum > 0.0, wsum, 1.0)
    c_nom = np.einsum("nk,nki->ni", w, nom) / safe_wsum[:, None]
    c_meas = np.einsum("nk,nki->ni", w, meas) / safe_wsum[:, None]
    nom_c = nom - c_nom[:, None, :]
    meas_c = meas - c_meas[:, None, :]
    h = np.einsum("nk,nki,nkj->nij", w, nom_c, meas_c)
    u, _s, vt = np.linalg.svd(h)
    v = np.swapaxes(vt, 1, 2)
    ut = np.swapaxes(u, 1, 2)
    d = np.sign(np.linalg.det(v @ ut))
    d = np.where(d == 0.0, 1.0, d)
    diag = np.ones((n, 3))
    diag[:, 2] = d
    rotation = np.einsum("nij,nj,njk->nik", v, diag, ut)
    translation = c_meas - np.einsum("nij,nj->ni", rotation, c_nom)

    degenerate = np.zeros(n, dtype=bool)
    reasons = _no_reasons(n)
    _flag(degenerate, reasons, n_used < 3, "collinear points: fewer than 3 points in the fit")
    noise = 3.0 * np.max(np.where(used, sig, 0.0), axis=1)
    rows = ~degenerate
    if np.any(rows):
        bad = np.zeros(n, dtype=bool)
        bad[rows] = _collinear(nom[rows], w[rows], safe_wsum[rows], noise[rows], collinear_tol_mm)
        _flag(degenerate, reasons, bad, "collinear points: the nominal points lie on a line")
        bad[rows] = _collinear(meas[rows], w[rows], safe_wsum[rows], noise[rows], collinear_tol_mm)
        _flag(degenerate, reasons, bad, "collinear points: the measured points lie on a line")
    return _finish(Method.LSQ6, nom, meas, sig, used, rotation, translation, degenerate, reasons, 6)


def lsq6_robust(
    nominal: npt.ArrayLike,
    measured: npt.ArrayLike,
    sigma_mm: npt.ArrayLike | None = None,
    *,
    k_sigma: float = 5.0,
    floor_mm: float = 0.01,
    min_points: int = 4,
    collinear_tol_mm: float = 1e-6,
) -> PoseFit:
    """:func:`lsq6` with leave-one-out outlier rejection.

    While a part has at least ``min_points`` inliers: fit it once without each inlier
    in turn (all left-out fits of all parts in one batched :func:`lsq6` call). The
    candidate is the point whose removal leaves the smallest ``Σ (r_i / thr_i)²`` over
    the other points, with ``thr_i = k_sigma · max(σ_i, floor_mm)``; it is rejected if
    its own left-out residual exceeds its threshold — at most one point per pass — and
    the pass repeats. The final fit uses
    the remaining points; rejected points have ``outlier = True`` and residuals against
    the final fit.
    """
    nom, meas, sig = _check_points(nominal, measured, sigma_mm)
    n, k, _ = nom.shape
    used = np.ones((n, k), dtype=bool)
    active = np.ones(n, dtype=bool)
    threshold = k_sigma * np.maximum(sig, floor_mm)
    leave_out = ~np.eye(k, dtype=bool)
    for _ in range(max(k - min_points + 1, 0)):
        active &= used.sum(axis=1) >= min_points
        idx = np.flatnonzero(active)
        if idx.size == 0:
            break
        na = idx.size
        masks = (used[idx][:, None, :] & leave_out[None, :, :]).reshape(na * k, k)
        fit = lsq6(
            np.repeat(nom[idx], k, axis=0),
            np.repeat(meas[idx], k, axis=0),
            np.repeat(sig[idx], k, axis=0),
            mask=masks,
            collinear_tol_mm=collinear_tol_mm,
        )
        # ratio[a, j, i]: residual of point i in the fit that left j out, in thresholds.
        ratio = fit.residual_mm.reshape(na, k, k) / threshold[idx][:, None, :]
        # The candidate is the point whose removal leaves the best fit of the others;
        # the largest raw left-out residual would sometimes pick a good point of high
        # leverage that the outlier's pull throws far off.
        cost = np.sum(np.where(masks.reshape(na, k, k), ratio**2, 0.0), axis=2)
        cost = np.where(used[idx] & np.isfinite(cost), cost, np.inf)
        worst = np.argmin(cost, axis=1)
        rows = np.arange(na)
        left_out = ratio[rows, worst, worst]
        reject = np.isfinite(cost[rows, worst]) & (left_out > 1.0)
        used[idx[reject], worst[reject]] = False
        active[idx[~reject]] = False
    return lsq6(nom, meas, sig, mask=used, collinear_tol_mm=collinear_tol_mm)


# --------------------------------------------------------------------------- 5-DOF


def lsq5(
    nominal: npt.ArrayLike,
    measured: npt.ArrayLike,
    sigma_mm: npt.ArrayLike | None = None,
    *,
    mask: npt.ArrayLike | None = None,
    iterations: int = 20,
    max_small_angle_deg: float = 10.0,
) -> PoseFit:
    """Weighted least squares of the paper's model ``R = Rz(C) · Rx(A)`` on all points.

    Gauss-Newton on ``(A, C, px, py, pz)`` over every equation (3) of every used point,
    started from :func:`lsq6` with ``B`` dropped, or — when the points are collinear —
    from :func:`two_point` on the used pair farthest apart. Weights and sigmas as in
    :func:`lsq6`. Degenerate when the start is degenerate or the normal matrix
    ``Jᵀ W J`` is singular.
    """
    nom, meas, sig = _check_points(nominal, measured, sigma_mm, min_k=2)
    n, k, _ = nom.shape
    used = _check_mask(mask, (n, k))
    w = _weights(sig, used)

    degenerate = used.sum(axis=1) < 2
    reasons = _no_reasons(n)
    reasons[degenerate] = "fewer than 2 points in the fit"
    angles = np.zeros((n, 3))
    trans = np.zeros((n, 3))
    start6 = lsq6(nom, meas, sig, mask=used) if k >= 3 else None
    need_pair = np.ones(n, dtype=bool) if start6 is None else start6.degenerate & ~degenerate
    if start6 is not None:
        good = ~start6.degenerate
        angles[good, :2] = start6.angles[good, :2]
        trans[good] = start6.translation[good]
    if np.any(need_pair):
        idx = np.flatnonzero(need_pair)
        # The used pair farthest apart (a (k, k) distance table per part).
        dist = np.linalg.norm(nom[idx][:, :, None, :] - nom[idx][:, None, :, :], axis=-1)
        pair_ok = used[idx][:, :, None] & used[idx][:, None, :]
        flat = np.argmax(np.where(pair_ok, dist, -1.0).reshape(idx.size, k * k), axis=1)
        i, j = np.divmod(flat, k)
        pair_nom = np.stack([nom[idx, i], nom[idx, j]], axis=1)
        pair_meas = np.stack([meas[idx, i], meas[idx, j]], axis=1)
        pair_sig = np.stack([sig[idx, i], sig[idx, j]], axis=1)
        start2 = two_point(pair_nom, pair_meas, pair_sig, max_small_angle_deg=max_small_angle_deg)
        angles[idx, :2] = np.where(start2.degenerate[:, None], 0.0, start2.angles[:, :2])
        trans[idx] = np.where(start2.degenerate[:, None], 0.0, start2.translation)
        fresh = start2.degenerate & ~degenerate[idx]
        reasons[idx[fresh]] = np.asarray(start2.reason, dtype=object)[fresh]
        degenerate[idx] |= start2.degenerate

    singular = np.zeros(n, dtype=bool)
    for _ in range(iterations):
        rotation = matrix_from_angles(angles[:, 0], angles[:, 1], 0.0)
        resid = apply(rotation, trans, nom) - meas
        jac = _jacobian(angles, nom, 5)
        normal = np.einsum("nkip,nk,nkiq->npq", jac, w, jac)
        grad = np.einsum("nkip,nk,nki->np", jac, w, resid)
        inv, singular = _inverse_spd(normal)
        step = -np.einsum("npq,nq->np", inv, grad)
        step[singular | degenerate] = 0.0
        angles[:, :2] += step[:, :2]
        trans += step[:, 2:]
        params = np.concatenate([angles[:, :2], trans], axis=1)
        if np.all(np.abs(step) <= 1e-14 * (1.0 + np.abs(params))):
            break
    _flag(
        degenerate, reasons, singular, "5-DOF model not determined by the points (Jᵀ W J singular)"
    )
    rotation = matrix_from_angles(angles[:, 0], angles[:, 1], 0.0)
    return _finish(Method.LSQ5, nom, meas, sig, used, rotation, trans, degenerate, reasons, 5)
