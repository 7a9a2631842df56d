"""``cast-sim validate`` and ``cast-sim view`` through the CLI: table, --strict exit codes."""

from __future__ import annotations

from pathlib import Path

import pytest
from test_validate import CUBE, box_object, pose, resting, write_scene
from typer.testing import CliRunner

from cast_sim.cli import app


@pytest.fixture(scope="module")
def scenes(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("validate_cli")
    return {
        "stable": write_scene(
            root / "stable", [box_object("cube", CUBE, resting(CUBE, (0.0, 0.0)))]
        ),
        "unstable": write_scene(
            root / "unstable", [box_object("cube", CUBE, pose((0.0, 0.0, 0.1)))]
        ),
    }


def _run(*args: str):
    return CliRunner().invoke(app, ["validate", *args, "--seconds", "0.5"], catch_exceptions=False)


def test_strict_passes_a_stable_scene(scenes: dict[str, Path]) -> None:
    result = _run(str(scenes["stable"]), "--strict")
    assert result.exit_code == 0, result.output
    assert "cube" in result.output and "100%" in result.output


def test_strict_fails_an_unstable_scene(scenes: dict[str, Path]) -> None:
    relaxed = _run(str(scenes["unstable"]), "--engine", "mujoco")
    assert relaxed.exit_code == 0, relaxed.output
    strict = _run(str(scenes["unstable"]), "--engine", "mujoco", "--strict")
    assert strict.exit_code == 1, strict.output
    assert "cube" in strict.output


def test_bad_engine_is_a_usage_error(scenes: dict[str, Path]) -> None:
    result = _run(str(scenes["stable"]), "--engine", "physx")
    assert result.exit_code == 2
    assert "mujoco" in result.output and "pybullet" in result.output


def test_view_without_display(scenes: dict[str, Path], monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    out = scenes["stable"]
    assert _run(str(out), "--engine", "mujoco", "--rerun", "settle.rrd").exit_code == 0
    assert (out / "settle.rrd").is_file()
    result = CliRunner().invoke(app, ["view", str(out)], catch_exceptions=False)
    assert result.exit_code == 2
    assert "rerun" in result.output and "settle.rrd" in result.output
    assert (out / "report.json").is_file()
