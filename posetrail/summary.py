"""The one-screen summary printed after a run."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import pyarrow.compute as pc

from correct.schema import Status

if TYPE_CHECKING:
    from ingest.reader import FileReport

    from .batch import LogSummary
    from .pipeline import LogOutcome

_WORST = 8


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
