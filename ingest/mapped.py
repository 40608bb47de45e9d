"""Mapped channels: a cell's own messages decoded through ``[[channels]]``, then resolved
into canonical rows with the TF tree and the programs' nominal geometry.

Two steps, because a message alone does not say everything a canonical row needs:

1. :class:`MappedDecoder` reads each message of one mapped channel through its message
   paths (part events, feature measurements, TCP poses). Lengths are scaled to mm; a
   feature keeps the frame it was measured in and, without a ``part_id`` path, no part.
2. :class:`Resolver` runs once per segment (``ingest.reader.LogReader``): it gives each
   feature its part (the part whose window holds its ``log_time``), its nominal point
   from ``[programs.<program_id>]`` and its coordinates in ``{O}`` (``p_O = T_W_O⁻¹ p_W``
   for points measured in ``frames.world``); computes the TCP poses ``world → tcp`` from
   the TF tree at the contract's sample times; and replaces the raw TF rows by one
   ``T_W_O`` row per part (parent ``base``, child the part's fixture id, at its start),
   which ``correct`` reads as it reads any calibration. Every row that cannot be resolved
   is lost with its reason, per topic.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import pyarrow as pa
import pyarrow.compute as pc
from mcap.reader import make_reader

from . import wellknown as wk
from .decode import Piece, parser_for
from .errors import MappingError, MessageFieldError, MessagePathError, SchemaTreeError, TfError
from .mapping import ChannelMap, LogMapping
from .msgpath import Getter, Kind, as_float, check_path, compile_path, schema_tree
from .schema import SCHEMAS, Role
from .tf import STATIC_TOPIC_SUFFIX, TfTree

__all__ = ["MAPPED_FEATURES", "MappedDecoder", "Resolver"]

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
                    lost[f"undecodable payload ({type(exc).__name__})"] += 1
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


# --------------------------------------------------------------------------- resolution
_LINK = ("parent_frame", "child_frame")


def _np(table: pa.Table, name: str) -> npt.NDArray[Any]:
    return np.asarray(table.column(name).to_numpy(zero_copy_only=False))


def _rotate_inverse(q: F64, v: F64) -> F64:
    """``R(q)ᵀ · v`` row-wise for unit quaternions ``q`` (n, 4) wxyz and vectors (n, 3)."""
    w, u = q[:, :1], -q[:, 1:]
    t = 2.0 * np.cross(u, v)
    out: F64 = v + w * t + np.cross(u, t)
    return out


@dataclass
class Resolver:
    """Resolves one log's mapped rows, segment by segment (see the module docstring)."""

    mapping: LogMapping
    problems: list[str] = field(default_factory=list)
    _static: pa.Table | None = None
    _carry: pa.Table | None = None
    _parts: dict[str, tuple[str, str, str]] = field(default_factory=dict)  # job, program, fixture
    _said: set[str] = field(default_factory=set)

    @property
    def uses_tf(self) -> bool:
        return self.mapping.frames is not None

    def _problem(self, text: str) -> None:
        if text not in self._said:
            self._said.add(text)
            self.problems.append(text)

    # -------------------------------------------------------------- the TF tree
    def _tree(self, tf: pa.Table, ahead: pa.Table | None) -> TfTree:
        pieces = [t for t in (self._static, self._carry, tf, ahead) if t is not None]
        rows = pa.concat_tables(pieces) if pieces else SCHEMAS[Role.TRANSFORM].empty_table()
        topics = _np(tf, "topic").astype(str) if tf.num_rows else np.empty(0, str)
        is_static = np.char.endswith(topics, STATIC_TOPIC_SUFFIX)
        if is_static.any():
            new = tf.filter(pa.array(is_static))
            self._static = new if self._static is None else pa.concat_tables([self._static, new])
        dynamic = tf.filter(pa.array(~is_static)) if tf.num_rows else tf
        if dynamic.num_rows:
            key = pc.binary_join_element_wise(
                dynamic.column("parent_frame"), dynamic.column("child_frame"), "\x00"
            )
            codes = np.asarray(pc.dictionary_encode(key).combine_chunks().indices)
            order = np.argsort(_np(dynamic, "log_time_ns"), kind="stable")
            last = np.zeros(int(codes.max()) + 1, np.int64)
            last[codes[order]] = order  # the latest row of every link wins
            self._carry = dynamic.take(pa.array(last))
        return TfTree.from_table(rows)

    def _poses(
        self, tree: TfTree, target: str, t_ns: npt.NDArray[np.int64]
    ) -> tuple[npt.NDArray[np.bool_], F64, F64] | None:
        world = (self.mapping.frames or _DEFAULT_FRAMES).world
        try:
            got = tree.lookup(world, target, t_ns)
        except TfError as exc:
            self._problem(str(exc))
            return None
        return got.valid, got.xyz_mm, got.quat_wxyz

    # -------------------------------------------------------------- one segment
    def resolve(
        self,
        out: dict[Role, pa.Table],
        mapped: pa.Table,
        *,
        lo: int | None,
        cut: int | None,
        ahead_tf: pa.Table | None = None,
    ) -> Counter[tuple[str, str]]:
        """Replace ``out``'s rows by resolved ones in place; the lost rows by (topic, reason)."""
        lost: Counter[tuple[str, str]] = Counter()
        frames = self.mapping.frames or _DEFAULT_FRAMES
        events = out[Role.PART_EVENT]
        starts = _starts(events)
        for pid, job, prog, fix in zip(
            starts["part_id"],
            starts["job_id"],
            starts["program_id"],
            starts["fixture_id"],
            strict=True,
        ):
            self._parts[pid] = (job, prog, fix)
        need_tf = self.uses_tf or bool(mapped.num_rows and np.any(_np(mapped, "in_world")))
        tree = self._tree(out[Role.TRANSFORM], ahead_tf) if need_tf else None
        t_w_o: dict[str, tuple[F64, F64] | None] = {}
        if tree is not None:
            t_w_o = self._fixtures(tree, starts, frames)
            if self.uses_tf:
                out[Role.TRANSFORM] = _calibration_rows(starts, t_w_o)
                if frames.tcp is not None:
                    out[Role.TCP_POSE] = self._tcp(tree, frames, lo, cut)
        if mapped.num_rows:
            rows = self._features(mapped, events, starts, t_w_o, lost)
            if rows.num_rows:
                out[Role.FEATURE] = pa.concat_tables([out[Role.FEATURE], rows]).sort_by(
                    "log_time_ns"
                )
        return lost

    def _fixtures(
        self, tree: TfTree, starts: Mapping[str, npt.NDArray[Any]], frames: Any
    ) -> dict[str, tuple[F64, F64] | None]:
        """T_W_O (xyz, quat) per part start index key ``part_id@t``; None when unknown."""
        out: dict[str, tuple[F64, F64] | None] = {}
        fixtures = starts["fixture_id"]
        for fixture in sorted(set(fixtures.tolist())):
            sel = np.flatnonzero(fixtures == fixture)
            frame = frames.fixture_frame(fixture) if fixture or frames.fixture is None else ""
            names = (
                [frame] if self.mapping.frames and frames.fixture else [fixture, wk.WORKPIECE_FRAME]
            )
            got = None
            for name in names:
                if name and name in tree.frames:
                    got = self._poses(tree, name, starts["t"][sel])
                    break
            if got is None:
                if self.mapping.frames is not None:
                    self._problem(
                        f"fixture frame {frame or fixture!r} is not in the TF tree: its parts are"
                        " corrected with identity"
                    )
                for i in sel:
                    out[_key(starts, int(i))] = None
                continue
            valid, xyz, quat = got
            for j, i in enumerate(sel):
                out[_key(starts, int(i))] = (xyz[j], quat[j]) if valid[j] else None
        return out

    def _tcp(self, tree: TfTree, frames: Any, lo: int | None, cut: int | None) -> pa.Table:
        empty = SCHEMAS[Role.TCP_POSE].empty_table()
        try:
            t = tree.sample_times(frames.world, frames.tcp)
        except TfError as exc:
            self._problem(f"TCP {frames.world} → {frames.tcp}: {exc}")
            return empty
        keep = np.ones(t.size, bool)
        if lo is not None:
            keep &= t >= lo
        if cut is not None:
            keep &= t < cut
        t = t[keep]
        got = self._poses(tree, frames.tcp, t)
        if got is None or t.size == 0:
            return empty
        valid, xyz, quat = got
        t, xyz, quat = t[valid], xyz[valid], quat[valid]
        n = t.size
        topic = f"tf:{frames.world}->{frames.tcp}"
        cols = {
            "log_time_ns": t,
            "stamp_ns": t,
            "frame_id": pa.array([frames.world] * n, pa.string()),
            "x_mm": xyz[:, 0],
            "y_mm": xyz[:, 1],
            "z_mm": xyz[:, 2],
            "qw": quat[:, 0],
            "qx": quat[:, 1],
            "qy": quat[:, 2],
            "qz": quat[:, 3],
            "topic": pa.array([topic] * n, pa.string()),
        }
        return pa.table(cols, schema=SCHEMAS[Role.TCP_POSE])

    def _features(
        self,
        mapped: pa.Table,
        events: pa.Table,
        starts: Mapping[str, npt.NDArray[Any]],
        t_w_o: Mapping[str, tuple[F64, F64] | None],
        lost: Counter[tuple[str, str]],
    ) -> pa.Table:
        t = _np(mapped, "log_time_ns")
        topic = _np(mapped, "topic").astype(object)
        part = np.asarray(mapped.column("part_id").to_pylist(), dtype=object)
        # A feature without a part id belongs to the part whose window holds its log_time.
        window_part, window_start = _windows(events, t)
        missing = np.array([p is None for p in part], bool)
        part[missing] = window_part[missing]
        keep = np.ones(t.size, bool)
        nominal = np.full((t.size, 3), np.nan)
        sigma = np.asarray(mapped.column("sigma_mm").to_pylist(), dtype=object)
        meas = np.column_stack([_np(mapped, k) for k in ("x_mm", "y_mm", "z_mm")])
        fid = _np(mapped, "feature_id").astype(object)
        in_world = _np(mapped, "in_world").astype(bool)
        start_of = {}
        for i in range(starts["t"].size):
            start_of[starts["part_id"][i]] = _key(starts, i)
        for i in range(t.size):  # per feature: a handful per part, never the high-rate path
            p = part[i]
            if p is None:
                lost[(topic[i], "feature outside every part's window (no part_id path)")] += 1
                keep[i] = False
                continue
            info = self._parts.get(p)
            if info is None:
                lost[(topic[i], "feature measured for a part that never started")] += 1
                keep[i] = False
                continue
            program = info[1]
            defs = self.mapping.programs.get(program)
            if defs is None:
                lost[
                    (
                        topic[i],
                        f"program {program!r} has no feature definitions"
                        f" ([programs.{program!r}] features or features_file)",
                    )
                ] += 1
                keep[i] = False
                continue
            d = defs.get(fid[i])
            if d is None:
                lost[(topic[i], f"feature {fid[i]!r} is not defined for program {program!r}")] += 1
                keep[i] = False
                continue
            nominal[i] = d.point
            if sigma[i] is None:
                sigma[i] = d.sigma_mm if d.sigma_mm is not None else 0.0
            if in_world[i]:
                pose = t_w_o.get(start_of.get(p, ""))
                if pose is not None:
                    xyz, quat = pose
                    meas[i] = _rotate_inverse(quat[None, :], (meas[i] - xyz)[None, :])[0]
        del window_start
        k = np.flatnonzero(keep)
        cols = {
            "log_time_ns": t[k],
            "stamp_ns": _np(mapped, "stamp_ns")[k],
            "part_id": pa.array(part[k].tolist(), pa.string()),
            "feature_id": pa.array(fid[k].tolist(), pa.string()),
            "nominal_x_mm": nominal[k, 0],
            "nominal_y_mm": nominal[k, 1],
            "nominal_z_mm": nominal[k, 2],
            "measured_x_mm": meas[k, 0],
            "measured_y_mm": meas[k, 1],
            "measured_z_mm": meas[k, 2],
            "sigma_mm": np.asarray(sigma[k].tolist(), np.float64),
            "sensor_id": pa.array(_np(mapped, "sensor_id").astype(object)[k].tolist(), pa.string()),
            "topic": pa.array(topic[k].tolist(), pa.string()),
        }
        return pa.table(cols, schema=SCHEMAS[Role.FEATURE])


@dataclass(frozen=True)
class _Frames:
    world: str = wk.BASE_FRAME
    tcp: str | None = None
    fixture: str | None = None

    def fixture_frame(self, fixture_id: str) -> str:
        return fixture_id


_DEFAULT_FRAMES = _Frames()


def _key(starts: Mapping[str, npt.NDArray[Any]], i: int) -> str:
    return f"{starts['part_id'][i]}@{int(starts['t'][i])}"


def _starts(events: pa.Table) -> dict[str, npt.NDArray[Any]]:
    is_start = np.asarray(
        pc.equal(events.column("event"), wk.EVENT_START).to_numpy(zero_copy_only=False), bool
    )
    sel = events.filter(pa.array(is_start)) if events.num_rows else events
    return {
        "t": _np(sel, "log_time_ns").astype(np.int64),
        **{
            k: _np(sel, k).astype(object) for k in ("part_id", "job_id", "program_id", "fixture_id")
        },
    }


def _windows(
    events: pa.Table, t: npt.NDArray[np.int64]
) -> tuple[npt.NDArray[Any], npt.NDArray[np.int64]]:
    """The part whose window [start, end] holds each time (None outside every window)."""
    n = t.size
    part = np.full(n, None, dtype=object)
    start = np.full(n, -1, np.int64)
    if events.num_rows == 0 or n == 0:
        return part, start
    ev = events.sort_by("log_time_ns")
    et = _np(ev, "log_time_ns").astype(np.int64)
    kind = _np(ev, "event").astype(object)
    pid = _np(ev, "part_id").astype(object)
    # the latest event at or before t: inside a window when it is that part's start, or
    # its end exactly at t
    j = np.searchsorted(et, t, side="right") - 1
    ok = j >= 0
    jj = np.where(ok, j, 0)
    inside = ok & ((kind[jj] == wk.EVENT_START) | ((kind[jj] == wk.EVENT_END) & (et[jj] == t)))
    part[inside] = pid[jj][inside]
    start[inside] = et[jj][inside]
    return part, start


def _calibration_rows(
    starts: Mapping[str, npt.NDArray[Any]], t_w_o: Mapping[str, tuple[F64, F64] | None]
) -> pa.Table:
    """One ``T_W_O`` row per part start whose fixture frame is known, as ``correct`` reads."""
    keys = [_key(starts, i) for i in range(starts["t"].size)]
    have = [i for i, k in enumerate(keys) if t_w_o.get(k) is not None]
    xyz = np.array([t_w_o[keys[i]][0] for i in have], np.float64).reshape(-1, 3)  # type: ignore[index]
    quat = np.array([t_w_o[keys[i]][1] for i in have], np.float64).reshape(-1, 4)  # type: ignore[index]
    t = starts["t"][have] if have else np.empty(0, np.int64)
    n = len(have)
    cols = {
        "log_time_ns": t,
        "stamp_ns": t,
        "parent_frame": pa.array([wk.BASE_FRAME] * n, pa.string()),
        "child_frame": pa.array([starts["fixture_id"][i] for i in have], pa.string()),
        "x_mm": xyz[:, 0],
        "y_mm": xyz[:, 1],
        "z_mm": xyz[:, 2],
        "qw": quat[:, 0],
        "qx": quat[:, 1],
        "qy": quat[:, 2],
        "qz": quat[:, 3],
        "topic": pa.array(["tf:fixture"] * n, pa.string()),
    }
    return pa.table(cols, schema=SCHEMAS[Role.TRANSFORM])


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
