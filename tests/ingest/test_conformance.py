"""Every file of the MCAP conformance suite is read without losing a message.

For each of the suite's files, the messages ingest found are compared with the
expected JSON: count, channel, log time and bytes (as a multiset: chunked files may
store messages out of log-time order).
"""

from __future__ import annotations

import json
import os
from collections import Counter
from pathlib import Path

import pytest

from ingest.reader import read_log
from ingest.walk import scan

# shared/ lies beside the checkout (as in CI); POSETRAIL_SHARED points elsewhere.
_SHARED = Path(os.environ.get("POSETRAIL_SHARED", Path(__file__).resolve().parents[3] / "shared"))
_DATA = _SHARED / "conformance" / "data"
_FILES = sorted(_DATA.glob("*/*.mcap"))


def _expected(path: Path) -> Counter[tuple[int, int, bytes]]:
    records = json.loads(path.with_suffix(".json").read_text())["records"]
    out: Counter[tuple[int, int, bytes]] = Counter()
    for r in records:
        if r["type"] != "Message":
            continue
        f = dict(r["fields"])
        out[(int(f["channel_id"]), int(f["log_time"]), bytes(int(b) for b in f["data"]))] += 1
    return out


def test_the_suite_is_present() -> None:
    if not _FILES and os.environ.get("CI") != "true":
        pytest.skip(f"conformance data not found at {_DATA}")
    assert len(_FILES) == 416, f"expected the 416 MCAP conformance files under {_DATA}"


@pytest.mark.parametrize("path", _FILES, ids=[p.name for p in _FILES])
def test_conformance_file(path: Path) -> None:
    raw = scan(path)
    seen: Counter[tuple[int, int, bytes]] = Counter()
    for cid, buf in raw.channels.items():
        for t, data in zip(buf.log_times, buf.payloads, strict=True):
            seen[(cid, t, bytes(data))] += 1
    assert seen == _expected(path)
    assert not raw.damaged and not raw.truncated and not raw.orphans
    report = read_log(path).report
    assert report.messages_read == sum(seen.values())
    assert report.messages_lost == 0
    assert report.messages_read == report.messages_ignored + report.messages_decoded
