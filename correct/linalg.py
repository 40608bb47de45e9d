"""Closed-form batched linear algebra for the solvers' hot paths.

LAPACK's batched ``eigh`` / ``svd`` / ``inv`` cost microseconds per tiny matrix, which
caps a solver at a few hundred thousand parts per second. The 3×3 and 4×4 problems of
a rigid fit have closed forms; written as elementwise numpy over the batch they run at
tens of millions of matrices per second.

Layout: matrices are *planes*, shape ``(r, c, n)`` with the batch axis last, so that
every entry ``m[i, j]`` is one contiguous vector (writing entries of an ``(n, 3, 3)``
array is a strided store per entry, several times slower). Nothing here mutates its
inputs.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

__all__ = [
    "cholesky_inverse",
    "cholesky_planes",
    "cholesky_solve",
    "horn_quaternion",
    "inverse_small_spd",
    "largest_eigenvalue_sym3",
    "sym2_eigenvalues",
]

F64 = npt.NDArray[np.float64]
Bool = npt.NDArray[np.bool_]

# Newton on the characteristic quartic stops at this relative step, or where the steps
# no longer shrink once below _NEWTON_FLOOR (the rounding floor: a few parts of a batch
# otherwise alternate between two neighbouring doubles until _NEWTON_MAX).
_NEWTON_RTOL = 1e-15
_NEWTON_FLOOR = 1e-13
_NEWTON_MAX = 60


def largest_eigenvalue_sym3(m: F64) -> F64:
    """``(n,)`` largest eigenvalue of symmetric planes ``(3, 3, n)`` (trigonometric method).

    Smith (1961): with ``q = tr/3``, ``p² = |M - qI|²_F / 6`` and ``r = det((M - qI)/p)/2``,
    the eigenvalues are ``q + 2p cos(arccos(r)/3 + 2πj/3)``. The largest (``j = 0``) is
    insensitive to the rounding of ``r`` even when the other two coincide, which is
    exactly the case (a line of points) the callers must resolve; the smaller ones are
    not computed here because they are not (their error grows like ``p·sqrt(eps)``).
    """
    a00, a11, a22 = m[0, 0], m[1, 1], m[2, 2]
    a01, a02, a12 = m[0, 1], m[0, 2], m[1, 2]
    q = (a00 + a11 + a22) / 3.0
    b00, b11, b22 = a00 - q, a11 - q, a22 - q
    p2 = (b00 * b00 + b11 * b11 + b22 * b22 + 2.0 * (a01 * a01 + a02 * a02 + a12 * a12)) / 6.0
    p = np.sqrt(p2)
    det_b = (
        b00 * (b11 * b22 - a12 * a12)
        - a01 * (a01 * b22 - a12 * a02)
        + a02 * (a01 * a12 - b11 * a02)
    )
    with np.errstate(invalid="ignore", divide="ignore"):
        r = np.where(p > 0.0, det_b / (2.0 * p * p2), 0.0)
    phi = np.arccos(np.clip(r, -1.0, 1.0)) / 3.0
    out: F64 = q + 2.0 * p * np.cos(phi)
    return out


def sym2_eigenvalues(a: F64, b: F64, d: F64) -> tuple[F64, F64]:
    """``(smallest, largest)`` eigenvalues of ``[[a, b], [b, d]]`` (elementwise)."""
    mean = 0.5 * (a + d)
    rad = np.hypot(0.5 * (a - d), b)
    return mean - rad, mean + rad


def inverse_small_spd(g: F64, rtol: float = 1e-12) -> tuple[F64, Bool]:
    """Inverse of symmetric positive semi-definite planes ``(s, s, n)``, ``s <= 3``.

    By cofactors.

    Returns the inverse and a ``(n,)`` flag of matrices that are singular to ``rtol``
    (determinant at most ``rtol^(s-1)``-relative to ``(tr/s)^s``, or a non-positive
    diagonal); their inverse is NaN.
    """
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        return _inverse_small_spd(g, rtol)


def _inverse_small_spd(g: F64, rtol: float) -> tuple[F64, Bool]:
    s, _, n = g.shape
    out = np.full_like(g, np.nan)
    if s == 0:
        return out, np.zeros(n, dtype=bool)
    scale = np.trace(g) / s
    if s == 1:
        det = g[0, 0]
        singular = ~(det > 0.0)
        with np.errstate(divide="ignore", invalid="ignore"):
            out[0, 0] = 1.0 / det
    elif s == 2:
        a, b, d = g[0, 0], g[0, 1], g[1, 1]
        det = a * d - b * b
        singular = ~(det > rtol * scale * scale)
        with np.errstate(divide="ignore", invalid="ignore"):
            inv_det = 1.0 / det
        out[0, 0] = d * inv_det
        out[1, 1] = a * inv_det
        out[0, 1] = out[1, 0] = -b * inv_det
    elif s == 3:
        a, b, c = g[0, 0], g[0, 1], g[0, 2]
        d, e, f = g[1, 1], g[1, 2], g[2, 2]
        c00 = d * f - e * e
        c01 = c * e - b * f
        c02 = b * e - c * d
        det = a * c00 + b * c01 + c * c02
        singular = ~(det > rtol * rtol * scale**3)
        with np.errstate(divide="ignore", invalid="ignore"):
            inv_det = 1.0 / det
        out[0, 0] = c00 * inv_det
        out[1, 1] = (a * f - c * c) * inv_det
        out[2, 2] = (a * d - b * b) * inv_det
        out[0, 1] = out[1, 0] = c01 * inv_det
        out[0, 2] = out[2, 0] = c02 * inv_det
        out[1, 2] = out[2, 1] = (b * c - a * e) * inv_det
    else:  # pragma: no cover - the solvers never ask for more
        raise ValueError(f"inverse_small_spd: s <= 3 expected, received {s}")
    singular |= ~np.isfinite(det) | ~(scale > 0.0)
    out[:, :, singular] = np.nan
    return out, singular


def horn_quaternion(s: F64, e0: F64) -> F64:
    """``(4, n)`` unit quaternion ``wxyz`` of the rotation ``R`` maximising ``Σ w b·R a``.

    ``S = Σ w a bᵀ`` (planes ``(3, 3, n)``, centred points ``a`` to be rotated onto ``b``) and
    ``e0 = Σ w (|a|² + |b|²) / 2``, an upper bound of the answer's eigenvalue.

    Horn (1987): the quaternion is the eigenvector of the largest eigenvalue of the
    traceless symmetric 4×4 ``N(S)``. As in Theobald's QCP (2005), that eigenvalue is
    found by Newton's method on the characteristic quartic
    ``λ⁴ + c2 λ² + c1 λ + c0`` from ``e0`` (above the largest root, where the quartic is
    convex, so the iteration decreases monotonically onto it), and the eigenvector is
    a column of ``adj(N - λI)`` — rank one, ``∝ v vᵀ`` — the one with the largest
    diagonal entry. Unlike an SVD this never yields a reflection.
    """
    sxx, sxy, sxz = s[0, 0], s[0, 1], s[0, 2]
    syx, syy, syz = s[1, 0], s[1, 1], s[1, 2]
    szx, szy, szz = s[2, 0], s[2, 1], s[2, 2]
    n00 = sxx + syy + szz
    n01 = syz - szy
    n02 = szx - sxz
    n03 = sxy - syx
    n11 = sxx - syy - szz
    n12 = sxy + syx
    n13 = szx + sxz
    n22 = -sxx + syy - szz
    n23 = syz + szy
    n33 = -sxx - syy + szz
    c2 = -2.0 * (
        sxx * sxx + sxy * sxy + sxz * sxz + syx * syx + syy * syy + syz * syz
        + szx * szx + szy * szy + szz * szz
    )  # fmt: skip
    det_s = (
        sxx * (syy * szz - syz * szy)
        - sxy * (syx * szz - syz * szx)
        + sxz * (syx * szy - syy * szx)
    )
    c1 = -8.0 * det_s
    c0 = _det4_sym(n00, n01, n02, n03, n11, n12, n13, n22, n23, n33)
    lam = e0.astype(np.float64, copy=True)
    prev = np.full_like(lam, np.inf)
    done = np.zeros(lam.shape, dtype=bool)
    for _ in range(_NEWTON_MAX):
        l2 = lam * lam
        p = (l2 + c2) * l2 + c1 * lam + c0
        dp = (4.0 * l2 + 2.0 * c2) * lam + c1
        step = np.where(dp > 0.0, p / np.where(dp > 0.0, dp, 1.0), 0.0)
        step[done] = 0.0
        lam -= step
        size = np.abs(step)
        scale = np.abs(lam)
        # Converged, or at the rounding floor (in exact arithmetic the steps from above
        # the root shrink monotonically); such a part is left where it is.
        done |= (size <= _NEWTON_RTOL * scale) | ((size >= prev) & (size <= _NEWTON_FLOOR * scale))
        if np.all(done):
            break
        prev = size
    m = (n00 - lam, n01, n02, n03, n11 - lam, n12, n13, n22 - lam, n23, n33 - lam)
    # Column 0 of adj(N - λI) is c·v_0·v, so |adj_00| / |column| = |v_0| = |w|: it is
    # accurate whenever the rotation is not near 180° (|w| >= 1/2: angle <= 120°),
    # always the case for pose offsets. Other parts use the column with the largest
    # diagonal entry of the full adjugate.
    q = _adj4_sym_column0(*m)
    norm = np.sqrt(np.sum(q * q, axis=0))
    with np.errstate(invalid="ignore", divide="ignore"):
        weak = ~(np.abs(q[0]) >= 0.5 * norm) | ~(norm > 0.0)
    if np.any(weak):
        idx = np.flatnonzero(weak)
        adj = _adj4_sym(*(x[idx] for x in m))  # (4, 4, n_weak)
        diag = np.abs(np.stack([adj[i, i] for i in range(4)]))
        col = np.argmax(diag, axis=0)
        q[:, idx] = np.take_along_axis(adj, col[None, None, :], axis=1)[:, 0, :]
        norm[idx] = np.sqrt(np.sum(q[:, idx] ** 2, axis=0))
    good = np.isfinite(norm) & (norm > 0.0)
    identity = np.array([1.0, 0.0, 0.0, 0.0])[:, None]
    q = np.where(good, q / np.where(good, norm, 1.0), identity)
    out: F64 = np.where(q[0] < 0.0, -q, q)
    return out


def _adj4_sym_column0(
    a00: F64, a01: F64, a02: F64, a03: F64, a11: F64, a12: F64, a13: F64, a22: F64,
    a23: F64, a33: F64,
) -> F64:  # fmt: skip
    """``(4, n)`` column 0 of the adjugate of a symmetric 4×4 (as :func:`_adj4_sym`)."""
    c5 = a22 * a33 - a23 * a23
    c4 = a12 * a33 - a13 * a23
    c3 = a12 * a23 - a13 * a22
    c2 = a02 * a33 - a03 * a23
    c1 = a02 * a23 - a03 * a22
    c0 = a02 * a13 - a03 * a12
    return np.stack(
        [
            a11 * c5 - a12 * c4 + a13 * c3,
            -a01 * c5 + a12 * c2 - a13 * c1,
            a01 * c4 - a11 * c2 + a13 * c0,
            -a01 * c3 + a11 * c1 - a12 * c0,
        ]
    )


def _det4_sym(
    a00: F64, a01: F64, a02: F64, a03: F64, a11: F64, a12: F64, a13: F64, a22: F64,
    a23: F64, a33: F64,
) -> F64:  # fmt: skip
    """Determinant of a symmetric 4×4 by 2×2 minors of rows (0, 1) and (2, 3)."""
    s0 = a00 * a11 - a01 * a01
    s1 = a00 * a12 - a01 * a02
    s2 = a00 * a13 - a01 * a03
    s3 = a01 * a12 - a11 * a02
    s4 = a01 * a13 - a11 * a03
    s5 = a02 * a13 - a12 * a03
    c5 = a22 * a33 - a23 * a23
    c4 = a12 * a33 - a13 * a23
    c3 = a12 * a23 - a13 * a22
    c2 = a02 * a33 - a03 * a23
    c1 = a02 * a23 - a03 * a22
    c0 = a02 * a13 - a03 * a12
    out: F64 = s0 * c5 - s1 * c4 + s2 * c3 + s3 * c2 - s4 * c1 + s5 * c0
    return out


def _adj4_sym(
    a00: F64, a01: F64, a02: F64, a03: F64, a11: F64, a12: F64, a13: F64, a22: F64,
    a23: F64, a33: F64,
) -> F64:  # fmt: skip
    """``(4, 4, n)`` adjugate of a symmetric 4×4 (Laplace expansion by 2×2 minors)."""
    a10, a20, a30, a21, a31, a32 = a01, a02, a03, a12, a13, a23
    s0 = a00 * a11 - a10 * a01
    s1 = a00 * a12 - a10 * a02
    s2 = a00 * a13 - a10 * a03
    s3 = a01 * a12 - a11 * a02
    s4 = a01 * a13 - a11 * a03
    s5 = a02 * a13 - a12 * a03
    c5 = a22 * a33 - a32 * a23
    c4 = a21 * a33 - a31 * a23
    c3 = a21 * a32 - a31 * a22
    c2 = a20 * a33 - a30 * a23
    c1 = a20 * a32 - a30 * a22
    c0 = a20 * a31 - a30 * a21
    rows = [
        [a11 * c5 - a12 * c4 + a13 * c3, -a01 * c5 + a02 * c4 - a03 * c3,
         a31 * s5 - a32 * s4 + a33 * s3, -a21 * s5 + a22 * s4 - a23 * s3],
        [-a10 * c5 + a12 * c2 - a13 * c1, a00 * c5 - a02 * c2 + a03 * c1,
         -a30 * s5 + a32 * s2 - a33 * s1, a20 * s5 - a22 * s2 + a23 * s1],
        [a10 * c4 - a11 * c2 + a13 * c0, -a00 * c4 + a01 * c2 - a03 * c0,
         a30 * s4 - a31 * s2 + a33 * s0, -a20 * s4 + a21 * s2 - a23 * s0],
        [-a10 * c3 + a11 * c1 - a12 * c0, a00 * c3 - a01 * c1 + a02 * c0,
         -a30 * s3 + a31 * s1 - a32 * s0, a20 * s3 - a21 * s1 + a22 * s0],
    ]  # fmt: skip
    out = np.empty((4, 4, a00.shape[0]))
    for i, row in enumerate(rows):
        for j, value in enumerate(row):
            out[i, j] = value
    return out


# --------------------------------------------------------------------------- p × p SPD


def cholesky_planes(h: F64, rtol: float = 1e-13) -> tuple[F64, Bool]:
    """Lower Cholesky factor of symmetric positive definite planes ``(p, p, n)``.

    An unrolled Cholesky–Banachiewicz over the entries (``p`` up to 6 here), each step
    one vector operation over the batch: LAPACK's batched ``cholesky`` costs about 0.5 µs
    per 6×6 matrix, this a few tens of nanoseconds. A pivot at most ``rtol`` times the
    largest diagonal entry (or not finite) flags the matrix as singular; its factor is
    then that of the matrix with the pivot replaced by 1 (finite, not meaningful).
    """
    p, _, n = h.shape
    low = np.zeros_like(h)
    scale = np.max(np.stack([h[i, i] for i in range(p)]), axis=0) if p else np.ones(n)
    singular = ~(scale > 0.0)
    inv = np.empty((p, n))
    for j in range(p):
        d = h[j, j].copy()
        for k in range(j):
            d -= low[j, k] * low[j, k]
        bad = ~(d > rtol * scale)
        singular |= bad
        ljj = np.sqrt(np.where(bad, 1.0, d))
        low[j, j] = ljj
        inv[j] = 1.0 / ljj
        for i in range(j + 1, p):
            acc = h[i, j].copy()
            for k in range(j):
                acc -= low[i, k] * low[j, k]
            low[i, j] = acc * inv[j]
    return low, singular


def cholesky_solve(low: F64, b: F64) -> F64:
    """``x`` with ``L Lᵀ x = b`` for planes ``L`` ``(p, p, n)`` and ``b`` ``(p, n)``."""
    p = low.shape[0]
    y = np.empty_like(b)
    for i in range(p):
        acc = b[i].copy()
        for k in range(i):
            acc -= low[i, k] * y[k]
        y[i] = acc / low[i, i]
    x = np.empty_like(b)
    for i in reversed(range(p)):
        acc = y[i].copy()
        for k in range(i + 1, p):
            acc -= low[k, i] * x[k]
        x[i] = acc / low[i, i]
    return x


def cholesky_inverse(low: F64) -> F64:
    """``(L Lᵀ)⁻¹`` as planes ``(p, p, n)`` from the factor ``L``."""
    p = low.shape[0]
    inv_l = np.zeros_like(low)  # L⁻¹, lower triangular
    for j in range(p):
        inv_l[j, j] = 1.0 / low[j, j]
        for i in range(j + 1, p):
            acc = low[i, j] * inv_l[j, j]
            for k in range(j + 1, i):
                acc += low[i, k] * inv_l[k, j]
            inv_l[i, j] = -acc / low[i, i]
    out = np.empty_like(low)
    for i in range(p):
        for j in range(i + 1):
            # (L⁻ᵀ L⁻¹)_ij = Σ_k≥i L⁻¹_ki L⁻¹_kj  (j <= i)
            acc = inv_l[i, i] * inv_l[i, j]
            for k in range(i + 1, p):
                acc += inv_l[k, i] * inv_l[k, j]
            out[i, j] = out[j, i] = acc
    return out


def cholesky_planes_stacked(h: F64, rtol: float = 1e-13) -> tuple[F64, Bool]:
    """:func:`cholesky_planes` by columns: each column below the diagonal is one stacked
    update per earlier column (the same operations in the same order, the same numbers,
    about half the numpy calls)."""
    p, _, n = h.shape
    low = np.zeros_like(h)
    if p == 0:
        return low, np.zeros(n, dtype=bool)
    scale = h[0, 0].copy()
    for i in range(1, p):
        np.maximum(scale, h[i, i], out=scale)
    singular = ~(scale > 0.0)
    limit = rtol * scale
    for j in range(p):
        d = h[j, j].copy()
        for k in range(j):
            d -= low[j, k] * low[j, k]
        bad = ~(d > limit)
        singular |= bad
        ljj = np.sqrt(np.where(bad, 1.0, d))
        low[j, j] = ljj
        if j + 1 < p:
            acc = h[j + 1 :, j].copy()
            for k in range(j):
                acc -= low[j + 1 :, k] * low[j, k]
            acc *= 1.0 / ljj
            low[j + 1 :, j] = acc
    return low, singular
