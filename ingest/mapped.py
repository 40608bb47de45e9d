"""Mapped channels: a cell's own messages decoded through ``[[channels]]``.

:class:`MappedDecoder` reads each message of one mapped channel through its message paths
(part events, feature measurements, TCP poses). Lengths are scaled to mm; a feature keeps
the frame it was measured in and, without a ``part_id`` path, no part: giving it its part,
its nominal geometry and ``{O}`` coordinates is :mod:`ingest.resolve`'s job, once per
segment. :func:`check_mapping` checks every mapped path against a log's schemas before
anything is read. Every message that cannot be read as mapped is lost with its reason.

A ROS 2 channel whose schema has no sequences (a probe result, ``std_msgs/String``) is
read column-wise (:func:`ingest.cdr_flat.read_flat`): features and poses entirely with
numpy; part events (a few per part) still run their pattern and start/end pairing per
event, on the texts read column-wise. A message that reader does not vouch for (a bad
length, a non-finite value, an empty id, a time out of range) goes through the
per-message decoder, which gives its row or its reason, so both paths agree.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final

import numpy as np
import numpy.typing as npt
import pyarrow as pa
from mcap.reader import make_reader

from . import wellknown as wk
from .arrowbuild import empty_table, numbers, table_from_rows
from .cdr_flat import (
    PRIMITIVES,
    STRING,
    FlatRead,
    Leaf,
    ascii_strings,
    flat_leaves,
    read_flat,
)
from .columnar import Irregular, arrow, repeat_str
from .decode import Piece, parser_for
from .errors import MappingError, MessageFieldError, MessagePathError, SchemaTreeError
from .mapping import ChannelMap, LogMapping
from .msgpath import (
    Getter,
    Kind,
    Step,
    as_float,
    check_path,
    compile_path,
    parse_path,
    schema_tree,
)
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


_NUMBERS: Final = frozenset(PRIMITIVES) - {"bool", "byte", "char"}  # as_float's numbers
_INTEGERS: Final = _NUMBERS - {"float32", "float64"}
_TIME_PAIRS: Final = (("sec", "nanosec"), ("sec", "nsec"), ("seconds", "nanos"))
_MAX_NS: Final = 2**63


@dataclass(frozen=True)
class _Plan:
    """Where each mapped field of a flat ROS 2 message sits among its wire leaves."""

    leaves: tuple[Leaf, ...]
    text: dict[str, int]  # key → its string leaf
    number: dict[str, tuple[int, ...]]  # key → its numeric leaves (x y z, x y z w, or one)
    time: tuple[int, ...] | None  # (sec, nanosec) leaves, or one integer-nanoseconds leaf

    @property
    def wanted(self) -> frozenset[int]:
        picked = [*self.text.values(), *(i for v in self.number.values() for i in v)]
        return frozenset([*picked, *(self.time or ())])


def _plan(entry: ChannelMap, message_encoding: str, name: str, data: bytes) -> _Plan | None:
    """The columnar plan of a channel, or None when its messages are read one by one
    (not CDR, a schema with sequences, a path into an array or to an unusual type)."""
    if message_encoding != wk.ENCODING_CDR:
        return None
    try:
        tree = schema_tree(name, wk.SCHEMA_ENCODING_ROS2MSG, data)
    except SchemaTreeError:
        return None
    leaves = flat_leaves(tree)
    if leaves is None:
        return None
    at = {leaf.steps: i for i, leaf in enumerate(leaves)}

    def of(steps: tuple[Step, ...], kinds: frozenset[str]) -> int | None:
        i = at.get(steps)
        return i if i is not None and leaves[i].type_name in kinds else None

    text: dict[str, int] = {}
    number: dict[str, tuple[int, ...]] = {}
    time: tuple[int, ...] | None = None
    for key, path in entry.fields.items():
        try:
            steps = parse_path(path)
        except MessagePathError:
            return None
        parts = {"point": "xyz", "position": "xyz", "orientation": "xyzw", "sigma": ""}
        if key in parts:
            got = [of((*steps, c) if c else steps, _NUMBERS) for c in parts[key] or [""]]
            if any(i is None for i in got):
                return None
            number[key] = tuple(i for i in got if i is not None)
        elif key == "time":
            one = of(steps, _INTEGERS)
            names = {
                leaf.steps[len(steps)]
                for leaf in leaves
                if leaf.steps[: len(steps)] == steps and len(leaf.steps) > len(steps)
            }
            pair = next((p for p in _TIME_PAIRS if set(p) <= names), None)
            if one is not None:
                time = (one,)
            elif pair is not None:
                sec, ns = (of((*steps, n), _INTEGERS) for n in pair)
                if sec is None or ns is None or PRIMITIVES[leaves[sec].type_name][1] > 4:
                    return None
                time = (sec, ns)
            else:
                return None
        else:
            i = of(steps, frozenset({STRING}))
            if i is None:
                return None
            text[key] = i
    return _Plan(leaves, text, number, time)


class _Flat:
    """One piece read along a plan: which messages it vouches for, and their values."""

    def __init__(self, piece: Piece, plan: _Plan) -> None:
        self.buf = piece[0]
        self.plan = plan
        self.got: FlatRead = read_flat(piece, plan.leaves, plan.wanted)
        self.ok = self.got.ok.copy()
        self.stamp = piece[3].copy()  # log_time without a time path
        if plan.time is not None and len(plan.time) == 1:
            v = self.got.values[plan.time[0]]
            if v.dtype.kind == "u":  # as_time_ns: nanoseconds an int64 holds
                self.ok &= v.astype(np.uint64) < np.uint64(_MAX_NS)
            self.stamp = v.astype(np.int64)
        elif plan.time is not None:
            sec, ns = (self.got.values[i].astype(np.int64) for i in plan.time)
            self.ok &= (ns >= 0) & (ns < _NS)
            self.stamp = sec * _NS + ns

    def number(self, key: str, scale: float | None = None) -> list[F64]:
        """The numeric leaves of ``key`` (× scale); a message with a non-finite one is
        left to the per-message decoder, which says why."""
        with np.errstate(invalid="ignore"):  # a signalling NaN of float32: per message
            out = [self.got.values[i].astype(np.float64) for i in self.plan.number[key]]
        for v in out:
            self.ok &= np.isfinite(v)
        with np.errstate(invalid="ignore", over="ignore"):  # inf mm, as one by one
            return out if scale is None else [v * scale for v in out]

    def has(self, key: str) -> bool:
        return key in self.plan.text

    def nonempty(self, key: str) -> None:
        self.ok &= self.got.texts[self.plan.text[key]][1] > 0

    def text(self, key: str, idx: npt.NDArray[np.int64], empty_is_null: bool = False) -> pa.Array:
        """The strings of ``key`` of messages ``idx`` (ASCII: read_flat vouched for them)."""
        at, n = self.got.texts[self.plan.text[key]]
        return ascii_strings(self.buf, at[idx], n[idx], (n[idx] == 0) if empty_is_null else None)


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
    _parse: Callable[[bytes], Any] | None = None
    _plan: _Plan | None = None  # the column-wise reading of a flat ROS 2 schema
    _checked: bool = False  # one vouched message compared with the per-message decoder
    one_by_one: int = 0  # messages so far that went through the per-message decoder

    def __post_init__(self) -> None:
        for key, path in self.entry.fields.items():
            self._get[key] = compile_path(path)
        self._plan = _plan(self.entry, self.message_encoding, self.schema_name, self.schema_data)

    def decode(self, pieces: Sequence[Piece]) -> tuple[pa.Table, Counter[str], Counter[str]]:
        """(rows, lost reasons, ignored reasons) of these messages."""
        role = self.entry.role
        schema = MAPPED_FEATURES if role is Role.FEATURE else SCHEMAS[role]
        lost: Counter[str] = Counter()
        ignored: Counter[str] = Counter()
        try:
            parse = self._parser()
        except Exception as exc:  # a broken schema loses the channel, with the reason
            n = sum(p[1].size for p in pieces)
            lost[f"schema '{self.schema_name}' unusable: {type(exc).__name__}: {exc}"] = n
            self.one_by_one += n
            return empty_table(schema), lost, ignored
        tables: list[pa.Table] = []
        for piece in pieces:
            if piece[1].size == 0:
                continue
            flat = self._read(piece, parse)
            if role is Role.PART_EVENT:
                table = self._events(piece, flat, parse, lost, ignored)
            else:
                table = self._rows(piece, flat, parse, schema, lost)
            if table.num_rows:
                tables.append(table)
        if not tables:
            return empty_table(schema), lost, ignored
        return (pa.concat_tables(tables) if len(tables) > 1 else tables[0]), lost, ignored

    # --- per message ----------------------------------------------------------------
    def _parser(self) -> Callable[[bytes], Any]:
        if self._parse is None:
            self._parse = parser_for(self.message_encoding, self.schema_name, self.schema_data)
        return self._parse

    def _message(
        self, parse: Callable[[bytes], Any], piece: Piece, i: int, lost: Counter[str]
    ) -> Any | None:
        """Message ``i`` of a piece decoded, or None with its reason counted."""
        self.one_by_one += 1
        buf, starts, lengths, _ = piece
        s, n = int(starts[i]), int(lengths[i])
        try:
            return parse(buf[s : s + n].tobytes())
        except RecursionError:
            lost["undecodable payload (nested too deeply)"] += 1
        except Exception as exc:
            text = str(exc).splitlines()[0][:80] if str(exc) else ""
            lost[f"undecodable payload ({type(exc).__name__}{': ' if text else ''}{text})"] += 1
        return None

    def _one_by_one(
        self,
        piece: Piece,
        which: npt.NDArray[np.int64],
        parse: Callable[[bytes], Any],
        lost: Counter[str],
    ) -> tuple[list[dict[str, Any]], list[int]]:
        """Rows (and their message indices) of messages ``which``, read one by one."""
        read = self._feature if self.entry.role is Role.FEATURE else self._pose
        rows: list[dict[str, Any]] = []
        at: list[int] = []
        log_times = piece[3]
        for i in which.tolist():
            msg = self._message(parse, piece, i, lost)
            if msg is None:
                continue
            try:
                rows.append(read(msg, int(log_times[i])))
            except MessageFieldError as exc:
                lost[f"{self.entry.label}: {exc}"] += 1
                continue
            at.append(i)
        return rows, at

    # --- column-wise ----------------------------------------------------------------
    def _read(self, piece: Piece, parse: Callable[[bytes], Any]) -> _Flat | None:
        """The piece read column-wise, when the channel's schema allows it. The first time,
        one vouched message is checked against the per-message decoder: a disagreement
        (a schema the two parsers read differently) reads the channel one by one."""
        if self._plan is None:
            return None
        try:
            flat = _Flat(piece, self._plan)
        except Irregular:
            return None
        if not self._checked and flat.ok.any():
            self._checked = True
            i = int(np.flatnonzero(flat.ok)[0])
            msg = self._message(parse, piece, i, Counter())
            self.one_by_one -= 1  # a check: the message is still read column-wise
            if msg is None or not self._agrees(flat, i, msg):
                self._plan = None
                return None
        return flat

    def _agrees(self, flat: _Flat, i: int, msg: Any) -> bool:
        idx = np.array([i])
        try:
            for key in self._plan.text if self._plan else ():
                if self._get[key].read_str(msg) != flat.text(key, idx)[0].as_py():
                    return False
            for key, leaves in (self._plan.number if self._plan else {}).items():
                want = self._get[key](msg)
                names = "xyzw"[: len(leaves)] if len(leaves) > 1 else ""
                vals = (
                    [as_float(compile_path(c)(want)) for c in names] if names else [as_float(want)]
                )
                got = [float(flat.got.values[j][i]) for j in leaves]
                if vals != got:
                    return False
            if "time" in self._get and self._get["time"].read_time_ns(msg) != int(flat.stamp[i]):
                return False
        except (MessageFieldError, Irregular):
            return False
        return True

    def _events(
        self,
        piece: Piece,
        flat: _Flat | None,
        parse: Callable[[bytes], Any],
        lost: Counter[str],
        ignored: Counter[str],
    ) -> pa.Table:
        """Part events in message order: their texts column-wise where vouched for, the
        pattern and the start/end pairing per event (a few per part)."""
        texts: dict[str, list[Any]] = {}
        if flat is not None:
            every = np.arange(flat.ok.size)
            texts = {k: flat.text(k, every).to_pylist() for k in flat.plan.text}
        rows: list[dict[str, Any]] = []
        log_times = piece[3]
        for i in range(log_times.size):
            t = int(log_times[i])
            try:
                if flat is not None and flat.ok[i]:
                    mine = {k: v[i] for k, v in texts.items()}
                    row = self._event_of(mine.__getitem__, int(flat.stamp[i]), t)
                else:
                    msg = self._message(parse, piece, i, lost)
                    if msg is None:
                        continue
                    row = self._event(msg, t)
            except MessageFieldError as exc:
                lost[f"{self.entry.label}: {exc}"] += 1
                continue
            except _Ignored as exc:
                ignored[f"ignored: {exc}"] += 1
                continue
            rows.append(row)
        schema = SCHEMAS[Role.PART_EVENT]
        return table_from_rows(rows, schema) if rows else empty_table(schema)

    def _rows(
        self,
        piece: Piece,
        flat: _Flat | None,
        parse: Callable[[bytes], Any],
        schema: pa.Schema,
        lost: Counter[str],
    ) -> pa.Table:
        """Features or poses: column-wise where vouched for, the rest one by one, in
        message order."""
        fast: pa.Table | None = None
        done = np.empty(0, np.int64)
        if flat is not None:
            fast, done = (
                self._feature_columns(flat, piece)
                if self.entry.role is Role.FEATURE
                else self._pose_columns(flat, piece)
            )
            rest = np.flatnonzero(~flat.ok)
        else:
            rest = np.arange(piece[1].size)
        rows, at = self._one_by_one(piece, rest, parse, lost) if rest.size else ([], [])
        if not rows:
            return empty_table(schema) if fast is None else fast
        slow = table_from_rows(rows, schema)
        if fast is None or fast.num_rows == 0:
            return slow
        both = pa.concat_tables([fast, slow])
        order = np.argsort(np.concatenate([done, np.asarray(at, np.int64)]), kind="stable")
        return both.take(numbers(order, pa.int64()))

    def _feature_columns(self, f: _Flat, piece: Piece) -> tuple[pa.Table, npt.NDArray[np.int64]]:
        e = self.entry
        x, y, z = f.number("point", e.scale)
        sigma = None
        if "sigma" in f.plan.number:
            (sigma,) = f.number("sigma", e.scale)
            f.ok &= sigma >= 0
        f.nonempty("feature_id")
        idx = np.flatnonzero(f.ok)
        n = idx.size
        if f.has("part_id"):  # an empty part id is no part id
            part = f.text("part_id", idx, empty_is_null=True)
        else:
            part = pa.nulls(n, pa.string())
        if sigma is not None:
            sig = arrow(sigma[idx])
        elif e.sigma_value is None:
            sig = pa.nulls(n, pa.float64())
        else:
            sig = arrow(np.full(n, e.sigma_value))
        cols = [
            arrow(piece[3][idx]),
            arrow(f.stamp[idx]),
            part,
            f.text("feature_id", idx),
            arrow(x[idx]),
            arrow(y[idx]),
            arrow(z[idx]),
            sig,
            arrow(np.full(n, e.in_world)),
            f.text("sensor_id", idx) if f.has("sensor_id") else repeat_str(self.topic, n),
            repeat_str(self.topic, n),
        ]
        return pa.Table.from_arrays(cols, schema=MAPPED_FEATURES), idx

    def _pose_columns(self, f: _Flat, piece: Piece) -> tuple[pa.Table, npt.NDArray[np.int64]]:
        e = self.entry
        x, y, z = f.number("position", e.scale)
        q = None
        if "orientation" in f.plan.number:
            qx, qy, qz, qw = f.number("orientation")
            with np.errstate(invalid="ignore", over="ignore", divide="ignore"):
                norm = np.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
                f.ok &= norm >= 1e-9  # a zero quaternion is lost, with its reason, one by one
                q = [c / norm for c in (qw, qx, qy, qz)]
        idx = np.flatnonzero(f.ok)
        n = idx.size
        quat = (
            [arrow(c[idx]) for c in q]
            if q is not None
            else [arrow(np.full(n, v)) for v in (1.0, 0.0, 0.0, 0.0)]
        )
        cols = [
            arrow(piece[3][idx]),
            arrow(f.stamp[idx]),
            repeat_str(e.frame or wk.BASE_FRAME, n),
            arrow(x[idx]),
            arrow(y[idx]),
            arrow(z[idx]),
            *quat,
            repeat_str(self.topic, n),
        ]
        return pa.Table.from_arrays(cols, schema=SCHEMAS[Role.TCP_POSE]), idx

    def _stamp(self, msg: Any, log_time: int) -> int:
        got = self._get.get("time")
        return log_time if got is None else got.read_time_ns(msg)

    def _event(self, msg: Any, log_time: int) -> dict[str, Any]:
        return self._event_of(
            lambda k: self._get[k].read_str(msg), lambda: self._stamp(msg, log_time), log_time
        )

    def _event_of(
        self, text_of: Callable[[str], str], stamp: Callable[[], int] | int, log_time: int
    ) -> dict[str, Any]:
        """One event row from its texts (``text_of(key)``) and stamp (read last, as the
        per-message reader does, so that its reasons come in the same order)."""
        e = self.entry
        if e.pattern is not None:
            text = text_of("text")
            m = e.pattern.search(text)
            if m is None:
                raise MessageFieldError(e.fields["text"], f"{text[:60]!r} does not match pattern")
            values = {k: v for k, v in m.groupdict().items() if v is not None}
        else:
            values = {
                k: text_of(k)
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
            "stamp_ns": stamp if isinstance(stamp, int) else stamp(),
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
