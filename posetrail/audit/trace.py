"""``posetrail trace PART_ID``: every run of one serial number in a store, as one recording.

The store holds one hive partition per input log (``DIR/<dataset>/log=<key>/``). Finding
a part reads only the ``parts`` dataset's ``part_id`` column with a pushed-down equality
filter; the part's rows of ``features``, ``programs`` and ``path`` are then read from the
partitions of the logs it occurs in alone, filtered on ``part_id`` and ``part_seq``, and
only the columns the recording shows.

``part_seq`` is unique within one log only, so the runs of the part (re-runs in one log,
the same part in several logs) are renumbered ``0..k-1`` in time order for the recording's
``part`` timeline; each run keeps its ``log``, ``source_file`` and original
``source_part_seq`` as properties of its entity.
"""

from __future__ import annotations

import contextlib
import difflib
import json
import os
import shutil
import subprocess
import sys
import threading
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Final, TextIO

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.dataset as ds

from posetrail import __version__
from posetrail.errors import PosetrailError, UsageError
from posetrail.store import INGEST_COUNTS, LOG_KEY, Store, open_store, read_ingest, safe_name
from replay.columns import REQUIRED_COLUMNS

_DETAIL_DATASETS: Final = ("features", "programs", "path")
_STORE_PARTITIONS: Final = ("date", "fixture")  # hive keys besides the log
_SUGGESTIONS: Final = 5
_DIFFLIB_POOL: Final = 500
_LINEAGE_COLUMNS: Final = ("source_file", "source_sha256", "posetrail_version", "config_hash")


class UnknownPartError(PosetrailError):
    """The part id is not in the store; ``suggestions`` are the closest ids that are."""

    def __init__(self, part_id: str, store: str, suggestions: list[str]) -> None:
        self.part_id = part_id
        self.suggestions = suggestions
        hint = (
            "closest matches: " + ", ".join(repr(s) for s in suggestions)
            if suggestions
            else "no similar part ids"
        )
        super().__init__(f"part {part_id!r} is not in the store {store}; {hint}")


@dataclass(frozen=True)
class PartRuns:
    """Every run of one part in a store, renumbered for one recording."""

    part_id: str
    parts: pa.Table
    features: pa.Table
    programs: pa.Table
    path: pa.Table
    lineage: Mapping[str, str]
    seconds: Mapping[str, float] = field(default_factory=dict)

    @property
    def runs(self) -> int:
        return int(self.parts.num_rows)


def _dataset(store: Store, name: str) -> ds.Dataset:
    try:
        return store.dataset(name)
    except FileNotFoundError as exc:
        raise UsageError(f"{store.uri} is not a posetrail store: no {name}/ dataset in it") from exc


def closest_part_ids(store: Path | str | Store, part_id: str, n: int = _SUGGESTIONS) -> list[str]:
    """Ids in the store most like ``part_id``: substring hits first, then difflib.

    difflib over 100,000 ids takes seconds, so it only ranks the ids sharing the most
    character bigrams with ``part_id`` (a cheap set intersection each).
    """
    ids = _dataset(open_store(store), "parts").to_table(columns=["part_id"]).column("part_id")
    unique = [str(v) for v in pc.unique(ids).to_pylist() if v is not None]
    needle = part_id.casefold()
    contains = sorted(u for u in unique if needle and needle in u.casefold())[:n]
    grams = _bigrams(part_id)
    if len(unique) > _DIFFLIB_POOL:
        scores = np.fromiter((len(grams & _bigrams(u)) for u in unique), np.int64, len(unique))
        pool_idx = np.argsort(-scores, kind="stable")[:_DIFFLIB_POOL]
        pool = [unique[i] for i in pool_idx]
    else:
        pool = unique
    close = difflib.get_close_matches(part_id, pool, n=n, cutoff=0.6)
    # Equal scores come back in reverse string order; list them alphabetically instead.
    close.sort(key=lambda c: (-difflib.SequenceMatcher(None, part_id, c).ratio(), c))
    out: list[str] = []
    for candidate in [*contains, *close]:
        if candidate not in out:
            out.append(candidate)
    return out[:n]


def _bigrams(text: str) -> set[str]:
    return {text[i : i + 2] for i in range(len(text) - 1)}


def _read_rows(
    store: Store,
    name: str,
    part_id: str,
    by_log: Mapping[str, list[int]],
    columns: list[str] | None,
) -> pa.Table | None:
    """The part's rows of one dataset, from the partitions of its logs only."""
    try:
        dataset = store.dataset(name)
    except FileNotFoundError:
        return None
    names = dataset.schema.names
    wanted = [c for c in (columns if columns is not None else names) if c in names]
    wanted = list(dict.fromkeys([*wanted, LOG_KEY]))
    seqs = sorted({q for qs in by_log.values() for q in qs})
    # The log key is a hive partition: that term prunes whole files before any read.
    flt = (
        pc.field(LOG_KEY).isin(sorted(by_log))
        & (pc.field("part_id") == part_id)
        & pc.field("part_seq").isin(seqs)
    )
    return dataset.to_table(columns=wanted, filter=flt)


def _renumber(table: pa.Table, mapping: Mapping[tuple[str, int], int]) -> pa.Table:
    """Replace ``part_seq`` by the run number of ``(log, part_seq)``; drop other rows."""
    if table.num_rows == 0:
        return table
    logs = table.column(LOG_KEY).to_pylist()
    seqs = table.column("part_seq").to_pylist()
    run = [mapping.get((str(lg), int(q)), -1) for lg, q in zip(logs, seqs, strict=True)]
    new = np.asarray(run, dtype=np.int64)
    table = table.filter(pa.array(new >= 0))
    at = table.schema.get_field_index("part_seq")
    return table.set_column(at, "part_seq", pa.array(new[new >= 0], pa.int64()))


def find_part(store_location: Path | str | Store, part_id: str) -> PartRuns:
    """Read every run of ``part_id`` from the store.

    Raises
    ------
    UsageError
        Not a posetrail store.
    UnknownPartError
        No run of ``part_id``; carries the closest ids in the store.
    """
    t0 = time.perf_counter()
    store = open_store(store_location)
    parts_ds = _dataset(store, "parts")
    hits = parts_ds.to_table(
        columns=["part_id", "part_seq", LOG_KEY], filter=pc.field("part_id") == part_id
    )
    if hits.num_rows == 0:
        raise UnknownPartError(part_id, store.uri, closest_part_ids(store, part_id))
    t_find = time.perf_counter()

    by_log: dict[str, list[int]] = {}
    for key, seq in zip(
        hits.column(LOG_KEY).to_pylist(), hits.column("part_seq").to_pylist(), strict=True
    ):
        by_log.setdefault(str(key), []).append(int(seq))

    parts = _read_rows(store, "parts", part_id, by_log, None)
    assert parts is not None  # the dataset was just read
    parts = parts.drop_columns([c for c in _STORE_PARTITIONS if c in parts.column_names])
    start = parts.column("start_ns").to_pylist()
    logs = [str(v) for v in parts.column(LOG_KEY).to_pylist()]
    seqs = [int(v) for v in parts.column("part_seq").to_pylist()]
    order = sorted(
        range(parts.num_rows),
        key=lambda i: (start[i] is None, start[i] or 0, logs[i], seqs[i]),
    )
    parts = parts.take(pa.array(order, pa.int64()))
    mapping = {(logs[i], seqs[i]): run for run, i in enumerate(order)}
    parts = parts.append_column("source_part_seq", parts.column("part_seq"))
    parts = _renumber(parts, mapping)

    detail: dict[str, pa.Table] = {}
    for name in _DETAIL_DATASETS:
        columns = list(dict.fromkeys([*REQUIRED_COLUMNS[name], "part_seq"]))
        table = _read_rows(store, name, part_id, by_log, columns)
        detail[name] = _empty(columns) if table is None else _renumber(table, mapping)
    t_read = time.perf_counter()
    return PartRuns(
        part_id=part_id,
        parts=parts,
        features=detail["features"],
        programs=detail["programs"],
        path=detail["path"],
        lineage=_lineage(store, part_id, parts, sorted(by_log)),
        seconds={"find": t_find - t0, "read": t_read - t_find},
    )


def _empty(columns: list[str]) -> pa.Table:
    from correct.schema import SCHEMAS

    fields = {f.name: f for s in SCHEMAS.values() for f in s}
    return pa.schema(
        [fields.get(c, pa.field(c, pa.float64())) for c in columns]
        + [pa.field(LOG_KEY, pa.string())]
    ).empty_table()


def _lineage(store: Store, part_id: str, parts: pa.Table, keys: list[str]) -> dict[str, str]:
    """Inputs with their hashes, versions and configuration hashes of every run."""
    runs = parts.select([LOG_KEY, "source_part_seq", *_LINEAGE_COLUMNS]).to_pylist()
    ingest = read_ingest(store, ("source_file", *INGEST_COUNTS), keys)
    log_rrds: list[str] = []
    for sha in dict.fromkeys(str(r["source_sha256"]) for r in runs):
        with contextlib.suppress(ValueError, OSError, TypeError):
            manifest = store.manifest(sha)
            if manifest is not None:
                log_rrds += [store.path(f) for f in manifest.files.get("recordings", [])]

    def distinct(name: str) -> str:
        return "; ".join(dict.fromkeys(str(r[name]) for r in runs))

    return {
        "part_id": part_id,
        "runs": str(len(runs)),
        "store": store.uri,
        "trace_posetrail_version": __version__,
        "source_file": distinct("source_file"),
        "source_sha256": distinct("source_sha256"),
        "posetrail_version": distinct("posetrail_version"),
        "config_hash": distinct("config_hash"),
        "configuration": (
            "the store keeps config_hash only; the full configuration of each log is the "
            "'configuration' lineage property of its recording: "
            + ("; ".join(dict.fromkeys(log_rrds)) if log_rrds else "none found")
        ),
        "run_sources": json.dumps(runs, ensure_ascii=False, default=str),
        "ingest": json.dumps(ingest, ensure_ascii=False, default=str),
    }


def default_rrd(part_id: str) -> Path:
    return Path(f"trace-{safe_name(part_id)}.rrd")


@dataclass(frozen=True)
class TraceResult:
    runs: PartRuns
    rrd: Path
    entities: tuple[str, ...]
    seconds: Mapping[str, float]


def trace_part(store: Path | str, part_id: str, rrd: Path | None = None) -> TraceResult:
    """Find ``part_id`` in ``store`` and write its recording to ``rrd``."""
    # Importing rerun and its first stream cost ~0.5 s: do it while the store is searched.
    warm = threading.Thread(target=_warm_up_rerun, daemon=True)
    warm.start()
    runs = find_part(store, part_id)
    warm.join()
    from replay import write_recording

    out = rrd if rrd is not None else default_rrd(part_id)
    if not out.parent.is_dir():
        raise UsageError(f"output directory does not exist: {out.parent}")
    t0 = time.perf_counter()
    summary = write_recording(
        out,
        parts=runs.parts,
        features=runs.features,
        programs=runs.programs,
        path_samples=runs.path,
        lineage=runs.lineage,
    )
    seconds = {**runs.seconds, "write": time.perf_counter() - t0}
    return TraceResult(runs, out, tuple(summary.part_entities.values()), seconds)


def _warm_up_rerun() -> None:
    with contextlib.suppress(Exception):  # only a head start; the real import reports
        import replay.recording  # noqa: F401


def rerun_binary() -> str:
    """The viewer binary inside the rerun-sdk wheel (not the Python wrapper), else PATH."""
    import importlib.util

    spec = importlib.util.find_spec("rerun_cli")
    if spec is not None and spec.origin is not None:
        candidate = Path(spec.origin).parent / "rerun"
        if candidate.is_file() and os.access(candidate, os.X_OK):
            return str(candidate)
    found = shutil.which("rerun")
    if found is None:
        raise PosetrailError("the rerun viewer binary is not installed (pip install rerun-sdk)")
    return found


def open_viewer(rrd: Path) -> int:
    """Start the viewer on ``rrd`` detached from this process; returns its pid.

    The viewer hosts a local server for SDK connections; bind it to loopback only.
    """
    proc = subprocess.Popen(
        [rerun_binary(), "--bind", "127.0.0.1", str(rrd)],
        stdin=subprocess.DEVNULL,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
        close_fds=True,
    )
    return int(proc.pid)


def print_trace(result: TraceResult, *, file: TextIO | None = None) -> None:
    out = sys.stdout if file is None else file
    parts = result.runs.parts
    print(
        f"part {result.runs.part_id!r}: {result.runs.runs} run(s) in "
        f"{len(set(parts.column(LOG_KEY).to_pylist()))} log(s)",
        file=out,
    )
    for row, entity in zip(
        parts.select(
            ["part_seq", LOG_KEY, "source_part_seq", "fixture_id", "status", "status_reason"]
        ).to_pylist(),
        result.entities,
        strict=True,
    ):
        reason = f" — {row['status_reason']}" if row["status_reason"] else ""
        print(
            f"  run {row['part_seq']}: log {row[LOG_KEY]} part_seq {row['source_part_seq']}"
            f"  {row['fixture_id']}  {row['status']}{reason}  -> {entity}",
            file=out,
        )
    timing = ", ".join(f"{k} {v * 1000:.0f} ms" for k, v in result.seconds.items())
    print(f"recording: {result.rrd}  ({timing})", file=out)
