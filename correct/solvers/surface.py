"""Mixed point / surface weighted least squares, and which parameters the features determine.

shared/CONTRACT.md, "Surface points": a point feature gives three equations,
``m - (R p + t) = 0``; a surface point (a feature with a unit normal ``n`` in the
workpiece frame, as a touch probe or a 1-D search measures it) gives one,
``(m - (R p + t)) · (R n) = 0``. Each equation is weighted by ``1/σ²`` of its feature
(equal weights when a used feature's σ is unknown, as in :func:`~correct.solvers.lsq6`).

**The equations in the workpiece frame.** With ``q = Rᵀ (m - t)`` (the measured point
in ``{M}``) a surface residual is ``r = (q - p) · n``; with the body axes ``f_a``
(``∂R/∂θ_a = R [f_a]×``, :func:`~correct.solvers.uncertainty._body_axes`) its
derivatives are ``∂r/∂θ_a = -f_a · (q × n)`` and ``∂r/∂t = -R n``: the line through
the contact point along the normal, in Plücker form — only the contact's distance from
the face enters, wherever on the face the search touched. A point's three equations
sum to closed forms in its moments (``Σ w (|p|² I - p pᵀ)``, ``[Σ w p]× Rᵀ``, ...), so
an iteration costs the same per feature whatever its kind. Gauss-Newton on the six
parameters ``θ = (A, C, B)`` (``R = Rz(C) · Rx(A) · Ry(B)``) and ``t = (px, py, pz)``,
from the identity, or from :func:`~correct.solvers.lsq6` on the part's point features
when it has three or more; the 6×6 normal equations are solved by an unrolled batched
Cholesky (:func:`~correct.linalg.cholesky_planes`), no LAPACK call per part. When no
parameter of a chunk is held the steps are solved in the body frame and mapped to the
parameters (:func:`_body_step`, the same iterates), the normal matrix turned to the
parameters once, for the sigmas.

**Every parameter free** (3-2-1, mixed parts; no locks, no ``dofs``, six equations or
more): :func:`_free_fit` decides identifiability from the pivots of the first step's
factor, stops Gauss-Newton once its steps are small and certifies the last one by a
chord step (the new gradient, the last factor) instead of another evaluation; the parts
it cannot vouch for (not all six determined, singular, slow to converge) are solved
again by the general path. Its results agree with the general path's to rounding in the
offsets (a few 1e-13 mm) and within 1e-6 relative in the sigmas and condition numbers
(taken from the normal matrix one small step before the solution).

**Compiled** (:mod:`~correct.solvers.surface_jit`, numba): in a call of
``KERNEL_AFTER`` parts or more once numba is loaded in the process
(``KERNEL_COLD_AFTER`` in a fresh one, where its load must be repaid), a chunk of surface
points only (six or more a part, every parameter free) takes :func:`_free_fit`'s steps
and decisions in per-part kernels, part-major, from the inputs as given to the residuals
(:func:`~correct.solvers.surface_compiled._free_fit_compiled`; the same numbers to
rounding, and the same parts left to the general path).

**Identifiability** (:func:`~correct.solvers.surface_linalg.identify`): the normal
matrix at the identity, scaled per unit weight with the rotations times the RMS radius
``L`` of the contact points (1 on the diagonal for a well spread cloud), is reduced
column by column in the order *translations first* — at each step the free
translation with the largest remaining Schur complement (pivoting: the axis closest to
the measured normals) — *then C, A, B*.
A parameter is solved when its Schur complement given the parameters already chosen
exceeds ``rank_tol`` (default 1e-6: its 1-σ would otherwise be more than 1000 times that
of a well spread cloud of the same size); the others are held at 0. This is the
contract's rule: where a choice remains, rotations are held before translations, ``B``
first, then ``A``, then ``C``. The number solved is the Jacobian's rank to that
tolerance. A part whose features determine none of the free parameters is
``degenerate``; its numbers are NaN, never a guess.

The solved block then has to pass the same gates as every fit: a singular or
``max_condition``-exceeding normal matrix is ``degenerate``. Its condition number (the
scaled solved block at the solution) is estimated by power iteration on the block and on
its inverse (a lower bound, within a few per cent for these matrices), with the solved
translations taken at the contact points' centroid as :func:`~correct.solvers.lsq6`
reports it.
"""

from __future__ import annotations

import dataclasses
import sys
from collections.abc import Iterable
from typing import Any

import numpy as np
import numpy.typing as npt

from correct.errors import InputShapeError
from correct.linalg import cholesky_planes_stacked as cholesky_planes
from correct.linalg import cholesky_solve
from correct.schema import Method
from correct.solvers.fit import (
    _SIGMA_FLOOR_MM,
    DEFAULT_MAX_CONDITION,
    F64,
    PARAMS,
    Bool,
    Obj,
    PoseFit,
    _check_mask,
    _check_points,
    _flag,
    _gate_condition,
    _in_chunks,
    _locked,
    _no_reasons,
    _quat_planes,
    free_params,
)
from correct.solvers.lsq import lsq6
from correct.solvers.surface_compiled import _free_fit_compiled, _kernels, _surfaces_only
from correct.solvers.surface_linalg import (
    argmax0,
    back_substitute,
    centring,
    congruent_fast,
    congruent_inverse_fast,
    factor,
    identify,
    inverse,
    largest_eigenvalue,
    quat_from_trig,
    rot_axes,
    rot_axes_trig,
    solve_factored,
)
from correct.solvers.surface_model import (
    _FREE_EVALS,
    _LAST_ATOL,
    _MOVED_TOL,
    _NEAR_ATOL,
    _NORMAL_MIN,
    _augmented,
    _body_step,
    _converged,
    _gradient,
    _hold,
    _normal_equations,
    _scale,
    _scaled,
    _scales,
    _Stats,
    _stats,
    _to_params,
    _to_step,
)

__all__ = ["DEFAULT_RANK_TOL", "dofs_text", "lsq_surface", "robust_surface", "surface_mask"]

DEFAULT_RANK_TOL = 1e-6
_ITERATIONS = 30
# Parts per chunk: a chunk's (6, 6, n) planes (1.2 MB) stay in the 2 MB L2 cache
# (8,192, the point solvers' chunk, measured 10 % slower).
_CHUNK = 4096
# Parts in one call from which chunks of surface points only (3-2-1, ...) are fitted by
# the compiled kernels (:mod:`~correct.solvers.surface_jit`; the same numbers to
# rounding): ~3 µs a part saved against numba's import and the kernels' set-up, ~0.55 s
# once a process (their first compilation on a machine ~10 s). So: from KERNEL_AFTER
# parts once numba is in this process, from KERNEL_COLD_AFTER in a fresh one (a fresh
# process's call of 50,000 3-2-1 parts took 0.68-0.70 s compiled, 0.24-0.29 s on the
# planes; of 200,000, 0.89-0.97 s against 0.84-1.05 s).
KERNEL_AFTER = 50_000
KERNEL_COLD_AFTER = 200_000


def _use_kernels(n: int) -> bool:
    return n >= KERNEL_AFTER and (n >= KERNEL_COLD_AFTER or "numba" in sys.modules)


def surface_mask(normal: npt.ArrayLike | None, shape: tuple[int, ...]) -> tuple[F64, Bool]:
    """Unit normals ``(n, k, 3)`` (0 for point features) and the ``(n, k)`` surface flags.

    A feature whose normal has any NaN component is a point feature.
    """
    n, k = shape
    if normal is None:
        return np.zeros((n, k, 3)), np.zeros((n, k), dtype=bool)
    nn = np.asarray(normal, dtype=np.float64)
    if nn.shape != (n, k, 3):
        raise InputShapeError("normal", f"shape {(n, k, 3)} (NaN for point features)", nn.shape)
    x, y, z = nn[..., 0], nn[..., 1], nn[..., 2]
    surf = np.isfinite(x) & np.isfinite(y) & np.isfinite(z)
    if surf.all():  # the same numbers as the general case, without the masking
        length = np.sqrt(x * x + y * y + z * z)
        if np.any(~(length > _NORMAL_MIN)):
            raise InputShapeError("normal", "unit vectors (or NaN for a point)", "a zero normal")
        out: F64 = nn / length[..., None]
        return out, surf
    length = np.linalg.norm(np.where(surf[..., None], nn, 0.0), axis=-1)
    if np.any(surf & ~(length > _NORMAL_MIN)):
        raise InputShapeError("normal", "unit vectors (or NaN for a point)", "a zero normal")
    unit = np.where(surf[..., None], nn / np.where(surf, length, 1.0)[..., None], 0.0)
    return unit, surf


def dofs_text(solved: Bool) -> list[str | None]:
    """``parts/dofs`` of ``(n, 6)`` flags: the solved names joined by ``,``; None if none."""
    names = np.array(PARAMS, dtype=object)
    return [",".join(names[row]) if row.any() else None for row in np.asarray(solved, bool)]


def _names(flags: Bool) -> list[str]:
    return [", ".join(p for p, f in zip(PARAMS, col, strict=True) if f) for col in flags.T]


def lsq_surface(
    nominal: npt.ArrayLike,
    measured: npt.ArrayLike,
    sigma_mm: npt.ArrayLike | None = None,
    normal: npt.ArrayLike | None = None,
    *,
    mask: npt.ArrayLike | None = None,
    lock: Iterable[str] = (),
    dofs: npt.ArrayLike | None = None,
    iterations: int = _ITERATIONS,
    rank_tol: float = DEFAULT_RANK_TOL,
    max_condition: float | None = DEFAULT_MAX_CONDITION,
) -> PoseFit:
    """Weighted least squares over point features and surface points (module docstring).

    Args:
        nominal: array-like, shape (n, k, 3): feature points, workpiece frame, mm (for a
            surface point a point of the face).
        measured: array-like, shape (n, k, 3): measured points in ``{O}``, mm.
        sigma_mm: array-like, shape (n, k), optional: 1-σ per feature (along the normal
            for a surface point), 0 = unknown.
        normal: array-like, shape (n, k, 3), optional: unit normals in the workpiece
            frame; NaN for a point feature. None: every feature is a point.
        mask: bool array-like, shape (n, k), optional: features to use (default all).
        lock: parameters held at 0 whatever the features determine.
        dofs: bool array-like, shape (n, 6), optional: solve exactly these parameters;
            a part whose features do not determine all of them is degenerate (what the
            leave-one-out fits of :func:`robust_surface` use).
        iterations: Gauss-Newton limit.
        rank_tol: the identifiability threshold (module docstring).
        max_condition: degenerate above this scaled condition number; None: no test.

    Returns:
        A :class:`PoseFit` with method ``surface``; ``solved`` says per part which
        parameters were determined, the rest are exactly 0 with NaN sigmas. For a
        surface point ``residual_mm`` is the signed distance of the measured point from
        the fitted face (positive out of the material), ``fitted`` its foot on the face.
    """
    nom, meas, sig = _check_points(nominal, measured, sigma_mm)
    n, k, _ = nom.shape
    nrm = None
    if normal is not None:  # unit normals and surface flags per chunk (:func:`_stats`)
        nrm = np.asarray(normal, dtype=np.float64)
        if nrm.shape != (n, k, 3):
            raise InputShapeError("normal", f"shape {(n, k, 3)} (NaN for point features)",
                                  nrm.shape)  # fmt: skip
    used = _check_mask(mask, (n, k))
    free = free_params(lock)
    fixed: Bool | None = None
    constrained = np.zeros(n, dtype=bool)
    if dofs is not None:
        fixed = np.asarray(dofs)
        if fixed.shape != (n, 6) or fixed.dtype != np.bool_:
            raise InputShapeError("dofs", f"bool array of shape {(n, 6)}", fixed.shape)
        # A row of all False leaves that part to identification.
        fixed = np.where(fixed.any(axis=1, keepdims=True), fixed, np.asarray(free)[None, :])
        constrained = np.asarray(np.asarray(dofs).any(axis=1), dtype=bool)
    compiled = _use_kernels(n)
    return _in_chunks(
        n,
        lambda sl: _lsq_surface(
            nom[sl],
            meas[sl],
            sig[sl],
            None if nrm is None else nrm[sl],
            used[sl],
            free,
            None if fixed is None else fixed[sl],
            constrained[sl],
            iterations,
            rank_tol,
            max_condition,
            compiled,
        ),
        size=_CHUNK,
    )


def _start(nom: F64, meas: F64, sig: F64, surf: Bool, used: Bool) -> tuple[F64, F64]:
    """``(3, n)`` angles and translation: :func:`lsq6` on 3+ point features, else 0."""
    n = nom.shape[0]
    angles, t = np.zeros((3, n)), np.zeros((3, n))
    points = used & ~surf
    if np.any(points.sum(axis=1) >= 3):
        s6 = lsq6(nom, meas, sig, mask=points, max_condition=None)
        good = ~s6.degenerate
        angles[:, good] = s6.angles[good].T
        t[:, good] = s6.translation[good].T
    return angles, t


def _lsq_surface(
    nom: F64,
    meas: F64,
    sig: F64,
    nrm: F64 | None,
    used: Bool,
    free: tuple[bool, ...],
    fixed: Bool | None,
    constrained: Bool,
    iterations: int,
    rank_tol: float,
    max_condition: float | None,
    compiled: bool = False,
) -> PoseFit:
    free_fit = fixed is None and all(free) and iterations >= _FREE_EVALS
    kernels = None
    if compiled and free_fit and nrm is not None and _surfaces_only(nrm, used):
        kernels = _kernels()
    if kernels is not None and nrm is not None:
        # Every parameter free, six or more surface points a part and no point feature.
        fit, fail = _free_fit_compiled(kernels, nom, meas, sig, nrm, used, rank_tol,
                                       max_condition)  # fmt: skip
    else:
        st = _stats(nom, meas, sig, nrm, used)
        if not (free_fit and bool((st.wsum > 0.0).all()) and bool((st.n_eq >= 6.0).all())):
            return _general(st, nom, meas, sig, used, free, fixed, constrained, iterations,
                            rank_tol, max_condition)  # fmt: skip
        # Every parameter free and enough equations for all six: the fast path.
        fit, fail = _free_fit(st, nom, meas, sig, used, rank_tol, max_condition)
    # The parts the fast path cannot vouch for, solved again by the general one.
    idx = np.flatnonzero(fail)
    if idx.size:
        sub_nrm = None if nrm is None else nrm[idx]
        sub = _general(_stats(nom[idx], meas[idx], sig[idx], sub_nrm, used[idx]),
                       nom[idx], meas[idx], sig[idx], used[idx], free, None,
                       constrained[idx], iterations, rank_tol, max_condition)  # fmt: skip
        fit = _overwrite(fit, idx, sub)
    return fit


def _free_fit(
    st: _Stats,
    nom: F64,
    meas: F64,
    sig: F64,
    used: Bool,
    rank_tol: float,
    max_condition: float | None,
) -> tuple[PoseFit, Bool]:
    """The fit of a chunk with every parameter free, and the ``(n,)`` parts it does not
    vouch for (to be solved by :func:`_general`).

    Identification: the identity's system factored in :func:`identify`'s order
    (translations, then ``C, A, B``: :func:`_identity_order`) — the pivots of the
    rotations are their Schur complements given the translations — and the greedy
    translation pivots of ``E`` (:func:`_translations_determined`): a part all of whose
    pivots exceed ``rank_tol`` has all six solved whatever the order within the
    translations; the others are left to :func:`identify`. That factor is also the
    first step's. Gauss-Newton in the body frame until every step is below
    ``_NEAR_ATOL`` (relative) and all but a 64th of them below ``_MOVED_TOL`` (at most
    ``_FREE_EVALS`` evaluations; the one after a step below ``_LAST_ATOL`` in the
    parameters). The last step is then checked and refined by a chord step: the
    gradient at the new iterate with the last evaluation's factor, the Newton step to a
    relative ``1e-6`` or so (its iterate moved by at most ``_NEAR_ATOL``), at a third
    of an evaluation. A part is vouched for when that step is below ``_STEP_ATOL``
    (:func:`_converged`, the criterion of :func:`_general`; the next one would be of the
    order of its square) and the step before it below ``_MOVED_TOL``: the sigmas come
    from the last evaluation's normal matrix, that step away from the solution.
    """
    n = st.wsum.shape[0]
    aug0 = _augmented(st, None, np.zeros((3, n)))
    low0, sing0 = factor(_identity_order(aug0))
    radius, centre = _scale(st)
    fail = sing0 | ~_all_determined(low0, st, radius, rank_tol)
    safe_radius = np.where(radius > 0.0, radius, 1.0)
    angles, t = _start(nom, meas, sig, st.surf.T, used)
    x = np.concatenate([angles, t])
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        rot: F64 | None = None
        axes: F64 | None = None
        in_order = False  # the factor in :func:`_identity_order`'s order
        if np.any(x):
            rot, axes = rot_axes(x[:3])
            aug = _augmented(st, rot, x[3:])
            step, singular, low = _body_step(aug, rot, axes)
        else:
            aug, low, singular, in_order = aug0, low0, sing0, True
            step = _to_step(back_substitute(low0, low0[-1])[_FROM_ORDER], None, None)
        evals = 1
        params = False  # the last factor is the parameters' (it then serves the sigmas)
        while True:
            if singular.any():
                step[:, singular] = 0.0
            x_new = x + step
            # The normal matrix at x serves the sigmas if the step is small against the
            # solution's scale: its relative error is about the step's angle plus its
            # translation over the contacts' RMS radius.
            moved = np.max(np.abs(step[:3]), axis=0)
            moved += np.max(np.abs(step[3:]), axis=0) / safe_radius
            if evals >= _FREE_EVALS or (
                _converged(step, x_new, _NEAR_ATOL).all()
                and np.count_nonzero(~(moved <= _MOVED_TOL)) <= n // 64
            ):
                break
            # The next step expected near: the normal matrix turned to the parameters
            # now (its factor then serves the chord step and the sigmas).
            params = bool(_converged(step, x_new, _LAST_ATOL).all())
            x = x_new
            rot, axes = rot_axes(x[:3])
            aug = _augmented(st, rot, x[3:])
            if params:
                h = _to_params(aug, rot, axes)
                low, singular = factor(h)
                step = solve_factored(low, _gradient(aug, rot, axes))
            else:
                step, singular, low = _body_step(aug, rot, axes)
            in_order = False
            evals += 1
        # The chord step at x_new: its gradient, the last evaluation's factor.
        rot_new, axes_new = rot_axes(x_new[:3])
        g = _augmented(st, rot_new, x_new[3:], gradient_only=True)
        if params:
            delta = solve_factored(low, _gradient(g, rot_new, axes_new))
        elif in_order:
            delta = _to_step(solve_factored(low[:6], g[6, _TO_ORDER])[_FROM_ORDER], rot, axes)
        else:
            delta = _to_step(solve_factored(low[:6], g[6]), rot, axes)
        x_fin = x_new + delta
        fail |= singular | ~_converged(delta, x_fin) | ~(moved <= _MOVED_TOL)
    if params:
        low_h, sing_h = low, singular
    else:
        h = _to_params(aug, rot, axes)
        low_h, sing_h = factor(h)
    rot_f, axes_f, tr = rot_axes_trig(x_fin[:3])
    solved = np.ones((6, n), dtype=bool)
    fit = _finish(st, used, sig, h, low_h, sing_h, ~solved, solved, (True,) * 6,
                  x_fin[:3], x_fin[3:], radius, centre, np.zeros(n, dtype=bool),
                  _no_reasons(n), max_condition, (rot_f, axes_f, quat_from_trig(tr)))  # fmt: skip
    return fit, fail


# The identity's body-frame system in :func:`identify`'s order: τ, then ω_z, ω_x, ω_y
# (C, A, B); _TO_ORDER takes a (ω, τ) vector to it, _FROM_ORDER back.
_ID_ORDER = [2, 0, 1]
_TO_ORDER = [3, 4, 5, 2, 0, 1]
_FROM_ORDER = [4, 5, 3, 0, 1, 2]


def _identity_order(a: F64) -> F64:
    """:func:`_augmented`'s ``(7, 6, n)`` system (lower triangle) in the order of
    :data:`_TO_ORDER`."""
    b = np.empty_like(a)
    b[:3, :3] = a[3:6, 3:6]
    b[3:6, :3] = a[3:6, _ID_ORDER].transpose(1, 0, 2)  # D = Σ w c uᵀ, rows C, A, B
    b[3:6, 3:6] = a[:3, :3][_ID_ORDER][:, _ID_ORDER]
    b[6] = a[6, _TO_ORDER]
    return b


def _all_determined(low: F64, st: _Stats, radius: F64, rank_tol: float) -> Bool:
    """``(n,)`` :func:`identify` would solve all six parameters (to rounding): the
    rotations' pivots of the factor of :func:`_identity_order`'s system, scaled as
    :func:`_scaled`, and the translations' greedy pivots all above ``rank_tol``."""
    per = 1.0 / st.wsum
    inv = 1.0 / np.where(radius > 0.0, radius, 1.0)
    rs = inv * inv * per
    ok = _translations_determined(st.e_mat * per, rank_tol)
    for j in (3, 4, 5):
        ok &= low[j, j] * low[j, j] * rs > rank_tol
    return ok


def _translations_determined(e: F64, tol: float) -> Bool:
    """``(n,)`` the greedy pivots of :func:`identify`'s translation rounds on the
    ``(3, 3, n)`` scaled ``E`` all exceed ``tol``."""
    n = e.shape[2]
    flat = e.reshape(9, n)
    diag = flat[[0, 4, 8]]
    j = argmax0(diag)
    p1 = np.max(diag, axis=0)
    ia = np.where(j == 0, 1, 0)
    ib = np.where(j == 2, 1, 2)

    line = flat.reshape(-1)
    part = np.arange(n)

    def at(r: npt.NDArray[np.intp], c: npt.NDArray[np.intp]) -> F64:
        out: F64 = line[(3 * r + c) * n + part]
        return out

    e_aj, e_bj = at(ia, j), at(ib, j)
    f = 1.0 / np.where(p1 > tol, p1, 1.0)
    s_aa = at(ia, ia) - e_aj * e_aj * f
    s_bb = at(ib, ib) - e_bj * e_bj * f
    s_ab = at(ia, ib) - e_aj * e_bj * f
    p2 = np.maximum(s_aa, s_bb)
    p3 = (s_aa * s_bb - s_ab * s_ab) / np.where(p2 > tol, p2, 1.0)
    out: Bool = (p1 > tol) & (p2 > tol) & (p3 > tol)
    return out


def _overwrite(fit: PoseFit, idx: npt.NDArray[np.intp], sub: PoseFit) -> PoseFit:
    """``fit`` with the parts ``idx`` replaced by those of ``sub`` (in place where it can)."""
    n = fit.n_parts
    changes: dict[str, Any] = {}
    for f in dataclasses.fields(PoseFit):
        value = getattr(fit, f.name)
        new = getattr(sub, f.name)
        if f.name in ("reason", "notes"):
            texts = list(value)
            for i, text in zip(idx.tolist(), new, strict=True):
                texts[i] = text
            changes[f.name] = tuple(texts)
        elif isinstance(value, np.ndarray) and value.ndim and value.shape[0] == n:
            if not value.flags.writeable:
                value = changes[f.name] = value.copy()
            value[idx] = new
    return dataclasses.replace(fit, **changes) if changes else fit


def _general(
    st: _Stats,
    nom: F64,
    meas: F64,
    sig: F64,
    used: Bool,
    free: tuple[bool, ...],
    fixed: Bool | None,
    constrained: Bool,
    iterations: int,
    rank_tol: float,
    max_condition: float | None,
) -> PoseFit:
    """Identification, Gauss-Newton and the fit's numbers, for any locks, ``dofs`` and
    pattern (the module docstring)."""
    n = nom.shape[0]
    degenerate = np.zeros(n, dtype=bool)
    reasons = _no_reasons(n)
    _flag(degenerate, reasons, ~(st.wsum > 0.0), "no feature in the fit")

    # ---- identifiability at the identity
    zero = np.zeros((3, n))
    aug = _augmented(st, None, zero)
    h = _to_params(aug, None, None)
    radius, centre = _scale(st)
    candidates = np.broadcast_to(np.asarray(free, dtype=bool)[:, None], (6, n)).copy()
    if fixed is not None:
        candidates &= fixed.T
    solved = identify(_scaled(h, st, radius), candidates, rank_tol)
    if fixed is not None:
        lost = (candidates & ~solved) | (fixed.T & ~candidates)
        bad = np.flatnonzero(lost.any(axis=0) & constrained & ~degenerate)
        reasons[bad] = [f"{names} not determined by these features" for names in
                        _names(lost[:, bad])]  # fmt: skip
        degenerate[bad] = True
    _flag(
        degenerate,
        reasons,
        np.asarray(~solved.any(axis=0), dtype=bool),
        "the features determine none of the free parameters "
        f"({', '.join(p for p, f in zip(PARAMS, free, strict=True) if f)})",
    )

    # ---- Gauss-Newton on the solved parameters, from the identity (whose normal
    # equations are at hand) or from the point features' lsq6
    held = ~solved | degenerate[None, :]
    angles, t = _start(nom, meas, sig, st.surf.T, used)
    x = np.concatenate([np.where(held[:3], 0.0, angles), np.where(held[3:], 0.0, t)])
    singular = np.zeros(n, dtype=bool)
    low: F64 | None = None
    if not held.any():
        # Every parameter free: the steps solved in the body frame (:func:`_body_step`),
        # the normal matrix turned to the parameters once, at the last iterate.
        # Once the previous step was small (the next one then certifies convergence), the
        # step is solved in the parameters instead: its factor serves the sigmas.
        rot, axes = rot_axes(x[:3])
        aug = _augmented(st, rot, x[3:]) if np.any(x) else aug
        near = False
        for _ in range(iterations):
            if near:
                h = _to_params(aug, rot, axes)
                low, singular = factor(h)
                step = solve_factored(low, _gradient(aug, rot, axes))
            else:
                step, singular, _ = _body_step(aug, rot, axes)
                low = None
            if singular.any():
                step[:, singular] = 0.0
            x = x + step
            if _converged(step, x).all():
                break
            near = bool(_converged(step, x, _NEAR_ATOL).all())
            rot, axes = rot_axes(x[:3])
            aug = _augmented(st, rot, x[3:])
        if low is None:
            h = _to_params(aug, rot, axes)
    else:
        g = _gradient(aug, None, None)
        if np.any(x):
            h, g = _normal_equations(st, x[:3], x[3:])
        for _ in range(iterations):
            low, singular = cholesky_planes(_hold(h, held))
            step = np.where(held | singular[None, :], 0.0, cholesky_solve(low, g))
            x = x + step
            # Converged: the next step is of the order of this one squared (or, with
            # residuals, this one times their tiny curvature) — below the rounding floor.
            if _converged(step, x).all():
                break  # the last iterate's normal matrix (and its factor) serve the sigmas
            h, g = _normal_equations(st, x[:3], x[3:])
            low = None
    angles, t = x[:3], x[3:]
    _flag(
        degenerate,
        reasons,
        singular,
        "pose not determined by the features: the normal matrix is singular",
    )
    # A part still moving after the last iteration has no solution to report: its last
    # iterate can be anywhere (an exactly determined, ill-conditioned fit can wander).
    if iterations > 0:
        moving = ~_converged(step, x)
        _flag(
            degenerate,
            reasons,
            moving & ~singular,
            f"no convergence: Gauss-Newton still moving after {iterations} iterations",
        )

    # ---- uncertainty and conditioning of the solved block
    sing_final = singular
    if low is None:
        low, sing_final = factor(_hold(h, held))
    return _finish(st, used, sig, h, low, sing_final, held, solved, free, angles, t,
                   radius, centre, degenerate, reasons, max_condition)  # fmt: skip


def _finish(
    st: _Stats,
    used: Bool,
    sig: F64,
    h: F64,
    low: F64,
    sing_final: Bool,
    held: Bool,
    solved: Bool,
    free: tuple[bool, ...],
    angles: F64,
    t: F64,
    radius: F64,
    centre: F64,
    degenerate: Bool,
    reasons: Obj,
    max_condition: float | None,
    at: tuple[F64, F64, F64 | None] | None = None,
) -> PoseFit:
    """Sigmas (``low``: the factor of ``h`` with the held parameters' rows and columns
    the identity's), the condition number of the solved block and the fit's
    :class:`PoseFit`; ``at`` the rotation, body axes and quaternion at ``angles`` if at
    hand."""
    cov = inverse(low)
    var = np.einsum("iin->in", cov)
    sigma = np.sqrt(np.maximum(var, 0.0))
    sigma[held | sing_final[None, :]] = np.nan
    sigma[:, ~st.known] = np.nan
    rot, axes, quat = (*rot_axes(np.nan_to_num(angles)), None) if at is None else at
    tmat = centring(rot, axes, centre, solved)
    s_rot, s_t = _scales(st, radius)
    hs = congruent_fast(h, tmat, s_rot, s_t)  # Tᵀ H T, scaled
    # (Tᵀ H T)⁻¹ = T⁻¹ H⁻¹ T⁻ᵀ, T⁻¹ = T with the shift's sign flipped.
    inv_s = congruent_inverse_fast(cov, tmat, 1.0 / s_rot, 1.0 / s_t)
    hs_held = hs
    if held.any():
        keep = ~held[:, None, :] & ~held[None, :, :]
        hs_held = np.where(keep, hs, 0.0)
        inv_s = np.where(keep, inv_s, 0.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        condition = np.maximum(
            largest_eigenvalue(hs_held, ~held) * largest_eigenvalue(inv_s, ~held), 1.0
        )
    condition = np.where(sing_final, np.inf, condition)
    condition = np.where(degenerate, np.nan, condition)
    _gate_condition(degenerate, reasons, condition, max_condition)
    return _assemble(st, used, sig, rot, angles, t, solved, free, degenerate, reasons,
                     sigma, condition, quat)  # fmt: skip


def _assemble(
    st: _Stats,
    used: Bool,
    sig: F64,
    rot: F64,
    angles: F64,
    t: F64,
    solved: Bool,
    free: tuple[bool, ...],
    degenerate: Bool,
    reasons: Obj,
    sigma: F64,
    condition: F64,
    quat: F64 | None = None,
) -> PoseFit:
    bad = degenerate
    any_bad = bool(bad.any())
    if not solved.all():
        angles = np.where(solved[:3], angles, 0.0)
        t = np.where(solved[3:], t, 0.0)
    if any_bad:
        angles = np.where(bad, np.nan, angles)
        t = np.where(bad, np.nan, t)
        # ``rot`` is at the iterate, whose held angles are 0: the rotation of ``angles``.
        rot = np.where(bad, np.nan, rot)
        if quat is not None:
            quat = np.where(bad, np.nan, quat)
    fitted = np.einsum("ijn,jkn->ikn", rot, st.nt)
    fitted += t[:, None]
    residual = np.subtract(st.mt, fitted, out=fitted)
    # A surface point: the signed distance along the fitted normal R n, and the foot of
    # the measured point on the fitted face.
    rn = np.einsum("ijn,jkn->ikn", rot, st.nn)
    dist = np.einsum("ikn,ikn->kn", residual, rn)
    if st.all_surface:
        residual = np.multiply(rn, dist[None], out=rn)
    else:
        residual = np.where(st.surf[None], dist[None] * rn, residual)
    fitted = st.mt - residual
    if st.all_surface:  # |R n| = 1
        size = np.abs(dist)
        residual_mm = dist
    else:
        size = np.sqrt(np.einsum("ikn,ikn->kn", residual, residual))
        residual_mm = np.where(st.surf, dist, size)
    used_t = used.T
    every = bool(used_t.all())
    count = used_t.sum(axis=0)
    n_solved = solved.sum(axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        r2 = size * size
        chi_terms = r2 / np.maximum(sig.T, _SIGMA_FLOOR_MM) ** 2
        if every:
            fit_rms = np.sqrt(np.sum(r2, axis=0) / count)
            chi = np.sum(chi_terms, 0)
            fit_max = np.max(size, axis=0)
        else:
            fit_rms = np.sqrt(np.sum(np.where(used_t, r2, 0.0), axis=0) / count)
            chi = np.sum(np.where(used_t, chi_terms, 0.0), 0)
            fit_max = np.max(np.where(used_t, size, -np.inf), axis=0, initial=-np.inf)
        dof = st.n_eq - n_solved
        chi2 = np.where(st.known & (dof > 0), chi / np.maximum(dof, 1), np.nan)
    none = bad | (count == 0)
    any_none = any_bad or (not every and bool(none.any()))
    if any_none:
        fit_rms = np.where(none, np.nan, fit_rms)
        fit_max = np.where(none, np.nan, fit_max)
        chi2 = np.where(none, np.nan, chi2)
    return PoseFit(
        method=Method.SURFACE,
        rotation=rot.transpose(2, 0, 1),
        translation=t.T,
        angles=angles.T,
        quat_wxyz=(_quat_planes(angles) if quat is None else quat).T,
        sigma=np.where(bad[:, None], np.nan, sigma.T) if any_bad else sigma.T,
        degenerate=bad.copy(),
        reason=tuple(np.where(bad, reasons, "").tolist()) if any_bad else ("",) * bad.size,
        fitted=fitted.transpose(2, 1, 0),
        residual=residual.transpose(2, 1, 0),
        residual_mm=residual_mm.T,
        fit_rms_mm=fit_rms,
        fit_max_mm=fit_max,
        outlier=~used,
        condition=condition,
        chi2_reduced=chi2,
        locked=_locked(free),
        solved=np.ascontiguousarray((solved & ~bad[None, :]).T),
        notes=("",) * bad.size,
    )


def robust_surface(
    nominal: npt.ArrayLike,
    measured: npt.ArrayLike,
    sigma_mm: npt.ArrayLike | None = None,
    normal: npt.ArrayLike | None = None,
    *,
    lock: Iterable[str] = (),
    k_sigma: float = 5.0,
    floor_mm: float = 0.01,
    rank_tol: float = DEFAULT_RANK_TOL,
    max_condition: float | None = DEFAULT_MAX_CONDITION,
) -> PoseFit:
    """:func:`lsq_surface` with leave-one-out outlier rejection, where there is redundancy.

    As :func:`~correct.solvers.robust` (the candidate is the feature whose removal leaves
    the smallest ``Σ (r_i / thr_i)²`` over the others, rejected when its own left-out
    residual exceeds ``thr = k_sigma · max(σ, floor_mm)``; one per pass), with two
    conditions a point cloud always meets: the fit without the feature must determine
    the same parameters as the full fit, and keep at least one redundant equation —
    otherwise the left-out residual is no prediction (a feature that alone measures a
    direction, or one of ``n`` equations for ``n`` parameters, can neither be tested nor
    blamed). A part none of whose features can be tested gets a note saying so instead
    of a verdict.
    """
    nom, meas, sig = _check_points(nominal, measured, sigma_mm)
    n, k, _ = nom.shape
    nn, surf = surface_mask(normal, (n, k))
    lock = tuple(lock)

    def fit(nom_: F64, meas_: F64, sig_: F64, normal_: F64, mask_: Bool | None,
            dofs_: Bool | None) -> PoseFit:  # fmt: skip
        return lsq_surface(nom_, meas_, sig_, normal_, mask=mask_, lock=lock, dofs=dofs_,
                           rank_tol=rank_tol, max_condition=max_condition)  # fmt: skip

    normals = nn_or_nan(nn, surf)
    full = fit(nom, meas, sig, normals, None, None)
    dofs = full.solved
    n_dof = dofs.sum(axis=1)
    n_eq = np.where(surf, 1, 3)
    threshold = k_sigma * np.maximum(sig, floor_mm)
    used = np.ones((n, k), dtype=bool)
    active = ~full.degenerate
    untestable = np.zeros(n, dtype=bool)
    leave_out = ~np.eye(k, dtype=bool)
    # A part none of whose features leaves a redundant equation when left out needs no
    # leave-one-out fits to know it cannot be tested (3-2-1, 1-D, ...).
    possible = np.any(n_eq.sum(axis=1)[:, None] - n_eq - n_dof[:, None] >= 1, axis=1)
    untestable |= active & ~possible
    active &= possible
    for first in [True] + [False] * (k - 1):
        idx = np.flatnonzero(active)
        if idx.size == 0:
            break
        na = idx.size
        masks = (used[idx][:, None, :] & leave_out[None, :, :]).reshape(na * k, k)
        loo = fit(
            np.repeat(nom[idx], k, axis=0),
            np.repeat(meas[idx], k, axis=0),
            np.repeat(sig[idx], k, axis=0),
            np.repeat(normals[idx], k, axis=0),
            masks,
            np.repeat(dofs[idx], k, axis=0),
        )
        m3 = masks.reshape(na, k, k)
        ratio = np.abs(loo.residual_mm.reshape(na, k, k)) / threshold[idx][:, None, :]
        cost = np.sum(np.where(m3, ratio**2, 0.0), axis=2)
        spare = np.sum(np.where(m3, n_eq[idx][:, None, :], 0), axis=2) - n_dof[idx][:, None]
        testable = used[idx] & ~loo.degenerate.reshape(na, k) & (spare >= 1)
        cost = np.where(testable & np.isfinite(cost), cost, np.inf)
        if first:
            untestable[idx] |= ~np.isfinite(cost).any(axis=1)
        worst = np.argmin(cost, axis=1)
        rows = np.arange(na)
        reject = np.isfinite(cost[rows, worst]) & (ratio[rows, worst, worst] > 1.0)
        used[idx[reject], worst[reject]] = False
        active[idx[~reject]] = False
    final = fit(nom, meas, sig, normals, used, dofs)
    eq_used = np.sum(np.where(used, n_eq, 0), axis=1)
    notes = [
        f"no outlier test: {e} equation(s) for {d} solved parameter(s), no feature can be "
        "left out and predicted by the others"
        if u and not final.degenerate[i]
        else ""
        for i, (u, e, d) in enumerate(zip(untestable, eq_used, n_dof, strict=True))
    ]
    return dataclasses.replace(final, notes=tuple(notes))


def nn_or_nan(nn: F64, surf: Bool) -> F64:
    """Normals with NaN rows for the point features (the form :func:`lsq_surface` takes)."""
    out: F64 = np.where(surf[..., None], nn, np.nan)
    return out
