"""Collision geometry: convex skip, CoACD parts, caps, cache hits, crash/timeout fallback."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import synth
import trimesh

from cast_sim.export import (
    CoacdOptions,
    ExportOptions,
    collision,
    compute_collision,
    decompose_meshes,
    export,
)
from cast_sim.export.collision import BUILT_EXCESS_SHARE, cap_parts, capped_hull
from cast_sim.export.refine import SurfaceQuery, part_fit
from cast_sim.scene import Camera, Scene, SceneObject, load

# Lighter than the defaults (tests only); test_export.py uses the same values, so the
# session-wide CoACD cache (CAST_SIM_CACHE, set by conftest) decomposes the mug once.
FAST = CoacdOptions(threshold=0.1, resolution=500, mcts_iterations=30, mcts_nodes=8, mcts_max_depth=2)
COACD = replace(FAST, construct=False)
"""CoACD's path (the meshes here all have a profile or a residual the construction builds)."""


def _l_shape() -> trimesh.Trimesh:
    """A small concave solid (two boxes), cheap for CoACD."""
    a = trimesh.creation.box((0.10, 0.03, 0.03))
    b = trimesh.creation.box((0.03, 0.03, 0.08))
    a.apply_translation((0.05, 0.0, 0.015))
    b.apply_translation((0.015, 0.0, 0.04))
    return a.union(b, engine="manifold")


def _arch() -> trimesh.Trimesh:
    """Two posts under a lintel: concave, and cheap for CoACD."""
    posts = [trimesh.creation.box((0.02, 0.03, 0.06)) for _ in range(2)]
    posts[0].apply_translation((-0.04, 0.0, 0.03))
    posts[1].apply_translation((0.04, 0.0, 0.03))
    top = trimesh.creation.box((0.10, 0.03, 0.02))
    top.apply_translation((0.0, 0.0, 0.07))
    return posts[0].union([posts[1], top], engine="manifold")


def _scene(mesh: trimesh.Trimesh, name: str = "thing_0", label: str = "object") -> Scene:
    cam = Camera(64, 48, 50.0, 50.0, 32.0, 24.0, synth.orbit_camera(30, 180, 0.5))
    pose = np.eye(4)
    return Scene(camera=cam, objects=(SceneObject(name, label, 1, mesh, pose, pose),))


def test_box_is_one_convex_part() -> None:
    box = trimesh.creation.box((0.1, 0.2, 0.05))
    (d,) = decompose_meshes([box], use_cache=False)
    assert d.method == "convex"
    assert len(d.parts) == 1
    assert d.parts[0].is_convex
    assert np.isclose(d.parts[0].volume, box.volume)


def test_mug_decomposes_into_several_capped_parts() -> None:
    mug = synth.mug()
    opts = COACD
    (d,) = decompose_meshes([mug], opts)
    assert d.method == "coacd"
    assert 3 <= len(d.parts) <= opts.max_hulls
    for p in d.parts:
        assert len(p.vertices) <= opts.max_hull_vertices
        assert p.is_convex and p.volume > 0
    # Parts hug the mug: their total volume is far below the mug's convex hull's.
    total = sum(p.volume for p in d.parts)
    assert mug.volume * 0.8 < total < 0.8 * mug.convex_hull.volume


def test_cap_parts_limits_count_and_vertices(rng: np.random.Generator) -> None:
    parts = [trimesh.convex.convex_hull(rng.normal(size=(200, 3)) * 0.01 + c)
             for c in rng.uniform(-0.05, 0.05, size=(10, 3))]
    opts = CoacdOptions(max_hulls=3, max_hull_vertices=12)
    capped = cap_parts(parts, opts)
    assert len(capped) == 3
    for p in capped:
        assert len(p.vertices) <= 12 and p.is_convex
    # The union of the merged hulls still covers every input hull's extreme vertex roughly:
    # merging never drops geometry, it only joins.
    assert sum(p.volume for p in capped) > 0.5 * sum(p.volume for p in parts)


def test_capped_hull_keeps_a_valid_hull(rng: np.random.Generator) -> None:
    pts = rng.normal(size=(2000, 3))
    h = capped_hull(pts, 64)
    assert h is not None and len(h.vertices) <= 64 and h.is_convex and h.is_volume
    assert capped_hull(np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0.0]]), 64) is None


def _completed(sdf, voxel: float = 0.002) -> trimesh.Trimesh:  # noqa: ANN001 - (x, y, z) -> distance
    """A solid as a completion gives it: marching cubes of a slightly noisy signed distance on a
    grid it is tilted to (then turned upright), so its flat sides are flat only to tens of
    micrometres and its edges are bevelled."""
    from scipy.spatial.transform import Rotation
    from skimage.measure import marching_cubes

    tilt = Rotation.from_euler("xy", (7.0, 4.0), degrees=True).as_matrix()
    ax = np.arange(-0.1, 0.1, voxel)
    grid = np.stack(np.meshgrid(ax, ax, ax + 0.075, indexing="ij"), -1) @ tilt  # rows are tilt.T @ p
    d = sdf(grid[..., 0], grid[..., 1], grid[..., 2])
    d += np.random.default_rng(0).normal(0.0, 0.02 * voxel, d.shape)
    verts, faces, _, _ = marching_cubes(d, 0.0, spacing=(voxel, voxel, voxel))
    verts = (verts + (ax[0], ax[0], ax[0] + 0.075)) @ tilt  # into the solid's own frame
    return trimesh.Trimesh(verts, faces[:, ::-1])


def _rounded_cylinder(radius: float = 0.03, height: float = 0.15) -> trimesh.Trimesh:
    return _completed(lambda x, y, z: np.maximum(np.hypot(x, y) - radius, np.maximum(-z, z - height)))


def _rounded_box(half: tuple[float, float] = (0.05, 0.035), height: float = 0.04) -> trimesh.Trimesh:
    return _completed(lambda x, y, z: np.maximum(np.maximum(np.abs(x) - half[0], np.abs(y) - half[1]),
                                                 np.maximum(-z, z - height)))


def test_capped_hull_keeps_a_flat_base_flat() -> None:
    """The cap keeps a completed cylinder's base flat (it rests without rocking) and its volume."""
    mesh = _rounded_cylinder()
    full = mesh.convex_hull
    assert len(full.vertices) > 200
    z_full = np.sort(full.vertices[:, 2])
    assert z_full[20] - z_full[0] > 1e-5  # the input's base is not exactly flat
    h = capped_hull(mesh.vertices, 64)
    assert h is not None and len(h.vertices) <= 64 and h.is_convex
    assert h.volume > 0.96 * full.volume
    # Inside the full hull: the cap only ever drops vertices.
    offsets = np.einsum("ij,ij->i", full.face_normals, full.triangles[:, 0])
    assert (h.vertices @ full.face_normals.T - offsets).max() < 1e-9
    # What it stands on (the face under its centre of mass) is level and spans the base.
    hit = h.ray.intersects_first(h.centroid[None], np.array([[0.0, 0.0, -1.0]]))[0]
    assert hit >= 0 and np.degrees(np.arccos(-h.face_normals[hit, 2])) < 0.3
    level = h.face_normals[:, 2] < -np.cos(np.radians(1.0))
    assert h.area_faces[level].sum() > 0.7 * np.pi * 0.03**2
    assert h.vertices[:, 2].min() - full.vertices[:, 2].min() < 1e-6  # it stands at its height


def test_capped_hull_keeps_a_box_top_at_its_height() -> None:
    """What stands on a box rests on its top: the cap must not shave it down to the bevel."""
    mesh = _rounded_box()
    full = mesh.convex_hull
    h = capped_hull(mesh.vertices, 64)
    assert h is not None and len(h.vertices) <= 64
    assert full.vertices[:, 2].max() - h.vertices[:, 2].max() < 1e-6
    top = h.face_normals[:, 2] > np.cos(np.radians(0.5))
    assert h.area_faces[top].sum() > 0.8 * 0.1 * 0.07  # most of the flat top, level


def test_cache_hit_skips_coacd(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    calls = []
    real = collision._run_one

    def counting(*args, **kwargs):  # runs in the parent (a thread waiting on the worker)
        calls.append(1)
        return real(*args, **kwargs)

    monkeypatch.setattr(collision, "_run_one", counting)
    mesh = _arch()
    (first,) = decompose_meshes([mesh], COACD, cache_dir=tmp_path)
    assert len(calls) == 1 and not first.cached and first.method == "coacd"
    assert len(list((tmp_path / "coacd").glob("*.npz"))) == 1
    (second,) = decompose_meshes([mesh], COACD, cache_dir=tmp_path)
    assert len(calls) == 1 and second.cached
    assert second.method == "coacd" and len(second.parts) == len(first.parts)
    for a, b in zip(first.parts, second.parts, strict=True):
        assert np.allclose(a.vertices, b.vertices)
    # Another parameter set is another key: CoACD runs again.
    decompose_meshes([mesh], CoacdOptions(threshold=0.2, resolution=500, construct=False), cache_dir=tmp_path)
    assert len(calls) == 2


def test_worker_crash_falls_back_to_hull_and_is_recorded(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    crash = tmp_path / "crash.py"
    crash.write_text("import os\nos.abort()\n")  # what a CoACD segfault looks like to the parent
    monkeypatch.setattr(collision, "_WORKER", crash)
    scene = _scene(synth.mug(), "mug_0", "mug")
    out = tmp_path / "out"
    result = export(scene, out, formats=("mjcf",),
                    options=ExportOptions(coacd=CoacdOptions(construct=False), cache=False, preview=False))
    obj = result.scene.objects[0]
    assert obj.collision_method == "hull-fallback" and len(obj.collision) == 1
    assert len(obj.collision[0].vertices) <= 64
    doc = json.loads((out / "scene.json").read_text())
    assert doc["objects"][0]["collision_method"] == "hull-fallback"
    assert any("mug_0" in w and "convex hull" in w for w in doc["warnings"])
    assert load(out).objects[0].collision_method == "hull-fallback"


def test_timeout_falls_back_to_hull(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    # A worker that never answers stands in for a CoACD run that hangs.
    options = ExportOptions(cache=False, coacd=CoacdOptions(timeout_s=0.5, construct=False))
    hang = tmp_path / "hang.py"
    hang.write_text("import time\ntime.sleep(30)\n")
    monkeypatch.setattr(collision, "_WORKER", hang)
    out = compute_collision(_scene(_arch()), options)
    obj = out.objects[0]
    assert obj.collision_method == "hull-fallback"
    assert any("timeout" in w for w in out.warnings)


def test_compute_collision_keeps_existing_parts() -> None:
    part = trimesh.creation.box((0.01, 0.01, 0.01))
    scene = _scene(_l_shape())
    scene = scene.with_objects([SceneObject(
        "thing_0", "object", 1, scene.objects[0].mesh, np.eye(4), np.eye(4), collision=(part,),
        collision_method="coacd",
    )])
    assert compute_collision(scene).objects[0].collision == (part,)


def test_hull_of_near_coincident_points_is_a_volume() -> None:
    """Marching-cubes vertices of a photo-only object (benchmark rgb seed 1009) on which
    qhull returns facets that do not close; the hull must still be a solid."""
    points = np.load(Path(__file__).parent / "data" / "near_duplicate_points.npy")
    assert not trimesh.convex.convex_hull(points).is_volume  # the failure being guarded
    hull = capped_hull(points, 64)
    assert hull is not None and hull.is_volume and len(hull.vertices) <= 64
    np.testing.assert_allclose(hull.bounds, trimesh.PointCloud(points).bounds, atol=2e-3)


def test_simplified_keeps_a_closed_solid_of_the_same_shape() -> None:
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=0.05)  # 5120 faces
    small = collision.simplified(sphere, 800)
    assert len(small.faces) <= 800 and small.is_watertight and small.volume > 0
    assert abs(small.volume / sphere.volume - 1) < 0.03  # an 800-face polyhedron is ~2 % smaller
    assert collision.simplified(sphere, 0) is sphere  # 0 = off
    assert collision.simplified(small, 5000) is small  # already small enough


def test_closed_union_with_non_manifold_edges_skips_coacd_remeshing() -> None:
    # Two boxes sharing one edge: closed and consistently wound, but that edge has 4 faces.
    a = trimesh.creation.box((0.04, 0.04, 0.04))
    b = trimesh.creation.box((0.04, 0.04, 0.04))
    b.apply_translation((0.04, 0.0, 0.04))
    touching = trimesh.Trimesh(np.vstack([a.vertices, b.vertices]),
                               np.vstack([a.faces, b.faces + len(a.vertices)]), process=True)
    assert not touching.is_watertight
    assert collision.is_closed(touching)
    assert collision._worker_params(touching, CoacdOptions())["preprocess_mode"] == "off"
    holed = trimesh.creation.box((0.04, 0.04, 0.04))
    holed.update_faces(np.arange(len(holed.faces)) != 0)
    assert not collision.is_closed(holed)
    assert collision._worker_params(holed, CoacdOptions())["preprocess_mode"] == "on"


def test_cap_parts_merges_the_cheapest_pair_first() -> None:
    # Three cubes in a row, the middle one touching the left: merging those two adds no
    # volume, so they are the pair that goes first (not the pair with the smallest part).
    cubes = [trimesh.creation.box((0.02, 0.02, 0.02)) for _ in range(3)]
    for c, x in zip(cubes, (0.0, 0.02, 0.2), strict=True):
        c.apply_translation((x, 0.0, 0.0))
    cubes[2].apply_scale(0.5)
    (first, second) = sorted(cap_parts(cubes, CoacdOptions(max_hulls=2)), key=lambda p: -p.volume)
    assert np.isclose(first.volume, 2 * cubes[0].volume)
    assert np.isclose(second.volume, cubes[2].volume)


def test_on_wait_is_called_only_when_coacd_runs(tmp_path: Path) -> None:
    calls: list[int] = []
    box = trimesh.creation.box((0.1, 0.2, 0.05))
    decompose_meshes([box], FAST, cache_dir=tmp_path, on_wait=lambda: calls.append(1))
    assert calls == []  # convex: no worker to wait for
    decompose_meshes([_arch()], COACD, cache_dir=tmp_path, on_wait=lambda: calls.append(1))
    assert calls == [1]
    decompose_meshes([_arch()], COACD, cache_dir=tmp_path, on_wait=lambda: calls.append(1))
    assert calls == [1]  # a cache hit waits for nothing either


def test_cap_parts_merges_the_shallowest_bridge_first() -> None:
    """Two long slabs 0.5 mm apart and two 1 cm cubes 1 cm apart: joining the slabs adds twice
    the volume, but joining the cubes puts a surface 5 mm off the object (as merging by volume
    put bumps on a bowl's floor); the slabs are joined and the cubes stay apart."""
    slabs = [trimesh.creation.box((0.2, 0.02, 0.02)) for _ in range(2)]
    slabs[1].apply_translation((0.0, 0.0205, 0.0))
    cubes = [trimesh.creation.box((0.01, 0.01, 0.01)) for _ in range(2)]
    for c, x in zip(cubes, (0.0, 0.02), strict=True):
        c.apply_translation((x, 0.1, 0.0))
    parts = cap_parts([*slabs, *cubes], CoacdOptions(max_hulls=3))
    assert len(parts) == 3
    volumes = sorted(p.volume for p in parts)
    assert np.allclose(volumes[:2], cubes[0].volume)
    assert np.isclose(volumes[2], 0.2 * 0.0405 * 0.02)


def _bowl_parts() -> tuple[trimesh.Trimesh, list[trimesh.Trimesh]]:
    """A completed bowl and CoACD's 45 parts of it (committed: tests/data/bowl_coacd_parts.npz)."""
    data = np.load(Path(__file__).parent / "data" / "bowl_coacd_parts.npz")
    surface = trimesh.Trimesh(data["surface_vertices"].astype(float), data["surface_faces"])
    chunks = np.split(data["part_vertices"].astype(float), np.cumsum(data["part_sizes"])[:-1])
    return surface, [trimesh.convex.convex_hull(v) for v in chunks]


def _floor_excess(surface: trimesh.Trimesh, parts: list[trimesh.Trimesh]) -> float:
    """Median height (m) of the parts' top over the bowl's floor, within 25 mm of its middle."""
    centre = surface.bounds.mean(0)
    down = np.array([[0.0, 0.0, -1.0]])
    excess = []
    for r in np.linspace(0.0, 0.025, 4):
        for a in np.linspace(0.0, 2 * np.pi, 8, endpoint=False):
            origin = np.array([[centre[0] + r * np.cos(a), centre[1] + r * np.sin(a), 0.5]])
            top = max(h[:, 2].max() for p in parts if len(h := p.ray.intersects_location(origin, down)[0]))
            excess.append(top - surface.ray.intersects_location(origin, down)[0][:, 2].max())
    return float(np.median(excess))


def _covered(surface: trimesh.Trimesh, parts: list[trimesh.Trimesh], n: int = 60_000) -> float:
    """Fraction of points drawn inside the solid that some part contains."""
    points = np.random.default_rng(0).uniform(*surface.bounds, (n, 3))
    points = points[surface.contains(points)]
    covered = np.zeros(len(points), bool)
    for p in parts:
        offsets = np.einsum("ij,ij->i", p.face_normals, p.triangles[:, 0])
        covered |= np.all(points @ p.face_normals.T - offsets <= 1e-7, axis=1)
    return float(covered.mean())


def test_merging_a_bowls_parts_keeps_its_floor_low() -> None:
    """CoACD's 45 parts of a completed bowl, merged to 32. Measured against the parts alone,
    wall segments of its foot were joined into a ring whose hull was a disc 5.4 mm over the
    floor (median over the floor's middle); measured against the bowl's surface, the floor
    stays within CoACD's own 1.6-1.8 mm, plus under 1 mm."""
    surface, raw = _bowl_parts()
    parts = cap_parts(raw, CoacdOptions(max_hulls=32), surface)
    assert len(parts) == 32
    assert _floor_excess(surface, parts) < 0.0026


def test_refining_a_bowls_parts_brings_its_floor_down() -> None:
    """Below the part cap, the parts standing off the surface are split: the floor of CoACD's
    45 parts stands 1.6-1.8 mm over the bowl's in the middle; refined to 56 parts, under
    0.6 mm, while the parts still fill the bowl's solid and keep the vertex cap."""
    surface, raw = _bowl_parts()
    assert _floor_excess(surface, raw) > 0.0015
    options = CoacdOptions(max_hulls=56, merge_to_tolerance=False)
    parts = cap_parts(raw, options, surface)
    assert len(parts) == 56
    assert _floor_excess(surface, parts) < 0.0006
    assert max(len(p.vertices) for p in parts) <= options.max_hull_vertices
    assert all(p.is_volume for p in parts)
    assert _covered(surface, parts) > 0.998 * _covered(surface, raw)
    again = cap_parts(raw, options, surface)
    assert all(np.array_equal(a.vertices, b.vertices) for a, b in zip(parts, again, strict=True))
    off = cap_parts(raw, CoacdOptions(max_hulls=56, refine_tolerance=0.0, merge_to_tolerance=False), surface)
    assert len(off) == 45


def test_merging_to_the_tolerance_joins_parts_of_one_side_and_keeps_the_fit() -> None:
    """The refined bowl's parts joined while their joint hulls keep to the 2 mm tolerance:
    fewer parts, the floor within the tolerance, no more than a sliver of the parts' area
    beyond it, the bowl's solid still filled; the same parts every time."""
    surface, raw = _bowl_parts()
    options = CoacdOptions(max_hulls=64)
    unmerged = cap_parts(raw, replace(options, merge_to_tolerance=False), surface)
    parts = cap_parts(raw, options, surface)
    assert len(parts) <= 0.75 * len(unmerged)
    assert _floor_excess(surface, parts) < options.tolerance
    fit = part_fit(parts, SurfaceQuery(surface, 0), options.tolerance, 0)
    assert fit.excess_share < BUILT_EXCESS_SHARE
    assert fit.coverage > 0.99
    assert _covered(surface, parts) > 0.998 * _covered(surface, unmerged)
    assert max(len(p.vertices) for p in parts) <= options.max_hull_vertices
    again = cap_parts(raw, options, surface)
    assert all(np.array_equal(a.vertices, b.vertices) for a, b in zip(parts, again, strict=True))


def test_merging_to_the_tolerance_makes_a_sliced_box_one_part_but_keeps_three_under_it() -> None:
    """A box cut into four layers is one part again: their joint hulls add nothing outside
    it (an L's two boxes stay two: see the test above). Cut into four upright slabs, it keeps
    three parts on its base, so that it rests on three points and not one."""
    box = trimesh.creation.box((0.08, 0.06, 0.04))
    options = CoacdOptions(max_hulls=8, refine_tolerance=0.0)

    def cut(axis: int) -> list[trimesh.Trimesh]:
        size = np.array(box.extents)
        size[axis] /= 4
        pieces = []
        for k in range(4):
            piece = trimesh.creation.box(size)
            offset = np.zeros(3)
            offset[axis] = -1.5 * size[axis] + k * size[axis]
            piece.apply_translation(offset)
            pieces.append(piece)
        return pieces

    layers, slabs = cut(2), cut(0)
    (one,) = cap_parts(layers, options, box)
    assert np.allclose(one.bounds, box.bounds, atol=1e-9)
    assert len(cap_parts(slabs, options, box)) == 3
    assert len(cap_parts(slabs, replace(options, merge_to_tolerance=False), box)) == 4


def test_refining_leaves_parts_that_follow_the_surface() -> None:
    """An L of two boxes cut into its two boxes: nothing stands off, nothing is split."""
    shape = _l_shape()
    a = trimesh.creation.box((0.10, 0.03, 0.03))
    a.apply_translation((0.05, 0.0, 0.015))
    b = trimesh.creation.box((0.03, 0.03, 0.05))
    b.apply_translation((0.015, 0.0, 0.055))
    parts = cap_parts([a, b], CoacdOptions(max_hulls=8), shape)
    assert len(parts) == 2


@pytest.mark.parametrize(("field", "value", "message"), [
    ("threshold", 0.0, r"CoacdOptions\.threshold must be a finite number in \(0, 1\]"),
    ("max_hulls", 0, r"CoacdOptions\.max_hulls must be an integer >= 1"),
    ("refine_tolerance", -1e-3, r"CoacdOptions\.refine_tolerance must be a finite number >= 0"),
    ("max_hull_vertices", 3, r"CoacdOptions\.max_hull_vertices must be an integer >= 4"),
])
def test_bad_coacd_options_say_what_is_expected(field: str, value: float, message: str) -> None:
    from cast_sim.errors import InputError

    with pytest.raises(InputError, match=message):
        CoacdOptions(**{field: value})
