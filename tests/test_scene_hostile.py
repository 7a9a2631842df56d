"""Hostile scene folders: every malformed scene.json, file or path is one SceneFormatError line.

Named cases from the issue, property-based fuzzing of scene.json (bytes, JSON values, and
a valid document with one field replaced), paths escaping the folder, corrupt photo, masks,
depth and meshes, long labels, and the CLI's exit code and single stderr line.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import trimesh
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from cast_sim.errors import CastSimError, SceneFormatError
from cast_sim.scene import (
    MAX_NAME_LENGTH,
    MAX_SLUG_LENGTH,
    PLANE,
    Camera,
    Relation,
    Scene,
    SceneObject,
    load,
    save,
    slugify,
)

W, H = 32, 24

FUZZ = settings(
    max_examples=150,
    deadline=None,
    derandomize=True,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)


def _pose(x: float, y: float) -> np.ndarray:
    m = np.eye(4)
    m[:3, 3] = (x, y, 0.0)
    return m


def _tiny_scene() -> Scene:
    box = trimesh.creation.box((0.1, 0.08, 0.05))
    box.apply_translation((0, 0, 0.025))
    cam = Camera(W, H, 30.0, 30.0, W / 2, H / 2, world_from_camera=_pose(-0.5, 0.0))
    objs = (
        SceneObject("a", "box", 1, box, _pose(0.1, 0.0), _pose(0.1, 0.0), collision=(box.convex_hull,),
                    collision_method="convex", mass=0.2, center_of_mass=np.array([0, 0, 0.025]),
                    inertia=np.eye(3) * 1e-4, extras={"future_field": [1, 2]}),
        SceneObject("b", "box", 2, box.copy(), _pose(0.1, 0.0), _pose(0.1, 0.0)),
    )
    return Scene(
        camera=cam, objects=objs,
        relations=(Relation(PLANE, "a"), Relation("a", "b")),
        photo=np.full((H, W, 3), 128, np.uint8), masks=np.zeros((H, W), np.uint16),
        depth=np.full((H, W), 1.0, np.float32), files={"mjcf": "scene.xml", "urdf": ["urdf/a.urdf"]},
        timings={"reconstruct": 1.5}, extras={"future_top": {"a": 1}},
    )


@pytest.fixture(scope="module")
def template(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A valid tiny scene folder (read-only: tests copy it)."""
    out = tmp_path_factory.mktemp("template") / "s"
    save(_tiny_scene(), out)
    return out


@pytest.fixture
def folder(template: Path, tmp_path: Path) -> Path:
    import shutil

    out = tmp_path / "s"
    shutil.copytree(template, out)
    return out


def _doc(folder: Path) -> dict[str, Any]:
    return json.loads((folder / "scene.json").read_text())


def _write(folder: Path, doc: Any) -> None:
    (folder / "scene.json").write_text(json.dumps(doc))


def _refused(folder: Path, *fragments: str, file: str = "scene.json") -> str:
    """load(folder) raises one SceneFormatError line starting with ``file`` and holding ``fragments``."""
    with pytest.raises(SceneFormatError) as e:
        load(folder)
    message = str(e.value)
    assert "\n" not in message and "\r" not in message, message
    assert message.startswith(f"{folder / file}: "), message
    for fragment in fragments:
        assert fragment in message, message
    return message


def _loads_or_refuses(folder: Path) -> None:
    """The fuzzing property: a valid Scene, or a one-line CastSimError, never another exception."""
    try:
        scene = load(folder)
    except CastSimError as e:
        assert "\n" not in str(e) and "\r" not in str(e), str(e)
        return
    assert isinstance(scene, Scene)
    cam = scene.camera
    assert all(isinstance(v, int) and v > 0 for v in (cam.width, cam.height))
    assert all(np.isfinite(v) for v in (cam.fx, cam.fy, cam.cx, cam.cy)) and min(cam.fx, cam.fy) > 0
    assert np.all(np.isfinite(scene.gravity)) and len(scene.gravity) == 3
    names = set(scene.names)
    for o in scene.objects:
        assert np.all(np.isfinite(o.world_from_object)) and np.all(np.isfinite(o.initial_world_from_object))
        assert o.mass is None or (np.isfinite(o.mass) and o.mass > 0)
        assert np.isfinite(o.density) and np.isfinite(o.friction) and len(o.color) == 4
    for r in scene.relations:
        assert r.child in names and (r.parent in names or r.parent == PLANE)


# --------------------------------------------------------------------------- named cases


def _set(path: tuple, value: Any) -> Callable[[dict], None]:
    def change(doc: dict) -> None:
        target = doc
        for key in path[:-1]:
            target = target[key]
        target[path[-1]] = value

    return change


def _delete(path: tuple) -> Callable[[dict], None]:
    def change(doc: dict) -> None:
        target = doc
        for key in path[:-1]:
            target = target[key]
        del target[path[-1]]

    return change


FIELD_CASES = [
    ("objects-int", _set(("objects",), [1]),
     "objects[0]: expected an object {name, mesh, world_from_object, ...}, got 1"),
    ("objects-not-list", _set(("objects",), {"a": 1}), "objects: expected a list of objects"),
    ("numeric-name", _set(("objects", 0, "name"), 5), "objects[0].name: expected an object name"),
    ("long-name", _set(("objects", 0, "name"), "a" * 5000), "objects[0].name: expected an object name"),
    ("plane-name", _set(("objects", 1, "name"), PLANE), "objects[1].name:"),
    ("duplicate-name", _set(("objects", 1, "name"), "a"), "objects[1].name: 'a' is already the name of objects[0]"),
    ("missing-name", _delete(("objects", 0, "name")), "objects[0].name: missing"),
    ("files-list", _set(("files",), []), "files: expected an object {format: path or list of paths}, got []"),
    ("files-number", _set(("files", "mjcf"), 3), "files.mjcf: expected a path or a list of paths, got 3"),
    ("gravity-string", _set(("gravity",), "down"), "gravity: expected 3 finite numbers, got 'down'"),
    ("gravity-two", _set(("gravity",), [0, 0]), "gravity: expected 3 finite numbers, got [0, 0]"),
    ("pose-string", _set(("objects", 0, "world_from_object"), "identity"),
     "objects[0].world_from_object: expected a 4x4 matrix"),
    ("pose-scaled", _set(("objects", 0, "world_from_object"), np.diag([2.0, 2, 2, 1]).tolist()),
     "objects[0].world_from_object: expected a rigid transform"),
    ("pose-missing", _delete(("objects", 0, "world_from_object")), "objects[0].world_from_object: missing"),
    ("initial-bool", _set(("objects", 1, "initial_world_from_object"), True),
     "objects[1].initial_world_from_object: expected a 4x4 matrix"),
    ("mass-string", _set(("objects", 0, "mass"), "heavy"), "objects[0].mass: expected a finite number, got 'heavy'"),
    ("mass-negative", _set(("objects", 0, "mass"), -1), "objects[0].mass: expected a number > 0, got -1"),
    ("friction-list", _set(("objects", 0, "friction"), [1]), "objects[0].friction: expected a finite number"),
    ("mask-id-float", _set(("objects", 0, "mask_id"), 1.5), "objects[0].mask_id: expected an integer, got 1.5"),
    ("mask-id-big", _set(("objects", 0, "mask_id"), 10**200), "objects[0].mask_id: expected an integer from 0"),
    ("color-range", _set(("objects", 0, "color"), [2, 0, 0, 1]), "objects[0].color[0]: expected a number from 0"),
    ("inertia-shape", _set(("objects", 0, "inertia"), [[1, 2], [3, 4]]), "objects[0].inertia: expected a 3x3"),
    ("com-string", _set(("objects", 0, "center_of_mass"), "middle"), "objects[0].center_of_mass: expected 3"),
    ("label-dict", _set(("objects", 0, "label"), {"x": 1}), "objects[0].label: expected a string"),
    ("collision-string", _set(("objects", 0, "collision"), "objects/a/collision_0.obj"),
     "objects[0].collision: expected a list of paths"),
    ("mesh-number", _set(("objects", 0, "mesh"), 7), "objects[0].mesh: expected a path relative to the scene"),
    ("camera-missing", _delete(("camera",)), "camera: missing"),
    ("camera-list", _set(("camera",), [1, 2]), "camera: expected an object {width, height"),
    ("camera-fx-missing", _delete(("camera", "fx")), "camera.fx: missing"),
    ("camera-width-string", _set(("camera", "width"), "32"), "camera.width: expected an integer, got '32'"),
    ("camera-width-huge", _set(("camera", "width"), 10**9), "camera.width: expected an integer from 1 to"),
    ("camera-fx-zero", _set(("camera", "fx"), 0), "camera.fx: expected a number > 0, got 0"),
    ("camera-pose", _set(("camera", "world_from_camera"), [[1, 0], [0, 1]]), "camera.world_from_camera:"),
    ("plane-normal", _set(("support_plane", "normal"), [0, 0, 0]), "support_plane.normal: expected a non-zero"),
    ("plane-offset", _set(("support_plane", "offset"), None), "support_plane.offset: expected a finite number"),
    ("relation-unknown-parent", _set(("relations", 1, "parent"), "x"),
     "relations[1].parent: unknown object 'x' (objects are: a, b;"),
    ("relation-unknown-child", _set(("relations", 0, "child"), "zz"), "relations[0].child: unknown object 'zz'"),
    ("relation-int", _set(("relations",), [3]), "relations[0]: expected an object {parent, child"),
    ("relation-kind", _set(("relations", 1, "kind"), "glue"), "relations[1].kind: expected one of support, contact"),
    ("relation-self", _set(("relations", 1, "child"), "a"), "relations[1].child: 'a' cannot relate to itself"),
    ("relation-plane-child", _set(("relations", 1, "child"), PLANE), "relations[1].child: the support plane"),
    ("relation-missing-parent", _delete(("relations", 0, "parent")), "relations[0].parent: missing"),
    ("version-bool", _set(("version",), True), "version: True is not supported"),
    ("version-float", _set(("version",), 1.0), "version: 1.0 is not supported"),
    ("version-missing", _delete(("version",)), "version: missing"),
    ("timings-string", _set(("timings", "reconstruct"), "fast"), "timings.reconstruct: expected a finite number"),
    ("warnings-ints", _set(("warnings",), [1]), "warnings[0]: expected a string, got 1"),
    ("inputs-list", _set(("inputs",), [1]), "inputs: expected an object, got [1]"),
    ("odd-files-key", _set(("files", "a\nb"), 1), "files['a\\nb']: expected a path"),
]


@pytest.mark.parametrize(("change", "expected"), [c[1:] for c in FIELD_CASES], ids=[c[0] for c in FIELD_CASES])
def test_malformed_fields_name_the_file_and_the_field(folder, change, expected):
    doc = _doc(folder)
    change(doc)
    _write(folder, doc)
    _refused(folder, expected)


def _replace_text(old: str, new: str) -> Callable[[str], str]:
    return lambda text: text.replace(old, new, 1)


TEXT_CASES = [
    ("nan", _replace_text('"mass": 0.2', '"mass": NaN'), "objects[0].mass: NaN is not a finite number"),
    ("infinity", _replace_text('"gravity": [0.0, 0.0, -9.81]', '"gravity": [0.0, 0.0, -Infinity]'),
     "gravity[2]: -Infinity is not a finite number"),
    ("overflowing-float", _replace_text('"fx": 30.0', '"fx": 1e400'), "camera.fx: 1e400 is too large for a number"),
    ("huge-int", _replace_text('"mask_id": 2', '"mask_id": ' + "9" * 400),
     "objects[1].mask_id: an integer of 400 digits is too large for a number"),
    ("nan-in-extras", _replace_text('"future_top": {"a": 1}', '"future_top": {"a": [1, NaN]}'),
     "future_top.a[1]: NaN is not a finite number"),
    ("deep-nesting", _replace_text('"future_top": {"a": 1}', '"future_top": ' + "[" * 5000 + "]" * 5000),
     "nested deeper than"),
    ("not-utf8", lambda text: "\udcff", "not UTF-8"),
    ("top-level-list", lambda text: "[1, 2]", "expected a JSON object {version, camera, objects, ...}, got [1, 2]"),
]


@pytest.mark.parametrize(("change", "expected"), [c[1:] for c in TEXT_CASES], ids=[c[0] for c in TEXT_CASES])
def test_malformed_json_names_the_file(folder, change, expected):
    text = json.dumps(_doc(folder))
    changed = change(text)
    assert changed != text
    (folder / "scene.json").write_bytes(changed.encode("utf-8", "surrogateescape"))
    _refused(folder, expected)


# --------------------------------------------------------------------------- paths


PATH_CASES = [
    ("mesh-absolute", ("objects", 0, "mesh"), "/etc/passwd", "objects[0].mesh: '/etc/passwd' is absolute"),
    ("mesh-climbs", ("objects", 0, "mesh"), "../../../../etc/passwd", "objects[0].mesh: '../../../../etc/passwd' climbs"),
    ("mesh-climbs-back-in", ("objects", 0, "mesh"), "../s/objects/a/visual.obj", "objects[0].mesh:"),
    ("collision-absolute", ("objects", 0, "collision", 0), "/tmp/x.obj", "objects[0].collision[0]: '/tmp/x.obj'"),
    ("collision-number", ("objects", 0, "collision", 0), 3, "objects[0].collision[0]: expected a path"),
    ("texture-climbs", ("objects", 1, "texture"), "../t.png", "objects[1].texture: '../t.png' climbs"),
    ("urdf-absolute", ("objects", 0, "urdf"), "/root/a.urdf", "objects[0].urdf: '/root/a.urdf' is absolute"),
    ("urdf-list", ("objects", 0, "urdf"), ["a"], "objects[0].urdf: expected a path"),
    ("files-absolute", ("files", "mjcf"), "/tmp/scene.xml", "files.mjcf: '/tmp/scene.xml' is absolute"),
    ("files-list-climbs", ("files", "urdf", 0), "urdf/../../x.urdf", "files.urdf[0]: 'urdf/../../x.urdf' climbs"),
    ("files-nul", ("files", "preview"), "a\x00b", "files.preview: 'a\\x00b' holds a NUL"),
    ("files-windows-drive", ("files", "usd"), "C:\\scene.usda", "files.usd:"),
    ("files-backslash-climb", ("files", "usd"), "..\\..\\scene.usda", "files.usd:"),
    ("files-empty", ("files", "usd"), "", "files.usd: '' is empty"),
    ("masks-entry-absolute", ("files", "masks"), "/etc/masks.png", "files.masks:"),
]


@pytest.mark.parametrize(("where", "value", "expected"), [c[1:] for c in PATH_CASES], ids=[c[0] for c in PATH_CASES])
def test_paths_outside_the_folder_are_refused(folder, where, value, expected):
    doc = _doc(folder)
    _set(where, value)(doc)
    _write(folder, doc)
    _refused(folder, expected)


def test_symlink_leading_outside_is_refused(folder, tmp_path):
    outside = tmp_path / "outside.obj"
    outside.write_text((folder / "objects" / "b" / "visual.obj").read_text())
    (folder / "objects" / "b" / "visual.obj").unlink()
    os.symlink(outside, folder / "objects" / "b" / "visual.obj")
    _refused(folder, "objects[1].mesh: 'objects/b/visual.obj' leads outside the scene folder")


def test_symlinked_folder_leading_outside_is_refused(folder, tmp_path):
    doc = _doc(folder)
    os.symlink(tmp_path, folder / "up")
    doc["files"]["mjcf"] = "up/x.xml"
    _write(folder, doc)
    _refused(folder, "files.mjcf: 'up/x.xml' leads outside")


def test_symlinked_photo_leading_outside_is_refused(folder, tmp_path):
    (folder / "photo.png").rename(tmp_path / "photo.png")
    os.symlink(tmp_path / "photo.png", folder / "photo.png")
    _refused(folder, "leads outside", file="photo.png")


# --------------------------------------------------------------------------- corrupt files


def _truncate(path: Path) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])


def _random(path: Path) -> None:
    path.write_bytes(np.random.default_rng(1).integers(0, 256, 2000, dtype=np.uint8).tobytes())


def _image(array: np.ndarray) -> Callable[[Path], None]:
    def write(path: Path) -> None:
        from PIL import Image

        Image.fromarray(array).save(path, format="PNG")

    return write


def _npy(array: np.ndarray, **kwargs: Any) -> Callable[[Path], None]:
    return lambda path: np.save(path, array, **kwargs)


def _pickle(path: Path) -> None:
    import pickle

    path.write_bytes(pickle.dumps({"depth": 1}))


def _obj(text: str) -> Callable[[Path], None]:
    return lambda path: path.write_text(text)


FILE_CASES = [
    ("photo-truncated", "photo.png", _truncate, "not a readable image"),
    ("photo-random", "photo.png", _random, "not a readable image"),
    ("photo-wrong-size", "photo.png", _image(np.zeros((H + 1, W, 3), np.uint8)), "but the camera in scene.json is 32x24"),
    ("masks-random", "masks.png", _random, "not a readable image"),
    ("masks-rgb", "masks.png", _image(np.zeros((H, W, 3), np.uint8)), "expected a single-channel integer image"),
    ("masks-wrong-size", "masks.png", _image(np.zeros((4, 4), np.uint16)), "4x4 pixels"),
    ("depth-truncated", "depth.npy", _truncate, "not a readable .npy array"),
    ("depth-random", "depth.npy", _random, "not a readable .npy array"),
    ("depth-pickle", "depth.npy", _pickle, "not a readable .npy array"),
    ("depth-object-array", "depth.npy", _npy(np.array([{"a": 1}] * 3, dtype=object), allow_pickle=True),
     "expected float depths"),
    ("depth-wrong-shape", "depth.npy", _npy(np.ones((H, W + 1), np.float32)), "expected shape (24, 32)"),
    ("depth-wrong-dtype", "depth.npy", _npy(np.ones((H, W), np.int64)), "expected float depths"),
    ("depth-inf", "depth.npy", _npy(np.full((H, W), np.inf, np.float32)), "depths must be >= 0"),
    ("mesh-random", "objects/b/visual.obj", _random, "objects[1].mesh"),
    ("mesh-empty", "objects/b/visual.obj", _obj(""), "not a triangle mesh (listed as objects[1].mesh in scene.json)"),
    ("mesh-nan", "objects/b/visual.obj", _obj("v nan 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n"), "not finite"),
    ("mesh-bad-faces", "objects/b/visual.obj", _obj("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 9\n"), "objects[1].mesh"),
    ("collision-random", "objects/a/collision_0.obj", _random, "objects[0].collision[0]"),
]


@pytest.mark.parametrize(("name", "corrupt", "expected"), [c[1:] for c in FILE_CASES], ids=[c[0] for c in FILE_CASES])
def test_corrupt_files_name_the_file(folder, name, corrupt, expected):
    corrupt(folder / name)
    _refused(folder, expected, file=name)


def test_corrupt_texture_names_the_file_and_the_field(folder):
    doc = _doc(folder)
    doc["objects"][1]["texture"] = "objects/b/texture.png"
    _write(folder, doc)
    _random(folder / "objects" / "b" / "texture.png")
    _refused(folder, "not a readable image", file="objects/b/texture.png")


def test_control_characters_in_paths_stay_on_one_line(folder):
    doc = _doc(folder)
    doc["objects"][1]["mesh"] = "objects/b/new\nline.obj"
    _write(folder, doc)
    with pytest.raises(SceneFormatError) as e:
        load(folder)
    message = str(e.value)
    assert "\n" not in message and message.startswith(repr(str(folder / "objects" / "b" / "new\nline.obj")))
    assert "missing (listed as objects[1].mesh in scene.json)" in message


# --------------------------------------------------------------------------- names


def test_slugify_caps_long_labels():
    for label in ("a" * 5000, "é" * 300 + "x" * 300, "Ünïcødé " * 300, "mug " * 2000, "x" * 63 + " y"):
        slug = slugify(label)
        assert 0 < len(slug) <= MAX_SLUG_LENGTH and len(slug.encode()) <= MAX_SLUG_LENGTH, slug
        assert not slug.endswith("_") and not slug.startswith("_")
    assert slugify("a" * 5000) == "a" * MAX_SLUG_LENGTH
    assert slugify("x" * 63 + " y") == "x" * 63
    assert slugify("é" * 300) == "object" and slugify("") == "object" and slugify("____") == "object"


def test_long_labels_make_unique_usable_names(tmp_path):
    from cast_sim.reconstruct.stage import _unique_names

    labels = ["a" * 5000, "a" * 5000 + "b", "a" * 4000, "é" * 300, "漢字" * 150, "mug", "mug"]
    names = _unique_names(labels)
    assert len(set(names)) == len(names)
    box = trimesh.creation.box((0.1, 0.1, 0.1))
    for name in names:
        assert len(name) <= MAX_NAME_LENGTH
        SceneObject(name, "x", 1, box, np.eye(4), np.eye(4))  # a valid object name
        (tmp_path / "objects" / name).mkdir(parents=True)  # and a valid folder name
        (tmp_path / "urdf").mkdir(exist_ok=True)
        (tmp_path / "urdf" / f"{name}.urdf").write_text("")


def test_object_names_longer_than_the_cap_are_refused():
    box = trimesh.creation.box((0.1, 0.1, 0.1))
    with pytest.raises(SceneFormatError, match="slug"):
        SceneObject("a" * (MAX_NAME_LENGTH + 1), "x", 1, box, np.eye(4), np.eye(4))


# --------------------------------------------------------------------------- fuzzing

json_values = st.recursive(
    st.none()
    | st.booleans()
    | st.integers()
    | st.integers(min_value=10**300, max_value=10**320)
    | st.floats(allow_nan=True, allow_infinity=True)
    | st.text(max_size=20),
    lambda children: st.lists(children, max_size=5) | st.dictionaries(st.text(max_size=8), children, max_size=5),
    max_leaves=12,
)


_TOKEN = re.compile(rb'"(?:[^"\\]|\\.)*"|-?[0-9][0-9.eE+-]*|true|false|null|[{}\[\]:,]')
_NOISE = st.binary(max_size=8) | st.sampled_from(
    [b"", b"[]", b"{}", b"null", b"true", b'"x"', b"-1", b"0", b"1e400", b"NaN", b"[1]", b'{"a":', b"]", b'"'])


@st.composite
def _mangled_scene_bytes(draw: st.DrawFn, valid: bytes) -> bytes:
    """The bytes of a valid scene.json with a few JSON tokens or byte spans replaced."""
    data = valid
    for _ in range(draw(st.integers(1, 3))):
        tokens = [m.span() for m in _TOKEN.finditer(data)]
        if draw(st.booleans()) and tokens:
            start, end = draw(st.sampled_from(tokens))
        else:
            start = draw(st.integers(0, len(data)))
            end = min(len(data), start + draw(st.integers(0, 8)))
        data = data[:start] + draw(_NOISE) + data[end:]
    return data


@FUZZ
@given(data=st.data())
def test_fuzz_arbitrary_bytes(folder, valid_doc, data):
    valid = json.dumps(valid_doc).encode()
    raw = data.draw(st.binary(max_size=400) | _mangled_scene_bytes(valid), label="scene.json")
    (folder / "scene.json").write_bytes(raw)
    _loads_or_refuses(folder)


_TOP = ("camera", "gravity", "support_plane", "files", "objects", "relations", "inputs", "timings",
        "warnings", "correction", "validation")


@FUZZ
@given(value=json_values | st.dictionaries(st.sampled_from(_TOP), json_values, max_size=6).map(
    lambda fields: {"version": 1, **fields}))
def test_fuzz_arbitrary_json(folder, value):
    """Any JSON value, and any object of the right version with arbitrary known fields."""
    (folder / "scene.json").write_text(json.dumps(value))
    _loads_or_refuses(folder)


def _json_paths(value: Any, prefix: tuple = ()) -> list[tuple]:
    paths = [prefix] if prefix else []
    items = value.items() if isinstance(value, dict) else enumerate(value) if isinstance(value, list) else ()
    for k, v in items:
        paths += _json_paths(v, (*prefix, k))
    return paths


@pytest.fixture(scope="module")
def valid_doc(template: Path) -> dict[str, Any]:
    doc = json.loads((template / "scene.json").read_text())
    load(template)  # the document every mutation starts from is valid
    return doc


@FUZZ
@given(data=st.data())
def test_fuzz_one_field_of_a_valid_scene(folder, valid_doc, data):
    path = data.draw(st.sampled_from(_json_paths(valid_doc)), label="path")
    doc = json.loads(json.dumps(valid_doc))
    if data.draw(st.booleans(), label="delete"):
        _delete(path)(doc)
    else:
        _set(path, data.draw(json_values, label="value"))(doc)
    _write(folder, doc)
    _loads_or_refuses(folder)


# --------------------------------------------------------------------------- CLI


@pytest.mark.parametrize("command", ["validate", "correct"])
def test_cli_on_a_malformed_scene_prints_one_line_and_exits_2(folder, command):
    doc = _doc(folder)
    doc["objects"][1]["mass"] = "heavy"
    _write(folder, doc)
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"), "COLUMNS": "80"}
    p = subprocess.run([sys.executable, "-m", "cast_sim.cli", command, str(folder)],
                       capture_output=True, text=True, env=env, timeout=180, check=False)
    assert p.returncode == 2, (p.stdout, p.stderr)
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1, p.stderr
    assert "Traceback" not in p.stderr
    assert lines[0].startswith("error:") and str(folder / "scene.json") in lines[0]
    assert "objects[1].mass: expected a finite number, got 'heavy'" in lines[0]
