"""Benchmark metrics on known shapes, the stability judgement, and a tiny generated scene."""

from __future__ import annotations

import sys
from pathlib import Path

# dash ships a top-level ``benchmarks`` package into site-packages; ours (the repo's)
# must win, so the repository root goes first on the path.
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np
import pytest
import trimesh

from benchmarks.metrics import (
    box_iou,
    chamfer_fscore,
    match_masks,
    sample_surface,
    settle_mujoco_file,
)
from benchmarks.scenes import SceneOptions, backproject, generate_scene, write_scene
from cast_sim.validate.report import judge


def _sphere_points(offset: float, n: int = 4000) -> np.ndarray:
    pts = sample_surface(trimesh.creation.icosphere(subdivisions=4, radius=1.0), n, seed=1)
    return pts + np.array([offset, 0.0, 0.0])


def test_chamfer_identical_points_is_zero() -> None:
    a = _sphere_points(0.0)
    cd, f = chamfer_fscore(a, a.copy(), 0.01)
    assert cd == 0.0
    assert f == 1.0


def test_chamfer_offset_spheres_grows_with_offset() -> None:
    a = _sphere_points(0.0, 20000)
    # A point of a unit sphere lies |d cos(theta)| (to first order) from the same sphere
    # shifted by d; the mean over the sphere is d / 2. Offsets well above the sample
    # spacing (~2.5 cm) keep the discretisation error small.
    for d in (0.1, 0.2, 0.4):
        cd, _ = chamfer_fscore(a, _sphere_points(d, 20000), 0.01)
        assert cd == pytest.approx(d / 2, rel=0.1)
    # The same samples shifted by 2 mm all match at 1 cm; shifted by 30 cm only the
    # few points near the two spheres' intersection circle do.
    _, f_near = chamfer_fscore(a, _sphere_points(0.002, 20000), 0.01)
    _, f_far = chamfer_fscore(a, _sphere_points(0.3, 20000), 0.01)
    assert f_near == 1.0
    assert f_far < 0.1


def test_box_iou_known_boxes() -> None:
    zero, one = np.zeros(3), np.ones(3)
    assert box_iou(zero, one, zero, one) == pytest.approx(1.0)
    # Shifted by half along x: intersection 0.5, union 1.5.
    assert box_iou(zero, one, np.array([0.5, 0, 0]), np.array([1.5, 1, 1])) == pytest.approx(1 / 3)
    assert box_iou(zero, one, np.full(3, 2.0), np.full(3, 3.0)) == 0.0
    # One inside the other: the small one's volume over the big one's.
    assert box_iou(zero, 2 * one, zero, one) == pytest.approx(1 / 8)


def test_match_masks_hungarian() -> None:
    gt = np.zeros((10, 10), np.uint16)
    gt[:5], gt[5:] = 1, 2
    pred = np.zeros_like(gt)
    pred[5:], pred[:4] = 7, 3
    assert sorted(match_masks(gt, pred)) == [(1, 3, pytest.approx(0.8)), (2, 7, pytest.approx(1.0))]


_BOX_XML = """<mujoco>
  <option timestep="0.002"/>
  <worldbody>
    <geom name="floor" type="plane" size="1 1 0.1"/>
    <body name="box" pos="{pos}" euler="{euler}">
      <freejoint/>
      <geom type="box" size="{size}" density="500"/>
    </body>
  </worldbody>
</mujoco>"""


def _settle_box(tmp_path: Path, size: str, pos: str, euler: str) -> tuple[float, float, bool, float]:
    xml = tmp_path / "box.xml"
    xml.write_text(_BOX_XML.format(size=size, pos=pos, euler=euler))
    out = settle_mujoco_file(xml, ["box"], 1.5)
    initial, final = out["poses"]["box"]
    return (*judge(initial, final, 0.01, 5.0), out["penetration"])


@pytest.mark.parametrize(("top_z", "gap"), [(0.105, 0.005), (0.1, 0.0), (0.098, 0.0), (0.12, 0.02)])
def test_clearance_is_the_gap_under_an_object(top_z: float, gap: float) -> None:
    """A box over a lower box that stands on the floor: hovering by ``gap`` (0 resting or sunk)."""
    import mujoco

    from benchmarks.metrics import clearance_mujoco

    xml = f"""<mujoco><worldbody><geom type="plane" size="1 1 .1"/>
      <body name="low"><freejoint/><geom type="box" size=".05 .05 .025" pos="0 0 .025"/>
        <geom type="box" size=".05 .05 .025" pos="0 0 .025" group="2" contype="0" conaffinity="0"/></body>
      <body name="top" pos="0.02 0 {top_z - 0.05}"><freejoint/><geom type="box" size=".02 .02 .02" pos="0 0 .02"/></body>
      </worldbody></mujoco>"""
    model = mujoco.MjModel.from_xml_string(xml)
    data = mujoco.MjData(model)
    assert clearance_mujoco(model, data, model.body("low").id) == pytest.approx(0.0, abs=1e-6)
    assert clearance_mujoco(model, data, model.body("top").id) == pytest.approx(gap, abs=1e-5)


def test_box_at_rest_is_stable(tmp_path: Path) -> None:
    t, r, stable, penetration = _settle_box(tmp_path, "0.05 0.05 0.05", "0 0 0.05", "0 0 0")
    assert stable
    assert t < 0.002 and r < 0.5
    assert penetration < 0.002


def test_toppling_box_is_unstable(tmp_path: Path) -> None:
    # A tall slab standing on an edge, tilted 25 degrees: it falls over.
    h, half_w = 0.1, 0.02
    tilt = np.radians(25.0)
    z = h * np.cos(tilt) + half_w * np.sin(tilt)
    t, r, stable, _ = _settle_box(tmp_path, f"{half_w} 0.05 {h}", f"0 0 {z:.4f}", "0 25 0")
    assert not stable
    assert r > 30.0


def test_tiny_scene_depth_lies_on_the_meshes(tmp_path: Path) -> None:
    opts = SceneOptions(width=160, height=120, min_objects=3, max_objects=3, min_visible_pixels=20)
    scene = generate_scene(3, opts)
    assert len(scene.objects) == 3
    assert scene.rgb.shape == (120, 160, 3) and scene.depth.shape == (120, 160)
    assert set(np.unique(scene.masks)) <= {0, 1, 2, 3}
    for o in scene.objects:
        pts = backproject(scene.depth, scene.K, scene.masks == o.mask_id)
        assert len(pts) >= 20
        mesh = o.mesh.copy().apply_transform(scene.camera_from_object(o))
        _, d, _ = trimesh.proximity.closest_point(mesh, pts)
        assert np.percentile(d, 95) < 0.003, o.name
    # The table points lie on z = 0 of the world.
    table = backproject(scene.depth, scene.K, scene.masks == 0)
    world = table @ scene.world_from_camera[:3, :3].T + scene.world_from_camera[:3, 3]
    assert np.percentile(np.abs(world[:, 2]), 95) < 0.003
    # Deterministic from the seed, and the files round-trip.
    again = generate_scene(3, opts)
    assert np.array_equal(again.rgb, scene.rgb) and np.array_equal(again.masks, scene.masks)
    out = write_scene(scene, tmp_path / "scene")
    for name in ("rgb.png", "depth.png", "masks.png", "intrinsics.json", "labels.json", "ground_truth.json"):
        assert (out / name).is_file()


def test_clutter_units_are_put_against_each_other() -> None:
    """With touch_probability 1 every unit after the first is laid against an earlier one: after
    settling, each such pair is within a few millimetres and does not interpenetrate."""
    opts = SceneOptions(width=160, height=120, min_objects=4, max_objects=4, stack_probability=0.0,
                        touch_probability=1.0, min_visible_pixels=20)
    scene = generate_scene(5, opts)
    by_name = {o.name: o for o in scene.objects}
    touching = [r for r in scene.relations if r["kind"] == "contact"]
    assert len(touching) == len(scene.objects) - 1
    for r in touching:
        a, b = (by_name[r[k]].mesh.copy().apply_transform(by_name[r[k]].world_from_object) for k in ("parent", "child"))
        pts = np.concatenate([b.sample(4000, seed=1), b.vertices])
        gap = np.abs(trimesh.proximity.signed_distance(a, pts)).min()
        assert gap < 0.004, (r, gap)
        inside = trimesh.proximity.signed_distance(a, b.vertices)  # positive inside a
        assert inside.max() < 1e-3, (r, inside.max())
    # Without touching, no unit is laid against another.
    apart = generate_scene(5, SceneOptions(width=160, height=120, min_objects=4, max_objects=4,
                                           stack_probability=0.0, touch_probability=0.0, min_visible_pixels=20))
    assert not [r for r in apart.relations if r["kind"] == "contact"]


def test_leaning_and_contained_units_settle_as_built() -> None:
    """A book stood against a box keeps leaning on it, on the table, and a fruit dropped in a bowl
    comes to rest on its inner floor: both touch what holds them and do not interpenetrate it."""
    opts = SceneOptions(width=160, height=120, min_objects=4, max_objects=4, stack_probability=1.0,
                        contained_probability=0.5, lean_probability=0.5, min_visible_pixels=20)
    scene = generate_scene(5, opts)
    by_name = {o.name: o for o in scene.objects}
    held = {r["detail"]: r for r in scene.relations if r["kind"] == "support"}
    assert set(held) == {"lean", "contained"}
    for r in held.values():
        holder, held_obj = by_name[r["parent"]], by_name[r["child"]]
        a = holder.mesh.copy().apply_transform(holder.world_from_object)
        b = held_obj.mesh.copy().apply_transform(held_obj.world_from_object)
        pts = np.concatenate([b.sample(4000, seed=1), b.vertices])
        d = trimesh.proximity.signed_distance(a, pts)  # positive inside the holder
        assert -d.max() < 0.003 and d.max() < 1e-3, (r, d.max())
    book = by_name[held["lean"]["child"]]
    tilt = np.degrees(np.arccos(book.world_from_object[2, 1]))  # its width axis from upright
    assert opts.lean_deg[0] - 10.0 < tilt < opts.lean_deg[1] + 10.0
    assert book.mesh.copy().apply_transform(book.world_from_object).vertices[:, 2].min() < 1e-3
    bowl, fruit = by_name[held["contained"]["parent"]], by_name[held["contained"]["child"]]
    bowl_w = bowl.mesh.copy().apply_transform(bowl.world_from_object)
    fruit_w = fruit.mesh.copy().apply_transform(fruit.world_from_object)
    assert np.all(fruit_w.bounds[0, :2] > bowl_w.bounds[0, :2]) and np.all(fruit_w.bounds[1, :2] < bowl_w.bounds[1, :2])
    assert 0.004 < fruit_w.vertices[:, 2].min() < bowl_w.vertices[:, 2].max()


def _pose(xyz=(0.0, 0.0, 0.0), rotvec=(0.0, 0.0, 0.0)) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    m = np.eye(4)
    m[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    m[:3, 3] = xyz
    return m


def test_the_field_protocols_on_known_motions() -> None:
    from benchmarks.metrics import protocol_verdicts

    start = _pose((0.0, 0.0, 0.1))
    still = protocol_verdicts(start, start, start)
    assert all(ok for ok, _ in still.values())
    # Turned 4 deg (0.07 rad) about the vertical: within all three (yaw is no tilt).
    yawed = _pose((0.0, 0.0, 0.1), (0.0, 0.0, np.radians(4.0)))
    assert all(ok for ok, _ in protocol_verdicts(start, yawed, yawed).values())
    # Turned 5.5 deg about the vertical: beyond ours (5 deg), within SceneEval (0.1 rad =
    # 5.73 deg) and PhyRecon (no tilt).
    yawed = _pose((0.0, 0.0, 0.1), (0.0, 0.0, np.radians(5.5)))
    v = protocol_verdicts(start, yawed, yawed)
    assert (v["ours"][0], v["sceneeval"][0], v["phyrecon"][0]) == (False, True, True)
    # Slid 3 cm along the floor: PhyRecon only looks at tilt and drop.
    slid = _pose((0.03, 0.0, 0.1))
    v = protocol_verdicts(start, slid, slid)
    assert (v["ours"][0], v["sceneeval"][0], v["phyrecon"][0]) == (False, False, True)
    assert v["ours"][1] == pytest.approx(0.03)
    # Tipped over 80 deg after 3.3 s though still at 2 s: only PhyRecon sees it.
    tipped = _pose((0.0, 0.0, 0.1), (np.radians(80.0), 0.0, 0.0))
    v = protocol_verdicts(start, start, tipped)
    assert (v["ours"][0], v["sceneeval"][0], v["phyrecon"][0]) == (True, True, False)
    # Dropped 6 cm: PhyRecon's 5 cm.
    assert not protocol_verdicts(start, start, _pose((0.0, 0.0, 0.04)))["phyrecon"][0]


def test_perturbed_starts_stay_small_and_are_seeded() -> None:
    from benchmarks.metrics import MetricOptions, perturbed

    poses = {"a": _pose((0.1, 0.2, 0.0)), "b": _pose((0.0, 0.0, 0.05), (0.3, 0.0, 0.0))}
    one = perturbed(poses, np.random.default_rng(0))
    again = perturbed(poses, np.random.default_rng(0))
    other = perturbed(poses, np.random.default_rng(1))
    assert all(np.array_equal(one[k], again[k]) for k in poses)
    assert not np.allclose(one["a"], other["a"])
    o = MetricOptions()
    for k, m in poses.items():
        t, r, _ = judge(m, one[k], 1.0, 180.0)
        assert t <= np.sqrt(2 * o.perturb_xy**2 + o.perturb_lift**2) + 1e-12
        assert r <= o.perturb_yaw_deg + 1e-9
        assert one[k][2, 3] >= m[2, 3]  # lifted, never pushed into the floor


def test_collision_cost_times_the_scene_and_its_one_hull_version(tmp_path: Path) -> None:
    """The one-hull version keeps one collision geom per object, and both models step."""
    import mujoco
    import synth

    from benchmarks.metrics import _one_hull_model, collision_cost
    from cast_sim.export import ExportOptions, export
    from cast_sim.scene import Camera, Scene, SceneObject

    cam = Camera(64, 48, 50.0, 50.0, 32.0, 24.0, synth.orbit_camera(40, 180, 0.6))
    pose = np.eye(4)
    scene = Scene(camera=cam, objects=(SceneObject("mug_0", "mug", 1, synth.mug(), pose, pose),))
    out = tmp_path / "s"
    export(scene, out, formats=("mjcf",), options=ExportOptions(preview=False, texture_size=0))
    cost = collision_cost(out)
    (o,) = cost["objects"]
    assert o["parts"] > 2 and o["worst_excess_mm"] is not None and o["tolerance_mm"] == 2.0
    assert cost["step_ms"] > 0 and cost["one_hull_step_ms"] > 0
    model = _one_hull_model(out / "scene.xml")
    body = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "mug_0")
    colliding = [g for g in range(model.ngeom) if model.geom_bodyid[g] == body and model.geom_contype[g]]
    assert len(colliding) == 1
