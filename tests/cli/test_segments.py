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
from posetrail.sim.shift import SimConfig, simulate_shift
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


def test_memory_knobs_do_not_change_the_configuration_hash() -> None:
    import dataclasses

    from posetrail.pipeline import config_hash

    base = CorrectConfig()
    tuned = dataclasses.replace(base, path_chunk_elements=1 << 12)
    assert config_hash(tuned) == config_hash(base)
    assert config_hash(dataclasses.replace(base, outlier_k_sigma=4.0)) != config_hash(base)


def test_rows_behind_a_cut_are_reported(log: Path, tmp_path: Path) -> None:
    """Messages written far out of log-time order land after the segment they belong to:
    the rows are kept (nothing is lost) and the report says so."""
    from mcap.reader import make_reader
    from mcap.writer import Writer

    with log.open("rb") as src:
        reader = make_reader(src)
        summary = reader.get_summary()
        assert summary is not None
        messages = [(c, m) for _s, c, m in reader.iter_messages(log_time_order=True)]
    tcp = [i for i, (c, _m) in enumerate(messages) if c.topic == "/robot/tcp_pose"]
    late = set(tcp[:300])  # the first 300 poses are written last
    order = [i for i in range(len(messages)) if i not in late] + sorted(late)
    path = tmp_path / "late.mcap"
    with path.open("wb") as fh:
        w = Writer(fh, chunk_size=16_384)
        w.start()
        ids: dict[int, int] = {}
        for cid, ch in summary.channels.items():
            sch = summary.schemas[ch.schema_id]
            sid = w.register_schema(sch.name, sch.encoding, sch.data)
            ids[cid] = w.register_channel(ch.topic, ch.message_encoding, sid)
        for i in order:
            c, m = messages[i]
            w.add_message(ids[c.id], log_time=m.log_time, data=m.data, publish_time=m.log_time)
        w.finish()
    segmented = LogReader(path, segment_rows=5_000)
    rows = sum(seg[Role.TCP_POSE].num_rows for seg in segmented.segments())
    report = segmented.report
    assert report is not None
    assert rows == len(tcp) and report.messages_lost == 0
    assert any("arrived after the segment cut" in p for p in report.problems)
    # Read whole, the same file has nothing to report: order does not matter there.
    assert not any("segment cut" in p for p in read_log(path).report.problems)
