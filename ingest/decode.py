"""Per-channel decoders: wire payloads of one role and encoding → canonical columns.

Every decoder takes all payloads of one channel at once and returns the decoded rows
as columns plus, for each payload, either nothing (decoded) or a reason (lost). High-
rate robot state (TCP poses) in ROS 2 CDR is decoded in columnar batches with numpy;
the irregular, low-rate messages go through the general path, one object per message.
"""

from __future__ import annotations

import functools
import json
import math
import struct
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt
import pyarrow as pa
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from mcap.records import Schema
from mcap_ros2.decoder import DecoderFactory as Ros2DecoderFactory

from . import wellknown as wk
from .fastscan import gather_rows
from .schema import SCHEMAS, Role

_NS = 1_000_000_000


class MessageError(Exception):
    """One payload could not be decoded; the text is the reason counted in the report."""


@dataclass
class Decoded:
    """Columns for one channel, and the reasons for payloads that were lost."""

    table: pa.Table
    lost: Counter[str] = field(default_factory=Counter)

    @property
    def n_lost(self) -> int:
        return sum(self.lost.values())


# --------------------------------------------------------------------------- accessors
class _Style:
    """How a decoded message exposes its fields: JSON dicts, protobuf or ROS 2 objects."""

    json = "json"
    protobuf = "protobuf"
    ros2 = "ros2"


def _get(msg: Any, name: str) -> Any:
    if isinstance(msg, dict):
        if name not in msg:
            raise MessageError(f"missing field '{name}'")
        return msg[name]
    try:
        return getattr(msg, name)
    except AttributeError as exc:
        raise MessageError(f"missing field '{name}'") from exc


def _num(msg: Any, name: str) -> float:
    v = _get(msg, name)
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise MessageError(f"field '{name}' is not a number")
    return float(v)


def _str(msg: Any, name: str) -> str:
    v = _get(msg, name)
    if not isinstance(v, str):
        raise MessageError(f"field '{name}' is not a string")
    return v


def _time(msg: Any, style: str) -> int:
    if style == _Style.ros2:
        t = _get(msg, "header").stamp if hasattr(msg, "header") else _get(msg, "stamp")
        return int(t.sec) * _NS + int(t.nanosec)
    t = _get(msg, "timestamp")
    if style == _Style.protobuf:
        return int(t.seconds) * _NS + int(t.nanos)
    sec, nsec = _get(t, "sec"), _get(t, "nsec")
    if not isinstance(sec, int) or not isinstance(nsec, int):
        raise MessageError("timestamp is not {sec, nsec} integers")
    return sec * _NS + nsec


def _xyz(msg: Any, scale: float = 1.0) -> tuple[float, float, float]:
    x, y, z = _num(msg, "x") * scale, _num(msg, "y") * scale, _num(msg, "z") * scale
    if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(z)):
        raise MessageError("non-finite coordinates")
    return x, y, z


def _quat_wxyz(msg: Any) -> tuple[float, float, float, float]:
    """A unit quaternion, wire order x,y,z,w → posetrail order w,x,y,z (normalised)."""
    x, y, z, w = (_num(msg, k) for k in "xyzw")
    n = math.sqrt(w * w + x * x + y * y + z * z)
    if not math.isfinite(n) or abs(n - 1.0) > 1e-3:
        raise MessageError("orientation is not a unit quaternion")
    return w / n, x / n, y / n, z / n


# --------------------------------------------------------------------------- row extractors
Row = tuple[Any, ...]


def _part_event(msg: Any, style: str, scale: float) -> list[Row]:
    event = _str(msg, "event")
    if event not in (wk.EVENT_START, wk.EVENT_END):
        raise MessageError(f"event {event!r} is neither 'start' nor 'end'")
    part_id = _str(msg, "part_id")
    if not part_id:
        raise MessageError("empty part_id")
    return [
        (
            _time(msg, style),
            part_id,
            _str(msg, "job_id"),
            _str(msg, "program_id"),
            _str(msg, "fixture_id"),
            event,
        )
    ]


def _feature(msg: Any, style: str, scale: float) -> list[Row]:
    part_id = _str(msg, "part_id")
    if not part_id:
        raise MessageError("empty part_id")
    sigma = _num(msg, "sigma_mm")
    if not math.isfinite(sigma) or sigma < 0:
        raise MessageError("sigma_mm is negative or not finite")
    return [
        (
            _time(msg, style),
            part_id,
            _str(msg, "feature_id"),
            *_xyz(_get(msg, "nominal")),
            *_xyz(_get(msg, "measured")),
            sigma,
            None,  # normal_x/y/z: posetrail's own message has no normal (a point feature);
            None,  #   a surface point's normal comes from its part definition
            None,
            _str(msg, "sensor_id"),
        )
    ]


def _program(msg: Any, style: str, scale: float) -> list[Row]:
    t = _time(msg, style)
    program_id = _str(msg, "program_id")
    rows: list[Row] = []
    for wp in _get(msg, "waypoints"):
        pose = _get(wp, "pose")
        index = _get(wp, "index")
        if isinstance(index, bool) or not isinstance(index, int) or index < 0:
            raise MessageError("waypoint index is not a non-negative integer")
        rows.append(
            (
                t,
                program_id,
                index,
                *_xyz(_get(pose, "position")),
                *_quat_wxyz(_get(pose, "orientation")),
                _str(wp, "motion"),
                _num(wp, "speed_mm_s"),
                _num(wp, "laser_power_w"),
            )
        )
    if not rows:
        raise MessageError("program has no waypoints")
    return rows


def _tcp_pose(msg: Any, style: str, scale: float) -> list[Row]:
    frame = _get(msg, "header").frame_id if style == _Style.ros2 else _str(msg, "frame_id")
    pose = _get(msg, "pose")
    return [
        (
            _time(msg, style),
            frame,
            *_xyz(_get(pose, "position"), scale),
            *_quat_wxyz(_get(pose, "orientation")),
        )
    ]


def _transform(msg: Any, style: str, scale: float) -> list[Row]:
    if style == _Style.ros2:
        rows: list[Row] = []
        for ts in _get(msg, "transforms"):
            tf = _get(ts, "transform")
            rows.append(
                (
                    _time(ts, style),
                    ts.header.frame_id,
                    _str(ts, "child_frame_id"),
                    *_xyz(_get(tf, "translation"), scale),
                    *_quat_wxyz(_get(tf, "rotation")),
                )
            )
        return rows
    return [
        (
            _time(msg, style),
            _str(msg, "parent_frame_id"),
            _str(msg, "child_frame_id"),
            *_xyz(_get(msg, "translation"), scale),
            *_quat_wxyz(_get(msg, "rotation")),
        )
    ]


def _joint_state(msg: Any, style: str, scale: float) -> list[Row]:
    t = _time(msg, style)
    if style == _Style.ros2:
        names = list(_get(msg, "name"))
        pos = list(_get(msg, "position"))
        vel = list(_get(msg, "velocity"))
        eff = list(_get(msg, "effort"))
        if len(pos) != len(names):
            raise MessageError("name and position have different lengths")
        vel = vel if len(vel) == len(names) else [None] * len(names)
        eff = eff if len(eff) == len(names) else [None] * len(names)
        return [(t, n, float(p), v, e) for n, p, v, e in zip(names, pos, vel, eff, strict=True)]
    rows: list[Row] = []
    for j in _get(msg, "joints"):
        rows.append(
            (
                t,
                _str(j, "name"),
                _num(j, "position"),
                _num(j, "velocity") if _has(j, "velocity") else None,
                _num(j, "effort") if _has(j, "effort") else None,
            )
        )
    return rows


def _has(msg: Any, name: str) -> bool:
    return name in msg if isinstance(msg, dict) else hasattr(msg, name)


_EXTRACT: dict[Role, Callable[[Any, str, float], list[Row]]] = {
    Role.PART_EVENT: _part_event,
    Role.FEATURE: _feature,
    Role.PROGRAM: _program,
    Role.TCP_POSE: _tcp_pose,
    Role.TRANSFORM: _transform,
    Role.JOINT_STATE: _joint_state,
}


# --------------------------------------------------------------------------- payload parsers
@functools.lru_cache(maxsize=64)
def _protobuf_parser(schema_name: str, schema_data: bytes) -> Callable[[bytes], Any]:
    """A parser built from the FileDescriptorSet embedded in the file (not our classes)."""
    fds = descriptor_pb2.FileDescriptorSet.FromString(schema_data)
    pool = descriptor_pool.DescriptorPool()
    for fd in fds.file:
        pool.Add(fd)
    cls = message_factory.GetMessageClass(pool.FindMessageTypeByName(schema_name))
    return cls.FromString  # type: ignore[no-any-return]


def _json_parser(_name: str, _data: bytes) -> Callable[[bytes], Any]:
    def parse(payload: bytes) -> Any:
        value = json.loads(payload)
        if not isinstance(value, dict):
            raise MessageError("JSON payload is not an object")
        return value

    return parse


@functools.lru_cache(maxsize=64)
def _ros2_parser(schema_name: str, schema_data: bytes) -> Callable[[bytes], Any]:
    schema = Schema(id=0, name=schema_name, encoding=wk.SCHEMA_ENCODING_ROS2MSG, data=schema_data)
    decoder = Ros2DecoderFactory().decoder_for(wk.ENCODING_CDR, schema)
    if decoder is None:
        raise MessageError("no ROS 2 decoder for this schema")
    return decoder  # type: ignore[no-any-return]


_PARSERS: dict[str, Callable[[str, bytes], Callable[[bytes], Any]]] = {
    wk.ENCODING_JSON: _json_parser,
    wk.ENCODING_PROTOBUF: _protobuf_parser,
    wk.ENCODING_CDR: _ros2_parser,
}
_STYLE = {
    wk.ENCODING_JSON: _Style.json,
    wk.ENCODING_PROTOBUF: _Style.protobuf,
    wk.ENCODING_CDR: _Style.ros2,
}


def supported(message_encoding: str) -> bool:
    return message_encoding in _PARSERS


def parser_for(
    message_encoding: str, schema_name: str, schema_data: bytes
) -> Callable[[bytes], Any]:
    """The payload parser ingest uses for a channel (``KeyError`` for an unknown encoding)."""
    return _PARSERS[message_encoding](schema_name, schema_data)


# --------------------------------------------------------------------------- columnar CDR
_POSE_FLOATS = 7
Piece = tuple[
    npt.NDArray[np.uint8], npt.NDArray[np.int64], npt.NDArray[np.int64], npt.NDArray[np.int64]
]


def _cdr_pose_stamped_columnar(
    buf: npt.NDArray[np.uint8], starts: npt.NDArray[np.int64], lengths: npt.NDArray[np.int64]
) -> tuple[npt.NDArray[np.int64], pa.Array, npt.NDArray[np.float64]] | None:
    """Decode little-endian CDR PoseStamped payloads in place, or None if irregular.

    Layout after the 4-byte encapsulation header: int32 sec, uint32 nanosec, uint32 frame
    length L (NUL included), L bytes, padding to 8 (relative to the body), 7 float64.
    """
    n = starts.size
    if n == 0 or lengths.min() < 20:
        return None
    # Encapsulation kind CDR_LE is 0x0001 (bytes 00 01).
    if not (np.all(buf[starts] == 0) and np.all(buf[starts + 1] == 1)):
        return None
    head = gather_rows(buf, starts + 4, 12).view("<u4").reshape(n, 3)
    sec = head[:, 0].view(np.int32).astype(np.int64)
    nanosec = head[:, 1].astype(np.int64)
    frame_len = head[:, 2].astype(np.int64)
    flen = int(frame_len[0])
    if flen == 0 or not np.all(frame_len == flen):
        return None
    float_off = 4 + ((12 + flen + 7) // 8) * 8
    if np.any(float_off + 8 * _POSE_FLOATS > lengths):
        return None
    values = gather_rows(buf, starts + float_off, 8 * _POSE_FLOATS).view("<f8")
    # Frame ids: one distinct value in practice; decode each distinct byte string once.
    if flen > 1:
        raw = gather_rows(buf, starts + 16, flen - 1)
        first = raw[0]
        if np.all(raw == first):
            name = bytes(first).decode("utf-8", "replace")
            frames = pa.DictionaryArray.from_arrays(
                pa.array(np.zeros(n, dtype=np.int32)), pa.array([name])
            ).cast(pa.string())
        else:
            uniq, inverse = np.unique(raw, axis=0, return_inverse=True)
            names = pa.array([bytes(u).decode("utf-8", "replace") for u in uniq])
            frames = pa.DictionaryArray.from_arrays(
                pa.array(inverse.ravel().astype(np.int32)), names
            ).cast(pa.string())
    else:
        frames = pa.array([""] * n, pa.string())
    return sec * _NS + nanosec, frames, values


def _json_tcp_columnar(
    pieces: Sequence[Piece],
) -> tuple[npt.NDArray[np.int64], pa.Array, npt.NDArray[np.float64], npt.NDArray[np.int64]] | None:
    """Foxglove PoseInFrame JSON parsed in bulk by Arrow's JSON reader, or None.

    A newline inside a JSON text can only be white space (strings escape it), so the
    payloads are joined as newline-delimited JSON after turning their newlines into
    spaces. Any irregularity (missing field, wrong type) sends the channel to the general
    path, which names the reason per message.
    """
    import io

    import pyarrow.json as pj

    payloads = [
        buf[s : s + n].tobytes()
        for buf, starts, lengths, _ in pieces
        for s, n in zip(starts.tolist(), lengths.tolist(), strict=True)
    ]
    if not payloads:
        return None
    text = b"\n".join(p.replace(b"\n", b" ") for p in payloads)
    try:
        table = pj.read_json(io.BytesIO(text))
        flat = table.flatten().flatten().flatten()
        names = [
            "timestamp.sec",
            "timestamp.nsec",
            "pose.position.x",
            "pose.position.y",
            "pose.position.z",
            "pose.orientation.x",
            "pose.orientation.y",
            "pose.orientation.z",
            "pose.orientation.w",
        ]
        if flat.num_rows != len(payloads) or any(
            flat.column(c).null_count for c in [*names, "frame_id"]
        ):
            return None
        sec = flat.column("timestamp.sec").to_numpy().astype(np.int64)
        nsec = flat.column("timestamp.nsec").to_numpy().astype(np.int64)
        v = np.column_stack([flat.column(c).cast(pa.float64()).to_numpy() for c in names[2:]])
        frames = flat.column("frame_id").combine_chunks().cast(pa.string())
    except (pa.ArrowInvalid, pa.ArrowTypeError, KeyError):
        return None
    log_times = np.concatenate([p[3] for p in pieces])
    return sec * _NS + nsec, frames, v, log_times


def _protobuf_tcp_bulk(
    pieces: Sequence[Piece], schema_name: str, schema_data: bytes
) -> tuple[npt.NDArray[np.int64], pa.Array, npt.NDArray[np.float64], npt.NDArray[np.int64]] | None:
    """foxglove.PoseInFrame parsed by the upb runtime, fields gathered in one pass.

    Proto3 leaves unset fields at zero: a message without a pose has a zero quaternion and
    is then counted as lost ("not a unit quaternion"), as the general path would.
    """
    try:
        parse = _protobuf_parser(schema_name, schema_data)
        probe = parse(b"")
        probe.timestamp.seconds, probe.pose.position.x, probe.pose.orientation.w  # noqa: B018
        _ = probe.frame_id
    except Exception:
        return None
    rows: list[tuple[int, int, float, float, float, float, float, float, float]] = []
    frames: list[str] = []
    try:
        for buf, starts, lengths, _ in pieces:
            mv = memoryview(buf)  # type: ignore[arg-type]  # ndarray is a buffer
            for s, n in zip(starts.tolist(), lengths.tolist(), strict=True):
                m = parse(mv[s : s + n])  # type: ignore[arg-type]  # upb takes any buffer
                ts, pose = m.timestamp, m.pose
                p, o = pose.position, pose.orientation
                rows.append((ts.seconds, ts.nanos, p.x, p.y, p.z, o.x, o.y, o.z, o.w))
                frames.append(m.frame_id)
    except Exception:
        return None  # an undecodable payload: the general path names it per message
    if not rows:
        return None
    ints = np.array([r[:2] for r in rows], dtype=np.int64)
    v = np.array([r[2:] for r in rows], dtype=np.float64)
    log_times = np.concatenate([p[3] for p in pieces])
    return ints[:, 0] * _NS + ints[:, 1], pa.array(frames, pa.string()), v, log_times


def _tcp_columnar(pieces: Sequence[Piece], topic: str) -> Decoded | None:
    batches = []
    for buf, starts, lengths, log_times in pieces:
        got = _cdr_pose_stamped_columnar(buf, starts, lengths)
        if got is None:
            return None
        batches.append((got[0], got[1], got[2], log_times))
    return _tcp_table(batches, topic)


def _tcp_table(
    batches: Sequence[
        tuple[npt.NDArray[np.int64], pa.Array, npt.NDArray[np.float64], npt.NDArray[np.int64]]
    ],
    topic: str,
) -> Decoded:
    """Canonical TCP rows from (stamp, frame, [x y z qx qy qz qw] in metres, log time)."""
    lost: Counter[str] = Counter()
    schema = SCHEMAS[Role.TCP_POSE]
    if not batches:
        return Decoded(schema.empty_table(), lost)
    stamp = np.concatenate([b[0] for b in batches])
    frames = pa.concat_arrays([b[1] for b in batches])
    # Column-major once, so that every output column is a contiguous array.
    v = np.concatenate([b[2] for b in batches]).T.copy()
    log_times = np.concatenate([b[3] for b in batches])
    pos = v[:3] * wk.MM_PER_M
    q = v[3:7]
    norm = np.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    finite = np.isfinite(pos).all(axis=0) & np.isfinite(norm)
    unit = finite & (np.abs(norm - 1.0) <= 1e-3)
    if not finite.all():
        lost["non-finite coordinates"] += int((~finite).sum())
    if not unit.all():
        if (finite & ~unit).any():
            lost["orientation is not a unit quaternion"] += int((finite & ~unit).sum())
        pos, q, norm = pos[:, unit], q[:, unit], norm[unit]
        stamp, log_times = stamp[unit], log_times[unit]
        frames = frames.filter(pa.array(unit))
    q = q / norm
    k = stamp.size
    cols = [
        pa.array(log_times),
        pa.array(stamp),
        frames,
        pa.array(pos[0]),
        pa.array(pos[1]),
        pa.array(pos[2]),
        pa.array(q[3]),
        pa.array(q[0]),
        pa.array(q[1]),
        pa.array(q[2]),
        pa.DictionaryArray.from_arrays(
            pa.array(np.zeros(k, dtype=np.int32)), pa.array([topic])
        ).cast(pa.string()),
    ]
    return Decoded(pa.Table.from_arrays(cols, schema=schema), lost)


def _cdr_layout_joint_state(first: bytes) -> tuple[list[str], int, list[int], list[int]] | None:
    """Offsets of a little-endian CDR sensor_msgs/JointState: (names, end of the names
    block, [position, velocity, effort] array offsets, their count words' offsets), or
    None if it does not parse."""

    def align(o: int, a: int) -> int:
        return 4 + ((o - 4 + a - 1) // a) * a  # CDR aligns relative to the body (after 4)

    try:
        if first[:2] != b"\x00\x01":
            return None
        o = 12
        (flen,) = struct.unpack_from("<I", first, o)
        o += 4 + flen
        o = align(o, 4)
        (count,) = struct.unpack_from("<I", first, o)
        o += 4
        names = []
        for _ in range(count):
            o = align(o, 4)
            (n,) = struct.unpack_from("<I", first, o)
            names.append(first[o + 4 : o + 4 + n - 1].decode("utf-8"))
            o += 4 + n
        names_end = o
        arrays, count_at = [], []
        for _ in range(3):
            o = align(o, 4)
            count_at.append(o)
            (k,) = struct.unpack_from("<I", first, o)
            o += 4
            o = align(o, 8)
            if k != count:
                return None
            arrays.append(o)
            o += 8 * k
        if o != len(first):
            return None
    except (struct.error, UnicodeDecodeError):
        return None
    return names, names_end, arrays, count_at


def _joint_state_columnar(pieces: Sequence[Piece], topic: str) -> Decoded | None:
    """sensor_msgs/JointState in CDR, decoded as arrays when every message has the same
    joint names and array lengths (the usual case): the layout is then fixed."""
    pieces = [p for p in pieces if p[1].size]
    if not pieces:
        return None
    buf0, s0, l0, _ = pieces[0]
    first = buf0[int(s0[0]) : int(s0[0] + l0[0])].tobytes()
    layout = _cdr_layout_joint_state(first)
    if layout is None:
        return None
    names, names_end, arrays, counts = layout
    n_j = len(names)
    if n_j == 0:
        return None
    length = len(first)
    # Bytes 12..names_end (frame id, names) and the count words must equal the first's.
    fixed = np.frombuffer(first, dtype=np.uint8)[12:names_end]
    stamps, values, times = [], [], []
    for buf, starts, lengths, log_times in pieces:
        if not np.all(lengths == length):
            return None
        if not np.all(gather_rows(buf, starts + 12, fixed.size) == fixed):
            return None
        for c in counts:
            words = gather_rows(buf, starts + c, 4).view("<u4").ravel()
            if not np.all(words == n_j):
                return None
        if not (np.all(buf[starts] == 0) and np.all(buf[starts + 1] == 1)):
            return None
        head = gather_rows(buf, starts + 4, 8).view("<u4").reshape(-1, 2)
        stamps.append(head[:, 0].view(np.int32).astype(np.int64) * _NS + head[:, 1])
        values.append(np.stack([gather_rows(buf, starts + a, 8 * n_j).view("<f8") for a in arrays]))
        times.append(log_times)
    stamp = np.concatenate(stamps)
    v = np.concatenate(values, axis=1)  # (3, n_msgs, n_j): position, velocity, effort
    log_time = np.concatenate(times)
    n = stamp.size
    finite = np.isfinite(v[0]).all(axis=1)
    lost: Counter[str] = Counter()
    if not finite.all():
        lost["non-finite joint position"] = int((~finite).sum())
        v, stamp, log_time = v[:, finite], stamp[finite], log_time[finite]
        n = stamp.size
    joint = pa.DictionaryArray.from_arrays(
        pa.array(np.tile(np.arange(n_j, dtype=np.int32), n)), pa.array(names)
    ).cast(pa.string())
    topic_col = pa.DictionaryArray.from_arrays(
        pa.array(np.zeros(n * n_j, dtype=np.int32)), pa.array([topic])
    ).cast(pa.string())
    cols = [
        pa.array(np.repeat(log_time, n_j)),
        pa.array(np.repeat(stamp, n_j)),
        joint,
        pa.array(v[0].ravel()),
        pa.array(v[1].ravel()),
        pa.array(v[2].ravel()),
        topic_col,
    ]
    return Decoded(pa.Table.from_arrays(cols, schema=SCHEMAS[Role.JOINT_STATE]), lost)


# --------------------------------------------------------------------------- entry point
def decode_channel(
    role: Role,
    message_encoding: str,
    schema_name: str,
    schema_data: bytes,
    topic: str,
    pieces: Sequence[Piece],
) -> Decoded:
    """Decode all payloads of one channel into the role's canonical table."""
    schema = SCHEMAS[role]
    if role is Role.TCP_POSE and message_encoding == wk.ENCODING_CDR:
        fast = _tcp_columnar(pieces, topic)
        if fast is not None:
            return fast
    if role is Role.JOINT_STATE and message_encoding == wk.ENCODING_CDR:
        joints = _joint_state_columnar(pieces, topic)
        if joints is not None:
            return joints
    if role is Role.TCP_POSE and message_encoding == wk.ENCODING_JSON:
        bulk = _json_tcp_columnar(pieces)
        if bulk is not None:
            return _tcp_table([bulk], topic)
    if role is Role.TCP_POSE and message_encoding == wk.ENCODING_PROTOBUF:
        bulk = _protobuf_tcp_bulk(pieces, schema_name, schema_data)
        if bulk is not None:
            return _tcp_table([bulk], topic)
    log_times = np.concatenate([p[3] for p in pieces]) if pieces else np.empty(0, np.int64)
    payloads = [
        buf[s : s + n].tobytes()
        for buf, starts, lengths, _ in pieces
        for s, n in zip(starts.tolist(), lengths.tolist(), strict=True)
    ]
    lost: Counter[str] = Counter()
    try:
        parse = _PARSERS[message_encoding](schema_name, schema_data)
    except Exception as exc:  # a broken schema loses the whole channel, with the reason
        lost[f"schema '{schema_name}' unusable: {type(exc).__name__}: {exc}"] = len(payloads)
        return Decoded(schema.empty_table(), lost)
    style = _STYLE[message_encoding]
    scale = wk.MM_PER_M if role in wk.METRE_ROLES else 1.0
    extract = _EXTRACT[role]
    rows: list[Row] = []
    row_log_times: list[int] = []
    for log_time, payload in zip(log_times.tolist(), payloads, strict=True):
        try:
            got = extract(parse(payload), style, scale)
        except MessageError as exc:
            lost[str(exc)] += 1
            continue
        except Exception as exc:  # malformed bytes: any decoder error means "undecodable"
            lost[f"undecodable payload ({type(exc).__name__})"] += 1
            continue
        rows.extend(got)
        row_log_times.extend([log_time] * len(got))
    names = [f.name for f in schema if f.name not in ("log_time_ns", "topic")]
    columns: dict[str, Any] = {"log_time_ns": row_log_times}
    if rows:
        for i, name in enumerate(names):
            columns[name] = [r[i] for r in rows]
    else:
        for name in names:
            columns[name] = []
    columns["topic"] = [topic] * len(rows)
    return Decoded(pa.Table.from_pydict(columns, schema=schema), lost)
