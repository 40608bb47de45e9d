"""Stacked 3×3 / 6×6 plane algebra for :mod:`correct.solvers.surface`.

Planes as in :mod:`correct.linalg` (batch axis last). A 3×3 product here is three
multiplies and two adds of whole ``(3, 3, n)`` stacks instead of 45 operations on
``(n,)`` vectors, in the same order per entry (the same numbers as
:func:`~correct.solvers.fit._matmul`); the congruences and the power iteration of the
condition estimate are written the same way.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from correct.solvers.fit import F64, Bool, rot_from_trig, trig

# Rotations in the order they are kept (the contract holds B first, then A, then C).
KEEP_ROTATIONS = (1, 0, 2)
POWER_STEPS = 4


def mm(a: F64, b: F64) -> F64:
    """``a @ b`` of ``(3, 3, n)`` planes (``a`` may have any number of rows)."""
    out: F64 = a[:, 0, None] * b[0][None]
    out += a[:, 1, None] * b[1][None]
    out += a[:, 2, None] * b[2][None]
    return out


def mm_t(a: F64, b: F64) -> F64:
    """``a @ bᵀ`` of ``(3, 3, n)`` planes."""
    out: F64 = a[:, 0, None] * b[:, 0][None]
    out += a[:, 1, None] * b[:, 1][None]
    out += a[:, 2, None] * b[:, 2][None]
    return out


def small_trig(angles: F64) -> tuple[F64, F64, F64, F64, F64, F64]:
    """:func:`~correct.solvers.fit.trig` (``cos A, sin A, cos C, sin C, cos B, sin B``);
    when every angle is below 1 rad the cosines are ``√(1 - sin²)`` (within an ulp of
    ``cos``, a third of the price)."""
    if not float(np.max(np.abs(angles), initial=0.0)) < 1.0:  # NaN too
        return trig(angles)
    s = np.sin(angles)
    c = np.sqrt(1.0 - s * s)
    return c[0], s[0], c[1], s[1], c[2], s[2]


def quat_from_trig(tr: tuple[F64, F64, F64, F64, F64, F64]) -> F64 | None:
    """:func:`~correct.solvers.fit._quat_planes` from :func:`small_trig`'s sines and
    cosines (half angles ``cos = √((1 + cos θ) / 2)``, ``sin = sin θ / (2 cos)``), None
    unless every cosine is above 1/2 (the half-angle cosine then well away from 0)."""
    ca, sa, cc, sc, cb, sb = tr
    if not bool(np.all((ca > 0.5) & (cc > 0.5) & (cb > 0.5))):
        return None
    half = []
    for c, s in ((ca, sa), (cc, sc), (cb, sb)):
        ch = np.sqrt(0.5 + 0.5 * c)
        half.append((ch, s / (ch + ch)))
    (ca, sa), (cc, sc), (cb, sb) = half
    w1, x1, y1, z1 = cc * ca, cc * sa, sc * sa, sc * ca
    q = np.stack([w1 * cb - y1 * sb, x1 * cb - z1 * sb, w1 * sb + y1 * cb, x1 * sb + z1 * cb])
    out: F64 = np.where(q[0] < 0.0, -q, q)
    return out


def rot_axes(angles: F64) -> tuple[F64, F64]:
    """``R = Rz(C) · Rx(A) · Ry(B)`` ``(3, 3, n)`` and the body axes ``F`` ``(3, 3, n)``
    (row ``a``: ``f_a`` with ``∂R/∂θ_a = R [f_a]×``) of ``(3, n)`` angles ``(A, C, B)``;
    the numbers of :func:`~correct.solvers.fit._rot_planes` and
    :func:`~correct.solvers.uncertainty._body_axes`, sharing their sines and cosines."""
    r, f, _ = rot_axes_trig(angles)
    return r, f


def rot_axes_trig(angles: F64) -> tuple[F64, F64, tuple[F64, F64, F64, F64, F64, F64]]:
    """:func:`rot_axes` and the sines and cosines (:func:`small_trig`) they came from."""
    tr = small_trig(angles)
    ca, sa, cc, sc, cb, sb = tr
    r = rot_from_trig(ca, sa, cc, sc, cb, sb)
    f = np.zeros((3, 3, angles.shape[1]))
    f[0, 0], f[0, 2] = cb, sb
    f[1, 0], f[1, 1], f[1, 2] = -ca * sb, sa, ca * cb
    f[2, 1] = 1.0
    return r, f, tr


def centring(rot: F64, axes: F64, centre: F64, solved: Bool) -> F64:
    """``K`` ``(3, 3, n)``, ``K[j, a] = (R (f_a × c))_j`` (0 where ``t_j`` or ``θ_a`` is
    held): with the solved translations taken at ``centre`` (``t' = t + R c``),
    ``dt_j = dt'_j - Σ_a K[j, a] dθ_a``."""
    c = centre
    cross = np.stack(
        [
            axes[:, 1] * c[2] - axes[:, 2] * c[1],
            axes[:, 2] * c[0] - axes[:, 0] * c[2],
            axes[:, 0] * c[1] - axes[:, 1] * c[0],
        ],
        axis=1,
    )  # fmt: skip  (a, component)
    k = mm_t(rot, cross)
    out: F64 = np.where(solved[3:, None, :] & solved[None, :3, :], k, 0.0)
    return out


def factor(a: F64, rtol: float = 1e-13) -> tuple[F64, Bool]:
    """The Cholesky factor of ``H`` (lower triangle of ``a[:p]``, ``p = a.shape[1]``) by
    columns, and the ``(n,)`` singular flags; rows of ``a`` past ``p`` are carried along
    (their row of the factor: ``L⁻¹`` times them, the forward substitution). The pivot
    test of :func:`~correct.linalg.cholesky_planes` (a pivot at or below ``rtol`` times
    the largest diagonal entry: singular, its pivot taken as 1). ``a`` is not modified;
    the factor's upper triangle is unset."""
    p = a.shape[1]
    low = np.empty_like(a)
    scale = a[0, 0].copy()
    for i in range(1, p):
        np.maximum(scale, a[i, i], out=scale)
    singular = ~(scale > 0.0)
    limit = rtol * scale
    for j in range(p):
        d = a[j, j] - np.einsum("kn,kn->n", low[j, :j], low[j, :j]) if j else a[j, j]
        bad = ~(d > limit)
        ljj = low[j, j]
        if bad.any():
            singular |= bad
            np.sqrt(np.where(bad, 1.0, d), out=ljj)
        else:
            np.sqrt(d, out=ljj)
        col = low[j + 1 :, j]
        if j:
            np.subtract(a[j + 1 :, j], np.einsum("ikn,kn->in", low[j + 1 :, :j], low[j, :j]),
                        out=col)  # fmt: skip
        else:
            col[...] = a[j + 1 :, j]
        col *= 1.0 / ljj
    return low, singular


def back_substitute(low: F64, y: F64) -> F64:
    """``x`` with ``Lᵀ x = y`` for the factor of :func:`factor` (``y`` ``(p, n)``)."""
    p = low.shape[1]
    x = np.empty_like(y)
    for i in reversed(range(p)):
        if i + 1 < p:
            acc = y[i] - np.einsum("kn,kn->n", low[i + 1 : p, i], x[i + 1 :])
            np.divide(acc, low[i, i], out=x[i])
        else:
            np.divide(y[i], low[i, i], out=x[i])
    return x


def solve_augmented(a: F64, rtol: float = 1e-13) -> tuple[F64, Bool]:
    """``x`` ``(p, n)`` with ``H x = g`` and the ``(n,)`` singular flags, from ``a``
    ``(p + 1, p, n)``: ``H``'s lower triangle in rows ``0..p-1``, ``gᵀ`` in row ``p``.

    The Cholesky factor of the augmented matrix ``[[H, g], [gᵀ, ·]]`` (:func:`factor`):
    its last row is ``L⁻¹ g``, so the forward substitution comes with the factor; then
    the back substitution. ``a`` is not modified.
    """
    low, singular = factor(a, rtol)
    return back_substitute(low, low[-1]), singular


def solve_factored(low: F64, b: F64) -> F64:
    """``x`` with ``L Lᵀ x = b`` for the ``(p, p, n)`` factor of :func:`factor`."""
    p = low.shape[0]
    y = np.empty_like(b)
    for i in range(p):
        acc = b[i] - np.einsum("kn,kn->n", low[i, :i], y[:i]) if i else b[i]
        np.divide(acc, low[i, i], out=y[i])
    return back_substitute(low, y)


def inverse(low: F64) -> F64:
    """``(L Lᵀ)⁻¹`` ``(p, p, n)`` from the factor of :func:`factor`: ``L⁻¹`` by rows
    (one contraction per row), then each row of ``L⁻ᵀ L⁻¹``'s lower triangle as one
    contraction."""
    p = low.shape[0]
    inv_l = np.zeros_like(low)  # L⁻¹, lower triangular
    for i in range(p):
        r = 1.0 / low[i, i]
        inv_l[i, i] = r
        if i:
            # (L⁻¹)_ij = -(Σ_{j<=k<i} L_ik (L⁻¹)_kj) / L_ii, j < i
            acc = np.einsum("kn,kjn->jn", low[i, :i], inv_l[:i, :i])
            np.multiply(acc, -r, out=inv_l[i, :i])
    out = np.empty_like(low)
    for i in range(p):
        # (L⁻ᵀ L⁻¹)_ij = Σ_{k>=i} (L⁻¹)_ki (L⁻¹)_kj, j <= i
        np.einsum("kn,kjn->jn", inv_l[i:, i], inv_l[i:, : i + 1], out=out[i, : i + 1])
        out[: i + 1, i] = out[i, : i + 1]
    return out


def congruent_fast(h: F64, k: F64, s_rot: F64, s_t: F64) -> F64:
    """``Tᵀ h T`` with ``T = [[I, 0], [-K, I]]`` (:func:`centring`), then scaled per block
    (``s_i s_j (·)_ij``, ``s`` is ``s_rot`` for the angles and ``s_t`` for the translations,
    as :func:`~correct.solvers.surface._scales` has it): four stacked 3×3 products, written
    scaled into one ``(6, 6, n)``."""
    h_aa, h_ta, h_tt = h[:3, :3], h[3:, :3], h[3:, 3:]
    kt = k.transpose(1, 0, 2)
    htk = mm(h_tt, k)  # (H_tt K)[j, a]
    x = mm(kt, h_ta)  # (Kᵀ H_tθ)[a, b]; H_θt K is its transpose
    v = mm(kt, htk)  # Kᵀ H_tt K
    v -= x
    v -= x.transpose(1, 0, 2)
    v += h_aa
    out = np.empty_like(h)
    ss = s_rot * s_rot
    for a in range(3):
        for b in range(a + 1):
            np.multiply(v[a, b], ss, out=out[a, b])
            out[b, a] = out[a, b]
    ta = h_ta - htk  # (H_tθ - H_tt K)[j, a]
    ta *= s_rot * s_t
    out[3:, :3] = ta
    out[:3, 3:] = ta.transpose(1, 0, 2)
    np.multiply(h_tt, s_t * s_t, out=out[3:, 3:])
    return out


def congruent_inverse_fast(c: F64, k: F64, s_rot: F64, s_t: F64) -> F64:
    """``T c Tᵀ`` with ``T = [[I, 0], [K, I]]`` (the inverse of :func:`congruent_fast`'s),
    then scaled per block (``s_rot``, ``s_t`` the reciprocals of :func:`congruent_fast`'s)."""
    c_aa, c_at, c_ta, c_tt = c[:3, :3], c[:3, 3:], c[3:, :3], c[3:, 3:]
    kc = mm(k, c_aa)  # (K C_θθ)[j, b]
    y = mm(k, c_at)  # K C_θt; C_tθ Kᵀ is its transpose
    v = mm_t(kc, k)  # K C_θθ Kᵀ
    v += y
    v += y.transpose(1, 0, 2)
    v += c_tt
    out = np.empty_like(c)
    np.multiply(c_aa, s_rot * s_rot, out=out[:3, :3])
    ta = c_ta + kc
    ta *= s_rot * s_t
    out[3:, :3] = ta
    out[:3, 3:] = ta.transpose(1, 0, 2)
    ss = s_t * s_t
    for a in range(3):
        for b in range(a + 1):
            np.multiply(v[a, b], ss, out=out[3 + a, 3 + b])
            out[3 + b, 3 + a] = out[3 + a, 3 + b]
    return out


def eliminate(s: F64, j: int, take: Bool, rest: list[int]) -> None:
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


def identify(hs: F64, candidates: Bool, rank_tol: float) -> Bool:
    """``(6, n)`` the parameters the features determine, among ``candidates`` (module
    :mod:`~correct.solvers.surface` docstring: translations first, pivoting, then
    ``C, A, B``)."""
    s = hs.copy()
    n = s.shape[2]
    chosen = np.zeros_like(candidates)
    for _ in range(3):
        diag = np.where(candidates[3:] & ~chosen[3:], np.einsum("iin->in", s[3:, 3:]), -np.inf)
        best = argmax0(diag)
        take = np.max(diag, axis=0) > rank_tol
        if not take.any():
            break
        chosen[3:] |= take & (best == np.arange(3)[:, None])
        # One Schur-complement step on each part's pivot column (none where not taken):
        # s_ab -= (s_aj / s_jj) s_jb, the order of :func:`eliminate`'s operations.
        col = column(s, best + 3)  # s[:, j]
        piv = col.reshape(-1)[(best + 3) * n + np.arange(n)]
        f = np.where(take, 1.0 / np.where(take, piv, 1.0), 0.0)
        s -= (col * f)[:, None, :] * col[None, :, :]
    order = list(KEEP_ROTATIONS)
    for pos, j in enumerate(order):
        take = candidates[j] & (s[j, j] > rank_tol)
        chosen[j] = take
        eliminate(s, j, take, order[pos + 1 :])
    return chosen


def largest_eigenvalue(h: F64, keep: Bool) -> F64:
    """Power iteration for the largest eigenvalue of ``h`` on the ``keep`` coordinates."""
    # Start from the column of the largest diagonal entry (its eigenvector's direction
    # dominates there), a few steps then suffice.
    every = bool(keep.all())
    diag = np.einsum("iin->in", h)
    v = column(h, argmax0(diag if every else np.where(keep, diag, -np.inf)))
    if not every:
        v = np.where(keep, v, 0.0)
    for _ in range(POWER_STEPS):
        hv = np.einsum("ijn,jn->in", h, v)
        lam = np.sqrt(np.einsum("in,in->n", hv, hv))
        lam[~(lam > 0.0)] = 1.0
        v = np.divide(hv, lam, out=hv)
    hv = np.einsum("ijn,jn->in", h, v)
    return np.asarray(np.einsum("in,in->n", v, hv))


def argmax0(d: F64) -> npt.NDArray[np.intp]:
    """``np.argmax(d, axis=0)`` of ``(p, n)`` planes (the first of equal maxima), by the
    maximum and comparisons: numpy's reduction over a short leading axis is slow."""
    top = np.max(d, axis=0)
    if not bool(np.isfinite(top).all()):
        out: npt.NDArray[np.intp] = np.argmax(d, axis=0)
        return out
    idx = np.full(d.shape[1], d.shape[0] - 1, dtype=np.intp)
    for j in range(d.shape[0] - 2, -1, -1):
        idx[d[j] == top] = j
    return idx


def column(h: F64, col: npt.NDArray[np.intp]) -> F64:
    """``h[:, col[i], i]`` of ``(p, q, n)`` planes, as ``(p, n)``: one flat gather
    (``take_along_axis`` builds broadcast index arrays, 6× slower)."""
    n = h.shape[2]
    out: F64 = np.ascontiguousarray(h).reshape(h.shape[0], -1)[:, col * n + np.arange(n)]
    return out
