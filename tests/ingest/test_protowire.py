"""The vectorised protobuf wire reader (``ingest/protowire.py``) against the per-message
decoder: logs of ``foxglove.PoseInFrame`` written by ``mcap_protobuf``'s writer and by
hand-built payloads of every irregular shape must give exactly the per-message decoder's
table and loss reasons, and only the shapes the reader leaves must go one by one.
"""

from __future__ import annotations

import math
import struct
from pathlib import Path

from mcap.writer import CompressionType, Writer
from mcap_protobuf.schema import build_file_descriptor_set

from ingest import wellknown as wk
from ingest.protowire import layout_matches
from ingest.reader import read_log
from tests.ingest.test_fastpaths import T0, TOPIC, _compare

NAME = "foxglove.PoseInFrame"


def vint(v: int) -> bytes:
    v &= (1 << 64) - 1
    out = bytearray()
    while True:
        b, v = v & 0x7F, v >> 7
        out.append(b | 0x80 if v else b)
        if not v:
            return bytes(out)


def tag(f: int, wt: int) -> bytes:
    return vint(f << 3 | wt)


def ld(f: int, body: bytes) -> bytes:
    return tag(f, 2) + vint(len(body)) + body


def dbl(f: int, x: float) -> bytes:
    return tag(f, 1) + struct.pack("<d", x)


def var(f: int, v: int) -> bytes:
    return tag(f, 0) + vint(v)


def stamp(sec: int = 1_765_000_000, nanos: int = 5) -> bytes:
    return ld(1, var(1, sec) + var(2, nanos))


def pose(xyz: bytes = b"", quat: bytes | None = None) -> bytes:
    q = dbl(4, 1.0) if quat is None else quat
    return ld(3, ld(1, xyz) + ld(2, q))


def regular(i: int) -> bytes:
    m = wk.protobuf_class(NAME)()
    m.frame_id = ["", "base", "Werkstück", "tool0_with_a_long_name"][i % 4]
    m.timestamp.seconds, m.timestamp.nanos = 1_765_000_000 + i, (i % 3) * 1_000_001
    p, q = m.pose.position, m.pose.orientation
    p.x, p.y, p.z = 0.0 if i % 2 else 0.25 * i, -0.001 * i, -0.0 if i % 5 else 1.5
    q.x, q.y, q.z, q.w = 0.0, math.sin(i), 0.0, math.cos(i)
    return bytes(m.SerializeToString())


def write_log(path: Path, payloads: list[bytes]) -> None:
    cls = wk.protobuf_class(NAME)
    with path.open("wb") as fh:
        w = Writer(fh, chunk_size=2048, compression=CompressionType.ZSTD)
        w.start()
        fds = build_file_descriptor_set(cls).SerializeToString()
        ch = w.register_channel(TOPIC, "protobuf", w.register_schema(NAME, "protobuf", fds))
        for i, data in enumerate(payloads):
            w.add_message(ch, log_time=T0 + i, data=data, publish_time=T0 + i, sequence=i)
        w.finish()


def test_real_writer(tmp_path: Path) -> None:
    from mcap_protobuf.writer import Writer as PbWriter

    cls = wk.protobuf_class(NAME)
    path = tmp_path / "pb.mcap"
    with path.open("wb") as fh:
        w = PbWriter(fh, chunk_size=4096, compression=CompressionType.ZSTD)
        for i in range(500):
            m = cls.FromString(regular(i))
            if i == 7:
                m.pose.position.y = math.nan  # lost: non-finite, read in bulk
            if i == 8:
                m.pose.orientation.w = math.nan
            if i == 9:
                m.ClearField("pose")  # zero quaternion: lost as the decoder has it
            if i == 10:
                m.pose.ClearField("orientation")
            if i == 11:
                m.Clear()  # an empty payload
            w.write_message(TOPIC, m, log_time=T0 + i, publish_time=T0 + i)
        w.finish()
    assert _compare(path) == {TOPIC: 0}
    assert read_log(path).report.messages_lost == 5


# Shapes the wire reader reads itself (protobuf's own reading of them).
BULK = [
    b"",  # every field omitted
    pose() + ld(2, b"base") + stamp(),  # non-canonical order
    stamp() + ld(3, ld(2, dbl(4, 1.0) + dbl(1, 0.0)) + ld(1, dbl(3, 2.0) + dbl(1, 1.0))),
    stamp(nanos=0) + ld(2, b"") + pose(),  # zero and empty written out
    stamp(sec=-5, nanos=-7) + pose(),  # negative: 10-byte varints
    stamp(sec=0) + pose(dbl(1, -0.0)),
    # unknown fields of every wire type that can be skipped, small and large numbers
    var(9, 2**63) + dbl(10, 1.0) + ld(11, b"xyz") + tag(12, 5) + b"\0\0\0\0" + stamp() + pose(),
    var(5000, 1) + tag(2**28, 1) + b"\1" * 8 + stamp() + ld(2, b"f") + ld(99999, b"") + pose(),
    ld(1, var(1, 1_765_000_000) + ld(3, b"\x05\x06") + tag(4, 5) + b"abcd" + var(2, 3)) + pose(),
    stamp() + ld(3, var(7, 1) + ld(1, dbl(9, 5.0) + dbl(1, 3.0)) + ld(2, dbl(4, 1.0) + var(8, 0))),
    # a singular field given twice: the last one wins
    ld(2, b"first") + stamp() + ld(2, b"second") + pose(),
    stamp() + pose(dbl(1, 1.0) + dbl(1, 2.0), dbl(4, 0.5) + dbl(4, 1.0)),
    ld(1, var(1, 1) + var(2, 2) + var(1, 1_765_000_001)) + pose(),
    # non-minimal varints (protobuf reads them)
    tag(2, 2) + b"\x84\x00" + b"base" + stamp() + pose(),
    ld(1, tag(1, 0) + b"\x81\x80\x80\x00") + pose(),
    stamp() + ld(2, "Werkstück ü€😀".encode()) + pose(),
    stamp() + pose(dbl(2, math.nan)),  # lost: non-finite
    stamp() + pose(b"", dbl(4, math.inf)),  # lost: not a unit quaternion
    stamp() + pose(b"", b""),  # lost: zero quaternion
    stamp() + ld(3, ld(1, dbl(1, 1.0))),  # no orientation: lost
]

# Shapes left to the per-message decoder, one by one.
SLOW = [
    (stamp() + pose(dbl(1, 1.0)))[:-3],  # truncated in a double
    stamp() + ld(2, b"base")[:-2],  # truncated in a string
    stamp()[:-1],  # truncated in a varint
    tag(1, 0) + b"\xff" * 11,  # malformed varint (11 bytes)
    tag(9, 0) + b"\xff" * 9 + b"\x7f",  # 10th byte beyond 64 bits
    tag(1, 2) + vint(200) + b"x",  # length past the end
    tag(9, 3) + var(1, 1) + tag(9, 4) + stamp() + pose(),  # a group
    tag(9, 6) + stamp() + pose(),  # wire type 6
    var(2, 5) + stamp() + pose(),  # a known field of another wire type
    stamp() + pose(dbl(1, 1.0)) + pose(dbl(2, 2.0)),  # pose twice: merged
    stamp() + stamp(nanos=9) + pose(),  # timestamp twice: merged
    stamp() + ld(3, ld(1, dbl(1, 1.0)) + ld(1, dbl(2, 1.0)) + ld(2, dbl(4, 1.0))),
    stamp() + ld(2, b"\xff\xfe") + pose(),  # invalid UTF-8
    tag(0, 0) + b"\x01" + stamp() + pose(),  # field number 0
    stamp(sec=10**12) + pose(),  # past the year 2262: lost, with its reason
    stamp(sec=-(10**12)) + pose(),
]


def test_hand_built_shapes(tmp_path: Path) -> None:
    payloads = [regular(i) for i in range(300)]
    for k, p in enumerate(BULK + SLOW):
        payloads.insert(7 * k + 3, p)
    path = tmp_path / "shapes.mcap"
    write_log(path, payloads)
    assert _compare(path) == {TOPIC: len(SLOW)}


def test_each_slow_shape_alone(tmp_path: Path) -> None:
    """Each shape among regular messages, so one cannot hide another."""
    for k, p in enumerate(SLOW + BULK):
        path = tmp_path / f"one{k}.mcap"
        write_log(path, [regular(i) for i in range(20)] + [p] + [regular(3)])
        assert _compare(path) == {TOPIC: int(k < len(SLOW))}, (k, p)


def test_layout_check() -> None:
    from google.protobuf import descriptor_pb2, descriptor_pool

    cls = wk.protobuf_class(NAME)
    assert layout_matches(cls.DESCRIPTOR)
    fds = build_file_descriptor_set(cls)
    for fd in fds.file:
        for m in fd.message_type:
            if m.name == "Vector3":
                m.field[2].number = 7  # another layout: the upb path reads it
    pool = descriptor_pool.DescriptorPool()
    for fd in fds.file:
        pool.Add(fd)
    assert not layout_matches(pool.FindMessageTypeByName(NAME))
    fds2 = descriptor_pb2.FileDescriptorSet()
    fds2.CopyFrom(build_file_descriptor_set(cls))
    for fd in fds2.file:
        for m in fd.message_type:
            if m.name == "PoseInFrame":
                m.field[1].label = m.field[1].LABEL_REPEATED
    pool2 = descriptor_pool.DescriptorPool()
    for fd in fds2.file:
        pool2.Add(fd)
    assert not layout_matches(pool2.FindMessageTypeByName(NAME))


def test_mutated_payloads(tmp_path: Path) -> None:
    """Bytes flipped, cut and spliced at random (fixed seed): whatever either path makes
    of them, both make the same."""
    import random

    rng = random.Random(13)
    payloads = []
    for i in range(600):
        p = bytearray(regular(i) if i % 3 else rng.choice(BULK + SLOW))
        for _ in range(rng.randrange(3)):
            op = rng.randrange(3)
            if op == 0 and p:
                p[rng.randrange(len(p))] = rng.randrange(256)
            elif op == 1 and p:
                del p[rng.randrange(len(p)) :]
            else:
                at = rng.randrange(len(p) + 1)
                p[at:at] = rng.choice(BULK)
        payloads.append(bytes(p))
    path = tmp_path / "mutated.mcap"
    write_log(path, payloads)
    slow = _compare(path)[TOPIC]
    assert 0 < slow < len(payloads)  # many mutations stay readable in bulk
