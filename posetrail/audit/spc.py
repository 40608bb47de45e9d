"""Statistical process control for per-part series: pure numpy, no I/O, no rerun.

Individuals and moving-range (I-MR) charts, the Western Electric zone rules, an EWMA
chart for slow drift and process capability. Every function takes a 1-D series in
production order (NaNs are the caller's business: drop them first) and returns frozen
results; nothing mutates its input.

Constants for moving ranges of two (Montgomery, *Introduction to Statistical Quality
Control*, 7th ed., Appendix VI): ``d2 = 1.128``, so the individuals limits are
``mean ± 3 · MR̄ / d2 = mean ± 2.66 · MR̄`` and the moving-range chart's upper limit is
``D4 · MR̄ = 3.267 · MR̄`` (``D3 = 0``, no lower limit).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Final

import numpy as np
import numpy.typing as npt

from posetrail.errors import PosetrailError

F64 = npt.NDArray[np.float64]
Mask = npt.NDArray[np.bool_]

D2: Final = 1.128
"""Mean range of two normal samples in units of sigma."""
E2: Final = 2.66
"""Individuals chart factor, ``3 / d2``."""
D4: Final = 3.267
"""Upper moving-range limit factor for ranges of two."""

EWMA_LAMBDA: Final = 0.2
EWMA_L: Final = 3.0


class SpcError(PosetrailError):
    """A series cannot be charted as given."""


def _series(x: npt.ArrayLike, *, min_len: int = 2) -> F64:
    arr = np.asarray(x, dtype=np.float64)
    if arr.ndim != 1:
        raise SpcError(f"expected a 1-D series, got shape {arr.shape}")
    if arr.size < min_len:
        raise SpcError(f"need at least {min_len} values, got {arr.size}")
    if not np.isfinite(arr).all():
        raise SpcError(f"series has {int((~np.isfinite(arr)).sum())} non-finite value(s)")
    return arr


@dataclass(frozen=True, slots=True)
class ImrLimits:
    """Limits of an individuals chart and its moving-range chart."""

    n: int
    center: float
    mr_bar: float
    sigma: float  # within (short-term) sigma, MR̄ / d2
    ucl: float  # center + 2.66 MR̄
    lcl: float  # center - 2.66 MR̄
    mr_ucl: float  # 3.267 MR̄ (the MR chart's lower limit is 0)


def moving_range(x: npt.ArrayLike) -> F64:
    """``|x[i] - x[i-1]|``, shape ``(n - 1,)``."""
    arr = _series(x)
    return np.abs(np.diff(arr))


def imr_limits(x: npt.ArrayLike) -> ImrLimits:
    """Individuals / moving-range limits of ``x`` (at least two values)."""
    arr = _series(x)
    mr_bar = float(np.mean(np.abs(np.diff(arr))))
    center = float(np.mean(arr))
    return ImrLimits(
        n=int(arr.size),
        center=center,
        mr_bar=mr_bar,
        sigma=mr_bar / D2,
        ucl=center + E2 * mr_bar,
        lcl=center - E2 * mr_bar,
        mr_ucl=D4 * mr_bar,
    )


def _k_of_m(flags: Mask, k: int, m: int) -> Mask:
    """True at ``i`` when at least ``k`` of ``flags[i-m+1 : i+1]`` are set (``i >= m-1``)."""
    out = np.zeros(flags.size, dtype=np.bool_)
    if flags.size >= m:
        c = np.concatenate([[0], np.cumsum(flags, dtype=np.int64)])
        out[m - 1 :] = (c[m:] - c[:-m]) >= k
    return out


@dataclass(frozen=True, slots=True)
class RuleHits:
    """Western Electric rules, each flagged at the point that completes the pattern.

    1. one point beyond 3 sigma;
    2. two of three consecutive points beyond 2 sigma on the same side;
    3. four of five consecutive points beyond 1 sigma on the same side;
    4. eight consecutive points on the same side of the center line.
    """

    rule1: Mask
    rule2: Mask
    rule3: Mask
    rule4: Mask

    @property
    def any(self) -> Mask:
        return self.rule1 | self.rule2 | self.rule3 | self.rule4

    def counts(self) -> tuple[int, int, int, int]:
        return (
            int(self.rule1.sum()),
            int(self.rule2.sum()),
            int(self.rule3.sum()),
            int(self.rule4.sum()),
        )


def western_electric(x: npt.ArrayLike, center: float, sigma: float) -> RuleHits:
    """Rules 1-4 of the Western Electric handbook (1956) against ``center`` and ``sigma``.

    A zero ``sigma`` (a constant series) raises no zone alarms; rule 4 still applies.
    """
    arr = _series(x, min_len=1)
    if not (np.isfinite(sigma) and sigma >= 0):
        raise SpcError(f"sigma must be a finite number >= 0, got {sigma!r}")
    z = (arr - center) / sigma if sigma > 0 else np.zeros_like(arr)
    above, below = arr > center, arr < center
    return RuleHits(
        rule1=np.abs(z) > 3.0,
        rule2=_k_of_m(z > 2.0, 2, 3) | _k_of_m(z < -2.0, 2, 3),
        rule3=_k_of_m(z > 1.0, 4, 5) | _k_of_m(z < -1.0, 4, 5),
        rule4=_k_of_m(above, 8, 8) | _k_of_m(below, 8, 8),
    )


@dataclass(frozen=True, slots=True)
class Ewma:
    """EWMA statistic ``z`` with its time-varying limits and the points beyond them."""

    z: F64
    ucl: F64
    lcl: F64
    flags: Mask
    lam: float
    L: float


def ewma(
    x: npt.ArrayLike,
    center: float,
    sigma: float,
    *,
    lam: float = EWMA_LAMBDA,
    L: float = EWMA_L,
) -> Ewma:
    """``z_i = λ x_i + (1 - λ) z_{i-1}``, ``z_0 = center``; limits
    ``center ± L σ sqrt(λ / (2 - λ) · (1 - (1 - λ)^{2i}))`` (Montgomery eq. 9.26)."""
    arr = _series(x, min_len=1)
    if not 0.0 < lam <= 1.0:
        raise SpcError(f"lam must be in (0, 1], got {lam!r}")
    i = np.arange(1, arr.size + 1, dtype=np.float64)
    z = _ewma_filter(arr, center, lam)
    w = 1.0 - lam
    half = L * sigma * np.sqrt(lam / (2.0 - lam) * (1.0 - w ** (2.0 * i)))
    ucl, lcl = center + half, center - half
    flags = (z > ucl) | (z < lcl) if sigma > 0 else np.zeros(arr.size, dtype=np.bool_)
    return Ewma(z=z, ucl=ucl, lcl=lcl, flags=flags, lam=lam, L=L)


def _ewma_filter(x: F64, z0: float, lam: float) -> F64:
    """The EWMA recursion without a Python loop per point.

    Within a block, ``z_k = w^(k+1) z_prev + λ w^k Σ_{j<=k} w^(-j) x_j`` with
    ``w = 1 - λ``; blocks are short enough that ``w^(-j)`` stays far from overflow.
    """
    w = 1.0 - lam
    if w == 0.0:
        return x.copy()
    block = int(min(4096, max(1, np.floor(150.0 * np.log(10.0) / -np.log(w)))))
    out = np.empty_like(x)
    prev = z0
    for lo in range(0, x.size, block):
        seg = x[lo : lo + block]
        k = np.arange(seg.size, dtype=np.float64)
        acc = np.cumsum(seg * w ** (-k))
        out[lo : lo + seg.size] = w ** (k + 1.0) * prev + lam * w**k * acc
        prev = float(out[lo + seg.size - 1])
    return out


@dataclass(frozen=True, slots=True)
class Capability:
    """Capability against spec limits; ``None`` for a missing side (one-sided spec).

    ``cpk`` uses the within sigma (MR̄ / d2) as the I-MR chart does, ``ppk`` the overall
    sample standard deviation (ddof 1). Infinite when the sigma is zero and the mean is
    inside the limits.
    """

    lsl: float | None
    usl: float | None
    mean: float
    sigma_within: float
    sigma_overall: float
    cpk: float
    ppk: float


def capability(x: npt.ArrayLike, *, lsl: float | None, usl: float | None) -> Capability:
    """Cpk and Ppk of ``x`` against ``lsl`` / ``usl`` (at least one must be given)."""
    arr = _series(x)
    if lsl is None and usl is None:
        raise SpcError("capability needs at least one spec limit")
    if lsl is not None and usl is not None and not lsl < usl:
        raise SpcError(f"lsl must be below usl, got {lsl} and {usl}")
    mean = float(arr.mean())
    within = float(np.mean(np.abs(np.diff(arr)))) / D2
    overall = float(arr.std(ddof=1))

    def index(sigma: float) -> float:
        sides = []
        if usl is not None:
            sides.append(usl - mean)
        if lsl is not None:
            sides.append(mean - lsl)
        margin = min(sides)
        if sigma == 0.0:
            return float("inf") if margin > 0 else float("-inf")
        return margin / (3.0 * sigma)

    return Capability(lsl, usl, mean, within, overall, index(within), index(overall))
