"""posetrail's own CDR PartEvent / FeatureMeasurement, column-wise, against mcap_ros2's
per-message decoder on logs written by mcap_ros2's writer: the same canonical tables and
the same reasons, with empty and non-ASCII strings, every string length mod 8 (so every
alignment of the float64s that follow), NaN, infinities, negative sigma, bad events, and
hand-made payloads no writer produces (truncated, no NUL, invalid UTF-8)."""

from __future__ import annotations

import math
import struct
from pathlib import Path

from ingest import wellknown as wk
from ingest.cdr_flat import flat_decoder
from ingest.reader import read_log
from ingest.schema import Role
from tests.ingest.test_fastpaths import TOPIC, _compare, _ros2, _stamp

EVENT = "posetrail_msgs/msg/PartEvent"
FEATURE = "posetrail_msgs/msg/FeatureMeasurement"
TEXTS = [
    "",
    "P",
    "P-17",
    "Werkstück-ä",
    "日本語の部品",
    "x" * 7,
    "y" * 8,
    "z" * 9,
    "job\n0",
    "a\0b",
]


def _text(i: int, k: int) -> str:
    return TEXTS[(i * 7 + k * 3) % len(TEXTS)]


def _cdr_string(s: bytes, *, nul: bool = True) -> bytes:
    body = s + (b"\0" if nul else b"")
    return struct.pack("<I", len(body)) + body


def _raw_event(strings: list[bytes], *, nul: bool = True) -> bytes:
    out = b"\x00\x01\x00\x00" + struct.pack("<iI", 1_765_000_000, 5)
    for s in strings:
        out += b"\0" * (-(len(out) - 4) % 4)
        out += _cdr_string(s, nul=nul)
    return out


def test_part_events_match_per_message(tmp_path: Path) -> None:
    msgs = []
    for i in range(500):
        msgs.append(
            {
                "stamp": _stamp(i),
                "part_id": _text(i, 0) or f"P-{i}",
                "job_id": _text(i, 1),
                "program_id": _text(i, 2),
                "fixture_id": _text(i, 3),
                "event": wk.EVENT_START if i % 2 else wk.EVENT_END,
            }
        )
    msgs[5]["part_id"] = ""  # lost: empty part_id
    msgs[6]["event"] = "pause"  # lost: neither start nor end
    msgs[7]["event"] = "star"
    msgs[8]["event"] = "START"
    raw = [
        _raw_event([b"P-1", b"", b"", b"", b"start"])[:-3],  # truncated: undecodable
        _raw_event([b"P-2", b"j", b"p", b"f", b"end"], nul=False),  # no NULs
        _raw_event([b"P-3", b"", b"", b"", b"start"])[:10],
    ]
    path = tmp_path / "events.mcap"
    _ros2(path, EVENT, msgs, raw=raw)
    slow = _compare(path)[TOPIC]
    assert slow == 4 + len(raw)  # the bad ones only, one by one
    report = read_log(path).report
    assert report.messages_read == len(msgs) + len(raw)


def test_invalid_utf8_part_events(tmp_path: Path) -> None:
    msgs = [
        {"stamp": _stamp(i), "part_id": f"P-{i}", "job_id": "", "program_id": "prog",
         "fixture_id": "FX", "event": "start"}
        for i in range(50)
    ]  # fmt: skip
    raw = [_raw_event([b"P-\xff", b"", b"", b"", b"start"])]
    path = tmp_path / "utf8.mcap"
    _ros2(path, EVENT, msgs, raw=raw)
    _compare(path)  # the piece with the bad byte goes one by one, same rows and reasons


def test_features_match_per_message(tmp_path: Path) -> None:
    msgs = []
    for i in range(600):
        msgs.append(
            {
                "stamp": _stamp(i),
                "part_id": f"P-{i // 4}" + _text(i, 0),
                "feature_id": _text(i, 1),
                "nominal": {"x": 0.5 * i, "y": -1.25, "z": 1e-300},
                "measured": {"x": 0.5 * i + 1e-3, "y": -0.0, "z": 5e-324},
                "sigma_mm": 0.002 * (i % 3),
                "sensor_id": _text(i, 2),
            }
        )
    msgs[3]["measured"]["x"] = math.nan  # lost: non-finite coordinates
    msgs[4]["nominal"]["z"] = math.inf
    msgs[5]["sigma_mm"] = -0.001  # lost: negative sigma
    msgs[6]["sigma_mm"] = math.nan
    msgs[7]["part_id"] = ""  # lost: empty part_id
    path = tmp_path / "features.mcap"
    _ros2(path, FEATURE, msgs, raw=[b"\x00\x01\x00\x00" + b"\x01" * 30])
    assert _compare(path)[TOPIC] == 5 + 1


def test_other_definitions_are_not_read_here() -> None:
    own = wk.ROS2_MSGDEFS[EVENT]
    assert flat_decoder(Role.PART_EVENT, EVENT, own.encode()) is not None
    spaced = "# posetrail's event\n" + own.replace("string job_id", "string   job_id  # job")
    assert flat_decoder(Role.PART_EVENT, EVENT, spaced.encode()) is not None
    extra = own + "float64 weight_kg\n"  # a cell's message of the same name
    assert flat_decoder(Role.PART_EVENT, EVENT, extra.encode()) is None
    assert flat_decoder(Role.PART_EVENT, EVENT, b"\xff") is None
    assert flat_decoder(Role.FEATURE, EVENT, own.encode()) is None


def test_simulated_shift_events_and_features_column_wise(tmp_path: Path) -> None:
    from ingest.writer import write_log
    from tests.ingest.conftest import small_tables

    path = tmp_path / "small.ros2.mcap"
    write_log(small_tables(), path, "ros2")
    _compare(path)
    by_role = {t.role: t for t in read_log(path).report.topics}
    for role in (Role.PART_EVENT, Role.FEATURE):
        assert by_role[role].messages_read > 0
        assert by_role[role].messages_slow_path == 0
