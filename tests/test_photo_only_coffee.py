"""A real photograph through the real CLI: scikit-image's espresso cup on a saucer on a wooden table.

The saucer is red-brown glaze on red-brown wood (close in colour, not in texture) and the
cup stands on it: the export must give two objects, the cup supported by the saucer, and
a scene that holds still in MuJoCo and PyBullet.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from typer.testing import CliRunner

from cast_sim.cli import app

skimage_data = pytest.importorskip("skimage.data")
COFFEE = Path(skimage_data.__file__).resolve().parent / "coffee.png"


@pytest.fixture(scope="module")
def exported(tmp_path_factory: pytest.TempPathFactory) -> Path:
    if not COFFEE.is_file():
        pytest.skip("scikit-image's coffee.png is not installed")
    out = tmp_path_factory.mktemp("coffee") / "out"
    result = CliRunner().invoke(app, ["export", str(COFFEE), "--out", str(out), "--seconds", "1.0"])
    assert result.exit_code == 0, result.output
    return out


def _object_at(masks: np.ndarray, doc: dict, row: int, col: int) -> str:
    mid = int(masks[row, col])
    names = [o["name"] for o in doc["objects"] if o["mask_id"] == mid]
    assert names, f"no exported object at pixel ({row}, {col}) (mask id {mid})"
    return names[0]


def test_cup_and_saucer_are_two_objects_the_cup_on_the_saucer(exported: Path) -> None:
    doc = json.loads((exported / "scene.json").read_text())
    assert doc["inputs"]["depth_estimate"]["segmentation"] == "classical_graph_based"
    assert len(doc["objects"]) == 2, [o["name"] for o in doc["objects"]]
    masks = np.asarray(Image.open(exported / doc["files"]["masks"]))
    # The coffee in the cup, and the saucer's glaze in front of the cup, to its left and right.
    cup = _object_at(masks, doc, 150, 290)
    saucer = {_object_at(masks, doc, r, c) for r, c in ((345, 280), (250, 120), (250, 440))}
    assert len(saucer) == 1 and cup not in saucer
    saucer_name = saucer.pop()
    # The wood around them is the support, not an object.
    for r, c in ((380, 30), (200, 560), (30, 500)):
        assert masks[r, c] == 0, (r, c)
    support = {(x["parent"], x["child"]) for x in doc["relations"] if x["kind"] == "support"}
    assert (saucer_name, cup) in support
    assert ("support_plane", saucer_name) in support
    assert ("support_plane", cup) not in support


def test_the_scene_holds_still_in_both_engines(exported: Path) -> None:
    doc = json.loads((exported / "scene.json").read_text())
    for engine in ("mujoco", "pybullet"):
        report = doc["validation"][engine]
        assert report["stable_fraction"] == 1.0, (engine, report["objects"])
        for o in report["objects"]:
            assert o["translation_drift"] < 0.01 and o["rotation_drift_deg"] < 5.0, (engine, o)
