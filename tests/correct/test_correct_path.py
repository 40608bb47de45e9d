"""path_deviation against a direct per-sample, per-segment reference."""

from __future__ import annotations

import itertools

import numpy as np
import numpy.typing as npt
import pytest

from correct import InputShapeError, path_deviation

F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]
ORIGIN = np.array([900.0, -50.0, 400.0])  # cell coordinates, as the simulator's


def _reference(samples: F64, part: I64, vertices: F64, count: I64) -> tuple[F64, I64, list[F64]]:
    """Distance to every segment, one sample at a time; nearest = first argmin."""
    offset = np.cumsum(count) - count
    dist = np.full(samples.shape[0], np.nan)
    seg = np.full(samples.shape[0], -1, dtype=np.int64)
    per_segment: list[F64] = []
    for i, p in enumerate(samples):
        v = vertices[offset[part[i]] : offset[part[i]] + count[part[i]]]
        if v.shape[0] == 0:
            per_segment.append(np.empty(0))
            continue
        ends = itertools.pairwise(v) if v.shape[0] > 1 else [(v[0], v[0])]
        d = []
        for a, b in ends:
            ab = b - a
            len2 = float(ab @ ab)
            t = 0.0 if len2 == 0.0 else min(max(float((p - a) @ ab) / len2, 0.0), 1.0)
            d.append(float(np.linalg.norm(p - a - t * ab)))
        per_segment.append(np.array(d))
        seg[i] = int(np.argmin(d))
        dist[i] = d[seg[i]]
    return dist, seg, per_segment


def _random_case(rng: np.random.Generator) -> tuple[F64, I64, F64, I64]:
    counts = [0, 1, 2, 3, 5, 16, 16, 40, int(rng.integers(1, 30))]
    vertices, samples, part = [], [], []
    for j, n in enumerate(counts):
        v = np.cumsum(rng.uniform(-60.0, 60.0, size=(n, 3)), axis=0) + ORIGIN
        if n >= 4:
            v[2] = v[1]  # a zero-length segment
            v[-1] = v[-3]  # back along the previous segment: ties everywhere on it
        if n >= 6:
            v[4:6] = v[3]  # two zero-length segments in a row
        vertices.append(v)
        k = int(rng.integers(20, 120))
        if n:
            seg = rng.integers(0, max(n - 1, 1), size=k)
            b = v[np.minimum(seg + 1, n - 1)]
            on = v[seg] + (b - v[seg]) * rng.uniform(-0.2, 1.2, size=(k, 1))
            s = on + rng.normal(size=(k, 3)) * rng.choice([0.0, 0.01, 5.0, 200.0], size=(k, 1))
            s[: min(k, n)] = v[:k]  # samples exactly at vertices: ties
        else:
            s = rng.uniform(0.0, 100.0, size=(k, 3))
        samples.append(s)
        part += [j] * k
    shuffle = rng.permutation(len(part))  # samples need not be grouped by part
    return (
        np.concatenate(samples)[shuffle],
        np.asarray(part, dtype=np.int64)[shuffle],
        np.concatenate(vertices),
        np.asarray(counts, dtype=np.int64),
    )


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("chunk", [1, 37, 1 << 17])
def test_matches_direct_reference(seed: int, chunk: int) -> None:
    rng = np.random.default_rng(seed)
    samples, part, vertices, count = _random_case(rng)
    ref_dist, ref_seg, per_segment = _reference(samples, part, vertices, count)
    got = path_deviation(samples, part, vertices, count, chunk_elements=chunk)
    none = count[part] == 0
    assert np.all(np.isnan(got.deviation_mm[none])) and np.all(got.segment[none] == -1)
    np.testing.assert_allclose(got.deviation_mm[~none], ref_dist[~none], rtol=1e-12, atol=1e-12)
    # The same segment, except where another one is exactly as near (a tie).
    for i in np.flatnonzero(got.segment != ref_seg):
        d = per_segment[i]
        assert d[got.segment[i]] == pytest.approx(d[ref_seg[i]], rel=1e-12, abs=1e-12), i


def test_exact_ties_go_to_the_first_segment() -> None:
    # Nearest to a vertex that three segments share, beside a path that doubles back,
    # and on the vertex itself (there the expansions tie only to rounding).
    vertices = np.array([[0.0, 0, 0], [10, 0, 0], [10, 10, 0], [10, 0, 0]])
    samples = np.array([[11.0, -1.0, 0.0], [10.5, 5.0, 0.0], [10.0, 0.0, 0.0]])
    got = path_deviation(samples, np.zeros(3, dtype=np.int64), vertices, np.array([4]))
    np.testing.assert_allclose(got.deviation_mm, [np.sqrt(2.0), 0.5, 0.0], atol=1e-12)
    assert got.segment.tolist()[:2] == [0, 1]
    assert got.segment[2] in (0, 1, 2)


def test_degenerate_polylines_and_non_finite_samples() -> None:
    vertices = np.array([[1.0, 2.0, 3.0], [5.0, 5.0, 5.0], [5.0, 5.0, 5.0]])
    samples = np.array([[1.0, 2.0, 7.0], [5.0, 5.0, 6.0], [np.nan, 0.0, 0.0], [0.0, 0.0, 0.0]])
    part = np.array([0, 1, 1, 2])
    got = path_deviation(samples, part, vertices, np.array([1, 2, 0]))
    np.testing.assert_allclose(got.deviation_mm[:2], [4.0, 1.0], atol=1e-12)
    assert np.isnan(got.deviation_mm[2:]).all()
    assert got.segment.tolist() == [0, 0, -1, -1]
    poisoned = path_deviation(samples[:2], [0, 1], np.array([[np.nan, 0, 0], [1, 1, 1]]), [1, 1])
    assert np.isnan(poisoned.deviation_mm[0]) and poisoned.segment.tolist() == [-1, 0]
    empty = path_deviation(np.empty((0, 3)), np.empty(0, np.int64), vertices, [3])
    assert empty.deviation_mm.shape == (0,) and empty.segment.shape == (0,)


@pytest.mark.parametrize(
    ("args", "match"),
    [
        ((np.zeros((2, 2)), [0, 0], np.zeros((1, 3)), [1]), "samples_mm: expected shape"),
        ((np.zeros((2, 3)), [0.0, 0.0], np.zeros((1, 3)), [1]), "sample_part: expected integers"),
        ((np.zeros((2, 3)), [0, 1], np.zeros((1, 3)), [1]), r"part indices in \[0, 1\)"),
        ((np.zeros((2, 3)), [0, 0], np.zeros((2, 3)), [1]), "vertices_mm: expected shape"),
        ((np.zeros((2, 3)), [0, 0], np.zeros((1, 3)), [-1, 2]), "counts >= 0"),
    ],
)
def test_rejects_bad_input(args: tuple[object, ...], match: str) -> None:
    with pytest.raises(InputShapeError, match=match):
        path_deviation(*args)  # type: ignore[arg-type]
    with pytest.raises(InputShapeError, match="chunk_elements"):
        path_deviation(np.zeros((1, 3)), [0], np.zeros((1, 3)), [1], chunk_elements=0)
