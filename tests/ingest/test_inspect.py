"""`inspect`: channels, field trees, first values, TF links and a suggested mapping."""

from __future__ import annotations

import json
import re
import tomllib
from pathlib import Path

import pytest
from mcap.writer import Writer as McapWriter
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from ingest import inspect as insp
from ingest.errors import UnreadableLogError
from ingest.inspect import inspect_logs, render_report, suggest_config
from ingest.msgpath import check_path

from .conftest import T0
from .test_msgpath import (
    PROBE_MSG,
    PROBE_TYPE,
    SEP,
    write_json_cell,
    write_protobuf_probe,
    write_ros2_cell,
)


def _channel(log: insp.LogInfo, topic: str) -> insp.ChannelInfo:
    return next(c for c in log.channels if c.topic == topic)


def _values(c: insp.ChannelInfo) -> dict[str, object]:
    return {f.path: f.value for f in c.fields}


def test_ros2_log_channels_fields_and_tf(tmp_path: Path) -> None:
    (log,) = inspect_logs([write_ros2_cell(tmp_path / "cell.mcap")]).logs
    assert log.from_summary and log.duration_s == 2.0
    table = {
        c.topic: (c.schema_name, c.schema_encoding, c.message_encoding, c.messages)
        for c in log.channels
    }
    assert table == {
        "/cell/part": ("std_msgs/msg/String", "ros2msg", "cdr", 2),
        "/probe/result": (PROBE_TYPE, "ros2msg", "cdr", 2),
        "/tf": ("tf2_msgs/msg/TFMessage", "ros2msg", "cdr", 21),
        "/tf_static": ("tf2_msgs/msg/TFMessage", "ros2msg", "cdr", 1),
    }
    assert _channel(log, "/tf").rate_hz == pytest.approx(10.0)
    assert _channel(log, "/tf_static").rate_hz is None
    assert _channel(log, "/tf").role == "transform" and _channel(log, "/probe/result").role == ""
    probe = _values(_channel(log, "/probe/result"))
    assert probe["serial"] == "SN-0001" and probe["feature"] == "F1"
    assert probe["position.x"] == 0.52 and probe["sigma"] == 2e-5
    assert probe["header.stamp.nanosec"] == 499_999_993
    assert _values(_channel(log, "/cell/part")) == {"data": "START SN-0001 CUT-7 FX-01"}
    assert _values(_channel(log, "/tf"))["transforms[0].child_frame_id"] == "link1"
    links = {(lk.parent, lk.child): (lk.static, lk.samples, lk.topics) for lk in log.tf_links}
    assert links == {
        ("world", "base_link"): (True, 1, ("/tf_static",)),
        ("base_link", "fixture_FX-01"): (True, 1, ("/tf_static",)),
        ("base_link", "fixture_FX-02"): (True, 1, ("/tf_static",)),
        ("link2", "tool0"): (True, 1, ("/tf_static",)),
        ("base_link", "link1"): (False, 21, ("/tf",)),
        ("link1", "link2"): (False, 21, ("/tf",)),
    }
    dyn = next(lk for lk in log.tf_links if lk.child == "link1")
    assert dyn.rate_hz == pytest.approx(10.0) and not dyn.estimated
    assert log.tf_trees[0][0] == "world" and "tool0" in log.tf_trees[0][1]

    text = render_report(inspect_logs([tmp_path / "cell.mcap"]))
    for line in [
        r"/probe/result\s+probe_msgs/msg/ProbeResult\s+cdr/ros2msg\s+2\s+0\.5 Hz",
        r"/tf\s+tf2_msgs/msg/TFMessage\s+cdr/ros2msg\s+21\s+10 Hz",
        r"header\.stamp\s+builtin_interfaces/msg/Time\s+1765000000\.499999993 s",
        r"position\.x\s+float64\s+0\.52",
        r"serial\s+string\s+'SN-0001'",
        r"transforms\[0\]\.child_frame_id\s+string\s+'link1'",
        r"data\s+string\s+'START SN-0001 CUT-7 FX-01'",
        r"base_link → link1\s+dynamic\s+21 samples\s+10 Hz\s+/tf",
        r"link2 → tool0\s+static\s+1 samples\s+-\s+/tf_static",
        r"world → base_link, fixture_FX-01, fixture_FX-02, link1, link2, tool0",
    ]:
        assert re.search(line, text), line


def test_suggest_config_for_a_ros2_cell(tmp_path: Path) -> None:
    report = inspect_logs([write_ros2_cell(tmp_path / "cell.mcap")])
    config = tomllib.loads(suggest_config(report))
    assert config["frames"] == {
        "world": "base_link",
        "tcp": "tool0",
        "fixture": "fixture_{fixture_id}",
    }
    event, feature = sorted(config["channels"], key=lambda c: c["role"] != "part_event")
    assert event["topic"] == "/cell/part" and event["text"] == "data"
    for text, want in [
        ("START SN-0001 CUT-7 FX-01", ("START", "SN-0001", "CUT-7", "FX-01")),
        ("END SN-0001", ("END", "SN-0001", None, None)),
    ]:
        m = re.match(event["pattern"], text)
        assert m is not None, text
        assert (m["event"], m["part_id"], m["program_id"], m["fixture_id"]) == want
    assert feature == {
        "topic": "/probe/result",
        "role": "feature",
        "feature_id": "feature",
        "part_id": "serial",
        "point": "position",
        "unit": "m",
        "frame": "base_link",
        "sigma": "sigma",
        "time": "header.stamp",
    }
    tree = next(c for c in report.logs[0].channels if c.topic == "/probe/result").tree
    assert tree is not None
    for key in ("feature_id", "part_id", "point", "sigma", "time"):
        check_path(tree, feature[key])  # every suggested path is in the schema


def test_json_and_protobuf_logs(tmp_path: Path) -> None:
    report = inspect_logs(
        [write_json_cell(tmp_path / "j.mcap"), write_protobuf_probe(tmp_path / "p.mcap")]
    )
    j, p = report.logs
    probe = _channel(j, "/probe")
    assert (probe.schema_encoding, probe.message_encoding, probe.messages) == (
        "jsonschema",
        "json",
        4,
    )
    assert _values(probe)["name"] == "P0" and _values(probe)["point_mm.x"] == 0.0
    events = _channel(j, "/events")
    assert events.tree is not None and "inferred from the first message" in events.tree.note
    pb = _channel(p, "/probe")
    assert pb.rate_hz == pytest.approx(1.0)
    assert _values(pb)["serial_number"] == "SN-7" and _values(pb)["position.y"] == 20.0
    assert not j.tf_links and "TF: no transforms" in render_report(report)
    config = tomllib.loads(suggest_config(report))
    by_role: dict[str, list[dict[str, object]]] = {}
    for c in config["channels"]:
        by_role.setdefault(c["role"], []).append(c)
    (ev,) = by_role["part_event"]
    assert (ev["topic"], ev["event"], ev["part_id"], ev["fixture_id"]) == (
        "/events",
        "state",
        "barcode",
        "station",
    )
    assert (ev["start"], ev["end"]) == (["BEGIN"], ["END"])
    feats = {(f["topic"], f["point"]): f for f in by_role["feature"]}
    assert feats["/probe", "point_mm"]["unit"] == "mm"
    assert feats["/probe", "point_mm"]["feature_id"] == "name"
    assert feats["/probe", "position"]["feature_id"] == "feature_id"
    assert feats["/probe", "position"]["time"] == "timestamp"
    assert "frames" in config and "world" not in config["frames"]  # no TF: left commented


def test_rosbag2_directory(tmp_path: Path) -> None:
    store = get_typestore(Stores.ROS2_HUMBLE)
    store.register(get_types_from_msg(PROBE_MSG, PROBE_TYPE))
    probe_t = store.types[PROBE_TYPE]
    header_t, time_t = (
        store.types["std_msgs/msg/Header"],
        store.types["builtin_interfaces/msg/Time"],
    )
    point_t, string_t = store.types["geometry_msgs/msg/Point"], store.types["std_msgs/msg/String"]
    bag = tmp_path / "bag"
    with Writer(bag, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        probe = w.add_connection("/probe", PROBE_TYPE, typestore=store)
        text = w.add_connection("/plc/part", "std_msgs/msg/String", typestore=store)
        w.write(
            text, T0, store.serialize_cdr(string_t(data="part_start;SN-5"), string_t.__msgtype__)
        )
        for k in range(5):
            t = T0 + (k + 1) * 10**8
            msg = probe_t(
                header=header_t(stamp=time_t(sec=t // 10**9, nanosec=t % 10**9), frame_id="base"),
                serial="SN-5",
                feature=f"S{k}",
                position=point_t(x=0.1 * k, y=0.0, z=0.0),
                sigma=0.0,
            )
            w.write(probe, t, store.serialize_cdr(msg, PROBE_TYPE))
    (log,) = inspect_logs([bag]).logs
    assert log.source == str(bag)
    assert {c.topic: c.messages for c in log.channels} == {"/plc/part": 1, "/probe": 5}
    assert _values(_channel(log, "/probe"))["feature"] == "S0"
    config = tomllib.loads(suggest_config(inspect_logs([bag])))
    ev = next(c for c in config["channels"] if c["role"] == "part_event")
    m = re.match(ev["pattern"], "part_start;SN-5")
    assert m is not None and m["part_id"] == "SN-5" and m["event"] == "part_start"


def _unsummarised(path: Path, n: int = 30) -> Path:
    with path.open("wb") as fh:
        w = McapWriter(fh, use_chunking=False, use_statistics=False, use_summary_offsets=False)
        w.start("", "test")
        sid = w.register_schema("x.Reading", "jsonschema", b"")
        ch = w.register_channel("/reading", "json", sid)
        for k in range(n):
            w.add_message(
                ch, log_time=T0 + k * 10**8, data=json.dumps({"v": k}).encode(), publish_time=0
            )
        w.finish()
    return path


def test_log_without_summary_is_scanned_and_a_cut_log_keeps_its_prefix(tmp_path: Path) -> None:
    (log,) = inspect_logs([_unsummarised(tmp_path / "a.mcap")]).logs
    assert not log.from_summary
    c = _channel(log, "/reading")
    assert c.messages == 30 and c.rate_hz == pytest.approx(10.0) and _values(c) == {"v": 0}
    assert "full scan (no summary)" in render_report(inspect_logs([tmp_path / "a.mcap"]))
    data = (tmp_path / "a.mcap").read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    (log,) = inspect_logs([cut]).logs
    assert 0 < _channel(log, "/reading").messages < 30
    assert any("scan stopped early" in p for p in log.problems)
    with pytest.raises(UnreadableLogError):
        inspect_logs([tmp_path / "missing.mcap"])


def test_tf_is_sampled_beyond_the_cap(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(insp, "TF_SAMPLE", 5)
    (log,) = inspect_logs([write_ros2_cell(tmp_path / "cell.mcap")]).logs
    dyn = next(lk for lk in log.tf_links if lk.child == "link1")
    assert dyn.estimated and dyn.samples == 21 and dyn.rate_hz == pytest.approx(10.0)
    assert log.tf_note == "sampled: /tf: first 5 of 21 messages decoded (sample counts scaled)"
    assert "~21 samples" in render_report(inspect_logs([tmp_path / "cell.mcap"]))


def test_hostile_channels_are_reported_not_fatal(tmp_path: Path) -> None:
    path = tmp_path / "bad.mcap"
    recursive = f"pkg/B b\n{SEP}MSG: pkg/B\npkg/A[] a\n{SEP}MSG: pkg/A\npkg/B b\n"
    with path.open("wb") as fh:
        w = McapWriter(fh)
        w.start("", "test")
        deep = w.register_channel("/deep", "json", w.register_schema("x.Deep", "jsonschema", b""))
        rec = w.register_channel(
            "/rec", "cdr", w.register_schema("pkg/msg/A", "ros2msg", recursive.encode())
        )
        huge = w.register_channel(
            "/huge", "cdr", w.register_schema("pkg/msg/V", "ros2msg", b"float64[] v\n")
        )
        w.add_message(deep, log_time=T0, data=b"[" * 100_000 + b"]" * 100_000, publish_time=0)
        w.add_message(rec, log_time=T0, data=b"\x00\x01\x00\x00" + b"\x00" * 4, publish_time=0)
        w.add_message(
            huge,
            log_time=T0,
            data=b"\x00\x01\x00\x00\x00\x00\x00\x80" + b"\x00" * 8,
            publish_time=0,
        )
        w.finish()
    (log,) = inspect_logs([path]).logs
    assert "nested too deeply" in _channel(log, "/deep").problem
    rec_c = _channel(log, "/rec")
    assert (
        rec_c.tree is not None
        and "recursive type" in rec_c.tree.children[0].children[0].element.note
    )  # type: ignore[union-attr]
    assert "undecodable payload" in _channel(log, "/huge").problem
    text = render_report(inspect_logs([path]))
    assert "! schema 'x.Deep'" in text and "! first message: undecodable payload" in text
    tomllib.loads(suggest_config(inspect_logs([path])))


def test_pattern_and_fixture_template_guesses() -> None:
    pattern, note = insp._text_pattern("START SN-1 PRG-A FX-01 JOB-7")
    assert "built from the first message" in note
    for text, want in [
        ("START SN-1 PRG-A FX-01 JOB-7", ("START", "SN-1", "PRG-A", "FX-01", "JOB-7")),
        ("END SN-1 PRG-A", ("END", "SN-1", "PRG-A", None, None)),
        ("END SN-1", ("END", "SN-1", None, None, None)),
    ]:
        m = re.match(pattern, text)
        assert m is not None, text
        assert (m["event"], m["part_id"], m["program_id"], m["fixture_id"], m["job_id"]) == want
    pattern, note = insp._text_pattern("SN-1|begin")
    m = re.match(pattern, "SN-1|end")
    assert m is not None and (m["part_id"], m["event"]) == ("SN-1", "end")
    _, note = insp._text_pattern("hello")
    assert "one word" in note
    frames = ["fixture_FX-01", "fixture_FX-02", "workpiece"]
    assert insp._template(frames, {"FX-01"}) == "fixture_{fixture_id}"
    assert insp._template(["st1/fix", "st2/fix"], set()) == "{fixture_id}/fix"
    assert insp._template(["jig"], {"FX-01"}) == "jig"
