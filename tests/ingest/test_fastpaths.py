"""Columnar decoders against the per-message decoder, on logs written by real writers.

Every shape a real writer produces (empty arrays, names and frame ids of any length,
NaN, missing, extra and reordered JSON keys, irregular messages among regular ones) must
give exactly the canonical table the per-message decoder gives, and the ingest report
must count the messages that went through the per-message path.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
from mcap.writer import CompressionType, Writer

from ingest import wellknown as wk
from ingest.decode import decode_channel
from ingest.reader import read_log
from ingest.walk import scan

T0 = 1_765_000_000_000_000_000
TOPIC = "/robot/state"


def _compare(path: Path) -> dict[str, int]:
    """Per topic, columnar == per-message (table and reasons); returns slow counts."""
    raw = scan(path)
    slow: dict[str, int] = {}
    for buf in raw.channels.values():
        schema = raw.schemas[buf.channel.schema_id]
        role = wk.role_of(schema.encoding, schema.name)
        assert role is not None
        args = (role, buf.channel.message_encoding, schema.name, schema.data, buf.channel.topic)
        fast = decode_channel(*args, buf.pieces)
        ref = decode_channel(*args, buf.pieces, columnar=False)
        assert ref.slow == len(buf)
        assert fast.lost == ref.lost
        assert fast.table.schema.equals(ref.table.schema)
        for name in ref.table.column_names:
            assert _same(fast.table.column(name).to_pylist(), ref.table.column(name).to_pylist())
        slow[buf.channel.topic] = fast.slow
    report = read_log(path).report
    for t in report.topics:
        assert t.messages_slow_path == slow[t.topic]
        assert t.messages_read == t.messages_decoded + t.messages_ignored + t.messages_lost
    return slow


def _same(a: list[object], b: list[object]) -> bool:
    """Equal lists, NaN equal to NaN (as the bits of a decoded NaN are the same)."""
    nan = [isinstance(x, float) and math.isnan(x) for x in a]
    return len(a) == len(b) and all(
        (isinstance(y, float) and math.isnan(y)) if n else x == y and type(x) is type(y)
        for x, y, n in zip(a, b, nan, strict=True)
    )


def _ros2(path: Path, name: str, messages: list[dict[str, object]], raw: list[bytes] = ()) -> None:
    from mcap_ros2.writer import Writer as Ros2Writer

    with path.open("wb") as fh:
        w = Ros2Writer(fh, chunk_size=4096, compression=CompressionType.NONE)
        schema = w.register_msgdef(name, wk.ROS2_MSGDEFS[name])
        for i, m in enumerate(messages):
            w.write_message(TOPIC, schema, m, log_time=T0 + i, publish_time=T0 + i)
        w.finish()
    if raw:  # irregular payloads appended on the same channel through the core writer
        _append_raw(path, name, raw)


def _append_raw(path: Path, name: str, raw: list[bytes]) -> None:
    from mcap.reader import make_reader

    with path.open("rb") as fh:
        old = [(m.data, m.log_time) for _, _, m in make_reader(fh).iter_messages()]
    with path.open("wb") as fh:
        w = Writer(fh, chunk_size=4096, compression=CompressionType.ZSTD)
        w.start()
        sid = w.register_schema(name, wk.SCHEMA_ENCODING_ROS2MSG, wk.ROS2_MSGDEFS[name].encode())
        ch = w.register_channel(TOPIC, wk.ENCODING_CDR, sid)
        items = old + [(p, T0 + 10**6 + i) for i, p in enumerate(raw)]
        items.sort(key=lambda x: x[1])
        for i, (data, t) in enumerate(items):
            w.add_message(ch, log_time=t, data=data, publish_time=t, sequence=i)
        w.finish()


def _stamp(i: int) -> dict[str, int]:
    return {"sec": 1_765_000_000 + i // 250, "nanosec": (i % 250) * 4_000_000}


def _pose(i: int, q: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 1.0)) -> dict:
    x, y, z, w = q
    return {
        "position": {"x": 0.1 * i, "y": -0.2 * i, "z": 0.5 + 1e-3 * i},
        "orientation": {"x": x, "y": y, "z": z, "w": w},
    }


def test_pose_stamped_any_frame_id_length(tmp_path: Path) -> None:
    frames = ["", "a", "base", "base_link", "tool0_with_a_long_name", "böse"]
    msgs = [
        {"header": {"stamp": _stamp(i), "frame_id": frames[i % len(frames)]}, "pose": _pose(i)}
        for i in range(600)
    ]
    msgs[7]["pose"]["position"]["x"] = math.nan  # lost: non-finite
    msgs[8]["pose"]["orientation"]["w"] = 0.5  # lost: not a unit quaternion
    msgs[9]["pose"]["orientation"]["w"] = math.nan
    path = tmp_path / "pose.mcap"
    _ros2(path, "geometry_msgs/msg/PoseStamped", msgs, raw=[b"\x00\x01\x00\x00\x01\x02"])
    assert _compare(path) == {TOPIC: 1}  # only the truncated payload, one by one


def test_joint_state_empty_and_varying(tmp_path: Path) -> None:
    six = [f"joint_{k}" for k in range(1, 7)]
    msgs = []
    for i in range(400):
        names = six if i % 3 else ["a", "rail_axis", "j"]
        n = len(names)
        msgs.append(
            {
                "header": {"stamp": _stamp(i), "frame_id": "x" * (i % 5)},
                "name": names,
                "position": [0.01 * i + k for k in range(n)],
                "velocity": [] if i % 2 else [0.1 * k for k in range(n)],
                "effort": [] if i % 5 else [1.0] * (n - 1),  # a short effort: nulls
            }
        )
    msgs[11]["position"][2] = math.nan  # lost: non-finite joint position
    msgs[12]["velocity"] = [math.nan] * len(msgs[12]["name"])  # kept: NaN velocity
    msgs[13]["position"] = [0.0]  # lost, one by one: fewer positions than names
    msgs[14]["name"], msgs[14]["position"] = [], []  # no joints: no rows
    path = tmp_path / "joints.mcap"
    _ros2(path, "sensor_msgs/msg/JointState", msgs)
    assert _compare(path) == {TOPIC: 1}
    report = read_log(path).report
    assert report.messages_lost == 2


def _json_log(path: Path, payloads: list[bytes]) -> None:
    with path.open("wb") as fh:
        w = Writer(fh, chunk_size=4096, compression=CompressionType.ZSTD)
        w.start()
        name = "foxglove.PoseInFrame"
        sid = w.register_schema(name, "jsonschema", wk.json_schema_bytes(name))
        ch = w.register_channel(TOPIC, "json", sid)
        for i, data in enumerate(payloads):
            w.add_message(ch, log_time=T0 + i, data=data, publish_time=T0 + i, sequence=i)
        w.finish()


def _pif(i: int) -> dict:
    return {
        "timestamp": {"sec": 1_765_000_000 + i, "nsec": i * 1000},
        "frame_id": "base",
        "pose": _pose(i, (0.0, 0.0, math.sin(i), math.cos(i))),
    }


def test_json_shapes(tmp_path: Path) -> None:
    payloads = []
    for i in range(500):
        m = _pif(i)
        if i % 7 == 0:  # another key order, white space, newlines
            m = {"pose": m["pose"], "frame_id": "tool\n0", "timestamp": m["timestamp"]}
            payloads.append(json.dumps(m, indent=1).encode())
            continue
        if i % 11 == 0:
            m["extra"] = {"anything": [1, 2, "x"]}
        payloads.append(json.dumps(m, separators=(",", ":")).encode())
    missing = _pif(1000)
    del missing["pose"]["orientation"]["w"]
    payloads[20] = json.dumps(missing).encode()  # one by one: lost, missing field
    nan = _pif(1001)
    nan["pose"]["position"]["y"] = math.nan
    payloads[21] = json.dumps(nan).encode()  # NaN: lost as non-finite, either path
    payloads[22] = b'{"timestamp": {"sec": 1.5, "nsec": 0}}'  # not integers
    payloads[23] = b"not json"
    path = tmp_path / "tcp.json.mcap"
    _json_log(path, payloads)
    slow = _compare(path)[TOPIC]
    # 20 (missing w), 22 (float seconds), 23, and 21 (NaN: Arrow's reader also takes
    # -NaN and Inf, which json refuses, so a non-finite value is read one by one)
    assert slow == 4
    assert read_log(path).report.messages_lost == 4


def test_protobuf_shapes(tmp_path: Path) -> None:
    from mcap_protobuf.writer import Writer as PbWriter

    cls = wk.protobuf_class("foxglove.PoseInFrame")
    path = tmp_path / "tcp.pb.mcap"
    with path.open("wb") as fh:
        w = PbWriter(fh, chunk_size=4096, compression=CompressionType.ZSTD)
        for i in range(300):
            m = cls()
            m.frame_id = ["", "base", "Werkstück"][i % 3]
            m.timestamp.seconds, m.timestamp.nanos = 1_765_000_000 + i, i
            p, q = m.pose.position, m.pose.orientation
            p.x, p.y, p.z = 0.0, 0.001 * i, -1.0 * (i % 2)  # zeros are not on the wire
            q.x, q.y, q.z, q.w = (0.0, 0.0, 0.0, 1.0) if i % 4 else (0.0, 0.0, 0.0, 0.0)
            w.write_message(TOPIC, m, log_time=T0 + i, publish_time=T0 + i)
        w.finish()
    assert _compare(path) == {TOPIC: 0}
    assert read_log(path).report.messages_lost == 75  # the zero quaternions


@pytest.mark.parametrize("encoding", ["ros2", "json", "protobuf"])
def test_simulated_log_counts_slow_path(tmp_path: Path, encoding: str) -> None:
    from ingest.writer import write_log
    from tests.ingest.conftest import small_tables

    path = tmp_path / f"small.{encoding}.mcap"
    write_log(small_tables(), path, encoding)
    report = read_log(path).report
    by_role = {t.role: t for t in report.topics}
    assert by_role[wk.Role.TCP_POSE].messages_slow_path == 0
    joints = by_role[wk.Role.JOINT_STATE]
    assert joints.messages_slow_path == (0 if encoding == "ros2" else joints.messages_read)
    # Low rate, one by one: programs always, events and features but in ROS 2 CDR
    # (posetrail's own flat messages, tests/ingest/test_cdr_flat.py).
    for role in (wk.Role.PART_EVENT, wk.Role.FEATURE, wk.Role.PROGRAM):
        slow = (
            0 if encoding == "ros2" and role is not wk.Role.PROGRAM else by_role[role].messages_read
        )
        assert by_role[role].messages_slow_path == slow
        assert by_role[role].messages_read > 0


def test_json_template_shapes(tmp_path: Path) -> None:
    """Payloads in one writer's byte shape go through the template scan; every variant
    around them (numbers of any form, frame ids, other shapes) gives the per-message
    decoder's table, -0.0 and NaN bits included."""
    import numpy as np

    from ingest import jsontemplate as jt
    from ingest.jsonscan import _template_of

    def compact(m: dict) -> bytes:
        return json.dumps(m, separators=(",", ":"), ensure_ascii=False).encode()

    def raw_pose(x: str, frame: str = "base", sec: str = "1765000000", w: str = "1.0") -> bytes:
        return (
            f'{{"timestamp":{{"sec":{sec},"nsec":5}},"frame_id":"{frame}",'
            f'"pose":{{"position":{{"x":{x},"y":2.5,"z":-3}},'
            f'"orientation":{{"x":0,"y":0.0,"z":0.0,"w":{w}}}}}}}'
        ).encode()

    payloads = [compact(_pif(i)) for i in range(200)]
    numbers = [
        "1e5",
        "1E-5",
        "1.5e+3",
        "-0",
        "-0.0",
        "0",
        "-0e0",
        "123456789012345678901234567890",
        "0.1",
        "1e400",
        "NaN",
        "Infinity",
        "-Infinity",
        "5e-324",
        # not JSON numbers (Arrow would take most): the per-message decoder loses them
        "+1",
        "01",
        "-01",
        ".5",
        "1.",
        "1.e5",
        "1.E5",
        "inf",
        "nan",
        "0x10",
        "1e",
        "--1",
        "null",
        '"1.5"',
        "true",
        "[1]",
        "1 ",
        " 1",
    ]
    payloads += [raw_pose(x) for x in numbers]
    payloads += [raw_pose("1", sec=s) for s in ("1.0", "1e9", "-0", "01", "0")]
    payloads += [
        raw_pose("1", frame=f)
        for f in ("", "Werkstück", "工具", "a,b", 'a\\"b', "tab\\tx", "a}b", "x.e", "q\\u00e9")
    ]
    payloads += [raw_pose("1", frame="raw\x01ctl"), raw_pose("1", frame='a"b')]
    payloads.append(raw_pose("1").replace(b'"base"', b'"ba\xffse"'))  # invalid UTF-8
    payloads.append(raw_pose("1", w="0.5"))  # not a unit quaternion
    payloads.append(raw_pose("1", frame="ns:frame"))  # a colon in the frame id
    m = _pif(7)
    m["extra"] = 1
    payloads.append(compact(m))  # an extra key
    m = _pif(8)
    m["pose"]["position"] = {"z": 1.0, "x": 2.0, "y": 3.0}
    payloads.append(compact(m))  # another key order
    m = _pif(9)
    del m["pose"]["position"]["y"]
    payloads.append(compact(m))  # a missing key
    m = _pif(10)
    m["pose"]["position"]["y"] = None
    payloads.append(compact(m))  # null
    payloads.append(json.dumps(_pif(11)).encode())  # white space
    payloads.append(json.dumps(_pif(12), indent=2).encode())
    payloads.append(compact(_pif(13)) + b"  ")  # trailing white space
    payloads.append(b" " + compact(_pif(14)))
    payloads.append(compact(_pif(15))[:-1])  # cut short
    payloads.append(compact(_pif(16)) + b"}")
    payloads.append(raw_pose("1").replace(b'"sec"', b'"sec","sec":1'))  # duplicate key
    payloads += [compact(_pif(i)) for i in range(200, 300)]
    path = tmp_path / "tcp.template.mcap"
    _json_log(path, payloads)
    _compare(path)
    raw = scan(path)
    (buf,) = raw.channels.values()
    fast_regular = 0
    for piece in buf.pieces:
        tpl = _template_of(piece)
        if tpl is None:  # a chunk of irregular payloads only
            continue
        fast_regular += int(jt.scan(piece[0], piece[1], piece[2], tpl)[0].sum())
    assert fast_regular >= 300  # the writer's own shape took the template scan
    schema = raw.schemas[buf.channel.schema_id]
    args = (wk.Role.TCP_POSE, "json", schema.name, schema.data, TOPIC)
    fast = decode_channel(*args, buf.pieces).table
    ref = decode_channel(*args, buf.pieces, columnar=False).table
    assert fast.equals(ref)
    for name in ("x_mm", "y_mm", "z_mm", "qw", "qx", "qy", "qz"):
        a = fast.column(name).to_numpy()
        b = ref.column(name).to_numpy()
        assert np.array_equal(a.view(np.uint64), b.view(np.uint64))  # -0.0, NaN bits


def test_json_template_scan_edges() -> None:
    """The template scan at the edges of a chunk buffer (a payload at offset 0, one
    ending at the buffer's last byte, a last value of width 0 or 1 there) and numbers
    of every width either side of the 12-byte inline limit of Arrow's string views:
    regular exactly where Python's ``json`` reads the payload, with its values bit for
    bit (an integer -0 as +0.0)."""
    import numpy as np

    from ingest import jsontemplate as jt

    rng = np.random.default_rng(3)

    def text(x: str, w: str = "1.0", sec: str = "1765000000", nsec: str = "5") -> bytes:
        return (
            f'{{"timestamp":{{"sec":{sec},"nsec":{nsec}}},"frame_id":"base",'
            f'"pose":{{"position":{{"x":{x},"y":2.5,"z":-3}},'
            f'"orientation":{{"x":0,"y":0.0,"z":0.0,"w":{w}}}}}}}'
        ).encode()

    numbers = ["0", "-0", "7", "-7", "1.5", "-1.5e-7", "1e5", "NaN", "-Infinity", "01", "1."]
    for digits in range(1, 25):  # every width from 1 to 25 bytes
        numbers.append(
            str(int(rng.integers(1, 10))) + "".join(map(str, rng.integers(0, 10, digits - 1)))
        )
        numbers.append("-" + numbers[-1])
        numbers.append(numbers[-1][: digits // 2 + 1] + "." + "9" * max(digits // 2, 1))
    numbers += [repr(float(v)) for v in rng.normal(size=40) * 10.0 ** rng.integers(-9, 20, 40)]
    nsecs = ["0", "9", "10", "999999999", "-0", "00", "1e3"]
    last_w = ["1", "0", "", "-", "1.", "1.0", "0.25"]
    for payloads in (
        [text(x, nsec=nsecs[i % len(nsecs)]) for i, x in enumerate(numbers)]
        + [text("1", w=w) for w in last_w],
        [text("1", w=w) for w in last_w[::-1]],  # each of them last in the buffer
    ):
        for end in range(len(last_w)):
            chosen = payloads[: len(payloads) - end]
            gaps = [int(g) for g in rng.integers(0, 9, len(chosen))]
            gaps[0] = 0  # the first payload at offset 0, the last one ending the buffer
            starts, blob = [], b""
            for g, p in zip(gaps, chosen, strict=True):
                blob += bytes(rng.integers(0, 256, g, dtype=np.uint8)) + p
                starts.append(len(blob) - len(p))
            buf = np.frombuffer(blob, dtype=np.uint8)
            tpl = jt.template(text("1"))
            assert tpl is not None
            st = np.asarray(starts, dtype=np.int64)
            ln = np.asarray([len(p) for p in chosen], dtype=np.int64)
            regular, sec, nsec, frames, v = jt.scan(buf, st, ln, tpl)
            want = []
            for i, p in enumerate(chosen):
                try:
                    m = json.loads(p)
                except ValueError:
                    assert not regular[i], p
                    continue
                ok = (
                    all(type(m["timestamp"][k]) is int for k in ("sec", "nsec"))
                    and b".e" not in p.lower()
                )
                assert bool(regular[i]) == ok, p
                if ok:
                    pos, q = m["pose"]["position"], m["pose"]["orientation"]
                    want.append(
                        (
                            m["timestamp"]["sec"],
                            m["timestamp"]["nsec"],
                            [float(pos[k]) for k in "xyz"] + [float(q[k]) for k in "xyzw"],
                        )
                    )
            assert sec.tolist() == [s for s, _, _ in want]
            assert nsec.tolist() == [n for _, n, _ in want]
            assert frames.to_pylist() == ["base"] * len(want)
            got = np.asarray([x for _, _, x in want], dtype=np.float64).reshape(-1, 7)
            assert np.array_equal(v.view(np.uint64), got.view(np.uint64))


def test_json_template_refuses_what_json_refuses() -> None:
    """Form feed and vertical tab are not JSON white space; a key that is not UTF-8 is
    not JSON text: no template, so the other paths decide (and lose them as json does)."""
    import json

    from ingest.jsontemplate import template

    good = json.dumps(
        {
            "timestamp": {"sec": 1, "nsec": 2},
            "frame_id": "base",
            "pose": {
                "position": {"x": 1.0, "y": 2.0, "z": 3.0},
                "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0},
            },
        }
    ).encode()
    assert template(good) is not None
    for bad in (
        good.replace(b" ", b"\x0c", 1),
        good.replace(b" ", b"\x0b", 1),
        good.replace(b'"frame_id"', b'"fr\xffame_id"'),
    ):
        assert template(bad) is None
