"""``posetrail trace`` in a large store against a plain full scan of the same store.

A store of 100,000 parts in five logs (synthetic tables, the test builders'); the
command's library call (find the part, gather its rows and lineage, write its recording)
against the baseline a user would write: ``pyarrow.dataset`` over each detail dataset
filtered on ``part_id`` (no recording). Best of ``--repeat``, after one warm-up trace
(rerun's first-stream cost).

    python bench/trace.py [--parts-per-log 20000] [--logs 5]
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import pyarrow.compute as pc
import pyarrow.dataset as ds

from bench._machine import best_of, machine, record
from posetrail.audit.trace import trace_part
from tests.replay.builders import sha_of, synthetic_log, write_store


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--parts-per-log", type=int, default=20_000)
    ap.add_argument("--logs", type=int, default=5)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--no-record", action="store_true")
    args = ap.parse_args()
    root = Path(tempfile.mkdtemp(prefix="posetrail-bench-trace-"))
    try:
        write_store(
            root,
            [
                (
                    sha_of(f"big {i}"),
                    synthetic_log(args.parts_per_log, prefix=f"L{i}", seed=i, path_per_part=2),
                )
                for i in range(args.logs)
            ],
        )
        target = f"L{args.logs - 2}-{args.parts_per_log // 2:07d}"
        trace_part(root, "L0-0000001", root / "warm.rrd")

        def scan() -> None:
            for name in ("parts", "features", "programs", "path"):
                d = ds.dataset(root / name, format="parquet", partitioning="hive")
                d.to_table(filter=pc.field("part_id") == target)

        t_trace = best_of(lambda: trace_part(root, target, root / "t.rrd"), args.repeat)
        t_scan = best_of(scan, args.repeat)
    finally:
        shutil.rmtree(root, ignore_errors=True)
    n = args.parts_per_log * args.logs
    body = (
        f"Machine: {machine()}\n\n"
        f"A store of {n} parts in {args.logs} logs; one part traced; best of {args.repeat}.\n\n"
        "| work | time |\n|---|---|\n"
        f"| `trace_part` (find, rows, lineage, recording) | {t_trace:.3f} s |\n"
        f"| baseline: `pyarrow.dataset` filter on part_id over parts, features, programs,"
        f" path (no recording) | {t_scan:.3f} s |\n"
        f"| ratio | {t_scan / t_trace:.2f}× |\n"
    )
    print(body)
    if not args.no_record:
        record("Trace in a large store (bench/trace.py)", body)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
