"""Whole runs: `posetrail run` of one log, with and without recording, against
`rerun mcap convert` of the same file, in the same run.

Shifts (ROS 2 CDR, written by ``ingest.writer.write_log`` from ``posetrail.sim``):

- ``short``: 1,200 parts, TCP at 250 Hz, joints at 50 Hz, ~16 MB. The simulator's
  program takes ~5.7 s of robot motion per part (a 186 MB file at 1,200 parts); to get
  the issue's file of many short parts, each part's TCP and joint samples are cut to
  the first ``--motion-s`` seconds of its motion (rates unchanged; everything else of
  the part, its probe points and events, as simulated).
- ``8h``: the 8-hour simulated shift of ``bench/ingest.py`` (190 parts per hour, TCP
  250 Hz, joints 100 Hz), or ``--hours`` of it.

Each command is one child process (the real CLI: ``.venv/bin/posetrail run LOG --out
STORE --no-progress``), timed as a whole (start-up included, as the converter's is);
its peak RSS is the largest of its ``VmHWM`` (``/proc/PID/status``, polled), the sum of
``VmRSS`` over it and its descendants (polled every 20 ms: a run that writes its recording
in a child process is counted with that child) and ``ru_maxrss`` (``wait4``; the shifts
are written in a child of their own, so that this process stays small and the child's
count does not start from ours).
"""

from __future__ import annotations

import argparse
import contextlib
import os
import re
import shutil
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench._machine import machine, record

BIN = Path(sys.executable).parent
POSETRAIL = BIN / "posetrail"
RERUN = BIN / "rerun"
SHORT_PARTS = 1200
PARTS_PER_HOUR = 190


# --------------------------------------------------------------------------- shifts


def write_short(path: Path, n_parts: int, motion_s: float) -> None:
    """1,200 parts, TCP 250 Hz, joints 50 Hz, each part's motion cut to ``motion_s``."""
    import numpy as np
    import pyarrow as pa
    import pyarrow.compute as pc

    from ingest.schema import Role
    from ingest.writer import write_log
    from posetrail.sim.shift import EVENT_START, SimConfig, simulate_shift

    shift = simulate_shift(SimConfig(n_parts=n_parts, seed=1, joint_rate_hz=50.0))
    tables = dict(shift.tables)
    events = tables[Role.PART_EVENT]
    starts = np.sort(
        events.filter(pc.equal(events.column("event"), EVENT_START))
        .column("log_time_ns")
        .to_numpy()
    )
    tcp_t = tables[Role.TCP_POSE].column("log_time_ns").to_numpy()
    part_of_tcp = np.searchsorted(starts, tcp_t, side="right") - 1
    first = np.full(starts.size, np.iinfo(np.int64).max)
    np.minimum.at(first, part_of_tcp, tcp_t)  # each part's first TCP sample
    cut = first + int(motion_s * 1e9)
    for role in (Role.TCP_POSE, Role.JOINT_STATE):
        t = tables[role].column("log_time_ns").to_numpy()
        part = np.searchsorted(starts, t, side="right") - 1
        tables[role] = tables[role].filter(pa.array(t < cut[part]))
    write_log(tables, path, "ros2")


def write_hours(path: Path, hours: float) -> None:
    from ingest.writer import write_log
    from posetrail.sim.shift import SimConfig, simulate_shift

    shift = simulate_shift(SimConfig(n_parts=int(PARTS_PER_HOUR * hours), seed=1))
    write_log(shift.tables, path, "ros2")


# --------------------------------------------------------------------------- timing


def _status_kib(pid: int, key: str) -> int:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith(key):
                return int(line.split()[1])
    except (OSError, ValueError):
        pass
    return 0


def _descendants(pid: int) -> list[int]:
    """The process and its children, grandchildren, ... (``/proc/PID/task/*/children``)."""
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        out.append(p)
        for task in Path(f"/proc/{p}/task").glob("*/children"):
            with contextlib.suppress(OSError, ValueError):
                todo += [int(c) for c in task.read_text().split()]
    return out


def _tree_rss_kib(pid: int) -> int:
    """Resident memory of the whole process tree now: a run that writes its recording in
    a child process is counted with that child."""
    return sum(_status_kib(p, "VmRSS") for p in _descendants(pid))


def timed(cmd: list[str], env: dict[str, str] | None = None) -> tuple[float, float, str]:
    """Wall seconds, peak RSS (MiB) and stdout of one child process."""
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    hwm = 0
    done = threading.Event()

    def poll() -> None:
        nonlocal hwm
        while not done.is_set():
            hwm = max(hwm, _status_kib(proc.pid, "VmHWM"), _tree_rss_kib(proc.pid))
            done.wait(0.02)

    poller = threading.Thread(target=poll, daemon=True)
    poller.start()
    out = proc.stdout.read() if proc.stdout else ""
    err = proc.stderr.read() if proc.stderr else ""
    _, status, usage = os.wait4(proc.pid, 0)
    seconds = time.perf_counter() - t0
    done.set()
    poller.join()
    proc.returncode = os.waitstatus_to_exitcode(status)
    if proc.returncode:
        raise RuntimeError(f"{' '.join(cmd)} failed ({proc.returncode}):\n{out}\n{err}")
    return seconds, max(hwm, usage.ru_maxrss) / 1024, out


def _chunks(rrd: Path) -> int:
    done = subprocess.run(
        [str(RERUN), "rrd", "stats", str(rrd)], capture_output=True, text=True, check=True
    )
    m = re.search(r"num_chunks = ([\d\s]+)\n", done.stdout)
    return int(m.group(1).replace(" ", "")) if m else -1


def compile_tree(tree: Path) -> None:
    """Byte-compile a source tree's packages, as an installed package is: a shell with
    PYTHONDONTWRITEBYTECODE set would otherwise recompile every module in every timed
    process (0.2 s of the 1,200-part run)."""
    dirs = [str(tree / p) for p in ("posetrail", "ingest", "correct", "replay")]
    subprocess.run(
        [sys.executable, "-m", "compileall", "-q", *dirs], check=True, stdout=subprocess.DEVNULL
    )


@dataclass(frozen=True)
class Build:
    """A posetrail to time: this checkout (``tree`` None: the installed command) or
    another source tree (``python -m posetrail`` with the tree first on the path)."""

    label: str
    jobs: int
    tree: Path | None = None

    def command(self, log: Path, store: Path) -> tuple[list[str], dict[str, str] | None]:
        tail = ["run", str(log), "--no-progress", "--jobs", str(self.jobs), "--out", str(store)]
        if self.tree is None:
            return [str(POSETRAIL), *tail], None
        env = dict(os.environ, PYTHONPATH=str(self.tree))
        return [sys.executable, "-m", "posetrail", *tail], env


def measure(log: Path, root: Path, repeat: int, builds: list[Build]) -> dict[str, float]:
    """Best of ``repeat`` of each command, interleaved; peak RSS of the best run; the
    median of each command's times (on a noisy shared machine the best is luck)."""
    best: dict[str, tuple[float, float]] = {}
    samples: dict[str, list[float]] = {}  # every time of each command, for the medians
    chunks = -1
    for _ in range(repeat):
        cmds: list[tuple[str, list[str], dict[str, str] | None]] = [
            ("convert", [str(RERUN), "mcap", "convert", str(log), "-o", str(root / "c.rrd")], None)
        ]
        for i, b in enumerate(builds):
            run, env = b.command(log, root / "s1")
            bare, _ = b.command(log, root / "s2")
            cmds += [(f"run{i}", run, env), (f"bare{i}", [*bare, "--no-recording"], env)]
        for name, cmd, env in cmds:
            for store in ("s1", "s2"):
                shutil.rmtree(root / store, ignore_errors=True)
            seconds, rss, _ = timed(cmd, env)
            samples.setdefault(name, []).append(seconds)
            if name not in best or seconds < best[name][0]:
                best[name] = (seconds, rss)
            if name == "run0":
                (rrd,) = (root / "s1" / "recordings").glob("*.rrd")
                chunks = _chunks(rrd)
    out = {f"{k}_s": v[0] for k, v in best.items()} | {f"{k}_mib": v[1] for k, v in best.items()}
    medians = {f"{k}_med": statistics.median(v) for k, v in samples.items()}
    return out | medians | {"chunks": chunks}


def _info(log: Path) -> tuple[int, int]:
    """Messages and parts of a log (from its MCAP summary and its part events)."""
    from mcap.reader import make_reader

    with log.open("rb") as fh:
        summary = make_reader(fh).get_summary()
    assert summary is not None and summary.statistics is not None
    stats = summary.statistics
    starts = [
        c
        for cid, c in stats.channel_message_counts.items()
        if summary.channels[cid].topic.endswith("part_events")
    ]
    return stats.message_count, sum(starts) // 2


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--parts", type=int, default=SHORT_PARTS)
    ap.add_argument("--motion-s", type=float, default=0.5)
    ap.add_argument("--hours", type=float, default=8.0)
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--keep", type=Path, help="keep the logs in this directory (reused)")
    ap.add_argument("--shifts", nargs="+", choices=("short", "hours"), default=["short", "hours"])
    ap.add_argument(
        "--jobs", type=int, nargs="+", default=[1], help="`run --jobs` values to time (each)"
    )
    ap.add_argument("--tree", type=Path, help="time this source tree, not the installed posetrail")
    ap.add_argument(
        "--before",
        type=Path,
        metavar="TREE",
        help="also time this source tree (e.g. `git archive` of an earlier commit), first --jobs",
    )
    ap.add_argument(
        "--before-label",
        metavar="TEXT",
        help="what --before is, for RESULTS.md (e.g. `git archive c2844a9`); default its path",
    )
    ap.add_argument("--no-record", action="store_true", help="print, do not write RESULTS.md")
    ap.add_argument("--write", nargs=3, metavar=("KIND", "ARG", "PATH"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.write:  # the child that writes one shift
        kind, arg, path = args.write
        if kind == "short":
            write_short(Path(path), args.parts, float(arg))
        else:
            write_hours(Path(path), float(arg))
        return 0

    builds = [Build(f"--jobs {j}", j, args.tree) for j in args.jobs]
    if args.before is not None:
        builds = [Build(f"before, --jobs {args.jobs[0]}", args.jobs[0], args.before), *builds]
    for tree in {b.tree or Path(__file__).resolve().parents[1] for b in builds}:
        compile_tree(tree)
    rows, ab = [], []
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        logs_dir = args.keep or root
        logs_dir.mkdir(parents=True, exist_ok=True)
        shifts = (
            (f"{args.parts} parts, {args.motion_s:g} s of motion each", "short", args.motion_s,
             logs_dir / f"short-{args.parts}-{args.motion_s:g}s.mcap"),
            (f"{args.hours:g}-hour shift", "hours", args.hours,
             logs_dir / f"shift-{args.hours:g}h.mcap"),
        )  # fmt: skip
        for label, kind, arg, log in shifts:
            if kind not in args.shifts:
                continue
            gen_s = 0.0
            if not log.exists():
                t0 = time.perf_counter()
                subprocess.run(
                    [sys.executable, __file__, "--parts", str(args.parts),
                     "--write", kind, str(arg), str(log)],
                    check=True,
                )  # fmt: skip
                gen_s = time.perf_counter() - t0
            messages, parts = _info(log)
            m = measure(log, root, args.repeat, builds)
            conv = m["convert_s"]
            main_i = len(builds) - len(args.jobs)  # the first build of this checkout
            rows.append(
                f"| {label} | {parts} | {messages / 1e6:.2f}M | "
                f"{log.stat().st_size / 2**20:.1f} MiB | {conv:.2f} s |"
                f" {m[f'run{main_i}_s']:.2f} s ({m[f'run{main_i}_s'] / conv:.2f}×) |"
                f" {m[f'bare{main_i}_s']:.2f} s ({m[f'bare{main_i}_s'] / conv:.2f}×) |"
                f" {m[f'run{main_i}_mib']:.0f} / {m[f'bare{main_i}_mib']:.0f} MiB |"
                f" {m['convert_mib']:.0f} MiB | {int(m['chunks'])} |"
            )
            print(rows[-1] + (f"  (written in {gen_s:.0f} s)" if gen_s else ""), flush=True)
            for i, b in enumerate(builds):
                ab.append(
                    f"| {label} | {b.label} | {conv:.2f} s |"
                    f" {m[f'run{i}_s']:.2f} s ({m[f'run{i}_s'] / conv:.2f}×) |"
                    f" {m[f'bare{i}_s']:.2f} s ({m[f'bare{i}_s'] / conv:.2f}×) |"
                    f" {m[f'run{i}_mib']:.0f} / {m[f'bare{i}_mib']:.0f} MiB |"
                    f" {m[f'run{i}_med']:.2f} s ({m[f'run{i}_med'] / m['convert_med']:.2f}×) |"
                )
                print(ab[-1], flush=True)
    body = [
        f"Machine: {machine()}.",
        "",
        f"One log, one process each (`posetrail run LOG --out STORE --jobs {args.jobs[0]}"
        " --no-progress`,",
        "through the real CLI, start-up included), against `rerun mcap convert LOG -o OUT` of",
        f"the same file in the same run; best of {args.repeat}, interleaved. Peak RSS: the",
        "largest of the child's VmHWM, the summed VmRSS of its process tree (both polled every",
        "20 ms; with `--jobs` ≥ 2 the recording is written by a grandchild) and ru_maxrss.",
        "`chunks`: the recording's",
        "chunk count (`rerun rrd stats`). The 1,200-part shift: the simulator's parts with",
        f"TCP (250 Hz) and joints (50 Hz) cut to {args.motion_s:g} s of motion per part",
        "(see bench/run.py); the long shift: TCP 250 Hz, joints 100 Hz, 190 parts per hour.",
        "",
        "| shift | parts | messages | file | `rerun mcap convert` | run | run, no recording"
        " | peak RSS (run / no rec.) | convert RSS | chunks |",
        "|---|---|---|---|---|---|---|---|---|---|",
        *rows,
    ]
    if len(builds) > 1:
        label = args.before_label or f"the source tree {args.before}"
        before = f"`before`: {label}" if args.before else "this checkout"
        body += [
            "",
            f"Every build and `--jobs` in the same run, interleaved, best and median of"
            f" {args.repeat} ({before}):",
            "",
            "| shift | build | `rerun mcap convert` | run | run, no recording"
            " | peak RSS (run / no rec.) | run, median (vs the converter's median) |",
            "|---|---|---|---|---|---|---|",
            *ab,
        ]
    if not args.no_record:
        record("Whole runs (bench/run.py)", "\n".join(body))
    return 0


if __name__ == "__main__":
    sys.exit(main())
