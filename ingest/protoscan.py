"""Protobuf TCP poses (``foxglove.PoseInFrame``) in bulk.

A file whose embedded descriptor has the ``PoseInFrame`` layout is read by the
vectorised wire reader of :mod:`.protowire` (all messages of a piece at once). Otherwise
each payload is parsed once by the upb runtime (a parser built from the
FileDescriptorSet embedded in the file) and its fields gathered into arrays; a payload
upb rejects is left to the per-message decoder, which names the reason. Proto3 leaves
unset fields at zero: a message without a pose has a zero quaternion and is lost ("not a
unit quaternion"), as the per-message decoder would have it.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any

import numpy as np
import pyarrow as pa
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

from .columnar import NS, Part, Piece, tcp_part
from .protowire import layout_matches, read_pose_in_frame
from .schema import Role


@functools.lru_cache(maxsize=64)
def _wire_layout(schema_name: str, schema_data: bytes) -> bool:
    """Whether the file's descriptor is the ``PoseInFrame`` layout :mod:`.protowire` reads."""
    try:
        fds = descriptor_pb2.FileDescriptorSet.FromString(schema_data)
        pool = descriptor_pool.DescriptorPool()
        for fd in fds.file:
            pool.Add(fd)
        return layout_matches(pool.FindMessageTypeByName(schema_name))
    except Exception:
        return False


@functools.lru_cache(maxsize=64)
def _parser(schema_name: str, schema_data: bytes) -> Callable[[bytes], Any] | None:
    try:
        fds = descriptor_pb2.FileDescriptorSet.FromString(schema_data)
        pool = descriptor_pool.DescriptorPool()
        for fd in fds.file:
            pool.Add(fd)
        cls = message_factory.GetMessageClass(pool.FindMessageTypeByName(schema_name))
        probe = cls.FromString(b"")
        probe.timestamp.seconds, probe.pose.position.x, probe.pose.orientation.w  # noqa: B018
        _ = probe.frame_id + ""
    except Exception:
        return None
    return cls.FromString  # type: ignore[no-any-return]


def _pb_tcp(parse: Callable[[bytes], Any]) -> Callable[[Piece, str], Part]:
    def decode(piece: Piece, topic: str) -> Part:
        buf, starts, lengths, log_times = piece
        n = starts.size
        ok = np.ones(n, dtype=bool)
        ints: list[tuple[int, int]] = []
        vals: list[tuple[float, float, float, float, float, float, float]] = []
        frames: list[str] = []
        mv = memoryview(buf)  # type: ignore[arg-type]  # an ndarray is a buffer
        for i, (s, k) in enumerate(zip(starts.tolist(), lengths.tolist(), strict=True)):
            try:
                m = parse(mv[s : s + k])  # type: ignore[arg-type]  # upb takes any buffer
            except Exception:
                ok[i] = False
                continue
            ts, pose = m.timestamp, m.pose
            p, o = pose.position, pose.orientation
            ints.append((ts.seconds, ts.nanos))
            vals.append((p.x, p.y, p.z, o.x, o.y, o.z, o.w))
            frames.append(m.frame_id)
        t = np.array(ints, dtype=np.int64).reshape(-1, 2)
        v = np.array(vals, dtype=np.float64).reshape(-1, 7)
        return tcp_part(
            n, ok, t[:, 0] * NS + t[:, 1], pa.array(frames, pa.string()), v, log_times[ok], topic
        )

    return decode


def protobuf_decoder(
    role: Role, schema_name: str, schema_data: bytes
) -> Callable[[Piece, str], Part] | None:
    """The bulk decoder for a protobuf channel of this role, if there is one."""
    if role is not Role.TCP_POSE:
        return None
    if _wire_layout(schema_name, schema_data):
        return read_pose_in_frame
    parse = _parser(schema_name, schema_data)
    return _pb_tcp(parse) if parse is not None else None
