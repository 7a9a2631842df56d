"""The benchmark's tuning and test splits, the inverted-support metric and the split report."""

from __future__ import annotations

import sys
from dataclasses import replace
from pathlib import Path

# dash ships a top-level ``benchmarks`` package into site-packages; ours must win.
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np
import pytest
import trimesh

from benchmarks.metrics import MetricOptions, inverted_supports, sample_surface
from benchmarks.run import class_rows, render_markdown, summarise
from benchmarks.scenes import backproject, generate_scene
from benchmarks.splits import SPLITS


def test_splits_draw_disjoint_seeds_and_different_cameras() -> None:
    tuning, test = SPLITS["tuning"], SPLITS["test"]
    assert not set(tuning.seeds(10_000)) & set(test.seeds(10_000))
    a, b = tuning.camera(), test.camera()
    assert set(a) == set(b)
    assert all(a[k] != b[k] for k in a), {k: (a[k], b[k]) for k in a if a[k] == b[k]}


def test_test_camera_depth_lies_on_the_meshes() -> None:
    """The off-centre principal point of the test camera is where the rendering put it."""
    opts = replace(SPLITS["test"].options, min_objects=2, max_objects=2, hard_probability=0.0)
    scene = generate_scene(4, opts)
    assert (scene.depth.shape[1], scene.depth.shape[0]) == (opts.width, opts.height)
    assert abs(scene.intrinsics["cx"] - opts.width / 2) > 0.5 or abs(scene.intrinsics["cy"] - opts.height / 2) > 0.5
    for o in scene.objects:
        pts = backproject(scene.depth, scene.K, scene.masks == o.mask_id)
        _, d, _ = trimesh.proximity.closest_point(o.mesh.copy().apply_transform(scene.camera_from_object(o)), pts)
        assert np.percentile(d, 95) < 0.003, o.name


def _box(lo: tuple[float, float, float], hi: tuple[float, float, float]) -> np.ndarray:
    lo_, hi_ = np.asarray(lo), np.asarray(hi)
    mesh = trimesh.creation.box(extents=hi_ - lo_).apply_translation((lo_ + hi_) / 2)
    return sample_surface(mesh, 2000, seed=1)


RELATIONS = ({"parent": "book_1", "child": "box_2", "kind": "support", "detail": "stack"},
             {"parent": "box_3", "child": "book_4", "kind": "support", "detail": "lean"})
GT = {"book_1": _box((-0.1, -0.07, 0.0), (0.1, 0.07, 0.03)), "box_2": _box((-0.09, -0.06, 0.03), (0.09, 0.06, 0.1)),
      "box_3": _box((0.3, 0.0, 0.0), (0.4, 0.1, 0.12)), "book_4": _box((0.41, 0.0, 0.0), (0.44, 0.15, 0.2))}


def test_inverted_support_is_detected_and_a_correct_one_is_not() -> None:
    assert inverted_supports(RELATIONS, GT, GT) == []
    # Slightly off but in order: the box sunk 3 mm into the book, the book completed 2 mm too low.
    near = {**GT, "box_2": GT["box_2"] - [0, 0, 0.003], "book_1": GT["book_1"] - [0, 0, 0.002]}
    assert inverted_supports(RELATIONS, GT, near) == []
    # The book came out as a sliver on top of the box it holds, the box down on the table.
    swapped = {**GT, "book_1": _box((-0.1, -0.07, 0.07), (0.1, 0.07, 0.075)),
               "box_2": _box((-0.09, -0.06, 0.0), (0.09, 0.06, 0.07))}
    (pair,) = inverted_supports(RELATIONS, GT, swapped)
    assert (pair["parent"], pair["child"]) == ("book_1", "box_2")
    assert pair["parent_base"] == pytest.approx(0.07, abs=1e-3) and pair["child_base"] == pytest.approx(0.0, abs=1e-3)
    # A lean is no vertical order, an unmatched object is not judged, a stray vertex does not count.
    assert inverted_supports(RELATIONS, GT, {k: v for k, v in swapped.items() if k != "box_2"}) == []
    stray = {**GT, "box_2": np.concatenate([GT["box_2"], [[0.0, 0.0, -0.05]]])}
    assert inverted_supports(RELATIONS, GT, stray, MetricOptions()) == []


def _method(chamfer: float, iou: float, inverted: int = 0) -> dict:
    return {"timings": {"total": 1.0},
            "fidelity": {"scene_chamfer": chamfer, "scene_fscore": 0.9, "object_fscore": 0.9, "box_iou": iou,
                         "found": 4, "objects": 4, "worst_object_chamfer": 2 * chamfer,
                         "objects_over_chamfer": int(chamfer > 0.0075), "inverted_supports": inverted,
                         "per_object": [
                             {"failure_class": "hidden_support", "found": True, "chamfer": 2 * chamfer, "box_iou": iou},
                             {"failure_class": "hidden_support", "found": False},
                             {"failure_class": "", "found": True, "chamfer": chamfer, "box_iou": iou}]},
            "physics": {"penetration": 0.0, "mujoco": {"stable_fraction": 1.0, "mean_translation": 0.0},
                        "pybullet": {"stable_fraction": 1.0}}}


def test_report_leads_with_test_and_compares_the_splits() -> None:
    def records(chamfer: float, split: str) -> list[dict]:
        return [{"track": "rgbd_masks", "seed": 1, "split": split,
                 "methods": {"cast-sim": _method(chamfer, 0.9, inverted=1), "naive": _method(0.006, 0.85)}}]

    splits = {name: {"seeds": SPLITS[name].seeds(2), "describe": SPLITS[name].describe(),
                     "summary": summarise(records(c, name)), "classes": class_rows(records(c, name))}
              for name, c in (("test", 0.004), ("tuning", 0.002))}
    hidden, other = splits["test"]["classes"]
    assert (hidden["class"], hidden["objects"], hidden["found"]) == ("hidden_support", 2, 0.5)
    assert hidden["chamfer_mm"] == pytest.approx(8.0) and other["class"] == "other"
    rows = {r["method"]: r for r in splits["test"]["summary"]}
    assert rows["cast-sim"]["box_iou_over_naive"] == pytest.approx(0.05)
    assert rows["cast-sim"]["inverted_supports"] == 1 and rows["cast-sim"]["worst_object_chamfer_mm"] == pytest.approx(8.0)
    assert rows["naive"]["box_iou_over_naive"] is None
    result = {"command": "make bench QUICK=1", "scenes_per_track": 2, "jobs": 1, "wall_s": 10.0, "scenes_wall_s": 9.0,
              "machine": {"cores": 2, "cpu": "Test CPU"}, "commit": "abc", "reported_split": "test",
              "summary": splits["test"]["summary"], "splits": splits}
    md = render_markdown(result)
    assert md.index("**Test split**") < md.index("**Tuning split**") < md.index("Tuning -> test")
    assert "| rgbd_masks | 2 -> 4 (+100 %) |" in md  # Chamfer, tuning -> test
    assert "IoU - naive" in md and "+0.050" in md
    assert "| rgbd_masks | hidden_support | 2 | 0.5 | 8 | 8 | 0.9 |" in md
