"""Surface points (touch searches) in a recording, read back with rerun's own reader.

Each surface point is a cyan point at its measured contact with its signed residual as
the label, and a short arrow from there along its face's normal, in the part's nominal
frame ``{O}``; the part's ``dofs`` and the parameters held at 0 are where a reviewer reads
its offsets. Built from the test builders (a part mixing point features and a 2+1+1
pattern beside a point-only part), then end to end: a simulated cell log with touch
patterns (:mod:`posetrail.sim.touch`) through ``posetrail run`` and ``trace``, and the
trace's 3-D view shot in the headless viewer.
"""

from __future__ import annotations

import io
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pytest

from correct import schema
from posetrail.sim.touch import pattern_features
from replay import RecordingSummary, write_recording
from replay.entities import _CYAN, _GREEN, _RED, held_dofs, normal_arrow_mm
from tests.replay.builders import PROV, Tables, build_tables, feature_rows, part_row
from tests.replay.test_recording import LINEAGE, _at, _batches, _cleared_at, _column

PART = "/world/part"
FEATURES = f"{PART}/nominal/features"
POSETRAIL = Path(sys.executable).parent / "posetrail"
PLATE = (400.0, 300.0, 50.0)
# Signed residuals of the 2+1+1 searches (two on y = 0, one on x = 0, one on top); the
# last one is rejected as an outlier.
RESIDUALS = (0.012, -0.007, 1e-16, 0.3)
SHIFT_OF_O = np.array([1.0, 2.0, 0.0])  # part_row's px, py, pz (and identity rotation)


def _surface_rows(part_id: str, seq: int) -> list[dict[str, Any]]:
    rows = []
    for (fid, p, n), r in zip(pattern_features("2+1+1", *PLATE), RESIDUALS, strict=True):
        fitted = p + SHIFT_OF_O  # the foot on the fitted face
        measured = fitted + r * n
        rows.append(
            {
                "part_id": part_id,
                "part_seq": seq,
                "feature_id": fid,
                "log_time_ns": 1,
                **{f"nominal_{c}_mm": float(p[i]) for i, c in enumerate("xyz")},
                **{f"measured_{c}_mm": float(measured[i]) for i, c in enumerate("xyz")},
                **{f"fitted_{c}_mm": float(fitted[i]) for i, c in enumerate("xyz")},
                "sigma_mm": 0.001,
                "residual_mm": r,
                "outlier": r == RESIDUALS[-1],
                "kind": "surface",
                **{f"normal_{c}": float(n[i]) for i, c in enumerate("xyz")},
                **PROV,
            }
        )
    return rows


def mixed_tables() -> Tables:
    """``MIX-1`` (seq 0): two holes and a 2+1+1 pattern, ``dofs`` C,px,py,pz (A and B
    held at 0, null sigmas); ``P-1`` (seq 1): the builders' point-only part, whose
    features have no ``kind`` (null: a table from before surface points)."""
    t = build_tables()
    mix = part_row(
        "MIX-1",
        0,
        method="surface",
        dofs="C,px,py,pz",
        A_deg=0.0,
        B_deg=0.0,
        sigma_A_deg=None,
        sigma_B_deg=None,
        n_outliers=1,
    )
    points = [r | {"kind": "point"} for r in feature_rows("MIX-1", 0)[:2]]
    parts = pa.Table.from_pylist([mix, part_row("P-1", 1)], schema=schema.PARTS)
    features = pa.Table.from_pylist(
        [*points, *_surface_rows("MIX-1", 0), *feature_rows("P-1", 1)], schema=schema.FEATURES
    )
    return Tables(parts, features, t.programs.slice(0, 0), t.path.slice(0, 0))


@pytest.fixture(scope="module")
def mixed(tmp_path_factory: pytest.TempPathFactory) -> tuple[RecordingSummary, dict[str, Any]]:
    import rerun as rr

    rr.set_strict_mode(True)
    summary = write_recording(
        tmp_path_factory.mktemp("surface") / "mixed.rrd", **mixed_tables().kwargs(), lineage=LINEAGE
    )
    return summary, _batches(summary.path)


def _arrow_length(batches: dict[str, Any]) -> float:
    ((note,),) = _column(batches["/notes/replay"], "TextDocument:text")
    vectors = np.asarray(_at(batches[f"{FEATURES}/normals"], "Arrows3D:vectors", 0))
    length = float(np.linalg.norm(vectors, axis=1)[0])
    assert f"({length:g} mm long)" in note  # the notes say how long the arrows are
    return length


def test_normals_are_arrows_from_the_measured_points_in_O(mixed: tuple[Any, Any]) -> None:
    _, batches = mixed
    surf = _surface_rows("MIX-1", 0)
    measured = np.array([[r[f"measured_{c}_mm"] for c in "xyz"] for r in surf])
    normal = np.array([[r[f"normal_{c}"] for c in "xyz"] for r in surf])
    origins = _at(batches[f"{FEATURES}/normals"], "Arrows3D:origins", 0)
    np.testing.assert_allclose(origins, measured, atol=1e-4)  # float32 in the file
    length = _arrow_length(batches)
    assert 10.0 <= length <= 60.0
    vectors = _at(batches[f"{FEATURES}/normals"], "Arrows3D:vectors", 0)
    # In {O} (the entity sits under the part's `nominal` frame, T_W_O = 90° about z): the
    # x = 0 face's normal is -x here, not the -y it is in {W}.
    np.testing.assert_allclose(vectors, normal * length, atol=1e-5)
    assert vectors[2] == [-length, 0.0, 0.0] and vectors[3] == [0.0, 0.0, length]
    colours = _at(batches[f"{FEATURES}/normals"], "Arrows3D:colors", 0)
    cyan, red = (int.from_bytes(bytes((*c, 255)), "big") for c in (_CYAN, _RED))
    assert colours == [cyan, cyan, cyan, red]  # the rejected search stands out
    assert _at(batches[f"{FEATURES}/normals"], "feature_id", 0) == [r["feature_id"] for r in surf]
    # The ×100 residual arrows of surface points run along the normal too.
    residual_vectors = np.asarray(_at(batches[f"{FEATURES}/residuals"], "Arrows3D:vectors", 0))
    np.testing.assert_allclose(
        residual_vectors[2:], normal * np.array(RESIDUALS)[:, None] * 100, atol=1e-4
    )


def test_surface_points_are_labelled_with_signed_residuals(mixed: tuple[Any, Any]) -> None:
    _, batches = mixed
    labels = _at(batches[f"{FEATURES}/surface"], "Points3D:labels", 0)
    assert labels == ["T211_1 +0.012 mm", "T211_2 -0.007 mm", "T211_3 ±0.000 mm"]
    assert _at(batches[f"{FEATURES}/surface"], "residual_mm", 0) == pytest.approx(RESIDUALS[:3])
    assert _at(batches[f"{FEATURES}/surface"], "kind", 0) == ["surface"] * 3
    # Point features keep their own entity, colour and unsigned labels.
    assert _at(batches[f"{FEATURES}/measured"], "Points3D:labels", 0) == [
        "hole 0 0.010 mm",
        "hole 1 0.010 mm",
    ]
    (surface_colour,) = _at(batches[f"{FEATURES}/surface"], "Points3D:colors", 0)
    (point_colour,) = _at(batches[f"{FEATURES}/measured"], "Points3D:colors", 0)
    assert surface_colour == int.from_bytes(bytes((*_CYAN, 255)), "big")
    assert point_colour == int.from_bytes(bytes((*_GREEN, 255)), "big")
    # A rejected search is with the other rejected features, sign and all.
    assert _at(batches[f"{FEATURES}/outliers"], "Points3D:labels", 0) == [
        "T211_4 outlier +0.300 mm"
    ]
    # The nominal points: every feature, both kinds.
    assert len(_at(batches[f"{FEATURES}/nominal"], "Points3D:positions", 0)) == 6
    # The point-only part next: no surface point lingers from the one before.
    for entity in ("surface", "normals"):
        assert _cleared_at(batches[f"{FEATURES}/{entity}"], 1), entity
    assert len(_at(batches[f"{FEATURES}/measured"], "Points3D:labels", 1)) == 3


def test_dofs_in_the_part_info_and_status(mixed: tuple[Any, Any]) -> None:
    _, batches = mixed
    assert _at(batches[PART], "dofs", 0) == ["C,px,py,pz"]
    assert _at(batches[PART], "dofs", 1) == ["-"]  # P-1 has none (a table from before)
    text = [t for (t,) in _column(batches["/status"], "TextLog:text")]
    assert text == ["MIX-1: ok [surface, held A,B]", "P-1: ok [lsq6]"]


def test_trace_summary_shows_dofs_held_parameters_and_kinds(tmp_path: Path) -> None:
    t = mixed_tables()
    one = t.kwargs() | {"parts": t.parts.slice(0, 1)}
    summary = write_recording(tmp_path / "trace.rrd", **one, lineage=LINEAGE, layout="part")
    batches = _batches(summary.path)
    ((doc,),) = _column(batches["/part/summary"], "TextDocument:text")
    assert "dofs **C,px,py,pz** · held at 0: A, B" in doc
    assert "| A_deg | held at 0 |  |" in doc  # no value, no sigma
    assert "| B_deg | held at 0 |  |" in doc
    assert "| C_deg | -0.02 | 0.001 |" in doc
    assert "| px_mm | 1 | 0.01 |" in doc
    assert "| feature | kind | residual (mm) | |" in doc
    for row in (
        "| hole 0 | point | 0.01 |  |",
        "| T211_1 | surface | +0.012 |  |",
        "| T211_2 | surface | -0.007 |  |",
        "| T211_3 | surface | ±0 |  |",
        "| T211_4 | surface | +0.3 | outlier |",
    ):
        assert row in doc, row
    ((bars,),) = _column(batches["/part/residual_mm"], "BarChart:values")
    assert bars["buffer"] == pytest.approx([0.01, 0.01, 0.012, -0.007, 0.0, 0.3])  # signed
    assert f"{part_path('MIX-1')}/nominal/features/normals" in summary.entity_paths


def part_path(part_id: str) -> str:
    from replay import part_entity_path

    return part_entity_path(part_id)


def test_tables_from_before_surface_points(tmp_path: Path) -> None:
    """No kind, no normals, no dofs: every feature a point, nothing held."""
    t = build_tables()
    old = t.kwargs() | {
        "features": t.features.drop_columns(["kind", "normal_x", "normal_y", "normal_z"]),
        "parts": t.parts.drop_columns(["dofs", "dof_locked"]),
    }
    summary = write_recording(tmp_path / "old.rrd", **old, lineage=LINEAGE)
    assert not [e for e in summary.entity_paths if e.endswith(("/surface", "/normals"))]
    batches = _batches(summary.path)
    assert _at(batches[f"{FEATURES}/measured"], "kind", 0) == ["point"] * 3
    # A normal without a kind is a surface point (the contract's definition).
    features = t.features.drop_columns(["kind"])
    for c, v in zip("xyz", (0.0, 0.0, 1.0), strict=True):
        at = features.schema.get_field_index(f"normal_{c}")
        features = features.set_column(at, f"normal_{c}", pa.array([v] * features.num_rows))
    summary = write_recording(
        tmp_path / "normals.rrd", **(t.kwargs() | {"features": features}), lineage=LINEAGE
    )
    assert f"{FEATURES}/normals" in summary.entity_paths


def test_held_dofs_and_arrow_length() -> None:
    assert held_dofs("") == ()
    assert held_dofs("px") == ("A", "C", "B", "py", "pz")  # the contract's order
    assert held_dofs("A,C,px,py,pz") == ("B",)
    assert held_dofs("A,C,B,px,py,pz") == ()
    assert normal_arrow_mm((400.0, 300.0, 50.0)) == 50.0
    assert normal_arrow_mm((40.0, 30.0, 5.0)) == 10.0  # never shorter
    assert normal_arrow_mm((4000.0, 3000.0, 50.0)) == 60.0  # nor longer
    assert normal_arrow_mm(None) == 50.0


# --------------------------------------------------------------------------- end to end

PATTERNS = {0: "3-2-1", 2: "2+1+1", 3: "1d", 5: "3d"}


def _cli(*args: str, cwd: Path) -> None:
    done = subprocess.run(
        [str(POSETRAIL), *args], cwd=cwd, capture_output=True, text=True, timeout=120, check=False
    )
    assert done.returncode == 0, f"posetrail {' '.join(args)}:\n{done.stdout}\n{done.stderr}"


@pytest.fixture(scope="module")
def touch_run(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """A six-part cell log (ROS 2), four parts touch-sensed, through `posetrail run`."""
    from posetrail.sim import SimConfig, simulate_shift
    from posetrail.sim.cell import write_cell_log
    from posetrail.sim.touch import add_normals, touch_shift

    work = tmp_path_factory.mktemp("touch")
    plain = simulate_shift(SimConfig(n_parts=6, seed=3, relog_program=False))
    touched = touch_shift(plain, PATTERNS, seed=1, sigma_mm=0.001)
    cell = write_cell_log(touched.shift, work / "cell", "ros2")
    add_normals(cell, touched.normals)
    _cli(
        "run", str(cell.log_path), "--out", "store", "--no-progress",
        "--config", str(cell.config_path), "--program", *map(str, cell.program_paths), cwd=work,
    )  # fmt: skip
    (rrd,) = sorted((work / "store" / "recordings").glob("*.rrd"))
    truth = touched.shift.truth.to_pylist()
    return {"work": work, "rrd": rrd, "touched": touched, "truth": truth}


@pytest.mark.slow
def test_touch_parts_end_to_end(touch_run: dict[str, Any]) -> None:
    batches = _batches(touch_run["rrd"])
    normals = {
        fid: n for by_fid in touch_run["touched"].normals.values() for fid, n in by_fid.items()
    }
    length = _arrow_length(batches)
    for seq in range(len(touch_run["truth"])):
        if seq not in PATTERNS:
            assert _cleared_at(batches[f"{FEATURES}/normals"], seq)
            continue
        fids = _at(batches[f"{FEATURES}/normals"], "feature_id", seq)
        assert len(fids) == {"3-2-1": 6, "2+1+1": 4, "1d": 1, "3d": 3}[PATTERNS[seq]]
        vectors = _at(batches[f"{FEATURES}/normals"], "Arrows3D:vectors", seq)
        np.testing.assert_allclose(vectors, [np.multiply(normals[f], length) for f in fids])
        origins = _at(batches[f"{FEATURES}/normals"], "Arrows3D:origins", seq)
        positions = _at(batches[f"{FEATURES}/surface"], "Points3D:positions", seq)
        assert origins == positions  # the arrows start at the measured contacts
        labels = _at(batches[f"{FEATURES}/surface"], "Points3D:labels", seq)
        assert [lb.split()[0] for lb in labels] == fids
        assert all(lb.split()[1][0] in "+-±" for lb in labels)  # signed
        assert _at(batches[f"{FEATURES}/measured"], "Points3D:positions", seq) is None
    text = [t for (t,) in _column(batches["/status"], "TextLog:text")]
    assert "[surface, held A,B]" in text[2]  # 2+1+1
    assert "[surface, held A,C,B,py,pz]" in text[3]  # 1d
    assert "[surface]" in text[0]  # 3-2-1: all six


def _cyan_pixels(png: bytes) -> int:
    from PIL import Image

    rgb = np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).astype(np.int16)
    return int((np.abs(rgb - np.array(_CYAN)).max(axis=2) < 40).sum())


@pytest.mark.slow
def test_trace_of_a_touch_part_in_the_viewer(touch_run: dict[str, Any], tmp_path: Path) -> None:
    """The 2+1+1 part's trace (``posetrail trace``), its 3-D view shot: the part is in
    view, and its normals are drawn: the same recording with the normals nulled (the
    surface points and their labels still there) has far fewer cyan pixels."""
    from posetrail.audit.trace import find_part
    from tests.replay.viewer import headless_viewer, measure, shows_a_part

    work = touch_run["work"]
    part_id = touch_run["truth"][2]["part_id"]
    rrd = tmp_path / "trace.rrd"
    _cli("trace", part_id, "--store", "store", "--rrd", str(rrd), cwd=work)
    ((doc,),) = _column(_batches(rrd)["/part/summary"], "TextDocument:text")
    assert "held at 0: A, B" in doc and "| A_deg | held at 0 |  |" in doc
    runs = find_part(work / "store", part_id)
    features = runs.features
    for c in "xyz":
        at = features.schema.get_field_index(f"normal_{c}")
        features = features.set_column(at, f"normal_{c}", pa.nulls(features.num_rows, pa.float64()))
    bare = write_recording(
        tmp_path / "no-normals.rrd",
        parts=runs.parts,
        features=features,
        programs=runs.programs,
        path_samples=runs.path,
        lineage=runs.lineage,
        layout="part",
    )
    assert not [e for e in bare.entity_paths if e.endswith("/normals")]
    views = ("Offsets, gates, features", "Residual per feature (mm)")
    shots = {}
    for name, path in (("trace", rrd), ("no-normals", bare.path)):
        with headless_viewer(tmp_path / name) as viewer:
            state = viewer.open_and_wait(path, timelines=("part",), view_names=views)
            (view,) = [v for v in state.views if v.view_class == "3D" and v.visible]
            shots[name] = viewer.shoot(view.view_id, 0)
        (tmp_path / f"{name}.png").write_bytes(shots[name])
    assert shows_a_part(measure(shots["trace"])), str(measure(shots["trace"]))
    with_normals, without = _cyan_pixels(shots["trace"]), _cyan_pixels(shots["no-normals"])
    # Measured: 1346 and 1133 cyan pixels (rerun 0.41, llvmpipe, 845 x 759 px view).
    assert with_normals > without + 100, (with_normals, without)
