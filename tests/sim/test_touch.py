"""posetrail.sim.touch: searches on displaced faces, patterns, and the mapping's normals."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow.compute as pc
import pytest

from correct.geometry import matrix_from_angles
from ingest.schema import Role
from posetrail.sim import SimConfig, simulate_shift
from posetrail.sim.cell import write_cell_log
from posetrail.sim.touch import (
    EXPECTED_DOFS,
    PATTERNS,
    add_normals,
    pattern_features,
    touch_contacts,
    touch_offsets,
    touch_shift,
)


def test_contacts_lie_on_the_displaced_face_along_the_search() -> None:
    rng = np.random.default_rng(1)
    feats = pattern_features("3-2-1", 400.0, 300.0, 20.0)
    nom = np.array([p for _, p, _ in feats])
    nrm = np.array([n for _, _, n in feats])
    truth = touch_offsets("3-2-1", 50, rng)
    rot = matrix_from_angles(truth[:, 0], truth[:, 1], truth[:, 2])
    m = touch_contacts(nom, nrm, rot, truth[:, 3:], 0.0, rng)
    rn = np.einsum("nij,kj->nki", rot, nrm)
    face = np.einsum("nij,kj->nki", rot, nom) + truth[:, None, 3:]
    np.testing.assert_allclose(np.sum((m - face) * rn, axis=-1), 0.0, atol=1e-12)
    # on the search line through the nominal point
    off = m - nom
    np.testing.assert_allclose(np.cross(off, nrm[None]), 0.0, atol=1e-12)


def test_offsets_move_only_the_patterns_parameters() -> None:
    rng = np.random.default_rng(2)
    for pattern in PATTERNS:
        o = touch_offsets(pattern, 100, rng)
        names = ("A", "C", "B", "px", "py", "pz")
        moving = {names[i] for i in range(6) if np.any(o[:, i] != 0.0)}
        assert moving == set(EXPECTED_DOFS[pattern].split(","))
    with pytest.raises(ValueError, match="unknown touch pattern"):
        pattern_features("4d", 1.0, 1.0, 1.0)


def test_touch_shift_and_the_mapping_normals(tmp_path: Path) -> None:
    from posetrail.config import load_settings

    shift = simulate_shift(SimConfig(n_parts=12, seed=4, relog_program=False))
    ts = touch_shift(shift, {0: "2+1+1", 10: "1d"})
    truth = ts.shift.truth.to_pylist()
    assert truth[0]["case"] == "touch_2+1+1" and truth[0]["A_deg"] == 0.0
    feats = ts.shift.tables[Role.FEATURE]
    mine = feats.filter(pc.equal(feats.column("part_id"), truth[0]["part_id"]))
    assert mine.column("feature_id").to_pylist() == ["T211_1", "T211_2", "T211_3", "T211_4"]
    cell = write_cell_log(ts.shift, tmp_path, "json")
    add_normals(cell, ts.normals)
    mapping = load_settings(cell.config_path).mapping
    assert mapping is not None
    text = cell.config_path.read_text() + "".join(p.read_text() for p in cell.features_paths)
    assert "normal = [0.0, -1.0, 0.0]" in text
    assert "T1D_1," in text and ",-1.0,0.0,0.0\n" in text  # the second program: its CSV
