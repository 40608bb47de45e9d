"""Each reason a mapped message can be lost for, said per topic, on a log a real writer wrote."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest
from mcap_ros2.writer import Writer

from ingest.mapping import parse_mapping
from ingest.reader import read_log
from ingest.schema import Role

T0 = 1_765_000_000 * 1_000_000_000
SEP = "=" * 80
PROBE = (
    "std_msgs/Header header\nstring serial\nstring feature\ngeometry_msgs/Point position\n"
    f"float64 sigma\nstring note\n{SEP}\nMSG: std_msgs/Header\nbuiltin_interfaces/Time stamp\n"
    f"string frame_id\n{SEP}\nMSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec\n"
    f"{SEP}\nMSG: geometry_msgs/Point\nfloat64 x\nfloat64 y\nfloat64 z\n"
)


def _probe(t: int, serial: str, feature: str, sigma: float = 1e-6) -> dict[str, Any]:
    return {
        "header": {"stamp": {"sec": t // 10**9, "nanosec": t % 10**9}, "frame_id": "base"},
        "serial": serial,
        "feature": feature,
        "position": {"x": 0.1, "y": 0.2, "z": 0.3},
        "sigma": sigma,
        "note": "",
    }


@pytest.fixture(scope="module")
def log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("reasons") / "cell.mcap"
    with path.open("wb") as f:
        w = Writer(f)
        text = w.register_msgdef("std_msgs/msg/String", "string data\n")
        probe = w.register_msgdef("cell_msgs/msg/Probe", PROBE)
        s = 10**9

        def ev(t: int, data: str) -> None:
            w.write_message("/cell/part", text, {"data": data}, log_time=t, publish_time=t)

        def pr(t: int, msg: dict[str, Any], topic: str = "/probe") -> None:
            w.write_message(topic, probe, msg, log_time=t, publish_time=t)

        pr(T0, _probe(T0, "", "F1"), "/probe/nopart")  # before any part: outside windows
        ev(T0 + 1 * s, "START P-1 CUT-7 FX-1")
        pr(T0 + 2 * s, _probe(T0 + 2 * s, "P-1", "F1"))  # decoded
        pr(T0 + 2 * s + 1, _probe(T0 + 2 * s, "P-1", "F9"))  # not defined for CUT-7
        pr(T0 + 2 * s + 2, _probe(T0 + 2 * s, "P-404", "F1"))  # a part that never started
        pr(T0 + 2 * s + 3, _probe(T0 + 2 * s, "P-1", "F2", float("nan")))  # NaN sigma
        ev(T0 + 3 * s, "PAUSE P-1")  # neither start nor end: ignored
        ev(T0 + 4 * s, "END P-1")
        pr(T0 + 5 * s, _probe(T0 + 5 * s, "", "F1"), "/probe/nopart")  # after its end
        ev(T0 + 6 * s, "START P-2 OTHER FX-1")
        pr(T0 + 7 * s, _probe(T0 + 7 * s, "P-2", "F1"))  # program without definitions
        ev(T0 + 8 * s, "HELLO")  # does not match the pattern
        w.finish()
    return path


MAPPING: dict[str, Any] = {
    "channels": [
        {
            "topic": "/cell/part",
            "role": "part_event",
            "text": "data",
            "pattern": r"^(?P<event>\w+)\s+(?P<part_id>\S+)"
            r"(?:\s+(?P<program_id>\S+)\s+(?P<fixture_id>\S+))?$",
        },
        {
            "topic": "/probe",
            "role": "feature",
            "feature_id": "feature",
            "part_id": "serial",
            "point": "position",
            "unit": "m",
            "frame": "base",
            "sigma": "sigma",
        },
        {
            "topic": "/probe/nopart",
            "role": "feature",
            "feature_id": "feature",
            "point": "position",
            "unit": "m",
            "frame": "base",
        },
    ],
    "programs": {"CUT-7": {"features": {"F1": {"point": [1.0, 2.0, 3.0]}}}},
}


def test_every_lost_reason_is_counted_on_its_topic(log: Path, tmp_path: Path) -> None:
    result = read_log(log, parse_mapping(MAPPING, tmp_path))
    topics = {t.topic: t for t in result.report.topics}
    probe = dict(topics["/probe"].reasons)
    assert probe["feature 'F9' is not defined for program 'CUT-7'"] == 1
    assert probe["feature measured for a part that never started"] == 1
    assert sum(n for why, n in probe.items() if "'sigma' is NaN" in why) == 1
    assert sum(n for why, n in probe.items() if "program 'OTHER' has no feature" in why) == 1
    assert topics["/probe"].messages_decoded == 1
    nopart = dict(topics["/probe/nopart"].reasons)
    assert nopart == {"feature outside every part's window (no part_id path)": 2}
    events = dict(topics["/cell/part"].reasons)
    assert events["ignored: event 'PAUSE' is neither start nor end"] == 1
    assert sum(n for why, n in events.items() if "does not match pattern" in why) == 1
    for t in result.report.topics:
        assert t.messages_read == t.messages_decoded + t.messages_ignored + t.messages_lost
    feats = result.tables[Role.FEATURE].to_pylist()
    assert [(f["part_id"], f["feature_id"]) for f in feats] == [("P-1", "F1")]
    assert feats[0]["measured_x_mm"] == pytest.approx(100.0)
    assert feats[0]["nominal_x_mm"] == 1.0
    assert feats[0]["sigma_mm"] == pytest.approx(1e-3)


def test_a_field_that_is_not_a_number_is_lost_with_the_path(log: Path, tmp_path: Path) -> None:
    mapping = dict(MAPPING)
    mapping["channels"] = [dict(c) for c in MAPPING["channels"]]
    mapping["channels"][1]["sigma"] = "note"  # a string field read as a number
    result = read_log(log, parse_mapping(mapping, tmp_path))
    probe = dict(next(t for t in result.report.topics if t.topic == "/probe").reasons)
    assert sum(n for why, n in probe.items() if "'note' is not a number" in why) == 5
