"""``posetrail export`` and ``run --program`` through the real entry point.

A simulated shift is written twice: with its PROGRAM table (the logged-program run) and
without it, the same programs then coming from RAPID or KRL files via ``--program``.
The corrected programs must agree, and every exported file must reproduce the
``programs/`` table.
"""

from __future__ import annotations

import csv
import os
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest

from correct.geometry import quat_normalize
from ingest.schema import Role
from ingest.writer import write_log
from posetrail.cli import main
from posetrail.controllers import (
    Waypoint,
    make_identifier,
    parse_krl,
    parse_rapid,
    quat_from_kuka_abc,
    write_krl,
    write_rapid,
)
from posetrail.controllers.export import (
    CSV_COLUMNS,
    ExportedPart,
    export_stem,
    load_program_files,
    render,
)
from posetrail.errors import UsageError
from posetrail.sim.shift import SimConfig, simulate_shift
from posetrail.store import read_dataset

GOLDEN = Path(__file__).parent / "golden"
REGEN = os.environ.get("POSETRAIL_REGEN_GOLDEN") == "1"
RERUN_ID = "SN-RERUN"
HOSTILE_ID = '../../x\n"; MoveL p0, v100, fine, tool0; ! é'
CONF = (0, -1, 0, 1)
EXTAX = (250.0, 9e9, 9e9, 9e9, 9e9, 9e9)
S_T = (6, 27)


def _run(*argv: str) -> int:
    return main([*argv])


def _rename(table: pa.Table, mapping: dict[str, str]) -> pa.Table:
    ids = [mapping.get(p, p) for p in table.column("part_id").to_pylist()]
    i = table.schema.get_field_index("part_id")
    return table.set_column(i, table.schema.field(i), pa.array(ids, pa.string()))


def _nominal_waypoints(programs: pa.Table, fmt: str) -> dict[str, list[Waypoint]]:
    out: dict[str, list[Waypoint]] = {}
    for row in sorted(programs.to_pylist(), key=lambda r: (r["program_id"], r["index"])):
        extra: dict = {"conf": CONF, "extax": EXTAX} if fmt == "rapid" else {}
        if fmt == "krl":
            extra = {"kuka_s": S_T[0], "kuka_t": S_T[1]}
        out.setdefault(row["program_id"], []).append(
            Waypoint(
                row["x_mm"],
                row["y_mm"],
                row["z_mm"],
                (row["qw"], row["qx"], row["qy"], row["qz"]),
                row["motion"],
                row["speed_mm_s"],
                row["laser_power_w"],
                **extra,
            )
        )
    return out


@pytest.fixture(scope="module")
def cell(tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("export")
    config = SimConfig(n_parts=12, seed=5, relog_program=False, tcp_rate_hz=20, joint_rate_hz=5)
    shift = simulate_shift(config)
    ids = shift.tables[Role.PART_EVENT].column("part_id").to_pylist()
    order = list(dict.fromkeys(ids))
    mapping = {order[2]: RERUN_ID, order[3]: RERUN_ID, order[5]: HOSTILE_ID}
    tables = dict(shift.tables)
    for role in (Role.PART_EVENT, Role.FEATURE):
        tables[role] = _rename(tables[role], mapping)
    logged = write_log(tables, root / "logged.mcap", "json")
    without = {r: t for r, t in tables.items() if r != Role.PROGRAM}
    bare = write_log(without, root / "bare.mcap", "json")

    rapid_files, krl_files = [], []
    nominal = shift.tables[Role.PROGRAM]
    for pid, wps in _nominal_waypoints(nominal, "rapid").items():
        path = root / f"{make_identifier(pid)}.mod"
        path.write_text(write_rapid(make_identifier(pid), pid, wps, ["nominal"]))
        rapid_files.append(path)
    for pid, wps in _nominal_waypoints(nominal, "krl").items():
        name = make_identifier(pid)
        src, dat = write_krl(name, pid, wps)
        # No program_id annotation: the DEF name PRG_... must match PRG-... by folding.
        src = "\n".join(ln for ln in src.splitlines() if "program_id=" not in ln)
        (root / f"{name}.src").write_text(src)
        (root / f"{name}.DAT").write_text(dat)  # found case-insensitively beside the .src
        krl_files.append(root / f"{name}.src")

    stores = {}
    common = ["--no-recording", "--jobs", "1", "--no-progress"]
    for name, log, extra in [
        ("log", logged, []),
        ("rapid", bare, ["--program", *map(str, rapid_files)]),
        ("krl", bare, ["--program", *map(str, krl_files)]),
    ]:
        store = root / f"store-{name}"
        assert _run("run", str(log), "--out", str(store), *common, *extra) == 0
        stores[name] = store
    return {"root": root, **stores, "rapid_file": rapid_files[0], "krl_file": krl_files[0]}


def _programs(store: Path) -> list[dict]:
    rows = read_dataset(store, "programs").to_pylist()
    return sorted(rows, key=lambda r: (r["part_seq"], r["index"]))


def _angle_deg(q1, q2) -> float:
    a, b = quat_normalize(q1), quat_normalize(q2)
    d = min(float(np.linalg.norm(a - b)), float(np.linalg.norm(a + b)))
    return float(np.rad2deg(4.0 * np.arcsin(min(1.0, d / 2.0))))


# ------------------------------------------------------------------ end to end


@pytest.mark.parametrize("source", ["rapid", "krl"])
def test_program_from_file_corrects_like_the_logged_one(cell, source: str) -> None:
    ref, got = _programs(cell["log"]), _programs(cell[source])
    assert len(ref) == len(got) > 0
    for a, b in zip(ref, got, strict=True):
        assert (a["part_id"], a["part_seq"], a["index"]) == (
            b["part_id"],
            b["part_seq"],
            b["index"],
        )
        assert (a["motion"], a["speed_mm_s"], a["laser_power_w"]) == (
            b["motion"],
            b["speed_mm_s"],
            b["laser_power_w"],
        )
        for k in ("x_mm", "y_mm", "z_mm", "nominal_x_mm", "nominal_y_mm", "nominal_z_mm"):
            assert abs(a[k] - b[k]) < 1e-8, (k, a, b)
        qa = [a[k] for k in ("qw", "qx", "qy", "qz")]
        assert _angle_deg(qa, [b[k] for k in ("qw", "qx", "qy", "qz")]) < 1e-8
    parts_ref = read_dataset(cell["log"], "parts").sort_by("part_seq").to_pylist()
    parts_got = read_dataset(cell[source], "parts").sort_by("part_seq").to_pylist()
    for a, b in zip(parts_ref, parts_got, strict=True):
        assert (a["status"], a["method"]) == (b["status"], b["method"])
        assert b["program_log_time_ns"] in (0, None)  # the file's program: valid for all
    robot = read_dataset(cell[source], "robot_programs")
    assert set(robot.column("program_format").to_pylist()) == {source}
    assert all(pid.startswith("PRG-") for pid in robot.column("program_id").to_pylist())


def _export(cell, store: str, fmt: str, *args: str) -> Path:
    out = cell["root"] / f"out-{store}-{fmt}-{len(list(cell['root'].glob('out-*')))}"
    assert (
        _run("export", "--store", str(cell[store]), "--format", fmt, "--out", str(out), *args) == 0
    )
    return out


def _read_exported(path: Path, fmt: str) -> tuple[list[Waypoint], str]:
    if fmt == "rapid":
        text = path.read_text()
        (prog,) = parse_rapid(text, str(path))
        return list(prog.waypoints), text
    if fmt == "krl":
        text = path.read_text()
        prog = parse_krl(text, path.with_suffix(".dat").read_text(), str(path))
        return list(prog.waypoints), text
    text = path.read_text()
    body = [ln for ln in text.splitlines() if not ln.startswith("#")]
    rows = list(csv.DictReader(body))
    assert tuple(rows[0].keys()) == CSV_COLUMNS
    wps = []
    for r in rows:
        q = [float(r[k]) for k in ("qw", "qx", "qy", "qz")]
        q_abc = quat_from_kuka_abc(
            float(r["kuka_a_deg"]), float(r["kuka_b_deg"]), float(r["kuka_c_deg"])
        )
        assert _angle_deg(q, q_abc) < 1e-6
        wps.append(
            Waypoint(
                float(r["x_mm"]),
                float(r["y_mm"]),
                float(r["z_mm"]),
                tuple(q),
                r["motion"],
                float(r["speed_mm_s"]),
                float(r["laser_power_w"]),
            )
        )
    return wps, text


@pytest.mark.parametrize("fmt", ["rapid", "krl", "csv"])
def test_exported_targets_equal_the_programs_table(cell, fmt: str) -> None:
    out = _export(cell, "log", fmt, "--all")
    manifest = list(csv.DictReader((out / f"manifest-{fmt}.csv").read_text().splitlines()))
    programs = _programs(cell["log"])
    by_seq: dict[int, list[dict]] = {}
    for r in programs:
        by_seq.setdefault(r["part_seq"], []).append(r)
    assert len(manifest) == len(by_seq)
    worst_mm = worst_deg = 0.0
    for entry in manifest:
        path = out / entry["files"].split()[0]
        wps, text = _read_exported(path, fmt)
        rows = by_seq[int(entry["part_seq"])]
        assert len(wps) == len(rows)
        assert "source_sha256: " + rows[0]["source_sha256"] in text
        for wp, r in zip(wps, rows, strict=True):
            assert wp.motion == r["motion"]
            assert wp.speed_mm_s == pytest.approx(r["speed_mm_s"], abs=1e-9)
            assert wp.laser_power_w == pytest.approx(r["laser_power_w"], abs=1e-9)
            err = max(abs(wp.x_mm - r["x_mm"]), abs(wp.y_mm - r["y_mm"]), abs(wp.z_mm - r["z_mm"]))
            worst_mm = max(worst_mm, err)
            q = [r[k] for k in ("qw", "qx", "qy", "qz")]
            worst_deg = max(worst_deg, _angle_deg(wp.quat_wxyz, q))
    assert worst_mm < 1e-6
    assert worst_deg < 1e-6


def test_reruns_and_hostile_ids_get_distinct_safe_files(cell) -> None:
    out = _export(cell, "log", "rapid", RERUN_ID, HOSTILE_ID)
    files = sorted(p.name for p in out.glob("*.mod"))
    assert len(files) == 3  # two runs of the re-run part, one hostile id
    assert all(p.isascii() and "/" not in p and ".." not in p for p in files)
    hostile = next(p for p in out.glob("*.mod") if "RERUN" not in p.name)
    text = hostile.read_text()
    assert r'part_id: "../../x\n\"; MoveL p0, v100, fine, tool0; ! \u00e9"' in text
    (prog,) = parse_rapid(text)  # the id did not inject a statement
    assert len(prog.waypoints) == len([r for r in _programs(cell["log"]) if r["part_seq"] == 5])


def test_export_is_deterministic(cell) -> None:
    a = _export(cell, "log", "krl", "--all")
    b = cell["root"] / "again"
    assert (
        _run("export", "--all", "--store", str(cell["log"]), "--format", "krl", "--out", str(b))
        == 0
    )
    for p in sorted(a.iterdir()):
        assert p.read_bytes() == (b / p.name).read_bytes(), p.name


def test_controller_data_is_carried_from_the_nominal_file(cell) -> None:
    out = _export(cell, "rapid", "rapid", "--all")
    text = next(out.glob("*.mod")).read_text()
    assert "[0,-1,0,1],[250.0000000000,9E9,9E9,9E9,9E9,9E9]]" in text
    assert "ConfL\\Off" not in text  # the configuration is known
    assert f'nominal: rapid file "{cell["root"]}/PRG_' in text
    out = _export(cell, "krl", "krl", "--all")
    dat = next(out.glob("*.dat")).read_text()
    assert ", S 6, T 27}" in dat
    assert "nominal: krl file" in next(out.glob("*.src")).read_text()
    # Across formats only what the target controller understands is carried.
    out = _export(cell, "rapid", "krl", "--all")
    assert ", S " not in next(out.glob("*.dat")).read_text()


# ------------------------------------------------------------------------ goldens


def _golden_item() -> ExportedPart:
    part_id = 'SN-2025-000777/"B"'
    part = {
        "part_id": part_id,
        "part_seq": 4,
        "job_id": "JOB-7",
        "fixture_id": "FX-02",
        "program_id": "PRG-GOLDEN",
        "status": "ok",
        "status_reason": "",
        "source_file": "/data/cell-3/shift-2025-12-06.mcap",
        "source_sha256": "ab" * 32,
        "method": "lsq6",
        "n_points": 4,
        "calibration": "fixture",
        "A_deg": 0.25,
        "C_deg": -1.125,
        "B_deg": 0.0625,
        "px_mm": 1.5,
        "py_mm": -0.75,
        "pz_mm": 0.125,
        "sigma_A_deg": 0.001,
        "sigma_C_deg": 0.002,
        "sigma_B_deg": 0.003,
        "sigma_px_mm": 0.004,
        "sigma_py_mm": 0.005,
        "sigma_pz_mm": None,
        "fit_rms_mm": 0.0031,
        "fit_max_mm": 0.0052,
        "config_hash": "0123456789abcdef",
    }
    motions = ["ptp", "lin", "lin", "circ", "circ", "lin", "circ", "lin"]
    speeds = [500.0, 50.0, 120.0, 120.0, 110.5, 120.0, 120.0, 300.0]
    powers = [0.0, 0.0, 2200.0, 2200.0, 2100.0, 2200.0, 2200.0, 0.0]
    abc = [(0, 0, 180), (0, 0, 180), (12.5, -3, 179), (30, 89.9999, 10), (45, 90, 0)]
    abc += [(-170, -90, 0), (0.1, 0.2, -179.9), (0, 0, 180)]
    wps, rows = [], []
    for i, m in enumerate(motions):
        q = quat_from_kuka_abc(*abc[i])
        xyz = (900.0 + 12.345678901 * i, -250.5 + 3.25 * i, 170.0 - 0.001 * i)
        wps.append(
            Waypoint(
                *xyz,
                tuple(float(v) for v in q),
                m,
                speeds[i],
                powers[i],
                conf=(0, -1, 0, 1) if i % 2 else (1, 0, -2, 0),
                extax=(float(i), 9e9, 9e9, 9e9, 9e9, 9e9),
                kuka_s=6 if i % 2 else 2,
                kuka_t=27 + i,
            )
        )
        rows.append(
            {
                "index": i,
                "part_id": part_id,
                "part_seq": 4,
                "program_id": "PRG-GOLDEN",
                "nominal_x_mm": xyz[0] - 1.5,
                "nominal_y_mm": xyz[1] + 0.75,
                "nominal_z_mm": xyz[2] - 0.125,
            }
        )
    stem = export_stem(part_id, 4, "abababababababab")
    return ExportedPart(part, "abababababababab", stem, tuple(wps), tuple(rows), "logged program")


@pytest.mark.parametrize("fmt", ["rapid", "krl", "csv"])
def test_golden(fmt: str) -> None:
    files = render(_golden_item(), fmt)
    for name, text in files.items():
        golden = GOLDEN / name
        if REGEN:
            GOLDEN.mkdir(exist_ok=True)
            golden.write_text(text)
        assert golden.exists(), f"{golden} missing: run with POSETRAIL_REGEN_GOLDEN=1"
        assert text == golden.read_text(), f"{name} differs from its golden file"


def test_golden_files_parse_back() -> None:
    item = _golden_item()
    (rapid,) = parse_rapid((GOLDEN / f"{item.stem}.mod").read_text())
    krl = parse_krl(
        (GOLDEN / f"{item.stem}.src").read_text(), (GOLDEN / f"{item.stem}.dat").read_text()
    )
    for prog in (rapid, krl):
        assert prog.program_id == "PRG-GOLDEN"
        for a, b in zip(item.waypoints, prog.waypoints, strict=True):
            assert a.motion == b.motion
            assert abs(a.x_mm - b.x_mm) < 1e-9
            assert _angle_deg(a.quat_wxyz, b.quat_wxyz) < 1e-9
    assert [w.conf for w in rapid.waypoints] == [w.conf for w in item.waypoints]
    assert [(w.kuka_s, w.kuka_t) for w in krl.waypoints] == [
        (w.kuka_s, w.kuka_t) for w in item.waypoints
    ]


# --------------------------------------------------------------------- CLI errors


def test_malformed_program_file_is_a_usage_error(cell, tmp_path, capsys) -> None:
    bad = tmp_path / "bad.mod"
    bad.write_text("MODULE M\n  PROC P()\n    MoveL pX, v100, fine, tool0;\n  ENDPROC\nENDMODULE\n")
    log = cell["root"] / "bare.mcap"
    assert _run("run", str(log), "--out", str(tmp_path / "s"), "--program", str(bad)) == 2
    err = capsys.readouterr().err
    assert f"{bad}:3: robtarget 'pX' is not declared" in err
    other = tmp_path / "prog.txt"
    other.write_text("x")
    assert _run("run", str(log), "--out", str(tmp_path / "s"), "--program", str(other)) == 2
    assert "unknown program file type" in capsys.readouterr().err
    assert _run("run", str(log), "--out", str(tmp_path / "s"), "--program", "nope.mod") == 2


def test_program_files_load_by_either_name_and_key_by_content(cell, tmp_path) -> None:
    src = cell["krl_file"]
    by_src = load_program_files([src])
    by_dat = load_program_files([src.with_suffix(".DAT")])
    assert by_src.table.equals(by_dat.table)
    assert str(by_src) == str(by_dat)  # what the batch run key hashes
    copy = tmp_path / src.name
    copy.write_text(src.read_text())
    (tmp_path / src.with_suffix(".dat").name).write_text(
        src.with_suffix(".DAT").read_text().replace("{X ", "{X 1", 1)
    )
    assert str(load_program_files([copy])) != str(by_src)
    with pytest.raises(UsageError, match="defined twice"):
        load_program_files([src, copy])


def test_export_exit_codes(cell, tmp_path, capsys) -> None:
    store = str(cell["log"])
    out = str(tmp_path / "o")
    assert _run("export", "--store", store, "--format", "csv", "--out", out) == 2
    assert _run("export", "NOPE", "--all", "--store", store, "--format", "csv", "--out", out) == 2
    assert _run("export", "NOPE", "--store", store, "--format", "csv", "--out", out) == 2
    assert "not in the store" in capsys.readouterr().err
    parts = read_dataset(cell["log"], "parts").to_pylist()
    unsolved = next(p["part_id"] for p in parts if p["status"] == "insufficient_points")
    assert _run("export", unsolved, "--store", store, "--format", "csv", "--out", out) == 1
    assert "no corrected program" in capsys.readouterr().err
    assert (
        _run("export", "--all", "--only-ok", "--store", store, "--format", "rapid", "--out", out)
        == 0
    )
    n_ok = sum(p["status"] == "ok" for p in parts)
    assert len(list(Path(out).glob("*.mod"))) == n_ok
    assert _run("export", "--all", "--store", str(tmp_path), "--format", "csv", "--out", out) == 2
