"""The examples a user copies from run, on the bundled example (gym examples: test_envs)."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def _run(args: list[str], cwd: Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    p = subprocess.run([sys.executable, *args], cwd=cwd, env=env, capture_output=True, text=True,
                       timeout=600, check=False)
    assert p.returncode == 0, p.stdout + p.stderr
    return p


def test_export_and_view(tmp_path):
    out = tmp_path / "scene"
    p = _run([str(EXAMPLES / "export_and_view.py"), str(out)], tmp_path)
    assert "MuJoCo: 6 bodies" in p.stdout and "of objects stable" in p.stdout
    assert (out / "scene.xml").is_file() and (out / "report.json").is_file()


def test_rerun_settle(exported_example, tmp_path):
    scene = Path(shutil.copytree(exported_example, tmp_path / "scene"))
    p = _run([str(EXAMPLES / "rerun_settle.py"), str(scene), "check.rrd"], tmp_path)
    assert (scene / "check.rrd").stat().st_size > 0 and "recording:" in p.stdout


def test_batch_folder(tmp_path):
    out = tmp_path / "batch"
    _run([str(EXAMPLES / "batch_folder.py"), "--out", str(out), "--jobs", "2"], tmp_path)
    rows = json.loads((out / "summary.json").read_text())["rows"]
    assert len(rows) == 3 and all(r["status"] == "done" for r in rows), rows
