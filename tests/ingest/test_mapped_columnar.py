"""Mapped channels read column-wise give what the per-message decoder gives, message for
message: the same rows in the same order, the same lost and ignored reasons."""

from __future__ import annotations

import math
import random
import struct
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from mcap_ros2._dynamic import serialize_dynamic

from ingest.cdr_flat import flat_leaves
from ingest.mapped import MappedDecoder
from ingest.mapping import parse_mapping
from ingest.msgpath import schema_tree

T0 = 1_765_000_000 * 1_000_000_000
SEP = "=" * 80
PROBE = (
    "std_msgs/Header header\nuint8 quality\nstring serial\nstring feature\n"
    "geometry_msgs/Point position\nfloat32 sigma\nint16[3] spare\nstring note\n"
    f"{SEP}\nMSG: std_msgs/Header\nbuiltin_interfaces/Time stamp\nstring frame_id\n"
    f"{SEP}\nMSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec\n"
    f"{SEP}\nMSG: geometry_msgs/Point\nfloat64 x\nfloat64 y\nfloat64 z\n"
)
POSE = (
    "int64 t_ns\nbool flag\ngeometry_msgs/Point p\ngeometry_msgs/Quaternion q\n"
    f"{SEP}\nMSG: geometry_msgs/Point\nfloat64 x\nfloat64 y\nfloat64 z\n"
    f"{SEP}\nMSG: geometry_msgs/Quaternion\nfloat64 x\nfloat64 y\nfloat64 z\nfloat64 w\n"
)
STRING = "string data\n"
PATTERN = (
    r"^(?P<event>START|END)\s+(?P<part_id>\S+)(?:\s+(?P<program_id>\S+)\s+(?P<fixture_id>\S+))?$"
)
CONFIG = {
    "frames": {"world": "base_link"},
    "channels": [
        {"topic": "/part", "role": "part_event", "text": "data", "pattern": PATTERN},
        {
            "topic": "/probe",
            "role": "feature",
            "feature_id": "feature",
            "part_id": "serial",
            "point": "position",
            "unit": "m",
            "frame": "base_link",
            "sigma": "sigma",
            "time": "header.stamp",
            "sensor_id": "note",
        },
        {
            "topic": "/probe2",
            "role": "feature",
            "feature_id": "feature",
            "point": "position",
            "unit": "mm",
            "frame": "base_link",
            "sigma": 0.02,
        },
        {
            "topic": "/pose",
            "role": "tcp_pose",
            "position": "p",
            "orientation": "q",
            "unit": "m",
            "time": "t_ns",
        },
    ],
}
MAPPING = parse_mapping(CONFIG, Path())


def _encoder(name: str, text: str) -> Callable[[dict[str, Any]], bytes]:
    enc = serialize_dynamic(name, text)[name]
    return lambda msg: bytes(enc(msg))


def _probe(rng: random.Random, i: int) -> dict[str, Any]:
    t = T0 + i * 7_000_001
    return {
        "header": {"stamp": {"sec": t // 10**9, "nanosec": t % 10**9}, "frame_id": "b" * (i % 5)},
        "quality": i % 256,
        "serial": f"P-{i % 3}" if i % 4 else "",
        "feature": "" if i % 10 == 0 else f"F{i % 7}" * (i % 3 + 1),
        "position": {"x": rng.uniform(-1, 1), "y": rng.uniform(-1, 1), "z": rng.uniform(-1, 1)},
        "sigma": [1e-5, -1e-5, float("nan"), 0.0][i % 4] if i % 5 == 0 else 1e-5,
        "spare": [i, -i, 7],
        "note": "sensor-é" if i % 10 == 3 else "sensor-1" * (i % 2),
    }


def _pose(rng: random.Random, i: int) -> dict[str, Any]:
    q = [rng.gauss(0, 1) for _ in range(4)]
    if i % 9 == 0:
        q = [0.0, 0.0, 0.0, 0.0]  # a zero quaternion: lost
    if i % 11 == 0:
        q[1] = float("inf")
    return {
        "t_ns": T0 + i * 4_000_000,
        "flag": bool(i % 2),
        "p": {"x": rng.uniform(-2, 2), "y": float("nan") if i % 13 == 0 else 0.5, "z": 1.0},
        "q": dict(zip("xyzw", q, strict=True)),
    }


def _event(i: int) -> dict[str, Any]:
    texts = [f"START P-{i} PRG-A FX-1", f"END P-{i}", "PAUSE", "START  ", f"END P-{i - 2}", ""]
    return {"data": texts[i % len(texts)]}


def _piece(payloads: list[bytes], pad: int = 5) -> tuple[Any, ...]:
    """One buffer holding every payload, each after ``pad`` bytes of another record."""
    buf = bytearray()
    starts, lengths = [], []
    for p in payloads:
        buf += b"\xaa" * pad
        starts.append(len(buf))
        lengths.append(len(p))
        buf += p
    n = len(payloads)
    return (
        np.frombuffer(bytes(buf), np.uint8),
        np.asarray(starts, np.int64),
        np.asarray(lengths, np.int64),
        T0 + np.arange(n, dtype=np.int64) * 1_000,
    )


def _decoders(topic: str, name: str, text: str) -> tuple[MappedDecoder, MappedDecoder]:
    entry = MAPPING.channel_for(topic, name)
    assert entry is not None
    fast = MappedDecoder(entry, "cdr", name, text.encode(), topic)
    slow = MappedDecoder(entry, "cdr", name, text.encode(), topic)
    slow._plan = None
    assert fast._plan is not None
    return fast, slow


def _same(topic: str, name: str, text: str, pieces: list[tuple[Any, ...]]) -> MappedDecoder:
    fast, slow = _decoders(topic, name, text)
    got, want = fast.decode(pieces), slow.decode(pieces)  # type: ignore[arg-type]
    assert got[1] == want[1]
    assert got[2] == want[2]
    assert got[0].schema == want[0].schema
    assert got[0].to_pylist() == want[0].to_pylist() or _nan_equal(got[0], want[0])
    return fast


def _nan_equal(a: Any, b: Any) -> bool:
    def norm(v: Any) -> Any:
        return "nan" if isinstance(v, float) and math.isnan(v) else v

    ra = [{k: norm(v) for k, v in r.items()} for r in a.to_pylist()]
    rb = [{k: norm(v) for k, v in r.items()} for r in b.to_pylist()]
    return ra == rb


def test_flat_leaves_of_a_probe_and_a_schema_with_a_sequence() -> None:
    leaves = flat_leaves(schema_tree("cell/msg/Probe", "ros2msg", PROBE.encode()))
    assert leaves is not None
    assert [lf.steps for lf in leaves][:4] == [
        ("header", "stamp", "sec"),
        ("header", "stamp", "nanosec"),
        ("header", "frame_id"),
        ("quality",),
    ]
    assert ("spare", 2) in [lf.steps for lf in leaves]
    seq = schema_tree("x/msg/S", "ros2msg", b"float64[] values\nstring name\n")
    assert flat_leaves(seq) is None


def test_probe_features_poses_and_events_match_the_per_message_decoder() -> None:
    rng = random.Random(5)
    probe = _encoder("cell/msg/Probe", PROBE)
    pieces = [_piece([probe(_probe(rng, i)) for i in range(k * 40, k * 40 + 40)]) for k in range(3)]
    fast = _same("/probe", "cell/msg/Probe", PROBE, pieces)
    assert fast.one_by_one < 50  # the regular messages went column-wise
    _same("/probe2", "cell/msg/Probe", PROBE, pieces)
    pose = _encoder("cell/msg/Pose", POSE)
    _same("/pose", "cell/msg/Pose", POSE, [_piece([pose(_pose(rng, i)) for i in range(120)])])
    text = _encoder("std_msgs/msg/String", STRING)
    events = [_piece([text(_event(i)) for i in range(k * 30, k * 30 + 30)]) for k in range(2)]
    fast = _same("/part", "std_msgs/msg/String", STRING, events)
    assert fast.one_by_one == 0


def test_empty_strings_of_length_zero_and_bad_utf8() -> None:
    text = _encoder("std_msgs/msg/String", STRING)
    ok = text({"data": "START P-1 PRG FX"})
    zero = b"\x00\x01\x00\x00" + struct.pack("<I", 0)  # an empty string without its NUL
    bad = b"\x00\x01\x00\x00" + struct.pack("<I", 4) + b"\xff\xfeA\x00"
    big_endian = b"\x00\x00\x00\x00" + struct.pack(">I", 6) + b"END P\x00"
    _same("/part", "std_msgs/msg/String", STRING, [_piece([ok, zero, big_endian, ok])])
    _same("/part", "std_msgs/msg/String", STRING, [_piece([ok, bad, ok, zero])])


CHANNELS = {
    "/probe": ("cell/msg/Probe", PROBE, _probe),
    "/pose": ("cell/msg/Pose", POSE, _pose),
    "/part": ("std_msgs/msg/String", STRING, lambda _rng, i: _event(i)),
}


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.integers(0, 2**32 - 1), st.integers(1, 30), st.sampled_from(sorted(CHANNELS)))
def test_mutated_messages_match_the_per_message_decoder(seed: int, n: int, topic: str) -> None:
    rng = random.Random(seed)
    name, text, make = CHANNELS[topic]
    encode = _encoder(name, text)
    payloads = []
    for i in range(n):
        p = bytearray(encode(make(rng, i)))
        kind = rng.randrange(5)
        if kind == 0:
            p = p[: rng.randrange(len(p))]  # truncated
        elif kind == 1:
            p[rng.randrange(len(p))] = rng.randrange(256)  # one byte flipped
        elif kind == 2 and len(p) > 8:
            at = rng.randrange(4, len(p) - 4)
            p[at : at + 4] = struct.pack("<I", rng.choice([0, 1, 2**31, len(p)]))
        payloads.append(bytes(p))
    _same(topic, name, text, [_piece(payloads, pad=rng.randrange(0, 9))])
