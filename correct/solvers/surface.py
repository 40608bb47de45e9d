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

**Identifiability** (:func:`_identify`): the normal matrix at the identity, scaled per
unit weight with the rotations times the RMS radius ``L`` of the contact points (1 on
the diagonal for a well spread cloud), is reduced column by column in the order
*translations first* — at each step the free translation with the largest remaining
Schur complement (pivoting: the axis closest to the measured normals) — *then C, A, B*.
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
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from correct.errors import InputShapeError
from correct.linalg import cholesky_inverse, cholesky_solve
from correct.linalg import cholesky_planes_stacked as cholesky_planes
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
    _cross,
    _flag,
    _in_chunks,
    _locked,
    _no_reasons,
    _quat_planes,
    _sigma_known,
    _weights,
    free_params,
)
from correct.solvers.lsq import lsq6
from correct.solvers.surface_linalg import (
    centring,
    congruent,
    congruent_inverse,
    mm,
    mm_t,
    rot_axes,
)

__all__ = ["DEFAULT_RANK_TOL", "dofs_text", "lsq_surface", "robust_surface", "surface_mask"]

DEFAULT_RANK_TOL = 1e-6
# Rotations in the order they are kept (the contract holds B first, then A, then C).
_KEEP_ROTATIONS = (1, 0, 2)
_ITERATIONS = 30
# A relative step (rad, mm) below which Gauss-Newton stops: the next one, of the order of
# this one squared (or this one times the residuals' tiny curvature), is below 1e-11.
_STEP_ATOL = 1e-6
_POWER_STEPS = 4
_NORMAL_MIN = 1e-9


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


@dataclass(frozen=True)
class _Stats:
    """What the iterations need of one chunk, as planes (batch axis last)."""

    w: F64  # (k, n) weights of the used features
    ws: F64  # (k, n) weights of the used surface points
    nt: F64  # (3, k, n) nominal points
    mt: F64  # (3, k, n) measured points
    nn: F64  # (3, k, n) unit normals, 0 for point features
    surf: Bool  # (k, n)
    any_surface: bool
    any_point: bool
    wsum: F64  # (n,)
    wp: F64  # (n,) Σ w of the point features
    s1: F64  # (3, n) Σ w p over point features
    cp: F64  # (3, 3, n) Σ w (|p|² I - p pᵀ) over point features
    m1: F64  # (3, n) Σ w m over point features
    m2: F64  # (3, 3, n) Σ w p mᵀ over point features
    n2: F64  # (3, 3, n) Σ w n nᵀ over surface points
    known: Bool  # (n,) every used feature has a known sigma
    n_eq: F64  # (n,) equations used: 3 per point, 1 per surface point


def _stats(nom: F64, meas: F64, sig: F64, nn: F64, surf: Bool, used: Bool) -> _Stats:
    w = np.ascontiguousarray(_weights(sig, used).T)
    surf_t = np.ascontiguousarray(surf.T)
    nt = np.ascontiguousarray(nom.transpose(2, 1, 0))
    mt = np.ascontiguousarray(meas.transpose(2, 1, 0))
    nnt = np.ascontiguousarray(nn.transpose(2, 1, 0))
    wpt = np.where(surf_t, 0.0, w)
    ws = np.where(surf_t, w, 0.0)
    n = w.shape[1]
    any_point = bool(np.any(~surf_t & (w > 0.0)))
    s1, m1 = np.zeros((3, n)), np.zeros((3, n))
    s2, m2, n2 = np.zeros((3, 3, n)), np.zeros((3, 3, n)), np.zeros((3, 3, n))
    wsn = ws * nnt
    for i in range(3):
        if any_point:  # else every point sum is 0
            wpn_i = wpt * nt[i]
            s1[i] = wpn_i.sum(axis=0)
            m1[i] = _dot(wpt, mt[i])
        for j in range(3):
            if any_point:
                m2[i, j] = _dot(wpn_i, mt[j])
            if j <= i:
                if any_point:
                    s2[i, j] = s2[j, i] = _dot(wpn_i, nt[j])
                n2[i, j] = n2[j, i] = _dot(wsn[i], nnt[j])
    cp = -s2
    tr = s2[0, 0] + s2[1, 1] + s2[2, 2]
    for i in range(3):
        cp[i, i] += tr
    return _Stats(
        w=w,
        ws=ws,
        nt=nt,
        mt=mt,
        nn=nnt,
        surf=surf_t,
        any_surface=bool(np.any(surf_t & (w > 0.0))),
        any_point=any_point,
        wsum=w.sum(axis=0),
        wp=wpt.sum(axis=0),
        s1=s1,
        cp=cp,
        m1=m1,
        m2=m2,
        n2=n2,
        known=_sigma_known(sig, used),
        n_eq=np.asarray(np.sum(np.where(used, np.where(surf, 1.0, 3.0), 0.0), axis=1)),
    )


def _normal_equations(
    st: _Stats, angles: F64, t: F64, *, identity: bool = False
) -> tuple[F64, F64]:
    """``H = Σ w J Jᵀ`` ``(6, 6, n)`` and ``g = -Σ w J r`` ``(6, n)`` at ``(angles, t)``
    (at the identity, ``angles = t = 0``, when ``identity``); the Gauss-Newton step is
    ``H⁻¹ g``.

    In the body frame first (:func:`_body_blocks`), then to the parameters
    (:func:`_to_params`).
    """
    rot, axes = (None, None) if identity else rot_axes(angles)
    return _to_params(_body_blocks(st, rot, t), rot, axes)


_Blocks = tuple[F64, F64, F64, F64, F64]


def _body_blocks(st: _Stats, rot: F64 | None, t: F64) -> _Blocks:
    """Body-frame blocks ``C = Σ w c cᵀ, D = Σ w c uᵀ, E = Σ w u uᵀ`` ``(3, 3, n)`` and
    gradients ``gc, gu`` ``(3, n)`` at ``(R, t)`` (moment ``c = q × u`` and direction
    ``u`` of every equation, ``u`` fixed in ``{M}``; ``rot`` None: the identity)."""
    n = t.shape[1]
    c_mat = np.zeros((3, 3, n))
    d_mat = np.zeros((3, 3, n))
    e_mat = np.zeros((3, 3, n))
    gc, gu = np.zeros((3, n)), np.zeros((3, n))
    if st.any_point:
        c_mat = st.cp.copy()  # points: Σ w (|p|² I - p pᵀ) (at the nominal: J's lever is p)
        s1 = st.s1  # points: D = [Σ w p]×
        d_mat[0, 1], d_mat[0, 2], d_mat[1, 2] = -s1[2], s1[1], -s1[0]
        d_mat[1, 0], d_mat[2, 0], d_mat[2, 1] = s1[2], -s1[1], s1[0]
        for i in range(3):
            e_mat[i, i] = st.wp
        # Points: gc = Σ w p × q, gu = Σ w (q - p) with q = Rᵀ (m - t).
        if rot is None:
            m2r, rt_t, rt_m1 = st.m2, np.zeros((3, n)), st.m1
        else:
            m2r = mm(st.m2, rot)
            rt_t = rot[0] * t[0] + rot[1] * t[1] + rot[2] * t[2]
            rt_m1 = rot[0] * st.m1[0] + rot[1] * st.m1[1] + rot[2] * st.m1[2]
        gc = np.stack([m2r[1, 2] - m2r[2, 1], m2r[2, 0] - m2r[0, 2], m2r[0, 1] - m2r[1, 0]])
        gc -= _cross(st.s1, rt_t)
        gu = rt_m1 - st.wp * rt_t - st.s1
    if st.any_surface:
        _surface_blocks(st, rot, t, c_mat, d_mat, gc, gu)
        e_mat += st.n2
    return c_mat, d_mat, e_mat, gc, gu


def _to_params(blocks: _Blocks, rot: F64 | None, axes: F64 | None) -> tuple[F64, F64]:
    """The body-frame blocks to the parameters: ``ω = F dθ`` with the body axes ``F``,
    ``dt`` in ``{O}`` (``τ = Rᵀ dt``): ``H_θθ = Fᵀ C F``, ``H_θt = Fᵀ D Rᵀ``,
    ``H_tt = R E Rᵀ``; ``g_θ = Fᵀ gc``, ``g_t = R gu``. Every 3×3 product is one
    stacked plane product (:func:`~correct.solvers.surface_linalg.mm`); at the identity
    ``R = I`` and ``F`` is a permutation, so the products are skipped (the same numbers)."""
    c_mat, d_mat, e_mat, gc, gu = blocks
    n = gc.shape[1]
    h = np.empty((6, 6, n))
    g = np.empty((6, n))
    if rot is None or axes is None:
        perm = _IDENTITY_AXES  # f_A = x, f_C = z, f_B = y
        h_aa = c_mat[perm][:, perm]
        h_at = d_mat[perm]
        h[3:, 3:] = e_mat
        g[:3] = gc[perm]
        g[3:] = gu
    else:
        h_aa = mm(axes, mm_t(c_mat, axes))
        h_at = mm(axes, mm_t(d_mat, rot))
        h[3:, 3:] = mm_t(mm(rot, e_mat), rot)
        g[:3] = axes[:, 0] * gc[0] + axes[:, 1] * gc[1] + axes[:, 2] * gc[2]
        g[3:] = rot[:, 0] * gu[0] + rot[:, 1] * gu[1] + rot[:, 2] * gu[2]
    for a in range(3):
        for b in range(a + 1):
            h[a, b] = h[b, a] = h_aa[a, b]
    h[:3, 3:] = h_at
    h[3:, :3] = h_at.transpose(1, 0, 2)
    return h, g


def _body_step(blocks: _Blocks, rot: F64, axes: F64) -> tuple[F64, Bool]:
    """The Gauss-Newton step in the parameters, solved in the body frame (every parameter
    free): ``[[C, D], [Dᵀ, E]] (ω, τ) = (gc, gu)``, then ``dt = R τ`` and ``dθ`` from
    ``ω = Σ_a dθ_a f_a`` — the parameters' step exactly (``J_θ = J_body M`` with ``M``
    invertible), without turning ``H`` to the parameters. ``(6, n)`` step and the
    ``(n,)`` singular flags."""
    c_mat, d_mat, e_mat, gc, gu = blocks
    n = gc.shape[1]
    h = np.empty((6, 6, n))
    h[:3, :3] = c_mat
    h[:3, 3:] = d_mat
    h[3:, :3] = d_mat.transpose(1, 0, 2)
    h[3:, 3:] = e_mat
    low, singular = cholesky_planes(h)
    d = cholesky_solve(low, np.concatenate([gc, gu]))
    wx, wy, wz = d[0], d[1], d[2]
    # ω = dA f_A + dC f_C + dB f_B, f_A = (cB, 0, sB), f_C = (-cA sB, sA, cA cB), f_B = y.
    cb, sb, sa = axes[0, 0], axes[0, 2], axes[1, 1]
    ca = axes[1, 2] * cb - axes[1, 0] * sb
    step = np.empty((6, n))
    step[0] = cb * wx + sb * wz
    step[1] = (cb * wz - sb * wx) / ca
    step[2] = wy - sa * step[1]
    step[3:] = rot[:, 0] * d[3] + rot[:, 1] * d[4] + rot[:, 2] * d[5]
    return step, singular


_IDENTITY_AXES = [0, 2, 1]


def _surface_blocks(
    st: _Stats, rot: F64 | None, t: F64, c_mat: F64, d_mat: F64, gc: F64, gu: F64
) -> None:
    """Add the surface points' body-frame blocks and gradients (in place)."""
    if rot is None:
        q = st.mt
    else:  # q = Rᵀ m - Rᵀ t (one fused contraction each: 4x the stacked products)
        q = np.einsum("jin,jkn->ikn", rot, st.mt)
        q -= np.einsum("jin,jn->in", rot, t)[:, None, :]
    e = q - st.nt
    e *= st.nn
    r = e[0] + e[1]
    r += e[2]
    nx, ny, nz = st.nn
    c = np.empty_like(q)
    np.multiply(q[1], nz, out=c[0])
    c[0] -= q[2] * ny
    np.multiply(q[2], nx, out=c[1])
    c[1] -= q[0] * nz
    np.multiply(q[0], ny, out=c[2])
    c[2] -= q[1] * nx
    wc = st.ws * c
    wr = st.ws * r
    for i in range(3):
        for j in range(i + 1):
            v = _dot(wc[i], c[j])
            c_mat[i, j] += v
            if i != j:
                c_mat[j, i] += v
        for j in range(3):
            d_mat[i, j] += _dot(wc[i], st.nn[j])
        gc[i] += _dot(wc[i], r)
        gu[i] += _dot(wr, st.nn[i])


def _dot(a: F64, b: F64) -> F64:
    """``Σ_k a[k] b[k]`` of ``(k, n)`` arrays (einsum fuses it: 3× a multiply-and-sum)."""
    out: F64 = np.einsum("kn,kn->n", a, b)
    return out


def _transpose(m: F64) -> F64:
    out: F64 = np.ascontiguousarray(m.transpose(1, 0, 2))
    return out


def _hold(h: F64, held: Bool) -> F64:
    """``h`` with the held parameters' rows and columns replaced by the identity's (``h``
    itself when nothing is held)."""
    if not held.any():
        return h
    out = h.copy()
    for i in np.flatnonzero(held.any(axis=1)).tolist():
        out[i] = np.where(held[i], 0.0, out[i])
        out[:, i] = np.where(held[i], 0.0, out[:, i])
        out[i, i] = np.where(held[i], 1.0, out[i, i])
    return out


def _scale(st: _Stats) -> tuple[F64, F64]:
    """``(n,)`` RMS radius and ``(3, n)`` weighted centroid of the contact points (points:
    nominal, surfaces: measured)."""
    w_surf = np.einsum("kn,ikn->in", st.ws, st.mt)
    safe = np.where(st.wsum > 0.0, st.wsum, 1.0)
    centre = (st.s1 + w_surf) / safe
    sq = st.cp[0, 0] + st.cp[1, 1] + st.cp[2, 2]  # 2 Σ w |p|² over point features
    sq = 0.5 * sq + np.einsum("kn,ikn,ikn->n", st.ws, st.mt, st.mt)
    radius = np.sqrt(np.maximum(sq / safe - np.sum(centre * centre, axis=0), 0.0))
    return np.asarray(radius), centre


def _scales(st: _Stats, radius: F64) -> F64:
    """``(6, n)`` the scaling of :func:`_scaled` as a congruence ``s_i s_j``."""
    inv = 1.0 / np.where(radius > 0.0, radius, 1.0)
    root = 1.0 / np.sqrt(np.where(st.wsum > 0.0, st.wsum, 1.0))
    return np.concatenate([np.broadcast_to(inv * root, (3, radius.size)),
                           np.broadcast_to(root, (3, radius.size))])  # fmt: skip


def _scaled(h: F64, st: _Stats, radius: F64) -> F64:
    """Per unit weight, with the angles in units of ``1/radius`` (arc length at the RMS
    radius): 1 on the diagonal for a well spread cloud."""
    inv = 1.0 / np.where(radius > 0.0, radius, 1.0)
    d = np.concatenate([np.broadcast_to(inv, (3, radius.size)), np.ones((3, radius.size))])
    safe = np.where(st.wsum > 0.0, st.wsum, 1.0)
    out: F64 = h * d[:, None, :] * d[None, :, :] / safe
    return out


def _eliminate(s: F64, j: int, take: Bool, rest: list[int]) -> None:
    """One Schur-complement step on column ``j`` where ``take``, over the entries
    ``rest`` still to be decided (in place)."""
    if not take.any():
        return
    f = np.where(take, 1.0 / np.where(take, s[j, j], 1.0), 0.0)
    for a in rest:
        sa = s[a, j] * f
        for b in rest:
            if b <= a:
                s[a, b] -= sa * s[j, b]
                s[b, a] = s[a, b]


def _identify(hs: F64, candidates: Bool, rank_tol: float) -> Bool:
    """``(6, n)`` the parameters the features determine, among ``candidates`` (module
    docstring: translations first, pivoting, then ``C, A, B``)."""
    s = hs.copy()
    chosen = np.zeros_like(candidates)
    for _ in range(3):
        diag = np.stack(
            [np.where(candidates[3 + i] & ~chosen[3 + i], s[3 + i, 3 + i], -np.inf)
             for i in range(3)]
        )  # fmt: skip
        best = np.argmax(diag, axis=0)
        take_any = np.max(diag, axis=0) > rank_tol
        for i in range(3):
            take = take_any & (best == i)
            chosen[3 + i] |= take
            _eliminate(s, 3 + i, take, [a for a in range(6) if a != 3 + i])
    order = list(_KEEP_ROTATIONS)
    for pos, j in enumerate(order):
        take = candidates[j] & (s[j, j] > rank_tol)
        chosen[j] = take
        _eliminate(s, j, take, order[pos + 1 :])
    return chosen


def _largest_eigenvalue(h: F64, keep: Bool) -> F64:
    """Power iteration for the largest eigenvalue of ``h`` on the ``keep`` coordinates."""
    # Start from the column of the largest diagonal entry (its eigenvector's direction
    # dominates there), a few steps then suffice.
    n = h.shape[2]
    diag = np.stack([np.where(keep[i], h[i, i], -np.inf) for i in range(6)])
    col = np.argmax(diag, axis=0)
    v = np.where(keep, np.take_along_axis(h, col[None, None, :], axis=1)[:, 0, :], 0.0)
    lam = np.zeros(n)
    for _ in range(_POWER_STEPS):
        hv = np.einsum("ijn,jn->in", h, v)
        lam = np.sqrt(np.einsum("in,in->n", hv, hv))
        v = hv / np.where(lam > 0.0, lam, 1.0)
    hv = np.einsum("ijn,jn->in", h, v)
    return np.asarray(np.einsum("in,in->n", v, hv))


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
    nn, surf = surface_mask(normal, (n, k))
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
    return _in_chunks(
        n,
        lambda sl: _lsq_surface(
            nom[sl],
            meas[sl],
            sig[sl],
            nn[sl],
            surf[sl],
            used[sl],
            free,
            None if fixed is None else fixed[sl],
            constrained[sl],
            iterations,
            rank_tol,
            max_condition,
        ),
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
    nn: F64,
    surf: Bool,
    used: Bool,
    free: tuple[bool, ...],
    fixed: Bool | None,
    constrained: Bool,
    iterations: int,
    rank_tol: float,
    max_condition: float | None,
) -> PoseFit:
    n = nom.shape[0]
    st = _stats(nom, meas, sig, nn, surf, used)
    degenerate = np.zeros(n, dtype=bool)
    reasons = _no_reasons(n)
    _flag(degenerate, reasons, ~(st.wsum > 0.0), "no feature in the fit")

    # ---- identifiability at the identity
    zero = np.zeros((3, n))
    blocks = _body_blocks(st, None, zero)
    h, g = _to_params(blocks, None, None)
    radius, centre = _scale(st)
    candidates = np.broadcast_to(np.asarray(free, dtype=bool)[:, None], (6, n)).copy()
    if fixed is not None:
        candidates &= fixed.T
    solved = _identify(_scaled(h, st, radius), candidates, rank_tol)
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
    angles, t = _start(nom, meas, sig, surf, used)
    x = np.concatenate([np.where(held[:3], 0.0, angles), np.where(held[3:], 0.0, t)])
    singular = np.zeros(n, dtype=bool)
    low: F64 | None = None
    if not held.any():
        # Every parameter free: the steps solved in the body frame (:func:`_body_step`),
        # the normal matrix turned to the parameters once, at the last iterate.
        rot, axes = rot_axes(x[:3])
        blocks = _body_blocks(st, rot, x[3:]) if np.any(x) else blocks
        for _ in range(iterations):
            step, singular = _body_step(blocks, rot, axes)
            step = np.where(singular[None, :], 0.0, step)
            x = x + step
            if np.all(np.abs(step) <= _STEP_ATOL * (1.0 + np.abs(x))):
                break
            rot, axes = rot_axes(x[:3])
            blocks = _body_blocks(st, rot, x[3:])
        h, g = _to_params(blocks, rot, axes)
    else:
        if np.any(x):
            h, g = _normal_equations(st, x[:3], x[3:])
        for _ in range(iterations):
            low, singular = cholesky_planes(_hold(h, held))
            step = np.where(held | singular[None, :], 0.0, cholesky_solve(low, g))
            x = x + step
            # Converged: the next step is of the order of this one squared (or, with
            # residuals, this one times their tiny curvature) — below the rounding floor.
            if np.all(np.abs(step) <= _STEP_ATOL * (1.0 + np.abs(x))):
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
        moving = ~np.all(np.abs(step) <= _STEP_ATOL * (1.0 + np.abs(x)), axis=0)
        _flag(
            degenerate,
            reasons,
            moving & ~singular,
            f"no convergence: Gauss-Newton still moving after {iterations} iterations",
        )

    # ---- uncertainty and conditioning of the solved block
    sing_final = singular
    if low is None:
        low, sing_final = cholesky_planes(_hold(h, held))
    cov = cholesky_inverse(low)
    var = np.stack([cov[i, i] for i in range(6)])
    sigma = np.where(held | sing_final[None, :], np.nan, np.sqrt(np.maximum(var, 0.0)))
    sigma[:, ~st.known] = np.nan
    rot, axes = rot_axes(np.nan_to_num(angles))
    tmat = centring(rot, axes, centre, solved)
    scale = _scales(st, radius)
    hs = congruent(h, tmat, scale)  # Tᵀ H T, scaled
    # (Tᵀ H T)⁻¹ = T⁻¹ H⁻¹ T⁻ᵀ, T⁻¹ = T with the shift's sign flipped.
    inv_s = congruent_inverse(cov, tmat, 1.0 / scale)
    hs_held = hs
    if held.any():
        keep = ~held[:, None, :] & ~held[None, :, :]
        hs_held = np.where(keep, hs, 0.0)
        inv_s = np.where(keep, inv_s, 0.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        condition = np.maximum(
            _largest_eigenvalue(hs_held, ~held) * _largest_eigenvalue(inv_s, ~held), 1.0
        )
    condition = np.where(sing_final, np.inf, condition)
    condition = np.where(degenerate, np.nan, condition)
    if max_condition is not None:
        ill = np.flatnonzero(~degenerate & (condition > max_condition))
        reasons[ill] = [
            f"ill-conditioned: condition number {c:.3g} of the normal matrix > {max_condition:g}"
            for c in condition[ill]
        ]
        degenerate[ill] = True
    return _assemble(st, used, sig, rot, angles, t, solved, free, degenerate, reasons,
                     sigma, condition)  # fmt: skip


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
) -> PoseFit:
    bad = degenerate
    angles = np.where(bad, np.nan, np.where(solved[:3], angles, 0.0))
    t = np.where(bad, np.nan, np.where(solved[3:], t, 0.0))
    # ``rot`` is at the iterate, whose held angles are 0: the rotation of ``angles``.
    rot = np.where(bad, np.nan, rot)
    fitted = np.einsum("ijn,jkn->ikn", rot, st.nt)
    fitted += t[:, None]
    residual = st.mt - fitted
    # A surface point: the signed distance along the fitted normal R n, and the foot of
    # the measured point on the fitted face.
    rn = np.einsum("ijn,jkn->ikn", rot, st.nn)
    dist = np.sum(residual * rn, axis=0)
    residual = np.where(st.surf[None], dist[None] * rn, residual)
    fitted = st.mt - residual
    size = np.sqrt(np.sum(residual * residual, axis=0))
    residual_mm = np.where(st.surf, dist, size)
    used_t = used.T
    n_solved = solved.sum(axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        r2 = size * size
        fit_rms = np.sqrt(np.sum(np.where(used_t, r2, 0.0), axis=0) / used_t.sum(axis=0))
        chi = np.sum(np.where(used_t, r2 / np.maximum(sig.T, _SIGMA_FLOOR_MM) ** 2, 0.0), 0)
        dof = st.n_eq - n_solved
        chi2 = np.where(st.known & (dof > 0), chi / np.maximum(dof, 1), np.nan)
    fit_max = np.max(np.where(used_t, size, -np.inf), axis=0, initial=-np.inf)
    none = bad | (used_t.sum(axis=0) == 0)
    return PoseFit(
        method=Method.SURFACE,
        rotation=rot.transpose(2, 0, 1),
        translation=t.T,
        angles=angles.T,
        quat_wxyz=_quat_planes(angles).T,
        sigma=np.where(bad[:, None], np.nan, sigma.T),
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
