"""The paper's closed-form two-point solution (Zhao & Xiao 2015, eqs. 4–9).

The reference solver: the model ``R = Rz(C) · Rx(A)`` (eq. 2, ``B = 0``) from exactly
two feature points, with the choice between the roots of eq. (8) and the first-order
propagation of the points' sigmas through the closed form itself.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from correct.linalg import sym2_eigenvalues
from correct.schema import Method
from correct.solvers.fit import (
    DEFAULT_MAX_CONDITION,
    F64,
    Bool,
    PoseFit,
    _check_points,
    _cross,
    _finish,
    _flag,
    _in_chunks,
    _matvec,
    _no_reasons,
    _rot_planes,
    _stats,
)
from correct.solvers.uncertainty import _body_axes


def two_point(
    nominal: npt.ArrayLike,
    measured: npt.ArrayLike,
    sigma_mm: npt.ArrayLike | None = None,
    *,
    max_small_angle_deg: float = 10.0,
    eq7_tol_mm: float = 1e-6,
    max_condition: float | None = DEFAULT_MAX_CONDITION,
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
        max_condition: degenerate above this condition number of the 5-parameter
            normal matrix (:mod:`correct.solvers.fit`); None disables the test.

    Model ``R = Rz(C) · Rx(A)`` (eq. 2), ``B = 0``. Uncertainty: the points' sigmas
    propagated to first order through the closed form itself — ``dA = d z_m / u``
    from eq. (7), ``dC`` from the direction of the xy-equations of (6), ``dP_off`` from
    eq. (3) averaged — which is this estimator's covariance (it uses the redundant
    sixth equation only through the choice of root, so it is not the least-squares
    covariance; :func:`lsq5` is the least-squares estimator of the same model).
    """
    nom, meas, sig = _check_points(nominal, measured, sigma_mm, exact_k=2)
    return _in_chunks(
        nom.shape[0],
        lambda sl: _two_point(
            nom[sl], meas[sl], sig[sl], max_small_angle_deg, eq7_tol_mm, max_condition
        ),
    )


def _two_point(
    nom: F64,
    meas: F64,
    sig: F64,
    max_small_angle_deg: float,
    eq7_tol_mm: float,
    max_condition: float | None,
) -> PoseFit:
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
    angles = np.stack([a, c, np.zeros(n)])
    rotation = _rot_planes(angles)
    used = np.ones((n, 2), dtype=bool)
    st = _stats(nom, meas, sig, used, moments=False)
    # P_off: eq. (3) for both points, averaged.
    centre = 0.5 * (st.nt[:, 0] + st.nt[:, 1])
    translation = 0.5 * (st.mt[:, 0] + st.mt[:, 1]) - _matvec(rotation, centre)
    free = (True, True, False, True, True, True)
    # Two points: Q = κ d dᵀ, so G / tr Q = [f_a·f_b - (f_a·d̂)(f_b·d̂)] whatever the
    # weights; f_A = x̂ and f_C = (0, sin A, cos A) are orthonormal.
    with np.errstate(invalid="ignore", divide="ignore"):
        dh = d_nom / length[:, None]
        pa = dh[:, 0]
        pc = np.sin(a) * dh[:, 1] + np.cos(a) * dh[:, 2]
        lo, hi = sym2_eigenvalues(1.0 - pa * pa, -pa * pc, 1.0 - pc * pc)
        condition = np.where(lo > 0.0, np.maximum(hi, 1.0) / lo, np.inf)
    condition = np.where(np.isfinite(a) & (length > 0.0), condition, np.nan)
    sigma = _two_point_sigma(angles, rotation, centre, sig, d_nom, d_meas, u, ~degenerate)
    return _finish(
        Method.TWO_POINT,
        st,
        sig,
        used,
        rotation,
        translation,
        angles,
        degenerate,
        reasons,
        free,
        sigma,
        condition,
        max_condition,
    )


def _two_point_sigma(
    angles: F64,
    rotation: F64,
    centre: F64,
    sig: F64,
    d_nom: F64,
    d_meas: F64,
    u: F64,
    valid: Bool,
) -> F64:
    """``(n, 6)`` first-order propagation of the two points' sigmas through the closed form.

    With ``e_k`` the error of measured point ``k`` (sign ``s_k = -1, +1``):
    ``dA = s_k (0, 0, 1/u)·e_k`` (eq. 7: ``(y_o cos A - z_o sin A) dA = dz_m``);
    ``C = angle(x_m, y_m) - angle(x_o, u)`` gives
    ``dC = s_k (-y_m/|m|², x_m/|m|², x_o w/(|v|² u))·e_k`` with ``w = y_o sin A + z_o cos A``;
    ``t = mean(p_O) - R mean(p_M)`` gives ``dt = Σ_k (I/2 - s_k P) e_k`` with
    ``P = K_A gAᵀ + K_C gCᵀ``, ``K_a = (∂R/∂θ_a) c̄ = R (f_a × c̄)``.
    """
    a = angles[0]
    s0, s1 = sig[:, 0] ** 2, sig[:, 1] ** 2
    xo, yo, zo = d_nom[:, 0], d_nom[:, 1], d_nom[:, 2]
    xm, ym = d_meas[:, 0], d_meas[:, 1]
    w = yo * np.sin(a) + zo * np.cos(a)
    m2 = xm * xm + ym * ym
    v2 = xo * xo + u * u
    ssum = s0 + s1
    out = np.full((6, a.size), np.nan)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        inv_u = 1.0 / u
        g_a: list[F64 | float] = [0.0, 0.0, inv_u]
        g_c: list[F64 | float] = [-ym / m2, xm / m2, xo * w / (v2 * u)]
        f_a, f_c = _body_axes(angles, (True, True, False))
        k_a = _matvec(rotation, _cross(f_a, centre))
        k_c = _matvec(rotation, _cross(f_c, centre))
        out[0] = np.sqrt(ssum) * np.abs(inv_u)
        out[1] = np.sqrt(ssum * (g_c[0] ** 2 + g_c[1] ** 2 + g_c[2] ** 2))
        for i in range(3):
            p_row = [k_a[i] * g_a[j] + k_c[i] * g_c[j] for j in range(3)]
            var = ssum * (0.25 + p_row[0] ** 2 + p_row[1] ** 2 + p_row[2] ** 2)
            out[3 + i] = np.sqrt(np.maximum(var - (s1 - s0) * p_row[i], 0.0))
    out[:, ~np.isfinite(out[:2]).all(axis=0)] = np.inf
    out[:, ~(valid & np.all(sig > 0.0, axis=1))] = np.nan
    out[2] = np.nan
    result: F64 = out.T
    return result
