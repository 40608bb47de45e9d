"""The least-squares family: weighted 6-DOF, constrained degrees of freedom, 5-DOF.

- :func:`lsq6` — weighted 6-DOF least squares (Horn's quaternion, closed form).
- :func:`lsq_constrained` — any parameters of ``(A, C, B, px, py, pz)`` locked at 0:
  rotation about z only (``lock=("A", "B")``), translation only
  (``lock=("A", "C", "B")``), per-axis locks (Gauss-Newton on the free parameters).
- :func:`lsq5` — the paper's model ``Rz(C) · Rx(A)`` by least squares over every
  equation (3) of two or more points (Gauss-Newton from the closed form).

Each minimises ``Σ w_i |R p_M,i + t - p_O,i|²`` with ``w = 1/σ²`` (equal weights when
a used point's sigma is unknown).
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np
import numpy.typing as npt

from correct.errors import InputShapeError
from correct.geometry import apply, matrix_from_angles
from correct.linalg import horn_quaternion, inverse_small_spd, largest_eigenvalue_sym3
from correct.schema import Method
from correct.solvers.closed_form import two_point
from correct.solvers.fit import (
    DEFAULT_MAX_CONDITION,
    F64,
    Bool,
    Obj,
    PoseFit,
    _angles_from_planes,
    _check_mask,
    _check_points,
    _finish,
    _flag,
    _in_chunks,
    _locked,
    _matmul,
    _matvec,
    _no_reasons,
    _rot_from_quat,
    _rot_planes,
    _Stats,
    _stats,
    _weights,
    free_params,
)
from correct.solvers.uncertainty import (
    _body_axes,
    _condition_free_translation,
    _condition_general,
    _gram,
    _inverse_spd,
    _jacobian,
    _param_sigma,
    _sigma_free_translation,
)

# The second principal spread of a point cloud is resolvable from its scatter matrix
# only down to ~sqrt(eps) of the first one; below this fraction it counts as a line.
_COLLINEAR_RTOL = 1e-7
_GN_ATOL_RAD = 1e-15

_ALL_FREE = (True,) * 6


# --------------------------------------------------------------------------- 6-DOF


def _collinear(q: F64, wsum: F64, floor: F64, tol_mm: float) -> Bool:
    """The weighted cloud's spread about its principal axis is at most a tolerance.

    ``sqrt((tr Q - λ_max(Q)) / W)`` — the RMS distance of the points from their best
    line, between the second principal spread and √2 times it — computed without the
    smaller eigenvalues, which a double root makes inaccurate.
    """
    safe = np.where(wsum > 0.0, wsum, 1.0)
    lam1 = largest_eigenvalue_sym3(q)
    off_line = np.sqrt(np.maximum(q[0, 0] + q[1, 1] + q[2, 2] - lam1, 0.0) / safe)
    along = np.sqrt(np.maximum(lam1, 0.0) / safe)
    thr = np.maximum(np.maximum(tol_mm, _COLLINEAR_RTOL * along), floor)
    return np.asarray(off_line <= thr, dtype=bool)


def lsq6(
    nominal: npt.ArrayLike,
    measured: npt.ArrayLike,
    sigma_mm: npt.ArrayLike | None = None,
    *,
    mask: npt.ArrayLike | None = None,
    collinear_tol_mm: float = 1e-6,
    max_condition: float | None = DEFAULT_MAX_CONDITION,
) -> PoseFit:
    """Weighted 6-DOF least squares (Horn's quaternion, no scale).

    Args:
        nominal: array-like, shape (n, k, 3), workpiece coordinates, mm.
        measured: array-like, shape (n, k, 3), ``{O}``, mm.
        sigma_mm: array-like, shape (n, k), optional: 1-σ per point, 0 = unknown. The
            weights are ``1/σ²``; a part with any unknown σ among its used points is
            fitted with equal weights (mixing known and unknown σ has no scale to
            weigh the unknown ones by) and reports NaN sigmas.
        mask: bool array-like, shape (n, k), optional: points to use (default all).
        collinear_tol_mm: absolute floor of the collinearity test.
        max_condition: degenerate above this scaled condition number; None: no test.

    Minimises ``Σ w_i |R p_M,i + t - p_O,i|²``. With the weighted centroids ``c_M``,
    ``c_O`` and ``S = Σ w_i (p_M,i - c_M)(p_O,i - c_O)ᵀ``, ``R`` is the rotation of the
    unit quaternion that is the top eigenvector of Horn's 4×4 ``N(S)`` (Horn 1987,
    section 4; :func:`correct.linalg.horn_quaternion`) and ``t = c_O - R c_M`` — the
    same minimiser as Umeyama's SVD (1991, eq. 39) without a batched LAPACK call.

    Degenerate (reason "collinear points") when fewer than 3 points are used or the
    nominal or the measured cloud's RMS distance from its best line is at most
    ``max(collinear_tol_mm, 1e-7 × its RMS extent along the line, 3 σ_max)``: the
    rotation about the line is then not determined.
    """
    nom, meas, sig = _check_points(nominal, measured, sigma_mm)
    n, k, _ = nom.shape
    used = _check_mask(mask, (n, k))
    return _in_chunks(
        n,
        lambda sl: _lsq6(nom[sl], meas[sl], sig[sl], used[sl], collinear_tol_mm, max_condition),
    )


def _lsq6(
    nom: F64,
    meas: F64,
    sig: F64,
    used: Bool,
    collinear_tol_mm: float,
    max_condition: float | None,
) -> PoseFit:
    n = nom.shape[0]
    st = _stats(nom, meas, sig, used)
    qn, qm = st.q_nom, st.q_meas
    e0 = 0.5 * (qn[0, 0] + qn[1, 1] + qn[2, 2] + qm[0, 0] + qm[1, 1] + qm[2, 2])
    quat = horn_quaternion(st.h, e0)
    rotation = _rot_from_quat(quat)
    translation = st.c_meas - _matvec(rotation, st.c_nom)

    degenerate = np.zeros(n, dtype=bool)
    reasons = _no_reasons(n)
    _flag(degenerate, reasons, st.n_used < 3, "collinear points: fewer than 3 points in the fit")
    noise = 3.0 * np.max(np.where(used, sig, 0.0), axis=1)
    bad = _collinear(st.q_nom, st.wsum, noise, collinear_tol_mm)
    _flag(degenerate, reasons, bad, "collinear points: the nominal points lie on a line")
    bad = _collinear(st.q_meas, st.wsum, noise, collinear_tol_mm)
    _flag(degenerate, reasons, bad, "collinear points: the measured points lie on a line")
    angles = _angles_from_planes(rotation)
    rot_free = (True, True, True)
    condition = np.where(degenerate, np.nan, _condition_free_translation(angles, st, rot_free))
    sigma = _sigma_free_translation(angles, rotation, st, rot_free, ~degenerate)
    return _finish(
        Method.LSQ6,
        st,
        sig,
        used,
        rotation,
        translation,
        angles,
        degenerate,
        reasons,
        _ALL_FREE,
        sigma,
        condition,
        max_condition,
        quat,
    )


# --------------------------------------------------------------------------- constrained


def _min_points(free: tuple[bool, ...]) -> int:
    """Fewest points that can determine the free parameters."""
    n_rot = sum(free[:3])
    return 1 if n_rot == 0 else (2 if n_rot <= 2 else 3)


def _method_of(free: tuple[bool, ...]) -> Method:
    """The method name of a lock set, by its rotation model (translation locks are
    reported in :attr:`PoseFit.locked`)."""
    locked = frozenset(p for p in _locked(free) if p in ("A", "C", "B"))
    return {
        frozenset(): Method.LSQ6,
        frozenset({"B"}): Method.LSQ5,
        frozenset({"A", "B"}): Method.Z_ROTATION,
        frozenset({"A", "C", "B"}): Method.TRANSLATION,
    }.get(locked, Method.LSQ6)


def _gauss_newton_rotation(
    st: _Stats, angles: F64, rot_free: tuple[bool, ...], iterations: int, active: Bool
) -> tuple[F64, Bool]:
    """Gauss-Newton on the free angles (``(3, n)``) with the translation eliminated.

    For any ``R`` the best translation is ``t = c_O - R c_M``; what is left is
    ``Σ w |R a_i - b_i|²`` over centred points, whose gradient and Gauss-Newton matrix
    need only ``S = Σ w a bᵀ`` and ``Q = Σ w a aᵀ``: with ``∂R/∂θ_a = R [f_a]×``,
    ``-Jᵀ W r = Σ w (R (f_a × a))·b = f_a · axial(S R)`` (the term in ``R a`` vanishes
    since ``R`` preserves lengths) and ``Jᵀ W J = G`` of
    :func:`~correct.solvers.uncertainty._gram`. The cost of an iteration is independent
    of the number of points.
    """
    angles = angles.copy()
    idx = [i for i, f in enumerate(rot_free) if f]
    singular = np.zeros(angles.shape[1], dtype=bool)
    for _ in range(iterations):
        axes = _body_axes(angles, rot_free)
        inv, singular = inverse_small_spd(_gram(axes, st.q_nom))
        m = _matmul(st.h, _rot_planes(angles))
        axial = np.stack([m[1, 2] - m[2, 1], m[2, 0] - m[0, 2], m[0, 1] - m[1, 0]])
        grad = [np.sum(f * axial, axis=0) for f in axes]
        done = True
        for a, i in enumerate(idx):
            step = sum(inv[a, b] * grad[b] for b in range(len(idx)))
            step = np.where(singular | ~active, 0.0, step)
            angles[i] += step
            done &= bool(np.all(np.abs(step) <= _GN_ATOL_RAD + 1e-14 * np.abs(angles[i])))
        if done:
            break
    return angles, singular


def _gauss_newton_general(
    nom: F64, meas: F64, w: F64, free: tuple[bool, ...], angles: F64, iterations: int, active: Bool
) -> tuple[F64, F64, Bool]:
    """Gauss-Newton on the free parameters of ``(A, C, B, px, py, pz)`` (any locks).

    Works per part (``(n, 3)`` angles in, ``(n, 3)`` angles and translations out).
    """
    params = np.zeros((nom.shape[0], 6))
    params[:, :3] = angles
    idx = np.array([i for i, f in enumerate(free) if f])
    singular = np.zeros(nom.shape[0], dtype=bool)
    # Each part iterates until its own step is below the tolerance, then stops: one
    # part still moving in the last digits no longer keeps every part of the batch
    # iterating to the limit (lsq6 + lock pz: 30 iterations of 10,000 parts for what
    # all but a few finish in 4-6).
    rows = np.flatnonzero(active)
    for _ in range(iterations):
        if rows.size == 0:
            break
        p = params[rows]
        rotation = matrix_from_angles(p[:, 0], p[:, 1], p[:, 2])
        resid = apply(rotation, p[:, 3:], nom[rows]) - meas[rows]
        jac = _jacobian(p[:, :3], nom[rows], free)
        normal = np.einsum("nkip,nk,nkiq->npq", jac, w[rows], jac)
        grad = np.einsum("nkip,nk,nki->np", jac, w[rows], resid)
        inv, sing = _inverse_spd(normal)
        singular[rows] = sing
        step = -np.einsum("npq,nq->np", inv, grad)
        step[sing] = 0.0
        moved = p[:, idx] + step
        params[rows[:, None], idx[None, :]] = moved
        done = np.all(np.abs(step) <= 1e-14 * (1.0 + np.abs(moved)), axis=1)
        rows = rows[~done]
    return params[:, :3], params[:, 3:], singular


def _fit_constrained(
    method: Method,
    nom: F64,
    meas: F64,
    sig: F64,
    used: Bool,
    free: tuple[bool, ...],
    start: F64,
    degenerate: Bool,
    reasons: Obj,
    iterations: int,
    max_condition: float | None,
) -> PoseFit:
    """``start``: ``(n, 3)`` angles; locked ones are ignored."""
    n = nom.shape[0]
    rot_free = free[:3]
    angles = np.where(np.array(rot_free)[:, None], np.nan_to_num(start.T), 0.0)
    need = _min_points(free)
    few = used.sum(axis=1) < need
    _flag(degenerate, reasons, few, f"fewer than {need} point(s) in the fit")
    st = _stats(nom, meas, sig, used)
    if all(free[3:]):
        singular = np.zeros(n, dtype=bool)
        if rot_free == (False, True, False):
            # Rotation about z only: maximise tr(Rz(C) S), a closed form.
            h = st.h
            angles[1] = np.arctan2(h[0, 1] - h[1, 0], h[0, 0] + h[1, 1])
        elif any(rot_free):
            angles, singular = _gauss_newton_rotation(st, angles, rot_free, iterations, ~degenerate)
        rotation = _rot_planes(angles)
        translation = st.c_meas - _matvec(rotation, st.c_nom)
        condition = _condition_free_translation(angles, st, rot_free)
        sigma = _sigma_free_translation(angles, rotation, st, rot_free, ~degenerate)
    else:
        w = _weights(sig, used)
        ang_n, trans_n, singular = _gauss_newton_general(
            nom, meas, w, free, np.ascontiguousarray(angles.T), iterations, ~degenerate
        )
        angles = np.ascontiguousarray(ang_n.T)
        rotation = _rot_planes(angles)
        translation = np.ascontiguousarray(trans_n.T)
        condition = _condition_general(ang_n, nom, w, free)
        sigma = _param_sigma(ang_n, nom, sig, used, ~degenerate, free)
    condition = np.where(singular, np.inf, condition)
    condition = np.where(degenerate, np.nan, condition)
    return _finish(
        method,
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


def lsq_constrained(
    nominal: npt.ArrayLike,
    measured: npt.ArrayLike,
    sigma_mm: npt.ArrayLike | None = None,
    *,
    lock: Iterable[str] = (),
    mask: npt.ArrayLike | None = None,
    start: npt.ArrayLike | None = None,
    iterations: int = 30,
    collinear_tol_mm: float = 1e-6,
    max_condition: float | None = DEFAULT_MAX_CONDITION,
) -> PoseFit:
    """Weighted least squares with some of ``(A, C, B, px, py, pz)`` locked at 0.

    The metrology best fits with constrained degrees of freedom:
    ``lock=("A", "B")`` rotation about z only (closed form), ``lock=("A", "C", "B")``
    translation only (``t = c_O - c_M``), any other set per axis (Gauss-Newton on the
    free parameters; with all translations free the translation is eliminated and
    only the free angles are iterated). Locked translations mean ``t_j = 0`` in
    ``{O}``; locked angles are exactly 0 in ``R = Rz(C) · Rx(A) · Ry(B)``.

    Args:
        lock: parameter names, among :data:`PARAMS`.
        start: ``(n, 3)`` starting ``(A, C, B)`` in radians; default the unlocked angles
            of :func:`lsq6` where it has a solution (3+ points), else 0 — pose offsets
            are small, where Gauss-Newton converges from 0.
        iterations: Gauss-Newton limit.

    Degenerate when fewer points are used than the free parameters need (1 for
    translation only, 2 with up to two free angles, 3 with all three), when the
    normal matrix is singular or above ``max_condition``. No locks: :func:`lsq6`.
    """
    free = free_params(lock)
    if all(free):
        return lsq6(
            nominal,
            measured,
            sigma_mm,
            mask=mask,
            collinear_tol_mm=collinear_tol_mm,
            max_condition=max_condition,
        )
    nom, meas, sig = _check_points(nominal, measured, sigma_mm)
    n, k, _ = nom.shape
    used = _check_mask(mask, (n, k))
    if start is None:
        init = np.zeros((n, 3))
        if any(free[:3]) and k >= 3 and (free[:3] != (False, True, False) or not all(free[3:])):
            s6 = lsq6(nom, meas, sig, mask=used, max_condition=None)
            init = np.where(s6.degenerate[:, None], 0.0, s6.angles)
    else:
        init = np.asarray(start, dtype=np.float64)
        if init.shape != (n, 3) or not np.all(np.isfinite(init)):
            raise InputShapeError("start", f"finite (A, C, B) of shape {(n, 3)}", init.shape)
    return _fit_constrained(
        _method_of(free),
        nom,
        meas,
        sig,
        used,
        free,
        init,
        np.zeros(n, dtype=bool),
        _no_reasons(n),
        iterations,
        max_condition,
    )


# --------------------------------------------------------------------------- 5-DOF


def lsq5(
    nominal: npt.ArrayLike,
    measured: npt.ArrayLike,
    sigma_mm: npt.ArrayLike | None = None,
    *,
    mask: npt.ArrayLike | None = None,
    lock: Iterable[str] = (),
    iterations: int = 30,
    max_small_angle_deg: float = 10.0,
    max_condition: float | None = DEFAULT_MAX_CONDITION,
) -> PoseFit:
    """Weighted least squares of the paper's model ``R = Rz(C) · Rx(A)`` on all points.

    Gauss-Newton on ``(A, C)`` (the translation eliminated, as in
    :func:`lsq_constrained`) over every equation (3) of every used point, started
    from the closed form: :func:`two_point` on the used pair farthest apart, or with
    three or more non-collinear points :func:`lsq6` with ``B`` dropped. With two
    points this uses the sixth equation that the closed form leaves out. Weights and
    sigmas as in :func:`lsq6`; ``lock`` adds locks to ``B``'s (e.g. ``("pz",)``).

    Degenerate when the start is (a pair that leaves ``A`` or ``C`` undetermined, or
    whose sign of ``A`` is ambiguous), when the normal matrix is singular or above
    ``max_condition``.
    """
    free = free_params(("B", *lock))
    nom, meas, sig = _check_points(nominal, measured, sigma_mm, min_k=2)
    n, k, _ = nom.shape
    used = _check_mask(mask, (n, k))

    degenerate = used.sum(axis=1) < 2
    reasons = _no_reasons(n)
    reasons[degenerate] = "fewer than 2 points in the fit"
    angles = np.zeros((n, 3))
    start6 = lsq6(nom, meas, sig, mask=used, max_condition=None) if k >= 3 else None
    need_pair = np.ones(n, dtype=bool) if start6 is None else start6.degenerate & ~degenerate
    if start6 is not None:
        good = ~start6.degenerate
        angles[good, :2] = start6.angles[good, :2]
    if np.any(need_pair):
        idx = np.flatnonzero(need_pair)
        if k == 2:
            i, j = np.zeros(idx.size, dtype=np.int64), np.ones(idx.size, dtype=np.int64)
        else:
            # The used pair farthest apart (a (k, k) distance table per part).
            dist = np.linalg.norm(nom[idx][:, :, None, :] - nom[idx][:, None, :, :], axis=-1)
            pair_ok = used[idx][:, :, None] & used[idx][:, None, :]
            flat = np.argmax(np.where(pair_ok, dist, -1.0).reshape(idx.size, k * k), axis=1)
            i, j = np.divmod(flat, k)
        pair_nom = np.stack([nom[idx, i], nom[idx, j]], axis=1)
        pair_meas = np.stack([meas[idx, i], meas[idx, j]], axis=1)
        pair_sig = np.stack([sig[idx, i], sig[idx, j]], axis=1)
        start2 = two_point(
            pair_nom,
            pair_meas,
            pair_sig,
            max_small_angle_deg=max_small_angle_deg,
            max_condition=None,
        )
        angles[idx, :2] = np.where(start2.degenerate[:, None], 0.0, start2.angles[:, :2])
        fresh = start2.degenerate & ~degenerate[idx]
        reasons[idx[fresh]] = np.asarray(start2.reason, dtype=object)[fresh]
        degenerate[idx] |= start2.degenerate
    return _fit_constrained(
        Method.LSQ5,
        nom,
        meas,
        sig,
        used,
        free,
        angles,
        degenerate,
        reasons,
        iterations,
        max_condition,
    )
