"""Robot-controller program files: ABB RAPID modules and KUKA KRL ``.src``/``.dat`` pairs.

Pure text in, text out: every parser takes the file's text (and a name for messages),
every writer returns text. Reading files is :mod:`posetrail.export`'s business.

Conventions (README "Exporting programs" has the user-facing version):

- Positions are millimetres, orientations unit quaternions scalar first (``w, x, y, z``),
  as in posetrail. RAPID's robtarget orientation ``[q1, q2, q3, q4]`` is also scalar
  first, so it maps one to one. KRL's ``A, B, C`` are intrinsic Z-Y'-X'' Euler angles in
  degrees, ``R = Rz(A) · Ry(B) · Rx(C)`` (:func:`kuka_abc_from_quat`).
- Motions: RAPID ``MoveJ``/``MoveL``/``MoveC`` and KRL ``PTP``/``LIN``/``CIRC`` are the
  posetrail motions ``ptp``/``lin``/``circ``. A circular move has a via (auxiliary)
  point and an end point, and becomes *two* ``circ`` waypoints, via first. On export,
  a run of consecutive ``circ`` waypoints is paired (via, end), (via, end), ...; an
  unpaired last ``circ`` waypoint (a circ with no via point, e.g. the simulator's
  rounded corner) is written as a linear move to it — the chord, which is also how
  posetrail's path comparison treats it — annotated ``motion="circ"`` so that a
  re-import restores the waypoint as it was.
- What a controller statement cannot hold travels in a trailing comment
  ``posetrail: key=value ...`` (values are JSON literals): ``laser_power_w``, the via
  point's ``via_speed_mm_s``/``via_laser_power_w``, KRL ``PTP`` speed ``speed_mm_s``
  (PTP speed is axis-percent in KRL), ``motion``; a comment
  ``posetrail: program_id="..."`` inside the PROC / DEF names the program exactly.
- Only straight-line sequences of motions are understood; control flow, joint targets
  (``MoveAbsJ``, ``E6AXIS``), relative and spline motions raise
  :class:`ProgramFileError` with the file and line rather than importing a program that
  would run differently.
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Final, NoReturn

import numpy as np
import numpy.typing as npt
import pyarrow as pa

from ingest.schema import PROGRAMS, Role

from .errors import UsageError

__all__ = [
    "FORMAT_KRL",
    "FORMAT_RAPID",
    "ROBOT_PROGRAMS",
    "ROBOT_PROGRAMS_DATASET",
    "ProgramFileError",
    "ProgramFiles",
    "RobotProgram",
    "Waypoint",
    "comment_lines",
    "is_identifier",
    "kuka_abc_from_quat",
    "make_identifier",
    "merge_programs",
    "parse_krl",
    "parse_rapid",
    "programs_table",
    "quat_from_kuka_abc",
    "write_krl",
    "write_rapid",
]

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

# RAPID's predefined speeddata (v_tcp in mm/s).
_RAPID_SPEEDS: Final = frozenset(
    {5, 10, 20, 30, 40, 50, 60, 80, 100, 150, 200, 300, 400, 500, 600, 800, 1000, 1500}
    | {2000, 2500, 3000, 4000, 5000, 6000, 7000}
)
_RAPID_BLOCK_WORDS: Final = frozenset(
    {"MODULE", "ENDMODULE", "PROC", "ENDPROC", "FUNC", "ENDFUNC", "TRAP", "ENDTRAP"}
    | {"IF", "ELSE", "ELSEIF", "ENDIF", "FOR", "ENDFOR", "WHILE", "ENDWHILE"}
    | {"TEST", "CASE", "DEFAULT", "ENDTEST", "ERROR", "UNDO", "BACKWARD"}
)
_RAPID_CONTROL: Final = frozenset(
    {"IF", "ELSE", "ELSEIF", "ENDIF", "FOR", "ENDFOR", "WHILE", "ENDWHILE", "TEST"}
    | {"CASE", "DEFAULT", "ENDTEST", "GOTO", "RETRY", "TRYNEXT"}
)
_RAPID_MOVES: Final = {"MOVEJ": MOTION_PTP, "MOVEL": MOTION_LIN, "MOVEC": MOTION_CIRC}
_RAPID_OTHER_MOTION = re.compile(r"^(MOVE|TRIGG|SEARCH|ARC|CAP)\w*$", re.IGNORECASE)
_KRL_CONTROL: Final = frozenset(
    {"IF", "ELSE", "ENDIF", "FOR", "ENDFOR", "WHILE", "ENDWHILE", "LOOP", "ENDLOOP"}
    | {"REPEAT", "UNTIL", "SWITCH", "CASE", "DEFAULT", "ENDSWITCH", "GOTO"}
)
_KRL_MOVES: Final = {"PTP": MOTION_PTP, "LIN": MOTION_LIN, "CIRC": MOTION_CIRC}
_KRL_OTHER_MOTION = re.compile(
    r"^(PTP_REL|LIN_REL|CIRC_REL|SPTP|SLIN|SCIRC|SPLINE|ASYPTP)\b", re.IGNORECASE
)
_KRL_APPROX: Final = frozenset({"C_PTP", "C_DIS", "C_VEL", "C_ORI", "C_SPL"})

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


# ------------------------------------------------------------------------- rotations


def quat_from_kuka_abc(a_deg: npt.ArrayLike, b_deg: npt.ArrayLike, c_deg: npt.ArrayLike) -> F64:
    """Quaternion (``w, x, y, z``, ``w >= 0``) of KUKA ``R = Rz(A) · Ry(B) · Rx(C)``."""
    a, b, c = np.broadcast_arrays(
        *(np.deg2rad(np.asarray(v, dtype=np.float64)) / 2.0 for v in (a_deg, b_deg, c_deg))
    )
    ca, sa, cb, sb, cc, sc = np.cos(a), np.sin(a), np.cos(b), np.sin(b), np.cos(c), np.sin(c)
    q = np.stack(
        [
            ca * cb * cc + sa * sb * sc,
            ca * cb * sc - sa * sb * cc,
            ca * sb * cc + sa * cb * sc,
            sa * cb * cc - ca * sb * sc,
        ],
        axis=-1,
    )
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    out: F64 = np.where(q[..., :1] < 0.0, -q, q)
    return out


def _wrap_deg(angle_rad: F64) -> F64:
    """Degrees in (-180, 180]."""
    deg = np.rad2deg(angle_rad)
    wrapped = np.mod(deg + 180.0, 360.0) - 180.0
    out: F64 = np.where(wrapped == -180.0, 180.0, wrapped)
    return out


def kuka_abc_from_quat(quat_wxyz: npt.ArrayLike) -> tuple[F64, F64, F64]:
    """KUKA ``A, B, C`` in degrees (``B`` in [-90, 90], ``A, C`` in (-180, 180]).

    With half angles ``a, b, c`` the quaternion of ``Rz(A) · Ry(B) · Rx(C)`` satisfies
    ``w + y = (cos b + sin b) cos(a - c)``, ``z - x = (cos b + sin b) sin(a - c)``,
    ``w - y = (cos b - sin b) cos(a + c)``, ``z + x = (cos b - sin b) sin(a + c)``.
    So ``A - C`` and ``A + C`` come from two atan2 and ``B`` from the two magnitudes —
    no arcsin, no division. Near ``B = ±90°`` one of the sums is ill-determined, but
    its weight in the rotation vanishes with it, so the angles still reproduce the
    rotation to rounding; at the lock itself (magnitude below ``1e-12``) ``C = 0``.
    """
    q = np.asarray(quat_wxyz, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    p = np.hypot(w + y, z - x)  # cos b + sin b >= 0
    m = np.hypot(w - y, z + x)  # cos b - sin b >= 0
    diff = 2.0 * np.arctan2(z - x, w + y)  # A - C
    total = 2.0 * np.arctan2(z + x, w - y)  # A + C
    total = np.where(m < _LOCK_EPS, diff, total)  # B = +90: keep A - C, put C = 0
    diff = np.where(p < _LOCK_EPS, total, diff)  # B = -90: keep A + C, put C = 0
    b = 2.0 * np.arctan2(p - m, p + m)
    return _wrap_deg(0.5 * (total + diff)), np.rad2deg(b), _wrap_deg(0.5 * (total - diff))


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


# ---------------------------------------------------------------------------- RAPID


@dataclass
class _RapidStmt:
    line: int
    end_line: int
    text: str


@dataclass
class _RapidScan:
    statements: list[_RapidStmt] = field(default_factory=list)
    comments: dict[int, list[str]] = field(default_factory=dict)


def _rapid_scan(text: str) -> _RapidScan:
    scan = _RapidScan()
    buf: list[str] = []
    start = 0
    content = False
    in_str = False
    lines = text.splitlines()
    in_header = False
    for lineno, raw in enumerate(lines, start=1):
        if raw.strip().startswith("%%%"):
            in_header = not in_header
            continue
        if in_header:
            continue
        i = 0
        while i < len(raw):
            ch = raw[i]
            if in_str:
                buf.append(ch)
                if ch == '"':
                    in_str = False
            elif ch == "!":
                scan.comments.setdefault(lineno, []).append(raw[i + 1 :])
                break
            elif ch == ";":
                stmt = "".join(buf).strip()
                if stmt:
                    scan.statements.append(_RapidStmt(start, lineno, stmt))
                buf = []
                content = False
            else:
                if ch == '"':
                    in_str = True
                if not content and not ch.isspace():
                    start = lineno
                    content = True
                buf.append(ch)
            i += 1
        pending = "".join(buf).strip() if content else ""
        if pending and not in_str:
            words = pending.split()
            first = words[0].upper().split("(")[0]
            if first in {"LOCAL", "TASK"} and len(words) > 1:
                first = words[1].upper().split("(")[0]
            if first in _RAPID_BLOCK_WORDS:
                scan.statements.append(_RapidStmt(start, lineno, pending))
                buf = []
                content = False
        buf.append("\n")
    pending = "".join(buf).strip()
    if pending:
        scan.statements.append(_RapidStmt(start, len(lines), pending))
    return scan


class _RapidAgg:
    """A tiny reader of RAPID aggregates ``[1, [2, 3]]`` of numeric literals."""

    def __init__(self, text: str, fail: Fail) -> None:
        self.text = text
        self.pos = 0
        self.fail = fail

    def parse(self) -> Any:
        value = self._value()
        self._ws()
        if self.pos != len(self.text):
            self.fail(f"unexpected text after the aggregate: {self.text[self.pos :]!r}")
        return value

    def _ws(self) -> None:
        while self.pos < len(self.text) and self.text[self.pos].isspace():
            self.pos += 1

    def _value(self) -> Any:
        self._ws()
        if self.pos < len(self.text) and self.text[self.pos] == "[":
            self.pos += 1
            items = []
            while True:
                items.append(self._value())
                self._ws()
                if self.pos < len(self.text) and self.text[self.pos] == ",":
                    self.pos += 1
                    continue
                if self.pos < len(self.text) and self.text[self.pos] == "]":
                    self.pos += 1
                    return items
                self.fail(f"malformed aggregate {self.text!r}")
        m = re.compile(_NUM).match(self.text, self.pos)
        if not m:
            self.fail(f"expected a number at {self.text[self.pos : self.pos + 20]!r}")
        self.pos = m.end()
        return float(m.group(0))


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


@dataclass
class _RapidMove:
    line: int
    motion: str
    targets: list[str]
    speed: str
    speed_override: str | None
    annotation: dict[str, Any]
    proc: int


def parse_rapid(text: str, source: str = "<rapid>") -> list[RobotProgram]:
    """Programs of a RAPID module: one per PROC that contains motion instructions.

    The program id is the ``posetrail: program_id="..."`` annotation inside the PROC if
    there is one, else the PROC name; the module name is an alias when the module has
    a single moving PROC. Waypoints come in textual order (``MoveC`` gives the via
    point, then the end point).
    """

    def failer(line: int | None) -> Fail:
        return _failer(source, line)

    scan = _rapid_scan(text)
    module = ""
    targets: dict[str, tuple[int, Any]] = {}
    speeds: dict[str, float] = {}
    procs: list[tuple[str, int, int]] = []  # name, first line, last line
    moves: list[_RapidMove] = []
    in_proc: int | None = None
    in_other = False
    decl = re.compile(
        r"^(?:(?:LOCAL|TASK)\s+)?(CONST|PERS|VAR)\s+(\w+)\s+(\w+)\s*(\{[^}]*\})?\s*(?::=\s*(.*))?$",
        re.IGNORECASE | re.DOTALL,
    )
    for st in scan.statements:
        fail = failer(st.line)
        words = st.text.split(None, 1)
        head = re.split(r"[\s(\\,]", st.text, maxsplit=1)[0].upper()
        if head in {"LOCAL", "TASK"} and len(words) > 1:
            head = re.split(r"[\s(\\,]", words[1], maxsplit=1)[0].upper()
            rest_text = words[1]
        else:
            rest_text = st.text
        if head == "MODULE":
            m = re.match(r"MODULE\s+(\w+)", rest_text, re.IGNORECASE)
            if not m:
                fail("MODULE without a name")
            module = m.group(1)
        elif head == "ENDMODULE":
            pass
        elif head == "PROC":
            m = re.match(r"PROC\s+(\w+)\s*\(", rest_text, re.IGNORECASE)
            if not m:
                fail(f"malformed PROC header {st.text!r}")
            if in_proc is not None:
                fail("PROC inside a PROC (missing ENDPROC)")
            procs.append((m.group(1), st.line, st.line))
            in_proc = len(procs) - 1
        elif head == "ENDPROC":
            if in_proc is None:
                fail("ENDPROC without PROC")
            name, first, _ = procs[in_proc]
            procs[in_proc] = (name, first, st.line)
            in_proc = None
        elif head in {"FUNC", "TRAP"}:
            in_other = True
        elif head in {"ENDFUNC", "ENDTRAP"}:
            in_other = False
        elif head in _RAPID_CONTROL:
            if in_proc is not None:
                fail(
                    f"{head} is not supported: a program must be a straight sequence "
                    "of motions (no control flow)"
                )
        elif (m := decl.match(rest_text)) is not None:
            dtype, name, dims, value = m.group(2).lower(), m.group(3), m.group(4), m.group(5)
            if dtype not in {"robtarget", "speeddata"}:
                continue
            if dims:
                fail(f"{dtype} arrays are not supported ({name}{dims})")
            if value is None:
                fail(f"{dtype} {name} has no value")
            key = name.upper()
            if key in targets or key in speeds:
                fail(f"{name} is declared twice")
            if dtype == "robtarget":
                target = _RapidAgg(value, fail).parse()
                if not _shape_ok(target, (3, 4, 4, 6)):
                    fail(f"robtarget {name} must be {_ROBTARGET_SHAPE}, got {value.strip()!r}")
                _unit_quat(target[1], fail)
                _int_list(target[2], "configuration data", fail)
                targets[key] = (st.line, target)
            else:
                agg = _RapidAgg(value, fail).parse()
                if not (isinstance(agg, list) and len(agg) == 4):
                    fail(f"speeddata {name} must have 4 components, got {value!r}")
                speeds[key] = float(agg[0])
        elif head in _RAPID_MOVES or _RAPID_OTHER_MOTION.match(head):
            if head not in _RAPID_MOVES:
                fail(
                    f"{words[0]} is not supported (only MoveJ, MoveL and MoveC with "
                    "robtargets can be corrected)"
                )
            if in_proc is None or in_other:
                fail(f"{words[0]} outside a PROC is not supported")
            moves.append(_rapid_move(st, head, rest_text, in_proc, scan.comments, fail))
    if in_proc is not None:
        raise ProgramFileError(source, procs[in_proc][1], "PROC without ENDPROC")

    programs: list[RobotProgram] = []
    moving = sorted({mv.proc for mv in moves})
    for proc_i in moving:
        name, first, last = procs[proc_i]
        ann_id: str | None = None
        for lineno in range(first, last + 1):
            for comment in scan.comments.get(lineno, []):
                value = _parse_annotation(comment).get("program_id")
                if isinstance(value, str) and value:
                    ann_id = value
        wps: list[Waypoint] = []
        for mv in (mv for mv in moves if mv.proc == proc_i):
            wps.extend(_rapid_waypoints(mv, targets, speeds, failer(mv.line)))
        aliases = [name]
        if module and len(moving) == 1:
            aliases.append(module)
        programs.append(
            RobotProgram(
                program_id=ann_id or name,
                fmt=FORMAT_RAPID,
                source=source,
                waypoints=tuple(wps),
                aliases=tuple(aliases),
                annotated=ann_id is not None,
            )
        )
    if not programs:
        raise ProgramFileError(source, None, "no PROC with MoveJ / MoveL / MoveC instructions")
    return programs


def _rapid_move(
    st: _RapidStmt,
    head: str,
    rest_text: str,
    proc: int,
    comments: Mapping[int, list[str]],
    fail: Fail,
) -> _RapidMove:
    motion = _RAPID_MOVES[head]
    m = re.match(r"\w+", rest_text)
    body = rest_text[m.end() :].strip() if m else ""
    if body.startswith("\\"):  # a leading switch such as \Conc is its own argument
        body = body.split(",", 1)[1] if "," in body else ""
    positional: list[str] = []
    optional: dict[str, str] = {}
    for arg in _split_top(body, ","):
        pieces = _split_top(arg, "\\")
        if pieces[0]:
            positional.append(pieces[0])
        for opt in pieces[1:]:
            key, _, val = opt.partition(":=")
            optional[key.strip().upper()] = val.strip()
    n_targets = 2 if motion == MOTION_CIRC else 1
    if len(positional) < n_targets + 3:
        names = "CirPoint, ToPoint" if motion == MOTION_CIRC else "ToPoint"
        fail(f"{head.title()} needs {names}, Speed, Zone, Tool; got {body.strip()!r}")
    annotation: dict[str, Any] = {}
    for comment in comments.get(st.end_line, []):
        annotation.update(_parse_annotation(comment))
    return _RapidMove(
        line=st.line,
        motion=motion,
        targets=positional[:n_targets],
        speed=positional[n_targets],
        speed_override=optional.get("V"),
        annotation=annotation,
        proc=proc,
    )


def _rapid_target(expr: str, targets: Mapping[str, tuple[int, Any]], fail: Fail) -> Any:
    expr = expr.strip()
    if expr.startswith("["):
        return _RapidAgg(expr, fail).parse()
    m = re.fullmatch(r"Offs\s*\((.*)\)", expr, re.IGNORECASE | re.DOTALL)
    if m:
        args = _split_top(m.group(1), ",")
        if len(args) != 4 or not all(_NUM_RE.match(a) for a in args[1:]):
            fail(f"Offs needs a robtarget and three numbers, got {expr!r}")
        base = _rapid_target(args[0], targets, fail)
        if _shape_ok(base, (3, 4, 4, 6)):
            base = [[base[0][i] + float(args[i + 1]) for i in range(3)], *base[1:]]
        return base
    if re.fullmatch(r"\w+", expr):
        found = targets.get(expr.upper())
        if found is None:
            fail(f"robtarget {expr!r} is not declared in this file")
        return found[1]
    return fail(f"cannot read the target {expr!r} (a robtarget name, aggregate or Offs(...))")


def _rapid_waypoints(
    mv: _RapidMove, targets: Mapping[str, tuple[int, Any]], speeds: Mapping[str, float], fail: Fail
) -> list[Waypoint]:
    if mv.speed_override is not None:
        if not _NUM_RE.match(mv.speed_override):
            fail(f"\\V:= must be a number, got {mv.speed_override!r}")
        speed = float(mv.speed_override)
    else:
        key = mv.speed.strip().upper()
        if key in speeds:
            speed = speeds[key]
        elif re.fullmatch(r"V\d+", key) and int(key[1:]) in _RAPID_SPEEDS:
            speed = float(key[1:])
        else:
            fail(f"speeddata {mv.speed.strip()!r} is not declared in this file")
    ann = mv.annotation
    power = _float_or_none(ann.get("laser_power_w")) or 0.0
    motion = mv.motion
    if motion == MOTION_LIN and ann.get("motion") in MOTIONS:
        motion = str(ann["motion"])
    out: list[Waypoint] = []
    for k, expr in enumerate(mv.targets):
        value = _rapid_target(expr, targets, fail)
        if not _shape_ok(value, (3, 4, 4, 6)):
            fail(f"robtarget {expr.strip()!r} must be {_ROBTARGET_SHAPE}")
        pos, quat, conf, extax = value
        is_via = motion == MOTION_CIRC and k == 0
        wp_speed = speed
        wp_power = power
        if is_via:
            via_speed = _float_or_none(ann.get("via_speed_mm_s"))
            wp_speed = speed if via_speed is None else via_speed
            via_power = _float_or_none(ann.get("via_laser_power_w"))
            wp_power = power if via_power is None else via_power
        c = _int_list(conf, "configuration data", fail)
        out.append(
            Waypoint(
                x_mm=pos[0],
                y_mm=pos[1],
                z_mm=pos[2],
                quat_wxyz=_unit_quat(quat, fail),
                motion=motion,
                speed_mm_s=wp_speed,
                laser_power_w=wp_power,
                name=expr.strip() if re.fullmatch(r"\w+", expr.strip()) else "",
                conf=(c[0], c[1], c[2], c[3]),
                extax=(extax[0], extax[1], extax[2], extax[3], extax[4], extax[5]),
                line=mv.line,
            )
        )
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


def _speed_name(speed: float) -> str:
    text = _num(speed, VALUE_DECIMALS).rstrip("0").rstrip(".")
    return "pt_v" + text.replace("-", "m").replace(".", "_")


def _extax_text(value: float) -> str:
    return "9E9" if value == RAPID_EXTAX_UNUSED else _num(value, POS_DECIMALS)


def write_rapid(
    module: str,
    program_id: str,
    waypoints: Sequence[Waypoint],
    header: Sequence[str] = (),
) -> str:
    """A RAPID module: one robtarget per waypoint and one PROC ``run_<module>``.

    Configuration and external axes are written as carried (``Waypoint.conf`` /
    ``extax``); when any waypoint lacks them the PROC starts with ``ConfJ\\Off`` and
    ``ConfL\\Off`` (the configuration is unknown, let the controller choose) and
    the missing values are ``[0,0,0,0]`` / ``9E9``. Targets are for ``wobj0``.
    """
    _check_identifier(module, RAPID_MAX_IDENT - 4)
    names = [f"p{k}" for k in range(len(waypoints))]
    lines = [f"MODULE {module}"]
    lines += comment_lines(header, "  !")
    speed_decls: dict[str, str] = {}
    for wp in waypoints:
        name = _speed_name(wp.speed_mm_s)
        speed_decls.setdefault(
            name,
            f"  LOCAL CONST speeddata {name} := "
            f"[{_num(wp.speed_mm_s, VALUE_DECIMALS)},500,5000,1000];",
        )
    lines += speed_decls.values()
    for name, wp in zip(names, waypoints, strict=True):
        pos = ",".join(_num(v, POS_DECIMALS) for v in (wp.x_mm, wp.y_mm, wp.z_mm))
        quat = ",".join(_num(v, QUAT_DECIMALS) for v in wp.quat_wxyz)
        conf = ",".join(str(c) for c in (wp.conf or (0, 0, 0, 0)))
        extax = ",".join(_extax_text(v) for v in (wp.extax or (RAPID_EXTAX_UNUSED,) * 6))
        lines.append(f"  LOCAL CONST robtarget {name} := [[{pos}],[{quat}],[{conf}],[{extax}]];")
    lines.append(f"  PROC run_{module}()")
    lines.append("    ! " + _annotation_text({"program_id": program_id}))
    if any(wp.conf is None for wp in waypoints):
        lines += ["    ConfJ\\Off;", "    ConfL\\Off;"]
    tail = ", fine, tool0\\WObj:=wobj0;"
    for kind, idx in _circ_pairs(waypoints):
        end = waypoints[idx[-1]]
        ann: dict[str, Any] = {}
        if kind == MOTION_CIRC:
            via = waypoints[idx[0]]
            ann["via_speed_mm_s"] = float(_num(via.speed_mm_s, VALUE_DECIMALS))
            ann["via_laser_power_w"] = float(_num(via.laser_power_w, VALUE_DECIMALS))
            head = f"MoveC {names[idx[0]]}, {names[idx[1]]}"
        elif kind == "chord":
            ann["motion"] = MOTION_CIRC
            head = f"MoveL {names[idx[0]]}"
        else:
            head = f"{'MoveJ' if kind == MOTION_PTP else 'MoveL'} {names[idx[0]]}"
        ann["laser_power_w"] = float(_num(end.laser_power_w, VALUE_DECIMALS))
        lines.append(f"    {head}, {_speed_name(end.speed_mm_s)}{tail} ! {_annotation_text(ann)}")
    lines += ["  ENDPROC", "ENDMODULE", ""]
    return "\n".join(lines)


# ------------------------------------------------------------------------------ KRL


def _krl_strip(line: str) -> tuple[str, str]:
    """(code, comment) of one KRL line."""
    in_str = False
    for i, ch in enumerate(line):
        if ch == '"':
            in_str = not in_str
        elif ch == ";" and not in_str:
            return line[:i].strip(), line[i + 1 :]
    return line.strip(), ""


def _krl_value(raw: str, fail: Fail) -> float | None:
    text = raw.strip()
    if _NUM_RE.match(text):
        return float(text)
    m = re.fullmatch(r"'([BH])([0-9A-Fa-f]+)'", text)
    if m:
        return float(int(m.group(2), 2 if m.group(1).upper() == "B" else 16))
    if text.upper() in {"TRUE", "FALSE"} or text.startswith("#"):
        return None
    return fail(f"cannot read the value {text!r}")


def _krl_aggregate(text: str, fail: Fail) -> dict[str, float]:
    body = text.strip()
    if not (body.startswith("{") and body.endswith("}")):
        fail(f"expected an aggregate {{...}}, got {text!r}")
    body = body[1:-1].strip()
    m = re.match(r"^(\w+)\s*:", body)
    if m and not re.match(r"^\w+\s*:=", body):
        body = body[m.end() :]
    out: dict[str, float] = {}
    for item in _split_top(body, ","):
        if not item:
            continue
        m = re.fullmatch(r"(\w+)\s+(.+)", item, re.DOTALL)
        if not m:
            fail(f"malformed aggregate component {item!r}")
        if m.group(2).strip().startswith("{"):
            continue  # nested structures are not part of a position
        value = _krl_value(m.group(2), fail)
        if value is not None:
            out[m.group(1).upper()] = value
    return out


_KRL_POS_TYPES = frozenset({"E6POS", "POS", "FRAME"})
_KRL_AXIS_TYPES = frozenset({"E6AXIS", "AXIS"})
_KRL_DECL = re.compile(
    r"^(?:DECL\s+)?(?:GLOBAL\s+)?(E6POS|POS|FRAME|E6AXIS|AXIS)\s+(\w+)\s*=\s*(\{.*\})$",
    re.IGNORECASE,
)


def _krl_declare(
    code: str, lineno: int, table: dict[str, tuple[str, dict[str, float], int]], fail: Fail
) -> bool:
    m = _KRL_DECL.match(code)
    if not m:
        return False
    kind, name = m.group(1).upper(), m.group(2)
    if name.upper() in table:
        fail(f"{name} is declared twice")
    table[name.upper()] = (kind, _krl_aggregate(m.group(3), fail), lineno)
    return True


def _krl_waypoint(
    expr: str,
    table: Mapping[str, tuple[str, dict[str, float], int]],
    motion: str,
    speed: float,
    power: float,
    lineno: int,
    fail: Fail,
) -> Waypoint:
    expr = expr.strip()
    if expr.startswith("{"):
        kind, comps, name = "E6POS", _krl_aggregate(expr, fail), ""
        if set(comps) & {"A1", "A2", "A3"}:
            kind = "E6AXIS"
    elif re.fullmatch(r"\w+", expr):
        found = table.get(expr.upper())
        if found is None:
            fail(f"{expr!r} is not declared as E6POS / POS / FRAME in the .src or its .dat")
        kind, comps, _ = found
        name = expr
    else:
        fail(f"cannot read the target {expr!r} (a declared position or an aggregate)")
    if kind in _KRL_AXIS_TYPES:
        fail(f"{expr!r} is an axis-specific target ({kind}); only Cartesian ones are corrected")
    missing = [k for k in ("X", "Y", "Z", "A", "B", "C") if k not in comps]
    if missing:
        fail(f"target {expr!r} lacks {', '.join(missing)}")
    quat = quat_from_kuka_abc(comps["A"], comps["B"], comps["C"])
    e_keys = [f"E{i}" for i in range(1, 7)]
    kuka_e = tuple(comps[k] for k in e_keys) if all(k in comps for k in e_keys) else None
    s, t = comps.get("S"), comps.get("T")
    return Waypoint(
        x_mm=comps["X"],
        y_mm=comps["Y"],
        z_mm=comps["Z"],
        quat_wxyz=_quat_tuple(quat),
        motion=motion,
        speed_mm_s=speed,
        laser_power_w=power,
        name=name,
        kuka_s=None if s is None else int(s),
        kuka_t=None if t is None else int(t),
        kuka_e=kuka_e,
        line=lineno,
    )


def parse_krl(
    src_text: str,
    dat_text: str | None = None,
    source: str = "<krl.src>",
    dat_source: str = "<krl.dat>",
) -> RobotProgram:
    """The program of a KRL ``.src`` (its first ``DEF``) with targets from its ``.dat``.

    The program id is the ``posetrail: program_id="..."`` annotation inside the DEF if
    present, else the DEF name. Speeds come from ``$VEL.CP = v`` / ``BAS(#VEL_CP, v)``
    / ``BAS(#CP_PARAMS, v)`` (m/s); a ``PTP`` takes its ``speed_mm_s`` annotation or
    the current ``$VEL.CP`` (KRL's PTP speed is a percentage of axis speed).
    """
    table: dict[str, tuple[str, dict[str, float], int]] = {}
    if dat_text is not None:
        for lineno, raw in enumerate(dat_text.splitlines(), start=1):
            code, _ = _krl_strip(raw)
            if not code or code.startswith("&"):
                continue
            _krl_declare(code, lineno, table, _failer(dat_source, lineno))

    name: str | None = None
    ann_id: str | None = None
    speed = 0.0
    wps: list[Waypoint] = []
    done = False
    for lineno, raw in enumerate(src_text.splitlines(), start=1):
        if done:
            break
        fail = _failer(source, lineno)
        code, comment = _krl_strip(raw)
        annotation = _parse_annotation(comment)
        if name is not None and isinstance(annotation.get("program_id"), str):
            ann_id = str(annotation["program_id"]) or ann_id
        if not code or code.startswith("&"):
            continue
        head = re.split(r"[\s(]", code, maxsplit=1)[0].upper()
        if name is None:
            m = re.match(r"^(?:GLOBAL\s+)?DEF\s+(\w+)\s*\(", code, re.IGNORECASE)
            if m:
                name = m.group(1)
            elif head not in {"DEFDAT"}:
                fail(f"expected DEF name( ) before {code!r}")
            continue
        if head == "END":
            done = True
            continue
        if _krl_declare(code, lineno, table, fail) or head == "DECL":
            continue
        if head in _KRL_CONTROL:
            fail(f"{head} is not supported: a program must be a straight sequence of motions")
        if _KRL_OTHER_MOTION.match(code):
            fail(f"{head} is not supported (only PTP, LIN and CIRC to Cartesian targets)")
        m = re.fullmatch(r"\$VEL\.CP\s*=\s*(\S+)", code, re.IGNORECASE)
        if m:
            if not _NUM_RE.match(m.group(1)):
                fail(f"$VEL.CP must be a number (m/s), got {m.group(1)!r}")
            speed = float(m.group(1)) * 1000.0
            continue
        m = re.fullmatch(r"BAS\s*\(\s*#(?:VEL_CP|CP_PARAMS)\s*,\s*([^)]+)\)", code, re.IGNORECASE)
        if m:
            if not _NUM_RE.match(m.group(1).strip()):
                fail(f"BAS speed must be a number (m/s), got {m.group(1)!r}")
            speed = float(m.group(1)) * 1000.0
            continue
        if head not in _KRL_MOVES:
            continue
        motion = _KRL_MOVES[head]
        args = _split_top(code[len(head) :].strip(), ",")
        if args and args[-1]:
            last = args[-1].split()
            while len(last) > 1 and last[-1].upper() in _KRL_APPROX:
                last = last[:-1]
            args[-1] = " ".join(last)
        if any(re.match(r"^CA\b", a, re.IGNORECASE) for a in args):
            fail("CIRC with a circular angle (CA) is not supported")
        n_targets = 2 if motion == MOTION_CIRC else 1
        if len(args) != n_targets or not all(args):
            fail(f"{head} needs {n_targets} target(s), got {code!r}")
        power = _float_or_none(annotation.get("laser_power_w")) or 0.0
        wp_speed = speed
        if motion == MOTION_PTP:
            ann_speed = _float_or_none(annotation.get("speed_mm_s"))
            wp_speed = speed if ann_speed is None else ann_speed
        if motion == MOTION_LIN and annotation.get("motion") in MOTIONS:
            motion = str(annotation["motion"])
        if n_targets == 2:
            via_speed = _float_or_none(annotation.get("via_speed_mm_s"))
            via_power = _float_or_none(annotation.get("via_laser_power_w"))
            wps.append(
                _krl_waypoint(
                    args[0],
                    table,
                    motion,
                    speed if via_speed is None else via_speed,
                    power if via_power is None else via_power,
                    lineno,
                    fail,
                )
            )
        wps.append(_krl_waypoint(args[-1], table, motion, wp_speed, power, lineno, fail))
    if name is None:
        raise ProgramFileError(source, None, "no DEF name( ) found")
    if not wps:
        raise ProgramFileError(source, None, f"DEF {name} has no PTP / LIN / CIRC motions")
    return RobotProgram(
        program_id=ann_id or name,
        fmt=FORMAT_KRL,
        source=source,
        waypoints=tuple(wps),
        aliases=(name,),
        annotated=ann_id is not None,
    )


def write_krl(
    name: str,
    program_id: str,
    waypoints: Sequence[Waypoint],
    header: Sequence[str] = (),
) -> tuple[str, str]:
    """A KRL pair ``(src, dat)``: E6POS targets ``XP<k>`` and PTP / LIN / CIRC motions.

    ``S``/``T`` and ``E1..E6`` are written where carried (``Waypoint.kuka_*``) and
    left out otherwise (the controller then keeps its current Status and Turn).
    ``$VEL.CP`` (m/s) is set before a LIN or CIRC whenever the speed changes.
    """
    _check_identifier(name, KRL_MAX_IDENT)
    names = [f"XP{k}" for k in range(len(waypoints))]
    dat = ["&ACCESS RVP", "&REL 1", f"DEFDAT {name}", *comment_lines(header, ";")]
    for target, wp in zip(names, waypoints, strict=True):
        a, b, c = kuka_abc_from_quat(wp.quat_wxyz)
        comps = [
            ("X", _num(wp.x_mm, POS_DECIMALS)),
            ("Y", _num(wp.y_mm, POS_DECIMALS)),
            ("Z", _num(wp.z_mm, POS_DECIMALS)),
            ("A", _num(float(a), ANGLE_DECIMALS)),
            ("B", _num(float(b), ANGLE_DECIMALS)),
            ("C", _num(float(c), ANGLE_DECIMALS)),
        ]
        if wp.kuka_s is not None:
            comps.append(("S", str(wp.kuka_s)))
        if wp.kuka_t is not None:
            comps.append(("T", str(wp.kuka_t)))
        for i, e in enumerate(wp.kuka_e or (), start=1):
            comps.append((f"E{i}", _num(e, POS_DECIMALS)))
        dat.append(f"DECL E6POS {target}={{{', '.join(f'{k} {v}' for k, v in comps)}}}")
    dat += ["ENDDAT", ""]

    src = ["&ACCESS RVP", "&REL 1", f"DEF {name}( )", *comment_lines(header, ";")]
    src.append("; " + _annotation_text({"program_id": program_id}))
    current: str | None = None
    for kind, idx in _circ_pairs(waypoints):
        end = waypoints[idx[-1]]
        ann: dict[str, Any] = {}
        if kind != MOTION_PTP:
            vel = _num(end.speed_mm_s / 1000.0, VALUE_DECIMALS + 3)
            if vel != current:
                src.append(f"$VEL.CP = {vel}")
                current = vel
        if kind == MOTION_CIRC:
            via = waypoints[idx[0]]
            ann["via_speed_mm_s"] = float(_num(via.speed_mm_s, VALUE_DECIMALS))
            ann["via_laser_power_w"] = float(_num(via.laser_power_w, VALUE_DECIMALS))
            stmt = f"CIRC {names[idx[0]]}, {names[idx[1]]}"
        elif kind == "chord":
            ann["motion"] = MOTION_CIRC
            stmt = f"LIN {names[idx[0]]}"
        elif kind == MOTION_PTP:
            ann["speed_mm_s"] = float(_num(end.speed_mm_s, VALUE_DECIMALS))
            stmt = f"PTP {names[idx[0]]}"
        else:
            stmt = f"LIN {names[idx[0]]}"
        ann["laser_power_w"] = float(_num(end.laser_power_w, VALUE_DECIMALS))
        src.append(f"{stmt} ; {_annotation_text(ann)}")
    src += ["END", ""]
    return "\n".join(src), "\n".join(dat)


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
