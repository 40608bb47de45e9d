"""Batch reprocessing throughput: 20 simulated shift logs with 1 and 2 workers, then a
no-op rerun (every log skipped). Records into bench/RESULTS.md with the machine.

    .venv/bin/python bench/batch.py [--logs 20] [--parts 30]
"""

from __future__ import annotations

import argparse
import hashlib
import multiprocessing
import os
import platform
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

# bench/ingest.py would shadow the ingest package: the repository root goes first.
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import duckdb

import posetrail
from bench._machine import machine, record
from ingest.writer import write_log
from posetrail.engines import BatchOptions, run_batch
from posetrail.sim.shift import SimConfig, simulate_shift

SECTION = "Batch reprocessing (bench/batch.py)"
DAY_NS = 86_400 * 1_000_000_000
REPEATS = 2  # best of, each into a fresh store: the machine may be shared


def _simulate(job: tuple[int, int, str]) -> None:
    i, parts, path = job
    cfg = SimConfig(n_parts=parts, seed=i, start_ns=SimConfig().start_ns + i * DAY_NS)
    write_log(simulate_shift(cfg).tables, path, "ros2")


def _versions() -> str:
    out = [f"posetrail {posetrail.__version__}", f"duckdb {duckdb.__version__}"]
    try:
        import distributed

        out.append(f"dask.distributed {distributed.__version__}")
    except ImportError:
        pass
    return ", ".join(out)


def _digest(store: Path) -> str:
    h = hashlib.sha256()
    for f in sorted(store.rglob("*.parquet")):
        h.update(f.relative_to(store).as_posix().encode())
        h.update(f.read_bytes())
    return h.hexdigest()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--logs", type=int, default=20)
    ap.add_argument("--parts", type=int, default=60, help="parts per shift")
    ap.add_argument("--no-record", action="store_true", help="print only")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="posetrail-bench-") as tmp:
        root = Path(tmp)
        t0 = time.perf_counter()
        (root / "logs").mkdir()
        jobs_sim = [
            (i, args.parts, str(root / "logs" / f"shift-{i:02d}.mcap")) for i in range(args.logs)
        ]
        ctx = multiprocessing.get_context("spawn")
        with ProcessPoolExecutor(len(os.sched_getaffinity(0)), mp_context=ctx) as pool:
            list(pool.map(_simulate, jobs_sim))
        sim_s = time.perf_counter() - t0
        mb = sum(f.stat().st_size for f in (root / "logs").glob("*.mcap")) / 1e6
        rows = []
        digests = {}
        load_before = os.getloadavg()
        for jobs in (1, 2):
            best = float("inf")
            for rep in range(REPEATS):
                store = root / f"store-{jobs}-{rep}"
                opts = BatchOptions(out=str(store), recording=False, jobs=jobs, progress=False)
                result = run_batch([root / "logs"], opts)
                assert not result.failed, result.failed
                best = min(best, result.seconds)
                digests[jobs] = _digest(store)
                print(f"{jobs} worker(s): {result.seconds:.2f} s")
            rows.append((jobs, best, result.n_parts))
        assert digests[1] == digests[2], "stores differ between 1 and 2 workers"
        noop = run_batch(
            [root / "logs"],
            BatchOptions(out=str(root / "store-2-0"), recording=False, jobs=2, progress=False),
        )
        assert noop.count("skipped") == args.logs
        print(f"no-op rerun: {noop.seconds:.3f} s")
    t1, t2 = rows[0][1], rows[1][1]
    load = ", ".join(f"{x:.2f}" for x in load_before)
    efficiency = (t1 / t2) / 2
    n_parts = rows[0][2]
    lines = [
        f"{args.logs} simulated shift logs (ROS 2 CDR, {args.parts} parts each, {mb:.1f} MB in "
        f"all, {n_parts} parts; simulated in {sim_s:.1f} s), `run_batch` into a fresh local "
        f"store without recordings; best of {REPEATS} runs, wall time including the start of "
        "the spawn workers (about 1 s of imports each; one worker runs inline). The stores of "
        f"all runs are byte-identical. Load average before the runs: {load}.",
        "",
        "| workers | wall s | logs/s | parts/s |",
        "|---:|---:|---:|---:|",
    ]
    for jobs, secs, parts in rows:
        lines.append(f"| {jobs} | {secs:.2f} | {args.logs / secs:.2f} | {parts / secs:.1f} |")
    lines += [
        "",
        f"- scaling efficiency 1 → 2 workers: {efficiency:.0%} (speed-up {t1 / t2:.2f}×)",
        f"- no-op rerun (all {args.logs} logs skipped: hashed, commit markers compared, no "
        f"worker started): {noop.seconds:.3f} s",
        f"- machine: {machine()}; nproc {len(os.sched_getaffinity(0))}; "
        f"{platform.system()} {platform.release()}; {_versions()}",
        "",
    ]
    body = "\n".join(lines)
    print(body)
    if not args.no_record:
        record(SECTION, body)  # re-reads RESULTS.md and replaces this section only


if __name__ == "__main__":
    main()
