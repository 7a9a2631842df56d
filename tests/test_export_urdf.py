"""URDF paths and friction, and the pipeline's single preview render."""

from __future__ import annotations

import logging
import shutil
from pathlib import Path

import numpy as np
import pybullet
import pytest
import synth
import trimesh
import yourdfpy
from lxml import etree
from PIL import Image

from cast_sim import api
from cast_sim.export import ExportOptions, export
from cast_sim.export import preview as preview_module
from cast_sim.scene import Camera, Scene, SceneObject
from cast_sim.validate import ValidateOptions

BOX_COLOUR = (180, 70, 40)


def _box_scene(with_photo: bool = False) -> Scene:
    """One box resting on z = 0 (nearly convex: no CoACD), optionally photographed."""
    box = trimesh.creation.box((0.10, 0.07, 0.05))
    box.apply_translation((0, 0, 0.025))
    pose = trimesh.transformations.rotation_matrix(0.4, (0, 0, 1))
    pose[:2, 3] = (0.01, -0.02)
    wfc = synth.orbit_camera(35, 180, 0.5)
    r = synth.render([box.copy().apply_transform(pose)], [BOX_COLOUR], wfc, width=96, height=72)
    cam = Camera(96, 72, r.K[0, 0], r.K[1, 1], r.K[0, 2], r.K[1, 2], wfc)
    obj = SceneObject("box_0", "box", 1, box, pose, pose.copy())
    if not with_photo:
        return Scene(camera=cam, objects=(obj,))
    return Scene(camera=cam, objects=(obj,), photo=r.rgb, masks=r.masks, depth=r.depth)


def _mesh_filenames(urdf: Path) -> list[str]:
    return [m.get("filename") for m in etree.parse(str(urdf)).iter("mesh")]


def test_urdf_mesh_paths_are_relative_and_resolve_after_moving(
    tmp_path: Path, caplog: pytest.LogCaptureFixture, monkeypatch: pytest.MonkeyPatch
) -> None:
    with caplog.at_level(logging.WARNING):
        result = export(_box_scene(), tmp_path / "a", formats=("urdf",), options=ExportOptions(preview=False))
    assert "Unable to resolve filename" not in caplog.text
    names = _mesh_filenames(tmp_path / "a" / result.scene.files["urdf"][0])
    assert names == ["../objects/box_0/visual.obj", "../objects/box_0/collision_0.obj"]

    # A moved folder, loaded from another working directory, still finds its meshes.
    moved = tmp_path / "elsewhere" / "b"
    shutil.copytree(tmp_path / "a", moved)
    shutil.rmtree(tmp_path / "a")
    monkeypatch.chdir(tmp_path)
    urdf = moved / "urdf" / "box_0.urdf"
    caplog.clear()
    with caplog.at_level(logging.WARNING):
        model = yourdfpy.URDF.load(str(urdf), build_scene_graph=False, load_meshes=True)
    assert "Unable to resolve filename" not in caplog.text
    assert model.validate(), model.errors
    client = pybullet.connect(pybullet.DIRECT)
    try:
        body = pybullet.loadURDF(str(urdf), flags=pybullet.URDF_USE_INERTIA_FROM_FILE, physicsClientId=client)
        (shape,) = pybullet.getCollisionShapeData(body, -1, physicsClientId=client)
        assert shape[2] == pybullet.GEOM_MESH
        assert Path(shape[4].decode()).resolve() == (moved / "objects" / "box_0" / "collision_0.obj").resolve()
    finally:
        pybullet.disconnect(client)


@pytest.mark.parametrize("friction", [0.35, 1.2])
def test_urdf_carries_the_scene_friction(tmp_path: Path, friction: float) -> None:
    result = export(
        _box_scene(), tmp_path, formats=("urdf",), options=ExportOptions(preview=False, friction=friction)
    )
    urdf = tmp_path / result.scene.files["urdf"][0]
    (value,) = [float(e.get("value")) for e in etree.parse(str(urdf)).iter("lateral_friction")]
    assert value == pytest.approx(friction)
    client = pybullet.connect(pybullet.DIRECT)
    try:
        body = pybullet.loadURDF(str(urdf), physicsClientId=client)
        # No changeDynamics: the value comes from the file (PyBullet's own default is 0.5).
        assert pybullet.getDynamicsInfo(body, -1, physicsClientId=client)[1] == pytest.approx(friction)
    finally:
        pybullet.disconnect(client)


def test_pipeline_renders_the_preview_once_with_the_settled_panel(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    calls: list[bool] = []
    real = preview_module.write_preview

    def counting(out_dir, scene, settled_world_from_object=None):
        calls.append(settled_world_from_object is not None)
        return real(out_dir, scene, settled_world_from_object)

    monkeypatch.setattr("cast_sim.export.stage.write_preview", counting)
    monkeypatch.setattr("cast_sim.export.preview.write_preview", counting)
    scene = api.export_scene(
        _box_scene(with_photo=True), tmp_path / "out", correct=False,
        export_options=ExportOptions(texture_size=64),
        validate_options=ValidateOptions(seconds=0.25),
    )
    assert calls == [True]
    assert scene.files["preview"] == "preview.png"
    preview = np.asarray(Image.open(tmp_path / "out" / "preview.png").convert("RGB"))
    cam = scene.camera
    assert preview.shape == (cam.height, 3 * cam.width + 8, 3)  # photo | reconstruction | settled
    assert scene.validation["mujoco"]["stable_fraction"] == 1.0


def test_pipeline_without_validation_still_writes_the_preview(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    scene = api.export_scene(
        _box_scene(with_photo=True), tmp_path / "out", correct=False, validate=False,
        export_options=ExportOptions(texture_size=64),
    )
    preview = np.asarray(Image.open(tmp_path / "out" / "preview.png").convert("RGB"))
    assert scene.files["preview"] == "preview.png"
    assert preview.shape == (scene.camera.height, 2 * scene.camera.width + 4, 3)
    assert scene.timings["export"] > 0
