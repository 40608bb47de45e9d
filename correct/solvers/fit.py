"""The fit result every solver returns, and what the solvers share to build it.

:class:`PoseFit` (frozen, batched), the checks of the input point sets, the weighted
statistics of a rigid fit laid out as planes (batch axis last), the small 3×3 plane
algebra, the assembly of a fit with its degeneracy gates (:func:`_finish`) and the
chunked batching of large solves.

A part whose geometry does not determine the pose is *degenerate*: its numbers are NaN
and ``reason`` says why. A NaN offset is never presented as a result. Besides the
specific geometric tests (coincident or collinear points, a pair along x), every fit
reports the condition number of its normal matrix in scaled parameters (rotations
times the cloud's RMS radius, translation at the weighted centroid, per unit weight:
1 for a well spread cloud) and is degenerate when it exceeds ``max_condition``.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Iterable
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from correct.errors import InputShapeError
from correct.schema import Method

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
        locked: the parameters held at 0 for every part by the method and its locks
            (``"B"`` for the paper's model).
        solved: ``(n, 6)`` per part, in :data:`PARAMS` order, the parameters the fit
            determined (all False where degenerate). The method's free parameters for
            the point solvers; for :func:`~correct.solvers.surface.lsq_surface` the ones
            the part's features determine.
        notes: ``n`` strings, ``""`` unless the fit has something to say about a part
            that is not a failure (e.g. no redundancy for the outlier test).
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
    solved: Bool
    notes: tuple[str, ...]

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
    return rot_from_trig(*trig(angles))


def trig(angles: F64) -> tuple[F64, F64, F64, F64, F64, F64]:
    """``cos A, sin A, cos C, sin C, cos B, sin B`` of ``(3, n)`` angles ``(A, C, B)``."""
    return (
        np.cos(angles[0]),
        np.sin(angles[0]),
        np.cos(angles[1]),
        np.sin(angles[1]),
        np.cos(angles[2]),
        np.sin(angles[2]),
    )


def rot_from_trig(ca: F64, sa: F64, cc: F64, sc: F64, cb: F64, sb: F64) -> F64:
    """``(3, 3, n)`` ``R = Rz(C) · Rx(A) · Ry(B)`` from the angles' cosines and sines."""
    ssb, scb = sa * sb, sa * cb
    r = np.empty((3, 3, ca.shape[0]))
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


# --------------------------------------------------------------------------- assembly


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
    _gate_condition(degenerate, reasons, condition, max_condition)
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
        solved=np.asarray(free, dtype=bool)[None, :] & ~bad[:, None],
        notes=("",) * bad.size,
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


def _gate_condition(
    degenerate: Bool, reasons: Obj, condition: F64, max_condition: float | None
) -> None:
    """Parts whose condition number is above ``max_condition`` become degenerate, with
    the reason (in place)."""
    if max_condition is None:
        return
    ill = np.flatnonzero(~degenerate & (condition > max_condition))
    reasons[ill] = [
        f"ill-conditioned: condition number {c:.3g} of the normal matrix > {max_condition:g}"
        for c in condition[ill]
    ]
    degenerate[ill] = True


def _in_chunks(n: int, solve: Callable[[slice], PoseFit], size: int = _CHUNK) -> PoseFit:
    """``solve`` over consecutive slices of at most ``size`` parts, joined.

    Each chunk's arrays are copied into the full-size result while they are still in
    the cache (a join at the end would read every chunk back from memory).
    """
    if n <= size:
        return solve(slice(None))
    joined: dict[str, object] = {}
    planes: dict[str, npt.NDArray[np.generic]] = {}
    texts: dict[str, list[str]] = {"reason": [], "notes": []}
    for lo in range(0, n, size):
        fit = solve(slice(lo, lo + size))
        hi = lo + fit.n_parts
        for f in dataclasses.fields(PoseFit):
            value = getattr(fit, f.name)
            if f.name in texts:
                texts[f.name].extend(value)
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
    for name, values in texts.items():
        joined[name] = tuple(values)
    return PoseFit(**joined)  # type: ignore[arg-type]
