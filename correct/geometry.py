"""Batched rotation helpers.

Every function takes arrays with any number of leading batch dimensions and never
mutates its inputs. Quaternions are scalar-first (``w, x, y, z``) throughout and are
returned with ``w >= 0``. Angles are radians.

Conventions (shared/CONTRACT.md): the paper's rotation is ``R = Rz(C) · Rx(A)``; the
6-DOF rotation is reported as intrinsic z-x'-y'' angles, ``R = Rz(C) · Rx(A) · Ry(B)``.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

__all__ = [
    "angles_from_matrix",
    "apply",
    "d_matrix_from_angles",
    "matrix_from_angles",
    "matrix_to_quat",
    "quat_multiply",
    "quat_normalize",
    "quat_to_matrix",
    "rot_x",
    "rot_y",
    "rot_z",
]

F64 = npt.NDArray[np.float64]


def _as_f64(a: npt.ArrayLike) -> F64:
    return np.asarray(a, dtype=np.float64)


def _matrix(*entries: F64) -> F64:
    """``(..., 3, 3)`` from nine same-shaped arrays in row-major order.

    Element assignment into one preallocated array: ``np.stack`` of stacks costs
    several times more on large batches.
    """
    out = np.empty((*entries[0].shape, 3, 3))
    for idx, value in enumerate(entries):
        out[..., idx // 3, idx % 3] = value
    return out


def rot_x(angle: npt.ArrayLike) -> F64:
    """Rotation about x by ``angle`` (counter-clockwise positive), paper eq. (1)."""
    a = _as_f64(angle)
    c, s = np.cos(a), np.sin(a)
    one, zero = np.ones_like(a), np.zeros_like(a)
    return _matrix(one, zero, zero, zero, c, -s, zero, s, c)


def rot_y(angle: npt.ArrayLike) -> F64:
    """Rotation about y by ``angle`` (counter-clockwise positive)."""
    a = _as_f64(angle)
    c, s = np.cos(a), np.sin(a)
    one, zero = np.ones_like(a), np.zeros_like(a)
    return _matrix(c, zero, s, zero, one, zero, -s, zero, c)


def rot_z(angle: npt.ArrayLike) -> F64:
    """Rotation about z by ``angle`` (counter-clockwise positive), paper eq. (1)."""
    a = _as_f64(angle)
    c, s = np.cos(a), np.sin(a)
    one, zero = np.ones_like(a), np.zeros_like(a)
    return _matrix(c, -s, zero, s, c, zero, zero, zero, one)


def _trig(a: npt.ArrayLike, c: npt.ArrayLike, b: npt.ArrayLike) -> tuple[F64, ...]:
    a_, c_, b_ = np.broadcast_arrays(_as_f64(a), _as_f64(c), _as_f64(b))
    return np.cos(a_), np.sin(a_), np.cos(c_), np.sin(c_), np.cos(b_), np.sin(b_)


def matrix_from_angles(a: npt.ArrayLike, c: npt.ArrayLike, b: npt.ArrayLike = 0.0) -> F64:
    """``R = Rz(C) · Rx(A) · Ry(B)``; with ``B = 0`` this is the paper's eq. (2).

    Multiplied out, so that a batch costs six trigonometric calls and a few products.
    """
    ca, sa, cc, sc, cb, sb = _trig(a, c, b)
    ssb, scb = sa * sb, sa * cb
    return _matrix(
        cc * cb - sc * ssb, -sc * ca, cc * sb + sc * scb,
        sc * cb + cc * ssb, cc * ca, sc * sb - cc * scb,
        -ca * sb, sa, ca * cb,
    )  # fmt: skip


def d_matrix_from_angles(
    a: npt.ArrayLike, c: npt.ArrayLike, b: npt.ArrayLike = 0.0
) -> tuple[F64, F64, F64]:
    """Partial derivatives ``(∂R/∂A, ∂R/∂C, ∂R/∂B)`` of :func:`matrix_from_angles`."""
    ca, sa, cc, sc, cb, sb = _trig(a, c, b)
    zero = np.zeros_like(ca)
    ssb, scb = sa * sb, sa * cb
    d_a = _matrix(
        -sc * ca * sb, sc * sa, sc * ca * cb,
        cc * ca * sb, -cc * sa, -cc * ca * cb,
        ssb, ca, -scb,
    )  # fmt: skip
    d_c = _matrix(
        -sc * cb - cc * ssb, -cc * ca, -sc * sb + cc * scb,
        cc * cb - sc * ssb, -sc * ca, cc * sb + sc * scb,
        zero, zero, zero,
    )  # fmt: skip
    d_b = _matrix(
        -cc * sb - sc * scb, zero, cc * cb - sc * ssb,
        -sc * sb + cc * scb, zero, sc * cb + cc * ssb,
        -ca * cb, zero, -ca * sb,
    )  # fmt: skip
    return d_a, d_c, d_b


def angles_from_matrix(rotation: npt.ArrayLike) -> tuple[F64, F64, F64]:
    """``(A, C, B)`` with ``R = Rz(C) · Rx(A) · Ry(B)``, ``A`` in [-π/2, π/2].

    Column 1 of ``R`` is ``(-sin C cos A, cos C cos A, sin A)`` and row 2 is
    ``(-cos A sin B, sin A, cos A cos B)``, hence the three formulas below. At
    ``|A| = π/2`` (gimbal lock) ``C`` and ``B`` are not separable; the values
    returned there are whatever ``atan2`` gives.
    """
    r = _as_f64(rotation)
    a = np.arcsin(np.clip(r[..., 2, 1], -1.0, 1.0))
    c = np.arctan2(-r[..., 0, 1], r[..., 1, 1])
    b = np.arctan2(-r[..., 2, 0], r[..., 2, 2])
    return a, c, b


def quat_normalize(quat_wxyz: npt.ArrayLike) -> F64:
    """Unit quaternion with ``w >= 0``; a zero quaternion becomes NaN."""
    q = _as_f64(quat_wxyz)
    norm = np.linalg.norm(q, axis=-1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        out = np.where(norm > 0.0, q / norm, np.nan)
    return np.where(out[..., :1] < 0.0, -out, out)


def quat_to_matrix(quat_wxyz: npt.ArrayLike) -> F64:
    """Rotation matrix of a (normalised on the way) scalar-first quaternion."""
    q = quat_normalize(quat_wxyz)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return _matrix(
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    )  # fmt: skip


def matrix_to_quat(rotation: npt.ArrayLike) -> F64:
    """Scalar-first unit quaternion (``w >= 0``) of rotation matrices.

    Shepperd's method: of ``4w², 4x², 4y², 4z²`` the largest is computed from the
    diagonal and the other components from off-diagonal sums, which keeps every
    division well away from zero. NaN matrices give NaN quaternions.
    """
    r = _as_f64(rotation)
    batch = r.shape[:-2]
    m = r.reshape(-1, 3, 3)
    r00, r11, r22 = m[:, 0, 0], m[:, 1, 1], m[:, 2, 2]
    trace = r00 + r11 + r22
    pivots = np.stack([trace, r00, r11, r22], axis=-1)
    finite = np.all(np.isfinite(pivots), axis=-1)
    choice = np.argmax(np.where(np.isfinite(pivots), pivots, -np.inf), axis=-1)
    q = np.full((m.shape[0], 4), np.nan)

    sel = finite & (choice == 0)
    if np.any(sel):
        s = m[sel]
        w = 0.5 * np.sqrt(np.maximum(1.0 + trace[sel], 0.0))
        f = 0.25 / w
        q[sel] = np.stack(
            [
                w,
                (s[:, 2, 1] - s[:, 1, 2]) * f,
                (s[:, 0, 2] - s[:, 2, 0]) * f,
                (s[:, 1, 0] - s[:, 0, 1]) * f,
            ],
            axis=-1,
        )
    sel = finite & (choice == 1)
    if np.any(sel):
        s = m[sel]
        x = 0.5 * np.sqrt(np.maximum(1.0 + s[:, 0, 0] - s[:, 1, 1] - s[:, 2, 2], 0.0))
        f = 0.25 / x
        q[sel] = np.stack(
            [
                (s[:, 2, 1] - s[:, 1, 2]) * f,
                x,
                (s[:, 0, 1] + s[:, 1, 0]) * f,
                (s[:, 0, 2] + s[:, 2, 0]) * f,
            ],
            axis=-1,
        )
    sel = finite & (choice == 2)
    if np.any(sel):
        s = m[sel]
        y = 0.5 * np.sqrt(np.maximum(1.0 - s[:, 0, 0] + s[:, 1, 1] - s[:, 2, 2], 0.0))
        f = 0.25 / y
        q[sel] = np.stack(
            [
                (s[:, 0, 2] - s[:, 2, 0]) * f,
                (s[:, 0, 1] + s[:, 1, 0]) * f,
                y,
                (s[:, 1, 2] + s[:, 2, 1]) * f,
            ],
            axis=-1,
        )
    sel = finite & (choice == 3)
    if np.any(sel):
        s = m[sel]
        z = 0.5 * np.sqrt(np.maximum(1.0 - s[:, 0, 0] - s[:, 1, 1] + s[:, 2, 2], 0.0))
        f = 0.25 / z
        q[sel] = np.stack(
            [
                (s[:, 1, 0] - s[:, 0, 1]) * f,
                (s[:, 0, 2] + s[:, 2, 0]) * f,
                (s[:, 1, 2] + s[:, 2, 1]) * f,
                z,
            ],
            axis=-1,
        )
    return quat_normalize(q.reshape((*batch, 4)))


def quat_multiply(q1_wxyz: npt.ArrayLike, q2_wxyz: npt.ArrayLike) -> F64:
    """Hamilton product ``q1 ⊗ q2`` (the rotation ``q2`` first, then ``q1``).

    Not normalised and the sign of ``w`` is kept, so that products compose exactly.
    """
    a = _as_f64(q1_wxyz)
    b = _as_f64(q2_wxyz)
    w1, x1, y1, z1 = a[..., 0], a[..., 1], a[..., 2], a[..., 3]
    w2, x2, y2, z2 = b[..., 0], b[..., 1], b[..., 2], b[..., 3]
    return np.stack(
        [
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        ],
        axis=-1,
    )


def apply(rotation: npt.ArrayLike, translation: npt.ArrayLike, points: npt.ArrayLike) -> F64:
    """``R · p + t`` for points ``(..., k, 3)`` with ``R (..., 3, 3)``, ``t (..., 3)``."""
    r = _as_f64(rotation)
    t = _as_f64(translation)
    p = _as_f64(points)
    out: F64 = np.einsum("...ij,...kj->...ki", r, p) + t[..., None, :]
    return out
