"""Robust fitting: leave-one-out outlier rejection around any solver."""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from correct.solvers.fit import (
    DEFAULT_MAX_CONDITION,
    F64,
    Bool,
    PoseFit,
    Solver,
    _check_points,
)
from correct.solvers.lsq import lsq6


def robust(
    solve: Solver,
    nominal: npt.ArrayLike,
    measured: npt.ArrayLike,
    sigma_mm: npt.ArrayLike | None = None,
    *,
    k_sigma: float = 5.0,
    floor_mm: float = 0.01,
    min_points: int = 4,
) -> PoseFit:
    """Leave-one-out outlier rejection around any solver ``solve(nom, meas, sig, mask)``.

    While a part has at least ``min_points`` inliers: fit it once without each inlier
    in turn (all left-out fits of all parts in one batched ``solve`` call). The
    candidate is the point whose removal leaves the smallest ``Σ (r_i / thr_i)²`` over
    the other points, with ``thr_i = k_sigma · max(σ_i, floor_mm)``; it is rejected if
    its own left-out residual exceeds its threshold — at most one point per pass — and
    the pass repeats. The final fit uses the remaining points; rejected points have
    ``outlier = True`` and residuals against the final fit.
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
        fit = solve(
            np.repeat(nom[idx], k, axis=0),
            np.repeat(meas[idx], k, axis=0),
            np.repeat(sig[idx], k, axis=0),
            masks,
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
    return solve(nom, meas, sig, used)


def lsq6_robust(
    nominal: npt.ArrayLike,
    measured: npt.ArrayLike,
    sigma_mm: npt.ArrayLike | None = None,
    *,
    k_sigma: float = 5.0,
    floor_mm: float = 0.01,
    min_points: int = 4,
    collinear_tol_mm: float = 1e-6,
    max_condition: float | None = DEFAULT_MAX_CONDITION,
) -> PoseFit:
    """:func:`lsq6` with leave-one-out outlier rejection (:func:`robust`)."""

    def solve(nom: F64, meas: F64, sig: F64, mask: Bool) -> PoseFit:
        return lsq6(
            nom,
            meas,
            sig,
            mask=mask,
            collinear_tol_mm=collinear_tol_mm,
            max_condition=max_condition,
        )

    return robust(
        solve,
        nominal,
        measured,
        sigma_mm,
        k_sigma=k_sigma,
        floor_mm=floor_mm,
        min_points=min_points,
    )
