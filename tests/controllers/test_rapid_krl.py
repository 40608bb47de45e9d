"""RAPID / KRL parsers and writers: rotations, round trips, real-world syntax, errors."""

from __future__ import annotations

import re

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from correct.geometry import quat_normalize, quat_to_matrix, rot_x, rot_y, rot_z
from posetrail.controllers import (
    ProgramFileError,
    Waypoint,
    is_identifier,
    kuka_abc_from_quat,
    make_identifier,
    parse_krl,
    parse_rapid,
    quat_from_kuka_abc,
    write_krl,
    write_rapid,
)
from posetrail.controllers.export import export_stem
from posetrail.errors import UsageError


def _kuka_matrix(a_deg: float, b_deg: float, c_deg: float) -> np.ndarray:
    a, b, c = np.deg2rad([a_deg, b_deg, c_deg])
    return rot_z(a) @ rot_y(b) @ rot_x(c)


def _rot_err(q1, q2) -> float:
    """Angle between two rotations, radians (accurate for tiny angles, unlike arccos)."""
    a, b = quat_normalize(q1), quat_normalize(q2)
    d = min(float(np.linalg.norm(a - b)), float(np.linalg.norm(a + b)))
    return 4.0 * float(np.arcsin(min(1.0, d / 2.0)))


# ----------------------------------------------------------------- KUKA A, B, C


def test_abc_is_z_y_x_intrinsic() -> None:
    for abc in [(30.0, 0.0, 0.0), (0.0, 40.0, 0.0), (0.0, 0.0, 50.0), (10.0, -20.0, 170.0)]:
        q = quat_from_kuka_abc(*abc)
        np.testing.assert_allclose(quat_to_matrix(q), _kuka_matrix(*abc), atol=1e-15)
        back = np.array([float(v) for v in kuka_abc_from_quat(q)])
        np.testing.assert_allclose(back, abc, atol=1e-12)


def test_tool_pointing_down_is_c_180() -> None:
    a, b, c = kuka_abc_from_quat([0.0, 1.0, 0.0, 0.0])  # 180° about x
    assert (float(a), float(b), abs(float(c))) == (0.0, 0.0, 180.0)


@pytest.mark.parametrize("b_deg", [90.0, -90.0])
@pytest.mark.parametrize("a_deg, c_deg", [(0.0, 0.0), (30.0, 0.0), (25.0, -40.0), (-170, 95)])
def test_gimbal_lock_exact(b_deg: float, a_deg: float, c_deg: float) -> None:
    q = quat_from_kuka_abc(a_deg, b_deg, c_deg)
    a, b, c = (float(v) for v in kuka_abc_from_quat(q))
    assert b == pytest.approx(b_deg, abs=1e-9)
    assert c == 0.0  # the convention at the lock: all of the free angle goes to A
    np.testing.assert_allclose(_kuka_matrix(a, b, c), quat_to_matrix(q), atol=1e-12)


@pytest.mark.parametrize("sign", [1.0, -1.0])
@pytest.mark.parametrize("k", range(1, 16))
def test_near_gimbal_lock_reproduces_the_rotation(sign: float, k: int) -> None:
    b_deg = sign * (90.0 - 10.0**-k)
    q = quat_from_kuka_abc(37.0, b_deg, -21.0)
    a, b, c = (float(v) for v in kuka_abc_from_quat(q))
    assert abs(b - b_deg) < 1e-9
    assert _rot_err(quat_from_kuka_abc(a, b, c), q) < 1e-12
    if k <= 4:  # still well determined: the angles themselves come back
        assert a == pytest.approx(37.0, abs=1e-6)
        assert c == pytest.approx(-21.0, abs=1e-6)


_unit = st.lists(st.floats(-1.0, 1.0), min_size=4, max_size=4).filter(
    lambda v: float(np.linalg.norm(v)) > 1e-3
)


@given(_unit)
@settings(max_examples=400, deadline=None)
def test_quat_abc_quat_round_trip(v: list[float]) -> None:
    q = quat_normalize(v)
    a, b, c = kuka_abc_from_quat(q)
    assert -90.0 <= float(b) <= 90.0
    assert -180.0 < float(a) <= 180.0 and -180.0 < float(c) <= 180.0
    assert _rot_err(quat_from_kuka_abc(a, b, c), q) < 1e-9


@given(
    st.floats(-179.9, 180.0),
    st.one_of(st.floats(-89.99, 89.99), st.sampled_from([90.0, -90.0, 89.9999999, -89.9999999])),
    st.floats(-179.9, 180.0),
)
@settings(max_examples=300, deadline=None)
def test_abc_quat_abc_round_trip(a: float, b: float, c: float) -> None:
    q = quat_from_kuka_abc(a, b, c)
    a2, b2, c2 = (float(v) for v in kuka_abc_from_quat(q))
    assert _rot_err(quat_from_kuka_abc(a2, b2, c2), q) < 1e-9
    if abs(b) < 89.9:
        assert abs(b2 - b) < 1e-9
        assert abs((a2 - a + 180.0) % 360.0 - 180.0) < 1e-9
        assert abs((c2 - c + 180.0) % 360.0 - 180.0) < 1e-9


# -------------------------------------------------------------- text round trips

_coord = st.floats(-5000.0, 5000.0, allow_nan=False)
_speed = st.floats(0.0, 3000.0).map(lambda v: round(v, 6))
_power = st.floats(0.0, 6000.0).map(lambda v: round(v, 3))


@st.composite
def _programs(draw: st.DrawFn, *, rapid: bool) -> list[Waypoint]:
    n = draw(st.integers(1, 12))
    motions = draw(st.lists(st.sampled_from(["ptp", "lin", "circ"]), min_size=n, max_size=n))
    wps = []
    for m in motions:
        q = quat_normalize(draw(_unit))
        extra: dict = {}
        if rapid:
            extra["conf"] = tuple(draw(st.lists(st.integers(-4, 4), min_size=4, max_size=4)))
            extax = draw(st.lists(st.one_of(st.just(9e9), _coord), min_size=6, max_size=6))
            extra["extax"] = tuple(extax)
        else:
            extra["kuka_s"] = draw(st.integers(0, 7))
            extra["kuka_t"] = draw(st.integers(0, 63))
        wps.append(
            Waypoint(
                draw(_coord),
                draw(_coord),
                draw(_coord),
                tuple(float(x) for x in q),
                m,
                draw(_speed),
                draw(_power),
                **extra,
            )
        )
    return wps


def _assert_same(a: Waypoint, b: Waypoint, tol: float = 1e-9) -> None:
    assert a.motion == b.motion
    np.testing.assert_allclose([a.x_mm, a.y_mm, a.z_mm], [b.x_mm, b.y_mm, b.z_mm], atol=tol)
    assert _rot_err(a.quat_wxyz, b.quat_wxyz) < tol
    assert a.speed_mm_s == pytest.approx(b.speed_mm_s, abs=tol)
    assert a.laser_power_w == pytest.approx(b.laser_power_w, abs=tol)


@given(_programs(rapid=True))
@settings(max_examples=150, deadline=None)
def test_rapid_write_parse_write_parse(wps: list[Waypoint]) -> None:
    text = write_rapid("PT_TEST", "PRG-1", wps, ["header"])
    (first,) = parse_rapid(text, "a.mod")
    assert first.program_id == "PRG-1"
    assert len(first.waypoints) == len(wps)
    for orig, got in zip(wps, first.waypoints, strict=True):
        _assert_same(orig, got)
        assert got.conf == orig.conf
        np.testing.assert_allclose(got.extax, orig.extax, atol=1e-9)
    (second,) = parse_rapid(write_rapid("PT_TEST", first.program_id, first.waypoints), "b.mod")
    for a, b in zip(first.waypoints, second.waypoints, strict=True):
        _assert_same(a, b)
        assert (a.conf, a.extax) == (b.conf, b.extax)


@given(_programs(rapid=False))
@settings(max_examples=150, deadline=None)
def test_krl_write_parse_write_parse(wps: list[Waypoint]) -> None:
    src, dat = write_krl("PT_TEST", "PRG-1", wps, ["header"])
    first = parse_krl(src, dat, "a.src", "a.dat")
    assert first.program_id == "PRG-1"
    for orig, got in zip(wps, first.waypoints, strict=True):
        _assert_same(orig, got)
        assert (got.kuka_s, got.kuka_t) == (orig.kuka_s, orig.kuka_t)
    src2, dat2 = write_krl("PT_TEST", first.program_id, first.waypoints)
    second = parse_krl(src2, dat2)
    for a, b in zip(first.waypoints, second.waypoints, strict=True):
        _assert_same(a, b)
        assert (a.kuka_s, a.kuka_t) == (b.kuka_s, b.kuka_t)


def test_circ_mapping() -> None:
    """A run of circ waypoints pairs up (via, end); an unpaired one is its chord."""
    q = (1.0, 0.0, 0.0, 0.0)
    motions = ["lin", "circ", "circ", "circ", "lin", "circ"]
    wps = [Waypoint(float(i), 0.0, 0.0, q, m, 100.0) for i, m in enumerate(motions)]
    text = write_rapid("M", "P", wps)
    moves = [ln.split("!")[0].strip() for ln in text.splitlines() if "Move" in ln]
    assert [m.split(",")[0] for m in moves] == [
        "MoveL p0",
        "MoveC p1",
        "MoveL p3",  # the third circ has no partner: its chord, annotated motion="circ"
        "MoveL p4",
        "MoveL p5",
    ]
    assert moves[1].startswith("MoveC p1, p2,")
    src, _ = write_krl("M", "P", wps)
    assert "CIRC XP1, XP2 ;" in src
    assert [w.motion for w in parse_rapid(text)[0].waypoints] == motions


# ------------------------------------------------------------ real-world syntax

RAPID_HANDWRITTEN = """%%%
  VERSION:1
  LANGUAGE:ENGLISH
%%%
MODULE CellProgs(SYSMODULE)
  ! A hand-written module: built-in and declared speeds, \\V, \\Conc, Offs,
  ! a target split over two lines, strings with ! and ; in them.
  PERS tooldata tLaser := [TRUE,[[0,0,200],[1,0,0,0]],[2,[0,0,50],[1,0,0,0],0,0,0]];
  CONST speeddata vCut := [ 80.5, 500, 5000, 1000 ];
  CONST robtarget pHome := [[500,0,600],[0,0,1,0],[0,0,0,0],[9E9,9E9,9E9,9E9,9E9,9E9]];
  LOCAL CONST robtarget pA := [[100.25,-20,5.5],[0.70710678,0,0.70710678,0],
                               [-1,0,-1,1],[120.5,9E+09,9E9,9E9,9E9,9E9]];
  CONST robtarget pB := [[150,-20,5.5],[0.70710678,0,0.70710678,0],[-1,0,-1,1],[9E9,9E9,9E9,9E9,9E9,9E9]];

  PROC Bracket_A()
    TPWrite "start! cutting; now";
    MoveJ pHome, v1000, z50, tLaser;
    MoveL \\Conc, Offs(pA, 0, 0, 10), v100, z1, tLaser\\WObj:=wobjPart;
    MoveL pA, vCut, fine, tLaser\\WObj:=wobjPart;  ! posetrail: laser_power_w=1800
    MoveC [[125,-10,5.5],[0.70710678,0,0.70710678,0],[-1,0,-1,1],[9E9,9E9,9E9,9E9,9E9,9E9]], pB, vCut\\V:=75, z0, tLaser\\WObj:=wobjPart;
    SetDO doLaser, 0;
  ENDPROC

  PROC Helper()
    WaitTime 0.5;
  ENDPROC
ENDMODULE
"""  # noqa: E501


def test_rapid_handwritten_module() -> None:
    (prog,) = parse_rapid(RAPID_HANDWRITTEN, "cell.mod")
    assert prog.program_id == "Bracket_A"
    assert prog.aliases == ("Bracket_A", "CellProgs")
    wps = prog.waypoints
    assert [w.motion for w in wps] == ["ptp", "lin", "lin", "circ", "circ"]
    assert [w.speed_mm_s for w in wps] == [1000.0, 100.0, 80.5, 75.0, 75.0]
    assert (wps[1].x_mm, wps[1].z_mm) == (100.25, 15.5)  # Offs(pA, 0, 0, 10)
    assert wps[2].laser_power_w == 1800.0
    assert wps[2].conf == (-1, 0, -1, 1)
    assert wps[2].extax == (120.5, 9e9, 9e9, 9e9, 9e9, 9e9)
    assert wps[2].line == 19
    np.testing.assert_allclose(wps[2].quat_wxyz, [2**-0.5, 0, 2**-0.5, 0], atol=1e-8)
    assert wps[4].name == "pB"


KRL_SRC = """&ACCESS RVP\r
&REL 12\r
&PARAM TEMPLATE = C:\\KRC\\Roboter\\Template\\vorgabe\r
DEF Cover_B( )\r
;FOLD INI;%{PE}\r
  BAS(#INITMOV, 0)\r
;ENDFOLD (INI)\r
$APO.CDIS = 0.5\r
PTP XP1 C_PTP\r
BAS(#VEL_CP, 0.05)\r
LIN XP2 C_DIS\r
$VEL.CP=0.12 ; cutting speed, m/s\r
LIN {X 410.5, Y 20, Z 35, A 0, B 0, C 180, S 'B110', T 'B100010'} C_DIS\r
CIRC XP3, XP4 C_DIS\r
LIN XP4 ; posetrail: laser_power_w=2000\r
END\r
\r
DEF LocalHelper( )\r
  PTP XHOME\r
END\r
"""

KRL_DAT = """&ACCESS RVP
&REL 12
DEFDAT Cover_B PUBLIC
DECL E6POS XP1={X 400.0,Y 0.0,Z 200.0,A 0.0,B 0.0,C 180.0,S 6,T 27,E1 0.0,E2 0.0,E3 0.0,E4 0.0,E5 0.0,E6 0.0}
DECL E6POS XP2={X 400.0,Y 0.0,Z 35.0,A 0.0,B 0.0,C 180.0,S 6,T 27,E1 0.0,E2 0.0,E3 0.0,E4 0.0,E5 0.0,E6 0.0}
DECL GLOBAL E6POS XP3={X 420.0,Y 30.0,Z 35.0,A -90.0,B 0.0,C 180.0}
DECL POS XP4={X 410.5,Y 40.0,Z 35.0,A 0.0,B 90.0,C 0.0,S 2,T 35}
DECL FDAT FP1={TOOL_NO 1,BASE_NO 1,IPO_FRAME #BASE,POINT2[] " "}
DECL PDAT PPDAT1={VEL 100.0,ACC 100.0,APO_DIST 100.0}
ENDDAT
"""  # noqa: E501


def test_krl_handwritten_pair() -> None:
    prog = parse_krl(KRL_SRC, KRL_DAT, "Cover_B.src", "Cover_B.dat")
    assert prog.program_id == "Cover_B"
    wps = prog.waypoints
    assert [w.motion for w in wps] == ["ptp", "lin", "lin", "circ", "circ", "lin"]
    assert [w.speed_mm_s for w in wps] == [0.0, 50.0, 120.0, 120.0, 120.0, 120.0]
    assert (wps[0].kuka_s, wps[0].kuka_t, wps[0].kuka_e) == (6, 27, (0.0,) * 6)
    assert (wps[2].kuka_s, wps[2].kuka_t) == (6, 34)  # 'B110', 'B100010'
    assert (wps[4].kuka_s, wps[4].kuka_t) == (2, 35)
    assert wps[5].laser_power_w == 2000.0
    np.testing.assert_allclose(wps[0].quat_wxyz, [0, 1, 0, 0], atol=1e-15)
    np.testing.assert_allclose(quat_to_matrix(wps[4].quat_wxyz), _kuka_matrix(0, 90, 0), atol=1e-15)


# ------------------------------------------------------------------- errors

_GOOD_TARGET = "[[1,2,3],[1,0,0,0],[0,0,0,0],[9E9,9E9,9E9,9E9,9E9,9E9]]"


def _module(body: str, decls: str = "") -> str:
    return (
        f"MODULE M\n  CONST robtarget p1 := {_GOOD_TARGET};\n{decls}"
        f"  PROC Main()\n{body}  ENDPROC\nENDMODULE\n"
    )


@pytest.mark.parametrize(
    ("text", "where", "message"),
    [
        (_module("    MoveL p9, v100, fine, tool0;\n"), ":4:", "robtarget 'p9' is not declared"),
        (_module("    MoveAbsJ jHome, v100, fine, tool0;\n"), ":4:", "MoveAbsJ is not supported"),
        (_module("    IF x THEN\n    MoveL p1, v100, fine, tool0;\n    ENDIF\n"), ":4:", "IF"),
        (_module("    MoveL p1, vFast, fine, tool0;\n"), ":4:", "speeddata 'vFast'"),
        (_module("    MoveL p1, v100;\n"), ":4:", "needs ToPoint, Speed, Zone, Tool"),
        (
            _module("", "  CONST robtarget p2 := [[1,2,3],[2,0,0,0],[0,0,0,0],[0,0,0,0,0,0]];\n"),
            ":3:",
            "not a unit quaternion",
        ),
        (
            _module("", "  CONST robtarget p2 := [[1,2],[1,0,0,0],[0,0,0,0],[0,0,0,0,0,0]];\n"),
            ":3:",
            "must be [[x,y,z]",
        ),
        ("MODULE M\n  PROC Main()\n    WaitTime 1;\n  ENDPROC\nENDMODULE\n", "", "no PROC with"),
        ("MODULE M\n  PROC Main()\n    MoveL p1, v100, fine, tool0;\n", ":2:", "without ENDPROC"),
    ],
)
def test_rapid_errors_name_file_and_line(text: str, where: str, message: str) -> None:
    with pytest.raises(ProgramFileError, match=re.escape(f"bad.mod{where}") + ".*") as info:
        parse_rapid(text, "bad.mod")
    assert message in str(info.value)
    assert isinstance(info.value, UsageError)  # the CLI maps it to exit code 2


@pytest.mark.parametrize(
    ("src", "dat", "where", "message"),
    [
        ("DEF P( )\nLIN XP9\nEND\n", "", "p.src:2", "'XP9' is not declared"),
        ("DEF P( )\nPTP HOME\nEND\n", "DECL E6AXIS HOME={A1 0,A2 -90}\n", "p.src:2", "axis-spec"),
        ("DEF P( )\nCIRC XP1, XP1, CA 90\nEND\n", "", "p.src:2", "circular angle"),
        ("DEF P( )\nFOR I=1 TO 3\nEND\n", "", "p.src:2", "FOR is not supported"),
        ("DEF P( )\nLIN_REL {X 10}\nEND\n", "", "p.src:2", "LIN_REL is not supported"),
        ("LIN XP1\n", "", "p.src:1", "expected DEF"),
        (
            "DEF P( )\nLIN XP1\nEND\n",
            "DECL E6POS XP1={X 1,Y 2,Z 3,A 0,B 0}\n",
            "p.src:2",
            "lacks C",
        ),
        ("DEF P( )\nEND\n", "", "p.src", "has no PTP / LIN / CIRC"),
        (
            "DEF P( )\nLIN XP1\nEND\n",
            "x\nDECL E6POS XP1={X 1,Y 2,Z 3 A 0}\n",
            "p.dat:2",
            "cannot read",
        ),
    ],
)
def test_krl_errors_name_file_and_line(src: str, dat: str, where: str, message: str) -> None:
    with pytest.raises(ProgramFileError) as info:
        parse_krl(src, dat, "p.src", "p.dat")
    assert str(info.value).startswith(where)
    assert message in str(info.value)


# ---------------------------------------------------------------- identifiers


@pytest.mark.parametrize(
    "part_id",
    ["SN-2025-000123", "../../etc/passwd", "a\nMoveL p0;", "", "Ünïcödé-7", "9" * 200, "___"],
)
def test_export_stems_are_identifiers(part_id: str) -> None:
    stem = export_stem(part_id, 0, "0123456789abcdef")
    assert is_identifier(stem, 24), stem
    assert is_identifier(make_identifier(part_id), 24)


def test_export_stems_keep_reruns_logs_and_folded_ids_apart() -> None:
    stems = {
        export_stem("A-1", 0, "00000000000000aa"),
        export_stem("A-1", 1, "00000000000000aa"),  # a re-run in the same log
        export_stem("A-1", 0, "00000000000000bb"),  # the same part in another log
        export_stem("A_1", 0, "00000000000000aa"),  # folds to the same identifier
        export_stem("A/1", 0, "00000000000000aa"),
    }
    assert len(stems) == 5
    assert export_stem("A-1", 0, "00000000000000aa") == export_stem("A-1", 0, "00000000000000aa")
