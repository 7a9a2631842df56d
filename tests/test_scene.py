"""scene.json round trip, unknown-field preservation, version and format errors, atomic output."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest
import trimesh

from cast_sim.errors import SceneFormatError
from cast_sim.outdir import claim_output
from cast_sim.scene import PLANE, Camera, Relation, Scene, SceneObject, load, save, slugify


def _pose(x: float, y: float, yaw_deg: float = 0.0) -> np.ndarray:
    m = trimesh.transformations.rotation_matrix(np.radians(yaw_deg), (0, 0, 1))
    m[:3, 3] = (x, y, 0.0)
    return m


def _scene() -> Scene:
    box = trimesh.creation.box((0.1, 0.08, 0.05))
    box.apply_translation((0, 0, 0.025))
    cyl = trimesh.creation.cylinder(radius=0.03, height=0.1, sections=24)
    cyl.apply_translation((0, 0, 0.05))
    cam = Camera(640, 480, 500.0, 500.0, 320.0, 240.0, world_from_camera=_pose(-0.5, 0.0, 30.0))
    objs = (
        SceneObject("box_0", "box", 1, box, _pose(0.1, 0.0, 20), _pose(0.1, 0.0, 18),
                    collision=(box.convex_hull,), collision_method="convex", mass=0.2,
                    center_of_mass=np.array([0, 0, 0.025]), inertia=np.eye(3) * 1e-4,
                    completion="carve+box", visible_points=1234, extras={"future_field": [1, 2]}),
        SceneObject("can_0", "can", 2, cyl, _pose(-0.1, 0.05), _pose(-0.1, 0.05)),
    )
    return Scene(
        camera=cam, objects=objs,
        relations=(Relation(PLANE, "box_0"), Relation("box_0", "can_0", "contact", "edge", "user")),
        photo=np.full((480, 640, 3), 128, np.uint8),
        masks=np.zeros((480, 640), np.uint16),
        depth=np.full((480, 640), 1.0, np.float32),
        inputs={"depth_source": "file"}, timings={"reconstruct": 1.5},
        extras={"future_top": {"a": 1}},
    )


def test_round_trip(tmp_path):
    scene = _scene()
    save(scene, tmp_path)
    back = load(tmp_path)
    assert back.names == scene.names
    for a, b in zip(scene.objects, back.objects):
        np.testing.assert_allclose(a.world_from_object, b.world_from_object)
        np.testing.assert_allclose(a.initial_world_from_object, b.initial_world_from_object)
        assert len(a.collision) == len(b.collision)
        np.testing.assert_allclose(a.mesh.volume, b.mesh.volume, rtol=1e-6)
        assert (a.mass, a.completion, a.visible_points, a.label, a.mask_id) == (
            b.mass, b.completion, b.visible_points, b.label, b.mask_id)
    assert back.relations == scene.relations
    np.testing.assert_allclose(back.camera.world_from_camera, scene.camera.world_from_camera)
    assert back.camera.K.tolist() == scene.camera.K.tolist()
    assert back.photo.shape == (480, 640, 3) and back.depth.dtype == np.float32
    # A second save of what was loaded writes the same document.
    save(back, tmp_path / "again")
    assert json.loads((tmp_path / "scene.json").read_text()) == json.loads(
        (tmp_path / "again" / "scene.json").read_text())


def test_manifest_matches_design(tmp_path):
    save(_scene(), tmp_path)
    doc = json.loads((tmp_path / "scene.json").read_text())
    assert doc["version"] == 1 and doc["generator"].startswith("cast-sim ")
    assert doc["gravity"] == [0.0, 0.0, -9.81]
    assert doc["support_plane"] == {"normal": [0.0, 0.0, 1.0], "offset": 0.0}
    obj = doc["objects"][0]
    for key in ("name", "label", "mask_id", "mesh", "collision", "urdf", "world_from_object",
                "initial_world_from_object", "mass", "density", "friction", "completion",
                "visible_points"):
        assert key in obj
    assert obj["mesh"] == "objects/box_0/visual.obj"
    assert obj["collision"] == ["objects/box_0/collision_0.obj"]
    assert (tmp_path / obj["mesh"]).is_file() and (tmp_path / obj["collision"][0]).is_file()
    assert doc["inputs"]["photo"] == "photo.png" and (tmp_path / "photo.png").is_file()
    assert doc["files"]["masks"] == "masks.png"


def test_unknown_fields_are_preserved(tmp_path):
    save(_scene(), tmp_path)
    back = load(tmp_path)
    assert back.extras == {"future_top": {"a": 1}}
    assert back.object("box_0").extras == {"future_field": [1, 2]}
    save(back, tmp_path / "b")
    doc = json.loads((tmp_path / "b" / "scene.json").read_text())
    assert doc["future_top"] == {"a": 1} and doc["objects"][0]["future_field"] == [1, 2]


@pytest.mark.parametrize("version", [2, None, "1"])
def test_other_versions_are_rejected(tmp_path, version):
    save(_scene(), tmp_path)
    doc = json.loads((tmp_path / "scene.json").read_text())
    doc["version"] = version
    (tmp_path / "scene.json").write_text(json.dumps(doc))
    with pytest.raises(SceneFormatError, match="version"):
        load(tmp_path)


def test_format_errors(tmp_path):
    with pytest.raises(SceneFormatError, match="no scene.json"):
        load(tmp_path)
    (tmp_path / "scene.json").write_text("{not json")
    with pytest.raises(SceneFormatError, match="not valid JSON"):
        load(tmp_path)
    save(_scene(), tmp_path)
    (tmp_path / "objects" / "can_0" / "visual.obj").unlink()
    with pytest.raises(SceneFormatError, match="missing"):
        load(tmp_path)


def test_invariants():
    s = _scene()
    with pytest.raises(SceneFormatError, match="unique"):
        replace(s, objects=(s.objects[0], s.objects[0]))
    with pytest.raises(SceneFormatError, match="slug"):
        replace(s.objects[0], name="Bad Name")
    with pytest.raises(SceneFormatError, match="rigid"):
        replace(s.objects[0], world_from_object=np.diag([2.0, 2.0, 2.0, 1.0]))
    with pytest.raises(SceneFormatError, match="kind"):
        Relation("a", "b", kind="glue")
    with pytest.raises(KeyError, match="box_0, can_0"):
        s.object("nope")
    assert slugify("Coffee Mug!") == "coffee_mug"
    assert abs(s.camera.fovx_deg - 2 * np.degrees(np.arctan(320 / 500))) < 1e-9


def test_claimed_output_leaves_nothing_on_failure(tmp_path):
    target = tmp_path / "out"
    with pytest.raises(RuntimeError):
        with claim_output(target) as staging:
            (staging.path / "half.txt").write_text("x")
            raise RuntimeError("boom")
    assert not target.exists()
    assert list(tmp_path.iterdir()) == []
    with claim_output(target) as staging:
        (staging.path / "done.txt").write_text("x")
    assert (target / "done.txt").is_file()
    with claim_output(target) as staging:
        (staging.path / "second.txt").write_text("y")
    # The ownership marker (written last) is the only file beside the work.
    assert sorted(p.name for p in target.iterdir()) == [".cast-sim", "second.txt"]
    assert [p.name for p in tmp_path.iterdir()] == ["out"]


def test_listed_files_are_every_path_of_the_manifest(tmp_path):
    """The one reader of which files a scene folder holds (resume, the recording): every path
    scene.json names, by where it names it."""
    from cast_sim.scene import listed_files

    save(_scene(), tmp_path)
    listed = listed_files(tmp_path)
    doc = json.loads((tmp_path / "scene.json").read_text())
    assert {listed[f"files.{k}"] for k in doc["files"]} == set(doc["files"].values())
    assert listed["objects.box_0.mesh"] == doc["objects"][0]["mesh"]
    parts = [v for k, v in listed.items() if k.startswith("objects.box_0.collision[")]
    assert parts == doc["objects"][0]["collision"]
    saved = [p for k, p in listed.items() if not k.endswith(".urdf")]  # urdf: written by export
    assert saved and all((tmp_path / p).is_file() for p in saved)
    (tmp_path / "scene.json").write_text("[1, 2]")
    with pytest.raises(SceneFormatError, match="expected a JSON object"):
        listed_files(tmp_path)
    with pytest.raises(SceneFormatError, match="no scene.json"):
        listed_files(tmp_path / "nowhere")
