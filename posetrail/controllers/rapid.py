"""ABB RAPID modules: read ``MoveJ``/``MoveL``/``MoveC`` programs and write them back.

Pure text in, text out. RAPID's robtarget orientation ``[q1, q2, q3, q4]`` is scalar
first, as posetrail's quaternions are, so it maps one to one. ``MoveJ``/``MoveL``/``MoveC``
are the posetrail motions ``ptp``/``lin``/``circ``.
"""

from __future__ import annotations

import re
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Final, NoReturn

import numpy as np
import numpy.typing as npt

from .model import (
    _NUM,
    _NUM_RE,
    _ROBTARGET_SHAPE,
    FORMAT_RAPID,
    MOTION_CIRC,
    MOTION_LIN,
    MOTION_PTP,
    MOTIONS,
    POS_DECIMALS,
    QUAT_DECIMALS,
    RAPID_EXTAX_UNUSED,
    RAPID_MAX_IDENT,
    VALUE_DECIMALS,
    ProgramFileError,
    RobotProgram,
    Waypoint,
    _annotation_text,
    _check_identifier,
    _circ_pairs,
    _failer,
    _float_or_none,
    _int_list,
    _num,
    _parse_annotation,
    _shape_ok,
    _split_top,
    _unit_quat,
    comment_lines,
)

F64 = npt.NDArray[np.float64]
Fail = Callable[[str], NoReturn]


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
