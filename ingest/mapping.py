"""The mapping of a cell's own log onto posetrail's roles (shared/CONTRACT.md, "Mapping a
cell's own log"): ``[frames]``, ``[[channels]]`` and the nominal geometry of
``[programs.<program_id>]``.

This module only *reads and checks* the mapping — every key named, every required key
present, every value of the right kind — and returns frozen records. Message paths are
checked against each log's schemas when the log is opened (:mod:`ingest.mapped`), since
the configuration names topics, not schemas. Errors are :class:`~ingest.errors.MappingError`:
a usage error, raised before anything is read or written.
"""

from __future__ import annotations

import csv
import difflib
import fnmatch
import hashlib
import json
import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final

from .errors import MappingError
from .schema import Role

__all__ = [
    "MAPPED_ROLES",
    "ChannelMap",
    "FeatureDef",
    "Frames",
    "LogMapping",
    "parse_mapping",
]

UNITS: Final = {"m": 1000.0, "mm": 1.0}
DEFAULT_WORLD: Final = "base"
FIXTURE_FIELD: Final = "{fixture_id}"

_COMMON = ("topic", "schema", "role")
_ROLE_KEYS: Final[dict[Role, tuple[str, ...]]] = {
    Role.PART_EVENT: (
        "text",
        "pattern",
        "event",
        "part_id",
        "program_id",
        "fixture_id",
        "job_id",
        "start",
        "end",
        "time",
    ),
    Role.FEATURE: ("feature_id", "part_id", "point", "unit", "frame", "sigma", "time", "sensor_id"),
    Role.TCP_POSE: ("position", "orientation", "unit", "frame", "time"),
}
MAPPED_ROLES: Final = tuple(_ROLE_KEYS)
_FRAMES_KEYS: Final = ("world", "tcp", "fixture")
_FEATURE_DEF_KEYS: Final = ("point", "normal", "sigma_mm")
# The keys of [programs.X] that are nominal geometry; the rest are method settings.
PROGRAM_GEOMETRY_KEYS: Final = ("features", "features_file")
_NORMAL_TOL: Final = 1e-6


@dataclass(frozen=True)
class Frames:
    """``[frames]``: which TF frames are ``{W}``, the TCP and each fixture's ``{O}``."""

    world: str = DEFAULT_WORLD
    tcp: str | None = None
    fixture: str | None = None  # a template: "{fixture_id}" is the part's fixture

    def fixture_frame(self, fixture_id: str) -> str:
        if self.fixture is None:
            return fixture_id
        return self.fixture.replace(FIXTURE_FIELD, fixture_id)


@dataclass(frozen=True)
class ChannelMap:
    """One ``[[channels]]`` entry: which channels it selects and where each field is."""

    index: int
    role: Role
    topic: str | None
    schema: str | None
    fields: Mapping[str, str]  # posetrail field → message path
    pattern: re.Pattern[str] | None = None
    start: tuple[str, ...] = ("start",)
    end: tuple[str, ...] = ("end",)
    scale: float = 1.0  # to mm
    frame: str | None = None
    in_world: bool = True  # measured in frames.world ({W}); else in frames.fixture ({O})
    sigma_value: float | None = None  # a constant sigma, in mm

    @property
    def label(self) -> str:
        sel = " ".join(
            f"{k} {v!r}" for k, v in (("topic", self.topic), ("schema", self.schema)) if v
        )
        return f"channels[{self.index}] ({sel})"

    def matches(self, topic: str, schema_name: str) -> bool:
        if self.topic is not None and not fnmatch.fnmatchcase(topic, self.topic):
            return False
        return self.schema is None or self.schema == schema_name

    def event_kind(self, value: str) -> str | None:
        """``"start"``, ``"end"`` or None for an event value (case-insensitive)."""
        folded = value.strip().casefold()
        if folded in (s.casefold() for s in self.start):
            return "start"
        if folded in (s.casefold() for s in self.end):
            return "end"
        return None


@dataclass(frozen=True)
class FeatureDef:
    """A feature's nominal geometry: a point (and, for a surface point, its normal)."""

    point: tuple[float, float, float]
    normal: tuple[float, float, float] | None = None
    sigma_mm: float | None = None


@dataclass(frozen=True)
class LogMapping:
    """The whole mapping; ``str()`` is a canonical digest (it keys the batch run)."""

    frames: Frames | None = None
    channels: tuple[ChannelMap, ...] = ()
    programs: Mapping[str, Mapping[str, FeatureDef]] = field(default_factory=dict)
    source: str = ""  # canonical JSON of what was configured

    def __str__(self) -> str:
        return f"LogMapping({hashlib.sha256(self.source.encode()).hexdigest()[:16]})"

    def __bool__(self) -> bool:
        return bool(self.frames or self.channels or self.programs)

    def channel_for(self, topic: str, schema_name: str) -> ChannelMap | None:
        """The first entry that selects this channel, if any."""
        for entry in self.channels:
            if entry.matches(topic, schema_name):
                return entry
        return None


# ------------------------------------------------------------------------ checking
def _unknown(where: str, got: Mapping[str, Any], valid: Sequence[str]) -> None:
    for key in got:
        if key not in valid:
            close = difflib.get_close_matches(key, valid, n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            raise MappingError(
                f"{where}: unknown key {key!r}{hint}; valid keys: {', '.join(valid)}"
            )


def _str(where: str, key: str, value: Any) -> str:
    if not isinstance(value, str) or not value:
        raise MappingError(f"{where}: {key} must be a non-empty string, got {value!r}")
    return value


def _vec3(where: str, value: Any) -> tuple[float, float, float]:
    ok = (
        isinstance(value, list | tuple)
        and len(value) == 3
        and all(isinstance(v, int | float) and not isinstance(v, bool) for v in value)
        and all(math.isfinite(float(v)) for v in value)
    )
    if not ok:
        raise MappingError(f"{where}: expected three finite numbers [x, y, z], got {value!r}")
    return (float(value[0]), float(value[1]), float(value[2]))


def _unit_normal(where: str, n: tuple[float, float, float]) -> tuple[float, float, float]:
    norm = math.sqrt(sum(v * v for v in n))
    if norm < _NORMAL_TOL:
        raise MappingError(f"{where}: normal {list(n)} is zero; a surface normal has length 1")
    return (n[0] / norm, n[1] / norm, n[2] / norm)


def _frames(data: Any) -> Frames:
    if not isinstance(data, dict):
        raise MappingError(f"[frames] must be a table, got {data!r}")
    _unknown("[frames]", data, _FRAMES_KEYS)
    values = {k: _str("[frames]", k, v) for k, v in data.items()}
    return Frames(**values)


def _channel(i: int, data: Any, frames: Frames) -> ChannelMap:
    where = f"channels[{i}]"
    if not isinstance(data, dict):
        raise MappingError(f"{where}: each [[channels]] entry must be a table, got {data!r}")
    sel = " ".join(f"{k} {data[k]!r}" for k in ("topic", "schema") if k in data)
    if sel:
        where = f"{where} ({sel})"
    if "role" not in data:
        raise MappingError(
            f"{where}: missing key 'role'; one of {', '.join(r.value for r in MAPPED_ROLES)}"
        )
    try:
        role = Role(data["role"])
    except ValueError:
        role = None
    if role not in _ROLE_KEYS:
        raise MappingError(
            f"{where}: role {data['role']!r} cannot be mapped; one of "
            f"{', '.join(r.value for r in MAPPED_ROLES)}"
        )
    assert role is not None
    _unknown(where, data, (*_COMMON, *_ROLE_KEYS[role]))
    topic = _str(where, "topic", data["topic"]) if "topic" in data else None
    schema = _str(where, "schema", data["schema"]) if "schema" in data else None
    if topic is None and schema is None:
        raise MappingError(f"{where}: needs 'topic' (exact or a glob) or 'schema', or both")
    path_keys = [
        k for k in _ROLE_KEYS[role] if k not in ("pattern", "start", "end", "unit", "frame")
    ]
    fields: dict[str, str] = {}
    for key in path_keys:
        if key in data and not (key == "sigma" and not isinstance(data[key], str)):
            fields[key] = _str(where, key, data[key])
    kwargs: dict[str, Any] = {}
    if role is Role.PART_EVENT:
        kwargs.update(_event_keys(where, data, fields))
    else:
        need = ("feature_id", "point") if role is Role.FEATURE else ("position",)
        for key in need:
            if key not in fields:
                raise MappingError(f"{where}: missing key {key!r} (a message path)")
        if "unit" not in data:
            raise MappingError(
                f'{where}: missing key \'unit\': "m" or "mm", the unit of every length read'
            )
        if data["unit"] not in UNITS:
            raise MappingError(f'{where}: unit {data["unit"]!r} is not "m" or "mm"')
        kwargs["scale"] = UNITS[data["unit"]]
        kwargs["frame"] = _frame_of(where, data, frames, required=role is Role.FEATURE)
        kwargs["in_world"] = kwargs["frame"] == frames.world
        if role is Role.FEATURE and "sigma" in data and "sigma" not in fields:
            sigma = data["sigma"]
            if isinstance(sigma, bool) or not isinstance(sigma, int | float) or not sigma >= 0:
                raise MappingError(
                    f"{where}: sigma must be a message path or a number >= 0, got {sigma!r}"
                )
            kwargs["sigma_value"] = float(sigma) * kwargs["scale"]
    return ChannelMap(index=i, role=role, topic=topic, schema=schema, fields=fields, **kwargs)


def _frame_of(where: str, data: Mapping[str, Any], frames: Frames, *, required: bool) -> str:
    allowed = [frames.world] + ([frames.fixture] if frames.fixture else [])
    if "frame" not in data:
        if not required:
            return frames.world
        raise MappingError(
            f"{where}: missing key 'frame': {' or '.join(repr(a) for a in allowed)} "
            "(frames.world is {W}; frames.fixture as written is the ideal frame {O})"
        )
    frame = _str(where, "frame", data["frame"])
    if frame not in allowed:
        raise MappingError(
            f"{where}: frame {frame!r} is neither frames.world {frames.world!r}"
            + (f" nor frames.fixture {frames.fixture!r}" if frames.fixture else "")
            + (
                " (set [frames] fixture to measure in the fixture frame)"
                if not frames.fixture
                else ""
            )
        )
    return frame


def _event_keys(where: str, data: Mapping[str, Any], fields: Mapping[str, str]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    if "text" in fields:
        if "pattern" not in data:
            raise MappingError(f"{where}: 'text' needs a 'pattern' with named groups")
        try:
            pattern = re.compile(_str(where, "pattern", data["pattern"]))
        except re.error as exc:
            raise MappingError(
                f"{where}: pattern is not a valid regular expression: {exc}"
            ) from exc
        groups = set(pattern.groupindex)
        missing = [g for g in ("event", "part_id") if g not in groups]
        if missing:
            raise MappingError(
                f"{where}: pattern needs the named group(s) {', '.join(missing)} "
                "(e.g. (?P<event>START|END)); it has: "
                f"{', '.join(sorted(groups)) or 'none'}"
            )
        both = [
            k for k in ("event", "part_id", "program_id", "fixture_id", "job_id") if k in fields
        ]
        if both:
            raise MappingError(
                f"{where}: 'text' with 'pattern' takes the fields from the pattern's groups; "
                f"remove {', '.join(both)}"
            )
        out["pattern"] = pattern
    else:
        if "pattern" in data:
            raise MappingError(f"{where}: 'pattern' needs 'text', the string field it parses")
        for key in ("event", "part_id"):
            if key not in fields:
                raise MappingError(
                    f"{where}: missing key {key!r} (a message path); or give 'text' and 'pattern'"
                )
    for key in ("start", "end"):
        if key in data:
            values = data[key]
            if isinstance(values, str):
                values = [values]
            if (
                not isinstance(values, list)
                or not values
                or not all(isinstance(v, str) and v for v in values)
            ):
                raise MappingError(f"{where}: {key} must be a list of strings, got {data[key]!r}")
            out[key] = tuple(values)
    return out


def _feature_defs(program: str, data: Mapping[str, Any], base_dir: Path) -> dict[str, FeatureDef]:
    where = f"[programs.{json.dumps(program)}]"
    defs: dict[str, FeatureDef] = {}
    if "features_file" in data:
        defs.update(
            _features_file(where, _str(where, "features_file", data["features_file"]), base_dir)
        )
    inline = data.get("features", {})
    if not isinstance(inline, dict):
        raise MappingError(f"{where}: features must be a table of feature ids, got {inline!r}")
    for fid, spec in inline.items():
        w = f"{where} features.{fid}"
        if not isinstance(spec, dict):
            raise MappingError(f"{w}: expected {{ point = [x, y, z] }}, got {spec!r}")
        _unknown(w, spec, _FEATURE_DEF_KEYS)
        if "point" not in spec:
            raise MappingError(f"{w}: missing key 'point' (workpiece frame, mm)")
        normal = _unit_normal(w, _vec3(w, spec["normal"])) if "normal" in spec else None
        sigma = spec.get("sigma_mm")
        if sigma is not None and (
            isinstance(sigma, bool) or not isinstance(sigma, int | float) or not sigma >= 0
        ):
            raise MappingError(f"{w}: sigma_mm must be a number >= 0, got {sigma!r}")
        defs[str(fid)] = FeatureDef(
            _vec3(w, spec["point"]), normal, None if sigma is None else float(sigma)
        )
    return defs


def _features_file(where: str, name: str, base_dir: Path) -> dict[str, FeatureDef]:
    path = Path(name) if Path(name).is_absolute() else base_dir / name
    try:
        text = path.read_text(encoding="utf-8-sig")
    except OSError as exc:
        raise MappingError(f"{where}: features_file {str(path)!r}: {exc.strerror or exc}") from exc
    rows = [r for r in csv.reader(text.splitlines()) if r and not r[0].lstrip().startswith("#")]
    if not rows:
        raise MappingError(
            f"{path}: empty; expected feature_id,x_mm,y_mm,z_mm[,nx,ny,nz][,sigma_mm]"
        )
    header = [h.strip() for h in rows[0]]
    allowed = ("feature_id", "x_mm", "y_mm", "z_mm", "nx", "ny", "nz", "sigma_mm")
    _unknown(f"{path}: header", dict.fromkeys(header), allowed)
    for need in ("feature_id", "x_mm", "y_mm", "z_mm"):
        if need not in header:
            raise MappingError(f"{path}: header lacks {need!r}; it has {', '.join(header)}")
    has_normal = [k in header for k in ("nx", "ny", "nz")]
    if any(has_normal) and not all(has_normal):
        raise MappingError(f"{path}: header has some of nx, ny, nz; a normal needs all three")
    col = {h: i for i, h in enumerate(header)}
    defs: dict[str, FeatureDef] = {}
    for lineno, row in enumerate(rows[1:], start=2):
        w = f"{path}:{lineno}"
        if len(row) != len(header):
            raise MappingError(f"{w}: {len(row)} values, the header has {len(header)}")

        def num(key: str, w: str = w, row: list[str] = row) -> float:
            raw = row[col[key]].strip()
            try:
                value = float(raw)
            except ValueError:
                raise MappingError(f"{w}: {key} {raw!r} is not a number") from None
            if not math.isfinite(value):
                raise MappingError(f"{w}: {key} {raw!r} is not finite")
            return value

        fid = row[col["feature_id"]].strip()
        if not fid:
            raise MappingError(f"{w}: empty feature_id")
        if fid in defs:
            raise MappingError(f"{w}: feature {fid!r} defined twice")
        normal = None
        if all(has_normal) and any(row[col[k]].strip() for k in ("nx", "ny", "nz")):
            normal = _unit_normal(w, (num("nx"), num("ny"), num("nz")))
        sigma = None
        if "sigma_mm" in col and row[col["sigma_mm"]].strip():
            sigma = num("sigma_mm")
            if sigma < 0:
                raise MappingError(f"{w}: sigma_mm {sigma} is negative")
        defs[fid] = FeatureDef((num("x_mm"), num("y_mm"), num("z_mm")), normal, sigma)
    return defs


def parse_mapping(data: Mapping[str, Any], base_dir: Path) -> LogMapping:
    """The mapping of a parsed configuration file (``tomllib`` output).

    ``base_dir`` is the configuration file's folder: relative ``features_file`` paths
    are relative to it. Only the ``frames``, ``channels`` and the geometry keys of
    ``programs`` are read here; the rest of the file is ``correct``'s.
    """
    frames = _frames(data["frames"]) if "frames" in data else None
    effective = frames or Frames()
    raw_channels = data.get("channels", [])
    if not isinstance(raw_channels, list):
        raise MappingError("channels must be an array of tables: write [[channels]]")
    channels = tuple(_channel(i, c, effective) for i, c in enumerate(raw_channels))
    programs: dict[str, dict[str, FeatureDef]] = {}
    raw_programs = data.get("programs", {})
    if isinstance(raw_programs, dict):
        for pid, settings in raw_programs.items():
            if isinstance(settings, dict) and any(k in settings for k in PROGRAM_GEOMETRY_KEYS):
                programs[str(pid)] = _feature_defs(str(pid), settings, base_dir)
    source = json.dumps(
        {
            "frames": data.get("frames"),
            "channels": raw_channels,
            "programs": {
                p: {k: _plain(v) for k, v in sorted(d.items())} for p, d in sorted(programs.items())
            },
        },
        sort_keys=True,
        default=str,
    )
    return LogMapping(frames, channels, programs, source)


def _plain(d: FeatureDef) -> list[Any]:
    return [list(d.point), list(d.normal) if d.normal else None, d.sigma_mm]
