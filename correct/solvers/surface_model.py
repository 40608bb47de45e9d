"""The model of :mod:`correct.solvers.surface`: one chunk's planes and sums
(:class:`_Stats`), its normal equations in the body frame and in the parameters, the
Gauss-Newton step and the scalings of identification and conditioning.

Planes as in :mod:`correct.linalg` (batch axis last); the equations are those of the
:mod:`~correct.solvers.surface` docstring.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from correct.errors import InputShapeError
from correct.solvers.fit import _SIGMA_FLOOR_MM, F64, Bool, _cross
from correct.solvers.surface_linalg import back_substitute, factor, mm, mm_t, rot_axes

# A relative step (rad, mm) below which Gauss-Newton stops: the next one, of the order of
# this one squared (or this one times the residuals' tiny curvature), is below 1e-11.
_STEP_ATOL = 1e-6
# A relative step below which the next one is expected to converge (its square, times
# the residuals' curvature, is far below _STEP_ATOL).
_NEAR_ATOL = 1e-3
_NORMAL_MIN = 1e-9
# The largest last step (rad, or mm over the contacts' RMS radius) after which the fast
# path (:func:`~correct.solvers.surface._free_fit`) takes the sigmas from the normal
# matrix before it: their relative error is of this order (on the ±1.5°, ±2 mm 3-2-1
# shift at most 7e-7). The loop evaluates again unless all but 1/64 of a chunk's parts
# are that close.
_MOVED_TOL = 1e-6
# Evaluations of the normal equations in the fast path before its chord step.
_FREE_EVALS = 4
# A relative step after which the fast path expects the next one near (_NEAR_ATOL):
# Gauss-Newton's error squares each step (3-2-1 from the identity, ±1.5°, ±2 mm: 2.1 mm,
# 0.16 mm, 1e-4 mm, 3e-13 mm; relative, at most 0.68, 0.13, ...). Only a guess of which
# factor to compute: a step not near after it is taken in the parameters, as well.
_LAST_ATOL = 0.3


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
    pn: F64  # (k, n) p · √w n of the surface points
    known: Bool  # (n,) every used feature has a known sigma
    n_eq: F64  # (n,) equations used: 3 per point, 1 per surface point


def _plane_normals(raw: F64 | None, k: int, n: int) -> tuple[F64, Bool]:
    """:func:`surface_mask` of one chunk on ``(3, k, n)`` planes of the given normals
    (the same numbers): unit normals (0 for point features) and the ``(k, n)`` flags."""
    if raw is None:
        return np.zeros((3, k, n)), np.zeros((k, n), dtype=bool)
    x, y, z = raw
    if bool(np.isfinite(raw).all()):
        surf = np.ones((k, n), dtype=bool)
        length = np.sqrt(x * x + y * y + z * z)
        if np.any(~(length > _NORMAL_MIN)):
            raise InputShapeError("normal", "unit vectors (or NaN for a point)", "a zero normal")
        out: F64 = raw / length
        return out, surf
    surf = np.isfinite(x) & np.isfinite(y) & np.isfinite(z)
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
    np.multiply(np.sqrt(ws), nnt, out=v[3:])  # √w n: √w c and √w r from it
    e_mat = np.einsum("ikn,jkn->ijn", v[3:], v[3:])  # Σ w n nᵀ over surface points
    pn = np.einsum("ikn,ikn->kn", nt, v[3:])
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
        pn=pn,
        known=known,
        n_eq=n_eq,
    )


def _augmented(st: _Stats, rot: F64 | None, t: F64, *, gradient_only: bool = False) -> F64:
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

    ``gradient_only``: row 6 alone (a chord step's right-hand side, :func:`_free_fit`).
    """
    n = t.shape[1]
    a = np.empty((7, 6, n))
    if not gradient_only:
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
        r = np.einsum("ikn,ikn->kn", q, wn)
        r -= st.pn
        nx, ny, nz = wn
        c = st.v[:3]
        np.multiply(q[1], nz, out=c[0])
        c[0] -= q[2] * ny
        np.multiply(q[2], nx, out=c[1])
        c[1] -= q[0] * nz
        np.multiply(q[0], ny, out=c[2])
        c[2] -= q[1] * nx
        if not gradient_only:
            np.einsum("akn,bkn->abn", st.v, c, out=a[:6, :3])
        np.einsum("akn,kn->an", st.v, r, out=a[6])
    else:
        a[:6, :3] = 0.0
        a[6] = 0.0
    if st.any_point and not gradient_only:
        a[:3, :3] += st.cp
        s1 = st.s1  # Dᵀ = -[Σ w p]×
        a[3, 1] += s1[2]
        a[3, 2] -= s1[1]
        a[4, 0] -= s1[2]
        a[4, 2] += s1[0]
        a[5, 0] += s1[1]
        a[5, 1] -= s1[0]
    if st.any_point:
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


def _body_step(a: F64, rot: F64, axes: F64) -> tuple[F64, Bool, F64]:
    """The Gauss-Newton step in the parameters, solved in the body frame (every parameter
    free): ``[[C, D], [Dᵀ, E]] (ω, τ) = (gc, gu)``, then ``dt = R τ`` and ``dθ`` from
    ``ω = Σ_a dθ_a f_a`` — the parameters' step exactly (``J_θ = J_body M`` with ``M``
    invertible), without turning ``H`` to the parameters. ``(6, n)`` step, the ``(n,)``
    singular flags and the factor (:func:`~correct.solvers.surface_linalg.factor`)."""
    low, singular = factor(a)
    return _to_step(back_substitute(low, low[-1]), rot, axes), singular, low


def _to_step(d: F64, rot: F64 | None, axes: F64 | None) -> F64:
    """The parameters' step of the body-frame one ``d = (ω, τ)`` (:func:`_body_step`;
    ``rot`` None: at the identity, where the map is a permutation)."""
    step = np.empty_like(d)
    if rot is None or axes is None:
        step[:3] = d[_IDENTITY_AXES]
        step[3:] = d[3:]
        return step
    wx, wy, wz = d[0], d[1], d[2]
    # ω = dA f_A + dC f_C + dB f_B, f_A = (cB, 0, sB), f_C = (-cA sB, sA, cA cB), f_B = y.
    cb, sb, sa = axes[0, 0], axes[0, 2], axes[1, 1]
    ca = axes[1, 2] * cb - axes[1, 0] * sb
    step[0] = cb * wx + sb * wz
    step[1] = (cb * wz - sb * wx) / ca
    step[2] = wy - sa * step[1]
    step[3:] = rot[:, 0] * d[3] + rot[:, 1] * d[4] + rot[:, 2] * d[5]
    return step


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
