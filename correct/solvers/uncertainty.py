"""First-order parameter uncertainty and the conditioning of the normal matrix.

With residuals ``r_i = R(θ) p_M,i + t - p_O,i``, Jacobian ``J = ∂r/∂θ`` at the solution
and ``W = diag(1/σ_i²)``, ``cov(θ) = (Jᵀ W J)⁻¹``. The closed-form
:func:`~correct.solvers.closed_form.two_point` instead propagates the points' sigmas
through its own formulas (eqs. 7–9 differentiated), since it does not minimise
``Σ w r²``. A parameter that is locked (or not in the model, like ``B`` of the paper's)
has a NaN sigma; a point with ``sigma_mm = 0`` has an unknown uncertainty, and a part
with any such point in its fit reports NaN sigmas (null in Arrow).

The condition numbers are those of the scaled normal matrix described in
:mod:`correct.solvers.fit`. The rotation derivatives (:func:`_body_axes`), the
Gauss-Newton matrix with the translation eliminated (:func:`_gram`) and the general
Jacobian (:func:`_jacobian`) serve the iterative solvers as well.
"""

from __future__ import annotations

import numpy as np

from correct.geometry import d_matrix_from_angles
from correct.linalg import inverse_small_spd, largest_eigenvalue_sym3, sym2_eigenvalues
from correct.solvers.fit import _SIGMA_FLOOR_MM, F64, Bool, _cross, _matvec, _sigma_known, _Stats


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
