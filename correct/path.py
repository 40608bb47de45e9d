"""Distance of executed TCP samples to the polylines of their parts' programs.

:func:`path_deviation` is exact: each sample gets its true distance to the nearest
segment of its part's polyline (the same value, to rounding, as checking every
segment directly) and that segment's index. It is organised for throughput, not
pruned: every segment of a part is considered for every sample of the part.

How (for a group of parts with the same number of waypoints, ``S`` segments):

1. One batched matrix product per part maps the sample features ``(x, y, z, 1, |p|²)``
   (coordinates relative to the part's waypoint centroid, so that the expansions
   below lose little to cancellation) to ``3 S + 1`` quantities per sample: the
   squared distance ``D_v`` to every vertex, the squared distance ``M_i`` to every
   segment's midpoint and the signed position ``c_i = (p - mid_i)·ê_i`` along it.
2. With half-length ``h_i``, ``U_i = M_i - min(c_i², h_i²)`` is the squared distance
   to segment ``i`` when the sample projects inside it and an upper bound on it
   otherwise (``c² - h² >= (|c| - h)²`` for ``|c| >= h``). The nearest point of the
   polyline is inside a segment or at a vertex, so with each vertex folded into a
   segment it ends (``E_i = min(U_i, D_{i+1})``, vertex 0 into ``E_0``) the smallest
   ``E_i`` is the squared distance to the polyline, and every ``E_i`` bounds the
   distance to segment ``i`` from above: its argument is a nearest segment.
3. The minimum and its argument come from one reduction: the float bits of ``E_i``,
   as int64 (order-preserving for the non-negative values; a value rounded below zero
   is within rounding of the minimum anyway), get the segment number in their few low
   mantissa bits (a relative 2⁻⁴⁷ for up to 32 segments, far below the expansion's
   own rounding) and the smallest key wins; exact ties go to the first segment, as
   ``argmin`` would.
4. The distance to the winning segment is recomputed directly from the sample and
   the segment (``|p - a - t (b - a)|``, ``t`` clamped to [0, 1]), so no rounding of
   the expansion reaches the result; only which of two segments within that rounding
   of each other is reported can differ from a direct check.

Work is split into batches of at most ``chunk_elements`` sample × segment pairs, so
memory stays bounded whatever the number of samples; the batches share one work area.
What depends on a polyline only (its map, a few numbers per segment) is computed once
per polyline, in memory proportional to the vertices (some 25 doubles a vertex).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import numpy.typing as npt

from correct.errors import InputShapeError

__all__ = ["DEFAULT_CHUNK_ELEMENTS", "PathDeviation", "path_deviation"]

F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]

# Sample × segment pairs per batch: the batch's working set (about 3 doubles per pair,
# a few MB) then stays in the CPU cache; 2-4x smaller or larger batches measured slower.
DEFAULT_CHUNK_ELEMENTS = 1 << 17


class PathDeviation(NamedTuple):
    """Per sample: distance to its part's polyline and the nearest segment.

    Attributes:
        deviation_mm: ``(n,)`` distance in mm; NaN for a sample whose part has no
            waypoints; not finite for a sample, or a part's polyline, with a
            non-finite coordinate.
        segment: ``(n,)`` index of the nearest segment within the part's polyline
            (segment ``i`` runs from waypoint ``i`` to ``i + 1``; a one-waypoint
            polyline has the single segment 0); -1 where ``deviation_mm`` is not
            finite.
    """

    deviation_mm: F64
    segment: I64


def path_deviation(
    samples_mm: npt.ArrayLike,
    sample_part: npt.ArrayLike,
    vertices_mm: npt.ArrayLike,
    vertex_count: npt.ArrayLike,
    *,
    chunk_elements: int = DEFAULT_CHUNK_ELEMENTS,
) -> PathDeviation:
    """Exact distance of each sample to the polyline of its part.

    Args:
        samples_mm: array-like, shape (n, 3): TCP positions (a non-finite one gets a
            non-finite distance).
        sample_part: array-like of int, shape (n,): each sample's part, in
            ``[0, n_parts)``; samples need not be grouped by part.
        vertices_mm: array-like, shape (sum(vertex_count), 3): every part's polyline
            vertices (waypoints), part after part in part order.
        vertex_count: array-like of int, shape (n_parts,): vertices per part; 0 for a
            part without a program (its samples get NaN).
        chunk_elements: bound on the sample × segment pairs evaluated at once.

    Returns:
        :class:`PathDeviation`.

    Raises:
        InputShapeError: shapes disagree, a count is negative, a sample's part is out
            of range or ``chunk_elements < 1``.
    """
    samples = np.asarray(samples_mm, dtype=np.float64)
    vertices = np.asarray(vertices_mm, dtype=np.float64)
    part = np.asarray(sample_part)
    count = np.asarray(vertex_count)
    if samples.ndim != 2 or samples.shape[1] != 3:
        raise InputShapeError("samples_mm", "shape (n, 3)", f"shape {samples.shape}")
    if part.shape != samples.shape[:1] or not (part.size == 0 or part.dtype.kind in "iu"):
        raise InputShapeError(
            "sample_part", f"integers of shape {samples.shape[:1]}", f"{part.dtype} {part.shape}"
        )
    if count.ndim != 1 or not (count.size == 0 or count.dtype.kind in "iu"):
        raise InputShapeError(
            "vertex_count", "integers of shape (n_parts,)", f"{count.dtype} {count.shape}"
        )
    part = part.astype(np.int64, copy=False)
    count = count.astype(np.int64, copy=False)
    if count.size and int(count.min()) < 0:
        raise InputShapeError("vertex_count", "counts >= 0", f"min {int(count.min())}")
    total = int(count.sum())
    if vertices.shape != (total, 3):
        raise InputShapeError(
            "vertices_mm", f"shape ({total}, 3) (sum of vertex_count)", f"shape {vertices.shape}"
        )
    if part.size and (int(part.min()) < 0 or int(part.max()) >= count.size):
        raise InputShapeError(
            "sample_part",
            f"part indices in [0, {count.size})",
            f"range [{int(part.min())}, {int(part.max())}]",
        )
    if not (isinstance(chunk_elements, int | np.integer) and chunk_elements >= 1):
        raise InputShapeError("chunk_elements", "an int >= 1", repr(chunk_elements))
    s_count = np.bincount(part, minlength=count.size).astype(np.int64)
    # Grouped by part already (the pipeline's samples are): no reordering.
    grouped = part.size < 2 or bool(np.all(part[1:] >= part[:-1]))
    order = None if grouped else np.argsort(part, kind="stable")
    planes = np.ascontiguousarray((samples if order is None else samples[order]).T)
    got = _deviation_grouped(planes, s_count, vertices, count, chunk_elements)
    if order is None:
        return got
    dist = np.empty_like(got.deviation_mm)
    seg = np.empty_like(got.segment)
    dist[order] = got.deviation_mm
    seg[order] = got.segment
    return PathDeviation(dist, seg)


def _deviation_grouped(
    planes: F64, s_count: I64, vertices: F64, v_count: I64, chunk: int
) -> PathDeviation:
    """:func:`path_deviation` of checked samples grouped by part, in part order.

    ``planes`` is ``(3, n)``: the x, y and z coordinates, each contiguous; part ``j``
    has the ``s_count[j]`` samples after those of the parts before it and the
    ``v_count[j]`` vertices after theirs."""
    offset = np.cumsum(v_count) - v_count
    dist, seg = _nearest(planes, s_count, offset, v_count, vertices, chunk)
    seg[~np.isfinite(dist)] = -1
    return PathDeviation(dist, seg)


def _nearest(
    planes: F64, s_count: I64, wp_offset: I64, wp_count: I64, vertices: F64, chunk: int
) -> tuple[F64, I64]:
    """Nearest segments of samples grouped by part (:func:`_deviation_grouped`), vertices
    of part ``j`` at ``wp_offset[j]`` onwards."""
    n_samples = planes.shape[1]
    dist = np.full(n_samples, np.nan)
    seg = np.full(n_samples, -1, dtype=np.int64)
    if vertices.shape[0] == 0 or n_samples == 0:
        return dist, seg
    todo = (s_count > 0) & (wp_count > 0)
    if not np.any(todo):
        return dist, seg
    s_start = np.cumsum(s_count) - s_count
    for nv in np.unique(wp_count[todo]).tolist():
        n_seg = max(nv - 1, 1)
        # Pieces of at most ``cap`` samples of one part: a batch never exceeds the
        # chunk, however many samples a part has.
        cap = max(chunk // n_seg, 1)
        parts = np.flatnonzero(todo & (wp_count == nv))
        n_pieces = (s_count[parts] + cap - 1) // cap
        piece_part = np.repeat(parts, n_pieces)
        within = np.arange(piece_part.size) - np.repeat(np.cumsum(n_pieces) - n_pieces, n_pieces)
        piece_start = s_start[piece_part] + within * cap
        piece_count = np.minimum(s_count[piece_part] - within * cap, cap)
        # By size, so that a batch's padding to its longest piece stays small.
        by_size = np.argsort(piece_count, kind="stable")
        _group(
            planes, vertices, wp_offset[piece_part[by_size]], piece_start[by_size],
            piece_count[by_size], nv, chunk, dist, seg,
        )  # fmt: skip
    return dist, seg


class _Geometry(NamedTuple):
    """Per polyline (``n`` of them, ``nv`` vertices, ``S`` segments each) what every
    batch of its samples needs."""

    mat: F64  # (n, nv + 2 S, 5): the map of step 1 (module docstring)
    centre: F64  # (n, 1, 3): the vertices' centroid, which the features are taken from
    half_len2: F64  # (n, S): h_i², a quarter of |b - a|²
    by_segment: F64  # (7, n S): a, b - a and 1/|b - a|² of every segment, as rows


def _geometry(vertices: F64, v_start: I64, nv: int, n_seg: int) -> _Geometry:
    """The :class:`_Geometry` of the polylines whose ``nv`` vertices start at ``v_start``."""
    v = vertices[v_start[:, None] + np.arange(nv)[None, :]]  # (n, nv, 3)
    a = v[:, :-1] if nv > 1 else v
    ab = v[:, 1:] - a if nv > 1 else np.zeros_like(a)
    centre = v.mean(axis=1, keepdims=True)  # (n, 1, 3)
    vc = v - centre
    ac = a - centre
    mid = ac + 0.5 * ab
    len2 = np.einsum("psi,psi->ps", ab, ab)
    length = np.sqrt(len2)
    unit = ab / np.where(length > 0.0, length, 1.0)[:, :, None]  # 0 for a zero length
    # Rows of the map: D_v = |p|² - 2 v·p + |v|² (vertex v, centred), M_i likewise
    # of segment i's midpoint, c_i = ê_i·p - ê_i·mid_i.
    mat = np.zeros((v_start.size, nv + 2 * n_seg, 5))
    mat[:, :nv, :3] = -2.0 * vc
    mat[:, :nv, 3] = np.einsum("pvi,pvi->pv", vc, vc)
    mat[:, : nv + n_seg, 4] = 1.0
    mat[:, nv : nv + n_seg, :3] = -2.0 * mid
    mat[:, nv : nv + n_seg, 3] = np.einsum("psi,psi->ps", mid, mid)
    mat[:, nv + n_seg :, :3] = unit
    mat[:, nv + n_seg :, 3] = -np.einsum("psi,psi->ps", unit, mid)
    inv_len2 = np.where(len2 > 0.0, 1.0 / np.where(len2 > 0.0, len2, 1.0), 0.0)
    by_segment = np.concatenate([a.reshape(-1, 3).T, ab.reshape(-1, 3).T, inv_len2.reshape(1, -1)])
    return _Geometry(mat, centre, 0.25 * len2, by_segment)


def _group(
    planes: F64,
    vertices: F64,
    v_start: I64,
    s_start: I64,
    s_count: I64,
    nv: int,
    chunk: int,
    dist: F64,
    seg: I64,
) -> None:
    """Pieces (vertices from ``v_start``, samples ``s_start`` to ``s_start + s_count``)
    of parts with ``nv`` vertices each, batch by batch; writes ``dist`` and ``seg``."""
    n_seg = max(nv - 1, 1)
    bits = max((n_seg - 1).bit_length(), 1)
    low = np.int64((1 << bits) - 1)
    ids = np.ascontiguousarray(
        np.broadcast_to(np.arange(n_seg, dtype=np.int64)[:, None], (n_seg, int(s_count[-1])))
    )
    # The geometry once per polyline, whose pieces share it.
    polylines, piece_polyline = np.unique(v_start, return_inverse=True)
    geo = _geometry(vertices, polylines, nv, n_seg)
    batches = []
    lo = 0
    while lo < s_count.size:
        # Largest hi with (hi - lo) · s_count[hi - 1] · n_seg <= chunk (at least one).
        cost = np.arange(1, s_count.size - lo + 1) * s_count[lo:] * n_seg
        hi = lo + max(int(np.searchsorted(cost, chunk, side="right")), 1)
        batches.append((lo, hi, int(s_count[hi - 1])))
        lo = hi
    # One work area for the batches' large arrays (the map's output, the features and
    # the samples): allocated once, not once a batch.
    n_rows = nv + 2 * n_seg
    work = np.empty(max((hi - lo) * m for lo, hi, m in batches) * (n_rows + 5 + 3))
    for lo, hi, m in batches:
        _batch(
            planes, geo, piece_polyline[lo:hi], s_start[lo:hi], s_count[lo:hi], m, nv, n_seg,
            low, ids[:, :m], work, dist, seg,
        )  # fmt: skip


def _batch(
    planes: F64,
    geo: _Geometry,
    polyline: I64,
    s_start: I64,
    s_count: I64,
    m: int,
    nv: int,
    n_seg: int,
    low: np.int64,
    ids: I64,
    work: F64,
    dist: F64,
    seg: I64,
) -> None:
    n_p = polyline.size
    n_rows = nv + 2 * n_seg
    k = n_p * m
    # The map's output row-major by quantity, (nv + 2 S, n_p, m): each quantity's block
    # contiguous, so that the element-wise steps below run over whole blocks.
    out = work[: k * n_rows].reshape(n_rows, n_p, m)
    feat = work[k * n_rows : k * (n_rows + 5)].reshape(n_p, 5, m)
    p = work[k * (n_rows + 5) : k * (n_rows + 8)].reshape(3, n_p, m)
    cols = np.arange(m)
    # (n_p, m) sample positions; a short piece is padded with its own first sample,
    # which then gets the same result twice.
    rows = s_start[:, None] + np.where(cols[None, :] < s_count[:, None], cols[None, :], 0)
    centre = geo.centre[polyline]
    np.take(planes, rows, axis=1, out=p, mode="clip")  # (3, n_p, m), absolute; rows valid
    # Features (x, y, z, 1, |p|²) of the centred samples, (n_p, 5, m).
    np.subtract(p.transpose(1, 0, 2), centre.transpose(0, 2, 1), out=feat[:, :3])
    feat[:, 3] = 1.0
    sq = feat[:, 4]
    np.multiply(feat[:, 0], feat[:, 0], out=sq)
    term = np.empty((n_p, m))
    for i in (1, 2):
        sq += np.multiply(feat[:, i], feat[:, i], out=term)
    np.matmul(geo.mat[polyline], feat, out=out.transpose(1, 0, 2))  # BLAS, strided rows
    d_v = out[:nv]
    upper = out[nv : nv + n_seg]
    c_sq = out[nv + n_seg :]
    np.multiply(c_sq, c_sq, out=c_sq)
    np.minimum(c_sq, geo.half_len2[polyline].T[:, :, None], out=c_sq)
    upper -= c_sq  # U_i = M_i - min(c_i², h_i²)
    # Vertex v + 1 bounds segment v (it ends there), vertex 0 segment 0.
    np.minimum(upper, d_v[1:] if nv > 1 else d_v, out=upper)
    np.minimum(upper[0], d_v[0], out=upper[0])
    keys = upper.view(np.int64)
    np.bitwise_and(keys, ~low, out=keys)
    np.bitwise_or(keys, ids[:, None, :], out=keys)
    best = np.min(keys, axis=0)
    best &= low  # (n_p, m) segment within the part

    # Exact distance to the chosen segment, from the absolute coordinates, as
    # ``|p - a - t (b - a)|`` with ``t`` clamped to [0, 1].
    g = np.take(geo.by_segment, best + (polyline * n_seg)[:, None], axis=1)  # (7, n_p, m)
    d, e = p, g[3:6]
    d -= g[:3]  # p - a
    t = np.multiply(d[0], e[0])
    t += np.multiply(d[1], e[1], out=term)
    t += np.multiply(d[2], e[2], out=term)
    t *= g[6]
    np.clip(t, 0.0, 1.0, out=t)
    e *= t
    d -= e
    r2 = np.multiply(d[0], d[0])
    r2 += np.multiply(d[1], d[1], out=term)
    r2 += np.multiply(d[2], d[2], out=term)
    dist[rows] = np.sqrt(r2, out=r2)
    seg[rows] = best
