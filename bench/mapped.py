"""A cell's own log against its native twin: the same shift, ingested both ways.

The simulator writes one shift twice — to posetrail's contract (``geometry_msgs``
PoseStamped TCP, posetrail messages) and the way a real ROS 2 cell logs it (TCP only
through a moving two-link ``/tf`` chain plus ``/tf_static``, a custom probe message in
metres in ``base_link``, ``std_msgs/String`` part events, the nominal geometry in
``posetrail.toml``). ``read_log`` of each, best of ``--repeat``, one core; the mapped
read builds and composes the TF tree for every TCP sample.

    python bench/mapped.py [--hours 8] [--keep DIR]
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench._machine import best_of, machine, record
from ingest.reader import read_log
from ingest.schema import Role
from ingest.writer import write_log
from posetrail.config import load_settings
from posetrail.sim import SimConfig, simulate_shift
from posetrail.sim.cell import write_cell_log

PARTS_PER_HOUR = 190  # ~6 s of motion per part plus 8–15 s gaps (bench/ingest.py)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--hours", type=float, default=8.0)
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--keep", type=Path, help="keep (and reuse) the logs in this folder")
    ap.add_argument("--no-record", action="store_true")
    args = ap.parse_args()
    root = args.keep or Path(tempfile.mkdtemp(prefix="posetrail-bench-mapped-"))
    root.mkdir(parents=True, exist_ok=True)
    native = root / f"native-{args.hours:g}h.mcap"
    cell_dir = root / f"cell-{args.hours:g}h"
    t0 = time.perf_counter()
    reused = native.exists() and (cell_dir / "cell.mcap").exists()
    if not reused:
        shift = simulate_shift(
            SimConfig(n_parts=int(PARTS_PER_HOUR * args.hours), seed=1, relog_program=False)
        )
        write_log(shift.tables, native, "ros2")
        write_cell_log(shift, cell_dir, "ros2")
    written = time.perf_counter() - t0
    mapping = load_settings(cell_dir / "posetrail.toml").mapping
    cell = cell_dir / "cell.mcap"
    res_n = read_log(native)
    res_c = read_log(cell, mapping)
    tcp_n, tcp_c = res_n.tables[Role.TCP_POSE].num_rows, res_c.tables[Role.TCP_POSE].num_rows
    tf_rows = sum(t.messages_decoded for t in res_c.report.topics if t.role == "transform")
    t_native = best_of(lambda: read_log(native), args.repeat)
    t_cell = best_of(lambda: read_log(cell, mapping), args.repeat)
    ratio = t_cell / t_native
    mib = [p.stat().st_size / 2**20 for p in (native, cell)]
    verdict = "met" if ratio <= 1.5 else "MISSED"
    body = (
        f"Machine: {machine()}\n\n"
        f"A {args.hours:g}-hour simulated shift ({int(PARTS_PER_HOUR * args.hours)} parts),"
        f" written natively and as a ROS 2 cell log"
        f" ({'logs reused from --keep' if reused else f'logs written in {written:.0f} s'});"
        f" `read_log`, best of {args.repeat}, one core.\n\n"
        "| log | size | messages | TCP rows | read_log | vs native |\n|---|---|---|---|---|---|\n"
        f"| native (PoseStamped TCP) | {mib[0]:.0f} MiB | {res_n.report.messages_read} |"
        f" {tcp_n} | {t_native:.2f} s | 1.00× |\n"
        f"| cell, mapped (TCP through /tf, {tf_rows} TF messages) | {mib[1]:.0f} MiB |"
        f" {res_c.report.messages_read} | {tcp_c} | {t_cell:.2f} s | {ratio:.2f}× |\n\n"
        f"Target, the mapped read within 1.5× of the native one: {verdict}.\n"
    )
    print(body)
    if not args.no_record:
        record("Mapped ingest: a cell's own log vs its native twin (bench/mapped.py)", body)
    if args.keep is None:
        shutil.rmtree(root, ignore_errors=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
