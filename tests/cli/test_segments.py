"""A long log is read and corrected in segments; the result equals reading it whole."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest

from correct import CorrectConfig
from ingest.reader import LogReader, read_log
from ingest.schema import Role
from ingest.writer import write_log
from posetrail.pipeline import process_log
from posetrail.simulate import SimConfig, simulate_shift
from posetrail.store import read_dataset


@pytest.fixture(scope="module")
def log(tmp_path_factory) -> Path:
    shift = simulate_shift(SimConfig(n_parts=24, seed=11))
    path = tmp_path_factory.mktemp("seg") / "shift.mcap"
    write_log(shift.tables, path, "ros2", chunk_size=64 * 1024)
    return path


def test_segments_concatenate_to_the_whole_log(log: Path) -> None:
    whole = read_log(log)
    reader = LogReader(log, segment_rows=5_000)
    got: dict[Role, list[pa.Table]] = {role: [] for role in Role}
    for segment in reader.segments():
        for role, table in segment.items():
            got[role].append(table)
    assert reader.n_segments > 5
    assert reader.report == whole.report
    for role in Role:
        table = pa.concat_tables(got[role])
        assert table.equals(whole.tables[role]), role


def _sorted(table: pa.Table, keys: list[str]) -> pa.Table:
    return table.drop_columns(["log"]).sort_by([(k, "ascending") for k in keys])


def test_segmented_run_writes_the_same_store(log: Path, tmp_path: Path) -> None:
    stores = {}
    for label, rows in (("whole", None), ("segmented", 5_000)):
        stores[label] = tmp_path / label
        outcome = process_log(
            log, stores[label], CorrectConfig(), recording=False, segment_rows=rows
        )
        assert outcome.result.parts.num_rows == 24
    keys = {
        "parts": ["part_seq"],
        "features": ["part_seq", "feature_id"],
        "programs": ["part_seq", "index"],
        "path": ["part_seq", "log_time_ns"],
    }
    for dataset, by in keys.items():
        a = _sorted(read_dataset(stores["whole"], dataset), by)
        b = _sorted(read_dataset(stores["segmented"], dataset), by)
        assert a.num_rows == b.num_rows > 0, dataset
        assert a.column_names == b.column_names
        for name in a.column_names:
            x, y = a.column(name), b.column(name)
            if pa.types.is_floating(x.type):
                np.testing.assert_allclose(
                    y.to_numpy(zero_copy_only=False),
                    x.to_numpy(zero_copy_only=False),
                    rtol=0,
                    atol=1e-9,
                    err_msg=f"{dataset}.{name}",
                )
            elif (dataset, name) == ("path", "segment"):
                # The nearest segment is ambiguous where two are equally near (the
                # contour's start and end meet): the deviation, checked above, agrees.
                same = np.asarray(x.to_pylist()) == np.asarray(y.to_pylist())
                assert same.mean() > 0.99
            else:
                assert x.to_pylist() == y.to_pylist(), f"{dataset}.{name}"
