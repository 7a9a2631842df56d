"""The CLI relies on the options classes: a bad flag value is refused by the options class
of the field it sets, before any work, and said in one line with the flag (real subprocess
runs)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest


def run(*args, cwd: Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "MUJOCO_GL": "egl"}
    return subprocess.run([sys.executable, "-m", "cast_sim.cli", *map(str, args)], capture_output=True,
                          text=True, check=False, env=env, cwd=cwd, timeout=240)


def one_error(r: subprocess.CompletedProcess) -> str:
    """The run exits 2 with exactly one line on stderr, an ``error:`` line."""
    assert r.returncode == 2, (r.returncode, r.stdout, r.stderr)
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), r.stderr
    return lines[0].removeprefix("error: ")


EXPORT_CASES = [
    (["--jobs", "-1"], "--jobs -1: expected an integer >= 0 (0 = all cores)"),
    (["--coacd-threshold", "1.5"], "--coacd-threshold 1.5: expected a finite number in (0, 1]"),
    (["--coacd-threshold", "0"], "--coacd-threshold 0.0: expected a finite number in (0, 1]"),
    (["--max-hulls", "0"], "--max-hulls 0: expected an integer >= 1"),
    (["--density", "0"], "--density 0.0: expected a finite number > 0 (kg/m^3)"),
    (["--friction", "-1"], "--friction -1.0: expected a finite number >= 0"),
    (["--seconds", "0"], "--seconds 0.0: expected a finite number > 0"),
    (["--no-validate", "--seconds", "-1"], "--seconds -1.0: expected a finite number > 0"),
    (["--camera-height", "0.01"], "--camera-height 0.01: expected a finite number in [0.05, 20.0] (metres)"),
    (["--camera-height", "25"], "--camera-height 25.0: expected a finite number in [0.05, 20.0] (metres)"),
    (["--seed", "-1"], "--seed -1: expected an integer >= 0"),
    (["--settle-rounds", "-1"], "--settle-rounds -1: expected an integer >= 0 (0 = no settle loop)"),
    (["--settle-budget", "0"], "--settle-budget 0.0: expected a finite number > 0"),
]


@pytest.mark.parametrize(("args", "said"), EXPORT_CASES, ids=[" ".join(a) for a, _ in EXPORT_CASES])
def test_export_refuses_a_bad_flag_with_the_flag(tmp_path: Path, args: list[str], said: str) -> None:
    # The photo does not exist: the options are refused before it is read.
    r = run("export", tmp_path / "missing.png", *args, "--out", tmp_path / "o", cwd=tmp_path)
    assert one_error(r) == said
    assert not (tmp_path / "o").exists()


def test_learned_backend_flags_are_refused_by_their_options(tmp_path: Path) -> None:
    weights = tmp_path / "weights"  # an existing folder passes as weights until loaded
    weights.mkdir()
    r = run("export", tmp_path / "missing.png", "--segment-model", weights, "--prompt", "mug",
            "--box-threshold", "1.5", "--out", tmp_path / "o", cwd=tmp_path)
    assert one_error(r) == "--box-threshold 1.5: expected a finite number in [0, 1]"
    r = run("reconstruct", tmp_path / "missing.png", "--depth-model", weights,
            "--camera-height", "0.01", "--out", tmp_path / "o", cwd=tmp_path)
    assert one_error(r) == "--camera-height 0.01: expected a finite number in [0.05, 20.0] (metres)"
    assert not (tmp_path / "o").exists()


def test_correct_refuses_a_bad_settle_rounds_before_any_work(tmp_path: Path) -> None:
    folder = tmp_path / "scene"
    folder.mkdir()
    r = run("correct", folder, "--settle-rounds", "-1", cwd=tmp_path)
    assert one_error(r) == "--settle-rounds -1: expected an integer >= 0 (0 = no settle loop)"
    assert list(folder.iterdir()) == []


def test_friction_zero_passes_the_options(tmp_path: Path) -> None:
    """A frictionless contact is valid: the run gets as far as reading the (missing) photo."""
    r = run("export", tmp_path / "missing.png", "--friction", "0", "--out", tmp_path / "o",
            cwd=tmp_path)
    line = one_error(r)
    assert line.endswith("missing.png: photo file not found") and "--friction" not in line, line


@pytest.mark.parametrize(("args", "said"), [
    (["--cpus-per-task", "0"], "--cpus-per-task 0: expected an integer >= 1"),
    (["--max-retries", "-1"], "--max-retries -1: expected an integer >= 0"),
])
def test_batch_refuses_a_bad_flag_with_the_flag(tmp_path: Path, args: list[str], said: str) -> None:
    photos = tmp_path / "photos"
    photos.mkdir()
    r = run("batch", photos, *args, "--out", tmp_path / "o", cwd=tmp_path)
    assert one_error(r) == said
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize(("args", "said"), [
    (["--seconds", "0"], "--seconds 0.0: expected a finite number > 0"),
    (["--translation-tol", "0"], "--translation-tol 0.0: expected a finite number > 0"),
    (["--rotation-tol", "-1"], "--rotation-tol -1.0: expected a finite number > 0"),
])
def test_validate_refuses_a_bad_flag_with_the_flag(tmp_path: Path, args: list[str], said: str) -> None:
    scene = tmp_path / "scene"
    scene.mkdir()
    (scene / "scene.json").write_text("{}")  # never read: the options are refused first
    r = run("validate", scene, *args, cwd=tmp_path)
    assert one_error(r) == said
