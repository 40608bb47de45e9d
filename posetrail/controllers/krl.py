"""KUKA KRL ``.src``/``.dat`` pairs: read ``PTP``/``LIN``/``CIRC`` programs and write them back.

Pure text in, text out. KRL's ``A, B, C`` are intrinsic Z-Y'-X'' Euler angles in
degrees, ``R = Rz(A) · Ry(B) · Rx(C)`` (:func:`kuka_abc_from_quat`); ``PTP`` speed is
axis-percent in KRL, so posetrail's ``speed_mm_s`` travels in the annotation comment.
"""

from __future__ import annotations

import re
from collections.abc import Callable, Mapping, Sequence
from typing import Any, Final, NoReturn

import numpy as np
import numpy.typing as npt

from .model import (
    _LOCK_EPS,
    _NUM_RE,
    ANGLE_DECIMALS,
    FORMAT_KRL,
    KRL_MAX_IDENT,
    MOTION_CIRC,
    MOTION_LIN,
    MOTION_PTP,
    MOTIONS,
    POS_DECIMALS,
    VALUE_DECIMALS,
    ProgramFileError,
    RobotProgram,
    Waypoint,
    _annotation_text,
    _check_identifier,
    _circ_pairs,
    _failer,
    _float_or_none,
    _num,
    _parse_annotation,
    _quat_tuple,
    _split_top,
    comment_lines,
)

F64 = npt.NDArray[np.float64]
Fail = Callable[[str], NoReturn]


_KRL_CONTROL: Final = frozenset(
    {"IF", "ELSE", "ENDIF", "FOR", "ENDFOR", "WHILE", "ENDWHILE", "LOOP", "ENDLOOP"}
    | {"REPEAT", "UNTIL", "SWITCH", "CASE", "DEFAULT", "ENDSWITCH", "GOTO"}
)
_KRL_MOVES: Final = {"PTP": MOTION_PTP, "LIN": MOTION_LIN, "CIRC": MOTION_CIRC}
_KRL_OTHER_MOTION = re.compile(
    r"^(PTP_REL|LIN_REL|CIRC_REL|SPTP|SLIN|SCIRC|SPLINE|ASYPTP)\b", re.IGNORECASE
)
_KRL_APPROX: Final = frozenset({"C_PTP", "C_DIS", "C_VEL", "C_ORI", "C_SPL"})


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
