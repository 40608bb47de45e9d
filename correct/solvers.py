"""Pose-offset solvers: pure functions over batched point sets.

Every solver takes ``nominal`` (feature points in workpiece coordinates, ``p_M``) and
``measured`` (the same points measured in the ideal frame ``{O}``, ``p_O``), both of
shape ``(n_parts, k, 3)`` in mm, and returns a frozen :class:`PoseFit` describing
``p_O = R · p_M + t`` for each part (shared/CONTRACT.md).

The family, as a metrology best fit offers it:

- :func:`two_point` — the paper's closed form (Zhao & Xiao 2015), the reference.
- :func:`lsq5` — the paper's model ``Rz(C) · Rx(A)`` by least squares over every
  equation (3) of two or more points (Gauss-Newton from the closed form).
- :func:`lsq6` — weighted 6-DOF least squares (Horn's quaternion, closed form).
- :func:`lsq_constrained` — any parameters of ``(A, C, B, px, py, pz)`` locked at 0:
  rotation about z only (``lock=("A", "B")``), translation only
  (``lock=("A", "C", "B")``), per-axis locks.
- :func:`robust` / :func:`lsq6_robust` — leave-one-out outlier rejection around any
  of them.

A part whose geometry does not determine the pose is *degenerate*: its numbers are NaN
and ``reason`` says why. A NaN offset is never presented as a result. Besides the
specific geometric tests (coincident or collinear points, a pair along x), every fit
reports the condition number of its normal matrix in scaled parameters (rotations
times the cloud's RMS radius, translation at the weighted centroid, per unit weight:
1 for a well spread cloud) and is degenerate when it exceeds ``max_condition``.

Uncertainty is first-order: with residuals ``r_i = R(θ) p_M,i + t - p_O,i``, Jacobian
``J = ∂r/∂θ`` at the solution and ``W = diag(1/σ_i²)``, ``cov(θ) = (Jᵀ W J)⁻¹``. The
closed-form :func:`two_point` instead propagates the points' sigmas through its own
formulas (eqs. 7–9 differentiated), since it does not minimise ``Σ w r²``. A parameter
that is locked (or not in the model, like ``B`` of the paper's) has a NaN sigma; a
point with ``sigma_mm = 0`` has an unknown uncertainty, and a part with any such point
in its fit reports NaN sigmas (null in Arrow).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Iterable
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from correct.errors import InputShapeError
from correct.geometry import (
    apply,
    d_matrix_from_angles,
    matrix_from_angles,
)
from correct.linalg import (
    horn_quaternion,
    inverse_small_spd,
    largest_eigenvalue_sym3,
    sym2_eigenvalues,
)
from correct.schema import Method

__all__ = [
    "DEFAULT_MAX_CONDITION",
    "PARAMS",
    "PoseFit",
    "free_params",
    "lsq5",
    "lsq6",
    "lsq6_robust",
    "lsq_constrained",
    "robust",
    "two_point",
]

F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]
Bool = npt.NDArray[np.bool_]
Obj = npt.NDArray[np.object_]
Solver = Callable[[F64, F64, F64, Bool], "PoseFit"]

# Parameter order of PoseFit.sigma and of locks.
PARAMS: tuple[str, ...] = ("A", "C", "B", "px", "py", "pz")
SIGMA_ORDER = PARAMS
# Known sigmas below this are raised to it when weighting, so 1/σ² stays finite.
_SIGMA_FLOOR_MM = 1e-9
# A normal matrix whose scaled condition number exceeds this is ill-conditioned: the
# worst-determined parameter combination is then known ~1000× worse (sqrt) than a well
# spread cloud of the same size would give.
DEFAULT_MAX_CONDITION = 1e6
# Beyond this the normal matrix is singular to working precision.
_SINGULAR_CONDITION = 1e13
# The second principal spread of a point cloud is resolvable from its scatter matrix
# only down to ~sqrt(eps) of the first one; below this fraction it counts as a line.
_COLLINEAR_RTOL = 1e-7
_GN_ATOL_RAD = 1e-15

_ALL_FREE = (True,) * 6


def free_params(lock: Iterable[str]) -> tuple[bool, ...]:
    """Six flags, in :data:`PARAMS` order, of the parameters not in ``lock``."""
    names = tuple(lock)
    bad = [name for name in names if name not in PARAMS]
    if bad:
        raise InputShapeError("lock", f"names among {', '.join(PARAMS)}", repr(bad))
    return tuple(p not in names for p in PARAMS)


def _locked(free: tuple[bool, ...]) -> tuple[str, ...]:
    return tuple(p for p, f in zip(PARAMS, free, strict=True) if not f)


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
        condition: ``(n,)`` condition number of the scaled normal matrix (module
            docstring); ``inf`` when singular, NaN when not computable.
        chi2_reduced: ``(n,)`` ``Σ (r_i/σ_i)² / (3 k_used - n_free)`` over the points
            used; about 1 when the sigmas are realistic. NaN with unknown sigmas or no
            redundancy.
        locked: the parameters held at 0 (``"B"`` for the paper's model).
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
    condition: F64
    chi2_reduced: F64
    locked: tuple[str, ...]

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


def _weights(sig: F64, used: Bool) -> F64:
    """``1/σ²`` when every used point of the part has a known σ, else equal weights."""
    known = _sigma_known(sig, used)
    inv_var = 1.0 / np.where(sig > 0.0, np.maximum(sig, _SIGMA_FLOOR_MM), 1.0) ** 2
    return np.where(used, np.where(known[:, None], inv_var, 1.0), 0.0)


@dataclass(frozen=True)
class _Stats:
    """Weighted sufficient statistics of a rigid fit, as planes (batch axis last)."""

    w: F64  # (n, k) fit weights, 0 for unused points
    wsum: F64  # (n,)
    n_used: I64  # (n,)
    known: Bool  # (n,) every used point has a known sigma: w = 1/σ²
    nt: F64  # (3, k, n) nominal points
    mt: F64  # (3, k, n) measured points
    c_nom: F64  # (3, n) weighted centroids
    c_meas: F64
    q_nom: F64  # (3, 3, n) Σ w a aᵀ, a = p_M - c_M
    q_meas: F64  # (3, 3, n) Σ w b bᵀ, b = p_O - c_O
    h: F64  # (3, 3, n) Σ w a bᵀ


def _stats(nom: F64, meas: F64, sig: F64, used: Bool, *, moments: bool = True) -> _Stats:
    """Statistics of the used points; without ``moments`` the 3×3 sums are empty."""
    w = _weights(sig, used)
    # Components-first (3, k, n) layout: every sum over points is then a sum of k
    # contiguous vectors, several times faster than reducing a short inner axis.
    wt = np.ascontiguousarray(w.T)
    nt = np.ascontiguousarray(nom.transpose(2, 1, 0))
    mt = np.ascontiguousarray(meas.transpose(2, 1, 0))
    wsum = wt.sum(axis=0)
    safe = np.where(wsum > 0.0, wsum, 1.0)
    c_nom = np.einsum("kn,ikn->in", wt, nt) / safe
    c_meas = np.einsum("kn,ikn->in", wt, mt) / safe
    if moments:
        a = nt - c_nom[:, None, :]
        b = mt - c_meas[:, None, :]
        wa = wt * a
        # Fused multiply-and-sum over the points, one call per matrix.
        q_nom = np.einsum("ikn,jkn->ijn", wa, a)
        q_meas = np.einsum("ikn,jkn->ijn", wt * b, b)
        h = np.einsum("ikn,jkn->ijn", wa, b)
    else:
        q_nom = q_meas = h = np.empty((3, 3, 0))
    return _Stats(
        w=w,
        wsum=wsum,
        n_used=np.asarray(used.sum(axis=1), dtype=np.int64),
        known=_sigma_known(sig, used),
        nt=nt,
        mt=mt,
        c_nom=c_nom,
        c_meas=c_meas,
        q_nom=q_nom,
        q_meas=q_meas,
        h=h,
    )


# Planes helpers: (3, n) vectors, (3, 3, n) matrices.


def _rot_planes(angles: F64) -> F64:
    """``(3, 3, n)`` ``R = Rz(C) · Rx(A) · Ry(B)`` of ``(3, n)`` angles ``(A, C, B)``."""
    ca, sa = np.cos(angles[0]), np.sin(angles[0])
    cc, sc = np.cos(angles[1]), np.sin(angles[1])
    cb, sb = np.cos(angles[2]), np.sin(angles[2])
    ssb, scb = sa * sb, sa * cb
    r = np.empty((3, 3, angles.shape[1]))
    r[0, 0], r[0, 1], r[0, 2] = cc * cb - sc * ssb, -sc * ca, cc * sb + sc * scb
    r[1, 0], r[1, 1], r[1, 2] = sc * cb + cc * ssb, cc * ca, sc * sb - cc * scb
    r[2, 0], r[2, 1], r[2, 2] = -ca * sb, sa, ca * cb
    return r


def _quat_planes(angles: F64) -> F64:
    """``(4, n)`` ``wxyz`` of ``qz(C) ⊗ qx(A) ⊗ qy(B)``, ``w >= 0``."""
    ca, sa = np.cos(0.5 * angles[0]), np.sin(0.5 * angles[0])
    cc, sc = np.cos(0.5 * angles[1]), np.sin(0.5 * angles[1])
    cb, sb = np.cos(0.5 * angles[2]), np.sin(0.5 * angles[2])
    w1, x1, y1, z1 = cc * ca, cc * sa, sc * sa, sc * ca
    q = np.stack([w1 * cb - y1 * sb, x1 * cb - z1 * sb, w1 * sb + y1 * cb, x1 * sb + z1 * cb])
    out: F64 = np.where(q[0] < 0.0, -q, q)
    return out


def _rot_from_quat(q: F64) -> F64:
    w, x, y, z = q
    r = np.empty((3, 3, q.shape[1]))
    r[0, 0], r[0, 1], r[0, 2] = 1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)
    r[1, 0], r[1, 1], r[1, 2] = 2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)
    r[2, 0], r[2, 1], r[2, 2] = 2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)
    return r


def _angles_from_planes(r: F64) -> F64:
    """``(3, n)`` ``(A, C, B)`` of ``(3, 3, n)`` (as :func:`angles_from_matrix`)."""
    return np.stack(
        [
            np.arcsin(np.clip(r[2, 1], -1.0, 1.0)),
            np.arctan2(-r[0, 1], r[1, 1]),
            np.arctan2(-r[2, 0], r[2, 2]),
        ]
    )


def _matvec(r: F64, v: F64) -> F64:
    return np.stack([r[i, 0] * v[0] + r[i, 1] * v[1] + r[i, 2] * v[2] for i in range(3)])


def _matmul(a: F64, b: F64) -> F64:
    out = np.empty_like(a)
    for i in range(3):
        for j in range(3):
            out[i, j] = a[i, 0] * b[0, j] + a[i, 1] * b[1, j] + a[i, 2] * b[2, j]
    return out


def _cross(u: F64, v: F64) -> F64:
    return np.stack(
        [u[1] * v[2] - u[2] * v[1], u[2] * v[0] - u[0] * v[2], u[0] * v[1] - u[1] * v[0]]
    )


def _body_axes(angles: F64, rot_free: tuple[bool, ...]) -> list[F64]:
    """Axes ``f_a`` with ``∂R/∂θ_a = R [f_a]×``, for the free angles (in ``{M}``).

    For ``R = Rz(C) Rx(A) Ry(B)``: ``f_A = Ry(-B) x̂``, ``f_C = Rᵀ ẑ``, ``f_B = ŷ``.
    """
    ca, sa = np.cos(angles[0]), np.sin(angles[0])
    cb, sb = np.cos(angles[2]), np.sin(angles[2])
    zero, one = np.zeros_like(ca), np.ones_like(ca)
    axes = [
        np.stack([cb, zero, sb]),
        np.stack([-ca * sb, sa, ca * cb]),
        np.stack([zero, one, zero]),
    ]
    return [f for f, free in zip(axes, rot_free, strict=True) if free]


def _gram(axes: list[F64], q: F64) -> F64:
    """``(s, s, n)`` Gauss-Newton matrix of the free angles, translation eliminated.

    ``G_ab = Σ w (∂R/∂θ_a a_i)·(∂R/∂θ_b a_i) = f_aᵀ (tr Q · I - Q) f_b``.
    """
    s, n = len(axes), q.shape[2]
    trq = q[0, 0] + q[1, 1] + q[2, 2]
    p = -q.copy()
    for i in range(3):
        p[i, i] += trq
    g = np.empty((s, s, n))
    for j in range(s):
        pf = _matvec(p, axes[j])
        for i in range(j + 1):
            g[i, j] = g[j, i] = np.sum(axes[i] * pf, axis=0)
    return g


def _sigma_free_translation(
    angles: F64, rotation: F64, st: _Stats, rot_free: tuple[bool, ...], valid: Bool
) -> F64:
    """``(n, 6)`` first-order 1-σ with the translation free, from the statistics.

    With the translation taken at the weighted centroid, ``t' = R c_M + t``, the
    normal matrix is block diagonal: ``W·I`` for ``t'`` and ``G`` (:func:`_gram`) for
    the free angles. Hence ``cov(angles) = G⁻¹`` and, as ``t = t' - R c_M``,
    ``cov(t) = I/W + K G⁻¹ Kᵀ`` with ``K_a = (∂R/∂θ_a) c_M = R (f_a × c_M)``.
    """
    n = angles.shape[1]
    out = np.full((6, n), np.nan)
    with np.errstate(divide="ignore", invalid="ignore"):
        var_t = np.broadcast_to(1.0 / st.wsum, (3, n)).copy()
        rot_idx = [i for i, f in enumerate(rot_free) if f]
        singular = np.zeros(n, dtype=bool)
        if rot_idx:
            axes = _body_axes(angles, rot_free)
            inv, singular = inverse_small_spd(_gram(axes, st.q_nom))
            k = [_matvec(rotation, _cross(f, st.c_nom)) for f in axes]
            for a in range(len(axes)):
                out[rot_idx[a]] = np.sqrt(np.maximum(inv[a, a], 0.0))
                for b in range(len(axes)):
                    var_t += k[a] * inv[a, b] * k[b]
        out[3:] = np.sqrt(np.maximum(var_t, 0.0))
    out[:, singular] = np.inf
    out[:, ~(valid & st.known & (st.wsum > 0.0))] = np.nan
    result: F64 = out.T
    return result


def _condition_free_translation(angles: F64, st: _Stats, rot_free: tuple[bool, ...]) -> F64:
    """Condition number of the scaled normal matrix with the translation free.

    Per unit weight and with the angles scaled by the RMS radius ``L`` (``L² =
    tr Q / W``) the translation block is ``I`` and the rotation block ``G / tr Q``. With
    all three rotations free this is the rotation-vector form ``I - Q/tr Q``, whose
    smallest eigenvalue is ``1 - λ_max(Q)/tr Q`` (independent of Euler angles, so no
    false alarm at gimbal lock).
    """
    n = angles.shape[1]
    s = sum(rot_free)
    if s == 0:
        return np.ones(n)
    q = st.q_nom
    trq = q[0, 0] + q[1, 1] + q[2, 2]
    safe = np.where(trq > 0.0, trq, 1.0)
    if s == 3:
        lo = (trq - largest_eigenvalue_sym3(q)) / safe
        hi = np.ones(n)
    else:
        g = _gram(_body_axes(angles, rot_free), q) / safe
        if s == 1:
            lo = hi = g[0, 0]
        else:
            lo, hi = sym2_eigenvalues(g[0, 0], g[0, 1], g[1, 1])
    with np.errstate(divide="ignore", invalid="ignore"):
        cond = np.maximum(hi, 1.0) / lo
    cond = np.where((lo > 0.0) & (trq > 0.0), cond, np.inf)
    return np.where(np.isfinite(angles).all(axis=0), cond, np.nan)


def _jacobian(angles: F64, nominal: F64, free: tuple[bool, ...]) -> F64:
    """``(n, k, 3, p)`` Jacobian of ``R(A, C, B) p_M + t`` w.r.t. the free parameters.

    ``angles`` is ``(n, 3)`` here: the general (any locks) path works per part.
    """
    n, k, _ = nominal.shape
    derivs = d_matrix_from_angles(angles[:, 0], angles[:, 1], angles[:, 2])
    cols = [
        np.einsum("nij,nkj->nki", d, nominal) for d, f in zip(derivs, free[:3], strict=True) if f
    ]
    cols += [np.broadcast_to(np.eye(3)[j], (n, k, 3)) for j in range(3) if free[3 + j]]
    return np.stack(cols, axis=-1)


def _inverse_spd(normal: F64) -> tuple[F64, Bool]:
    """Inverse of symmetric positive semi-definite ``(n, p, p)``; flags singular ones."""
    evals, evecs = np.linalg.eigh(normal)
    singular = evals[:, 0] <= 1e-12 * np.maximum(evals[:, -1], np.finfo(float).tiny)
    safe = np.where(singular[:, None], 1.0, evals)
    inv = np.einsum("npi,ni,nqi->npq", evecs, 1.0 / safe, evecs)
    return inv, singular


def _param_sigma(
    angles: F64, nominal: F64, sig: F64, used: Bool, valid: Bool, free: tuple[bool, ...]
) -> F64:
    """First-order 1-σ of ``(A, C, B, px, py, pz)``: sqrt(diag((Jᵀ W J)⁻¹)), any locks."""
    n = angles.shape[0]
    out = np.full((n, 6), np.nan)
    rows = valid & _sigma_known(sig, used)
    if not np.any(rows):
        return out
    jac = _jacobian(angles[rows], nominal[rows], free)
    w = np.where(used[rows], 1.0 / np.maximum(sig[rows], _SIGMA_FLOOR_MM) ** 2, 0.0)
    normal = np.einsum("nkip,nk,nkiq->npq", jac, w, jac)
    finite = np.all(np.isfinite(normal), axis=(1, 2))
    normal[~finite] = np.eye(normal.shape[1])
    cov, singular = _inverse_spd(normal)
    singular |= ~finite
    diag = np.sqrt(np.maximum(np.einsum("npp->np", cov), 0.0))
    diag[singular] = np.inf  # a parameter the points do not observe
    block = np.full((diag.shape[0], 6), np.nan)
    block[:, [i for i, f in enumerate(free) if f]] = diag
    out[rows] = block
    return out


def _condition_general(angles: F64, nominal: F64, w: F64, free: tuple[bool, ...]) -> F64:
    """Scaled condition number for any locks (translation at the origin of ``{M}``)."""
    n = angles.shape[0]
    out = np.full(n, np.nan)
    rows = np.isfinite(angles).all(axis=1) & (w.sum(axis=1) > 0.0)
    if not np.any(rows):
        return out
    nom, wr = nominal[rows], w[rows]
    wsum = wr.sum(axis=1)
    centre = np.sum(wr[:, :, None] * nom, axis=1) / wsum[:, None]
    radius = np.sqrt(np.sum(wr * np.sum((nom - centre[:, None]) ** 2, axis=2), axis=1) / wsum)
    jac = _jacobian(angles[rows], nom, free)
    n_rot = sum(free[:3])
    scale = np.ones((radius.size, jac.shape[-1]))
    scale[:, :n_rot] = 1.0 / np.where(radius > 0.0, radius, 1.0)[:, None]
    jac = jac * scale[:, None, None, :]
    normal = np.einsum("nkip,nk,nkiq->npq", jac, wr, jac) / wsum[:, None, None]
    evals = np.linalg.eigvalsh(normal)
    with np.errstate(divide="ignore", invalid="ignore"):
        cond = evals[:, -1] / evals[:, 0]
    out[rows] = np.where(evals[:, 0] > 0.0, cond, np.inf)
    return out


def _finish(
    method: Method,
    st: _Stats,
    sig: F64,
    used: Bool,
    rotation: F64,
    translation: F64,
    angles: F64,
    degenerate: Bool,
    reasons: Obj,
    free: tuple[bool, ...],
    sigma: F64,
    condition: F64,
    max_condition: float | None,
    quat: F64 | None = None,
) -> PoseFit:
    """Assemble a :class:`PoseFit` from planes: ``rotation`` ``(3, 3, n)``,
    ``translation`` and ``angles`` ``(3, n)``, ``quat`` ``(4, n)`` (default from the
    angles)."""
    singular = ~degenerate & ~(condition < _SINGULAR_CONDITION) & ~np.isnan(condition)
    _flag(
        degenerate,
        reasons,
        singular,
        "pose not determined by the points: the normal matrix is singular",
    )
    if max_condition is not None:
        ill = np.flatnonzero(~degenerate & (condition > max_condition))
        reasons[ill] = [
            f"ill-conditioned: condition number {c:.3g} of the normal matrix > {max_condition:g}"
            for c in condition[ill]
        ]
        degenerate[ill] = True
    bad = degenerate
    rotation = np.where(bad, np.nan, rotation)
    translation = np.where(bad, np.nan, translation)
    angles = np.where(bad, np.nan, angles)
    for i in range(3):
        if not free[i]:
            angles[i] = np.where(bad, np.nan, 0.0)
    quat = _quat_planes(angles) if quat is None else np.where(bad, np.nan, quat)
    fitted = np.empty_like(st.nt)
    for i in range(3):
        fitted[i] = (
            rotation[i, 0][None] * st.nt[0]
            + rotation[i, 1][None] * st.nt[1]
            + rotation[i, 2][None] * st.nt[2]
            + translation[i][None]
        )
    residual = st.mt - fitted
    r2 = residual[0] * residual[0] + residual[1] * residual[1] + residual[2] * residual[2]
    residual_mm = np.sqrt(r2)  # (k, n)
    used_t = used.T
    n_used = st.n_used
    none = bad | (n_used == 0)
    with np.errstate(invalid="ignore", divide="ignore"):
        fit_rms = np.sqrt(np.sum(np.where(used_t, r2, 0.0), axis=0) / n_used)
        chi2 = np.sum(np.where(used_t, r2 / np.maximum(sig.T, _SIGMA_FLOOR_MM) ** 2, 0.0), axis=0)
        dof = 3 * n_used - sum(free)
        chi2 = np.where(st.known & (dof > 0), chi2 / np.maximum(dof, 1), np.nan)
    fit_max = np.max(np.where(used_t, residual_mm, -np.inf), axis=0, initial=-np.inf)
    return PoseFit(
        method=method,
        # Views of the planes, not copies: the public (n, ...) layout at no cost.
        rotation=rotation.transpose(2, 0, 1),
        translation=translation.T,
        angles=angles.T,
        quat_wxyz=quat.T,
        sigma=np.where(bad[:, None], np.nan, sigma),
        degenerate=bad.copy(),
        reason=tuple(np.where(bad, reasons, "").tolist()),
        fitted=fitted.transpose(2, 1, 0),
        residual=residual.transpose(2, 1, 0),
        residual_mm=residual_mm.T,
        fit_rms_mm=np.where(none, np.nan, fit_rms),
        fit_max_mm=np.where(none, np.nan, fit_max),
        outlier=~used,
        condition=condition,
        chi2_reduced=np.where(none, np.nan, chi2),
        locked=_locked(free),
    )


def _no_reasons(n: int) -> Obj:
    return np.full(n, "", dtype=object)


def _flag(degenerate: Bool, reasons: Obj, where: Bool, reason: str) -> None:
    """Mark parts degenerate with ``reason`` unless they already have one (in place)."""
    reasons[where & ~degenerate] = reason
    degenerate |= where


# Parts per internal batch: the working set of a batch (a few MB) then stays in the
# CPU cache across the few hundred vector operations of a solve, which measured
# 1.5-1.9x faster than one pass over 100k parts.
_CHUNK = 8192


def _in_chunks(n: int, solve: Callable[[slice], PoseFit]) -> PoseFit:
    """``solve`` over consecutive slices of at most :data:`_CHUNK` parts, joined.

    Each chunk's arrays are copied into the full-size result while they are still in
    the cache (a join at the end would read every chunk back from memory).
    """
    if n <= _CHUNK:
        return solve(slice(None))
    joined: dict[str, object] = {}
    planes: dict[str, npt.NDArray[np.generic]] = {}
    reasons: list[str] = []
    for lo in range(0, n, _CHUNK):
        fit = solve(slice(lo, lo + _CHUNK))
        hi = lo + fit.n_parts
        for f in dataclasses.fields(PoseFit):
            value = getattr(fit, f.name)
            if f.name == "reason":
                reasons.extend(value)
            elif not isinstance(value, np.ndarray):
                joined.setdefault(f.name, value)
            elif f.name in planes or (
                f.name not in joined and value.ndim > 1 and value.T.flags.c_contiguous
            ):
                # Views of planes (as the first chunk has them): fill contiguous planes,
                # view them at the end.
                if f.name not in planes:
                    planes[f.name] = np.empty((*value.T.shape[:-1], n), dtype=value.dtype)
                planes[f.name][..., lo:hi] = value.T
            else:
                if f.name not in joined:
                    joined[f.name] = np.empty((n, *value.shape[1:]), dtype=value.dtype)
                out = joined[f.name]
                assert isinstance(out, np.ndarray)
                out[lo:hi] = value
    for name, plane in planes.items():
        joined[name] = plane.T
    joined["reason"] = tuple(reasons)
    return PoseFit(**joined)  # type: ignore[arg-type]


# --------------------------------------------------------------------------- two-point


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
            normal matrix (module docstring); None disables the test.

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


# --------------------------------------------------------------------------- outliers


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
    since ``R`` preserves lengths) and ``Jᵀ W J = G`` of :func:`_gram`. The cost of an
    iteration is independent of the number of points.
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
    idx = [i for i, f in enumerate(free) if f]
    singular = np.zeros(nom.shape[0], dtype=bool)
    for _ in range(iterations):
        rotation = matrix_from_angles(params[:, 0], params[:, 1], params[:, 2])
        resid = apply(rotation, params[:, 3:], nom) - meas
        jac = _jacobian(params[:, :3], nom, free)
        normal = np.einsum("nkip,nk,nkiq->npq", jac, w, jac)
        grad = np.einsum("nkip,nk,nki->np", jac, w, resid)
        inv, singular = _inverse_spd(normal)
        step = -np.einsum("npq,nq->np", inv, grad)
        step[singular | ~active] = 0.0
        params[:, idx] += step
        if np.all(np.abs(step) <= 1e-14 * (1.0 + np.abs(params[:, idx]))):
            break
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
