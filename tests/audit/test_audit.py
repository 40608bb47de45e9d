"""``posetrail audit``: the terminal summary, SPC per fixture and the HTML report."""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest

from correct import schema
from posetrail.audit import AuditReport, audit_store, render_html, write_html
from posetrail.audit.spc import imr_limits
from posetrail.cli import main
from posetrail.config import load_config
from tests.replay.builders import Tables, build_tables, part_row, sha_of, synthetic_log, write_store
from tests.system import CHROMIUM_FLAGS, require_chromium

EVIL = "<script>alert(1)</script>"


def _evil_log() -> Tables:
    row = part_row(
        EVIL,
        0,
        fixture_id="F3",
        status="out_of_tolerance",
        status_reason="fit_rms_mm 0.08 > 0.05; fit_max_mm 0.2 > 0.1",
        fit_rms_mm=0.08,
        fit_max_mm=0.2,
    )
    return Tables(
        pa.Table.from_pylist([row], schema=schema.PARTS),
        schema.FEATURES.empty_table(),
        schema.PROGRAMS.empty_table(),
        schema.PATH.empty_table(),
    )


@pytest.fixture(scope="module")
def store(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("audit") / "store"
    # F1: px creeps 0.03 mm per part (σ 0.5 mm) from the first part on; F2 is stable.
    shift = synthetic_log(120, seed=15, px_drift_per_part={"F1": 0.03})
    write_store(
        root,
        [
            (sha_of("shift"), shift),
            (sha_of("small"), build_tables()),
            (sha_of("evil"), _evil_log()),
        ],
    )
    return root


@pytest.fixture(scope="module")
def report(store: Path) -> AuditReport:
    return audit_store(store, progress=False)


def test_terminal_summary(store: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["audit", str(store)]) == 0
    out = capsys.readouterr().out
    assert "124 parts in 3 log(s)" in out
    lines = {line.split()[0]: line.split()[1:] for line in out.splitlines()[2:7] if line.strip()}
    # parts, ok, out_of_tolerance, degenerate, insufficient_points, incomplete
    assert lines["F1"][:4] == ["62", "61", "0", "1"]
    assert lines["total"][:4] == ["124", "121", "2", "1"]
    px = next(line for line in out.splitlines() if re.match(r"\s+F1\s+px\s", line))
    assert px.rstrip().endswith("DRIFT?")
    assert not any(
        line.rstrip().endswith("DRIFT?") for line in out.splitlines() if re.match(r"\s+F2\s", line)
    )
    assert "worst offenders (2 out of tolerance; pull these)" in out
    worst = out[out.index("worst offenders") :].splitlines()[1:3]
    assert worst[0].split()[0] == EVIL  # fit max at 2× its limit: the worst
    assert "fit_rms_mm,fit_max_mm" in worst[0]
    assert "not measured (1)" in out and "collinear points" in out


def test_spc_catches_the_drift_and_not_the_stable_fixture(report: AuditReport) -> None:
    charts = {(c.fixture_id, c.param.label): c for c in report.charts}
    drift = charts[("F1", "px")]
    assert drift.alarm
    assert drift.rules.rule2.any() or drift.ewma.flags.any()
    stable = [c for (fixture, _), c in charts.items() if fixture == "F2"]
    assert len(stable) == 6
    assert not any(c.alarm for c in stable), [c.param.label for c in stable if c.alarm]
    # The report's limits are exactly posetrail.audit.spc's on the charted values, in order.
    ref = imr_limits(drift.values)
    assert drift.limits == ref
    assert drift.values.size == 61  # 60 synthetic F1 parts + P-1; P-3 is degenerate
    assert drift.part_ids[0] == "P-1"  # earliest MCAP start first
    assert drift.capability is not None
    assert (drift.capability.lsl, drift.capability.usl) == (-5.0, 5.0)
    fit = charts[("F2", "fit RMS")]
    assert fit.capability is not None and fit.capability.lsl is None
    assert fit.capability.usl == 0.05
    # Fixtures with too few solved parts are listed, not charted.
    assert ("F3", "px", 1) in report.skipped


def test_out_of_tolerance_names_the_gate(report: AuditReport) -> None:
    by_id = {r.part_id: r for r in report.out_of_tolerance}
    assert by_id[EVIL].gates == ("fit_rms_mm", "fit_max_mm")
    assert by_id["../../etc/x y"].gates == ("fit_max_mm",)
    assert by_id[EVIL].severity == pytest.approx(2.0)  # fit max 0.2 / 0.1


def test_html_is_self_contained_and_escaped(report: AuditReport, tmp_path: Path) -> None:
    size = write_html(report, tmp_path / "audit.html")
    text = (tmp_path / "audit.html").read_text(encoding="utf-8")
    assert size == len(text.encode())
    assert text.startswith("<!DOCTYPE html>")
    for forbidden in ("<script", "src=", "href=", "@import", "url(", "<link", "<iframe"):
        assert forbidden not in text.lower().replace("&lt;script", ""), forbidden
    assert set(re.findall(r"https?://[^\"' ]+", text)) == {"http://www.w3.org/2000/svg"}
    assert "&lt;script&gt;alert(1)&lt;/script&gt;" in text
    # Two charts (individuals + moving range) per charted parameter.
    assert text.count("<svg") == 2 * len(report.charts)
    for needle in ("Cpk", "Ppk", "Lineage", sha_of("evil"), "±5 mm", "USL 0.05 mm", "2.66"):
        assert needle in text, needle
    assert "fit_rms_mm, fit_max_mm" in text


def test_long_series_are_drawn_as_an_envelope(tmp_path: Path) -> None:
    write_store(tmp_path, [(sha_of("long"), synthetic_log(6000, seed=1, path_per_part=1))])
    report = audit_store(tmp_path, progress=False)
    text = render_html(report)
    assert "min/max envelope" in text
    assert len(text) < 2_000_000


def test_html_renders_in_headless_chromium(report: AuditReport, tmp_path: Path) -> None:
    from PIL import Image

    chromium = require_chromium()  # skips on a fresh machine; fails under CI=true

    html = tmp_path / "audit.html"
    write_html(report, html)
    png = tmp_path / "audit.png"
    done = subprocess.run(
        [
            chromium,
            *CHROMIUM_FLAGS,
            f"--user-data-dir={tmp_path / 'profile'}",
            f"--screenshot={png}",
            "--window-size=1280,2000",
            html.as_uri(),
        ],
        capture_output=True,
        timeout=60,
        check=False,
    )
    assert done.returncode == 0, done.stderr[-2000:]
    rgb = np.asarray(Image.open(png).convert("RGB"), dtype=np.int16)
    assert rgb.shape == (2000, 1280, 3)
    non_white = (rgb < 235).any(axis=2)
    assert non_white.mean() > 0.03, "blank page"
    # The series are drawn in #1a73e8: many such pixels means the SVG charts rendered.
    blue = (np.abs(rgb - np.array([0x1A, 0x73, 0xE8])).sum(axis=2) < 60).sum()
    assert blue > 2000, blue
    red = (np.abs(rgb - np.array([0xD9, 0x30, 0x25])).sum(axis=2) < 60).sum()
    assert red > 200, red  # limit lines and rule hits


def test_config_sets_the_spec_limits(
    store: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # The same TOML `posetrail run --config` takes: its tolerances are the Cpk spec limits.
    config = tmp_path / "tight.toml"
    config.write_text("[tolerances]\nmax_translation_mm = 1.0\nmax_fit_rms_mm = 0.02\n")
    html = tmp_path / "audit.html"
    assert main(["audit", str(store), "--config", str(config), "--html", str(html)]) == 0
    tight = capsys.readouterr().out
    assert main(["audit", str(store)]) == 0
    default = capsys.readouterr().out

    def cpk(out: str, fixture: str, label: str) -> float:
        line = next(ln for ln in out.splitlines() if re.match(rf"\s+{fixture}\s+{label}\s", ln))
        return float(line.split()[-2] if line.rstrip().endswith("DRIFT?") else line.split()[-1])

    # Cpk = min(USL - mean, mean - LSL) / 3σ: limits 5× closer, Cpk about 5× smaller.
    assert cpk(tight, "F2", "px") == pytest.approx(cpk(default, "F2", "px") / 5, rel=0.05)
    text = html.read_text(encoding="utf-8")
    assert "±1 mm" in text and "USL 0.02 mm" in text and "±5 mm" not in text
    report = audit_store(store, load_config(config).tolerances, progress=False)
    px = next(c for c in report.charts if (c.fixture_id, c.param.label) == ("F2", "px"))
    assert px.capability is not None
    assert (px.capability.lsl, px.capability.usl) == (-1.0, 1.0)
    assert report.tolerances.max_rotation_deg == 2.0  # not in the file: the default


def test_bad_config_is_a_usage_error(
    store: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    config = tmp_path / "bad.toml"
    config.write_text("[tolerances]\nmax_translation = 1.0\n")
    assert main(["audit", str(store), "--config", str(config)]) == 2
    assert "unknown setting(s) max_translation" in capsys.readouterr().err
    assert main(["audit", str(store), "--config", str(tmp_path / "none.toml")]) == 2
