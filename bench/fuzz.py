"""10,000 mutated logs through ingest: each must give a report or an IngestError.

Baseline in the same run: the official ``mcap`` reader (``make_reader`` +
``iter_messages``) on the same mutated bytes, counting how often it raises.
"""

from __future__ import annotations

import argparse
import io
import random
import sys
import tempfile
import time
import traceback
from collections import Counter
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from mcap.reader import make_reader

from bench._machine import machine, record
from ingest.errors import IngestError
from ingest.fuzzing import mutate
from ingest.reader import read_log
from ingest.writer import write_log
from tests.ingest.conftest import small_tables


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--cases", type=int, default=10_000)
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args()
    rng = random.Random(args.seed)
    outcomes: Counter[str] = Counter()
    baseline: Counter[str] = Counter()
    crashes: list[str] = []
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        originals = {
            enc: write_log(
                small_tables(n_tcp=120), root / f"{enc}.mcap", enc, chunk_size=2048
            ).read_bytes()
            for enc in ("ros2", "json", "protobuf")
        }
        t0 = time.perf_counter()
        for i in range(args.cases):
            enc = rng.choice(sorted(originals))
            data = mutate(originals[enc], rng)
            path = root / "case.mcap"
            path.write_bytes(data)
            try:
                r = read_log(path).report
                balanced = r.messages_read == (
                    r.messages_decoded + r.messages_ignored + r.messages_lost
                )
                outcomes["report" if balanced else "UNBALANCED"] += 1
                if r.damaged or r.truncated:
                    outcomes["report: damaged or truncated"] += 1
            except IngestError:
                outcomes["IngestError"] += 1
            except Exception:
                outcomes["CRASH"] += 1
                crashes.append(f"case {i} ({enc}): {traceback.format_exc(limit=2)}")
            try:
                for _ in make_reader(io.BytesIO(data)).iter_messages():
                    pass
                baseline["no error"] += 1
            except Exception as exc:
                baseline[type(exc).__name__] += 1
        seconds = time.perf_counter() - t0
    for c in crashes[:5]:
        print(c)
    lines = [
        f"Machine: {machine()}.",
        "",
        f"{args.cases} mutated logs (bit flips, truncations, spliced ranges, zeroed ranges) of"
        f" three small valid logs (ros2/json/protobuf, 2 KiB chunks), seed {args.seed},"
        f" {seconds:.1f} s in all.",
        "",
        "| outcome | posetrail ingest |",
        "|---|---|",
        *(f"| {k} | {v} |" for k, v in sorted(outcomes.items())),
        "",
        "Baseline, same bytes, official `mcap` `make_reader(...).iter_messages()`:",
        "",
        "| outcome | cases |",
        "|---|---|",
        *(f"| {k} | {v} |" for k, v in baseline.most_common()),
    ]
    record("Ingest fuzzing (bench/fuzz.py)", "\n".join(lines))
    print("\n".join(lines))
    return 1 if crashes or outcomes["UNBALANCED"] else 0


if __name__ == "__main__":
    sys.exit(main())
