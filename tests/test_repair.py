"""The settle loop (cast_sim.validate.repair): one small scene per cause, each written by the
real exporter and settled in MuJoCo and PyBullet, diagnosed, repaired and settled again."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from cast_sim.checks import OptionError
from cast_sim.correct import CorrectOptions, SettleLoopOptions
from cast_sim.export import ExportOptions, export
from cast_sim.scene import Camera, Scene, SceneObject, load
from cast_sim.validate import ValidateOptions, settle_mujoco, settle_pybullet
from cast_sim.validate.repair import (
    CAUSES,
    LADDERS,
    diagnose,
    settle_loop,
)

FORMATS = ("mjcf", "urdf")
EXPORT = ExportOptions(preview=False)
CHECK = ValidateOptions(preview=False, seconds=1.5)
LOOP = SettleLoopOptions(rounds=4, budget_s=30.0, seconds=CHECK.seconds)


def mesh_object(name: str, mesh: trimesh.Trimesh, world_from_object: np.ndarray,
                density: float = 500.0, collision: trimesh.Trimesh | None = None) -> SceneObject:
    """An object whose one collision part is ``collision`` (else the mesh's convex hull),
    with mass properties."""
    hull = (collision if collision is not None else mesh).convex_hull
    hull.density = density
    return SceneObject(
        name=name, label="object", mask_id=0, mesh=mesh, world_from_object=world_from_object,
        initial_world_from_object=world_from_object, collision=(hull,), collision_method="convex",
        mass=float(hull.mass), density=density, friction=0.8,
        center_of_mass=np.asarray(hull.center_mass), inertia=np.asarray(hull.moment_inertia),
    )


def on_floor(mesh: trimesh.Trimesh, rotation: np.ndarray, xy=(0.0, 0.0)) -> np.ndarray:
    """A pose with ``rotation`` at ``xy`` whose lowest vertex touches z = 0."""
    m = np.eye(4)
    m[:3, :3] = rotation
    m[:2, 3] = xy
    m[2, 3] = -(mesh.vertices @ rotation.T)[:, 2].min()
    return m


def export_scene(out: Path, objects: list[SceneObject]) -> Scene:
    camera = Camera(width=64, height=48, fx=60.0, fy=60.0, cx=32.0, cy=24.0,
                    world_from_camera=_looking_down())
    scene = Scene(camera=camera, objects=tuple(replace(o, mask_id=k + 1) for k, o in enumerate(objects)))
    return export(scene, out, formats=FORMATS, options=EXPORT).scene


def _looking_down() -> np.ndarray:
    """A camera 0.5 m up and 0.5 m back, looking at the origin (OpenCV axes)."""
    eye, target = np.array([0.0, -0.5, 0.5]), np.zeros(3)
    z = (target - eye) / np.linalg.norm(target - eye)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    m = np.eye(4)
    m[:3, :3] = np.column_stack([x, np.cross(z, x), z])
    m[:3, 3] = eye
    return m


def settle_both(out: Path, scene: Scene) -> dict[str, list[str]]:
    """The unstable objects of each engine after a full 2 s settle from the scene's poses."""
    start = {o.name: o.world_from_object for o in scene.objects}
    options = ValidateOptions(preview=False)
    return {
        "mujoco": settle_mujoco(out, scene, options, start=start).unstable,
        "pybullet": settle_pybullet(out, scene, options, start=start).unstable,
    }


def repairs_of(scene: Scene) -> list[dict]:
    return scene.correction["settle_loop"]["repairs"]


def sloped_sphere() -> SceneObject:
    """A ball (4 cm radius) whose collision hull is coarse (an icosahedron), turned so that
    it rests on one vertex of a sloped facet, its centre of mass beside the contact."""
    hull = trimesh.creation.icosphere(subdivisions=0, radius=0.04)
    rotation = Rotation.from_rotvec([0.3, 0.1, 0.0]).as_matrix()
    return mesh_object("ball", trimesh.creation.icosphere(subdivisions=3, radius=0.04),
                       on_floor(hull, rotation), collision=hull)


def bumpy_tower() -> trimesh.Trimesh:
    """A tall thin box (3 x 3 x 15 cm) whose hidden base carries a 2.5 mm bump near its middle."""
    box = trimesh.creation.box((0.03, 0.03, 0.15))
    box.apply_translation((0.0, 0.0, 0.075))
    bump = np.array([[0.004, 0.003, -0.0025]])
    return trimesh.convex.convex_hull(np.vstack([box.vertices, bump]))


def test_the_sphere_on_a_sloped_facet_is_diagnosed_rolling_and_repaired(tmp_path: Path) -> None:
    out = tmp_path / "sphere"
    scene = export_scene(out, [sloped_sphere()])
    before = settle_both(out, scene)
    assert before["mujoco"] == ["ball"] and before["pybullet"] == ["ball"]  # it really rolls

    start = {o.name: o.world_from_object for o in scene.objects}
    reports = {"mujoco": settle_mujoco(out, scene, CHECK, start=start)}
    assert [d.cause for d in diagnose(scene, reports, None)] == ["rolls"]

    repaired, last = settle_loop(out, scene, FORMATS, EXPORT, LOOP)
    record = repaired.correction["settle_loop"]
    assert record["status"] == "stable" and record["still_moving"] == []
    assert record["stable_before"] == {"mujoco": 0.0, "pybullet": 0.0}
    assert record["stable_after"] == {"mujoco": 1.0, "pybullet": 1.0}
    first = repairs_of(repaired)[0]
    assert (first["cause"], first["repair"]) == ("rolls", "extend_base")
    # The hidden base extended: the pose and so the visible surface did not move.
    assert first["visible_moved_mm"] == 0.0 and first["translation_mm"] == 0.0
    # The repaired files are the ones the engines load: a fresh settle from them agrees.
    reloaded = load(out)
    assert len(reloaded.objects[0].collision) == 2
    assert settle_both(out, reloaded) == {"mujoco": [], "pybullet": []}
    assert all(r.unstable == [] for r in last.values())


def test_a_tall_thin_box_on_a_bumpy_hidden_base_stands(tmp_path: Path) -> None:
    tower = bumpy_tower()
    out = tmp_path / "tower"
    scene = export_scene(out, [mesh_object("tower", tower, on_floor(tower, np.eye(3)))])
    assert settle_both(out, scene)["mujoco"] == ["tower"]  # it falls over as exported

    repaired, _ = settle_loop(out, scene, FORMATS, EXPORT, LOOP)
    first = repairs_of(repaired)[0]
    assert first["cause"] == "topples" and first["repair"] == "extend_base"
    assert repaired.correction["settle_loop"]["status"] == "stable"
    reloaded = load(out)
    assert settle_both(out, reloaded) == {"mujoco": [], "pybullet": []}
    # Standing where the photo put it, not lying down.
    assert np.allclose(reloaded.objects[0].world_from_object, scene.objects[0].world_from_object)


def test_a_pair_interpenetrating_within_pybullets_margin_is_separated(tmp_path: Path) -> None:
    box = trimesh.creation.box((0.06, 0.06, 0.06))
    box.apply_translation((0.0, 0.0, 0.03))
    out = tmp_path / "pair"
    # 1 mm of overlap: less than PyBullet's 1.5 mm margin, which hides it from its report.
    scene = export_scene(out, [
        mesh_object("left", box, on_floor(box, np.eye(3), (0.0, 0.0))),
        mesh_object("right", box, on_floor(box, np.eye(3), (0.059, 0.0))),
    ])
    repaired, last = settle_loop(out, scene, FORMATS, EXPORT, LOOP)
    causes = {(r["object"], r["cause"], r["repair"]) for r in repairs_of(repaired)}
    assert causes & {("left", "pops", "separate"), ("right", "pops", "separate")}
    assert repaired.correction["settle_loop"]["status"] == "stable"
    left, right = (o.world_from_object[:3, 3] for o in repaired.objects)
    assert right[0] - left[0] >= 0.06  # apart
    assert abs(right[1] - left[1]) < 1e-6 and abs(right[2] - left[2]) < 1e-6  # along the overlap only
    moved = [r["visible_moved_mm"] for r in repairs_of(repaired)]
    assert 0.0 < max(moved) < 2.0
    assert max(c.penetration for r in last.values() for c in r.contacts) < 5e-4


def test_a_scene_that_stays_is_left_alone(tmp_path: Path) -> None:
    box = trimesh.creation.box((0.05, 0.05, 0.05))
    box.apply_translation((0.0, 0.0, 0.025))
    out = tmp_path / "still"
    scene = export_scene(out, [mesh_object("still", box, on_floor(box, np.eye(3)))])
    written = (out / "scene.xml").read_text()
    repaired, _ = settle_loop(out, scene, FORMATS, EXPORT, LOOP)
    record = repaired.correction["settle_loop"]
    assert record["status"] == "stable" and record["checks"] == 1 and record["repairs"] == []
    assert (out / "scene.xml").read_text() == written  # nothing rewritten
    assert np.array_equal(repaired.objects[0].world_from_object, scene.objects[0].world_from_object)


def test_a_budget_that_runs_out_is_said(tmp_path: Path) -> None:
    out = tmp_path / "budget"
    scene = export_scene(out, [sloped_sphere()])
    repaired, _ = settle_loop(out, scene, FORMATS, EXPORT, replace(LOOP, rounds=1))
    record = repaired.correction["settle_loop"]
    assert record["status"] == "rounds" and record["still_moving"] == ["ball"]
    assert any("ball still move" in w and "rounds ran out" in w for w in repaired.warnings)


def test_a_cpu_budget_that_runs_out_stops_the_loop_after_its_first_check(tmp_path: Path) -> None:
    out = tmp_path / "cpu"
    scene = export_scene(out, [sloped_sphere()])
    repaired, _ = settle_loop(out, scene, FORMATS, EXPORT, replace(LOOP, budget_s=1e-6))
    record = repaired.correction["settle_loop"]
    assert record["status"] == "budget" and record["checks"] == 1 and record["repairs"] == []
    assert record["cpu_seconds"] > 1e-6
    assert any("ball still move" in w and "time budget ran out" in w for w in repaired.warnings)


def test_a_base_extension_never_passes_the_part_cap(tmp_path: Path) -> None:
    out = tmp_path / "cap"
    capped = replace(EXPORT, coacd=replace(EXPORT.coacd, max_hulls=1))
    scene = export_scene(out, [sloped_sphere()])
    repaired, _ = settle_loop(out, scene, FORMATS, capped, LOOP)
    assert all(r["repair"] != "extend_base" for r in repairs_of(repaired))
    assert repairs_of(repaired)[0]["repair"] in ("reseat", "settled")  # the next rung
    assert all(len(o.collision) <= 1 for o in load(out).objects)


def test_every_cause_has_a_ladder_and_options_check_themselves() -> None:
    assert set(LADDERS) == set(CAUSES)
    with pytest.raises(OptionError, match="rounds"):
        SettleLoopOptions(rounds=-1)
    with pytest.raises(OptionError, match="engines"):
        SettleLoopOptions(engines=("drake",))
    with pytest.raises(OptionError, match="budget_s"):
        SettleLoopOptions(budget_s=0)
    with pytest.raises(OptionError, match="settle_loop"):
        CorrectOptions(settle_loop=4)


def test_the_pipeline_repairs_before_it_validates_and_does_not_settle_twice(tmp_path: Path) -> None:
    from cast_sim.api import export_scene

    camera = Camera(width=64, height=48, fx=60.0, fy=60.0, cx=32.0, cy=24.0,
                    world_from_camera=_looking_down())
    ball = replace(sloped_sphere(), mask_id=1)
    out = tmp_path / "pipeline"
    # A correction that leaves the pose as it is (one step, no snap, no stability terms), so
    # that what the loop repairs is the rolling ball itself.
    barely = CorrectOptions(iterations=1, lr=1e-9, snap=False, separate=False, stability_weight=0.0,
                            conform_max=0.0)
    scene = export_scene(Scene(camera=camera, objects=(ball,)), out, formats=FORMATS,
                         export_options=EXPORT, correct_options=barely)
    loop = scene.correction["settle_loop"]
    assert loop["repairs"] and loop["status"] == "stable"
    assert {e: r["stable_fraction"] for e, r in scene.validation.items()} == {"mujoco": 1.0, "pybullet": 1.0}
    # The validation's runs are the loop's last check, not a second settle of the same scene.
    assert scene.timings["validate"] < scene.timings["settle_loop"]
    saved = load(out)
    assert saved.correction["settle_loop"]["repairs"] == loop["repairs"]
    assert "settle_loop" in saved.timings


def test_the_bundled_example_stays_at_the_first_check(exported_example: Path) -> None:
    scene = load(exported_example)
    loop = scene.correction["settle_loop"]
    assert (loop["status"], loop["checks"], loop["repairs"]) == ("stable", 1, [])
    assert loop["stable_before"] == loop["stable_after"] == {"mujoco": 1.0, "pybullet": 1.0}


def wedge_and_ball(slope_deg: float) -> list[SceneObject]:
    """A heavy wedge whose face slopes down at ``slope_deg`` along +x, and a ball (coarse
    collision hull) resting on the middle of that face."""
    run, depth = 0.2, 0.1
    rise = run * np.tan(np.radians(slope_deg))
    profile = [(-run / 2, 0.0), (run / 2, 0.0), (-run / 2, rise)]
    wedge = trimesh.convex.convex_hull(np.array([(x, y, z) for x, z in profile for y in (-depth / 2, depth / 2)]))
    normal = np.array([np.sin(np.radians(slope_deg)), 0.0, np.cos(np.radians(slope_deg))])
    hull = trimesh.creation.icosphere(subdivisions=0, radius=0.03)
    on_face = np.array([0.0, 0.0, rise / 2])
    pose = np.eye(4)
    pose[:3, 3] = on_face + normal * (hull.vertices @ -normal).max()
    return [mesh_object("wedge", wedge, np.eye(4), density=8000.0),
            mesh_object("ball", trimesh.creation.icosphere(subdivisions=3, radius=0.03), pose, collision=hull)]


def test_a_settled_pose_far_from_the_photo_is_refused_and_said(tmp_path: Path) -> None:
    out = tmp_path / "steep"
    scene = export_scene(out, wedge_and_ball(50.0))  # steeper than friction 0.8 holds (39 deg)
    assert settle_both(out, scene)["mujoco"] == ["ball"]
    repaired, _ = settle_loop(out, scene, FORMATS, EXPORT, LOOP)
    record = repaired.correction["settle_loop"]
    assert record["still_moving"] == ["ball"] and record["status"] == "no repair"
    (refused,) = {r["object"]: r for r in record["refused"]}.values()
    assert refused["visible_moved_mm"] > 30.0
    assert any("not moved that far from the photo: ball" in w for w in repaired.warnings)
    # Left where the photo put it: the ball's pose is the exported one.
    ball = next(o for o in repaired.objects if o.name == "ball")
    assert np.allclose(ball.world_from_object, scene.objects[1].world_from_object)


def test_a_ball_on_a_slope_friction_holds_gets_a_base_that_meets_the_slope(tmp_path: Path) -> None:
    out = tmp_path / "gentle"
    scene = export_scene(out, wedge_and_ball(25.0))
    assert "ball" in settle_both(out, scene)["mujoco"]  # the coarse hull rolls down
    repaired, _ = settle_loop(out, scene, FORMATS, EXPORT, LOOP)
    first = repairs_of(repaired)[0]
    assert (first["object"], first["cause"], first["repair"]) == ("ball", "rolls", "extend_base")
    assert repaired.correction["settle_loop"]["status"] == "stable"
    assert settle_both(out, load(out)) == {"mujoco": [], "pybullet": []}


def test_the_loop_never_ends_worse_than_its_best_check(tmp_path: Path, monkeypatch) -> None:
    from cast_sim.validate import repair

    out = tmp_path / "worse"
    scene = export_scene(out, [sloped_sphere()])

    def lift_everything(state, reports, overlaps, round_, moving):  # a repair that makes it all fall
        state.scene = state.scene.with_objects([
            replace(o, world_from_object=o.world_from_object + np.pad([[0.0], [0.0], [0.2]], ((0, 1), (3, 0))))
            for o in state.scene.objects])
        state.repairs.append(None)
        return True

    monkeypatch.setattr(repair, "_repair_round", lift_everything)
    repaired, _ = settle_loop(out, scene, FORMATS, EXPORT, replace(LOOP, rounds=3))
    record = repaired.correction["settle_loop"]
    assert record["reverted_to_check"] == 1 and record["repairs"] == []
    assert np.allclose(repaired.objects[0].world_from_object, scene.objects[0].world_from_object)
    assert np.allclose(load(out).objects[0].world_from_object, scene.objects[0].world_from_object)


def _floor_depth(camera: Camera, wall: float | None = None) -> np.ndarray:
    """The depth map of an empty floor (z = 0) seen by ``camera``; ``wall``: a wall this far
    in front of the camera hides everything instead."""
    from cast_sim.geometry import PIXEL_CENTER, pixel_rays

    v, u = np.mgrid[0:camera.height, 0:camera.width] + PIXEL_CENTER
    rays = pixel_rays(u, v, camera.K) @ camera.world_from_camera[:3, :3].T
    depth = -camera.world_from_camera[2, 3] / rays[..., 2]
    return np.full_like(depth, wall) if wall is not None else np.where(depth > 0, depth, np.inf)


def test_an_extended_base_is_refused_where_the_depth_map_saw_through_its_space() -> None:
    from cast_sim.validate.repair import _extend_base, _shows

    ball = sloped_sphere()
    camera = Camera(width=64, height=48, fx=60.0, fy=60.0, cx=32.0, cy=24.0,
                    world_from_camera=_looking_down())
    seen_floor = Scene(camera=camera, objects=(ball,), depth=_floor_depth(camera))
    behind_wall = replace(seen_floor, depth=_floor_depth(camera, wall=0.2))
    pose = ball.world_from_object
    # In front of a floor the camera saw everywhere (the ball itself left out of the map),
    # the base would show; behind a wall nearer than the ball, nothing of it could be seen.
    assert _extend_base(ball, pose, [], seen_floor) is None
    extended = _extend_base(ball, pose, [], behind_wall)
    assert extended is not None and len(extended[0].collision) == 2
    part = extended[0].collision[-1].copy().apply_transform(pose)
    assert _shows(part, seen_floor) > 0.1 and _shows(part, behind_wall) == 0.0
    assert part.bounds[0][2] == pytest.approx(0.0, abs=1e-6)  # down to the floor


def bowl_object(name: str) -> SceneObject:
    """A bowl of convex parts: a floor disc (1 cm thick, 7 cm radius) and 12 wall blocks."""
    floor = trimesh.creation.cylinder(radius=0.07, height=0.01, sections=24)
    floor.apply_translation((0.0, 0.0, 0.005))
    walls = []
    for k in range(12):
        wall = trimesh.creation.box((0.01, 0.04, 0.05))
        angle = 2.0 * np.pi * k / 12
        wall.apply_transform(trimesh.transformations.rotation_matrix(angle, (0, 0, 1)))
        wall.apply_translation((0.075 * np.cos(angle), 0.075 * np.sin(angle), 0.025))
        walls.append(wall)
    parts = (floor, *walls)
    mesh = trimesh.util.concatenate(parts)
    whole = mesh.convex_hull
    whole.density = 500.0
    return SceneObject(
        name=name, label="bowl", mask_id=0, mesh=mesh, world_from_object=np.eye(4),
        initial_world_from_object=np.eye(4), collision=parts, collision_method="coacd",
        mass=float(whole.mass), density=500.0, friction=0.8,
        center_of_mass=np.asarray(whole.center_mass), inertia=np.asarray(whole.moment_inertia),
    )


def rendered_depth(camera: Camera, objects: list[SceneObject]) -> np.ndarray:
    """The depth map the camera sees of the objects' visual meshes and the floor."""
    from cast_sim.geometry import PIXEL_CENTER, Raycaster, pixel_rays

    v, u = np.mgrid[0:camera.height, 0:camera.width] + PIXEL_CENTER
    rays_cam = pixel_rays(u, v, camera.K).reshape(-1, 3)
    rays = rays_cam @ camera.world_from_camera[:3, :3].T
    origin = np.broadcast_to(camera.world_from_camera[:3, 3], rays.shape)
    hit = Raycaster([o.world_mesh for o in objects]).first_hit(np.hstack([origin, rays]))
    floor = np.where(rays[:, 2] < 0, -origin[:, 2] / np.minimum(rays[:, 2], -1e-12), np.inf)
    return np.minimum(hit, floor).reshape(camera.height, camera.width)


def test_a_fruit_in_a_bowl_gets_a_hidden_base_the_depth_map_allows_and_stays(tmp_path: Path) -> None:
    hull = trimesh.creation.icosphere(subdivisions=0, radius=0.03)
    rotation = Rotation.from_rotvec([0.3, 0.1, 0.0]).as_matrix()
    pose = on_floor(hull, rotation, (0.01, 0.0))
    pose[2, 3] += 0.01  # on the bowl's floor
    fruit = mesh_object("fruit", trimesh.creation.icosphere(subdivisions=3, radius=0.03), pose, collision=hull)
    bowl = bowl_object("bowl")
    camera = Camera(width=160, height=120, fx=150.0, fy=150.0, cx=80.0, cy=60.0,
                    world_from_camera=_looking_down())
    out = tmp_path / "bowl"
    scene = Scene(camera=camera, objects=(replace(bowl, mask_id=1), replace(fruit, mask_id=2)))
    scene = replace(export(scene, out, formats=FORMATS, options=EXPORT).scene,
                    depth=rendered_depth(camera, [bowl, fruit]).astype(np.float32))
    assert "fruit" in settle_both(out, scene)["mujoco"]  # the coarse hull rolls on the bowl's floor
    repaired, _ = settle_loop(out, scene, FORMATS, EXPORT, LOOP)
    first = repairs_of(repaired)[0]
    assert (first["object"], first["cause"], first["repair"]) == ("fruit", "rolls", "extend_base")
    assert repaired.correction["settle_loop"]["status"] == "stable"
    assert settle_both(out, load(out)) == {"mujoco": [], "pybullet": []}


def test_a_reseat_that_would_start_inside_the_slope_is_pushed_out_of_it(tmp_path: Path) -> None:
    """Without a base extension (the part cap), a ball that rolls down a 14 deg slope is
    re-seated: its settled orientation back over where it started, at its settled (lower)
    height, which lies inside the slope; it is pushed out along the overlap's normal instead
    of taking the settled pose at once, and the loop ends stable."""
    out = tmp_path / "reseat"
    capped = replace(EXPORT, coacd=replace(EXPORT.coacd, max_hulls=1))
    scene = export_scene(out, wedge_and_ball(14.0))
    repaired, _ = settle_loop(out, scene, FORMATS, capped, LOOP)
    first = repairs_of(repaired)[0]
    assert (first["object"], first["cause"], first["repair"]) == ("ball", "rolls", "reseat")
    assert "out of its overlap with wedge" in first["detail"]
    assert repaired.correction["settle_loop"]["status"] == "stable"
    assert settle_both(out, load(out)) == {"mujoco": [], "pybullet": []}
