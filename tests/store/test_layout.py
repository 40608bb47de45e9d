"""A log's rows split into the store's date / fixture partitions: every row in the
partition of its part (the unknown partition for a row of no known part), in the
order the table had, and a table of one partition left as it is."""

from __future__ import annotations

import numpy as np
import pyarrow as pa
import pytest

from posetrail.store.layout import split_partitions

DAY = 86_400 * 10**9
T0 = 1_764_998_802 * 10**9  # 2025-12-06


def _parts(fixtures: list[str | None], days: list[int]) -> pa.Table:
    return pa.table(
        {
            "part_seq": pa.array(range(len(fixtures)), pa.int64()),
            "start_ns": pa.array([T0 + d * DAY for d in days], pa.int64()),
            "fixture_id": pa.array(fixtures, pa.string()),
        }
    )


def _rows(seqs: np.ndarray) -> pa.Table:
    return pa.table(
        {
            "part_seq": pa.array(seqs, pa.int64()),
            "x_mm": pa.array(np.arange(seqs.size, dtype=np.float64)),
            "note": pa.array([f"r{i}" for i in range(seqs.size)]),
        }
    )


def _by_filter(table: pa.Table, parts: pa.Table) -> dict[str, list[dict[str, object]]]:
    """What each partition must hold: the rows of its parts, a filter of the table."""
    label = {}
    columns = [parts.column(c).to_pylist() for c in ("part_seq", "start_ns", "fixture_id")]
    for seq, start, fixture in zip(*columns, strict=True):
        day = "2025-12-06" if start < T0 + DAY else "2025-12-07"
        label[seq] = f"date={day}/fixture={fixture}"
    want: dict[str, list[dict[str, object]]] = {}
    for row in table.to_pylist():
        key = label.get(row["part_seq"], "date=unknown/fixture=unknown")
        want.setdefault(key, []).append(row)
    return want


@pytest.mark.parametrize(
    ("fixtures", "days", "seqs"),
    [
        (["FX-01"] * 4, [0] * 4, [0, 0, 1, 2, 2, 3]),  # one partition
        (["FX-01", "FX-02"] * 3, [0] * 6, [0, 1, 1, 2, 3, 4, 5, 5, 5]),  # alternating
        (["FX-01", "FX-02", "FX-01"], [0, 0, 1], [2, 0, 1, 2, 0]),  # two days, rows unsorted
        (["FX-01", "FX-02"], [0, 0], [0, 7, 1, 7, 0]),  # part 7 unknown
    ],
)
def test_each_row_lands_in_its_part_s_partition_in_order(
    fixtures: list[str], days: list[int], seqs: list[int]
) -> None:
    parts = _parts(fixtures, days)  # type: ignore[arg-type]
    table = _rows(np.asarray(seqs, dtype=np.int64))
    got = split_partitions("path", table, "abc", parts)
    want = _by_filter(table, parts)
    assert [rel.split("/log=")[0] for rel, _ in got] == [f"path/{k}" for k in sorted(want)]
    for rel, rows in got:
        assert rows.schema == table.schema
        assert rows.to_pylist() == want[rel.split("/", 1)[1].split("/log=")[0]]
    if len(want) == 1:
        assert got[0][1] is table  # not copied


def test_an_empty_table_keeps_its_schema_in_the_unknown_partition() -> None:
    table = _rows(np.empty(0, dtype=np.int64))
    [(rel, rows)] = split_partitions("path", table, "abc", _parts(["FX-01"], [0]))
    assert rel == "path/date=unknown/fixture=unknown/log=abc/part-0.parquet"
    assert rows.schema == table.schema and rows.num_rows == 0
