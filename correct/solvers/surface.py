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
    _cross,
    _flag,
    _in_chunks,
    _locked,
    _no_reasons,
    _quat_planes,
    free_params,
)
from correct.solvers.lsq import lsq6
from correct.solvers.surface_linalg import (
    centring,
    congruent_fast,
    congruent_inverse_fast,
    factor,
    inverse,
    mm,
    mm_t,
    rot_axes,
    solve_augmented,
    solve_factored,
)

__all__ = ["DEFAULT_RANK_TOL", "dofs_text", "lsq_surface", "robust_surface", "surface_mask"]

DEFAULT_RANK_TOL = 1e-6
# Rotations in the order they are kept (the contract holds B first, then A, then C).
_KEEP_ROTATIONS = (1, 0, 2)
_ITERATIONS = 30
# A relative step (rad, mm) below which Gauss-Newton stops: the next one, of the order of
# this one squared (or this one times the residuals' tiny curvature), is below 1e-11.
_STEP_ATOL = 1e-6
# A relative step below which the next one is expected to converge (its square, times
# the residuals' curvature, is far below _STEP_ATOL).
_NEAR_ATOL = 1e-3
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
    all_surface: bool  # every feature of the chunk is a surface point
    any_surface: bool
    any_point: bool
    wsum: F64  # (n,)
    wp: F64  # (n,) Σ w of the point features
    s1: F64  # (3, n) Σ w p over point features
    cp: F64  # (3, 3, n) Σ w (|p|² I - p pᵀ) over point features
    m1: F64  # (3, n) Σ w m over point features
    m2: F64  # (3, 3, n) Σ w p mᵀ over point features
    e_mat: F64  # (3, 3, n) E = Σ w u uᵀ: Σ w n nᵀ over surface points + Σ w I over points
    v: F64  # (6, k, n) rows √w c (scratch, per evaluation) and √w n of the surface points
    known: Bool  # (n,) every used feature has a known sigma
    n_eq: F64  # (n,) equations used: 3 per point, 1 per surface point


def _plane_normals(raw: F64 | None, k: int, n: int) -> tuple[F64, Bool]:
    """:func:`surface_mask` of one chunk on ``(3, k, n)`` planes of the given normals
    (the same numbers): unit normals (0 for point features) and the ``(k, n)`` flags."""
    if raw is None:
        return np.zeros((3, k, n)), np.zeros((k, n), dtype=bool)
    x, y, z = raw
    surf = np.isfinite(x) & np.isfinite(y) & np.isfinite(z)
    if surf.all():
        length = np.sqrt(x * x + y * y + z * z)
        if np.any(~(length > _NORMAL_MIN)):
            raise InputShapeError("normal", "unit vectors (or NaN for a point)", "a zero normal")
        out: F64 = raw / length
        return out, surf
    xs, ys, zs = (np.where(surf, c, 0.0) for c in (x, y, z))
    length = np.sqrt(xs * xs + ys * ys + zs * zs)
    if np.any(surf & ~(length > _NORMAL_MIN)):
        raise InputShapeError("normal", "unit vectors (or NaN for a point)", "a zero normal")
    unit: F64 = np.where(surf, raw / np.where(surf, length, 1.0), 0.0)
    return unit, surf


def _stats(nom: F64, meas: F64, sig: F64, nrm: F64 | None, used: Bool) -> _Stats:
    """The chunk's planes and feature sums; ``nrm`` the given normals (NaN rows for point
    features, None: all points)."""
    every = bool(used.all())
    if every and bool((sig > 0.0).all()):  # :func:`~correct.solvers.fit._weights`
        known = np.ones(sig.shape[0], dtype=bool)
        w = np.ascontiguousarray((1.0 / np.maximum(sig, _SIGMA_FLOOR_MM) ** 2).T)
    else:
        known = np.asarray(np.all((sig > 0.0) | ~used, axis=1), dtype=bool)
        inv_var = 1.0 / np.where(sig > 0.0, np.maximum(sig, _SIGMA_FLOOR_MM), 1.0) ** 2
        w = np.ascontiguousarray(np.where(used, np.where(known[:, None], inv_var, 1.0), 0.0).T)
    used_t = used.T
    nt = np.ascontiguousarray(nom.transpose(2, 1, 0))
    mt = np.ascontiguousarray(meas.transpose(2, 1, 0))
    k, n = w.shape
    raw = None if nrm is None else np.ascontiguousarray(nrm.transpose(2, 1, 0))
    nnt, surf_t = _plane_normals(raw, k, n)
    all_surface = bool(surf_t.all())
    if all_surface:
        wpt, ws = np.zeros_like(w), w
        any_point = False
        n_eq = np.full(n, float(k)) if every else used.sum(axis=1, dtype=np.float64)
    else:
        wpt = np.where(surf_t, 0.0, w)
        ws = np.where(surf_t, w, 0.0)
        any_point = bool(np.any(~surf_t & (w > 0.0)))
        n_eq = np.sum(np.where(used_t, np.where(surf_t, 1.0, 3.0), 0.0), axis=0)
    s1, m1 = np.zeros((3, n)), np.zeros((3, n))
    s2, m2 = np.zeros((3, 3, n)), np.zeros((3, 3, n))
    v = np.empty((6, k, n))
    e_mat = np.einsum("ikn,jkn->ijn", ws * nnt, nnt)  # Σ w n nᵀ over surface points
    np.multiply(np.sqrt(ws), nnt, out=v[3:])  # √w n: √w c and √w r from it
    wp = wpt.sum(axis=0)
    if any_point:  # else every point sum is 0
        for i in range(3):
            wpn_i = wpt * nt[i]
            s1[i] = wpn_i.sum(axis=0)
            m1[i] = _dot(wpt, mt[i])
            for j in range(3):
                m2[i, j] = _dot(wpn_i, mt[j])
                if j <= i:
                    s2[i, j] = s2[j, i] = _dot(wpn_i, nt[j])
        for i in range(3):
            e_mat[i, i] += wp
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
        all_surface=all_surface,
        any_surface=bool(np.any(surf_t & (w > 0.0))),
        any_point=any_point,
        wsum=w.sum(axis=0),
        wp=wp,
        s1=s1,
        cp=cp,
        m1=m1,
        m2=m2,
        e_mat=e_mat,
        v=v,
        known=known,
        n_eq=n_eq,
    )


def _augmented(st: _Stats, rot: F64 | None, t: F64) -> F64:
    """The body-frame normal equations at ``(R, t)`` (``rot`` None: the identity) as
    :func:`~correct.solvers.surface_linalg.solve_augmented` takes them, ``(7, 6, n)``:
    ``H = [[C, D], [Dᵀ, E]]`` in rows 0-5 (``C = Σ w c cᵀ, D = Σ w c uᵀ, E = Σ w u uᵀ``,
    moment ``c = q × u`` and direction ``u`` of every equation, ``u`` fixed in ``{M}``;
    columns 0-2 and ``E`` in full, the rest unset) and the gradient ``(gc, gu) = -Σ w r
    (c, u)`` in row 6.

    Surface points: one contraction of the rows ``w c, w n`` with ``c, r`` gives ``C``,
    ``Dᵀ``, ``gc`` and ``gu`` at once. Point features: closed forms in their moments (at the
    nominal: ``J``'s lever is ``p``), ``C = Σ w (|p|² I - p pᵀ)``, ``D = [Σ w p]×``,
    ``gc = Σ w p × q``, ``gu = Σ w (q - p)`` with ``q = Rᵀ (m - t)``.
    """
    n = t.shape[1]
    a = np.empty((7, 6, n))
    a[3:6, 3:6] = st.e_mat
    if st.any_surface:
        if rot is None:
            q = st.mt
        else:  # q = Rᵀ m - Rᵀ t (one fused contraction each)
            q = np.einsum("jin,jkn->ikn", rot, st.mt)
            q -= np.einsum("jin,jn->in", rot, t)[:, None, :]
        # With the weight's root in the normal: √w r and √w c = q × √w n, and the rows
        # (√w c, √w n) contracted with (√w c, √w r) give C, Dᵀ and the gradient.
        wn = st.v[3:]
        e = q - st.nt
        e *= wn
        r = e[0] + e[1]
        r += e[2]
        nx, ny, nz = wn
        c = st.v[:3]
        np.multiply(q[1], nz, out=c[0])
        c[0] -= q[2] * ny
        np.multiply(q[2], nx, out=c[1])
        c[1] -= q[0] * nz
        np.multiply(q[0], ny, out=c[2])
        c[2] -= q[1] * nx
        np.einsum("akn,bkn->abn", st.v, c, out=a[:6, :3])
        np.einsum("akn,kn->an", st.v, r, out=a[6])
    else:
        a[:6, :3] = 0.0
        a[6] = 0.0
    if st.any_point:
        a[:3, :3] += st.cp
        s1 = st.s1  # Dᵀ = -[Σ w p]×
        a[3, 1] += s1[2]
        a[3, 2] -= s1[1]
        a[4, 0] -= s1[2]
        a[4, 2] += s1[0]
        a[5, 0] += s1[1]
        a[5, 1] -= s1[0]
        if rot is None:
            m2r, rt_t, rt_m1 = st.m2, np.zeros((3, n)), st.m1
        else:
            m2r = mm(st.m2, rot)
            rt_t = rot[0] * t[0] + rot[1] * t[1] + rot[2] * t[2]
            rt_m1 = rot[0] * st.m1[0] + rot[1] * st.m1[1] + rot[2] * st.m1[2]
        gc = np.stack([m2r[1, 2] - m2r[2, 1], m2r[2, 0] - m2r[0, 2], m2r[0, 1] - m2r[1, 0]])
        gc -= _cross(st.s1, rt_t)
        a[6, :3] += gc
        a[6, 3:] += rt_m1 - st.wp * rt_t - st.s1
    return a


def _normal_equations(st: _Stats, angles: F64, t: F64) -> tuple[F64, F64]:
    """``H = Σ w J Jᵀ`` ``(6, 6, n)`` and ``g = -Σ w J r`` ``(6, n)`` at ``(angles, t)``;
    the Gauss-Newton step is ``H⁻¹ g``. In the body frame first (:func:`_augmented`), then
    to the parameters (:func:`_to_params`)."""
    rot, axes = rot_axes(angles)
    a = _augmented(st, rot, t)
    return _to_params(a, rot, axes), _gradient(a, rot, axes)


def _gradient(a: F64, rot: F64 | None, axes: F64 | None) -> F64:
    """``g`` ``(6, n)`` in the parameters of :func:`_augmented`'s: ``g_θ = Fᵀ gc``,
    ``g_t = R gu``."""
    gc, gu = a[6, :3], a[6, 3:]
    g = np.empty((6, a.shape[2]))
    if rot is None or axes is None:
        g[:3] = gc[_IDENTITY_AXES]
        g[3:] = gu
    else:
        g[:3] = axes[:, 0] * gc[0] + axes[:, 1] * gc[1] + axes[:, 2] * gc[2]
        g[3:] = rot[:, 0] * gu[0] + rot[:, 1] * gu[1] + rot[:, 2] * gu[2]
    return g


def _to_params(a: F64, rot: F64 | None, axes: F64 | None) -> F64:
    """:func:`_augmented`'s normal matrix in the parameters: ``ω = F dθ`` with the body
    axes ``F``, ``dt`` in ``{O}`` (``τ = Rᵀ dt``): ``H_θθ = Fᵀ C F``, ``H_θt = Fᵀ D Rᵀ``,
    ``H_tt = R E Rᵀ``. Every 3×3 product is one stacked plane product
    (:func:`~correct.solvers.surface_linalg.mm`); at the identity ``R = I`` and ``F`` is
    a permutation, so the products are skipped (the same numbers)."""
    n = a.shape[2]
    c_mat, e_mat = a[:3, :3], a[3:6, 3:6]
    d_mat = a[3:6, :3].transpose(1, 0, 2)
    h = np.empty((6, 6, n))
    if rot is None or axes is None:
        perm = _IDENTITY_AXES  # f_A = x, f_C = z, f_B = y
        h_aa = c_mat[perm][:, perm]
        h_at = d_mat[perm]
        h[3:, 3:] = e_mat
    else:
        h_aa = mm(axes, mm_t(c_mat, axes))
        h_at = mm(axes, mm_t(d_mat, rot))
        h[3:, 3:] = mm_t(mm(rot, e_mat), rot)
    for i in range(3):
        for j in range(i + 1):
            h[i, j] = h[j, i] = h_aa[i, j]
    h[:3, 3:] = h_at
    h[3:, :3] = h_at.transpose(1, 0, 2)
    return h


def _body_step(a: F64, rot: F64, axes: F64) -> tuple[F64, Bool]:
    """The Gauss-Newton step in the parameters, solved in the body frame (every parameter
    free): ``[[C, D], [Dᵀ, E]] (ω, τ) = (gc, gu)``, then ``dt = R τ`` and ``dθ`` from
    ``ω = Σ_a dθ_a f_a`` — the parameters' step exactly (``J_θ = J_body M`` with ``M``
    invertible), without turning ``H`` to the parameters. ``(6, n)`` step and the
    ``(n,)`` singular flags."""
    d, singular = solve_augmented(a)
    wx, wy, wz = d[0], d[1], d[2]
    # ω = dA f_A + dC f_C + dB f_B, f_A = (cB, 0, sB), f_C = (-cA sB, sA, cA cB), f_B = y.
    cb, sb, sa = axes[0, 0], axes[0, 2], axes[1, 1]
    ca = axes[1, 2] * cb - axes[1, 0] * sb
    step = np.empty((6, a.shape[2]))
    step[0] = cb * wx + sb * wz
    step[1] = (cb * wz - sb * wx) / ca
    step[2] = wy - sa * step[1]
    step[3:] = rot[:, 0] * d[3] + rot[:, 1] * d[4] + rot[:, 2] * d[5]
    return step, singular


_IDENTITY_AXES = [0, 2, 1]


def _dot(a: F64, b: F64) -> F64:
    """``Σ_k a[k] b[k]`` of ``(k, n)`` arrays (einsum fuses it: 3× a multiply-and-sum)."""
    out: F64 = np.einsum("kn,kn->n", a, b)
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


def _scales(st: _Stats, radius: F64) -> tuple[F64, F64]:
    """``(n,)`` the scaling of :func:`_scaled` as a congruence ``s_i s_j``: ``s`` of the
    angles and of the translations."""
    inv = 1.0 / np.where(radius > 0.0, radius, 1.0)
    root = 1.0 / np.sqrt(np.where(st.wsum > 0.0, st.wsum, 1.0))
    return inv * root, root


def _converged(step: F64, x: F64, atol: float = _STEP_ATOL) -> Bool:
    """``(n,)`` every parameter's step is below ``atol`` (relative)."""
    small = np.abs(x)
    small += 1.0
    small *= atol
    out: Bool = np.all(np.abs(step) <= small, axis=0)
    return out


def _scaled(h: F64, st: _Stats, radius: F64) -> F64:
    """Per unit weight, with the angles in units of ``1/radius`` (arc length at the RMS
    radius): 1 on the diagonal for a well spread cloud."""
    inv = 1.0 / np.where(radius > 0.0, radius, 1.0)
    per = 1.0 / np.where(st.wsum > 0.0, st.wsum, 1.0)
    inv_per = inv * per
    out = np.empty_like(h)
    np.multiply(h[:3, :3], inv * inv_per, out=out[:3, :3])
    np.multiply(h[:3, 3:], inv_per, out=out[:3, 3:])
    np.multiply(h[3:, :3], inv_per, out=out[3:, :3])
    np.multiply(h[3:, 3:], per, out=out[3:, 3:])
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
        diag = np.where(candidates[3:] & ~chosen[3:], np.einsum("iin->in", s[3:, 3:]), -np.inf)
        best = np.argmax(diag, axis=0)
        take = np.max(diag, axis=0) > rank_tol
        if not take.any():
            break
        pivot = (best + 3)[None, None, :]
        chosen[3:] |= take & (best == np.arange(3)[:, None])
        # One Schur-complement step on each part's pivot column (none where not taken):
        # s_ab -= (s_aj / s_jj) s_jb, the order of :func:`_eliminate`'s operations.
        col = np.take_along_axis(s, pivot, axis=1)[:, 0, :]  # s[:, j]
        piv = np.take_along_axis(col, pivot[0], axis=0)[0]
        f = np.where(take, 1.0 / np.where(take, piv, 1.0), 0.0)
        s -= (col * f)[:, None, :] * col[None, :, :]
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
    every = bool(keep.all())
    diag = np.einsum("iin->in", h)
    col = np.argmax(diag if every else np.where(keep, diag, -np.inf), axis=0)
    v = np.take_along_axis(h, col[None, None, :], axis=1)[:, 0, :]
    if not every:
        v = np.where(keep, v, 0.0)
    for _ in range(_POWER_STEPS):
        hv = np.einsum("ijn,jn->in", h, v)
        lam = np.sqrt(np.einsum("in,in->n", hv, hv))
        lam[~(lam > 0.0)] = 1.0
        v = np.divide(hv, lam, out=hv)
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
    nrm: F64 | None,
    used: Bool,
    free: tuple[bool, ...],
    fixed: Bool | None,
    constrained: Bool,
    iterations: int,
    rank_tol: float,
    max_condition: float | None,
) -> PoseFit:
    n = nom.shape[0]
    st = _stats(nom, meas, sig, nrm, used)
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
                step, singular = _body_step(aug, rot, axes)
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
    cov = inverse(low)
    var = np.einsum("iin->in", cov)
    sigma = np.sqrt(np.maximum(var, 0.0))
    sigma[held | sing_final[None, :]] = np.nan
    sigma[:, ~st.known] = np.nan
    rot, axes = rot_axes(np.nan_to_num(angles))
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
    any_bad = bool(bad.any())
    if not solved.all():
        angles = np.where(solved[:3], angles, 0.0)
        t = np.where(solved[3:], t, 0.0)
    if any_bad:
        angles = np.where(bad, np.nan, angles)
        t = np.where(bad, np.nan, t)
        # ``rot`` is at the iterate, whose held angles are 0: the rotation of ``angles``.
        rot = np.where(bad, np.nan, rot)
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
    size = np.sqrt(np.einsum("ikn,ikn->kn", residual, residual))
    residual_mm = dist if st.all_surface else np.where(st.surf, dist, size)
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
        quat_wxyz=_quat_planes(angles).T,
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
