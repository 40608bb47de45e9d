"""TF tree speed: ``TfTree.from_table`` and the TCP lookup on an 8-hour shift at 250 Hz.

The cell: ``world → rail`` (linear track, 250 Hz) ``→ base_link`` (static) ``→ flange``
(arm, 250 Hz, its own clock phase) ``→ tool0`` (static), plus ``world → positioner``
(250 Hz) ``→ fixture_1`` (static) and an unrelated tree ``map → odom`` (10 Hz) ``→ agv``
(50 Hz) ``→ lidar`` (static). Rows in log order, in 64k-row batches as ingest writes them.

Baselines in the same run, on the same TCP sample times:
- scipy, vectorised: ``np.interp`` + ``Slerp`` per dynamic link, ``Rotation`` products;
- a per-sample Python loop (``bisect`` + slerp + compose per sample, as a tf2-style
  ``lookupTransform`` per time would), on a subset, extrapolated.
"""

from __future__ import annotations

import argparse
import bisect
import math
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pyarrow as pa

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from scipy.spatial.transform import Rotation, Slerp

from bench._machine import machine, record
from ingest.schema import TRANSFORMS
from ingest.tf import TfTree

T0 = 1_765_000_000_000_000_000
CHAIN = ("world", "tool0")
NOTE = (
    "What bounds these: `from_table` works batch by batch (no combined chunks): each"
    " batch's frame names dictionary-encoded, one mask per link (an argsort above 32 "
    "links) and each link's rows gathered once into its own arrays, so "
    "it is memory-bandwidth bound on the interleaved 250 Hz links (a positioner at "
    "250 Hz makes this 23 M rows, more than the ~14 M of a cell without one). "
    "`samples` reads the nearest dynamic link's own rows directly (no search) and "
    "interpolates the other dynamic links with one `searchsorted` each; static links "
    "fold into constants; the batched lerp/slerp and quaternion products run over "
    "8,192-sample chunks that stay in cache. `lookup` at the same times finds that "
    "they are flange's own samples (one comparison) and reads them as `samples` does; "
    "at other times it interpolates every dynamic link. A mapped log's TCP skips "
    "`from_table` altogether (`TfTree.from_parts`, bench/mapped.py). The tree keeps 7 "
    "float64 and one int64 per "
    "dynamic sample (1.4 GB here); the whole run peaked at 15 GB RSS (table building,"
    " the tree and both baselines together, not measured apart). Timings vary by ±30 "
    "% between runs on this shared 2-core machine (an earlier run while other test "
    "suites ran: from_table 7.9 s, samples 3.6 s)."
)


def _motion(rng: np.random.Generator, n: int, amp: float) -> tuple[np.ndarray, np.ndarray]:
    """Smooth translation (mm) and rotation (wxyz) over n samples."""
    s = np.linspace(0.0, 2 * np.pi * n / 2500.0, n)  # a 10-s cycle at 250 Hz
    ph = rng.uniform(0, 2 * np.pi, 6)
    xyz = amp * np.column_stack([np.sin(s + ph[0]), np.sin(0.7 * s + ph[1]), np.sin(s + ph[2])])
    rotvec = 0.8 * np.column_stack([np.sin(s + ph[3]), np.sin(1.3 * s + ph[4]), np.sin(s + ph[5])])
    return xyz, Rotation.from_rotvec(rotvec).as_quat(scalar_first=True)


def build(hours: float, seed: int) -> tuple[pa.Table, dict[str, tuple[np.ndarray, ...]]]:
    rng = np.random.default_rng(seed)
    span = int(hours * 3600e9)
    spec = [  # parent, child, rate Hz (0 = static), topic
        ("world", "rail", 250, "/tf"),
        ("rail", "base_link", 0, "/tf_static"),
        ("base_link", "flange", 250, "/tf"),
        ("flange", "tool0", 0, "/tf_static"),
        ("world", "positioner", 250, "/tf"),
        ("positioner", "fixture_1", 0, "/tf_static"),
        ("map", "odom", 10, "/tf"),
        ("odom", "agv", 50, "/tf"),
        ("agv", "lidar", 0, "/tf_static"),
    ]
    frames = sorted({f for p, c, _, _ in spec for f in (p, c)})
    topics = ["/tf", "/tf_static"]
    parts = []
    raw: dict[str, tuple[np.ndarray, ...]] = {}
    for k, (parent, child, hz, topic) in enumerate(spec):
        if hz:
            dt = 1e9 / hz
            n = int(span / dt)
            # Each publisher has its own phase and a little scheduling jitter.
            t = T0 + (np.arange(n) * dt + rng.uniform(0, dt) + rng.uniform(0, 2e5, n))
            t = t.astype(np.int64)
            xyz, q = _motion(rng, n, 400.0)
        else:
            t = np.array([T0 - 1_000_000 + k], np.int64)
            xyz, q = (
                rng.uniform(-200, 200, (1, 3)),
                Rotation.random(1, rng).as_quat(scalar_first=True),
            )
        raw[child] = (t, xyz, q)
        n = len(t)
        codes = [np.full(n, x.index(y)) for x, y in ((frames, parent), (frames, child))]
        parts.append((t, *codes, xyz, q, np.full(n, topics.index(topic))))
    t = np.concatenate([p[0] for p in parts])
    order = np.argsort(t, kind="stable")  # log order, links interleaved

    def cat(j: int) -> np.ndarray:
        return np.concatenate([p[j] for p in parts])[order]

    xyz, q = cat(3), cat(4)
    codes = [cat(j) for j in (1, 2, 5)]
    parts.clear()

    def names(codes: np.ndarray, dictionary: list[str]) -> pa.Array:
        return pa.DictionaryArray.from_arrays(
            pa.array(codes.astype(np.int32)), pa.array(dictionary)
        ).cast(pa.string())

    table = pa.table(
        {
            "log_time_ns": t[order],
            "stamp_ns": t[order],
            "parent_frame": names(codes[0], frames),
            "child_frame": names(codes[1], frames),
            "x_mm": xyz[:, 0],
            "y_mm": xyz[:, 1],
            "z_mm": xyz[:, 2],
            "qw": q[:, 0],
            "qx": q[:, 1],
            "qy": q[:, 2],
            "qz": q[:, 3],
            "topic": names(codes[2], topics),
        },
        schema=TRANSFORMS,
    )
    return pa.Table.from_batches(table.to_batches(max_chunksize=65_536)), raw


def _best(fn: Callable[[], object], repeat: int) -> tuple[float, object]:
    best, out = math.inf, None
    for _ in range(repeat):
        out = None  # drop the previous result first: one TfTree at a time
        t = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t)
    return best, out


def scipy_chain(raw: dict[str, tuple[np.ndarray, ...]], t: np.ndarray) -> tuple[np.ndarray, ...]:
    """world → tool0 with scipy: rail (dyn) · base_link (static) · flange (dyn) · tool0."""
    xyz = np.zeros((len(t), 3))
    rot = Rotation.identity(len(t))
    for child in ("rail", "base_link", "flange", "tool0"):
        tl, pl, ql = raw[child]
        if len(tl) == 1:
            p, r = (
                np.repeat(pl, len(t), axis=0),
                Rotation.from_quat(np.repeat(ql, len(t), axis=0), scalar_first=True),
            )
        else:
            rel, tr = (tl - T0).astype(float), (t - T0).astype(float)
            p = np.column_stack([np.interp(tr, rel, pl[:, k]) for k in range(3)])
            r = Slerp(rel, Rotation.from_quat(ql, scalar_first=True))(tr)
        xyz, rot = xyz + rot.apply(p), rot * r
    return xyz, rot.as_quat(scalar_first=True)


def _qmul(a: tuple[float, ...], b: tuple[float, ...]) -> tuple[float, float, float, float]:
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    )


def _rot(q: tuple[float, ...], v: tuple[float, ...]) -> tuple[float, float, float]:
    w, x, y, z = q
    p = _qmul(_qmul(q, (0.0, *v)), (w, -x, -y, -z))
    return p[1], p[2], p[3]


def as_lists(raw: dict[str, tuple[np.ndarray, ...]]) -> list[tuple[list, list, list]]:
    """The chain's links as Python lists (outside the timed loop)."""
    return [tuple(a.tolist() for a in raw[c]) for c in ("rail", "base_link", "flange", "tool0")]  # type: ignore[misc]


def python_loop(links: list[tuple[list, list, list]], t: np.ndarray) -> list[tuple]:
    """One lookup per sample time: bisect, lerp/slerp each link, compose — pure Python."""
    out = []
    for tq in t.tolist():
        pos, q = (0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0)
        for tl, pl, ql in links:
            if len(tl) == 1:
                p, r = pl[0], tuple(ql[0])
            else:
                i = min(max(bisect.bisect_right(tl, tq) - 1, 0), len(tl) - 2)
                a = (tq - tl[i]) / (tl[i + 1] - tl[i])
                p = [p0 + a * (p1 - p0) for p0, p1 in zip(pl[i], pl[i + 1], strict=True)]
                q0, q1 = ql[i], ql[i + 1]
                d = sum(x * y for x, y in zip(q0, q1, strict=True))
                s = -1.0 if d < 0 else 1.0
                th = math.acos(min(abs(d), 1.0))
                if th < 1e-9:
                    w0, w1 = 1 - a, a * s
                else:
                    w0, w1 = (
                        math.sin((1 - a) * th) / math.sin(th),
                        s * math.sin(a * th) / math.sin(th),
                    )
                r = tuple(w0 * x + w1 * y for x, y in zip(q0, q1, strict=True))
            rp = _rot(q, p)
            pos = (pos[0] + rp[0], pos[1] + rp[1], pos[2] + rp[2])
            q = _qmul(q, r)
        out.append((pos, q))
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--hours", type=float, default=8.0)
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--loop-samples", type=int, default=20_000)
    parser.add_argument("--seed", type=int, default=7)
    parser.add_argument("--no-write", action="store_true", help="print only")
    args = parser.parse_args()

    t_build = time.perf_counter()
    table, raw = build(args.hours, args.seed)
    t_build = time.perf_counter() - t_build
    n_rows = table.num_rows
    print(f"{n_rows:,} rows, {table.nbytes / 1e9:.2f} GB, built in {t_build:.1f} s", flush=True)

    t_tree, tree = _best(lambda: TfTree.from_table(table), args.repeat)
    assert isinstance(tree, TfTree)
    chain = tree.chain(*CHAIN)
    k = len(chain.steps)
    t_samples, samples = _best(lambda: tree.samples(*CHAIN), args.repeat)
    assert samples is not None
    ts = tree.sample_times(*CHAIN)
    n = len(samples.t_ns)  # type: ignore[attr-defined]
    t_lookup, poses = _best(lambda: tree.lookup(*CHAIN, ts), args.repeat)
    print(f"from_table {t_tree:.2f} s, samples {t_samples:.2f} s, lookup {t_lookup:.2f} s")

    ok = poses.valid  # type: ignore[attr-defined]
    t_scipy, ref = _best(lambda: scipy_chain(raw, ts[ok]), 1)
    xyz_ref, q_ref = ref  # type: ignore[misc]
    q = samples.quat_wxyz  # type: ignore[attr-defined]
    sign = np.where(np.sum(q * q_ref, axis=1) < 0, -1.0, 1.0)[:, None]
    dx = float(np.abs(samples.xyz_mm - xyz_ref).max())  # type: ignore[attr-defined]
    dq = float(np.abs(q - q_ref * sign).max())
    m = min(args.loop_samples, n)
    sub = ts[ok][:: max(1, n // m)][:m]
    lists = as_lists(raw)
    t_loop, _ = _best(lambda: python_loop(lists, sub), 1)
    lists.clear()
    loop_rate = len(sub) / t_loop
    print(f"scipy {t_scipy:.2f} s, loop {loop_rate:,.0f} samples/s; max |Δ| {dx:.1e} mm {dq:.1e}")

    total = t_tree + t_samples
    lines = [
        f"Machine: {machine()}; best of {args.repeat} runs, seed {args.seed}.",
        f"A {args.hours:g}-hour shift: {n_rows:,} TRANSFORMS rows (9 links: world → rail "
        "(250 Hz) → base_link (static) → flange (250 Hz) → tool0 (static); world → "
        "positioner (250 Hz) → fixture_1 (static); map → odom (10 Hz) → agv (50 Hz) → "
        "lidar (static)), in log order, 64k-row batches, string frame columns. The TCP "
        f"chain world → tool0 has {k} links; {n:,} TCP samples at flange's log_times.",
        "",
        "| step | work | time s | rate |",
        "|---|---|---|---|",
        f"| `TfTree.from_table` | {n_rows:,} rows | {t_tree:.2f} | {n_rows / t_tree:,.0f} rows/s |",
        f"| `samples(world, tool0)` | {n:,} samples × {k} links | {t_samples:.2f} | "
        f"{n * k / t_samples:,.0f} links/s |",
        f"| `lookup(world, tool0, t)` at those times | {len(ts):,} × {k} links "
        f"| {t_lookup:.2f} | {len(ts) * k / t_lookup:,.0f} links/s |",
        f"| from_table + samples | {n_rows:,} rows | {total:.2f} | {n_rows / total:,.0f} rows/s |",
        f"| scipy `np.interp` + `Slerp` + `Rotation` products, vectorised | {n:,} × {k} "
        f"| {t_scipy:.2f} | {n * k / t_scipy:,.0f} links/s |",
        f"| per-sample Python loop (bisect + slerp + compose), {len(sub):,} samples, "
        f"extrapolated | {n:,} × {k} | {n / loop_rate:,.0f} | {loop_rate * k:,.0f} links/s |",
        "",
        f"Agreement with the scipy reference over all {n:,} samples: max |Δxyz| "
        f"{dx:.1e} mm, max |Δq| {dq:.1e}. Speed-up of `samples` over scipy: "
        f"{t_scipy / t_samples:.1f}×; over the per-sample loop: "
        f"{(n / loop_rate) / t_samples:,.0f}×. Target ≥ 2,000,000 links/s composed: "
        f"{'met' if n * k / t_samples >= 2e6 else 'not met'}.",
    ]
    lines += ["", NOTE]
    body = "\n".join(lines)
    print(body)
    if not args.no_write:
        record("TF tree (bench/tf.py)", body)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
