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
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt
import pyarrow as pa
from mcap.records import Schema

from . import wellknown as wk
from .arrowbuild import empty_table, table_from_columns
from .cdr_flat import flat_decoder
from .cdr_joints import cdr_joint_state_by_layout
from .cdr_tf import decode_tf_columnar
from .columnar import Part, cdr_pose_stamped
from .schema import SCHEMAS, Role

_NS = 1_000_000_000


class MessageError(Exception):
    """One payload could not be decoded; the text is the reason counted in the report."""


@dataclass
class Decoded:
    """Columns for one channel, and the reasons for payloads that were lost."""

    table: pa.Table
    lost: Counter[str] = field(default_factory=Counter)
    slow: int = 0  # messages that went through the per-message decoder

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


_I64_MAX = 2**63 - 1


def _in_range(ns: int) -> int:
    # An int64 nanosecond column holds 1677-09-21 .. 2262-04-11: a stamp outside is damage.
    if not -_I64_MAX - 1 <= ns <= _I64_MAX:
        raise MessageError("timestamp out of range (past the year 2262)")
    return ns


def _time(msg: Any, style: str) -> int:
    if style == _Style.ros2:
        t = _get(msg, "header").stamp if hasattr(msg, "header") else _get(msg, "stamp")
        return _in_range(int(t.sec) * _NS + int(t.nanosec))
    t = _get(msg, "timestamp")
    if style == _Style.protobuf:
        return _in_range(int(t.seconds) * _NS + int(t.nanos))
    sec, nsec = _get(t, "sec"), _get(t, "nsec")
    if not isinstance(sec, int) or not isinstance(nsec, int):
        raise MessageError("timestamp is not {sec, nsec} integers")
    return _in_range(sec * _NS + nsec)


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
        rows = [(t, n, float(p), v, e) for n, p, v, e in zip(names, pos, vel, eff, strict=True)]
    else:
        rows = [
            (
                t,
                _str(j, "name"),
                _num(j, "position"),
                _num(j, "velocity") if _has(j, "velocity") else None,
                _num(j, "effort") if _has(j, "effort") else None,
            )
            for j in _get(msg, "joints")
        ]
    if not all(math.isfinite(r[2]) for r in rows):
        raise MessageError("non-finite joint position")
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
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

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
    from mcap_ros2.decoder import DecoderFactory as Ros2DecoderFactory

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


# --------------------------------------------------------------------------- entry point
Piece = tuple[
    npt.NDArray[np.uint8], npt.NDArray[np.int64], npt.NDArray[np.int64], npt.NDArray[np.int64]
]
_Fast = Callable[[Piece, str], Part]


def _fast_decoder(
    role: Role, message_encoding: str, schema_name: str, schema_data: bytes
) -> _Fast | None:
    """The columnar decoder for a channel, if its role and encoding have one."""
    if message_encoding == wk.ENCODING_CDR:
        high_rate = {Role.TCP_POSE: cdr_pose_stamped, Role.JOINT_STATE: cdr_joint_state_by_layout}
        return high_rate.get(role) or flat_decoder(role, schema_name, schema_data)
    # The JSON and protobuf scanners (and google.protobuf) load with the first channel
    # that needs them: a ROS 2 log's process does without (~40 ms of imports).
    if message_encoding == wk.ENCODING_JSON:
        from .jsonscan import json_decoder

        return json_decoder(role)
    if message_encoding == wk.ENCODING_PROTOBUF:
        from .protoscan import protobuf_decoder

        return protobuf_decoder(role, schema_name, schema_data)
    return None


def decode_channel(
    role: Role,
    message_encoding: str,
    schema_name: str,
    schema_data: bytes,
    topic: str,
    pieces: Sequence[Piece],
    *,
    columnar: bool = True,
    merged: Piece | None = None,
) -> Decoded:
    """Decode all payloads of one channel into the role's canonical table.

    High-rate channels go through a columnar decoder piece by piece; the messages it
    leaves (irregular ones) and every message of the other channels go through the
    per-message decoder, and ``Decoded.slow`` counts them. Rows come out in message order
    whichever path each message took.

    ``merged``: the messages of ``pieces`` in one piece, in the same order (the reader's
    batch of many chunks): the columnar decoder takes it in one call. Where it does not
    take it whole (it raises, or gives up on it), the pieces go one by one as without it,
    so rows, reasons and slow counts are those of ``pieces`` either way. Not for
    TRANSFORMS, whose columnar reader works piece by piece.
    """
    if role is Role.TRANSFORM and message_encoding == wk.ENCODING_CDR and columnar:
        tf, tf_lost, rest = decode_tf_columnar(list(pieces), topic)
        if tf.num_rows or tf_lost:
            if not rest:
                return Decoded(tf, tf_lost)
            slow = decode_channel(
                role, message_encoding, schema_name, schema_data, topic, rest, columnar=False
            )
            slow.lost.update(tf_lost)
            return Decoded(pa.concat_tables([tf, slow.table]), slow.lost, slow.slow)
    fast = _fast_decoder(role, message_encoding, schema_name, schema_data) if columnar else None
    if fast is None:
        whole = _decode_slow(role, message_encoding, schema_name, schema_data, topic, pieces)
        return Decoded(whole[0], whole[1], sum(p[1].size for p in pieces))
    if merged is not None and role is not Role.TRANSFORM and merged[1].size:
        got = _columnar_piece(fast, role, message_encoding, schema_name, schema_data, topic, merged)
        if got is not None:
            return Decoded(got[0], got[1], got[2])
    tables: list[pa.Table] = []
    lost: Counter[str] = Counter()
    n_slow = 0
    for piece in pieces:
        n = piece[1].size
        if n == 0:
            continue
        got = _columnar_piece(fast, role, message_encoding, schema_name, schema_data, topic, piece)
        if got is None:
            table, why, _ = _decode_slow(
                role, message_encoding, schema_name, schema_data, topic, [piece]
            )
            tables.append(table)
            lost.update(why)
            n_slow += n
            continue
        tables.append(got[0])
        lost.update(got[1])
        n_slow += got[2]
    if not tables:
        return Decoded(empty_table(SCHEMAS[role]), lost, n_slow)
    return Decoded(pa.concat_tables(tables) if len(tables) > 1 else tables[0], lost, n_slow)


def _columnar_piece(
    fast: _Fast,
    role: Role,
    message_encoding: str,
    schema_name: str,
    schema_data: bytes,
    topic: str,
    piece: Piece,
) -> tuple[pa.Table, Counter[str], int] | None:
    """One piece through the columnar decoder, its irregular messages through the per-
    message one: (rows in message order, reasons, messages decoded one by one); None when
    the columnar decoder does not take the piece."""
    try:
        part: Part | None = fast(piece, topic)
    except Exception:  # anything the columnar reader does not model: per message
        part = None
    if part is None:
        return None
    if not part.irregular.any():
        return part.table, part.lost, 0
    lost = Counter(part.lost)
    which = np.flatnonzero(part.irregular)
    buf, starts, lengths, log_times = piece
    sub = (buf, starts[which], lengths[which], log_times[which])
    table, why, row_msg = _decode_slow(
        role, message_encoding, schema_name, schema_data, topic, [sub]
    )
    lost.update(why)
    order = np.argsort(np.concatenate([part.row_msg, which[row_msg]]), kind="stable")
    return pa.concat_tables([part.table, table]).take(pa.array(order)), lost, int(which.size)


def _decode_slow(
    role: Role,
    message_encoding: str,
    schema_name: str,
    schema_data: bytes,
    topic: str,
    pieces: Sequence[Piece],
) -> tuple[pa.Table, Counter[str], npt.NDArray[np.int64]]:
    """The per-message decoder: the rows, the reasons for lost messages, and for each
    row the index of its message among the pieces' payloads."""
    schema = SCHEMAS[role]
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
        return empty_table(schema), lost, np.empty(0, np.int64)
    style = _STYLE[message_encoding]
    scale = wk.MM_PER_M if role in wk.METRE_ROLES else 1.0
    extract = _EXTRACT[role]
    rows: list[Row] = []
    row_log_times: list[int] = []
    row_msg: list[int] = []
    for i, (log_time, payload) in enumerate(zip(log_times.tolist(), payloads, strict=True)):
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
        row_msg.extend([i] * len(got))
    names = [f.name for f in schema if f.name not in ("log_time_ns", "topic")]
    columns: dict[str, Any] = {"log_time_ns": row_log_times}
    if rows:
        for i, name in enumerate(names):
            columns[name] = [r[i] for r in rows]
    else:
        for name in names:
            columns[name] = []
    columns["topic"] = [topic] * len(rows)
    table = table_from_columns(columns, schema)  # from_pydict would import pandas
    return table, lost, np.asarray(row_msg, dtype=np.int64)
