"""Mask-free RGB-D segmentation on ray-cast scenes with known instance masks."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import synth
import trimesh

from cast_sim.errors import InputError
from cast_sim.reconstruct.segment import Segmentation, SegmentOptions, segment_rgbd

DEFAULTS = SegmentOptions()


def box(extents: tuple[float, float, float], xy: tuple[float, float], z0: float = 0.0,
        yaw_deg: float = 0.0) -> trimesh.Trimesh:
    m = trimesh.creation.box(extents)
    m.apply_transform(trimesh.transformations.rotation_matrix(np.radians(yaw_deg), (0, 0, 1)))
    m.apply_translation((xy[0], xy[1], z0 + extents[2] / 2))
    return m


def cylinder(radius: float, height: float, xy: tuple[float, float], z0: float = 0.0) -> trimesh.Trimesh:
    m = trimesh.creation.cylinder(radius=radius, height=height, sections=48)
    m.apply_translation((xy[0], xy[1], z0 + height / 2))
    return m


def bowl(xy: tuple[float, float], radius: float = 0.07, wall: float = 0.007) -> trimesh.Trimesh:
    """The lower half of a spherical shell with a flat foot: a bowl, open at the top."""
    foot = -0.8 * radius

    def slab(z0: float, z1: float) -> trimesh.Trimesh:
        s = trimesh.creation.box((3 * radius, 3 * radius, z1 - z0))
        s.apply_translation((0, 0, (z0 + z1) / 2))
        return s

    solid = trimesh.creation.icosphere(subdivisions=3, radius=radius).intersection(
        slab(foot, 0.0), engine="manifold")
    cavity = trimesh.creation.icosphere(subdivisions=3, radius=radius - wall).intersection(
        slab(foot + wall, radius), engine="manifold")
    shell = solid.difference(cavity, engine="manifold")
    shell.apply_translation((xy[0], xy[1], -foot))
    return shell


def at(mesh: trimesh.Trimesh, xy: tuple[float, float], z0: float = 0.0,
       yaw_deg: float = 0.0) -> trimesh.Trimesh:
    m = mesh.copy()
    m.apply_transform(trimesh.transformations.rotation_matrix(np.radians(yaw_deg), (0, 0, 1)))
    m.apply_translation((xy[0], xy[1], z0))
    return m


def world_points(r: synth.Rendered, noise: float = 0.0, seed: int = 0) -> np.ndarray:
    """Back-project the rendered depth (plus Gaussian noise along z, metres) to world points."""
    h, w = r.depth.shape
    u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    depth = r.depth.astype(np.float64)
    if noise:
        depth = depth + np.random.default_rng(seed).normal(0.0, noise, depth.shape)
    cam = np.stack([(u - r.K[0, 2]) / r.K[0, 0] * depth, (v - r.K[1, 2]) / r.K[1, 1] * depth, depth], -1)
    return cam @ r.world_from_camera[:3, :3].T + r.world_from_camera[:3, 3]


def iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / max((a | b).sum(), 1))


def best_ious(pred: np.ndarray, truth: np.ndarray, groups: list[list[int]]) -> list[float]:
    """For each ground-truth group (mesh ids forming one object), the best IoU of a predicted id."""
    ids = [i for i in np.unique(pred) if i]
    out = []
    for group in groups:
        gt = np.isin(truth, group)
        out.append(max((iou(pred == i, gt) for i in ids), default=0.0))
    return out


def camera(elevation: float = 45.0, azimuth: float = 200.0, distance: float = 0.75) -> np.ndarray:
    return synth.orbit_camera(elevation, azimuth, distance, target=np.array([0.0, 0.0, 0.03]))


def run(meshes: list[trimesh.Trimesh], colours: list[tuple[int, int, int]], noise: float = 0.0,
        options: SegmentOptions = DEFAULTS, **cam: float) -> tuple[Segmentation, synth.Rendered]:
    r = synth.render(meshes, colours, camera(**cam))
    return segment_rgbd(world_points(r, noise), r.rgb, options=options), r


def test_separated_objects_are_each_found() -> None:
    meshes = [
        box((0.07, 0.05, 0.09), (-0.02, -0.16), yaw_deg=20),
        cylinder(0.035, 0.12, (0.12, -0.05)),
        at(synth.mug(), (-0.1, 0.02), yaw_deg=60),
        bowl((0.06, 0.14)),
        box((0.05, 0.05, 0.05), (-0.14, 0.17), yaw_deg=-15),
    ]
    colours = [(200, 60, 50), (60, 160, 70), (230, 230, 225), (70, 90, 200), (210, 180, 40)]
    seg, r = run(meshes, colours, noise=0.001)
    assert seg.masks.dtype == np.uint16 and seg.masks.shape == r.depth.shape
    ids = np.unique(seg.masks)
    assert list(ids) == list(range(len(ids)))  # dense
    assert len(ids) - 1 == len(meshes), seg.warnings
    scores = best_ious(seg.masks, r.masks, [[k + 1] for k in range(len(meshes))])
    assert min(scores) > 0.8, scores
    cols = [np.nonzero(seg.masks == i)[1].mean() for i in ids[1:]]
    assert cols == sorted(cols)  # ordered left to right


def test_stacked_pairs_are_split() -> None:
    plate = cylinder(0.09, 0.015, (0.0, -0.1))
    mug = at(synth.mug(), (0.0, -0.1), z0=0.015, yaw_deg=30)
    book = box((0.2, 0.15, 0.03), (0.02, 0.15), yaw_deg=10)
    small = box((0.07, 0.06, 0.06), (0.03, 0.14), z0=0.03, yaw_deg=-20)
    meshes = [plate, mug, book, small]
    colours = [(235, 235, 235), (200, 60, 50), (60, 90, 170), (220, 190, 60)]
    seg, r = run(meshes, colours, noise=0.0005)
    assert len(np.unique(seg.masks)) - 1 == 4, seg.warnings
    scores = best_ious(seg.masks, r.masks, [[1], [2], [3], [4]])
    assert min(scores) > 0.7, scores


def test_stack_of_same_colour_is_split_by_height() -> None:
    plate = cylinder(0.09, 0.015, (0.0, 0.0))
    mug = at(synth.mug(), (0.0, 0.0), z0=0.015)
    seg, r = run([plate, mug], [(200, 200, 200), (200, 200, 200)],
                 options=SegmentOptions(split_by_colour=False))
    assert len(np.unique(seg.masks)) - 1 == 2
    assert min(best_ious(seg.masks, r.masks, [[1], [2]])) > 0.7


def test_touching_boxes_of_different_colours_are_two_objects() -> None:
    # Same height, touching along a face, the fronts 1 cm apart: the seam is a step.
    a = box((0.08, 0.06, 0.07), (0.0, -0.04))
    b = box((0.08, 0.07, 0.07), (0.01, 0.025))
    seg, r = run([a, b], [(200, 50, 40), (40, 70, 200)], noise=0.0005)
    assert len(np.unique(seg.masks)) - 1 == 2, seg.warnings
    assert min(best_ious(seg.masks, r.masks, [[1], [2]])) > 0.8
    off = segment_rgbd(world_points(r, 0.0005), r.rgb, options=SegmentOptions(split_by_colour=False))
    assert len(np.unique(off.masks)) - 1 == 1  # it is the colour that separated them


@pytest.mark.parametrize("azimuth", [20.0, 110.0, 200.0, 290.0])
def test_a_box_on_a_box_of_another_paint_is_two_objects(azimuth: float) -> None:
    # The lower box's footprint is 1.2x the upper's: too little of its top shows for the
    # height split, so it is the paint boundary (a concave crease, a step where the upper
    # box overhangs) that parts them.
    lower = box((0.08, 0.07, 0.06), (0.0, 0.0), yaw_deg=10)
    upper = box((0.072, 0.065, 0.05), (0.003, 0.0), z0=0.06, yaw_deg=40)
    seg, r = run([lower, upper], [(200, 60, 50), (60, 90, 180)], noise=0.0005, azimuth=azimuth)
    assert len(np.unique(seg.masks)) - 1 == 2, seg.warnings
    assert min(best_ious(seg.masks, r.masks, [[1], [2]])) > 0.85
    off = segment_rgbd(world_points(r, 0.0005), r.rgb, options=replace(DEFAULTS, split_by_colour=False))
    assert len(np.unique(off.masks)) - 1 == 1


def test_fruit_in_a_bowl_of_another_paint_is_two_objects() -> None:
    fruit = trimesh.creation.icosphere(subdivisions=3, radius=0.03)
    fruit.apply_translation((0.0, 0.0, 0.007 + 0.03))  # on the bowl's inner floor
    seg, r = run([bowl((0.0, 0.0)), fruit], [(90, 160, 80), (200, 50, 40)], noise=0.0005, elevation=55.0)
    assert len(np.unique(seg.masks)) - 1 == 2, seg.warnings
    assert min(best_ious(seg.masks, r.masks, [[1], [2]])) > 0.8


@pytest.mark.parametrize("azimuth", [120.0, 200.0])
def test_a_handle_of_another_paint_stays_with_its_mug(azimuth: float) -> None:
    # The handle meets the cup at a concave crease, but it rests on nothing: it is a part.
    cup, handle = synth.mug_parts()
    seg, r = run([cup, handle], [(200, 60, 50), (60, 90, 180)], noise=0.0005, azimuth=azimuth)
    assert len(np.unique(seg.masks)) - 1 == 1, seg.warnings
    assert best_ious(seg.masks, r.masks, [[1, 2]])[0] > 0.85


def test_the_faces_of_a_box_in_light_and_shadow_are_one_paint() -> None:
    # Lit and shadowed faces differ in lightness, and meet at convex creases.
    seg, r = run([box((0.09, 0.07, 0.08), (0.0, 0.0), yaw_deg=30)], [(150, 150, 160)], noise=0.0005,
                 elevation=30.0)
    assert len(np.unique(seg.masks)) - 1 == 1, seg.warnings
    assert best_ious(seg.masks, r.masks, [[1]])[0] > 0.9


def test_tiny_speck_is_dropped_with_a_warning() -> None:
    meshes = [box((0.08, 0.06, 0.08), (0.0, 0.0)), box((0.012, 0.012, 0.012), (0.05, 0.18))]
    seg, r = run(meshes, [(200, 50, 40), (40, 200, 60)])
    assert len(np.unique(seg.masks)) - 1 == 1
    assert (seg.masks[r.masks == 2] == 0).all()
    assert any("pixels" in w and "min_pixels" in w for w in seg.warnings), seg.warnings


@pytest.mark.parametrize(("azimuth", "min_pixels"), [(200.0, 150), (200.0, 40), (120.0, 40),
                                                     (330.0, 150), (30.0, 40)])
def test_single_mug_is_not_split(azimuth: float, min_pixels: int) -> None:
    # min_pixels=40 at 320 x 240 is the default's share of a 640 x 480 image: the handle
    # seen past the body is then a piece of its own that must rejoin the mug.
    seg, r = run([synth.mug()], [(200, 60, 50)], noise=0.001, azimuth=azimuth,
                 options=SegmentOptions(min_pixels=min_pixels))
    assert len(np.unique(seg.masks)) - 1 == 1, seg.warnings
    assert best_ious(seg.masks, r.masks, [[1]])[0] > 0.85


@pytest.mark.parametrize("azimuth", [20.0, 110.0, 200.0, 290.0])
def test_l_bracket_is_not_split(azimuth: float) -> None:
    # Its upright arm rises from the end of its flat arm like a box standing on a book, but
    # beside the flat arm's top, not within it.
    flat = box((0.09, 0.05, 0.01), (0.0, 0.0))
    upright = box((0.01, 0.05, 0.07), (-0.04, 0.0))
    bracket = flat.union(upright, engine="manifold")
    seg, r = run([bracket], [(120, 120, 130)], noise=0.0005, azimuth=azimuth, elevation=40.0)
    assert len(np.unique(seg.masks)) - 1 == 1, seg.warnings
    assert best_ious(seg.masks, r.masks, [[1]])[0] > 0.85


def test_bowl_and_two_tone_cylinder_are_not_split() -> None:
    whole = cylinder(0.04, 0.1, (0.0, 0.0))
    # Cut by a vertical plane through the axis, seen obliquely: the colour seam runs down
    # the smooth wall and across the flat top.
    normal = np.array([np.cos(np.radians(70)), np.sin(np.radians(70)), 0.0])
    left = whole.slice_plane((0, 0, 0), normal, cap=True)
    right = whole.slice_plane((0, 0, 0), -normal, cap=True)
    meshes = [left, right, bowl((0.05, 0.2))]
    seg, r = run(meshes, [(200, 50, 40), (40, 70, 200), (90, 160, 80)], noise=0.0005,
                 azimuth=180.0)
    assert len(np.unique(seg.masks)) - 1 == 2, seg.warnings
    assert min(best_ious(seg.masks, r.masks, [[1, 2], [3]])) > 0.8


def test_bad_inputs_raise() -> None:
    with pytest.raises(InputError, match="H x W x 3"):
        segment_rgbd(np.zeros((4, 4)), np.zeros((4, 4, 3), np.uint8))
    with pytest.raises(InputError, match="uint8"):
        segment_rgbd(np.zeros((4, 4, 3)), np.zeros((4, 4, 3), np.float32))


def test_empty_scene_warns() -> None:
    r = synth.render([], [], camera())
    seg = segment_rgbd(world_points(r), r.rgb)
    assert not seg.masks.any()
    assert seg.warnings
