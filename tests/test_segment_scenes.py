"""Mask-free segmentation on rendered benchmark scenes, with the support plane fitted as the
pipeline fits it (the harness's scene generator gives the truth)."""

from __future__ import annotations

import numpy as np
import pytest

from benchmarks.scenes import SceneOptions, generate_scene
from cast_sim.geometry import backproject
from cast_sim.reconstruct.plane import fit_support_plane, world_from_camera_for_plane
from cast_sim.reconstruct.segment import segment_rgbd


def _world_points(scene) -> np.ndarray:  # noqa: ANN001 - a benchmarks GTScene
    i = scene.intrinsics
    cam = backproject(np.nan_to_num(scene.depth, nan=0.0), i["fx"], i["fy"], i["cx"], i["cy"])
    plane = fit_support_plane(cam)
    height = plane.signed_distance(cam)
    objects = cam[(height > 0.005) & (height < 0.4)]
    world_from_camera = world_from_camera_for_plane(plane, objects[np.isfinite(objects).all(axis=1)])
    return cam @ world_from_camera[:3, :3].T + world_from_camera[:3, 3]


@pytest.mark.parametrize(("seed", "name", "least_iou"), [(1005, "bracket_4", 0.94), (1008, "mug_3", 0.97)])
def test_benchmark_scene_objects_are_each_one_segment(seed: int, name: str, least_iou: float) -> None:
    """Seed 1005's L-bracket once came out as an upright arm standing on a flat one; seed
    1008's mug stands on a rimmed plate, and its inner floor, level with the rim, once went
    to the plate. (Both as laid out before touching clutter was added to the generator.)"""
    scene = generate_scene(seed, SceneOptions(touch_probability=0.0, contained_probability=0.0, lean_probability=0.0))
    masks = segment_rgbd(_world_points(scene), scene.rgb).masks
    assert masks.max() == len(scene.objects)
    for o in scene.objects:
        truth = scene.masks == o.mask_id
        ids, counts = np.unique(masks[truth], return_counts=True)
        best = ids[np.argmax(counts)]
        iou = (truth & (masks == best)).sum() / (truth | (masks == best)).sum()
        assert best > 0 and iou > (least_iou if o.name == name else 0.93), (o.name, round(float(iou), 3))
