"""Method selection per run, per program and per fixture; TOML end to end; gates."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest

from correct import CorrectConfig, MethodOverride, correct_log
from correct.errors import ConfigError
from correct.geometry import matrix_from_angles
from ingest.schema import Role
from posetrail.config import load_config
from posetrail.errors import ConfigError as CliConfigError
from tests.correct.correct_builders import PROVENANCE, features, table

NOM5 = np.array([[0, 0, 0], [300, 0, 0], [0, 200, 0], [300, 200, 25.0], [150, 100, 40.0]])
R = matrix_from_angles(np.deg2rad(0.2), np.deg2rad(-0.3), np.deg2rad(0.1))
T = np.array([0.11, 0.23, 0.35])


def _tables(parts: list[tuple[str, str, str, np.ndarray, np.ndarray]]) -> dict[Role, pa.Table]:
    """Parts ``(part_id, program_id, fixture_id, nominal, measured)``, 100 ns apart."""
    ev, ft = [], []
    for i, (pid, prog, fix, nom, meas) in enumerate(parts):
        t0 = 1000 * i
        for t, kind in ((t0, "start"), (t0 + 100, "end")):
            ev.append(
                {
                    "log_time_ns": t,
                    "part_id": pid,
                    "job_id": "J",
                    "program_id": prog,
                    "fixture_id": fix,
                    "event": kind,
                }
            )
        ft += features(pid, t0 + 1, nom, meas)
    return {Role.PART_EVENT: table(Role.PART_EVENT, ev), Role.FEATURE: table(Role.FEATURE, ft)}


def _rows(res_parts: pa.Table) -> dict[str, dict[str, object]]:
    return {r["part_id"]: r for r in res_parts.to_pylist()}


def test_per_program_and_per_fixture_methods() -> None:
    meas = NOM5 @ R.T + T
    tabs = _tables(
        [
            ("run", "P0", "F0", NOM5, meas),
            ("prog", "P1", "F0", NOM5, meas),
            ("fix", "P1", "F2", NOM5, meas),
            ("pair", "P0", "F0", NOM5[[0, 3]], meas[[0, 3]]),
        ]
    )
    cfg = CorrectConfig(
        programs={"P1": MethodOverride(method="lsq5")},
        fixtures={"F2": MethodOverride(method="z_rotation", lock=("pz",))},
    )
    rows = _rows(correct_log(tabs, PROVENANCE, cfg).parts)
    assert (rows["run"]["method"], rows["run"]["dof_locked"]) == ("lsq6", "")
    assert rows["run"]["B_deg"] == pytest.approx(0.1, abs=1e-9)
    assert (rows["prog"]["method"], rows["prog"]["dof_locked"]) == ("lsq5", "B")
    assert rows["prog"]["B_deg"] == 0.0 and rows["prog"]["sigma_B_deg"] is None
    assert (rows["fix"]["method"], rows["fix"]["dof_locked"]) == ("z_rotation", "A,B,pz")
    assert rows["fix"]["pz_mm"] == 0.0 and rows["fix"]["A_deg"] == 0.0
    assert (rows["pair"]["method"], rows["pair"]["status"]) == ("two_point", "ok")
    for r in rows.values():
        assert r["condition_number"] is not None and r["condition_number"] >= 1.0


def test_toml_end_to_end(tmp_path: Path) -> None:
    path = tmp_path / "cell.toml"
    path.write_text(
        """
method = "auto"
max_condition = 1e5

[tolerances]
max_translation_mm = 0.3
max_rotation_deg = 1.0

[programs."P-7"]
method = "translation"

[fixtures.F2]
lock = ["B"]
outlier_k_sigma = 8
""",
        encoding="utf-8",
    )
    cfg = load_config(path)
    assert cfg.tolerances.max_translation_mm == 0.3
    assert cfg.programs["P-7"] == MethodOverride(method="translation")
    assert cfg.fixtures["F2"].lock == ("B",) and cfg.fixtures["F2"].outlier_k_sigma == 8.0
    meas = NOM5 @ R.T + T  # |T| = 0.44 mm > 0.3
    tabs = _tables(
        [
            ("A1", "P-1", "F1", NOM5, meas),
            ("T1", "P-7", "F1", NOM5, NOM5 + np.array([0.1, 0.1, 0.1])),
            ("B1", "P-1", "F2", NOM5, meas),
        ]
    )
    rows = _rows(correct_log(tabs, PROVENANCE, cfg).parts)
    assert rows["A1"]["status"] == "out_of_tolerance"
    assert rows["A1"]["status_reason"].startswith("translation_mm 0.4")
    assert "> 0.3" in rows["A1"]["status_reason"]
    assert (rows["T1"]["status"], rows["T1"]["method"]) == ("ok", "translation")
    # auto + lock B is the paper's model by least squares
    assert (rows["B1"]["method"], rows["B1"]["dof_locked"]) == ("lsq5", "B")


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ('method = "best"', "method: 'best' is not one of auto"),
        ('lock = "A"', "lock: expected a list"),
        ('method = "two_point"\nlock = ["A"]', "takes no locks"),
        ('lock = ["Q"]', "lock"),
        (
            '[programs.P]\nmethod = "lsq6"\nlocks = ["A"]',
            r"programs\.P: unknown setting\(s\) locks",
        ),
        ('lock = ["A", "C", "B", "px", "py", "pz"]', "leaves no parameter"),
        ("max_condition = 0.5", "max_condition"),
    ],
)
def test_toml_errors_name_the_setting(tmp_path: Path, text: str, match: str) -> None:
    path = tmp_path / "bad.toml"
    path.write_text(text, encoding="utf-8")
    with pytest.raises(CliConfigError, match=match):
        load_config(path)


def test_ill_conditioned_part_is_degenerate_in_pipeline() -> None:
    line = np.array([[0, 0, 0], [150, 20, 0], [300, 40, 0.0], [75, 10, 0.02]])
    tabs = _tables([("L", "P", "F", line, line + T)])
    row = correct_log(tabs, PROVENANCE).parts.to_pylist()[0]
    assert row["status"] == "degenerate" and row["px_mm"] is None
    assert row["status_reason"].startswith("ill-conditioned: condition number")
    loose = CorrectConfig(max_condition=1e12)
    row = correct_log(tabs, PROVENANCE, loose).parts.to_pylist()[0]
    assert row["status"] == "ok" and row["condition_number"] > 1e6


def test_insufficient_points_names_the_method_need() -> None:
    tabs = _tables(
        [("one", "P", "F", NOM5[:1], NOM5[:1] + T), ("two", "Q", "F", NOM5[:2], NOM5[:2])]
    )
    cfg = CorrectConfig(programs={"P": MethodOverride(method="translation")}, method="lsq6")
    rows = _rows(correct_log(tabs, PROVENANCE, cfg).parts)
    assert rows["one"]["status"] == "ok" and rows["one"]["px_mm"] == pytest.approx(0.11)
    assert rows["two"]["status"] == "insufficient_points"
    assert rows["two"]["status_reason"].startswith(
        "2 feature point(s), need at least 3 for method lsq6;"
    )


def test_config_validation() -> None:
    with pytest.raises(ConfigError, match="no locks"):
        CorrectConfig(method="two_point", lock=("A",))
    with pytest.raises(ConfigError, match="MethodOverride"):
        CorrectConfig(programs={"P": "lsq5"})  # type: ignore[dict-item]
    with pytest.raises(ConfigError, match="lock"):
        MethodOverride(lock=("x",))
