"""The typed correction report writes exactly what scene.json holds, and reads it back."""

from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh

from cast_sim.correct import CorrectOptions, correct
from cast_sim.correct.report import CorrectionReport, ObjectFacts, Stability
from cast_sim.scene import Camera, Scene, SceneObject


def _box(ext: tuple[float, float, float]) -> trimesh.Trimesh:
    b = trimesh.creation.box(ext)
    b.apply_translation((0, 0, ext[2] / 2))
    return b


def _obj(name: str, mesh: trimesh.Trimesh, xyz: tuple[float, float, float], tilt_deg: float = 0.0) -> SceneObject:
    m = np.eye(4)
    c, s = np.cos(np.radians(tilt_deg)), np.sin(np.radians(tilt_deg))
    m[:3, :3] = [[1, 0, 0], [0, c, -s], [0, s, c]]
    m[:3, 3] = xyz
    return SceneObject(name=name, label=name, mask_id=1, mesh=mesh, world_from_object=m,
                       initial_world_from_object=m, collision=(mesh.copy(),))


def test_the_report_of_a_correction_reads_back_to_the_same_json() -> None:
    lower, upper, side = _box((0.1, 0.1, 0.05)), _box((0.06, 0.06, 0.04)), _box((0.04, 0.04, 0.04))
    s = Scene(camera=Camera(64, 48, 50.0, 50.0, 32.0, 24.0), objects=(
        _obj("lower", lower, (0.0, 0.0, 0.002)),
        _obj("upper", upper, (0.01, 0.0, 0.0515), tilt_deg=3.0),
        _obj("side", side, (0.068, 0.0, 0.0)),
    ))
    out = correct(s, CorrectOptions(iterations=20))
    report = CorrectionReport.from_json(out.correction)
    assert json.dumps(report.to_json()) == json.dumps(out.correction)  # same keys, same order
    assert {"relations", "objects", "levels", "iterations", "seconds", "messages", "options"} <= out.correction.keys()
    assert list(report.objects) == ["lower", "upper", "side"]


def test_facts_keep_the_order_they_were_recorded_in() -> None:
    """A stacked object pushed along with its support is separated before its own level turns it."""
    facts = ObjectFacts().with_facts(separated_mm=1.5).with_facts(aligned_deg=2.0)
    facts = facts.with_facts(stability=Stability(0.1, None, None), snap_mm=0.2).with_facts(separated_mm=0.5)
    doc = facts.to_json()
    assert list(doc) == ["separated_mm", "aligned_deg", "facet_tilt_deg", "com_inside_support", "com_margin_mm",
                         "snap_mm"]
    assert doc["separated_mm"] == 0.5 and doc["com_inside_support"] is None
    assert ObjectFacts.from_json(doc) == facts
    with pytest.raises(ValueError, match="unknown facts"):
        ObjectFacts().with_facts(moved_mm=1.0)
