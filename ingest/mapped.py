"""Mapped channels: a cell's own messages decoded through ``[[channels]]``.

:class:`MappedDecoder` reads each message of one mapped channel through its message paths
(part events, feature measurements, TCP poses). Lengths are scaled to mm; a feature keeps
the frame it was measured in and, without a ``part_id`` path, no part: giving it its part,
its nominal geometry and ``{O}`` coordinates is :mod:`ingest.resolve`'s job, once per
segment. :func:`check_mapping` checks every mapped path against a log's schemas before
anything is read. Every message that cannot be read as mapped is lost with its reason.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import pyarrow as pa
from mcap.reader import make_reader

from . import wellknown as wk
from .decode import Piece, parser_for
from .errors import MappingError, MessageFieldError, MessagePathError, SchemaTreeError
from .mapping import ChannelMap, LogMapping
from .msgpath import Getter, Kind, as_float, check_path, compile_path, schema_tree
from .schema import SCHEMAS, Role

__all__ = ["MAPPED_FEATURES", "MappedDecoder", "check_mapping"]

F64 = npt.NDArray[np.float64]
_NS = 1_000_000_000

# A mapped feature before resolution: no nominal yet, part and frame as measured.
MAPPED_FEATURES = pa.schema(
    [
        pa.field("log_time_ns", pa.int64(), nullable=False),
        pa.field("stamp_ns", pa.int64(), nullable=False),
        pa.field("part_id", pa.string(), nullable=True),
        pa.field("feature_id", pa.string(), nullable=False),
        pa.field("x_mm", pa.float64(), nullable=False),
        pa.field("y_mm", pa.float64(), nullable=False),
        pa.field("z_mm", pa.float64(), nullable=False),
        pa.field("sigma_mm", pa.float64(), nullable=True),
        pa.field("in_world", pa.bool_(), nullable=False),
        pa.field("sensor_id", pa.string(), nullable=False),
        pa.field("topic", pa.string(), nullable=False),
    ]
)


class _Ignored(Exception):
    """One message is not a part boundary (an event value neither start nor end)."""


@dataclass
class MappedDecoder:
    """Decodes the messages of one channel selected by a ``[[channels]]`` entry.

    Stateful across calls: an end event without program / fixture ids takes them from
    its part's start, which may have come in an earlier batch of the same channel.
    """

    entry: ChannelMap
    message_encoding: str
    schema_name: str
    schema_data: bytes
    topic: str
    _starts: dict[str, tuple[str, str, str]] = field(default_factory=dict)
    _get: dict[str, Getter] = field(default_factory=dict)

    def __post_init__(self) -> None:
        for key, path in self.entry.fields.items():
            self._get[key] = compile_path(path)

    def decode(self, pieces: Sequence[Piece]) -> tuple[pa.Table, Counter[str], Counter[str]]:
        """(rows, lost reasons, ignored reasons) of these messages."""
        role = self.entry.role
        schema = MAPPED_FEATURES if role is Role.FEATURE else SCHEMAS[role]
        lost: Counter[str] = Counter()
        ignored: Counter[str] = Counter()
        try:
            parse = parser_for(self.message_encoding, self.schema_name, self.schema_data)
        except Exception as exc:  # a broken schema loses the channel, with the reason
            n = sum(p[1].size for p in pieces)
            lost[f"schema '{self.schema_name}' unusable: {type(exc).__name__}: {exc}"] = n
            return schema.empty_table(), lost, ignored
        read = {Role.PART_EVENT: self._event, Role.FEATURE: self._feature}.get(role, self._pose)
        rows: list[dict[str, Any]] = []
        for buf, starts, lengths, log_times in pieces:
            for s, n, t in zip(starts.tolist(), lengths.tolist(), log_times.tolist(), strict=True):
                try:
                    msg = parse(buf[s : s + n].tobytes())
                except RecursionError:
                    lost["undecodable payload (nested too deeply)"] += 1
                    continue
                except Exception as exc:
                    text = str(exc).splitlines()[0][:80] if str(exc) else ""
                    lost[
                        f"undecodable payload ({type(exc).__name__}{': ' if text else ''}{text})"
                    ] += 1
                    continue
                try:
                    row = read(msg, t)
                except MessageFieldError as exc:
                    lost[f"{self.entry.label}: {exc}"] += 1
                    continue
                except _Ignored as exc:
                    ignored[f"ignored: {exc}"] += 1
                    continue
                rows.append(row)
        table = pa.Table.from_pylist(rows, schema=schema) if rows else schema.empty_table()
        return table, lost, ignored

    def _stamp(self, msg: Any, log_time: int) -> int:
        got = self._get.get("time")
        return log_time if got is None else got.read_time_ns(msg)

    def _event(self, msg: Any, log_time: int) -> dict[str, Any]:
        e = self.entry
        if e.pattern is not None:
            text = self._get["text"].read_str(msg)
            m = e.pattern.search(text)
            if m is None:
                raise MessageFieldError(e.fields["text"], f"{text[:60]!r} does not match pattern")
            values = {k: v for k, v in m.groupdict().items() if v is not None}
        else:
            values = {
                k: self._get[k].read_str(msg)
                for k in ("event", "part_id", "program_id", "fixture_id", "job_id")
                if k in self._get
            }
        kind = e.event_kind(values.get("event", ""))
        if kind is None:
            raise _Ignored(f"event {values.get('event', '')!r} is neither start nor end")
        part_id = values.get("part_id", "")
        if not part_id:
            raise MessageFieldError(e.fields.get("part_id", "text"), "is an empty part id")
        ids = (values.get("job_id", ""), values.get("program_id", ""), values.get("fixture_id", ""))
        if kind == "start":
            self._starts[part_id] = ids
        elif not any(ids):
            ids = self._starts.get(part_id, ids)
        return {
            "log_time_ns": log_time,
            "stamp_ns": self._stamp(msg, log_time),
            "part_id": part_id,
            "job_id": ids[0],
            "program_id": ids[1],
            "fixture_id": ids[2],
            "event": wk.EVENT_START if kind == "start" else wk.EVENT_END,
            "topic": self.topic,
        }

    def _feature(self, msg: Any, log_time: int) -> dict[str, Any]:
        e = self.entry
        g = self._get
        x, y, z = (v * e.scale for v in g["point"].read_xyz(msg))
        sigma = e.sigma_value
        if "sigma" in g:
            sigma = g["sigma"].read_float(msg) * e.scale
            if sigma < 0:
                raise MessageFieldError(e.fields["sigma"], f"is negative ({sigma})")
        part = g["part_id"].read_str(msg) if "part_id" in g else None
        sensor = g["sensor_id"].read_str(msg) if "sensor_id" in g else self.topic
        feature_id = g["feature_id"].read_str(msg)
        if not feature_id:
            raise MessageFieldError(e.fields["feature_id"], "is an empty feature id")
        return {
            "log_time_ns": log_time,
            "stamp_ns": self._stamp(msg, log_time),
            "part_id": part or None,
            "feature_id": feature_id,
            "x_mm": x,
            "y_mm": y,
            "z_mm": z,
            "sigma_mm": sigma,
            "in_world": e.in_world,
            "sensor_id": sensor,
            "topic": self.topic,
        }

    def _pose(self, msg: Any, log_time: int) -> dict[str, Any]:
        e = self.entry
        x, y, z = (v * e.scale for v in self._get["position"].read_xyz(msg))
        qw, qx, qy, qz = 1.0, 0.0, 0.0, 0.0
        if "orientation" in self._get:
            w = e.fields["orientation"]
            q = self._get["orientation"](msg)
            qx, qy, qz, qw = (
                as_float(compile_path(k)(q), f"{w}.{k}") for k in ("x", "y", "z", "w")
            )
            norm = math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
            if norm < 1e-9:
                raise MessageFieldError(w, "is a zero quaternion")
            qw, qx, qy, qz = qw / norm, qx / norm, qy / norm, qz / norm
        return {
            "log_time_ns": log_time,
            "stamp_ns": self._stamp(msg, log_time),
            "frame_id": e.frame or wk.BASE_FRAME,
            "x_mm": x,
            "y_mm": y,
            "z_mm": z,
            "qw": qw,
            "qx": qx,
            "qy": qy,
            "qz": qz,
            "topic": self.topic,
        }


# --------------------------------------------------------------------------- checking
_XYZ_KEYS = ("point", "position")
_TIME_KEYS = ("time",)
_TEXT_KEYS = ("text", "event", "part_id", "program_id", "fixture_id", "job_id", "feature_id")


def check_mapping(path: Path, mapping: LogMapping) -> int:
    """Check every mapped message path against the schemas of one log's channels.

    Reads the log's summary (or, without one, its records up to the first chunk) for
    channels and schemas only. Returns the number of channels the mapping selects;
    raises :class:`~ingest.errors.MappingError` naming the entry, the path and the fields
    that do exist. A schema that cannot be read as a tree (an empty JSON schema) is not
    checked here: its messages are checked as they are decoded.
    """
    selected = 0
    for topic, schema_name, encoding, data in _channels_of(path):
        entry = mapping.channel_for(topic, schema_name)
        if entry is None:
            continue
        selected += 1
        try:
            tree = schema_tree(schema_name, encoding, data)
        except SchemaTreeError:
            continue
        for key, mpath in entry.fields.items():
            try:
                node = check_path(tree, mpath)
            except MessagePathError as exc:
                raise MappingError(f"{entry.label} on {topic!r}: {key} = {exc}") from None
            kind = None
            if key in _XYZ_KEYS and not node.is_xyz:
                kind = "an {x, y, z} value"
            elif key in _TIME_KEYS and not (node.is_time or node.kind is Kind.SCALAR):
                kind = "a time"
            elif key in _TEXT_KEYS and node.kind is not Kind.STRING:
                kind = "a string"
            elif key == "sigma" and node.kind is not Kind.SCALAR:
                kind = "a number"
            if kind is not None:
                raise MappingError(
                    f"{entry.label} on {topic!r}: {key} = '{mpath}' has type "
                    f"{node.type_name}, not {kind}"
                )
    return selected


def _channels_of(path: Path) -> list[tuple[str, str, str, bytes]]:
    """(topic, schema name, schema encoding, schema data) of each channel of a log."""
    files = sorted(path.glob("*.mcap")) if path.is_dir() else [path]
    out: list[tuple[str, str, str, bytes]] = []
    for f in files[:1]:
        try:
            with f.open("rb") as stream:
                summary = make_reader(stream).get_summary()
        except Exception:  # a damaged or truncated log: checked as it is decoded
            continue
        if summary is None:
            continue
        for channel in summary.channels.values():
            schema = summary.schemas.get(channel.schema_id)
            if schema is not None:
                out.append((channel.topic, schema.name, schema.encoding, schema.data))
    return out
