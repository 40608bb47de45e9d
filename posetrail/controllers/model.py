"""The robot program model: waypoints, programs, identifiers and the annotations they share.

Every controller language (``rapid``, ``krl``, ``csv``) reads into and writes from
these types; the nominal programs read from controller files become the
``robot_programs/`` dataset through :func:`programs_table`.

Conventions (README "Exporting programs" has the user-facing version):

- Positions are millimetres, orientations unit quaternions scalar first (``w, x, y, z``),
  as in posetrail.
- Motions: ``ptp``/``lin``/``circ``. A circular move has a via (auxiliary) point and an
  end point, and becomes *two* ``circ`` waypoints, via first. On export, a run of
  consecutive ``circ`` waypoints is paired (via, end), (via, end), ...; an unpaired last
  ``circ`` waypoint (a circ with no via point, e.g. the simulator's rounded corner) is
  written as a linear move to it — the chord, which is also how posetrail's path
  comparison treats it — annotated ``motion="circ"`` so that a re-import restores the
  waypoint as it was.
- What a controller statement cannot hold travels in a trailing comment
  ``posetrail: key=value ...`` (values are JSON literals).
- Only straight-line sequences of motions are understood; control flow, joint targets,
  relative and spline motions raise :class:`ProgramFileError` with the file and line
  rather than importing a program that would run differently.
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Final, NoReturn

import numpy as np
import numpy.typing as npt
import pyarrow as pa

from ingest.schema import PROGRAMS, Role
from posetrail.errors import UsageError

F64 = npt.NDArray[np.float64]
Fail = Callable[[str], NoReturn]


FORMAT_RAPID: Final = "rapid"
FORMAT_KRL: Final = "krl"
MOTION_PTP: Final = "ptp"
MOTION_LIN: Final = "lin"
MOTION_CIRC: Final = "circ"
MOTIONS: Final = (MOTION_PTP, MOTION_LIN, MOTION_CIRC)

RAPID_MAX_IDENT: Final = 32
KRL_MAX_IDENT: Final = 24
RAPID_EXTAX_UNUSED: Final = 9e9

# Digits written: 1e-10 mm, 1e-12 per quaternion component, 1e-10 degrees.
POS_DECIMALS: Final = 10
QUAT_DECIMALS: Final = 12
ANGLE_DECIMALS: Final = 10
VALUE_DECIMALS: Final = 9

_ANNOTATION = "posetrail:"
_ROBTARGET_SHAPE = "[[x,y,z],[q1,q2,q3,q4],[cf1,cf4,cf6,cfx],[eax_a,...,eax_f]]"
_QUAT_NORM_TOL = 1e-2  # hand-edited files round quaternions; more than this is a typo
_LOCK_EPS = 1e-12  # |B| within ~1.4e-12 rad of 90°: A and C share one degree of freedom


_NUM = r"[+-]?(?:\d+(?:\.\d*)?|\.\d+)(?:[eE][+-]?\d+)?"
_NUM_RE = re.compile(rf"^{_NUM}$")
_IDENT_RE = re.compile(r"^[A-Za-z][A-Za-z0-9_]*$")


class ProgramFileError(UsageError):
    """A robot program file the user supplied cannot be imported (exit code 2).

    The message names the file and the line: ``PRG.mod:12: robtarget 'p9' is not
    declared``. It is a usage error, like a malformed configuration file: nothing has
    been processed yet and the fix is in the user's input, not in a log.
    """

    def __init__(self, source: str, line: int | None, reason: str) -> None:
        self.source = source
        self.line = line
        self.reason = reason
        where = f"{source}:{line}" if line is not None else source
        super().__init__(f"{where}: {reason}")


def _failer(source: str, line: int | None) -> Fail:
    def fail(reason: str) -> NoReturn:
        raise ProgramFileError(source, line, reason)

    return fail


@dataclass(frozen=True)
class Waypoint:
    """One target of a program, as a controller file holds it.

    ``conf``/``extax`` are RAPID's ``[cf1, cf4, cf6, cfx]`` and ``[eax_a .. eax_f]``;
    ``kuka_s``/``kuka_t``/``kuka_e`` KRL's Status, Turn and ``E1 .. E6``. ``None``
    where the program did not come from that controller's file.
    """

    x_mm: float
    y_mm: float
    z_mm: float
    quat_wxyz: tuple[float, float, float, float]
    motion: str
    speed_mm_s: float = 0.0
    laser_power_w: float = 0.0
    name: str = ""
    conf: tuple[int, int, int, int] | None = None
    extax: tuple[float, float, float, float, float, float] | None = None
    kuka_s: int | None = None
    kuka_t: int | None = None
    kuka_e: tuple[float, ...] | None = None
    line: int = 0


@dataclass(frozen=True)
class RobotProgram:
    """A nominal program read from a controller file (workpiece coordinates)."""

    program_id: str
    fmt: str
    source: str
    waypoints: tuple[Waypoint, ...]
    aliases: tuple[str, ...] = ()  # other names it may be matched by (PROC, module)
    annotated: bool = False  # program_id came from a posetrail: annotation
    source_sha256: str = ""


def _quat_tuple(q: npt.ArrayLike) -> tuple[float, float, float, float]:
    a = np.asarray(q, dtype=np.float64)
    return (float(a[0]), float(a[1]), float(a[2]), float(a[3]))


# ----------------------------------------------------------------------- identifiers


def is_identifier(text: str, max_len: int = KRL_MAX_IDENT) -> bool:
    """A name both RAPID and KRL accept (letter first, letters, digits, ``_``)."""
    return len(text) <= max_len and _IDENT_RE.match(text) is not None


def make_identifier(text: str, max_len: int = KRL_MAX_IDENT) -> str:
    """A valid RAPID/KRL identifier from untrusted text (the tail is kept: serials
    differ at the end)."""
    core = re.sub(r"[^A-Za-z0-9]+", "_", text).strip("_")
    if not core or not core[0].isalpha():
        core = "P" + core
    if len(core) > max_len:
        core = core[len(core) - max_len :].lstrip("_0123456789")
        core = core if core and core[0].isalpha() else "P" + core[-(max_len - 1) :]
    return core


def _check_identifier(name: str, max_len: int) -> None:
    if not is_identifier(name, max_len):
        raise ValueError(f"not a valid identifier of at most {max_len} characters: {name!r}")


def _fold(name: str) -> str:
    return re.sub(r"[^A-Z0-9]+", "_", name.upper())


# --------------------------------------------------------------------- text helpers


def _num(value: float, decimals: int) -> str:
    if not math.isfinite(value):
        raise ValueError(f"cannot write a non-finite number: {value!r}")
    text = f"{value:.{decimals}f}"
    if float(text) == 0.0:
        text = text.lstrip("-")
    return text


def _annotation_text(items: Mapping[str, Any]) -> str:
    return _ANNOTATION + "".join(
        f" {k}={json.dumps(v, ensure_ascii=True)}" for k, v in items.items()
    )


_ANN_ITEM = re.compile(r'(\w+)=("(?:[^"\\]|\\.)*"|[^\s"]+)')


def _parse_annotation(comment: str) -> dict[str, Any]:
    text = comment.strip()
    if not text.lower().startswith(_ANNOTATION):
        return {}
    out: dict[str, Any] = {}
    for key, raw in _ANN_ITEM.findall(text[len(_ANNOTATION) :]):
        try:
            out[key] = json.loads(raw)
        except json.JSONDecodeError:
            continue
    return out


def _split_top(text: str, sep: str) -> list[str]:
    """Split at ``sep`` outside brackets and strings."""
    parts: list[str] = []
    depth = 0
    in_str = False
    cur: list[str] = []
    for ch in text:
        if ch == '"':
            in_str = not in_str
        elif not in_str:
            if ch in "[({":
                depth += 1
            elif ch in "])}":
                depth -= 1
            elif ch == sep and depth == 0:
                parts.append("".join(cur))
                cur = []
                continue
        cur.append(ch)
    parts.append("".join(cur))
    return [p.strip() for p in parts]


def _float_or_none(value: Any) -> float | None:
    if isinstance(value, bool) or not isinstance(value, int | float):
        return None
    return float(value)


def comment_lines(lines: Iterable[str], prefix: str) -> list[str]:
    """Header lines as comments; untrusted text never leaves its comment line."""
    out = []
    for line in lines:
        safe = "".join(ch if ch.isprintable() and ch.isascii() else "?" for ch in line)
        out.append(f"{prefix} {safe}".rstrip())
    return out


def _shape_ok(value: Any, lengths: Sequence[int]) -> bool:
    return (
        isinstance(value, list)
        and len(value) == len(lengths)
        and all(
            isinstance(v, list) and len(v) == n and all(isinstance(e, float) for e in v)
            for v, n in zip(value, lengths, strict=True)
        )
    )


def _unit_quat(q: Sequence[float], fail: Fail) -> tuple[float, float, float, float]:
    arr = np.asarray(q, dtype=np.float64)
    norm = float(np.linalg.norm(arr))
    if not abs(norm - 1.0) <= _QUAT_NORM_TOL:
        fail(f"orientation {list(q)} is not a unit quaternion (norm {norm:.6g})")
    arr = arr / norm
    return _quat_tuple(-arr if arr[0] < 0.0 else arr)


def _int_list(values: Sequence[float], what: str, fail: Fail) -> list[int]:
    out = []
    for v in values:
        if v != int(v):
            fail(f"{what} must be integers, got {list(values)}")
        out.append(int(v))
    return out


def _circ_pairs(waypoints: Sequence[Waypoint]) -> Iterator[tuple[str, list[int]]]:
    """Statements of a waypoint list: ("ptp"|"lin"|"circ"|"chord", [indices])."""
    i = 0
    n = len(waypoints)
    while i < n:
        wp = waypoints[i]
        if wp.motion == MOTION_CIRC:
            if i + 1 < n and waypoints[i + 1].motion == MOTION_CIRC:
                yield MOTION_CIRC, [i, i + 1]
                i += 2
                continue
            yield "chord", [i]
        elif wp.motion == MOTION_PTP:
            yield MOTION_PTP, [i]
        else:
            yield MOTION_LIN, [i]
        i += 1


# ---------------------------------------------------------------- canonical tables

ROBOT_PROGRAMS_DATASET: Final = "robot_programs"
_PROVENANCE: Final = ("source_file", "source_sha256", "posetrail_version", "config_hash")

# The nominal programs read from controller files: the canonical PROGRAMS columns
# (log_time_ns = 0: valid for every part) plus what only the controller file holds.
# Stored as the `robot_programs/` dataset, where export finds conf / S / T again.
ROBOT_PROGRAMS = pa.schema(
    [
        *PROGRAMS,
        pa.field("program_format", pa.string(), nullable=False),
        pa.field("program_file", pa.string(), nullable=False),
        pa.field("program_file_sha256", pa.string(), nullable=False),
        pa.field("program_aliases", pa.list_(pa.string()), nullable=False),
        pa.field("target_name", pa.string(), nullable=False),
        pa.field("source_line", pa.int64(), nullable=False),
        *(pa.field(n, pa.int64(), nullable=True) for n in ("cf1", "cf4", "cf6", "cfx")),
        *(pa.field(f"eax_{c}", pa.float64(), nullable=True) for c in "abcdef"),
        pa.field("kuka_s", pa.int64(), nullable=True),
        pa.field("kuka_t", pa.int64(), nullable=True),
        *(pa.field(f"kuka_e{i}", pa.float64(), nullable=True) for i in range(1, 7)),
    ]
)


def programs_table(programs: Sequence[RobotProgram]) -> pa.Table:
    """Rows of :data:`ROBOT_PROGRAMS` (a superset of the canonical PROGRAMS table)."""
    rows: list[dict[str, Any]] = []
    for prog in programs:
        for k, wp in enumerate(prog.waypoints):
            row: dict[str, Any] = {
                "log_time_ns": 0,
                "stamp_ns": 0,
                "program_id": prog.program_id,
                "index": k,
                "x_mm": wp.x_mm,
                "y_mm": wp.y_mm,
                "z_mm": wp.z_mm,
                "qw": wp.quat_wxyz[0],
                "qx": wp.quat_wxyz[1],
                "qy": wp.quat_wxyz[2],
                "qz": wp.quat_wxyz[3],
                "motion": wp.motion,
                "speed_mm_s": wp.speed_mm_s,
                "laser_power_w": wp.laser_power_w,
                "topic": f"file:{prog.source}",
                "program_format": prog.fmt,
                "program_file": prog.source,
                "program_file_sha256": prog.source_sha256,
                "program_aliases": [] if prog.annotated else list(prog.aliases),
                "target_name": wp.name,
                "source_line": wp.line,
                "kuka_s": wp.kuka_s,
                "kuka_t": wp.kuka_t,
            }
            conf: tuple[int | None, ...] = wp.conf or (None,) * 4
            row.update(zip(("cf1", "cf4", "cf6", "cfx"), conf, strict=True))
            extax: tuple[float | None, ...] = wp.extax or (None,) * 6
            row.update(zip((f"eax_{c}" for c in "abcdef"), extax, strict=True))
            kuka_e: list[float | None] = [*(wp.kuka_e or ()), *([None] * 6)]
            for i in range(1, 7):
                row[f"kuka_e{i}"] = kuka_e[i - 1]
            rows.append(row)
    return pa.Table.from_pylist(rows, schema=ROBOT_PROGRAMS)


@dataclass(frozen=True)
class ProgramFiles:
    """Nominal programs read from files, with the digest of the files' contents.

    ``str()`` is the digest: the batch engine hashes ``str()`` of process_log's extra
    options into its run key, so a changed program file reprocesses the logs.
    """

    table: pa.Table
    digest: str

    def __str__(self) -> str:
        return f"program-files:{self.digest}"


def merge_programs(
    tables: Mapping[Role, pa.Table],
    extra: pa.Table | ProgramFiles,
    provenance: Sequence[str] | None = None,
) -> tuple[dict[Role, pa.Table], pa.Table]:
    """Add file programs (:data:`ROBOT_PROGRAMS` rows) to a log's canonical tables.

    A file program is matched to the parts by program id: its id as read, else (for an
    unannotated program) one of its aliases — exactly, else ignoring case and folding
    characters a controller name cannot hold to ``_`` (``PRG_BRACKET_A`` matches the
    part's ``PRG-BRACKET-A``) when exactly one part program id folds to it. Returns
    the tables with the programs merged (``log_time_ns = 0``, so a program the log
    itself carries supersedes the file from its log time on) and ``extra`` with the
    resolved ids, followed by the provenance columns (``source_file``,
    ``source_sha256``, ``posetrail_version``, ``config_hash``) when ``provenance``
    gives them in that order (``correct.schema.Provenance``).
    """
    if isinstance(extra, ProgramFiles):
        extra = extra.table
    extra = extra.cast(ROBOT_PROGRAMS)
    events = tables.get(Role.PART_EVENT)
    wanted = set() if events is None else {str(v) for v in events.column("program_id").to_pylist()}
    folded: dict[str, set[str]] = {}
    for pid in wanted:
        folded.setdefault(_fold(pid), set()).add(pid)
    ids = extra.column("program_id").to_pylist()
    aliases = extra.column("program_aliases").to_pylist()
    files = extra.column("program_file").to_pylist()
    resolved: dict[tuple[str, str], str] = {}
    for pid, names, path in zip(ids, aliases, files, strict=True):
        key = (str(path), str(pid))
        if key in resolved:
            continue
        choice = str(pid)
        if choice not in wanted and names:
            exact = [n for n in names if n in wanted]
            fuzzy = [m for n in names for m in sorted(folded.get(_fold(n), ()))]
            if exact:
                choice = exact[0]
            elif len(set(fuzzy)) == 1:
                choice = fuzzy[0]
        resolved[key] = choice
    owners: dict[str, str] = {}
    for (path, _), choice in resolved.items():
        if owners.setdefault(choice, path) != path:
            raise UsageError(
                f"program {choice!r} is defined by two program files: {owners[choice]} and {path}"
            )
    new_ids = pa.array(
        [resolved[(str(f), str(p))] for f, p in zip(files, ids, strict=True)], pa.string()
    )
    extra = extra.set_column(extra.schema.get_field_index("program_id"), "program_id", new_ids)
    if provenance is not None:
        for col, value in zip(_PROVENANCE, provenance, strict=True):
            extra = extra.append_column(col, pa.repeat(pa.scalar(value, pa.string()), len(extra)))
    out = dict(tables)
    logged = out.get(Role.PROGRAM, PROGRAMS.empty_table())
    out[Role.PROGRAM] = pa.concat_tables(
        [logged.select(PROGRAMS.names).cast(PROGRAMS), extra.select(PROGRAMS.names).cast(PROGRAMS)]
    )
    return out, extra
