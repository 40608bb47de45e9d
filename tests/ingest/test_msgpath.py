"""Message paths over logs written by the real writers, in all three encodings."""

from __future__ import annotations

import json
import math
import struct
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory, timestamp_pb2
from mcap.reader import make_reader
from mcap.writer import Writer as McapWriter
from mcap_protobuf.writer import Writer as ProtobufWriter
from mcap_ros2.writer import Writer as Ros2Writer

from ingest import wellknown as wk
from ingest.decode import parser_for
from ingest.errors import MessageFieldError, MessagePathError, SchemaTreeError
from ingest.msgpath import (
    MAX_DEPTH,
    Kind,
    as_float,
    as_str,
    as_time_ns,
    as_xyz,
    check_path,
    compile_path,
    decode_first,
    field_rows,
    parse_path,
    schema_tree,
)

from .conftest import T0

SEP = "=" * 80 + "\n"
PROBE_MSG = (
    "std_msgs/Header header\nstring serial\nstring feature\ngeometry_msgs/Point position\n"
    "float64 sigma\n"
    f"{SEP}MSG: std_msgs/Header\nbuiltin_interfaces/Time stamp\nstring frame_id\n"
    f"{SEP}MSG: geometry_msgs/Point\nfloat64 x\nfloat64 y\nfloat64 z\n"
)
PROBE_TYPE = "probe_msgs/msg/ProbeResult"
STRING_TYPE = "std_msgs/msg/String"
TF_TYPE = "tf2_msgs/msg/TFMessage"


def stamp(t: int) -> dict[str, int]:
    return {"sec": t // 10**9, "nanosec": t % 10**9}


def tf_msg(t: int, links: list[tuple[str, str, tuple[float, float, float]]]) -> dict[str, Any]:
    return {
        "transforms": [
            {
                "header": {"stamp": stamp(t), "frame_id": parent},
                "child_frame_id": child,
                "transform": {
                    "translation": dict(zip("xyz", xyz, strict=True)),
                    "rotation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0},
                },
            }
            for parent, child, xyz in links
        ]
    }


def write_ros2_cell(path: Path, n_tf: int = 21) -> Path:
    """A ROS 2 cell log: custom probe type, String events, a moving /tf chain, /tf_static."""
    with path.open("wb") as fh:
        w = Ros2Writer(fh)
        probe = w.register_msgdef(PROBE_TYPE, PROBE_MSG)
        text = w.register_msgdef(STRING_TYPE, "string data\n")
        tf = w.register_msgdef(TF_TYPE, wk.ROS2_MSGDEFS[TF_TYPE])
        static = [
            ("world", "base_link", (0.0, 0.0, 0.0)),
            ("base_link", "fixture_FX-01", (1.0, 0.0, 0.0)),
            ("base_link", "fixture_FX-02", (1.0, 1.0, 0.0)),
            ("link2", "tool0", (0.0, 0.0, 0.1)),
        ]
        w.write_message("/tf_static", tf, tf_msg(T0, static), log_time=T0, publish_time=T0)
        w.write_message(
            "/cell/part",
            text,
            {"data": "START SN-0001 CUT-7 FX-01"},
            log_time=T0 + 1,
            publish_time=T0 + 1,
        )
        for i in range(n_tf):  # 10 Hz over 2 s
            t = T0 + i * 100_000_000
            links = [
                ("base_link", "link1", (0.1 * i, 0.0, 0.5)),
                ("link1", "link2", (0.0, 0.2, 0.0)),
            ]
            w.write_message("/tf", tf, tf_msg(t, links), log_time=t, publish_time=t)
        for k, (feature, xyz) in enumerate([("F1", (0.52, 0.02, 0.0)), ("F2", (0.6, 0.1, 0.025))]):
            t = T0 + 500_000_000 + k * 100_000_000
            msg = {
                "header": {"stamp": stamp(t - 7), "frame_id": "base_link"},
                "serial": "SN-0001",
                "feature": feature,
                "position": dict(zip("xyz", xyz, strict=True)),
                "sigma": 2e-5,
            }
            w.write_message("/probe/result", probe, msg, log_time=t, publish_time=t)
        t_end = T0 + 2_000_000_000
        w.write_message(
            "/cell/part", text, {"data": "END SN-0001"}, log_time=t_end, publish_time=t_end
        )
        w.finish()
    return path


def _probe_proto() -> Any:
    f = descriptor_pb2.FieldDescriptorProto
    pool = descriptor_pool.DescriptorPool()
    ts = descriptor_pb2.FileDescriptorProto()
    timestamp_pb2.DESCRIPTOR.CopyToProto(ts)
    pool.Add(ts)
    fdp = descriptor_pb2.FileDescriptorProto(name="probe/probe.proto", package="probe")
    fdp.syntax = "proto3"
    fdp.dependency.append("google/protobuf/timestamp.proto")
    vec = fdp.message_type.add(name="Vec3")
    for i, k in enumerate("xyz"):
        vec.field.add(name=k, number=i + 1, type=f.TYPE_DOUBLE, label=f.LABEL_OPTIONAL)
    res = fdp.message_type.add(name="ProbeResult")
    specs = [
        ("timestamp", f.TYPE_MESSAGE, ".google.protobuf.Timestamp", False),
        ("serial_number", f.TYPE_STRING, None, False),
        ("feature_id", f.TYPE_STRING, None, False),
        ("position", f.TYPE_MESSAGE, ".probe.Vec3", False),
        ("sigma", f.TYPE_DOUBLE, None, False),
        ("points", f.TYPE_MESSAGE, ".probe.Vec3", True),
    ]
    for i, (name, kind, tname, rep) in enumerate(specs):
        fd = res.field.add(name=name, number=i + 1, type=kind)
        fd.label = f.LABEL_REPEATED if rep else f.LABEL_OPTIONAL
        if tname:
            fd.type_name = tname
    pool.Add(fdp)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName("probe.ProbeResult"))


def write_protobuf_probe(path: Path) -> Path:
    cls = _probe_proto()
    with path.open("wb") as fh:
        w = ProtobufWriter(fh)
        for k in range(3):
            m = cls(serial_number="SN-7", feature_id=f"F{k}", sigma=0.01 * (k + 1))
            m.timestamp.seconds, m.timestamp.nanos = 1_765_000_000 + k, 250
            m.position.x, m.position.y, m.position.z = 10.0 + k, 20.0, 30.0
            for j in range(k + 1):
                m.points.add(x=float(j), y=0.0, z=float(-j))
            w.write_message("/probe", m, log_time=T0 + k * 10**9, publish_time=T0 + k * 10**9)
        w.finish()
    return path


PROBE_JSON_SCHEMA = {
    "title": "cell.Probe",
    "type": "object",
    "$defs": {
        "vec": {"type": "object", "properties": {k: {"type": "number"} for k in "xyz"}},
        "time": {
            "type": "object",
            "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}},
        },
    },
    "properties": {
        "timestamp": {"$ref": "#/$defs/time"},
        "part": {"type": "string"},
        "name": {"type": "string"},
        "point_mm": {"$ref": "#/$defs/vec"},
        "sigma": {"type": ["number", "null"]},
        "samples": {"type": "array", "items": {"$ref": "#/$defs/vec"}},
    },
}


def write_json_cell(path: Path) -> Path:
    """JSON channels: a jsonschema probe with $defs/$ref, and an event channel without schema."""
    with path.open("wb") as fh:
        w = McapWriter(fh)
        w.start("", "test")
        sid = w.register_schema("cell.Probe", "jsonschema", json.dumps(PROBE_JSON_SCHEMA).encode())
        eid = w.register_schema("cell.Event", "jsonschema", b"")
        probe = w.register_channel("/probe", "json", sid)
        event = w.register_channel("/events", "json", eid)
        ev = {
            "timestamp": {"sec": 1, "nsec": 5},
            "state": "BEGIN",
            "barcode": "SN-9",
            "station": "FX-02",
        }
        w.add_message(event, log_time=T0, data=json.dumps(ev).encode(), publish_time=T0)
        for k in range(4):
            msg = {
                "timestamp": {"sec": 1_765_000_000, "nsec": k},
                "part": "SN-9",
                "name": f"P{k}",
                "point_mm": {"x": 1.5 * k, "y": 2.0, "z": -3.0},
                "sigma": 0.02,
                "samples": [{"x": 0.0, "y": 0.0, "z": float(j)} for j in range(k + 1)],
            }
            t = T0 + (k + 1) * 250_000_000
            w.add_message(probe, log_time=t, data=json.dumps(msg).encode(), publish_time=t)
        w.finish()
    return path


def decoded(path: Path, topic: str) -> Iterator[tuple[Any, Any]]:
    """(schema tree, decoded message) of every message on ``topic``, via ingest's parsers."""
    with path.open("rb") as fh:
        for schema, channel, message in make_reader(fh).iter_messages(topics=[topic]):
            assert schema is not None
            parse = parser_for(channel.message_encoding, schema.name, schema.data)
            tree = schema_tree(
                schema.name, schema.encoding, schema.data, first_message=message.data
            )
            yield tree, parse(message.data)


# --------------------------------------------------------------------------- syntax
def test_parse_path_syntax() -> None:
    assert parse_path("header.stamp") == ("header", "stamp")
    assert parse_path("transforms[0].child_frame_id") == ("transforms", 0, "child_frame_id")
    assert parse_path("points[-1][2].z") == ("points", -1, 2, "z")
    for bad in ["", " ", ".a", "a.", "a..b", "[0]", "a[", "a[x]", "a[0]b", "a b", "a[1.5]"]:
        with pytest.raises(MessagePathError, match=r"path|empty"):
            parse_path(bad)


# --------------------------------------------------------------------------- ROS 2
def test_ros2_paths_resolve_and_read(tmp_path: Path) -> None:
    log = write_ros2_cell(tmp_path / "cell.mcap")
    (tree, first), (_, second) = list(decoded(log, "/probe/result"))
    assert tree.type_name == PROBE_TYPE
    assert tree.field_names == ("header", "serial", "feature", "position", "sigma")
    stamp_node = check_path(tree, "header.stamp")
    assert stamp_node.is_time and stamp_node.type_name == "builtin_interfaces/msg/Time"
    assert check_path(tree, "position").is_xyz
    assert check_path(tree, "sigma").kind is Kind.SCALAR
    assert check_path(tree, "serial").kind is Kind.STRING
    assert compile_path("header.stamp").read_time_ns(first) == T0 + 500_000_000 - 7
    assert compile_path("position").read_xyz(second) == (0.6, 0.1, 0.025)
    assert compile_path("position.y").read_float(first) == 0.02
    assert compile_path("feature").read_str(second) == "F2"
    assert compile_path("header.frame_id")(first) == "base_link"
    tf_tree, tf = next(iter(decoded(log, "/tf")))
    node = check_path(tf_tree, "transforms[0].transform.translation")
    assert node.is_xyz and node.type_name == "geometry_msgs/msg/Vector3"
    assert compile_path("transforms[0].child_frame_id")(tf) == "link1"
    assert compile_path("transforms[-1].child_frame_id")(tf) == "link2"
    assert compile_path("transforms[1].transform.translation").read_xyz(tf) == (0.0, 0.2, 0.0)
    assert compile_path("transforms[-2].header.stamp").read_time_ns(tf) == T0


def test_ros2_schema_errors_name_the_existing_fields(tmp_path: Path) -> None:
    log = write_ros2_cell(tmp_path / "cell.mcap")
    tree, msg = next(iter(decoded(log, "/probe/result")))
    with pytest.raises(MessagePathError) as info:
        check_path(tree, "pos.x")
    assert str(info.value) == (
        "path 'pos.x': 'pos' is not a field of probe_msgs/msg/ProbeResult; "
        "fields: header, serial, feature, position, sigma"
    )
    with pytest.raises(
        MessagePathError, match=r"'w' is not a field of geometry_msgs/msg/Point; fields: x, y, z"
    ):
        check_path(tree, "position.w")
    with pytest.raises(MessagePathError, match=r"fields: sec, nanosec"):
        check_path(tree, "header.stamp.nsec")
    with pytest.raises(
        MessagePathError, match=r"'position\.x' has type float64 and has no field 'q'"
    ):
        check_path(tree, "position.x.q")
    with pytest.raises(
        MessagePathError, match=r"'header' has type std_msgs/msg/Header, not a list"
    ):
        check_path(tree, "header[0]")
    tf_tree, tf = next(iter(decoded(log, "/tf")))
    with pytest.raises(
        MessagePathError, match=r"index it first, e\.g\. 'transforms\[0\]\.child_frame_id'"
    ):
        check_path(tf_tree, "transforms.child_frame_id")
    # The same mistakes, at read time, on the decoded objects.
    with pytest.raises(
        MessageFieldError,
        match=r"'the message' has no field 'pos'; fields: header, serial, feature, position, sigma",
    ):
        compile_path("pos.x")(msg)
    with pytest.raises(
        MessageFieldError, match=r"index 2 is out of range: 'transforms' has 2 items"
    ):
        compile_path("transforms[2].child_frame_id")(tf)
    with pytest.raises(MessageFieldError, match=r"index -3 is out of range"):
        compile_path("transforms[-3]")(tf)
    with pytest.raises(
        MessageFieldError, match=r"'serial' is not a number: got a str \('SN-0001'\)"
    ):
        compile_path("serial").read_float(msg)
    with pytest.raises(MessageFieldError, match=r"'sigma' is not a string"):
        compile_path("sigma").read_str(msg)
    with pytest.raises(MessageFieldError, match=r"'serial' is not a list"):
        compile_path("serial[0]")(msg)
    with pytest.raises(MessageFieldError, match=r"'serial' is not a time"):
        compile_path("serial").read_time_ns(msg)


def test_fixed_and_bounded_arrays() -> None:
    text = "float64[3] v\nint32[<=4] b\nstring<=8 s\nstring[] names\n"
    tree = schema_tree("pkg/msg/A", "ros2msg", text.encode())
    v, b, s = check_path(tree, "v"), check_path(tree, "b"), check_path(tree, "s")
    assert (v.kind, v.length, v.type_name) == (Kind.ARRAY, 3, "float64[3]")
    assert (b.bound, b.type_name) == (4, "int32[<=4]")
    assert (s.kind, s.bound) == (Kind.STRING, 8)
    assert check_path(tree, "v[-3]").type_name == "float64"
    assert check_path(tree, "names[0]").kind is Kind.STRING
    with pytest.raises(
        MessagePathError, match=r"index 3 is out of range for 'v' \(a fixed array of 3\)"
    ):
        check_path(tree, "v[3]")


def test_ros2idl_schema() -> None:
    idl = (
        "module probe_msgs {\n  module msg {\n    struct Point3 {\n      double x;\n"
        "      double y;\n      double z;\n    };\n    struct Hit {\n      string serial;\n"
        "      probe_msgs::msg::Point3 where;\n      sequence<double> samples;\n    };\n"
        "  };\n};\n"
    )
    tree = schema_tree("probe_msgs/msg/Hit", "ros2idl", idl.encode())
    assert tree.field_names == ("serial", "where", "samples")
    assert check_path(tree, "where").is_xyz
    assert check_path(tree, "samples").kind is Kind.ARRAY


# --------------------------------------------------------------------------- protobuf
def test_protobuf_paths(tmp_path: Path) -> None:
    log = write_protobuf_probe(tmp_path / "pb.mcap")
    msgs = list(decoded(log, "/probe"))
    tree, last = msgs[-1]
    assert tree.type_name == "probe.ProbeResult"
    assert tree.field_names == (
        "timestamp",
        "serial_number",
        "feature_id",
        "position",
        "sigma",
        "points",
    )  # the schema's names, not camelCase
    assert check_path(tree, "timestamp").is_time
    assert check_path(tree, "timestamp").type_name == "google.protobuf.Timestamp"
    assert check_path(tree, "points[0]").is_xyz
    assert check_path(tree, "points").type_name == "probe.Vec3[]"
    assert compile_path("timestamp").read_time_ns(last) == (1_765_000_000 + 2) * 10**9 + 250
    assert compile_path("position").read_xyz(last) == (12.0, 20.0, 30.0)
    assert compile_path("points[-1].z").read_float(last) == -2.0
    assert compile_path("feature_id").read_str(last) == "F2"
    assert math.isclose(compile_path("sigma").read_float(last), 0.03)
    with pytest.raises(
        MessagePathError,
        match=r"'featureId' is not a field of probe\.ProbeResult; fields: timestamp, serial_number",
    ):
        check_path(tree, "featureId")
    with pytest.raises(
        MessageFieldError,
        match=r"has no field 'featureId'; fields: timestamp, serial_number, feature_id",
    ):
        compile_path("featureId")(last)
    with pytest.raises(MessageFieldError, match=r"index 3 is out of range: 'points' has 3 items"):
        compile_path("points[3].z")(last)
    with pytest.raises(MessageFieldError, match="has no field 'ListFields'"):
        compile_path("ListFields")(last)  # methods are not fields


# --------------------------------------------------------------------------- JSON
def test_json_schema_paths_with_refs(tmp_path: Path) -> None:
    log = write_json_cell(tmp_path / "j.mcap")
    tree, msg = list(decoded(log, "/probe"))[2]
    assert tree.field_names == ("timestamp", "part", "name", "point_mm", "sigma", "samples")
    assert check_path(tree, "timestamp").is_time
    assert check_path(tree, "point_mm").is_xyz
    assert check_path(tree, "sigma").type_name == "float64"
    assert check_path(tree, "samples[-1]").is_xyz
    assert compile_path("timestamp").read_time_ns(msg) == 1_765_000_000 * 10**9 + 2
    assert compile_path("point_mm").read_xyz(msg) == (3.0, 2.0, -3.0)
    assert compile_path("samples[-1].z").read_float(msg) == 2.0
    assert compile_path("name").read_str(msg) == "P2"
    with pytest.raises(
        MessagePathError,
        match=r"'point' is not a field of cell\.Probe; "
        r"fields: timestamp, part, name, point_mm, sigma, samples",
    ):
        check_path(tree, "point.x")
    with pytest.raises(
        MessageFieldError, match=r"'the message' has no field 'point'; fields: timestamp, part"
    ):
        compile_path("point")(msg)


def test_json_without_schema_uses_the_first_message(tmp_path: Path) -> None:
    log = write_json_cell(tmp_path / "j.mcap")
    tree, msg = next(iter(decoded(log, "/events")))
    assert tree.field_names == ("timestamp", "state", "barcode", "station")
    assert "inferred from the first message" in tree.note
    assert check_path(tree, "timestamp").is_time
    assert compile_path("barcode").read_str(msg) == "SN-9"
    assert compile_path("timestamp").read_time_ns(msg) == 10**9 + 5
    for data in (b"", b"{}", b"not json", b'{"type": "object"}'):
        t = schema_tree("x", "jsonschema", data, first_message=b'{"a": {"b": [1, 2]}}')
        assert check_path(t, "a.b[1]").type_name == "int64"
    with pytest.raises(SchemaTreeError, match="no message to read"):
        schema_tree("x", "jsonschema", b"")


# --------------------------------------------------------------------------- values
def test_value_helpers_refuse_with_reasons() -> None:
    assert as_float(3) == 3.0
    for bad, reason in [
        ("1.5", r"'v' is not a number: got a str \('1\.5'\)"),
        (True, "is not a number: got a bool"),
        (None, "is not a number: got a NoneType"),
        (float("nan"), "'v' is NaN"),
        (float("-inf"), "'v' is -infinite"),
    ]:
        with pytest.raises(MessageFieldError, match=reason):
            as_float(bad, "v")
    with pytest.raises(MessageFieldError, match="is not a string: got a int"):
        as_str(5, "v")
    assert as_xyz({"x": 1, "y": 2.5, "z": -1}) == (1.0, 2.5, -1.0)
    assert as_xyz([1, 2, 3]) == (1.0, 2.0, 3.0)
    with pytest.raises(MessageFieldError, match=r"not an \{x, y, z\} value: no z"):
        as_xyz({"x": 1, "y": 2}, "p")
    with pytest.raises(MessageFieldError, match=r"'p\.y' is NaN"):
        as_xyz({"x": 1, "y": float("nan"), "z": 0}, "p")
    with pytest.raises(MessageFieldError, match="a list of 2"):
        as_xyz([1, 2], "p")
    assert as_time_ns({"sec": 2, "nanosec": 5}) == 2 * 10**9 + 5
    assert as_time_ns({"sec": 2, "nsec": 5}) == 2 * 10**9 + 5
    assert as_time_ns({"seconds": -1, "nanos": 5}) == -(10**9) + 5
    assert as_time_ns(123) == 123
    with pytest.raises(MessageFieldError, match=r"'t\.nsec' is 1000000000, outside"):
        as_time_ns({"sec": 2, "nsec": 10**9}, "t")
    with pytest.raises(MessageFieldError, match=r"'t\.sec' is not an integer: got a float"):
        as_time_ns({"sec": 2.5, "nsec": 0}, "t")
    with pytest.raises(MessageFieldError, match="is not a time"):
        as_time_ns(1.5, "t")


# --------------------------------------------------------------------------- hostile
def test_recursive_msg_is_not_expanded() -> None:
    text = f"pkg/B b\n{SEP}MSG: pkg/B\npkg/A[] a\nstring tag\n{SEP}MSG: pkg/A\npkg/B b\n"
    tree = schema_tree("pkg/msg/A", "ros2msg", text.encode())
    inner = check_path(tree, "b.a[0]")
    assert inner.children == ()
    assert inner.note == "recursive type, not expanded: pkg/msg/A → pkg/msg/B → pkg/msg/A"
    assert check_path(tree, "b.tag").kind is Kind.STRING
    with pytest.raises(MessagePathError, match="recursive type, not expanded"):
        check_path(tree, "b.a[0].b")
    rows = field_rows(tree)
    assert ("b.a[0]", "pkg/msg/A") in rows and len(rows) == 4
    # The JSON equivalent: a $ref back to the root.
    schema = {"type": "object", "properties": {"kids": {"type": "array", "items": {"$ref": "#"}}}}
    jt = schema_tree("t", "jsonschema", json.dumps(schema).encode())
    assert "recursive" in check_path(jt, "kids[0]").note


def test_absurd_depth_and_fan_out_are_refused() -> None:
    chain = (
        "pkg/T0 next\n"
        + "".join(f"{SEP}MSG: pkg/T{i}\npkg/T{i + 1} next\n" for i in range(60))
        + f"{SEP}MSG: pkg/T60\nfloat64 v\n"
    )
    with pytest.raises(SchemaTreeError, match=f"nested deeper than {MAX_DEPTH} levels"):
        schema_tree("pkg/msg/Root", "ros2msg", chain.encode())
    fan = (
        "".join(f"pkg/L1 f{j}\n" for j in range(10))
        + "".join(
            f"{SEP}MSG: pkg/L{i}\n" + "".join(f"pkg/L{i + 1} f{j}\n" for j in range(10))
            for i in range(1, 8)
        )
        + f"{SEP}MSG: pkg/L8\nfloat64 v\n"
    )
    with pytest.raises(SchemaTreeError, match="expands to more than 20000 fields"):
        schema_tree("pkg/msg/Fan", "ros2msg", fan.encode())
    deep = {"type": "object", "properties": {}}
    node = deep
    for _ in range(100):
        nxt: dict[str, Any] = {"type": "object", "properties": {}}
        node["properties"]["a"] = nxt
        node = nxt
    with pytest.raises(SchemaTreeError, match="nested deeper than 32 levels"):
        schema_tree("deep", "jsonschema", json.dumps(deep).encode())
    with pytest.raises(SchemaTreeError, match="does not parse"):
        schema_tree("pkg/msg/X", "ros2msg", b"float64 x y z w\n%%%\n")
    with pytest.raises(SchemaTreeError, match="FileDescriptorSet unusable"):
        schema_tree("a.B", "protobuf", b"\xff\xff\xff")
    with pytest.raises(SchemaTreeError, match="not supported"):
        schema_tree("a", "flatbuffer", b"")


def test_huge_cdr_length_prefix_is_a_reason_not_an_allocation() -> None:
    parse = parser_for(wk.ENCODING_CDR, "pkg/msg/V", b"float64[] v\nstring[] s\n")
    for count in (2**31, 2**32 - 1):
        payload = b"\x00\x01\x00\x00" + struct.pack("<I", count) + b"\x00" * 16
        reason = decode_first(parse, payload)
        assert isinstance(reason, str) and reason.startswith("undecodable payload (")
    ok = decode_first(parse, b"\x00\x01\x00\x00" + struct.pack("<II", 0, 0))
    assert not isinstance(ok, str) and list(ok.v) == [] and list(ok.s) == []


def test_deep_json_is_a_reason() -> None:
    deep = b"[" * 100_000 + b"]" * 100_000
    parse = parser_for(wk.ENCODING_JSON, "x", b"")
    assert decode_first(parse, b'{"a":' + deep + b"}") == (
        "the payload is nested too deeply to decode (RecursionError)"
    )
    with pytest.raises(SchemaTreeError, match="nested too deeply"):
        schema_tree("x", "jsonschema", b"", first_message=b'{"a":' + deep + b"}")
    # A deep but parsable message is refused by the depth cap instead.
    nested = b'{"a":' * 200 + b"1" + b"}" * 200
    with pytest.raises(SchemaTreeError, match="nested deeper than 32 levels"):
        schema_tree("x", "jsonschema", b"", first_message=nested)


def test_field_rows_list_leaves_and_messages(tmp_path: Path) -> None:
    log = write_ros2_cell(tmp_path / "cell.mcap")
    tree, _ = next(iter(decoded(log, "/probe/result")))
    assert field_rows(tree) == [
        ("header", "std_msgs/msg/Header"),
        ("header.stamp", "builtin_interfaces/msg/Time"),
        ("header.stamp.sec", "int32"),
        ("header.stamp.nanosec", "uint32"),
        ("header.frame_id", "string"),
        ("serial", "string"),
        ("feature", "string"),
        ("position", "geometry_msgs/msg/Point"),
        ("position.x", "float64"),
        ("position.y", "float64"),
        ("position.z", "float64"),
        ("sigma", "float64"),
    ]
    for path, _type in field_rows(tree):
        check_path(tree, path)  # every listed path resolves
