"""Canonical tables → an MCAP log in one of the contract's three encodings.

Used by the simulator and by tests: ROS 2 files go through ``mcap_ros2.writer``,
protobuf files through ``mcap_protobuf.writer`` and JSON files through ``mcap.writer``,
so any MCAP reader decodes them. This is a writer of test and demo data, not a hot path:
it builds one message object per record.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Iterator, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
from mcap.writer import CompressionType
from mcap.writer import Writer as McapWriter
from mcap_protobuf.writer import Writer as ProtobufWriter
from mcap_ros2.writer import Writer as Ros2Writer

from . import wellknown as wk
from .errors import IngestError
from .schema import SCHEMAS, Role

ENCODINGS = ("ros2", "json", "protobuf")

_NS = 1_000_000_000


def _sec_nsec(ns: int) -> tuple[int, int]:
    return ns // _NS, ns % _NS


def _m(value_mm: float, role: Role) -> float:
    return value_mm / wk.MM_PER_M if role in wk.METRE_ROLES else value_mm


def _messages(role: Role, table: pa.Table) -> Iterator[tuple[int, str, dict[str, Any]]]:
    """(log_time_ns, topic, encoding-neutral dict) per wire message, in table order.

    Times are kept as integer ns in ``_stamp``; the encoders turn them into their form.
    """
    rows = table.to_pylist()
    if role in (Role.PROGRAM, Role.JOINT_STATE) or role is Role.TRANSFORM:
        # Several rows make one message: group consecutive rows with the same key.
        def key(r: dict[str, Any]) -> tuple[Any, ...]:
            if role is Role.PROGRAM:
                return (r["log_time_ns"], r["topic"], r["program_id"])
            return (r["log_time_ns"], r["topic"])

        groups: dict[tuple[Any, ...], list[dict[str, Any]]] = {}
        for r in rows:
            groups.setdefault(key(r), []).append(r)
        for k, members in groups.items():
            yield k[0], k[1], {"_rows": members, "_stamp": members[0]["stamp_ns"]}
        return
    for r in rows:
        yield r["log_time_ns"], r["topic"], {"_rows": [r], "_stamp": r["stamp_ns"]}


def _xyz(r: dict[str, Any], prefix: str, role: Role) -> dict[str, float]:
    return {k: _m(r[f"{prefix}{k}_mm"], role) for k in "xyz"}


def _quat(r: dict[str, Any]) -> dict[str, float]:
    return {"x": r["qx"], "y": r["qy"], "z": r["qz"], "w": r["qw"]}


_EVENT_KEYS = ("part_id", "job_id", "program_id", "fixture_id", "event")


def _posetrail_body(role: Role, rows: list[dict[str, Any]]) -> dict[str, Any] | None:
    """The fields of posetrail's own messages, the same in every encoding (time aside)."""
    r0 = rows[0]
    if role is Role.PART_EVENT:
        return {k: r0[k] for k in _EVENT_KEYS}
    if role is Role.FEATURE:
        return {
            "part_id": r0["part_id"],
            "feature_id": r0["feature_id"],
            "nominal": _xyz(r0, "nominal_", role),
            "measured": _xyz(r0, "measured_", role),
            "sigma_mm": r0["sigma_mm"],
            "sensor_id": r0["sensor_id"],
        }
    if role is Role.PROGRAM:
        return {
            "program_id": r0["program_id"],
            "waypoints": [
                {
                    "index": r["index"],
                    "pose": {"position": _xyz(r, "", role), "orientation": _quat(r)},
                    "motion": r["motion"],
                    "speed_mm_s": r["speed_mm_s"],
                    "laser_power_w": r["laser_power_w"],
                }
                for r in rows
            ],
        }
    return None


def _or_zero(value: float | None) -> float:
    return 0.0 if value is None else value


def _foxglove_dict(role: Role, msg: dict[str, Any]) -> list[dict[str, Any]]:
    """JSON-shaped dicts (Foxglove form) for one grouped message; a transform group → many."""
    rows = msg["_rows"]
    r0 = rows[0]
    sec, nsec = _sec_nsec(msg["_stamp"])
    ts = {"sec": sec, "nsec": nsec}
    body = _posetrail_body(role, rows)
    if body is not None:
        return [{"timestamp": ts, **body}]
    if role is Role.TCP_POSE:
        pose = {"position": _xyz(r0, "", role), "orientation": _quat(r0)}
        return [{"timestamp": ts, "frame_id": r0["frame_id"], "pose": pose}]
    if role is Role.TRANSFORM:
        out = []
        for r in rows:
            s, n = _sec_nsec(r["stamp_ns"])
            out.append(
                {
                    "timestamp": {"sec": s, "nsec": n},
                    "parent_frame_id": r["parent_frame"],
                    "child_frame_id": r["child_frame"],
                    "translation": _xyz(r, "", role),
                    "rotation": _quat(r),
                }
            )
        return out
    joints = [
        {
            "name": r["joint"],
            "position": r["position"],
            "velocity": _or_zero(r["velocity"]),
            "effort": _or_zero(r["effort"]),
        }
        for r in rows
    ]
    return [{"timestamp": ts, "joints": joints}]


def _ros2_dict(role: Role, msg: dict[str, Any]) -> dict[str, Any]:
    rows = msg["_rows"]
    r0 = rows[0]
    sec, nsec = _sec_nsec(msg["_stamp"])
    stamp = {"sec": sec, "nanosec": nsec}
    body = _posetrail_body(role, rows)
    if body is not None:
        return {"stamp": stamp, **body}
    if role is Role.TCP_POSE:
        return {
            "header": {"stamp": stamp, "frame_id": r0["frame_id"]},
            "pose": {"position": _xyz(r0, "", role), "orientation": _quat(r0)},
        }
    if role is Role.TRANSFORM:
        transforms = []
        for r in rows:
            s, n = _sec_nsec(r["stamp_ns"])
            transforms.append(
                {
                    "header": {"stamp": {"sec": s, "nanosec": n}, "frame_id": r["parent_frame"]},
                    "child_frame_id": r["child_frame"],
                    "transform": {"translation": _xyz(r, "", role), "rotation": _quat(r)},
                }
            )
        return {"transforms": transforms}
    return {
        "header": {"stamp": stamp, "frame_id": ""},
        "name": [r["joint"] for r in rows],
        "position": [r["position"] for r in rows],
        "velocity": [_or_zero(r["velocity"]) for r in rows],
        "effort": [_or_zero(r["effort"]) for r in rows],
    }


def _fill_protobuf(message: Any, value: Any) -> Any:
    """Fill a protobuf message from a Foxglove-shaped dict (timestamps included)."""
    for key, v in value.items():
        if key == "timestamp":
            message.timestamp.seconds = v["sec"]
            message.timestamp.nanos = v["nsec"]
        elif isinstance(v, dict):
            _fill_protobuf(getattr(message, key), v)
        elif isinstance(v, list):
            container = getattr(message, key)
            for item in v:
                _fill_protobuf(container.add(), item)
        else:
            setattr(message, key, v)
    return message


def _ordered(tables: Mapping[Role, pa.Table]) -> list[tuple[int, int, Role, str, dict[str, Any]]]:
    out: list[tuple[int, int, Role, str, dict[str, Any]]] = []
    order = 0
    for role, table in tables.items():
        if table.num_rows == 0:
            continue
        expected = SCHEMAS[role]
        if not table.schema.equals(expected):
            raise IngestError(f"table for role {role.value!r} does not match the canonical schema")
        for t, topic, msg in _messages(role, table):
            out.append((t, order, role, topic, msg))
            order += 1
    # Stable merge by log time; ties keep the per-role order.
    idx = np.argsort(np.array([o[0] for o in out], dtype=np.int64), kind="stable")
    return [out[i] for i in idx]


def write_log(
    tables: Mapping[Role, pa.Table],
    path: str | os.PathLike[str],
    encoding: str,
    *,
    chunk_size: int = 1 << 20,
    compression: str = "zstd",
) -> Path:
    """Write canonical tables as an MCAP log (atomically: temp file, then rename)."""
    if encoding not in ENCODINGS:
        raise IngestError(f"unknown encoding {encoding!r}; expected one of {', '.join(ENCODINGS)}")
    comp = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}
    if compression not in comp:
        raise IngestError(f"unknown compression {compression!r}; expected zstd, lz4 or none")
    target = Path(path)
    tmp = target.with_name(f".{target.name}.tmp-{os.getpid()}")
    messages = _ordered(tables)
    with tmp.open("wb") as fh:
        write = _WRITERS[encoding](fh, chunk_size, comp[compression])
        for log_time, _, role, topic, msg in messages:
            write(role, topic, log_time, msg)
        write.finish()  # type: ignore[attr-defined]
    tmp.replace(target)
    return target


class _Ros2Sink:
    def __init__(self, fh: Any, chunk_size: int, compression: CompressionType) -> None:
        self._w = Ros2Writer(fh, chunk_size=chunk_size, compression=compression)
        self._schemas: dict[Role, Any] = {}

    def __call__(self, role: Role, topic: str, log_time: int, msg: dict[str, Any]) -> None:
        if role not in self._schemas:
            name = wk.ROLE_TO_ROS2[role]
            self._schemas[role] = self._w.register_msgdef(name, wk.ROS2_MSGDEFS[name])
        self._w.write_message(
            topic,
            self._schemas[role],
            _ros2_dict(role, msg),
            log_time=log_time,
            publish_time=log_time,
        )

    def finish(self) -> None:
        self._w.finish()


class _ProtobufSink:
    def __init__(self, fh: Any, chunk_size: int, compression: CompressionType) -> None:
        self._w = ProtobufWriter(fh, chunk_size=chunk_size, compression=compression)

    def __call__(self, role: Role, topic: str, log_time: int, msg: dict[str, Any]) -> None:
        cls = wk.protobuf_class(wk.ROLE_TO_FOXGLOVE[role])
        for value in _foxglove_dict(role, msg):
            self._w.write_message(
                topic, _fill_protobuf(cls(), value), log_time=log_time, publish_time=log_time
            )

    def finish(self) -> None:
        self._w.finish()


class _JsonSink:
    def __init__(self, fh: Any, chunk_size: int, compression: CompressionType) -> None:
        self._w = McapWriter(fh, chunk_size=chunk_size, compression=compression)
        self._w.start(profile="", library="posetrail")
        self._schemas: dict[Role, int] = {}
        self._channels: dict[tuple[str, Role], int] = {}

    def __call__(self, role: Role, topic: str, log_time: int, msg: dict[str, Any]) -> None:
        name = wk.ROLE_TO_FOXGLOVE[role]
        if role not in self._schemas:
            self._schemas[role] = self._w.register_schema(
                name, wk.SCHEMA_ENCODING_JSONSCHEMA, wk.json_schema_bytes(name)
            )
        key = (topic, role)
        if key not in self._channels:
            self._channels[key] = self._w.register_channel(
                topic, wk.ENCODING_JSON, self._schemas[role]
            )
        for value in _foxglove_dict(role, msg):
            self._w.add_message(
                self._channels[key],
                log_time=log_time,
                data=json.dumps(value, separators=(",", ":")).encode(),
                publish_time=log_time,
            )

    def finish(self) -> None:
        self._w.finish()


_WRITERS: dict[str, Callable[[Any, int, CompressionType], Any]] = {
    "ros2": _Ros2Sink,
    "protobuf": _ProtobufSink,
    "json": _JsonSink,
}
