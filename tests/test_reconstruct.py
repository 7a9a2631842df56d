"""Reconstruction glue: one unusable mask costs its object, not the scene."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import trimesh
from conftest import EXAMPLE
from scipy.spatial import cKDTree

from cast_sim.reconstruct import load_inputs, reconstruct


def test_a_sliver_mask_on_the_table_is_dropped_with_a_warning(tmp_path: Path) -> None:
    masks = cv2.imread(str(EXAMPLE / "masks.png"), cv2.IMREAD_UNCHANGED)
    labels = json.loads((EXAMPLE / "labels.json").read_text())
    free = np.argwhere(masks == 0)
    v, u = free[len(free) // 2]
    sliver = int(masks.max()) + 1
    column = masks[max(v - 40, 0):v + 40, u]  # a one-pixel-wide line on the bare table
    masks[max(v - 40, 0):v + 40, u] = np.where(column == 0, sliver, column)
    cv2.imwrite(str(tmp_path / "masks.png"), masks)
    (tmp_path / "labels.json").write_text(json.dumps({**labels, str(sliver): "sliver"}))
    inputs = load_inputs(EXAMPLE / "rgb.png", depth=EXAMPLE / "depth.png", masks=tmp_path / "masks.png",
                         intrinsics=EXAMPLE / "intrinsics.json", labels=tmp_path / "labels.json")
    scene = reconstruct(inputs)
    assert "sliver" not in {o.label for o in scene.objects}
    assert len(scene.objects) == len(labels)
    assert any("sliver_0: not completed" in w and "dropped" in w for w in scene.warnings), scene.warnings


def test_a_solid_thinner_than_the_smoothing_is_a_reconstruct_error() -> None:
    import pytest

    from cast_sim.errors import ReconstructError
    from cast_sim.reconstruct.voxels import Grid, to_mesh

    field = np.zeros((6, 6, 6), np.float32)
    field[3, 3, 3] = 0.5  # one voxel exactly at the iso-level: nothing above it to mesh
    with pytest.raises(ReconstructError, match="too thin to mesh"):
        to_mesh(field, Grid(origin=np.zeros(3), voxel=0.004, shape=(6, 6, 6)))


def test_completions_do_not_claim_the_same_hidden_space(tmp_path: Path) -> None:
    """Generated clutter scene 1001: a book and a plate side by side, each completed alone,
    fill the same unseen space (2.1 mm deep); completed again against each other, they split
    it, and every object still covers its visible depth points. (Scene 1009's box and plate
    shared 1.4 mm until free space reached down to the seen table.)"""
    from dataclasses import replace

    from benchmarks.scenes import SceneOptions, generate_scene, write_scene
    from cast_sim.correct.relations import penetration
    from cast_sim.correct.sdf import object_shape
    from cast_sim.reconstruct import ReconstructOptions
    from cast_sim.reconstruct.shape import CompletionOptions

    # As laid out before containers and leaning books were added to the generator.
    folder = write_scene(generate_scene(1001, SceneOptions(contained_probability=0.0, lean_probability=0.0)),
                         tmp_path / "scene")
    inputs = load_inputs(folder / "rgb.png", depth=folder / "depth.png", intrinsics=folder / "intrinsics.json",
                         masks=folder / "masks.png", labels=folder / "labels.json")

    def worst(scene) -> tuple[float, tuple[str, str]]:  # noqa: ANN001
        shapes = {o.name: object_shape(o, 2000, seed=3) for o in scene.objects}
        pairs = [(a.name, b.name) for i, a in enumerate(scene.objects) for b in scene.objects[i + 1:]]
        depth = {p: penetration(shapes[p[0]], scene.object(p[0]).world_from_object,
                                shapes[p[1]], scene.object(p[1]).world_from_object)[0] for p in pairs}
        pair = max(depth, key=depth.get)
        return depth[pair], pair

    alone = reconstruct(inputs, replace(ReconstructOptions(), completion=CompletionOptions(exclusive=False)))
    together = reconstruct(inputs)
    before, pair = worst(alone)
    after, _ = worst(together)
    assert before > 0.001 and set(pair) == {"book_0", "plate_0"}, (before, pair)
    assert after < 0.5 * before, (after, before)
    cam = together.camera
    rows, cols = np.nonzero(np.isfinite(inputs.depth) & (inputs.depth > 0))
    z = inputs.depth[rows, cols]
    xyz = np.stack([(cols + 0.5 - cam.cx) / cam.fx * z, (rows + 0.5 - cam.cy) / cam.fy * z, z], axis=1)
    world = xyz @ cam.world_from_camera[:3, :3].T + cam.world_from_camera[:3, 3]
    ids = inputs.masks[rows, cols]
    for o in together.objects:
        assert o.mesh.is_watertight
        seen = world[ids == o.mask_id]
        on = [float((cKDTree(s.world_mesh.sample(20000, seed=0)).query(seen)[0] < 0.003).mean())
              for s in (alone.object(o.name), o)]
        assert on[1] >= on[0] - 0.01, (o.name, on)


def _surface_chamfer(a: trimesh.Trimesh, b: trimesh.Trimesh, n: int = 8000) -> float:
    pa, pb = a.sample(n, seed=0), b.sample(n, seed=1)
    return 0.5 * (cKDTree(pb).query(pa)[0].mean() + cKDTree(pa).query(pb)[0].mean())


def test_leaning_books_are_completed_as_tilted_boxes() -> None:
    """Benchmark scene 1001: two books lean on boxes, one showing its cover and top edge, the
    other only its top edge and one end above the box it leans on. Filled down from what
    shows, they were wedges (Chamfer 9.3 and 17.6 mm); they are boxes along their faces. The
    box spans the visible points' extents and half a pixel's footprint more: widened by half a
    voxel instead, the second came out 9 % too large and sank 1.3 mm into the box it leans on;
    not widened, the first came out 6 % too small."""
    from benchmarks.scenes import generate_scene
    from cast_sim.reconstruct.shape import complete_object

    scene = generate_scene(1001)
    books = [o for o in scene.objects if o.label == "book"]
    assert len(books) == 2
    for o in books:
        c = complete_object(o.mask_id, scene.masks, scene.depth, scene.K, scene.world_from_camera)
        truth = o.mesh.copy().apply_transform(o.world_from_object)
        assert c.method == "carve+tilted", o.name
        assert _surface_chamfer(c.mesh_world, truth) < 0.004, o.name
        assert abs(c.mesh_world.volume / truth.volume - 1.0) < 0.05, o.name




def test_a_bowl_seen_under_its_near_wall_is_still_rotational() -> None:
    """Benchmark scene 1001: the camera looks under the bowl's flaring near wall and sees the
    table there. The rotational prior filled every ring below the profile down to the table,
    5 % of it lay in that seen free space, and the prior was rejected: the carving left the
    bowl's hidden half out (Chamfer 12.6 mm) and the fruit in it rolled off in simulation.
    Free space seen at some angles of a ring is free all round, so those rings stay open."""
    from benchmarks.scenes import generate_scene
    from cast_sim.reconstruct.shape import complete_object

    scene = generate_scene(1001)
    bowl = next(o for o in scene.objects if o.label == "bowl")
    c = complete_object(bowl.mask_id, scene.masks, scene.depth, scene.K, scene.world_from_camera)
    truth = bowl.mesh.copy().apply_transform(bowl.world_from_object)
    assert c.method == "carve+rotational"
    assert _surface_chamfer(c.mesh_world, truth) < 0.004


def test_box_hidden_under_a_box_of_its_size_stays_under_it(tmp_path: Path) -> None:
    """Two boxes of one footprint, stacked, the lower seen only as a band: through the CLI the
    lower box is completed under the upper one, holds it in the relation graph (never the
    other way round) and the corrected scene keeps it there."""
    import subprocess
    import sys

    import synth
    from PIL import Image

    lower, upper = trimesh.creation.box((0.12, 0.10, 0.05)), trimesh.creation.box((0.12, 0.105, 0.06))
    lower.apply_translation((0, 0, 0.025))
    upper.apply_translation((0, 0, 0.08))
    r = synth.render([lower, upper], [(160, 60, 50), (150, 70, 60)], synth.orbit_camera(40.0, 30.0, 0.6),
                     width=320, height=240)
    Image.fromarray(r.rgb).save(tmp_path / "rgb.png")
    np.save(tmp_path / "depth.npy", r.depth)
    Image.fromarray(r.masks.astype(np.uint16)).save(tmp_path / "masks.png")
    K = r.K
    (tmp_path / "intrinsics.json").write_text(json.dumps({"fx": K[0, 0], "fy": K[1, 1], "cx": K[0, 2], "cy": K[1, 2]}))
    (tmp_path / "labels.json").write_text(json.dumps({"1": "box", "2": "box"}))
    out = tmp_path / "out"
    done = subprocess.run(
        [str(Path(sys.executable).with_name("cast-sim")), "export", str(tmp_path / "rgb.png"), "--depth", str(tmp_path / "depth.npy"),
         "--masks", str(tmp_path / "masks.png"), "--intrinsics", str(tmp_path / "intrinsics.json"),
         "--labels", str(tmp_path / "labels.json"), "--format", "mjcf", "--no-validate", "--out", str(out)],
        capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    doc = json.loads((out / "scene.json").read_text())
    by_mask = {o["mask_id"]: o["name"] for o in doc["objects"]}
    supports = {(rel["parent"], rel["child"]) for rel in doc["relations"] if rel["kind"] == "support"}
    assert (by_mask[1], by_mask[2]) in supports and (by_mask[2], by_mask[1]) not in supports
    from cast_sim.scene import load

    scene = load(out)
    below, above = (scene.object(by_mask[k]).world_mesh for k in (1, 2))
    # The scene's world frame has its own yaw: compare sizes, not axis-aligned bounds.
    np.testing.assert_allclose(np.sort(below.bounding_box_oriented.primitive.extents), (0.05, 0.10, 0.12), atol=0.008)
    assert below.volume == pytest.approx(lower.volume, rel=0.15)
    assert below.bounds[1, 2] == pytest.approx(0.05, abs=0.003) and above.bounds[0, 2] >= below.bounds[1, 2] - 0.001
