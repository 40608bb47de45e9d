"""The compiled fast path of :func:`~correct.solvers.surface.lsq_surface`: chunks of
surface points only (3-2-1 and other patterns of six or more surface points a part,
every parameter free) fitted by the per-part kernels of
:mod:`~correct.solvers.surface_jit` (numba, loaded on first use), with the decisions of
:func:`~correct.solvers.surface._free_fit` taken per chunk as it takes them: the same
numbers to rounding, and the same parts left to the general path.
"""

from __future__ import annotations

import functools
from types import ModuleType

import numpy as np

from correct.errors import InputShapeError
from correct.schema import Method
from correct.solvers.fit import (
    _SIGMA_FLOOR_MM,
    F64,
    Bool,
    PoseFit,
    _gate_condition,
    _no_reasons,
)
from correct.solvers.surface_linalg import POWER_STEPS
from correct.solvers.surface_model import (
    _FREE_EVALS,
    _LAST_ATOL,
    _MOVED_TOL,
    _NEAR_ATOL,
    _NORMAL_MIN,
    _STEP_ATOL,
)


def _surfaces_only(nrm: F64, used: Bool) -> bool:
    """Every feature of the chunk is a surface point (finite normal) and every part uses
    six or more: the chunks :func:`_free_fit_compiled` fits."""
    return bool(np.isfinite(nrm).all()) and bool((used.sum(axis=1) >= 6).all())


@functools.cache
def _kernels() -> ModuleType | None:
    """:mod:`~correct.solvers.surface_jit` (compiled on first use, cached on disk), or
    None without numba or a place for its cache (numba refuses a cached kernel then)."""
    try:
        from correct.solvers import surface_jit
    except (ImportError, RuntimeError):  # pragma: no cover - numba is a dependency
        return None
    return surface_jit


def _free_fit_compiled(
    kernels: ModuleType,
    nom: F64,
    meas: F64,
    sig: F64,
    nrm: F64,
    used: Bool,
    rank_tol: float,
    max_condition: float | None,
) -> tuple[PoseFit, Bool]:
    """The fast path of a chunk of surface points only (:func:`_surfaces_only`; its
    start is the identity) by the compiled per-part kernels, part-major: the identity's
    step and identification, Gauss-Newton steps until they are small (the one after a
    step below ``_LAST_ATOL`` in the parameters, its factor kept), then at once the
    chord step, the sigmas and the condition number from the normal matrix of the last
    evaluation (the chord step in the parameters whatever frame that evaluation's step
    was solved in: the same to second order in two steps below ``_MOVED_TOL``), and the
    residuals. The fit and the ``(n,)`` parts it does not vouch for."""
    nom, meas, nrm = (np.ascontiguousarray(a) for a in (nom, meas, nrm))
    n, k, _ = nom.shape
    w, known = _weights(sig, used)
    pk, ep = np.empty((n, k, 7)), np.empty((n, 3, 3))
    wsum, radius, centre, step = np.empty(n), np.empty(n), np.empty((n, 3)), np.empty((n, 6))
    singular, determined = np.empty(n, dtype=bool), np.empty(n, dtype=bool)
    if kernels.start_kernel(nom, meas, nrm, w, rank_tol, _NORMAL_MIN, pk, ep, wsum, radius,
                            centre, step, singular, determined):  # fmt: skip
        raise InputShapeError("normal", "unit vectors (or NaN for a point)", "a zero normal")
    fail = singular | ~determined
    x, x_new, moved = np.zeros((n, 6)), np.empty((n, 6)), np.empty(n)
    near, last = np.empty(n, dtype=bool), np.empty(n, dtype=bool)
    evals = 1
    params = False  # the last step solved in the parameters, its factor kept
    h_params, low_params = np.empty((n, 6, 6)), np.empty((n, 6, 6))
    while True:  # the loop of surface._free_fit
        kernels.advance_kernel(x, step, singular, radius, _NEAR_ATOL, _LAST_ATOL, x_new, moved,
                               near, last)  # fmt: skip
        if evals >= _FREE_EVALS or (
            near.all() and np.count_nonzero(~(moved <= _MOVED_TOL)) <= n // 64
        ):
            break
        params = bool(last.all())
        x, x_new = x_new, x
        kernels.step_kernel(pk, ep, x, params, step, singular, h_params, low_params)
        evals += 1
    x_fin, sigma, condition = np.empty((n, 6)), np.empty((n, 6)), np.empty(n)
    rot, quat, converged = np.empty((n, 3, 3)), np.empty((n, 4)), np.empty(n, dtype=bool)
    kernels.finish_kernel(pk, ep, wsum, radius, centre, x, x_new, params, singular, h_params,
                          low_params, _STEP_ATOL, POWER_STEPS, x_fin, converged, sigma,
                          condition, rot, quat)  # fmt: skip
    fail |= singular | ~converged | ~(moved <= _MOVED_TOL)
    sigma[~known] = np.nan
    bad, reasons = np.zeros(n, dtype=bool), _no_reasons(n)
    _gate_condition(bad, reasons, condition, max_condition)
    any_bad = bool(bad.any())
    if any_bad:  # as surface._assemble has them
        for a in (x_fin, rot, quat, sigma):
            a[bad] = np.nan
    fitted, residual, dist = np.empty((n, k, 3)), np.empty((n, k, 3)), np.empty((n, k))
    fit_rms, fit_max, chi = np.empty(n), np.empty(n), np.empty(n)
    kernels.residual_kernel(nom, meas, nrm, rot, x_fin, np.ascontiguousarray(used),
                            np.ascontiguousarray(sig), _SIGMA_FLOOR_MM, fitted, residual,
                            dist, fit_rms, fit_max, chi)  # fmt: skip
    dof = used.sum(axis=1) - 6.0
    with np.errstate(invalid="ignore", divide="ignore"):
        chi2 = np.where(known & (dof > 0), chi / np.maximum(dof, 1), np.nan)
    if any_bad:
        fit_rms[bad] = fit_max[bad] = chi2[bad] = np.nan
    fit = PoseFit(
        method=Method.SURFACE,
        rotation=rot,
        translation=x_fin[:, 3:],
        angles=x_fin[:, :3],
        quat_wxyz=quat,
        sigma=sigma,
        degenerate=bad,
        reason=tuple(np.where(bad, reasons, "").tolist()) if any_bad else ("",) * n,
        fitted=fitted,
        residual=residual,
        residual_mm=dist,
        fit_rms_mm=fit_rms,
        fit_max_mm=fit_max,
        outlier=~used,
        condition=condition,
        chi2_reduced=chi2,
        locked=(),
        solved=np.repeat(~bad[:, None], 6, axis=1),
        notes=("",) * n,
    )
    return fit, fail


def _weights(sig: F64, used: Bool) -> tuple[F64, Bool]:
    """``(n, k)`` weights of the used features and ``(n,)`` every used sigma known, by
    :func:`~correct.solvers.surface_model._stats`' rule (part-major)."""
    if bool(used.all()) and bool((sig > 0.0).all()):
        return 1.0 / np.maximum(sig, _SIGMA_FLOOR_MM) ** 2, np.ones(sig.shape[0], dtype=bool)
    known = np.asarray(np.all((sig > 0.0) | ~used, axis=1), dtype=bool)
    inv_var = 1.0 / np.where(sig > 0.0, np.maximum(sig, _SIGMA_FLOOR_MM), 1.0) ** 2
    return np.where(used, np.where(known[:, None], inv_var, 1.0), 0.0), known
