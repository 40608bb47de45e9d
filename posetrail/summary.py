"""The one-screen summaries printed after a run and after a batch."""

from __future__ import annotations

import sys
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, TextIO

import pyarrow.compute as pc

from correct.schema import Status

from .engines.tasks import FAILED, PROCESSED, SKIPPED

if TYPE_CHECKING:
    from ingest.reader import FileReport

    from .engines.batch import BatchResult
    from .engines.tasks import LogSummary
    from .pipeline import LogOutcome

_WORST = 8
_DETAIL_LOGS = 20  # per-log lines in the batch summary before it only counts


def accounting_line(name: str, sha256: str, r: FileReport | LogSummary) -> str:
    """A log's message account, one line: ``NAME  sha256 <12 hex>  messages N read = D
    decoded + I ignored + L lost`` and ``[truncated at byte B, damaged]`` if so."""
    flags = []
    if r.truncated:
        flags.append(f"truncated at byte {r.stopped_at_byte}")
    if r.damaged:
        flags.append("damaged")
    flag = f"  [{', '.join(flags)}]" if flags else ""
    return (
        f"  {name}  sha256 {sha256[:12]}  messages {r.messages_read} read"
        f" = {r.messages_decoded} decoded + {r.messages_ignored} ignored"
        f" + {r.messages_lost} lost{flag}"
    )


def print_run_summary(outcomes: Sequence[LogOutcome], out: Path, seconds: float) -> None:
    n_parts = sum(o.result.parts.num_rows for o in outcomes)
    print(f"posetrail: {len(outcomes)} log(s), {n_parts} parts in {seconds:.2f} s")
    totals: dict[str, int] = {}
    for o in outcomes:
        r = o.report
        print(accounting_line(o.source.name, r.source_sha256, r))
        for problem in r.problems:
            print(f"    reading: {problem}")
        for t in r.topics:
            if t.messages_lost:
                why = "; ".join(f"{n}× {w}" for w, n in t.reasons)
                print(f"    lost on {t.topic}: {why}")
        for w in o.result.warnings:
            print(f"    note: {w}")
        for k, v in o.status_counts.items():
            totals[k] = totals.get(k, 0) + v
    print("  parts: " + (", ".join(f"{v} {k}" for k, v in totals.items() if v) or "none"))
    rows = []
    for o in outcomes:
        parts = o.result.parts
        bad = parts.filter(pc.not_equal(parts.column("status"), Status.OK.value))
        rows.extend(bad.select(["part_id", "status", "status_reason"]).to_pylist())
    if rows:
        print("  not ok:")
        for row in rows[:_WORST]:
            print(f"    {row['part_id']:<24} {row['status']:<20} {row['status_reason']}")
        if len(rows) > _WORST:
            print(f"    ... and {len(rows) - _WORST} more (see parts/)")
    print(f"outputs in {out}/:")
    for name in ("parts", "features", "programs", "path", "ingest"):
        print(f"  {name + '/':<12} {out / name}")
    for o in outcomes:
        if o.recording is not None:
            print(f"  recording    {o.recording}   (view: rerun {o.recording})")


def print_batch_summary(result: BatchResult, out: str, stream: TextIO | None = None) -> None:
    """The final summary on stdout: counts and rates, then the logs that were processed."""
    w = stream if stream is not None else sys.stdout
    n = len(result.logs)
    secs = max(result.seconds, 1e-9)
    done = result.count(PROCESSED)
    w.write(
        f"posetrail: {n} log(s), {result.n_parts} parts in {result.seconds:.2f} s: "
        f"{done} processed, {result.count(SKIPPED)} skipped (already in the store), "
        f"{result.count(FAILED)} failed; {n / secs:.2f} logs/s, {result.n_parts / secs:.1f} "
        f"parts/s ({result.engine}, {result.jobs} job(s))\n"
    )
    processed = [s for s in result.logs if s.status == PROCESSED]
    totals: dict[str, int] = {}
    for s in processed:
        for k, v in s.status_counts.items():
            totals[k] = totals.get(k, 0) + v
    for s in processed[:_DETAIL_LOGS]:
        w.write(accounting_line(Path(s.source).name, s.sha256, s) + "\n")
        for line in s.lost:
            w.write(f"    lost {line}\n")
        for note in s.warnings:
            w.write(f"    note: {note}\n")
    if len(processed) > _DETAIL_LOGS:
        w.write(f"  ... and {len(processed) - _DETAIL_LOGS} more log(s) (see ingest/)\n")
    if totals:
        counts = ", ".join(f"{v} {k}" for k, v in totals.items() if v) or "none"
        w.write(f"  parts: {counts}\n")
    rows = [row for s in processed for row in s.not_ok]
    if rows:
        w.write("  not ok:\n")
        for part_id, status, reason in rows[:_WORST]:
            w.write(f"    {part_id:<24} {status:<20} {reason}\n")
        n_bad = sum(v for k, v in totals.items() if k != Status.OK.value)
        if n_bad > _WORST:
            w.write(f"    ... and {n_bad - _WORST} more (see parts/)\n")
    for s in result.failed:
        w.write(f"  failed: {s.error}\n")
    if not processed and not result.count(SKIPPED):
        w.write("no outputs written: every log failed (see above)\n")
        return
    w.write(f"outputs in {out}/:\n")
    for name in ("parts", "features", "programs", "path", "ingest"):
        w.write(f"  {name + '/':<12} {out.rstrip('/')}/{name}\n")
    recs = [s.recording for s in processed if s.recording]
    for rec in recs[:_DETAIL_LOGS]:
        w.write(f"  recording    {rec}   (view: rerun {rec})\n")
    if len(recs) > _DETAIL_LOGS:
        w.write(f"  ... and {len(recs) - _DETAIL_LOGS} more recording(s)\n")
