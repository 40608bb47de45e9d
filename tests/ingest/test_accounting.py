"""Every message is decoded, ignored or lost, and the reason is named."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from mcap.writer import Writer

from ingest import wellknown as wk
from ingest.errors import UnreadableLogError
from ingest.reader import read_log, report_tables
from ingest.schema import Role
from ingest.writer import write_log

from .conftest import T0


def _feature(part: str, x: float | str, *, drop: str | None = None) -> bytes:
    msg = {
        "timestamp": {"sec": T0 // 10**9, "nsec": 5},
        "part_id": part,
        "feature_id": "F1",
        "nominal": {"x": 1.0, "y": 2.0, "z": 3.0},
        "measured": {"x": x, "y": 2.0, "z": 3.0},
        "sigma_mm": 0.01,
        "sensor_id": "probe",
    }
    if drop:
        del msg[drop]
    return json.dumps(msg).encode()


def _start(part: str, t: int) -> bytes:
    msg = {
        "timestamp": {"sec": t // 10**9, "nsec": t % 10**9},
        "part_id": part,
        "job_id": "J",
        "program_id": "P",
        "fixture_id": "FX",
        "event": "start",
    }
    return json.dumps(msg).encode()


def _json_log(
    path: Path,
    payloads: list[bytes],
    *,
    extra_unknown: int = 0,
    started: tuple[str, ...] = ("SN-1", "SN-2"),
) -> Path:
    with path.open("wb") as fh:
        w = Writer(fh)
        w.start()
        eid = w.register_schema(
            "posetrail.PartEvent", "jsonschema", wk.json_schema_bytes("posetrail.PartEvent")
        )
        ech = w.register_channel("/events", "json", eid)
        for part in started:
            w.add_message(ech, log_time=T0 - 10, data=_start(part, T0 - 10), publish_time=T0)
        sid = w.register_schema(
            "posetrail.FeatureMeasurement",
            "jsonschema",
            wk.json_schema_bytes("posetrail.FeatureMeasurement"),
        )
        ch = w.register_channel("/probe", "json", sid)
        for i, p in enumerate(payloads):
            w.add_message(ch, log_time=T0 + i, data=p, publish_time=T0 + i)
        other = w.register_schema("acme.Temperature", "jsonschema", b"{}")
        och = w.register_channel("/cell/temperature", "json", other)
        for i in range(extra_unknown):
            w.add_message(och, log_time=T0 + i, data=b'{"c": 21.5}', publish_time=T0 + i)
        w.finish()
    return path


def test_bad_messages_are_counted_with_reasons(tmp_path: Path) -> None:
    payloads = [
        _feature("SN-1", 1.5),
        _feature("SN-1", "NaN"),  # a string where a number belongs
        json.dumps(json.loads(_feature("SN-1", 0.0)) | {"measured": {"x": None}}).encode(),
        _feature("SN-1", 2.0, drop="sigma_mm"),
        b"{not json",
        _feature("", 1.0),
    ]
    # JSON has no NaN literal in the standard, but Python writers emit one.
    payloads.append(_feature("SN-2", float("nan")))
    result = read_log(_json_log(tmp_path / "bad.mcap", payloads, extra_unknown=3))
    r = result.report
    assert r.messages_read == 12
    assert (r.messages_decoded, r.messages_ignored, r.messages_lost) == (3, 3, 6)
    assert r.messages_read == r.messages_decoded + r.messages_ignored + r.messages_lost
    probe = next(t for t in r.topics if t.topic == "/probe")
    reasons = dict(probe.reasons)
    assert reasons["non-finite coordinates"] == 1
    assert reasons["missing field 'sigma_mm'"] == 1
    assert reasons["empty part_id"] == 1
    assert any(k.startswith("undecodable payload") for k in reasons)
    unknown = next(t for t in r.topics if t.topic == "/cell/temperature")
    assert unknown.messages_ignored == 3 and unknown.role is None
    assert result.tables[Role.FEATURE].num_rows == 1
    files, topics = report_tables([r], "test")
    assert files.column("messages_lost").to_pylist() == [6]
    assert "non-finite coordinates" in " ".join(topics.column("reasons").to_pylist())


@pytest.mark.parametrize("cut_fraction", [0.3, 0.55, 0.8, 0.97])
def test_truncated_log_keeps_complete_messages(tmp_path: Path, tables, cut_fraction) -> None:
    full = write_log(tables, tmp_path / "full.mcap", "ros2", chunk_size=2048)
    data = full.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * cut_fraction)])
    whole = read_log(full).report
    r = read_log(cut).report
    assert r.truncated and r.stopped_at_byte is not None
    assert r.stopped_at_byte <= len(data) * cut_fraction
    # A cut inside the summary section (after the data) loses no message at all.
    assert 0 < r.messages_decoded <= whole.messages_decoded
    if cut_fraction < 0.8:
        assert r.messages_decoded < whole.messages_decoded
    assert r.messages_read == r.messages_decoded + r.messages_ignored + r.messages_lost


def test_damaged_chunk_is_skipped_and_counted(tmp_path: Path, tables) -> None:
    path = write_log(tables, tmp_path / "log.mcap", "ros2", chunk_size=4096, compression="none")
    whole = read_log(path).report
    data = bytearray(path.read_bytes())
    # Flip bytes in the middle of the file: inside some chunk's records, so its CRC fails.
    mid = len(data) // 2
    data[mid : mid + 16] = bytes(b ^ 0xFF for b in data[mid : mid + 16])
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    r = read_log(bad).report
    assert r.damaged
    assert r.messages_lost > 0
    assert r.messages_decoded < whole.messages_decoded
    # Everything outside the damaged chunk still arrives, and nothing goes unaccounted.
    assert r.messages_read == whole.messages_read
    assert r.messages_read == r.messages_decoded + r.messages_ignored + r.messages_lost


def test_not_mcap_is_an_unreadable_log(tmp_path: Path) -> None:
    p = tmp_path / "notes.mcap"
    p.write_bytes(b"hello world, this is not a log")
    with pytest.raises(UnreadableLogError, match=r"notes\.mcap: not an MCAP file"):
        read_log(p)
    with pytest.raises(UnreadableLogError, match="no such file"):
        read_log(tmp_path / "missing.mcap")


def test_orphan_and_duplicate_features_are_lost_with_reasons(tmp_path: Path) -> None:
    payloads = [
        _feature("SN-1", 1.0),
        _feature("SN-1", 1.1),  # the same feature again: the later one wins
        _feature("SN-9", 1.0),  # no part SN-9 ever started
    ]
    result = read_log(_json_log(tmp_path / "dup.mcap", payloads, started=("SN-1",)))
    probe = next(t for t in result.report.topics if t.topic == "/probe")
    assert (probe.messages_read, probe.messages_decoded, probe.messages_lost) == (3, 1, 2)
    reasons = dict(probe.reasons)
    assert reasons == {
        "feature measured for a part that never started": 1,
        "duplicate feature measurement in one part (superseded by a later one)": 1,
    }
    feats = result.tables[Role.FEATURE]
    assert feats.column("measured_x_mm").to_pylist() == [1.1]
    r = result.report
    assert r.messages_read == r.messages_decoded + r.messages_ignored + r.messages_lost


def test_reading_problems_reach_the_ingest_table(tmp_path: Path, tables) -> None:
    full = write_log(tables, tmp_path / "full.mcap", "ros2", chunk_size=2048)
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(full.read_bytes()[: full.stat().st_size // 2])
    r = read_log(cut).report
    files, _ = report_tables([r], "test")
    (row,) = files.to_pylist()
    assert row["truncated"] and row["stopped_at_byte"] == r.stopped_at_byte
    assert (
        "runs past the end of the file" in row["problems"] or "inside a record" in row["problems"]
    )


def test_a_stamp_past_the_int64_range_is_lost_not_a_crash(tmp_path) -> None:
    """A damaged ``sec`` (here 17,650,000,000 s) cannot fit the ns column: lost, with why."""
    import json

    from mcap.writer import Writer

    from ingest import wellknown as wk
    from ingest.reader import read_log

    path = tmp_path / "stamp.mcap"
    with path.open("wb") as f:
        w = Writer(f)
        w.start()
        sid = w.register_schema(
            "posetrail.PartEvent", "jsonschema", wk.json_schema_bytes("posetrail.PartEvent")
        )
        cid = w.register_channel("/events", "json", sid)
        for i, sec in enumerate((1_765_000_000, 17_650_000_000)):
            body = {
                "timestamp": {"sec": sec, "nsec": 0},
                "part_id": f"P-{i}",
                "job_id": "J",
                "program_id": "PRG",
                "fixture_id": "F",
                "event": "start",
            }
            w.add_message(cid, 10**18 + i, json.dumps(body).encode(), 10**18 + i)
        w.finish()
    report = read_log(path).report
    (events,) = [t for t in report.topics if t.topic == "/events"]
    assert (events.messages_decoded, events.messages_lost) == (1, 1)
    assert dict(events.reasons) == {"timestamp out of range (past the year 2262)": 1}
