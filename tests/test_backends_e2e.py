"""Learned backends end to end through ``cast-sim export`` (tiny random-weight models, local VLM).

The random weights give meaningless geometry; the point is that every hook is wired:
the model is loaded from the folder given on the command line, its output drives the
reconstruction, and the provenance lands in scene.json.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from typer.testing import CliRunner

from cast_sim.cli import app

EXAMPLE = Path(__file__).resolve().parents[1] / "assets" / "example"
runner = CliRunner()
FAST = ["--no-validate", "--format", "mjcf", "--max-hulls", "4", "--coacd-threshold", "0.2", "-j", "1"]


@pytest.fixture(scope="module")
def small(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """assets/example at a quarter of its size, with three of its objects."""
    out = tmp_path_factory.mktemp("small")
    f = 4
    rgb = Image.open(EXAMPLE / "rgb.png").convert("RGB")
    w, h = rgb.width // f, rgb.height // f
    rgb.resize((w, h), Image.BOX).save(out / "rgb.png")
    depth = np.asarray(Image.open(EXAMPLE / "depth.png"))[f // 2::f, f // 2::f]
    Image.fromarray(depth.astype(np.uint16)).save(out / "depth.png")
    masks = np.asarray(Image.open(EXAMPLE / "masks.png"))[f // 2::f, f // 2::f].astype(np.uint16)
    labels = json.loads((EXAMPLE / "labels.json").read_text())
    keep = [2, 3, 5]  # plate, mug, bowl: large enough at this size
    masks = np.where(np.isin(masks, keep), masks, 0).astype(np.uint16)
    Image.fromarray(masks).save(out / "masks.png")
    (out / "labels.json").write_text(json.dumps({str(k): labels[str(k)] for k in keep}))
    k = json.loads((EXAMPLE / "intrinsics.json").read_text())
    (out / "intrinsics.json").write_text(json.dumps(
        {"fx": k["fx"] / f, "fy": k["fy"] / f, "cx": k["cx"] / f, "cy": k["cy"] / f, "width": w, "height": h}))
    return out


def _base(small: Path) -> list[str]:
    return [str(small / "rgb.png"), "--intrinsics", str(small / "intrinsics.json")]


def _scene_json(out: Path) -> dict:
    return json.loads((out / "scene.json").read_text())


def test_core_imports_no_backend() -> None:
    code = ("import sys, cast_sim.cli, cast_sim.reconstruct, cast_sim.correct, cast_sim.export; "
            "bad = [m for m in sys.modules if m == 'transformers' or m.startswith('transformers.') "
            "or m.startswith('cast_sim.backends')]; print(bad); sys.exit(1 if bad else 0)")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stdout + res.stderr


def test_option_errors_are_one_line(small: Path, tmp_path: Path) -> None:
    cases = [
        (["--depth-model", str(tmp_path / "missing")], "--depth-model"),
        (["--depth-model", str(tmp_path)], "cannot load depth model"),  # a folder without weights
        (["--prompt", "mug"], "--prompt needs --segment-model"),
        (["--vlm-url", "ftp://x"], "--vlm-url"),
        (["--vlm-url", "http://127.0.0.1:9/v1"], "--vlm-model"),
        (["--vlm-filter"], "--vlm-url"),
        (["--generator", "no-such-generator", "--depth", str(small / "depth.png")], "no-such-generator"),
    ]
    for extra, needle in cases:
        res = runner.invoke(app, ["export", *_base(small), *extra, "-o", str(tmp_path / "o"), *FAST])
        assert res.exit_code == 2, (extra, res.output)
        lines = [ln for ln in res.output.splitlines() if ln.startswith("error:")]
        assert len(lines) == 1 and needle in lines[0], (extra, res.output)
        assert not (tmp_path / "o").exists()


def test_depth_model_through_export(small: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    pytest.importorskip("transformers")
    from test_backends_depth import _save_depth_anything

    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    model = _save_depth_anything(tmp_path / "da", "metric")
    out = tmp_path / "out"
    res = runner.invoke(app, ["export", *_base(small), "--depth-model", str(model),
                              "--masks", str(small / "masks.png"), "--labels", str(small / "labels.json"),
                              "-o", str(out), *FAST])
    assert "estimating depth with" in res.output, res.output
    if res.exit_code == 2:
        # A random-weight head predicts an almost constant depth: every object lies flat on
        # the plane and cannot be completed. That must be one clean error line.
        lines = [ln for ln in res.output.splitlines() if ln.startswith("error:")]
        assert len(lines) == 1 and "Traceback" not in res.output, res.output
        assert not out.exists()
        return
    assert res.exit_code == 0, res.output
    doc = _scene_json(out)
    assert doc["inputs"]["depth_source"] == "model"
    assert doc["inputs"]["depth_backend"] == "transformers:depth_anything"
    assert doc["inputs"]["depth_weights"] == str(model.resolve())
    assert doc["inputs"]["depth_metric"] is True
    assert doc["objects"] and (out / "scene.xml").is_file()


def test_segment_model_through_export(small: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    pytest.importorskip("transformers")
    from test_backends_segment import _save_owlv2, _save_sam

    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    det, sam = _save_owlv2(tmp_path / "owlv2"), _save_sam(tmp_path / "sam")
    out = tmp_path / "out"
    # Random OWLv2 scores sit near 0.1-0.2: a low threshold keeps some boxes.
    res = runner.invoke(app, ["export", *_base(small), "--depth", str(small / "depth.png"),
                              "--segment-model", str(det), "--segment-masks", str(sam),
                              "--prompt", "mug, plate", "--box-threshold", "0.01",
                              "-o", str(out), *FAST])
    assert "segmenting the photo with the open-vocabulary model" in res.output, res.output
    if res.exit_code == 2:  # random boxes may cover nothing that stands on the plane
        lines = [ln for ln in res.output.splitlines() if ln.startswith("error:")]
        assert len(lines) == 1 and "Traceback" not in res.output, res.output
        assert not out.exists()
        return
    assert res.exit_code == 0, res.output
    doc = _scene_json(out)
    assert doc["inputs"]["masks_source"] == "model"
    assert doc["inputs"]["segment_backend"] == "owlv2+sam"
    assert doc["inputs"]["segment_weights"] == {"detector": str(det.resolve()), "segmenter": str(sam.resolve())}
    assert {o["label"] for o in doc["objects"]} <= {"mug", "plate"}


def test_vlm_relations_through_export(small: Path, tmp_path: Path) -> None:
    from test_vlm import _decode_image, _mug_on_plate, _Server

    from cast_sim.backends.vlm import FINE_RELATIONS

    out = tmp_path / "out"
    masks = np.asarray(Image.open(small / "masks.png"))
    Image.fromarray(np.where(np.isin(masks, [2, 3]), masks, 0).astype(np.uint16)).save(tmp_path / "m.png")
    (tmp_path / "l.json").write_text(json.dumps({"2": "plate", "3": "mug"}))
    with _Server([_mug_on_plate]) as srv:
        res = runner.invoke(app, ["export", *_base(small), "--depth", str(small / "depth.png"),
                                  "--masks", str(tmp_path / "m.png"), "--labels", str(tmp_path / "l.json"),
                                  "--vlm-url", srv.url, "--vlm-model", "test-vlm", "--vlm-samples", "3",
                                  "--vlm-timeout", "10", "-o", str(out), *FAST])
    assert res.exit_code == 0, res.output
    assert len(srv.requests) >= 3
    photo = np.asarray(Image.open(small / "rgb.png").convert("RGB"))
    for body in srv.requests:
        assert body["_path"] == "/v1/chat/completions" and body["model"] == "test-vlm"
        text = body["messages"][0]["content"][0]["text"]
        assert all(name in text for name in FINE_RELATIONS)
        marked = _decode_image(body)
        assert marked.shape == photo.shape and np.any(marked != photo)  # the Set-of-Mark image
    doc = _scene_json(out)
    vlm = [r for r in doc["relations"] if r["source"] == "vlm"]
    assert vlm == [{**vlm[0], "parent": "plate_0", "child": "mug_0", "kind": "support", "detail": "stack"}]
    assert doc["correction"]["vlm"]["samples"] == 3
