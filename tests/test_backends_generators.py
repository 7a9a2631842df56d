"""Object generators: a test plugin found through the entry point group, aligned into the scene."""

from __future__ import annotations

import json
import textwrap
from pathlib import Path

import numpy as np
import pytest
import synth
import trimesh
from PIL import Image
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from cast_sim.backends import generators
from cast_sim.backends.generators import GeneratorOptions, available, check_generator
from cast_sim.errors import BackendError
from cast_sim.reconstruct import ReconstructOptions, load_inputs, reconstruct

PLUGIN = '''
import numpy as np
import synth

CALLS = []


class Known:
    """Returns the true mug shape at unit size, yawed, in its own frame."""

    name = "known"

    def generate(self, item):
        CALLS.append(item)
        mesh = synth.mug()
        mesh.apply_scale(1 / 0.09)
        c, s = np.cos(0.7), np.sin(0.7)
        rot = np.eye(4)
        rot[:2, :2] = [[c, -s], [s, c]]
        mesh.apply_transform(rot)
        return mesh


def make():
    return Known()
'''


@pytest.fixture
def plugin(tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    """A distribution on sys.path whose entry point ``known`` is the generator above."""
    site = tmp_path / "site"
    (site / "cast_known_plugin-0.1.dist-info").mkdir(parents=True)
    (site / "cast_known_plugin-0.1.dist-info" / "METADATA").write_text(
        "Metadata-Version: 2.1\nName: cast-known-plugin\nVersion: 0.1\n")
    (site / "cast_known_plugin-0.1.dist-info" / "entry_points.txt").write_text(
        "[cast_sim.generators]\nknown = cast_known_plugin:make\n")
    (site / "cast_known_plugin.py").write_text(textwrap.dedent(PLUGIN))
    monkeypatch.syspath_prepend(str(site))
    import importlib

    return importlib.import_module("cast_known_plugin")


def _scene_files(tmp_path: Path) -> tuple[Path, np.ndarray, np.ndarray]:
    mug = synth.mug()
    truth = np.eye(4)
    truth[:3, :3] = Rotation.from_euler("z", 130, degrees=True).as_matrix()
    truth[:3, 3] = [0.03, -0.02, -mug.bounds[0, 2]]
    world = mug.copy()
    world.apply_transform(truth)
    cam = synth.orbit_camera(35.0, 20.0, 0.45)
    r = synth.render([world], [(200, 50, 50)], cam, width=200, height=150)
    Image.fromarray(r.rgb).save(tmp_path / "rgb.png")
    np.save(tmp_path / "depth.npy", r.depth)
    Image.fromarray(r.masks.astype(np.uint16)).save(tmp_path / "masks.png")
    K = r.K
    (tmp_path / "intrinsics.json").write_text(json.dumps(
        {"fx": K[0, 0], "fy": K[1, 1], "cx": K[0, 2], "cy": K[1, 2], "width": 200, "height": 150}))
    (tmp_path / "labels.json").write_text(json.dumps({"1": "mug"}))
    cam_from_world = np.linalg.inv(cam)
    return tmp_path, world.apply_transform(cam_from_world), cam


def test_plugin_through_registry_and_alignment(plugin, tmp_path: Path) -> None:
    assert "known" in available()
    check_generator("known")
    folder, truth_cam, _ = _scene_files(tmp_path)
    inputs = load_inputs(folder / "rgb.png", depth=folder / "depth.npy", masks=folder / "masks.png",
                         intrinsics=folder / "intrinsics.json", labels=folder / "labels.json")
    scene = reconstruct(inputs, ReconstructOptions(generator=GeneratorOptions(name="known")))
    (obj,) = scene.objects
    assert obj.completion == "generator:known"
    assert obj.mesh.is_watertight
    (item,) = plugin.CALLS
    assert item.name == "mug_0" and item.label == "mug"
    assert item.crop.shape[:2] == item.mask.shape and item.mask.any() and len(item.points) > 300
    rec = scene.inputs["generator"]["objects"]["mug_0"]
    assert rec["silhouette_iou"] > 0.85 and rec["chamfer_mm"] < 1.5
    # The placed mesh coincides with the true mug (compared in the camera frame, which
    # both share; the reconstruction's world frame has its own origin and yaw).
    placed = obj.mesh.copy()
    placed.apply_transform(obj.world_from_object)
    placed.apply_transform(np.linalg.inv(scene.camera.world_from_camera))
    a = trimesh.sample.sample_surface(placed, 3000, seed=0)[0]
    b = trimesh.sample.sample_surface(truth_cam, 3000, seed=1)[0]
    chamfer = (cKDTree(b).query(a)[0].mean() + cKDTree(a).query(b)[0].mean()) / 2
    assert chamfer < 0.005, chamfer
    assert abs(placed.volume / truth_cam.volume - 1) < 0.08


def test_unknown_and_missing_generators_are_backend_errors() -> None:
    with pytest.raises(BackendError, match="unknown generator 'nope'.*triposr"):
        check_generator("nope")
    for name, package in (("triposr", "tsr"), ("sf3d", "sf3d"), ("trellis", "trellis"), ("sam3d", "sam3d_objects")):
        try:
            __import__(package)
        except ImportError:
            with pytest.raises(BackendError, match=f"{name} generator needs the Python package '{package}'"):
                check_generator(name)


def test_registered_factory_gets_its_options() -> None:
    seen = []

    class Box:
        name = "box"

        def generate(self, item):
            return trimesh.creation.box((1.0, 1.0, 1.0))

    generators.register("test-box", lambda opts: seen.append(opts) or Box())
    try:
        gen = generators.load_generator(GeneratorOptions(name="test-box", seed=3))
        assert gen.name == "box" and seen[0].seed == 3
    finally:
        generators._REGISTRY.pop("test-box")
