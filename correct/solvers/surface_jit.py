"""Compiled per-part kernels of :func:`correct.solvers.surface._free_fit` for chunks of
surface points only (3-2-1 and other patterns of six or more surface points).

The numbers of the plane code (:mod:`~correct.solvers.surface_model`,
:mod:`~correct.solvers.surface_linalg`), each part's 6×6 algebra in one loop over the
parts instead of a few hundred numpy passes over ``(6, 6, n)`` planes: the body-frame
normal equations (``H = [[C, D], [Dᵀ, E]]``, ``C = Σ w c cᵀ``, ``D = Σ w c nᵀ``,
moment ``c = q × n``, ``q = Rᵀ (m - t)``; gradient ``Σ w r (c, n)``), the Cholesky
factor of :func:`~correct.solvers.surface_linalg.factor` (the same pivot test), the
identification pivots, the steps mapped to the parameters, and at the end the chord
step, the sigmas, the centred scaled congruences and the power iterations of the
condition estimate, and the residuals. The chunk's decisions (when to stop iterating)
stay with the caller. Results agree with the plane code to rounding (the sums are
taken in another order).

Every array is part-major (``(n, ...)``, as the inputs are): a part's numbers lie
together (planes ``n`` apart would be 4 KiB-aligned streams competing for the same
cache sets). :func:`start_kernel` packs each contact's ``√w n``, ``m`` and
``p · √w n`` into ``(n, k, 7)`` for the later evaluations.

This module imports numba; :mod:`~correct.solvers.surface` loads it only for large
inputs (:func:`~correct.solvers.surface._kernels`); the kernels are cached on disk.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from correct.solvers.fit import F64, Bool

_jit = numba.njit(cache=True, nogil=True, boundscheck=False, error_model="numpy")
_inline = numba.njit(
    cache=True, nogil=True, boundscheck=False, error_model="numpy", inline="always"
)
# Constants of the kernels (numba freezes globals into its cached code, and a change in
# another module would not reach it: the callers pass theirs as arguments, these two are
# held equal to their plane-code twins by the tests).
# The pivot test of :func:`~correct.solvers.surface_linalg.factor` (its default ``rtol``).
_RTOL = 1e-13
# The identity's body-frame system in identification order (τ, then ω_z, ω_x, ω_y), as
# :data:`~correct.solvers.surface._TO_ORDER`.
_TO_ORDER = (3, 4, 5, 2, 0, 1)


@_inline
def _rot_axes(a: float, c: float, b: float, rot: F64, axes: F64) -> float:
    """``R = Rz(C) · Rx(A) · Ry(B)`` and the body axes (rows ``f_A, f_C, f_B``) into
    ``rot`` and ``axes`` (3×3); returns ``cos A``."""
    ca, sa = math.cos(a), math.sin(a)
    cc, sc = math.cos(c), math.sin(c)
    cb, sb = math.cos(b), math.sin(b)
    ssb, scb = sa * sb, sa * cb
    rot[0, 0], rot[0, 1], rot[0, 2] = cc * cb - sc * ssb, -sc * ca, cc * sb + sc * scb
    rot[1, 0], rot[1, 1], rot[1, 2] = sc * cb + cc * ssb, cc * ca, sc * sb - cc * scb
    rot[2, 0], rot[2, 1], rot[2, 2] = -ca * sb, sa, ca * cb
    axes[0, 0], axes[0, 1], axes[0, 2] = cb, 0.0, sb
    axes[1, 0], axes[1, 1], axes[1, 2] = -ca * sb, sa, ca * cb
    axes[2, 0], axes[2, 1], axes[2, 2] = 0.0, 1.0, 0.0
    return ca


@_inline
def _at(x: F64, i: int, rot: F64, axes: F64, t: F64) -> float:
    """:func:`_rot_axes` of part ``i``'s parameters ``x[i]`` (``A, C, B, px, py, pz``),
    its translation into ``t``; returns ``cos A``."""
    t[0], t[1], t[2] = x[i, 3], x[i, 4], x[i, 5]
    return _rot_axes(x[i, 0], x[i, 1], x[i, 2], rot, axes)


@_inline
def _body_system(pk: F64, ep: F64, i: int, rot: F64, t: F64, h: F64, g: F64) -> None:
    """Part ``i``'s body-frame normal matrix ``h`` (6×6, full) and gradient ``g`` at
    ``(rot, t)`` (:func:`~correct.solvers.surface_model._augmented`, surface points
    only; ``pk`` the packed contacts, ``ep`` the parts' ``E = Σ w n nᵀ``)."""
    r00, r01, r02 = rot[0, 0], rot[0, 1], rot[0, 2]
    r10, r11, r12 = rot[1, 0], rot[1, 1], rot[1, 2]
    r20, r21, r22 = rot[2, 0], rot[2, 1], rot[2, 2]
    t0, t1, t2 = t[0], t[1], t[2]
    c00 = c10 = c11 = c20 = c21 = c22 = 0.0
    d00 = d01 = d02 = d10 = d11 = d12 = d20 = d21 = d22 = 0.0
    g0 = g1 = g2 = g3 = g4 = g5 = 0.0
    for j in range(pk.shape[1]):
        nx, ny, nz = pk[i, j, 0], pk[i, j, 1], pk[i, j, 2]
        dx, dy, dz = pk[i, j, 3] - t0, pk[i, j, 4] - t1, pk[i, j, 5] - t2
        q0 = r00 * dx + r10 * dy + r20 * dz
        q1 = r01 * dx + r11 * dy + r21 * dz
        q2 = r02 * dx + r12 * dy + r22 * dz
        r = q0 * nx + q1 * ny + q2 * nz - pk[i, j, 6]
        m0 = q1 * nz - q2 * ny
        m1 = q2 * nx - q0 * nz
        m2 = q0 * ny - q1 * nx
        c00 += m0 * m0
        c10 += m1 * m0
        c11 += m1 * m1
        c20 += m2 * m0
        c21 += m2 * m1
        c22 += m2 * m2
        d00 += nx * m0
        d01 += nx * m1
        d02 += nx * m2
        d10 += ny * m0
        d11 += ny * m1
        d12 += ny * m2
        d20 += nz * m0
        d21 += nz * m1
        d22 += nz * m2
        g0 += m0 * r
        g1 += m1 * r
        g2 += m2 * r
        g3 += nx * r
        g4 += ny * r
        g5 += nz * r
    h[0, 0], h[1, 0], h[1, 1], h[2, 0], h[2, 1], h[2, 2] = c00, c10, c11, c20, c21, c22
    h[0, 1], h[0, 2], h[1, 2] = c10, c20, c21
    h[3, 0], h[3, 1], h[3, 2] = d00, d01, d02
    h[4, 0], h[4, 1], h[4, 2] = d10, d11, d12
    h[5, 0], h[5, 1], h[5, 2] = d20, d21, d22
    h[0, 3], h[1, 3], h[2, 3] = d00, d01, d02
    h[0, 4], h[1, 4], h[2, 4] = d10, d11, d12
    h[0, 5], h[1, 5], h[2, 5] = d20, d21, d22
    for a in range(3):
        for b in range(3):
            h[3 + a, 3 + b] = ep[i, a, b]
    g[0], g[1], g[2], g[3], g[4], g[5] = g0, g1, g2, g3, g4, g5


@_inline
def _body_gradient(pk: F64, i: int, rot: F64, t: F64, g: F64) -> None:
    """The gradient of :func:`_body_system` alone."""
    r00, r01, r02 = rot[0, 0], rot[0, 1], rot[0, 2]
    r10, r11, r12 = rot[1, 0], rot[1, 1], rot[1, 2]
    r20, r21, r22 = rot[2, 0], rot[2, 1], rot[2, 2]
    t0, t1, t2 = t[0], t[1], t[2]
    g0 = g1 = g2 = g3 = g4 = g5 = 0.0
    for j in range(pk.shape[1]):
        nx, ny, nz = pk[i, j, 0], pk[i, j, 1], pk[i, j, 2]
        dx, dy, dz = pk[i, j, 3] - t0, pk[i, j, 4] - t1, pk[i, j, 5] - t2
        q0 = r00 * dx + r10 * dy + r20 * dz
        q1 = r01 * dx + r11 * dy + r21 * dz
        q2 = r02 * dx + r12 * dy + r22 * dz
        r = q0 * nx + q1 * ny + q2 * nz - pk[i, j, 6]
        g0 += (q1 * nz - q2 * ny) * r
        g1 += (q2 * nx - q0 * nz) * r
        g2 += (q0 * ny - q1 * nx) * r
        g3 += nx * r
        g4 += ny * r
        g5 += nz * r
    g[0], g[1], g[2], g[3], g[4], g[5] = g0, g1, g2, g3, g4, g5


@_inline
def _factor(h: F64, low: F64) -> bool:
    """The lower Cholesky factor of 6×6 ``h`` into ``low``; True if singular (a pivot at
    or below ``_RTOL`` times the largest diagonal entry, taken as 1:
    :func:`~correct.solvers.surface_linalg.factor`)."""
    p = h.shape[0]
    scale = h[0, 0]
    for a in range(1, p):
        scale = max(scale, h[a, a])
    singular = not scale > 0.0
    limit = _RTOL * scale
    for j in range(p):
        d = h[j, j]
        for m in range(j):
            d -= low[j, m] * low[j, m]
        if not d > limit:
            singular = True
            d = 1.0
        ljj = math.sqrt(d)
        low[j, j] = ljj
        for a in range(j + 1, p):
            s = h[a, j]
            for m in range(j):
                s -= low[a, m] * low[j, m]
            low[a, j] = s / ljj
    return singular


@_inline
def _solve(low: F64, b: F64, x: F64) -> None:
    """``x`` with ``L Lᵀ x = b`` (``x`` may be ``b``)."""
    p = low.shape[0]
    for a in range(p):
        s = b[a]
        for m in range(a):
            s -= low[a, m] * x[m]
        x[a] = s / low[a, a]
    for a in range(p - 1, -1, -1):
        s = x[a]
        for m in range(a + 1, p):
            s -= low[m, a] * x[m]
        x[a] = s / low[a, a]


@_inline
def _to_step(d: F64, ca: float, rot: F64, axes: F64, step: F64, i: int) -> None:
    """The parameters' step of the body-frame one ``d = (ω, τ)`` into ``step[i]``
    (:func:`~correct.solvers.surface_model._to_step`; ``ca = cos A``)."""
    cb, sb, sa = axes[0, 0], axes[0, 2], axes[1, 1]
    wx, wy, wz = d[0], d[1], d[2]
    step[i, 0] = cb * wx + sb * wz
    dc = (cb * wz - sb * wx) / ca
    step[i, 1] = dc
    step[i, 2] = wy - sa * dc
    for a in range(3):
        step[i, 3 + a] = rot[a, 0] * d[3] + rot[a, 1] * d[4] + rot[a, 2] * d[5]


@_inline
def _param_gradient(g: F64, rot: F64, axes: F64, gp: F64) -> None:
    """The gradient in the parameters of the body-frame one
    (:func:`~correct.solvers.surface_model._gradient`): ``g_θ = F g_c``, ``g_t = R g_u``."""
    for a in range(3):
        gp[a] = axes[a, 0] * g[0] + axes[a, 1] * g[1] + axes[a, 2] * g[2]
        gp[3 + a] = rot[a, 0] * g[3] + rot[a, 1] * g[4] + rot[a, 2] * g[5]


@_inline
def _to_params(hb: F64, rot: F64, axes: F64, h: F64, tmp: F64) -> None:
    """:func:`~correct.solvers.surface_model._to_params` of one part: ``H_θθ = F C Fᵀ``,
    ``H_θt = F D Rᵀ``, ``H_tt = R E Rᵀ`` (``hb`` the body-frame matrix, ``tmp`` 3×3)."""
    for blk in range(3):  # (C, F, F), (D, F, R), (E, R, R)
        r0 = 0 if blk < 2 else 3
        c0 = 0 if blk == 0 else 3
        for a in range(3):
            for b in range(3):
                s = 0.0
                for m in range(3):
                    right = axes[b, m] if blk == 0 else rot[b, m]
                    s += hb[r0 + a, c0 + m] * right
                tmp[a, b] = s
        for a in range(3):
            for b in range(3):
                s = 0.0
                for m in range(3):
                    left = axes[a, m] if blk < 2 else rot[a, m]
                    s += left * tmp[m, b]
                h[r0 + a, c0 + b] = s
    for a in range(3):
        for b in range(3):
            h[3 + b, a] = h[a, 3 + b]


@_jit
def start_kernel(
    nom: F64,
    meas: F64,
    nrm: F64,
    w: F64,
    rank_tol: float,
    normal_min: float,
    pk: F64,
    ep: F64,
    wsum: F64,
    radius: F64,
    centre: F64,
    step: F64,
    singular: Bool,
    determined: Bool,
) -> int:
    """Per part, from the ``(n, k, 3)`` inputs (finite normals) and the ``(n, k)``
    weights: the packed contacts ``pk`` (``√w n``, ``m``, ``p · √w n``; ``n`` the unit
    normal) and ``E``; ``Σ w``, the contacts' RMS radius and centroid
    (:func:`~correct.solvers.surface_model._scale`); the identification of
    :func:`~correct.solvers.surface._all_determined` (the identity's system factored in
    identification order; the greedy pivots of the scaled ``E``) and the first step
    from the identity. Returns the number of normals of length ``normal_min`` or less
    (the caller raises)."""
    n, k = w.shape
    rot = np.eye(3)
    zero = np.zeros(3)
    hb = np.empty((6, 6))
    g = np.empty(6)
    ho = np.empty((6, 6))
    go = np.empty(6)
    low = np.empty((6, 6))
    d = np.empty(6)
    e = np.empty((3, 3))
    bad = 0
    for i in range(n):
        # ---- the packed contacts, E, Σ w and the contacts' centroid and RMS radius
        ws = c0 = c1 = c2 = sq = 0.0
        e00 = e10 = e11 = e20 = e21 = e22 = 0.0
        for j in range(k):
            x, y, z = nrm[i, j, 0], nrm[i, j, 1], nrm[i, j, 2]
            length = math.sqrt(x * x + y * y + z * z)
            if not length > normal_min:
                bad += 1
            wj = w[i, j]
            root = math.sqrt(wj)
            nx, ny, nz = root * (x / length), root * (y / length), root * (z / length)
            mx, my, mz = meas[i, j, 0], meas[i, j, 1], meas[i, j, 2]
            pk[i, j, 0], pk[i, j, 1], pk[i, j, 2] = nx, ny, nz
            pk[i, j, 3], pk[i, j, 4], pk[i, j, 5] = mx, my, mz
            pk[i, j, 6] = nom[i, j, 0] * nx + nom[i, j, 1] * ny + nom[i, j, 2] * nz
            e00 += nx * nx
            e10 += ny * nx
            e11 += ny * ny
            e20 += nz * nx
            e21 += nz * ny
            e22 += nz * nz
            ws += wj
            c0 += wj * mx
            c1 += wj * my
            c2 += wj * mz
            sq += wj * (mx * mx + my * my + mz * mz)
        ep[i, 0, 0], ep[i, 1, 1], ep[i, 2, 2] = e00, e11, e22
        ep[i, 1, 0], ep[i, 0, 1], ep[i, 2, 0] = e10, e10, e20
        ep[i, 0, 2], ep[i, 2, 1], ep[i, 1, 2] = e20, e21, e21
        wsum[i] = ws
        per = 1.0 / ws
        c0 *= per
        c1 *= per
        c2 *= per
        centre[i, 0], centre[i, 1], centre[i, 2] = c0, c1, c2
        rad = math.sqrt(max(sq * per - (c0 * c0 + c1 * c1 + c2 * c2), 0.0))
        radius[i] = rad
        # ---- the identity's system in identification order, factored
        _body_system(pk, ep, i, rot, zero, hb, g)
        for a in range(6):
            go[a] = g[_TO_ORDER[a]]
            for b in range(6):
                ho[a, b] = hb[_TO_ORDER[a], _TO_ORDER[b]]
        singular[i] = _factor(ho, low)
        inv = 1.0 / rad if rad > 0.0 else 1.0
        rs = inv * inv * per
        ok = True
        for j in range(3, 6):
            ok = ok and low[j, j] * low[j, j] * rs > rank_tol
        # ---- the greedy translation pivots of E per unit weight
        for a in range(3):
            for b in range(3):
                e[a, b] = ep[i, a, b] * per
        jj = 0
        p1 = e[0, 0]
        for a in (1, 2):
            if e[a, a] > p1:
                jj, p1 = a, e[a, a]
        ia = 1 if jj == 0 else 0
        ib = 1 if jj == 2 else 2
        f = 1.0 / (p1 if p1 > rank_tol else 1.0)
        e_aj, e_bj = e[ia, jj], e[ib, jj]
        s_aa = e[ia, ia] - e_aj * e_aj * f
        s_bb = e[ib, ib] - e_bj * e_bj * f
        s_ab = e[ia, ib] - e_aj * e_bj * f
        p2 = max(s_aa, s_bb)
        p3 = (s_aa * s_bb - s_ab * s_ab) / (p2 if p2 > rank_tol else 1.0)
        determined[i] = ok and p1 > rank_tol and p2 > rank_tol and p3 > rank_tol
        # ---- the first step (at the identity the body frame is the parameters')
        _solve(low, go, go)
        for a in range(6):
            d[_TO_ORDER[a]] = go[a]
        step[i, 0], step[i, 1], step[i, 2] = d[0], d[2], d[1]
        step[i, 3], step[i, 4], step[i, 5] = d[3], d[4], d[5]
    return bad


@_jit
def step_kernel(
    pk: F64,
    ep: F64,
    x: F64,
    params: bool,
    step: F64,
    singular: Bool,
    h_params: F64,
    low_params: F64,
) -> None:
    """The Gauss-Newton step at ``x`` ``(n, 6)`` of every part: solved in the body frame
    (:func:`~correct.solvers.surface_model._body_step`), or with ``params`` in the
    parameters, the normal matrix and its factor (lower triangles) then kept in
    ``h_params`` and ``low_params`` ``(n, 6, 6)`` for :func:`finish_kernel`."""
    n = x.shape[0]
    rot = np.empty((3, 3))
    axes = np.empty((3, 3))
    hb = np.empty((6, 6))
    h = np.empty((6, 6))
    g = np.empty(6)
    gp = np.empty(6)
    low = np.empty((6, 6))
    tmp = np.empty((3, 3))
    t = np.empty(3)
    for i in range(n):
        ca = _at(x, i, rot, axes, t)
        _body_system(pk, ep, i, rot, t, hb, g)
        if params:
            _to_params(hb, rot, axes, h, tmp)
            singular[i] = _factor(h, low)
            _param_gradient(g, rot, axes, gp)
            _solve(low, gp, gp)
            for a in range(6):
                step[i, a] = gp[a]
                for b in range(a + 1):
                    h_params[i, a, b] = h[a, b]
                    low_params[i, a, b] = low[a, b]
        else:
            singular[i] = _factor(hb, low)
            _solve(low, g, g)
            _to_step(g, ca, rot, axes, step, i)


@_inline
def _start_vector(h: F64) -> tuple[float, float, float, float, float, float]:
    """The column of ``h``'s largest diagonal entry (the first of equal ones)."""
    best = 0
    for a in range(1, 6):
        if h[a, a] > h[best, best]:
            best = a
    return h[0, best], h[1, best], h[2, best], h[3, best], h[4, best], h[5, best]


@_inline
def _condition(h: F64, g: F64, steps: int) -> float:
    """The product of the largest eigenvalues of the symmetric 6×6 ``h`` and ``g``
    (their lower triangles) by ``steps`` power iterations each, as
    :func:`~correct.solvers.surface_linalg.largest_eigenvalue` has them: from the
    column of the largest diagonal entry, the Rayleigh quotient at the end. The two
    iterations interleaved, the products unrolled (each is a chain of dependent steps)."""
    h00, h11, h22, h33, h44, h55 = h[0, 0], h[1, 1], h[2, 2], h[3, 3], h[4, 4], h[5, 5]
    h10, h20, h30, h40, h50 = h[1, 0], h[2, 0], h[3, 0], h[4, 0], h[5, 0]
    h21, h31, h41, h51 = h[2, 1], h[3, 1], h[4, 1], h[5, 1]
    h32, h42, h52, h43, h53, h54 = h[3, 2], h[4, 2], h[5, 2], h[4, 3], h[5, 3], h[5, 4]
    g00, g11, g22, g33, g44, g55 = g[0, 0], g[1, 1], g[2, 2], g[3, 3], g[4, 4], g[5, 5]
    g10, g20, g30, g40, g50 = g[1, 0], g[2, 0], g[3, 0], g[4, 0], g[5, 0]
    g21, g31, g41, g51 = g[2, 1], g[3, 1], g[4, 1], g[5, 1]
    g32, g42, g52, g43, g53, g54 = g[3, 2], g[4, 2], g[5, 2], g[4, 3], g[5, 3], g[5, 4]
    v0, v1, v2, v3, v4, v5 = _start_vector(h)
    u0, u1, u2, u3, u4, u5 = _start_vector(g)
    for it in range(steps + 1):
        w0 = h00 * v0 + h10 * v1 + h20 * v2 + h30 * v3 + h40 * v4 + h50 * v5
        w1 = h10 * v0 + h11 * v1 + h21 * v2 + h31 * v3 + h41 * v4 + h51 * v5
        w2 = h20 * v0 + h21 * v1 + h22 * v2 + h32 * v3 + h42 * v4 + h52 * v5
        w3 = h30 * v0 + h31 * v1 + h32 * v2 + h33 * v3 + h43 * v4 + h53 * v5
        w4 = h40 * v0 + h41 * v1 + h42 * v2 + h43 * v3 + h44 * v4 + h54 * v5
        w5 = h50 * v0 + h51 * v1 + h52 * v2 + h53 * v3 + h54 * v4 + h55 * v5
        z0 = g00 * u0 + g10 * u1 + g20 * u2 + g30 * u3 + g40 * u4 + g50 * u5
        z1 = g10 * u0 + g11 * u1 + g21 * u2 + g31 * u3 + g41 * u4 + g51 * u5
        z2 = g20 * u0 + g21 * u1 + g22 * u2 + g32 * u3 + g42 * u4 + g52 * u5
        z3 = g30 * u0 + g31 * u1 + g32 * u2 + g33 * u3 + g43 * u4 + g53 * u5
        z4 = g40 * u0 + g41 * u1 + g42 * u2 + g43 * u3 + g44 * u4 + g54 * u5
        z5 = g50 * u0 + g51 * u1 + g52 * u2 + g53 * u3 + g54 * u4 + g55 * u5
        if it == steps:
            lam_h = v0 * w0 + v1 * w1 + v2 * w2 + v3 * w3 + v4 * w4 + v5 * w5
            lam_g = u0 * z0 + u1 * z1 + u2 * z2 + u3 * z3 + u4 * z4 + u5 * z5
            return float(lam_h * lam_g)
        lam = math.sqrt(w0 * w0 + w1 * w1 + w2 * w2 + w3 * w3 + w4 * w4 + w5 * w5)
        mu = math.sqrt(z0 * z0 + z1 * z1 + z2 * z2 + z3 * z3 + z4 * z4 + z5 * z5)
        if not lam > 0.0:
            lam = 1.0
        if not mu > 0.0:
            mu = 1.0
        v0, v1, v2, v3, v4, v5 = w0 / lam, w1 / lam, w2 / lam, w3 / lam, w4 / lam, w5 / lam
        u0, u1, u2, u3, u4, u5 = z0 / mu, z1 / mu, z2 / mu, z3 / mu, z4 / mu, z5 / mu
    return 0.0  # not reached


@_jit
def finish_kernel(
    pk: F64,
    ep: F64,
    wsum: F64,
    radius: F64,
    centre: F64,
    x_eval: F64,
    x_new: F64,
    kept: bool,
    singular: Bool,
    h_params: F64,
    low_params: F64,
    step_atol: float,
    power_steps: int,
    x_fin: F64,
    converged: Bool,
    sigma: F64,
    condition: F64,
    rot_out: F64,
    quat: F64,
) -> None:
    """Per part: the normal matrix in the parameters at the last evaluation ``x_eval``
    and its factor (``kept``: :func:`step_kernel`'s, with its ``singular`` flags); the
    chord step at ``x_new`` (its gradient, that factor) to ``x_fin`` and whether it is
    below ``step_atol`` (relative); the sigmas from that factor's inverse (NaN if
    singular); the condition number of the centred, scaled matrix (inf if singular; the
    power iterations of :func:`~correct.solvers.surface._finish`); the rotation
    ``(n, 3, 3)`` and the quaternion (``w >= 0``) at ``x_fin``."""
    n = x_eval.shape[0]
    rot = np.empty((3, 3))
    axes = np.empty((3, 3))
    hb = np.empty((6, 6))
    h = np.empty((6, 6))
    g = np.empty(6)
    gp = np.empty(6)
    low = np.empty((6, 6))
    inv_l = np.empty((6, 6))
    cov = np.empty((6, 6))
    hs = np.empty((6, 6))
    inv_s = np.empty((6, 6))
    tmp = np.empty((3, 3))
    kk = np.empty((3, 3))
    htk = np.empty((3, 3))
    xx = np.empty((3, 3))
    t = np.empty(3)
    for i in range(n):
        # ---- the normal matrix at the last evaluation, in the parameters
        if kept:
            for a in range(6):
                for b in range(a + 1):
                    h[a, b] = h[b, a] = h_params[i, a, b]
                    low[a, b] = low_params[i, a, b]
            sing = singular[i]
        else:
            _at(x_eval, i, rot, axes, t)
            _body_system(pk, ep, i, rot, t, hb, g)
            _to_params(hb, rot, axes, h, tmp)
            sing = _factor(h, low)
        # ---- the chord step: the gradient at x_new in the parameters, that factor
        _at(x_new, i, rot, axes, t)
        _body_gradient(pk, i, rot, t, g)
        _param_gradient(g, rot, axes, gp)
        _solve(low, gp, gp)
        ok = True
        for a in range(6):
            xf = x_new[i, a] + gp[a]
            x_fin[i, a] = xf
            ok = ok and abs(gp[a]) <= step_atol * (abs(xf) + 1.0)
        converged[i] = ok
        # ---- the covariance (L Lᵀ)⁻¹ and the sigmas
        for a in range(6):
            r = 1.0 / low[a, a]
            inv_l[a, a] = r
            for b in range(a):
                s = 0.0
                for m in range(b, a):
                    s += low[a, m] * inv_l[m, b]
                inv_l[a, b] = -s * r
        for a in range(6):
            for b in range(a + 1):
                s = 0.0
                for m in range(a, 6):
                    s += inv_l[m, a] * inv_l[m, b]
                cov[a, b] = s
                cov[b, a] = s
        for a in range(6):
            sigma[i, a] = np.nan if sing else math.sqrt(max(cov[a, a], 0.0))
        # ---- at the solution: rotation, body axes, quaternion
        _at(x_fin, i, rot, axes, t)
        for a in range(3):
            for b in range(3):
                rot_out[i, a, b] = rot[a, b]
        ha, hc, hb_ = 0.5 * x_fin[i, 0], 0.5 * x_fin[i, 1], 0.5 * x_fin[i, 2]
        qca, qsa = math.cos(ha), math.sin(ha)
        qcc, qsc = math.cos(hc), math.sin(hc)
        qcb, qsb = math.cos(hb_), math.sin(hb_)
        w1, x1, y1, z1 = qcc * qca, qcc * qsa, qsc * qsa, qsc * qca
        qw = w1 * qcb - y1 * qsb
        sign = -1.0 if qw < 0.0 else 1.0
        quat[i, 0] = sign * qw
        quat[i, 1] = sign * (x1 * qcb - z1 * qsb)
        quat[i, 2] = sign * (w1 * qsb + y1 * qcb)
        quat[i, 3] = sign * (x1 * qsb + z1 * qcb)
        # ---- K[j, a] = (R (f_a × c))_j: the translations at the centroid
        cx, cy, cz = centre[i, 0], centre[i, 1], centre[i, 2]
        for a in range(3):
            fx, fy, fz = axes[a, 0], axes[a, 1], axes[a, 2]
            tmp[a, 0] = fy * cz - fz * cy
            tmp[a, 1] = fz * cx - fx * cz
            tmp[a, 2] = fx * cy - fy * cx
        for j in range(3):
            for a in range(3):
                kk[j, a] = rot[j, 0] * tmp[a, 0] + rot[j, 1] * tmp[a, 1] + rot[j, 2] * tmp[a, 2]
        inv = 1.0 / radius[i] if radius[i] > 0.0 else 1.0
        s_t = 1.0 / math.sqrt(wsum[i])
        s_rot = inv * s_t
        # ---- Tᵀ H T scaled (:func:`~correct.solvers.surface_linalg.congruent_fast`)
        for j in range(3):
            for a in range(3):
                htk[j, a] = h[3 + j, 3] * kk[0, a] + h[3 + j, 4] * kk[1, a] + h[3 + j, 5] * kk[2, a]
        for a in range(3):
            for b in range(3):
                xx[a, b] = kk[0, a] * h[3, b] + kk[1, a] * h[4, b] + kk[2, a] * h[5, b]
        ss = s_rot * s_rot
        for a in range(3):
            for b in range(a + 1):
                val = kk[0, a] * htk[0, b] + kk[1, a] * htk[1, b] + kk[2, a] * htk[2, b]
                val = (val - xx[a, b] - xx[b, a] + h[a, b]) * ss
                hs[a, b] = val
                hs[b, a] = val
        st_ = s_rot * s_t
        for j in range(3):
            for a in range(3):
                val = (h[3 + j, a] - htk[j, a]) * st_
                hs[3 + j, a] = val
                hs[a, 3 + j] = val
        tt = s_t * s_t
        for a in range(3):
            for b in range(3):
                hs[3 + a, 3 + b] = h[3 + a, 3 + b] * tt
        # ---- T C Tᵀ scaled back (:func:`~correct.solvers.surface_linalg.congruent_inverse_fast`)
        ir, it = 1.0 / s_rot, 1.0 / s_t
        for j in range(3):  # K C_θθ into htk, K C_θt into xx
            for b in range(3):
                htk[j, b] = kk[j, 0] * cov[0, b] + kk[j, 1] * cov[1, b] + kk[j, 2] * cov[2, b]
                xx[j, b] = (
                    kk[j, 0] * cov[0, 3 + b] + kk[j, 1] * cov[1, 3 + b] + kk[j, 2] * cov[2, 3 + b]
                )
        irr = ir * ir
        for a in range(3):
            for b in range(3):
                inv_s[a, b] = cov[a, b] * irr
        irt = ir * it
        for j in range(3):
            for a in range(3):
                val = (cov[3 + j, a] + htk[j, a]) * irt
                inv_s[3 + j, a] = val
                inv_s[a, 3 + j] = val
        itt = it * it
        for a in range(3):
            for b in range(a + 1):
                val = htk[a, 0] * kk[b, 0] + htk[a, 1] * kk[b, 1] + htk[a, 2] * kk[b, 2]
                val = (val + xx[a, b] + xx[b, a] + cov[3 + a, 3 + b]) * itt
                inv_s[3 + a, 3 + b] = val
                inv_s[3 + b, 3 + a] = val
        if sing:
            condition[i] = np.inf
        else:
            condition[i] = max(_condition(hs, inv_s, power_steps), 1.0)


@_jit
def residual_kernel(
    nom: F64,
    meas: F64,
    nrm: F64,
    rot: F64,
    x: F64,
    used: Bool,
    sig: F64,
    sigma_floor: float,
    fitted: F64,
    residual: F64,
    dist: F64,
    fit_rms: F64,
    fit_max: F64,
    chi: F64,
) -> None:
    """The residuals of surface points (:func:`~correct.solvers.surface._assemble`) at
    the rotations ``rot`` ``(n, 3, 3)`` and translations ``x[:, 3:]``: the signed
    distance of each measured point from its fitted face along ``R n``, the residual
    vector and the foot ``(n, k, 3)``; per part the RMS and largest distance and
    ``Σ (r / max(σ, floor))²`` over the used points (NaN for none)."""
    n, k = used.shape
    for i in range(n):
        r00, r01, r02 = rot[i, 0, 0], rot[i, 0, 1], rot[i, 0, 2]
        r10, r11, r12 = rot[i, 1, 0], rot[i, 1, 1], rot[i, 1, 2]
        r20, r21, r22 = rot[i, 2, 0], rot[i, 2, 1], rot[i, 2, 2]
        t0, t1, t2 = x[i, 3], x[i, 4], x[i, 5]
        r2 = c2 = 0.0
        top = -np.inf
        count = 0
        for j in range(k):
            p0, p1, p2 = nom[i, j, 0], nom[i, j, 1], nom[i, j, 2]
            x0, x1, x2 = nrm[i, j, 0], nrm[i, j, 1], nrm[i, j, 2]
            length = math.sqrt(x0 * x0 + x1 * x1 + x2 * x2)
            n0, n1, n2 = x0 / length, x1 / length, x2 / length
            m0, m1, m2 = meas[i, j, 0], meas[i, j, 1], meas[i, j, 2]
            e0 = m0 - (r00 * p0 + r01 * p1 + r02 * p2 + t0)
            e1 = m1 - (r10 * p0 + r11 * p1 + r12 * p2 + t1)
            e2 = m2 - (r20 * p0 + r21 * p1 + r22 * p2 + t2)
            u0 = r00 * n0 + r01 * n1 + r02 * n2
            u1 = r10 * n0 + r11 * n1 + r12 * n2
            u2 = r20 * n0 + r21 * n1 + r22 * n2
            d = e0 * u0 + e1 * u1 + e2 * u2
            dist[i, j] = d
            e0, e1, e2 = u0 * d, u1 * d, u2 * d
            residual[i, j, 0], residual[i, j, 1], residual[i, j, 2] = e0, e1, e2
            fitted[i, j, 0], fitted[i, j, 1], fitted[i, j, 2] = m0 - e0, m1 - e1, m2 - e2
            if used[i, j]:
                count += 1
                dd = d * d
                r2 += dd
                s = max(sig[i, j], sigma_floor)
                c2 += dd / (s * s)
                top = max(top, abs(d))
        fit_rms[i] = math.sqrt(r2 / count) if count else np.nan
        fit_max[i] = top if count else np.nan
        chi[i] = c2


@_jit
def advance_kernel(
    x: F64,
    step: F64,
    singular: Bool,
    radius: F64,
    near_atol: float,
    last_atol: float,
    x_new: F64,
    moved: F64,
    near: Bool,
    last: Bool,
) -> None:
    """``x_new = x + step`` (no step where singular), and per part what
    :func:`~correct.solvers.surface._free_fit` decides on: the step's size against the
    solution's scale (largest angle plus largest translation over the RMS radius) and
    whether every parameter's step is below ``near_atol`` and ``last_atol`` (relative:
    :func:`~correct.solvers.surface_model._converged` at ``x_new``)."""
    n = x.shape[0]
    for i in range(n):
        if singular[i]:
            for a in range(6):
                step[i, a] = 0.0
        rad = radius[i] if radius[i] > 0.0 else 1.0
        top_rot = top_t = 0.0
        is_near = is_last = True
        for a in range(6):
            s = step[i, a]
            xn = x[i, a] + s
            x_new[i, a] = xn
            size = abs(s)
            if a < 3:
                top_rot = max(top_rot, size)
            else:
                top_t = max(top_t, size)
            scale = abs(xn) + 1.0
            is_near = is_near and size <= near_atol * scale
            is_last = is_last and size <= last_atol * scale
        moved[i] = top_rot + top_t / rad
        near[i] = is_near
        last[i] = is_last
