"""Ingest throughput on 1M TCP poses per encoding, against named baselines in one run.

Baselines, on the same files:
- ros2: ``mcap`` + ``mcap-ros2-support`` ``iter_decoded_messages``;
- protobuf: ``mcap`` + ``mcap-protobuf-support`` ``iter_decoded_messages``;
- json: ``mcap`` ``iter_messages`` + ``json.loads`` per message;
- rerun's Rust converter: ``rerun mcap convert`` (shipped in rerun-sdk), whole command.
Also the peak RSS of ``posetrail ingest`` on simulated 1-hour and 8-hour shifts (a
child process each, ``ru_maxrss``) unless ``--no-rss``.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer
from mcap_protobuf.decoder import DecoderFactory as PbFactory
from mcap_ros2.decoder import DecoderFactory as Ros2Factory

from bench._machine import machine, record
from ingest import wellknown as wk
from ingest.reader import read_log

T0 = 1_765_000_000_000_000_000


def _poses(n: int) -> tuple[np.ndarray, np.ndarray]:
    t = T0 + np.arange(n, dtype=np.int64) * 4_000_000
    v = np.random.default_rng(0).normal(size=(n, 7))
    v[:, 3:] = [0.0, 1.0, 0.0, 0.0]
    return t, v


def write_ros2(path: Path, n: int) -> None:
    """PoseStamped CDR payloads built with numpy, written by the mcap core writer."""
    t, v = _poses(n)
    body = np.zeros((n, 84), dtype=np.uint8)
    body[:, 1] = 1  # CDR_LE
    body[:, 4:8] = (t // 10**9).astype("<i4").view(np.uint8).reshape(n, 4)
    body[:, 8:12] = (t % 10**9).astype("<u4").view(np.uint8).reshape(n, 4)
    body[:, 12:16] = np.array([5], "<u4").view(np.uint8)
    body[:, 16:21] = np.frombuffer(b"base\0", np.uint8)
    body[:, 28:84] = v.astype("<f8").view(np.uint8).reshape(n, 56)
    with path.open("wb") as fh:
        w = Writer(fh, compression=CompressionType.ZSTD)
        w.start()
        name = "geometry_msgs/msg/PoseStamped"
        sid = w.register_schema(name, "ros2msg", wk.ROS2_MSGDEFS[name].encode())
        ch = w.register_channel("/robot/tcp_pose", "cdr", sid)
        for i in range(n):
            ti = int(t[i])
            w.add_message(ch, log_time=ti, data=body[i].tobytes(), publish_time=ti)
        w.finish()


def write_json(path: Path, n: int) -> None:
    t, v = _poses(n)
    with path.open("wb") as fh:
        w = Writer(fh, compression=CompressionType.ZSTD)
        w.start()
        name = "foxglove.PoseInFrame"
        sid = w.register_schema(name, "jsonschema", wk.json_schema_bytes(name))
        ch = w.register_channel("/robot/tcp_pose", "json", sid)
        for i in range(n):
            ti = int(t[i])
            x, y, z, qx, qy, qz, qw = v[i].tolist()
            msg = (
                f'{{"timestamp":{{"sec":{ti // 10**9},"nsec":{ti % 10**9}}},"frame_id":"base",'
                f'"pose":{{"position":{{"x":{x},"y":{y},"z":{z}}},'
                f'"orientation":{{"x":{qx},"y":{qy},"z":{qz},"w":{qw}}}}}}}'
            )
            w.add_message(ch, log_time=ti, data=msg.encode(), publish_time=ti)
        w.finish()


def write_protobuf(path: Path, n: int) -> None:
    from mcap_protobuf.writer import Writer as PbWriter

    t, v = _poses(n)
    cls = wk.protobuf_class("foxglove.PoseInFrame")
    with path.open("wb") as fh:
        w = PbWriter(fh, compression=CompressionType.ZSTD)
        m = cls()
        m.frame_id = "base"
        for i in range(n):
            ti = int(t[i])
            x, y, z, qx, qy, qz, qw = v[i].tolist()
            m.timestamp.seconds, m.timestamp.nanos = ti // 10**9, ti % 10**9
            p, q = m.pose.position, m.pose.orientation
            p.x, p.y, p.z, q.x, q.y, q.z, q.w = x, y, z, qx, qy, qz, qw
            w.write_message("/robot/tcp_pose", m, log_time=ti, publish_time=ti)
        w.finish()


def _rate(fn, n: int) -> tuple[float, float]:
    t = time.perf_counter()
    fn()
    s = time.perf_counter() - t
    return n / s, s


def posetrail(path: Path) -> None:
    r = read_log(path).report
    assert r.messages_lost == 0, r.topics


def decoded(path: Path, factory) -> None:
    with path.open("rb") as fh:
        for _ in make_reader(fh, decoder_factories=[factory()]).iter_decoded_messages():
            pass


def json_baseline(path: Path) -> None:
    with path.open("rb") as fh:
        for _s, _c, m in make_reader(fh).iter_messages():
            json.loads(m.data)


def _command_env() -> dict[str, str]:
    """The environment of an installed command: bytecode cached (an editable install run
    with PYTHONDONTWRITEBYTECODE would compile every module at every start)."""
    env = dict(os.environ)
    env.pop("PYTHONDONTWRITEBYTECODE", None)
    return env


def ingest_command(path: Path, store: Path) -> float:
    """Wall seconds of one ``posetrail ingest PATH --out STORE`` into a fresh store."""
    exe = Path(sys.executable).with_name("posetrail")
    shutil.rmtree(store, ignore_errors=True)
    t = time.perf_counter()
    subprocess.run(
        [str(exe), "ingest", str(path), "--out", str(store)],
        check=True,
        capture_output=True,
        env=_command_env(),
    )
    return time.perf_counter() - t


def command_row(path: Path, root: Path, n: int, base_rate: float, repeat: int = 3) -> str:
    """The ``posetrail ingest`` command against the mcap-ros2-support baseline: whole
    wall time (start-up included) and with start-up subtracted, start-up being the same
    command on a 10-message log of the same kind (interpreter, imports, an empty commit)."""
    tiny = root / "tiny-ros2.mcap"
    write_ros2(tiny, 10)
    ingest_command(tiny, root / "store")  # warm-up: bytecode, page cache
    whole = start = float("inf")
    for _ in range(repeat):  # best of, interleaved
        whole = min(whole, ingest_command(path, root / "store"))
        start = min(start, ingest_command(tiny, root / "store"))
    net = whole - start
    return (
        f"| ros2, `posetrail ingest` command | {n / whole / 1e6:.2f}M/s ({whole:.2f} s whole;"
        f" {n / net / 1e6:.2f}M/s, {net:.2f} s, start-up {start:.2f} s subtracted) |"
        f" mcap-ros2-support iter_decoded_messages: {base_rate / 1e6:.3f}M/s |"
        f" {n / whole / base_rate:.1f}× whole, {n / net / base_rate:.1f}× start-up subtracted"
        " | | |"
    )


def rerun_convert(path: Path, out: Path) -> None:
    exe = shutil.which("rerun") or str(Path(sys.executable).with_name("rerun"))
    subprocess.run(
        [exe, "mcap", "convert", str(path), "-o", str(out)], check=True, capture_output=True
    )


def peak_rss(hours: float, root: Path) -> tuple[int, float, float]:
    """Peak RSS (MiB, a fresh child's VmHWM) of streaming ingest and of a whole run
    (ingest, correct, Parquet, recording) of a simulated shift of that many hours."""
    repo = str(Path(__file__).resolve().parents[1])
    log = str(root / f"shift-{hours}h.mcap")
    # VmHWM, not ru_maxrss: Linux carries ru_maxrss over exec from the (large) parent.
    tail = 'print(n, [l for l in open("/proc/self/status") if l.startswith("VmHWM")][0].split()[1])'
    ingest = f"""
import sys
sys.path.insert(0, {repo!r})
from ingest.reader import LogReader
from posetrail.pipeline import SEGMENT_ROWS
reader = LogReader({log!r}, segment_rows=SEGMENT_ROWS)
for _ in reader.segments():
    pass
n = reader.report.messages_read
{tail}
"""
    run = f"""
import sys, tempfile
from pathlib import Path
sys.path.insert(0, {repo!r})
from correct import CorrectConfig
from posetrail.pipeline import process_log
with tempfile.TemporaryDirectory() as out:
    n = process_log(Path({log!r}), out, CorrectConfig()).report.messages_read
{tail}
"""
    results = []
    for code in (ingest, run):
        out = subprocess.run(
            [sys.executable, "-c", code], check=True, capture_output=True, text=True
        ).stdout.split()
        results.append((int(out[0]), int(out[1]) / 1024))
    return results[0][0], results[0][1], results[1][1]


def write_shift(hours: float, root: Path) -> None:
    from ingest.writer import write_log
    from posetrail.sim.shift import SimConfig, simulate_shift

    # ~6 s of robot motion per part plus 8–15 s gaps: ~190 parts per hour.
    shift = simulate_shift(SimConfig(n_parts=int(190 * hours), seed=1))
    write_log(shift.tables, root / f"shift-{hours}h.mcap", "ros2")


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--messages", type=int, default=1_000_000)
    ap.add_argument("--repeat", type=int, default=3, help="best of, posetrail and rerun")
    ap.add_argument("--no-rss", action="store_true")
    ap.add_argument("--rss-hours", type=float, nargs=2, default=(1.0, 8.0))
    ap.add_argument("--encodings", nargs="+", default=["ros2", "json", "protobuf"])
    ap.add_argument("--no-record", action="store_true", help="print, do not write RESULTS.md")
    args = ap.parse_args()
    n = args.messages
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        files = {}
        for enc, writer in (
            ("ros2", write_ros2),
            ("json", write_json),
            ("protobuf", write_protobuf),
        ):
            if enc not in args.encodings:
                continue
            files[enc] = root / f"tcp-{enc}.mcap"
            writer(files[enc], n)
        posetrail(next(iter(files.values())))  # warm-up: imports, first-call costs
        if "json" in files and next(iter(files)) != "json":  # and numba's compiled kernel
            posetrail(files["json"])
        for enc, path in files.items():
            # posetrail and rerun interleaved, best of --repeat (the machine is shared:
            # a single run of either swings with whatever else the cores are doing).
            s_mine = s_rr = float("inf")
            for _ in range(args.repeat):
                s_mine = min(s_mine, _rate(lambda p=path: posetrail(p), n)[1])
                s_rr = min(s_rr, _rate(lambda p=path: rerun_convert(p, root / "out.rrd"), n)[1])
            mine, rr = n / s_mine, n / s_rr
            if enc == "ros2":
                base_name = "mcap-ros2-support iter_decoded_messages"
                base, s_base = _rate(lambda p=path: decoded(p, Ros2Factory), n)
            elif enc == "protobuf":
                base_name = "mcap-protobuf-support iter_decoded_messages"
                base, s_base = _rate(lambda p=path: decoded(p, PbFactory), n)
            else:
                base_name = "mcap iter_messages + json.loads"
                base, s_base = _rate(lambda p=path: json_baseline(p), n)
            rows.append(
                f"| {enc} | {mine / 1e6:.2f}M/s ({s_mine:.2f} s) | {base_name}: "
                f"{base / 1e6:.3f}M/s ({s_base:.2f} s) | {mine / base:.1f}× | "
                f"{rr / 1e6:.2f}M/s ({s_rr:.2f} s) | {mine / rr:.2f}× |"
            )
            print(rows[-1], flush=True)
            if enc == "ros2":  # the whole command, against the same baseline figure
                rows.append(command_row(path, root, n, base))
                print(rows[-1], flush=True)
        rss_rows = []
        if not args.no_rss:
            for hours in args.rss_hours:
                write_shift(hours, root)
                msgs, ingest_mib, run_mib = peak_rss(hours, root)
                size = (root / f"shift-{hours}h.mcap").stat().st_size / 2**20
                rss_rows.append(
                    f"| {hours:g} h | {msgs} | {size:.0f} MiB | {ingest_mib:.0f} MiB |"
                    f" {run_mib:.0f} MiB |"
                )
                print(rss_rows[-1], flush=True)
    body = [
        f"Machine: {machine()}.",
        "",
        f"{n} TCP poses per file, zstd chunks of 1 MiB, one process; whole `read_log` (sha256,",
        "scan, decompress, decode, canonical Arrow table) against each baseline on the same",
        "file in the same run; posetrail and `rerun mcap convert` interleaved, best of",
        f"{args.repeat}, the Python baseline once. The `posetrail ingest` row is the real",
        "command in a child process (read, Parquet store commit, report; bytecode cached, as",
        "installed), best of 3, whole and with start-up subtracted (start-up: the same",
        "command on a 10-message log), against the ros2 row's baseline run.",
        "",
        "| encoding | posetrail | baseline | vs baseline | `rerun mcap convert` | vs rerun |",
        "|---|---|---|---|---|---|",
        *rows,
    ]
    if rss_rows:
        body += [
            "",
            "Peak RSS (VmHWM of a fresh process) on a simulated shift (TCP 250 Hz, joints",
            "100 Hz, ros2): streaming ingest (`LogReader` segments of 500k high-rate rows), and",
            "a whole `process_log` (ingest, correct, Parquet commit, recording).",
            "",
            "| shift | messages | file | ingest peak RSS | run peak RSS |",
            "|---|---|---|---|---|",
            *rss_rows,
        ]
    if not args.no_record:
        record("Ingest throughput (bench/ingest.py)", "\n".join(body))

    return 0


if __name__ == "__main__":
    sys.exit(main())
