"""The CLI: version/help, bad input (one line, exit 2, nothing written), and real runs."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from dataclasses import fields
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from typer.testing import CliRunner

from cast_sim import __version__
from cast_sim.cli import app

EXAMPLE = Path(__file__).resolve().parents[1] / "assets" / "example"
runner = CliRunner()


def _example_args() -> list[str]:
    from conftest import example_args

    return example_args()


def _error_line(result) -> str:
    """The one ``error:`` line (warnings about earlier inputs may precede it)."""
    text = (result.stderr if hasattr(result, "stderr") and result.stderr else result.output).strip()
    lines = [ln for ln in text.splitlines() if ln.strip()]
    assert lines and lines[-1].startswith("error:"), f"expected an error line last, got: {text!r}"
    assert all(ln.startswith("warning:") for ln in lines[:-1]), text
    return lines[-1]


def test_version_and_help():
    r = runner.invoke(app, ["--version"])
    assert r.exit_code == 0 and __version__ in r.output
    r = runner.invoke(app, ["-h"])
    assert r.exit_code == 0
    for cmd in ("export", "reconstruct", "correct", "validate", "view", "demo", "decompose", "batch"):
        assert cmd in r.output
    r = runner.invoke(app, ["export", "-h"])
    assert r.exit_code == 0 and "--depth" in r.output and "--strict" in r.output


@pytest.fixture
def photo(tmp_path) -> Path:
    p = tmp_path / "photo.png"
    Image.fromarray(np.full((48, 64, 3), 100, np.uint8)).save(p)
    return p


def _bad_cases(tmp_path: Path, photo: Path) -> list[tuple[list[str], str]]:
    text = tmp_path / "fake.png"
    text.write_text("this is not an image")
    depth_missing = tmp_path / "zeros.npy"
    np.save(depth_missing, np.zeros((48, 64), np.float32))
    depth_aspect = tmp_path / "aspect.npy"
    np.save(depth_aspect, np.ones((48, 48), np.float32))
    bad_k = tmp_path / "k.json"
    bad_k.write_text(json.dumps({"fx": -1, "fy": 500, "cx": 32, "cy": 24}))
    masks_size = tmp_path / "masks_size.png"
    Image.fromarray(np.ones((10, 10), np.uint8)).save(masks_size)
    masks_empty = tmp_path / "masks_empty.png"
    Image.fromarray(np.zeros((48, 64), np.uint8)).save(masks_empty)
    return [
        ([str(tmp_path / "nope.png")], "nope.png"),
        ([str(text)], "fake.png"),
        ([str(photo), "--depth", str(depth_missing)], "zeros.npy"),
        ([str(photo), "--depth", str(depth_aspect)], "aspect.npy"),
        ([str(photo), "--depth", str(depth_aspect.with_name("x.npy"))], "x.npy"),
        ([str(photo), "--intrinsics", str(bad_k)], "k.json"),
        ([str(photo), "--masks", str(masks_size)], "masks_size.png"),
        ([str(photo), "--masks", str(masks_empty)], "masks_empty.png"),
        ([str(photo), "--format", "obj"], "--format"),
        ([str(photo), "--fov", "500"], "fov"),
    ]


def test_bad_input_is_one_line_exit_2_nothing_written(tmp_path, photo):
    for k, (args, named) in enumerate(_bad_cases(tmp_path, photo)):
        out = tmp_path / f"out{k}"
        r = runner.invoke(app, ["export", *args, "--out", str(out), "--no-validate"])
        assert r.exit_code == 2, (args, r.output)
        line = _error_line(r)
        assert "error" in line and named in line, (named, line)
        assert not out.exists()
        assert not [p for p in tmp_path.iterdir() if p.name.startswith(f".out{k}")]


def test_strict_and_engine_options_are_checked(tmp_path, photo):
    r = runner.invoke(app, ["export", str(photo), "--engine", "gazebo", "--out", str(tmp_path / "o")])
    assert r.exit_code == 2 and "mujoco" in _error_line(r)
    r = runner.invoke(app, ["validate", str(tmp_path)])
    assert r.exit_code == 2 and "scene.json" in _error_line(r)


@pytest.fixture
def exported(exported_example) -> Path:
    return exported_example


def test_export_writes_the_contract(exported):
    doc = json.loads((exported / "scene.json").read_text())
    assert doc["version"] == 1 and len(doc["objects"]) >= 5
    for key in ("mjcf", "usd"):
        assert (exported / doc["files"][key]).is_file()
    for o in doc["objects"]:
        assert (exported / o["mesh"]).is_file() and (exported / o["urdf"]).is_file()
        assert o["collision"] and all((exported / c).is_file() for c in o["collision"])
        assert o["mass"] > 0 and o["completion"]
    assert set(doc["validation"]) == {"mujoco", "pybullet"}
    assert (exported / "report.json").is_file() and (exported / "settle.rrd").is_file()
    assert {"reconstruct", "correct", "export", "validate"} <= set(doc["timings"])
    assert not [p for p in exported.parent.iterdir() if p.name.startswith(".")]


def test_validate_and_strict_exit_codes(exported, tmp_path):
    import shutil

    exported = Path(shutil.copytree(exported, tmp_path / "copy"))
    r = runner.invoke(app, ["validate", str(exported), "--engine", "mujoco", "--seconds", "0.5"])
    assert r.exit_code == 0, r.output
    # A tolerance no real settle meets makes --strict fail with exit code 1.
    r = runner.invoke(app, ["validate", str(exported), "--engine", "mujoco", "--seconds", "0.5",
                            "--translation-tol", "1e-9", "--rotation-tol", "1e-9", "--strict"])
    assert r.exit_code == 1, r.output


def test_correct_reruns_on_a_folder(exported, tmp_path):
    import shutil

    folder = tmp_path / "again"
    shutil.copytree(exported, folder)
    r = runner.invoke(app, ["correct", str(folder)])
    assert r.exit_code == 0, r.output
    doc = json.loads((folder / "scene.json").read_text())
    assert doc["correction"] and doc["relations"]
    assert doc["correction"]["settle_loop"]["status"] == "stable"  # checked in the simulators again
    assert (folder / "preview.png").is_file()


def test_real_subprocess_reconstruct(tmp_path):
    exe = Path(sys.executable).with_name("cast-sim")
    out = tmp_path / "rec"
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    p = subprocess.run([str(exe), "reconstruct", *_example_args(), "--out", str(out)],
                       capture_output=True, text=True, env=env, timeout=300)
    assert p.returncode == 0, p.stderr
    doc = json.loads((out / "scene.json").read_text())
    assert len(doc["objects"]) >= 5
    p = subprocess.run([str(exe), "export", str(tmp_path / "missing.jpg")],
                       capture_output=True, text=True, env=env, timeout=120)
    assert p.returncode == 2
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error:") and "missing.jpg" in lines[0]


def test_building_options_imports_no_torch():
    """Bad input must fail fast: the CLI builds every stage's options before it runs any."""
    code = (
        "import sys; from pathlib import Path; import cast_sim.cli as c; "
        "c._pipeline_options(c.ExportArgs(max_hulls=16), c.SettleArgs(), c.ReconstructArgs(), "
        "c.LearnedArgs()); "
        "print(sorted(m for m in ('torch', 'pybullet', 'coacd', 'transformers') if m in sys.modules))"
    )
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                       check=False)
    assert p.returncode == 0, p.stderr
    assert p.stdout.strip() == "[]", p.stdout


def test_cli_coacd_defaults_are_the_options_defaults() -> None:
    """The CLI spells its defaults out (importing the export options would load trimesh and
    CoACD's neighbours at start-up), so they are checked against CoacdOptions here."""
    import inspect

    from cast_sim import cli
    from cast_sim.export import CoacdOptions

    assert cli.ExportArgs().max_hulls == CoacdOptions().max_hulls
    assert cli.ExportArgs().coacd_threshold == CoacdOptions().threshold
    params = inspect.signature(cli.decompose).parameters
    assert params["max_hulls"].default == CoacdOptions().max_hulls
    assert params["coacd_threshold"].default == CoacdOptions().threshold


def test_option_groups_expand_to_flat_flags() -> None:
    """A command sees each option group as one instance; typer sees the group's fields."""
    from typer.main import get_command

    from cast_sim import cli

    click_cmd = get_command(cli.app).commands["export"]
    names = [p.name for p in click_cmd.params]
    for group in (cli.SceneInputs, cli.ImageArgs, cli.ReconstructArgs, cli.ExportArgs,
                  cli.SettleArgs, cli.LearnedArgs, cli.OutputArgs):
        for f in fields(group):
            assert names.count(f.name) == 1, f.name
    assert "inputs" not in names and "learned" not in names