"""The benchmark's hard-case units: each generates a valid scene with the ground truth it claims."""

from __future__ import annotations

import sys
from pathlib import Path

# dash ships a top-level ``benchmarks`` package into site-packages; ours must win.
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import cv2
import numpy as np
import pytest
import trimesh

from benchmarks import shapes
from benchmarks.scenes import GTScene, SceneOptions, backproject, generate_scene, visible_fraction

SEEDS = (1, 2)
MIN_PIXELS = 40


def _unit_scene(name: str, seed: int) -> GTScene:
    """A scene of one ``name`` unit and nothing else, small enough to be quick."""
    n = shapes.HARD_UNITS[name].objects
    opts = SceneOptions(width=320, height=240, min_objects=n, max_objects=n, hard_probability=1.0,
                        hard_units=(name,), min_visible_pixels=MIN_PIXELS)
    return generate_scene(seed, opts)


def _world(obj) -> trimesh.Trimesh:  # noqa: ANN001 - a GTObject
    return obj.mesh.copy().apply_transform(obj.world_from_object)


def _check_held(scene: GTScene, name: str) -> None:
    """Every held object has its support relation, touches its holder, sits in it, is not sunk in it."""
    spec = shapes.HARD_UNITS[name]
    holder, *held = scene.objects
    supports = [r for r in scene.relations if r["kind"] == "support"]
    assert {(r["parent"], r["child"], r["detail"]) for r in supports} == {
        (holder.name, h.name, spec.detail) for h in held}
    a = _world(holder)
    for h in held:
        b = _world(h)
        d = trimesh.proximity.signed_distance(a, np.concatenate([b.sample(3000, seed=1), b.vertices]))
        assert -d.max() < 0.003, (h.name, "does not touch its holder", d.max())
        assert d.max() < 1e-3, (h.name, "sunk into its holder", d.max())
        assert b.bounds[0, 2] > a.bounds[0, 2] + 0.004  # on the holder, not on the table
        centre = b.bounds.mean(axis=0)
        assert np.all(centre[:2] > a.bounds[0, :2]) and np.all(centre[:2] < a.bounds[1, :2])


@pytest.mark.parametrize("name", sorted(shapes.HARD_UNITS))
def test_unit_generates_a_valid_scene(name: str) -> None:
    spec = shapes.HARD_UNITS[name]
    for seed in SEEDS:
        scene = _unit_scene(name, seed)
        assert len(scene.objects) == spec.objects
        assert all(o.unit == name for o in scene.objects)
        assert all(o.visible_pixels >= MIN_PIXELS for o in scene.objects)
        assert scene.objects[0].world_from_object[2, 3] > -1e-3  # on the table
        if spec.objects > 1:
            _check_held(scene, name)
        else:
            assert not [r for r in scene.relations if r["kind"] == "support"]


@pytest.mark.parametrize("name", [n for n, u in shapes.HARD_UNITS.items() if u.failure_class == "hidden_support"])
def test_hidden_support_is_mostly_hidden_and_no_larger(name: str) -> None:
    """The support's footprint is at most 1.2 x that of what it holds, and the camera sees under
    half of its silhouette."""
    for seed in SEEDS:
        scene = _unit_scene(name, seed)
        support, top = scene.objects
        ratio = _footprint_area(support) / _footprint_area(top)
        assert ratio <= shapes.HIDDEN_SUPPORT_MAX_RATIO + 1e-6, ratio
        assert visible_fraction(scene, support) < 0.5, visible_fraction(scene, support)
        assert visible_fraction(scene, top) > 0.9  # nothing hides what stands on it


def _footprint_area(obj) -> float:  # noqa: ANN001 - a GTObject
    from shapely import MultiPoint

    v = obj.mesh.vertices
    return float(MultiPoint(v[:, :2]).convex_hull.area)


@pytest.mark.parametrize("name", [n for n, u in shapes.HARD_UNITS.items() if u.similar_colour])
def test_similar_stack_colours_are_close(name: str) -> None:
    scene = _unit_scene(name, SEEDS[0])
    low, top = (cv2.cvtColor((np.array([[o.rgba[:3]]]) * 255).astype(np.uint8), cv2.COLOR_RGB2HSV)[0, 0].astype(int)
                for o in scene.objects)
    hue = min(abs(low[0] - top[0]), 180 - abs(low[0] - top[0]))
    step = shapes.SIMILAR_HSV_STEP
    assert hue <= step[0] + 1 and abs(low[1] - top[1]) <= step[1] + 1 and abs(low[2] - top[2]) <= step[2] + 1


@pytest.mark.parametrize("name", [n for n, u in shapes.HARD_UNITS.items() if u.failure_class == "tapered"])
def test_tapered_bodies_taper(name: str) -> None:
    """Their radius changes by a fifth or more between a tenth and nine tenths of their height."""
    shape = shapes.HARD_UNITS[name].build(np.random.default_rng(SEEDS[0]))[0]
    mesh = shape.union()
    h = mesh.bounds[1, 2]

    def radius(z: float) -> float:
        section = mesh.section(plane_origin=[0, 0, z], plane_normal=[0, 0, 1])
        return float(np.linalg.norm(section.vertices[:, :2], axis=1).max())

    radii = [radius(f * h) for f in np.linspace(0.1, 0.9, 9)]
    assert min(radii) < 0.8 * max(radii), radii


@pytest.mark.parametrize("name", [n for n, u in shapes.HARD_UNITS.items() if u.failure_class == "organic"])
def test_organic_meshes_are_rendered_as_shipped(name: str) -> None:
    """The ground-truth mesh is the shipped surface, tabletop-sized, and the depth lies on it."""
    scene = _unit_scene(name, SEEDS[0])
    (obj,) = scene.objects
    assert shapes.ORGANIC_SIZE[0] - 1e-6 <= obj.mesh.extents.max() <= shapes.ORGANIC_SIZE[1] + 1e-6
    assert obj.mesh.is_watertight
    pts = backproject(scene.depth, scene.K, scene.masks == obj.mask_id)
    _, d, _ = trimesh.proximity.closest_point(obj.mesh.copy().apply_transform(scene.camera_from_object(obj)), pts)
    assert np.percentile(d, 95) < 0.003
    assert all(p.is_convex for p in obj.pieces)


def test_scenes_without_hard_units_are_unchanged() -> None:
    """Hard units draw from a stream of their own: when none is drawn, the scene is the one the
    seed gives with hard units off."""
    small = {"width": 160, "height": 120, "min_visible_pixels": 20}
    off = generate_scene(3, SceneOptions(hard_probability=0.0, **small))
    rare = generate_scene(3, SceneOptions(hard_probability=1e-9, **small))
    assert np.array_equal(off.rgb, rare.rgb) and np.array_equal(off.masks, rare.masks)
    assert [o.name for o in off.objects] == [o.name for o in rare.objects]
