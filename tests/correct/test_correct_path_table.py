"""The path stage's shortcuts give what the general way gives, bit for bit.

correct_log takes TCP samples in log order without sorting them, hands path deviation
samples already grouped by part, takes per-part maxima over each part's own run of
samples and skips the cast of a table that is canonical already; each is checked here
against the general way (shuffled samples, an ungrouped call, a table to be cast).
"""

from __future__ import annotations

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pytest

from correct import correct_log, path_deviation
from correct.tables import _canonical, _repeat
from ingest.schema import SCHEMAS, Role
from tests.correct.correct_builders import PROVENANCE, events, features, program, table, tcp

NOM4 = np.array([[0, 0, 0], [300, 0, 0], [0, 200, 0], [300, 200, 25.0]])
WAYPOINTS = np.array([[0.0, 0, 0], [100, 0, 0], [100, 100, 0], [0, 100, 20]])


def _log(rng: np.random.Generator) -> dict[Role, pa.Table]:
    """Four parts: corrected (A, D), without a logged program (B, NaN deviations) and
    without samples in its window (C); samples also between the parts."""
    ev = pa.concat_tables(
        [
            events((1_000, "A", "start"), (2_000, "A", "end")),
            events((3_000, "B", "start"), (4_000, "B", "end"), program="UNLOGGED"),
            events((5_000, "C", "start"), (5_100, "C", "end"), (6_000, "D", "start")),
        ]
    )
    shift = np.array([0.1, -0.2, 0.05])
    feats = table(
        Role.FEATURE,
        [
            row
            for pid, t0 in (("A", 1_010), ("B", 3_010), ("C", 5_010), ("D", 6_010))
            for row in features(pid, t0, NOM4, NOM4 + shift)
        ],
    )
    times = np.concatenate(
        [
            rng.choice(np.arange(900, 2_100), 300, replace=False),  # A, and outside it
            rng.choice(np.arange(2_900, 4_100), 200, replace=False),  # B
            rng.choice(np.arange(5_200, 5_900), 20, replace=False),  # after C, before D
            rng.choice(np.arange(6_000, 7_000), 250, replace=False),  # D, open to the end
        ]
    )
    times.sort()
    on = WAYPOINTS[rng.integers(0, 3, times.size)]
    xyz = on + rng.normal(size=(times.size, 3)) * rng.choice([0.0, 0.3, 30.0], (times.size, 1))
    # Each part's first and last samples the farthest: its maximum at its run's ends.
    first = np.searchsorted(times, [1_000, 3_000, 6_000])
    last = np.searchsorted(times, [2_000, 4_000], side="right") - 1
    xyz[first] += [0.0, 0.0, 500.0]
    xyz[last] += [0.0, 0.0, 400.0]
    return {
        Role.PART_EVENT: ev,
        Role.FEATURE: feats,
        Role.PROGRAM: table(Role.PROGRAM, program("PRG", 0, WAYPOINTS)),
        Role.TCP_POSE: tcp(times.tolist(), xyz),
    }


def _assert_same(a: pa.Table, b: pa.Table) -> None:
    assert a.schema.equals(b.schema, check_metadata=True)
    for name in a.column_names:
        assert a.column(name).equals(b.column(name)), name


@pytest.mark.parametrize("seed", range(3))
def test_samples_out_of_log_order_give_the_same_tables(seed: int) -> None:
    rng = np.random.default_rng(seed)
    tabs = _log(rng)
    in_order = correct_log(tabs, PROVENANCE)
    samples = tabs[Role.TCP_POSE]
    shuffled = dict(tabs)
    shuffled[Role.TCP_POSE] = samples.take(pa.array(rng.permutation(samples.num_rows)))
    got = correct_log(shuffled, PROVENANCE)
    for dataset in ("parts", "features", "programs", "path"):
        _assert_same(getattr(in_order, dataset), getattr(got, dataset))
    assert in_order.warnings == got.warnings


def test_per_part_statistics_from_the_path_rows() -> None:
    tabs = _log(np.random.default_rng(7))
    res = correct_log(tabs, PROVENANCE)
    parts = res.parts.to_pylist()
    assert [p["part_id"] for p in parts] == ["A", "B", "C", "D"]
    assert parts[2]["n_path_samples"] == 0
    samples = tabs[Role.TCP_POSE]
    t_all = samples.column("log_time_ns").to_numpy()
    windows = [(1_000, 2_000), (3_000, 4_000), (5_000, 5_100), (6_000, int(t_all.max()))]
    path = res.path
    for seq, part in enumerate(parts):
        rows = path.filter(pc.equal(path.column("part_seq"), seq))
        dev = np.asarray(rows.column("deviation_mm").to_numpy(zero_copy_only=False), dtype=float)
        assert part["n_path_samples"] == rows.num_rows
        # Exactly the samples logged in the part's window, in log order, as logged.
        inside = (t_all >= windows[seq][0]) & (t_all <= windows[seq][1])
        assert rows.column("log_time_ns").to_numpy().tolist() == t_all[inside].tolist()
        for c in ("x_mm", "y_mm", "z_mm"):
            assert (
                rows.column(c).to_numpy().tolist() == samples.column(c).to_numpy()[inside].tolist()
            )
        if part["part_id"] in ("B", "C"):  # no program, no samples: null statistics
            assert part["path_max_mm"] is None and part["path_rms_mm"] is None
            assert rows.column("segment").null_count == rows.num_rows
            continue
        assert part["path_max_mm"] == np.max(dev)
        assert part["path_rms_mm"] == pytest.approx(np.sqrt(np.mean(dev**2)), rel=1e-12)


def test_grouped_samples_equal_shuffled_ones_bit_for_bit() -> None:
    rng = np.random.default_rng(11)
    counts = np.array([4, 0, 16, 1, 7])
    vertices = np.cumsum(rng.uniform(-50.0, 50.0, (int(counts.sum()), 3)), axis=0)
    n_samples = np.array([50, 30, 400, 5, 0])
    part = np.repeat(np.arange(counts.size), n_samples)
    samples = rng.uniform(-100.0, 100.0, (part.size, 3)) + vertices.mean(axis=0)
    grouped = path_deviation(samples, part, vertices, counts, chunk_elements=97)
    shuffle = rng.permutation(part.size)
    mixed = path_deviation(samples[shuffle], part[shuffle], vertices, counts, chunk_elements=97)
    np.testing.assert_array_equal(mixed.deviation_mm, grouped.deviation_mm[shuffle])
    np.testing.assert_array_equal(mixed.segment, grouped.segment[shuffle])
    assert np.isnan(grouped.deviation_mm[part == 1]).all()


def test_a_table_to_cast_gives_what_a_canonical_one_gives() -> None:
    tabs = _log(np.random.default_rng(3))
    samples = tabs[Role.TCP_POSE]
    # Other column order, an extra column, coordinates as float32 (exact: rounded first).
    rounded = {
        name: pc.round(samples.column(name), 2).cast(pa.float32()) for name in ("x_mm", "y_mm")
    }
    exact = samples.set_column(
        samples.schema.get_field_index("x_mm"), "x_mm", rounded["x_mm"].cast(pa.float64())
    ).set_column(samples.schema.get_field_index("y_mm"), "y_mm", rounded["y_mm"].cast(pa.float64()))
    loose = exact.select(list(reversed(exact.column_names))).append_column(
        "extra", pa.array(np.zeros(exact.num_rows))
    )
    loose = loose.set_column(loose.schema.get_field_index("x_mm"), "x_mm", rounded["x_mm"])
    canonical = SCHEMAS[Role.TCP_POSE]
    assert _canonical(Role.TCP_POSE, loose).schema.equals(canonical, check_metadata=True)
    assert _canonical(Role.TCP_POSE, loose).equals(_canonical(Role.TCP_POSE, exact))
    want = correct_log({**tabs, Role.TCP_POSE: exact}, PROVENANCE)
    got = correct_log({**tabs, Role.TCP_POSE: loose}, PROVENANCE)
    for dataset in ("parts", "path"):
        _assert_same(getattr(want, dataset), getattr(got, dataset))


@pytest.mark.parametrize("text", ["", "a", "source.mcap", "é" * 40])
@pytest.mark.parametrize("n", [0, 1, 2, 3, 1000])
def test_repeat_is_pyarrows(text: str, n: int) -> None:
    got = _repeat(text, n)
    got.validate(full=True)
    assert got.equals(pa.repeat(pa.scalar(text, pa.string()), n))
