"""A cell's own log against its native twin: the same shift, ingested both ways.

The simulator writes one shift twice — to posetrail's contract (``geometry_msgs``
PoseStamped TCP, posetrail messages) and the way a real ROS 2 cell logs it (TCP only
through a moving two-link ``/tf`` chain plus ``/tf_static``, a custom probe message in
metres in ``base_link``, ``std_msgs/String`` part events, the nominal geometry in
``posetrail.toml``). ``read_log`` of each, the two interleaved (native, mapped, native,
…) so that both see the same machine, best of ``--repeat``, one core; the mapped read
builds and composes the TF tree for every TCP sample. A last, instrumented mapped read
says where its time goes (CPU seconds of its main stages, in whichever thread).

    python bench/mapped.py [--hours 8] [--keep DIR] [--repeat 3]
"""

from __future__ import annotations

import argparse
import functools
import os
import shutil
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench._machine import machine, record
from ingest import decode, fastscan, mapped, resolve, tf
from ingest.reader import read_log
from ingest.schema import Role
from ingest.writer import write_log
from posetrail.config import load_settings
from posetrail.sim import SimConfig, simulate_shift
from posetrail.sim.cell import write_cell_log

PARTS_PER_HOUR = 190  # ~6 s of motion per part plus 8–15 s gaps (bench/ingest.py)
# The mapped read's stages: (label, owner, attribute)
STAGES: tuple[tuple[str, Any, str], ...] = (
    ("chunk decompression", fastscan, "decompress_chunk"),
    ("joint states", decode, "cdr_joint_state_by_layout"),
    ("TFMessage decode (cdr_tf.decode_tf_links)", resolve.Resolver, "take_tf"),
    ("TF tree (TfTree.from_parts)", tf.TfTree, "from_parts"),
    ("TCP world → tcp (compose + table)", resolve.Resolver, "_tcp"),
    ("probe and String messages (MappedDecoder)", mapped.MappedDecoder, "decode"),
)


def interleaved(fns: dict[str, Callable[[], object]], repeat: int) -> dict[str, float]:
    """Best wall-clock seconds of each function, the functions run in turn each round."""
    best = dict.fromkeys(fns, float("inf"))
    for _ in range(repeat):
        for name, fn in fns.items():
            t0 = time.perf_counter()
            fn()
            best[name] = min(best[name], time.perf_counter() - t0)
    return best


@contextmanager
def stage_clock() -> Iterator[dict[str, float]]:
    """CPU seconds of the calling thread inside each of STAGES while the block runs
    (chunk decompression runs on ingest.reader's own thread: its seconds are that
    thread's)."""
    spent = {label: 0.0 for label, _, _ in STAGES}
    saved = []
    for label, owner, name in STAGES:
        fn = getattr(owner, name)
        saved.append((owner, name, fn))

        def timed(*a: Any, _fn: Any = fn, _label: str = label, **k: Any) -> Any:
            t0 = time.thread_time()
            try:
                return _fn(*a, **k)
            finally:
                spent[_label] += time.thread_time() - t0

        setattr(owner, name, functools.wraps(fn)(timed))
    try:
        yield spent
    finally:
        for owner, name, fn in saved:
            setattr(owner, name, fn)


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
    load = os.getloadavg()[0]
    best = interleaved(
        {"native": lambda: read_log(native), "cell": lambda: read_log(cell, mapping)},
        args.repeat,
    )
    t_native, t_cell = best["native"], best["cell"]
    ratio = t_cell / t_native
    load = max(load, os.getloadavg()[0])
    with stage_clock() as spent:
        c0 = time.process_time()
        read_log(cell, mapping)
        cpu = time.process_time() - c0
    where = ", ".join(f"{label} {s:.2f} s" for label, s in spent.items())
    rest = cpu - sum(spent.values())
    mib = [p.stat().st_size / 2**20 for p in (native, cell)]
    verdict = "met" if ratio <= 1.5 else "MISSED"
    body = (
        f"Machine: {machine()}\n\n"
        f"A {args.hours:g}-hour simulated shift ({int(PARTS_PER_HOUR * args.hours)} parts),"
        f" written natively and as a ROS 2 cell log"
        f" ({'logs reused from --keep' if reused else f'logs written in {written:.0f} s'});"
        f" `read_log`, the two interleaved, best of {args.repeat}, one core; load average"
        f" up to {load:.1f} on this shared 2-core machine while it ran.\n\n"
        "| log | size | messages | TCP rows | read_log | vs native |\n|---|---|---|---|---|---|\n"
        f"| native (PoseStamped TCP) | {mib[0]:.0f} MiB | {res_n.report.messages_read} |"
        f" {tcp_n} | {t_native:.2f} s | 1.00× |\n"
        f"| cell, mapped (TCP through /tf, {tf_rows} TF messages) | {mib[1]:.0f} MiB |"
        f" {res_c.report.messages_read} | {tcp_c} | {t_cell:.2f} s | {ratio:.2f}× |\n\n"
        f"Target, the mapped read within 1.5× of the native one: {verdict}.\n\n"
        f"Where one more mapped read's {cpu:.2f} CPU s go: {where}; the rest ({rest:.2f} s:"
        " record walk, SHA-256 of the file, segment assembly, events and features"
        " resolved) as in the native read. With `[frames]` the TF messages never become"
        " TRANSFORMS rows: each link's samples go from the columnar decoder into the"
        " tree and the TCP is composed at the arm's own sample times (no interpolation"
        " when the chain's links come in the same messages).\n"
    )
    print(body)
    if not args.no_record:
        record("Mapped ingest: a cell's own log vs its native twin (bench/mapped.py)", body)
    if args.keep is None:
        shutil.rmtree(root, ignore_errors=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
