"""``posetrail trace``: one part's runs across a store of many logs, as one recording."""

from __future__ import annotations

import json
import subprocess
import sys
from collections import defaultdict
from pathlib import Path
from typing import Any

import pyarrow as pa
import pytest
from rerun.chunk import RrdReader

from correct import schema
from posetrail.audit import trace as trace_mod
from posetrail.audit.trace import UnknownPartError, closest_part_ids, find_part, trace_part
from posetrail.cli import main
from replay import part_entity_path
from tests.replay.builders import (
    Tables,
    build_tables,
    feature_rows,
    part_row,
    path_rows,
    sha_of,
    synthetic_log,
    write_store,
)

RERUN = Path(sys.executable).parent / "rerun"
SHA_A, SHA_B = sha_of("shift A"), sha_of("shift B")


def _with_rerun(t: Tables) -> Tables:
    """Log A: P-1 runs again later in the same log (part_seq 5), with two points."""
    again = part_row("P-1", 5, px_mm=3.0)
    return Tables(
        pa.concat_tables([t.parts, pa.Table.from_pylist([again], schema=schema.PARTS)]),
        pa.concat_tables(
            [t.features, pa.Table.from_pylist(feature_rows("P-1", 5)[:2], schema=schema.FEATURES)]
        ),
        t.programs,
        pa.concat_tables(
            [
                t.path,
                pa.Table.from_pylist(path_rows("P-1", 5, again["start_ns"], 7), schema=schema.PATH),
            ]
        ),
    )


def _log_b() -> Tables:
    """Log B, a later shift: P-1 once more (part_seq 0, as P-1 was in log A) and P-9."""
    day = 86_400_000_000_000
    p1 = part_row("P-1", 0, start_ns=part_row("x", 0)["start_ns"] + day, px_mm=-2.0)
    p9 = part_row("P-9", 1)
    return Tables(
        pa.Table.from_pylist([p1, p9], schema=schema.PARTS),
        pa.Table.from_pylist(
            [*feature_rows("P-1", 0)[:3], *feature_rows("P-9", 1)], schema=schema.FEATURES
        ),
        schema.PROGRAMS.empty_table(),
        pa.Table.from_pylist(path_rows("P-1", 0, p1["start_ns"], 4), schema=schema.PATH),
    )


@pytest.fixture(scope="module")
def store(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("store") / "store"
    write_store(root, [(SHA_A, _with_rerun(build_tables())), (SHA_B, _log_b())])
    return root


def _entities(path: Path) -> dict[str, list[pa.RecordBatch]]:
    out: dict[str, list[pa.RecordBatch]] = defaultdict(list)
    for chunk in RrdReader(path).stream():
        out[chunk.entity_path].append(chunk.to_record_batch())
    return out


def _cells(batches: list[pa.RecordBatch], name: str) -> list[Any]:
    return [c for b in batches if name in b.schema.names for c in b.column(name).to_pylist()]


def test_trace_finds_every_run_across_logs(
    store: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    rrd = tmp_path / "p1.rrd"
    assert main(["trace", "P-1", "--store", str(store), "--rrd", str(rrd)]) == 0
    out = capsys.readouterr().out
    assert "part 'P-1': 3 run(s) in 2 log(s)" in out
    assert f"recording: {rrd}" in out

    done = subprocess.run([str(RERUN), "rrd", "verify", str(rrd)], capture_output=True, check=False)
    assert done.returncode == 0, done.stderr
    batches = _entities(rrd)
    first, second, third = (part_entity_path(p) for p in ("P-1", "P-1#2", "P-1#3"))
    assert {first, second, third} <= set(batches)
    assert not any("P-9" in e or "etc" in e for e in batches)  # only this part
    # Runs in time order: log A seq 0, log A seq 5 (re-run), then log B a day later.
    info = {e: batches[e] for e in (first, second, third)}
    assert [_cells(info[e], "source_part_seq") for e in info] == [[["0"]], [["5"]], [["0"]]]
    logs = [_cells(info[e], "log")[0][0] for e in info]
    assert logs == [SHA_A[:16], SHA_A[:16], SHA_B[:16]]
    # Each run shows its own points: 3 inliers, 2 (the re-run), 3 (log B, no outlier).
    counts = [
        len(_cells(batches[f"{e}/nominal/features/measured"], "Points3D:labels")[0])
        for e in (first, second, third)
    ]
    assert counts == [3, 2, 3]
    strips = _cells(batches[f"{second}/paths/executed"], "LineStrips3D:strips")
    assert len(strips[0][0]) == 7
    rms = [b for b in batches["/metrics/offset/px_mm"] if "part" in b.schema.names]
    assert [v for b in rms for (v,) in b.column("Scalars:scalars").to_pylist()] == [
        1.0,
        3.0,
        -2.0,
    ]
    (prop,) = batches["/__properties/lineage"]
    lineage = {k: v[0] for k, v in prop.to_pylist()[0].items() if isinstance(v, list) and v}
    assert lineage["source_sha256"] == f"{SHA_A}; {SHA_B}"
    assert lineage["runs"] == "3"
    assert [r["log"] for r in json.loads(lineage["run_sources"])] == [
        SHA_A[:16],
        SHA_A[:16],
        SHA_B[:16],
    ]
    assert json.loads(lineage["ingest"])[0]["messages_read"] == 10


def test_the_program_ends_fast_with_every_output_complete(store: Path, tmp_path: Path) -> None:
    # As the program, `trace` skips the interpreter's teardown (os._exit): stdout must
    # be flushed and the recording closed and in place by then, and errors still exit 1.
    rrd = tmp_path / "p1.rrd"
    proc = subprocess.run(
        [sys.executable, "-m", "posetrail", "trace", "P-1", "--store", str(store),
         "--rrd", str(rrd)],
        capture_output=True, text=True, check=False,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    assert "part 'P-1': 3 run(s) in 2 log(s)" in proc.stdout
    assert proc.stdout.rstrip().splitlines()[-1].startswith(f"recording: {rrd}")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["p1.rrd"]  # no temporary left
    in_process = tmp_path / "in-process" / "p1.rrd"
    in_process.parent.mkdir()
    trace_part(store, "P-1", in_process)
    done = subprocess.run(
        [str(RERUN), "rrd", "compare", "--unordered", str(in_process), str(rrd)],
        capture_output=True, text=True, timeout=60, check=False,
    )  # fmt: skip
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]
    proc = subprocess.run(
        [sys.executable, "-m", "posetrail", "trace", "P-l", "--store", str(store)],
        capture_output=True, text=True, check=False, cwd=tmp_path,
    )  # fmt: skip
    assert proc.returncode == 1 and "closest matches: 'P-1'" in proc.stderr


def test_untrusted_id_is_traced_safely(store: Path, tmp_path: Path) -> None:
    nasty = "../../etc/x y"
    result = trace_part(store, nasty, tmp_path / "nasty.rrd")
    assert result.runs.runs == 1
    assert result.entities == (part_entity_path(nasty),)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["nasty.rrd"]
    assert trace_mod.default_rrd(nasty).name == "trace-etc_x_y.rrd"


def test_unknown_part_lists_closest_matches(
    store: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["trace", "P-l", "--store", str(store), "--rrd", "x.rrd"]) == 1
    err = capsys.readouterr().err
    assert "part 'P-l' is not in the store" in err
    assert "closest matches: 'P-1', 'P-3', 'P-9'" in err
    with pytest.raises(UnknownPartError) as info:
        find_part(store, "p-9")
    assert info.value.suggestions[0] == "P-9"  # case-insensitive substring first
    assert closest_part_ids(store, "zzzzzz") == []


def test_not_a_store_is_a_usage_error(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["trace", "P-1", "--store", str(tmp_path / "nothing")]) == 2
    assert "is not a posetrail store" in capsys.readouterr().err


def test_open_spawns_a_detached_loopback_viewer(
    store: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    calls: list[tuple[list[str], dict[str, Any]]] = []

    class FakePopen:
        pid = 4242

        def __init__(self, args: list[str], **kw: Any) -> None:
            calls.append((args, kw))

    monkeypatch.setattr(trace_mod.subprocess, "Popen", FakePopen)
    rrd = tmp_path / "o.rrd"
    assert main(["trace", "P-9", "--store", str(store), "--rrd", str(rrd), "--open"]) == 0
    ((args, kw),) = calls
    assert args[1:] == ["--bind", "127.0.0.1", str(rrd)]
    assert Path(args[0]).name == "rerun"
    assert kw["start_new_session"] is True


@pytest.mark.slow
def test_trace_in_a_store_of_100k_parts_finds_the_one_run(tmp_path: Path) -> None:
    """The part among 100k in five logs, with its own rows only (its speed against a full
    scan is bench/trace.py's to measure, not a test's)."""
    per_log, logs = 20_000, 5
    write_store(
        tmp_path,
        [
            (sha_of(f"big {i}"), synthetic_log(per_log, prefix=f"L{i}", seed=i, path_per_part=2))
            for i in range(logs)
        ],
    )
    result = trace_part(tmp_path, "L3-0012345", tmp_path / "t.rrd")
    assert result.runs.runs == 1
    assert set(result.runs.features.column("part_id").to_pylist()) == {"L3-0012345"}
    assert result.runs.features.num_rows == 3
    assert result.runs.path.num_rows == 2
