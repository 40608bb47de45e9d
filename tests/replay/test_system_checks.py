"""tests/system.py: a missing system package skips with its install line, fails in CI."""

from __future__ import annotations

import pytest

from tests.system import APT_VULKAN, require, require_vulkan


def test_missing_tool_skips_with_the_install_line(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("CI", raising=False)
    with pytest.raises(pytest.skip.Exception, match=r"install it with: apt-get install -y x"):
        require("x-tool", lambda: False, "apt-get install -y x")
    require("x-tool", True, "apt-get install -y x")  # present: nothing happens


def test_missing_tool_fails_under_ci(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("CI", "true")
    with pytest.raises(pytest.fail.Exception, match=r"CI=true, refusing to skip: x-tool"):
        require("x-tool", False, "apt-get install -y x")


def test_no_vulkan_driver(monkeypatch: pytest.MonkeyPatch, tmp_path: object) -> None:
    monkeypatch.delenv("CI", raising=False)
    monkeypatch.setenv("VK_DRIVER_FILES", "/nonexistent/icd.json")
    with pytest.raises(pytest.skip.Exception) as skipped:
        require_vulkan()
    assert APT_VULKAN in str(skipped.value)
