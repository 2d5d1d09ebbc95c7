"""The `slow` marker that `pytest -m "not slow"` (the quick loop) relies on is registered in pyproject.toml, and a
plain `pytest` still runs the slow tests."""

from pathlib import Path

import pytest

PYPROJECT = Path(__file__).resolve().parents[1] / "pyproject.toml"


def ini_options() -> dict:
    tomllib = pytest.importorskip("tomllib")  # Python >= 3.11
    return tomllib.loads(PYPROJECT.read_text())["tool"]["pytest"]["ini_options"]


def test_the_slow_marker_is_registered():
    # unregistered, `-m "not slow"` still deselects, but with a warning per test that buries the real ones
    assert any(line.split(":")[0].strip() == "slow" for line in ini_options().get("markers", []))


def test_a_plain_run_deselects_nothing():
    addopts = ini_options().get("addopts", "")
    assert "-m" not in addopts.split() and "slow" not in addopts
