"""write_recording: through the real rerun writer, read back with rerun.chunk.RrdReader."""

from __future__ import annotations

import math
import re
import subprocess
import sys
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pytest
from rerun.chunk import RrdReader

from correct import schema
from replay import (
    MissingColumnsError,
    RecordingSummary,
    ReplayError,
    fixture_entity_path,
    part_entity_path,
    write_recording,
)
from tests.replay.builders import NASTY_ID, Tables, build_tables, feature_rows, part_row

RERUN = Path(sys.executable).parent / "rerun"
LINEAGE = {"posetrail_version": "0.1.0", "config_hash": "cfg0", "source_file": "shift.mcap"}
PART = "/world/part"  # the shift layout: every part's rows under one subtree
P1 = part_entity_path("P-1")  # the one-part layout: a subtree per part
NASTY = part_entity_path(NASTY_ID)
P3 = part_entity_path("P-3")
PART_ENTITIES = (
    "",
    "/nominal",
    "/actual",
    "/nominal/features/nominal",
    "/nominal/features/measured",
    "/nominal/features/outliers",
    "/nominal/features/residuals",
    "/paths/nominal",
    "/paths/corrected",
    "/paths/executed",
)


def _write(tmp_path: Path, tables: Tables, **kw: Any) -> RecordingSummary:
    return write_recording(tmp_path / "shift.rrd", **tables.kwargs(), lineage=LINEAGE, **kw)


def _batches(path: Path) -> dict[str, list[pa.RecordBatch]]:
    out: dict[str, list[pa.RecordBatch]] = defaultdict(list)
    for chunk in RrdReader(path).stream():
        out[chunk.entity_path].append(chunk.to_record_batch())
    return out


def _column(batches: list[pa.RecordBatch], name: str) -> list[Any]:
    """All cells of one component over an entity's chunks, ordered by `part` then row."""
    rows: list[tuple[int, Any]] = []
    for b in batches:
        if name in b.schema.names:
            seq = b.column("part").to_pylist() if "part" in b.schema.names else [-1] * b.num_rows
            rows.extend(zip(seq, b.column(name).to_pylist(), strict=True))
    return [cell for _, cell in sorted(rows, key=lambda r: r[0])]


def _rows_at(batches: list[pa.RecordBatch], seq: int) -> list[dict[str, Any]]:
    """The rows of one entity at part ``seq``, as {component: cell}."""
    rows = []
    for b in batches:
        if "part" in b.schema.names:
            rows += [r for r in b.to_pylist() if r["part"] == seq]
    return rows


def _at(batches: list[pa.RecordBatch], name: str, seq: int) -> Any:
    """The cell of component ``name`` at part ``seq``: the part's own row (exactly one);
    ``None`` where that row is a Clear."""
    (row,) = _rows_at(batches, seq)
    return row.get(name)


def _cleared_at(batches: list[pa.RecordBatch], seq: int) -> bool:
    (row,) = _rows_at(batches, seq)
    return row.get("Clear:is_recursive") is not None


def _rrd(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [str(RERUN), "rrd", *args], capture_output=True, text=True, timeout=60, check=False
    )


@pytest.fixture(scope="module")
def written(tmp_path_factory: pytest.TempPathFactory) -> tuple[RecordingSummary, dict[str, Any]]:
    import rerun as rr

    rr.set_strict_mode(True)
    summary = write_recording(
        tmp_path_factory.mktemp("rec") / "shift.rrd",
        **build_tables().kwargs(),
        lineage=LINEAGE,
        max_path_points_per_part=10,
    )
    return summary, _batches(summary.path)


@pytest.fixture(scope="module")
def per_part(tmp_path_factory: pytest.TempPathFactory) -> tuple[RecordingSummary, dict[str, Any]]:
    """The same shift in the one-part layout (what `trace` writes): a subtree per part."""
    import rerun as rr

    rr.set_strict_mode(True)
    summary = write_recording(
        tmp_path_factory.mktemp("rec") / "parts.rrd",
        **build_tables().kwargs(),
        lineage=LINEAGE,
        max_path_points_per_part=10,
        layout="part",
    )
    return summary, _batches(summary.path)


def test_file_verifies_and_has_blueprint(written: tuple[RecordingSummary, Any]) -> None:
    summary, _ = written
    done = _rrd("verify", str(summary.path))
    assert done.returncode == 0, done.stderr
    reader = RrdReader(summary.path)
    (rec,) = reader.recordings()
    assert rec.application_id == "posetrail"
    assert rec.recording_id == summary.recording_id
    assert len(reader.blueprints()) == 1
    reader.store()  # needs the footer/manifest: the file was closed properly
    assert summary.size_bytes == summary.path.stat().st_size


def test_entity_tree_and_row_counts_match_file(written: tuple[RecordingSummary, Any]) -> None:
    summary, batches = written
    expected = {
        "/world",
        "/world/robot/tcp",
        fixture_entity_path("F1"),
        fixture_entity_path("F/2 [a]"),
        "/status",
        "/notes/replay",
        "/notes/lineage",
        "/metrics/fit/rms_mm",
        "/metrics/path/max_mm",
        "/metrics/angles/A_deg",
        "/metrics/offset/pz_mm",
        "/metrics/deviation/executed_mm",
    }
    expected |= {PART + e for e in PART_ENTITIES}
    assert expected <= set(summary.entity_paths)
    # A shift is not a subtree per part: every part is a row of the same few entities.
    assert not [e for e in summary.entity_paths if e.startswith("/world/parts")]
    assert dict(summary.part_entities) == dict.fromkeys((0, 1, 2), PART)
    # Each of them has exactly one row at each part: the part's own, or a Clear so that
    # the previous part's thing does not linger in the 3-D view.
    for e in PART_ENTITIES:
        for seq in (0, 1, 2):
            assert len(_rows_at(batches[PART + e], seq)) == 1, (e, seq)
        assert not _cleared_at(batches[PART + e], 0), e
    assert [_at(batches[PART], "part_id", q) for q in (0, 1, 2)] == [["P-1"], [NASTY_ID], ["P-3"]]
    # Degenerate part: placed (T_W_O is known) but no actual frame, fit or planned path.
    assert _at(batches[f"{PART}/nominal/features/measured"], "Points3D:positions", 2)
    for missing in ("actual", "nominal/features/residuals", "paths/corrected"):
        assert _cleared_at(batches[f"{PART}/{missing}"], 2), missing
    for entity, n in summary.rows.items():
        assert sum(b.num_rows for b in batches[entity]) == n, entity
    assert summary.parts == 3
    assert summary.unmatched_rows == {"features": 1, "programs": 0, "path": 0}


def test_untrusted_ids_are_escaped(
    written: tuple[RecordingSummary, Any], per_part: tuple[RecordingSummary, Any]
) -> None:
    assert not any("etc" in e for e in written[1])  # the shift: ids are values, not paths
    summary, batches = per_part
    for part in (P1, NASTY, P3):
        assert part in summary.entity_paths
    assert {PART + e for e in PART_ENTITIES} <= {
        e.replace(NASTY, PART) for e in summary.entity_paths
    }
    assert NASTY == "/world/parts/..\\/..\\/etc\\/x\\ y"
    assert fixture_entity_path("F/2 [a]") == "/world/fixtures/F\\/2\\ \\[a\\]/nominal"
    # rerun parsed the id as one segment: the file shows exactly the escaped path ...
    assert f"{NASTY}/actual" in batches
    # ... and no path climbs out of /world/parts or splits the id into segments.
    segments = {tuple(re.split(r"(?<!\\)/", e)[1:]) for e in batches}
    parts = {seg[2] for seg in segments if seg[:2] == ("world", "parts") and len(seg) > 2}
    assert parts == {"P-1", "P-3", "..\\/..\\/etc\\/x\\ y"}
    assert not any(".." in seg or "etc" in seg for seg in segments)
    assert part_entity_path("") != part_entity_path("x")
    assert part_entity_path("a/b") != part_entity_path("a") + "/b"


def test_one_part_layout_has_a_subtree_per_part(per_part: tuple[RecordingSummary, Any]) -> None:
    summary, batches = per_part
    for part in (P1, NASTY):
        assert {part + e for e in PART_ENTITIES} <= set(summary.entity_paths)
    assert summary.part_entities == {0: P1, 1: NASTY, 2: P3}
    assert f"{P3}/nominal/features/measured" in summary.entity_paths
    for missing in ("actual", "nominal/features/residuals", "paths/corrected"):
        assert f"{P3}/{missing}" not in summary.entity_paths
    for entity, n in summary.rows.items():
        assert sum(b.num_rows for b in batches[entity]) == n, entity
    # The previous part is cleared (recursively) when the next one starts.
    assert _column(batches[P1], "Clear:is_recursive") == [[True]]
    assert _at(batches[P1], "Clear:is_recursive", 1) == [True]
    (labels,) = _column(batches[f"{P1}/nominal/features/measured"], "Points3D:labels")
    assert labels == ["hole 0 0.010 mm", "hole 1 0.010 mm", "hole 2 0.010 mm"]
    (t_w_m,) = _column(batches[f"{P1}/actual"], "Transform3D:translation")
    np.testing.assert_allclose(t_w_m[0], [998.0, 1.0, 500.0], atol=1e-3)


def test_actual_frame_is_T_W_O_times_T_O_M(written: tuple[RecordingSummary, Any]) -> None:
    _, batches = written
    # T_W_O: 90° about z, (1000, 0, 500); T_O_M: identity rotation, t = (1, 2, 0).
    t_w_m = _at(batches[f"{PART}/actual"], "Transform3D:translation", 0)
    np.testing.assert_allclose(t_w_m[0], [998.0, 1.0, 500.0], atol=1e-3)
    q_xyzw = _at(batches[f"{PART}/actual"], "Transform3D:quaternion", 0)
    c = math.cos(math.pi / 4)
    np.testing.assert_allclose(q_xyzw[0], [0.0, 0.0, c, c], atol=1e-6)  # xyzw in rerun
    t_w_o = _at(batches[f"{PART}/nominal"], "Transform3D:translation", 0)
    np.testing.assert_allclose(t_w_o[0], [1000.0, 0.0, 500.0])
    assert _at(batches[f"{PART}/nominal"], "TransformAxes3D:axis_length", 0) == [25.0]
    assert _at(batches[f"{PART}/actual"], "TransformAxes3D:axis_length", 1) == [40.0]
    # The fixture frame carries each of its parts' T_W_O (P-1, then P-3 on `part` only).
    assert len(_column(batches[fixture_entity_path("F1")], "Transform3D:translation")) == 2


def test_features_outliers_and_residual_arrows(written: tuple[RecordingSummary, Any]) -> None:
    _, batches = written
    base = f"{PART}/nominal/features"
    # One label per feature, on the measured point, with the true residual.
    labels = _at(batches[f"{base}/measured"], "Points3D:labels", 0)
    assert labels == ["hole 0 0.010 mm", "hole 1 0.010 mm", "hole 2 0.010 mm"]
    assert len(_at(batches[f"{base}/measured"], "Points3D:positions", 0)) == 3
    assert _at(batches[f"{base}/measured"], "feature_id", 0) == ["hole 0", "hole 1", "hole 2"]
    outliers = _at(batches[f"{base}/outliers"], "Points3D:labels", 0)
    assert outliers == ["hole 3 outlier 0.500 mm"]
    assert not _column(batches[f"{base}/nominal"], "Points3D:labels")
    nominal = _at(batches[f"{base}/nominal"], "Points3D:positions", 0)
    np.testing.assert_allclose(nominal, [[0, 0, 0], [100, 0, 0], [100, 50, 0], [0, 50, 0]])
    vectors = _at(batches[f"{base}/residuals"], "Arrows3D:vectors", 0)
    np.testing.assert_allclose(vectors[0], [0.01 * 100, 0, 0], rtol=1e-5)  # ×100 by default
    assert len(vectors) == 4
    assert not _column(batches[f"{base}/residuals"], "Arrows3D:labels")
    residuals = _at(batches[f"{base}/residuals"], "residual_mm", 0)  # selection panel
    assert residuals[0] == pytest.approx(0.01)
    colours = _at(batches[f"{base}/residuals"], "Arrows3D:colors", 0)
    assert colours[3] != colours[0]  # the outlier's arrow stands out
    # The next part's rows are its own points, not the first part's.
    assert len(_at(batches[f"{base}/nominal"], "Points3D:positions", 1)) == 4


def test_paths_sorted_and_decimated(written: tuple[RecordingSummary, Any]) -> None:
    summary, batches = written
    corrected = _at(batches[f"{PART}/paths/corrected"], "LineStrips3D:strips", 0)
    np.testing.assert_allclose(np.asarray(corrected[0])[:, 0], [1000.5, 1010.5, 1020.5])
    nominal = _at(batches[f"{PART}/paths/nominal"], "LineStrips3D:strips", 0)
    np.testing.assert_allclose(np.asarray(nominal[0])[:, 0], [1000, 1010, 1020])
    executed = _at(batches[f"{PART}/paths/executed"], "LineStrips3D:strips", 0)
    strip = np.asarray(executed[0])
    assert strip.shape == (10, 3)
    assert len(_at(batches[f"{PART}/paths/executed"], "LineStrips3D:strips", 2)[0]) == 10
    np.testing.assert_allclose(strip[[0, -1], 0], [1000.0, 1020.0], rtol=1e-6)  # ends kept
    assert summary.path_decimated
    assert summary.path_samples_total == 110
    assert summary.path_samples_written == 30  # 10 per part
    tcp = [b for b in batches["/world/robot/tcp"] if "time" in b.schema.names]
    assert sum(b.num_rows for b in tcp) == 30
    # Deviation only where the corrected path exists (P-3 has nulls).
    assert sum(b.num_rows for b in batches["/metrics/deviation/executed_mm"]) == 20 + 1
    ((note,),) = _column(batches["/notes/replay"], "TextDocument:text")
    assert "decimated for display" in note and "30 of 110" in note


def test_series_status_and_timelines(written: tuple[RecordingSummary, Any]) -> None:
    _, batches = written
    rms = [b for b in batches["/metrics/fit/rms_mm"] if "part" in b.schema.names]
    assert sum(b.num_rows for b in rms) == 2  # the degenerate part has no fit: skipped
    (b,) = rms
    assert b.column("part").to_pylist() == [0, 1]
    assert b.schema.field("time").type == pa.timestamp("ns")
    assert b.column("time").cast(pa.int64()).to_pylist() == [
        part_row("x", 0)["start_ns"],
        part_row("x", 1)["start_ns"],
    ]
    np.testing.assert_allclose(
        [v for (v,) in b.column("Scalars:scalars").to_pylist()], [0.02, 0.03]
    )
    status = batches["/status"]
    text = [t for (t,) in _column(status, "TextLog:text")]
    level = [lv for (lv,) in _column(status, "TextLog:level")]
    assert text[1] == f"{NASTY_ID}: out_of_tolerance [lsq6] — fit_max_mm 0.8 > 0.5"
    assert level == ["INFO", "WARN", "WARN"]
    # P-3 has no start time: its status row is on `part` only, not at time 0.
    no_time = [b for b in status if "time" not in b.schema.names]
    assert [b.column("part").to_pylist() for b in no_time] == [[2]]
    # The part's identity is on its row of /world/part (its status, label and lineage).
    assert _at(batches[PART], "status", 1) == ["out_of_tolerance"]
    assert _at(batches[PART], "label", 2) == ["P-3"]
    assert _at(batches[PART], "source_sha256", 0) == ["ab" * 32]


def test_lineage_property_and_document(written: tuple[RecordingSummary, Any]) -> None:
    _, batches = written
    (prop,) = batches["/__properties/lineage"]
    assert prop.column("config_hash").to_pylist() == [["cfg0"]]
    ((doc,),) = _column(batches["/notes/lineage"], "TextDocument:text")
    assert "| source_file | shift.mcap |" in doc


def test_rewrite_is_atomic_and_reproducible(tmp_path: Path, tables: Tables) -> None:
    first = _write(tmp_path, tables)
    copy = tmp_path / "first.rrd"
    copy.write_bytes(first.path.read_bytes())
    second = _write(tmp_path, tables)  # replaces the existing file
    assert second.recording_id == first.recording_id  # derived from the lineage
    assert sorted(p.name for p in tmp_path.iterdir()) == ["first.rrd", "shift.rrd"]  # no temp
    done = _rrd("compare", str(copy), str(second.path))
    assert done.returncode == 0, done.stderr
    assert not second.path_decimated
    one = tables.kwargs() | {"parts": tables.parts.slice(0, 1)}  # a per-part recording
    assert write_recording(tmp_path / "one.rrd", **one, lineage=LINEAGE).recording_id != (
        first.recording_id
    )
    assert second.path_samples_written == second.path_samples_total == 110


def test_empty_tables(tmp_path: Path) -> None:
    empty = Tables(
        *(s.empty_table() for s in (schema.PARTS, schema.FEATURES, schema.PROGRAMS, schema.PATH))
    )
    summary = write_recording(tmp_path / "empty.rrd", **empty.kwargs(), lineage={})
    assert summary.parts == 0
    assert _rrd("verify", str(summary.path)).returncode == 0


def test_nan_geometry_is_skipped(tmp_path: Path) -> None:
    bad = part_row("bad", 0, T_W_O_qw=0.0, T_W_O_qz=0.0, qw=math.nan)
    t = build_tables()
    parts = pa.concat_tables(
        [t.parts, pa.Table.from_pylist([bad | {"part_seq": 9}], schema=schema.PARTS)]
    )
    summary = write_recording(
        tmp_path / "nan.rrd", **(t.kwargs() | {"parts": parts}), lineage=LINEAGE
    )
    batches = _batches(summary.path)
    assert _at(batches[PART], "part_id", 9) == ["bad"]  # info only: nothing can be placed
    for e in PART_ENTITIES[1:]:
        assert _cleared_at(batches[PART + e], 9), e
    assert _rrd("verify", str(summary.path)).returncode == 0


def test_input_errors(tmp_path: Path, tables: Tables) -> None:
    with pytest.raises(MissingColumnsError, match=r"parts table lacks column.*fit_rms_mm"):
        write_recording(
            tmp_path / "x.rrd",
            **(tables.kwargs() | {"parts": tables.parts.drop_columns(["fit_rms_mm"])}),
            lineage={},
        )
    dup = pa.concat_tables([tables.parts, tables.parts.slice(0, 1)])
    with pytest.raises(ReplayError, match="part_seq not unique in parts: 1;"):
        write_recording(tmp_path / "x.rrd", **(tables.kwargs() | {"parts": dup}), lineage={})
    with pytest.raises(ReplayError, match="max_path_points_per_part must be >= 2"):
        _write(tmp_path, tables, max_path_points_per_part=1)
    with pytest.raises(ReplayError, match="output directory does not exist"):
        write_recording(tmp_path / "no" / "x.rrd", **tables.kwargs(), lineage={})
    assert list(tmp_path.iterdir()) == []  # nothing half-written


def test_rerun_of_same_part_id_gets_distinct_entity(tmp_path: Path) -> None:
    """A part re-run under the same serial number: matched by part_seq, shown as `#2`."""
    t = build_tables()
    again = part_row("P-1", 5, px_mm=3.0)
    parts = pa.concat_tables([t.parts, pa.Table.from_pylist([again], schema=schema.PARTS)])
    features = pa.concat_tables(
        [t.features, pa.Table.from_pylist(feature_rows("P-1", 5)[:2], schema=schema.FEATURES)]
    )
    summary = write_recording(
        tmp_path / "rerun.rrd",
        **(t.kwargs() | {"parts": parts, "features": features}),
        lineage=LINEAGE,
    )
    batches = _batches(summary.path)
    measured = batches[f"{PART}/nominal/features/measured"]
    labels = _at(measured, "Points3D:labels", 5)
    assert [x.split()[1] for x in labels] == ["0", "1"]  # its own two points, not P-1's four
    assert [x.split()[1] for x in _at(measured, "Points3D:labels", 0)] == ["0", "1", "2"]
    assert _at(batches[PART], "label", 5) == ["P-1#2"]
    assert _at(batches[PART], "part_seq", 5) == [5]
    text = [t for (t,) in _column(batches["/status"], "TextLog:text")]
    assert text[-1].startswith("P-1#2: ok")
    assert _rrd("verify", str(summary.path)).returncode == 0
    # In the one-part layout each run is its own subtree.
    traced = write_recording(
        tmp_path / "runs.rrd",
        **(t.kwargs() | {"parts": parts, "features": features}),
        lineage=LINEAGE,
        layout="part",
    )
    second = part_entity_path("P-1#2")
    assert traced.part_entities[0] == P1
    assert traced.part_entities[5] == second
    batches = _batches(traced.path)
    (labels,) = _column(batches[f"{second}/nominal/features/measured"], "Points3D:labels")
    assert [x.split()[1] for x in labels] == ["0", "1"]
    assert _column(batches[second], "part_seq") == [[5]]


def test_one_part_gets_the_part_layout(tmp_path: Path, tables: Tables) -> None:
    """A trace (every part with one part_id): summary table and residual bar chart, its
    own application id; the shift layout has neither."""
    one = tables.kwargs() | {"parts": tables.parts.slice(0, 1)}
    summary = write_recording(tmp_path / "one.rrd", **one, lineage=LINEAGE)
    batches = _batches(summary.path)
    (rec,) = RrdReader(summary.path).recordings()
    assert rec.application_id == "posetrail-part"
    (doc,) = _column(batches["/part/summary"], "TextDocument:text")
    assert doc[0].startswith(f"## {NASTY_ID}: out_of_tolerance")
    assert "| fit_max_mm | 0.06 | 0.5 | ✗ over |" in doc[0]  # the gate it failed, its limit
    assert "| fit_rms_mm | 0.03 |  | ✓ |" in doc[0]
    assert "| hole 3 | point | 0.5001 | outlier |" in doc[0]
    (bars,) = _column(batches["/part/residual_mm"], "BarChart:values")
    assert len(bars) == 1
    # The camera's frame: T_W_O's rotation, at the part's bounding box.
    assert _column(batches["/world/focus"], "Transform3D:translation")
    shift = write_recording(tmp_path / "shift.rrd", **tables.kwargs(), lineage=LINEAGE)
    assert not {"/part/summary", "/part/residual_mm"} & set(shift.entity_paths)
    assert "/world/focus" in shift.entity_paths


def _rows(path: Path) -> dict[str, list[str]]:
    """Every entity's rows (row ids and the wall-clock start time dropped), as sorted
    reprs: the data, whatever the chunking."""
    drop = {"rerun.controls.RowId", "RecordingInfo:start_time"}
    out: dict[str, list[str]] = defaultdict(list)
    for entity, batches in _batches(path).items():
        for b in batches:
            keep = [n for n in b.schema.names if n not in drop]
            out[entity] += [repr(sorted(r.items())) for r in b.select(keep).to_pylist()]
    return {k: sorted(v) for k, v in out.items()}


def test_rows_sent_in_pieces_hold_the_same_data(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A shift goes to rerun in pieces of at most SEND_ROWS samples and SEND_PARTS parts
    (rerun's memory for a sent chunk is several times its size: pieces keep the peak
    flat with the shift's length). Pieces of 3 samples and 2 parts hold exactly the rows
    of the whole sends, in more chunks."""
    import replay.recording as rec

    tables = build_tables()
    whole = _write(tmp_path, tables, max_path_points_per_part=10)
    (tmp_path / "whole").mkdir()
    whole_path = whole.path.rename(tmp_path / "whole" / "shift.rrd")
    monkeypatch.setattr(rec, "SEND_ROWS", 3)
    monkeypatch.setattr(rec, "SEND_PARTS", 2)
    pieces = _write(tmp_path, tables, max_path_points_per_part=10)
    assert pieces.rows == whole.rows
    assert _rows(pieces.path) == _rows(whole_path)
    tcp = "/world/robot/tcp"
    n_whole = len(_batches(whole_path)[tcp])
    n_pieces = len(_batches(pieces.path)[tcp])
    assert whole.rows[tcp] > 7 and n_pieces >= n_whole + (whole.rows[tcp] - 1) // 3 - 1
