"""The README's examples stay true: its configuration loads, its quick start is there."""

from __future__ import annotations

import re
from pathlib import Path

from posetrail.config import load_config

README = Path(__file__).resolve().parents[2] / "README.md"


def test_readme_configuration_example_loads(tmp_path: Path) -> None:
    text = README.read_text(encoding="utf-8")
    section = text.split("## Configuration", 1)[1]
    (toml,) = re.findall(r"```toml\n(.*?)```", section.split("\n## ", 1)[0], flags=re.S)
    path = tmp_path / "posetrail.toml"
    path.write_text(toml, encoding="utf-8")
    config = load_config(path)
    assert config.fixtures["FX-02"].lock == ("pz",)
    assert config.programs["PRG-7"].method == "lsq5"
    assert config.tolerances.max_translation_mm == 5.0


def test_quick_start_is_the_two_commands() -> None:
    text = README.read_text(encoding="utf-8")
    quick = text.split("## Quick start", 1)[1].split("\n## ", 1)[0]
    assert re.findall(r"^make (\w+)", quick, flags=re.M) == ["demo", "test"]
