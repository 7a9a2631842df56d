"""What a user would do without cast-sim, exported through the same writers.

``naive``: per mask, back-project the depth and take the convex hull of the points
as the object, no correction. ``simulation-only``: the naive scene simulated to
rest in MuJoCo and exported at rest (stable by construction, the layout drifts).
Both share cast-sim's support-plane fit for the world frame, so the comparison is
about the objects, not about gravity.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import mujoco
import numpy as np
import trimesh

from benchmarks.scenes import backproject
from cast_sim.errors import CastSimError
from cast_sim.scene import Camera, Scene, SceneObject, slugify

BASELINES = ("naive", "simulation-only")


class BaselineError(CastSimError):
    """A baseline could not be built from the given inputs."""


def naive_scene(rgb: np.ndarray, depth: np.ndarray, masks: np.ndarray, intrinsics: dict[str, float],
                labels: dict[str, str]) -> Scene:
    """Convex hull of each mask's back-projected depth points, in a plane-fitted world.

    Args:
        rgb: H x W x 3 photo.
        depth: H x W metres, NaN = missing.
        masks: H x W uint16 instance ids.
        intrinsics: ``{fx, fy, cx, cy}``.
        labels: ``{mask id: label}``.

    Raises:
        BaselineError: No masks, or no mask gave enough points for a hull.
    """
    from cast_sim.geometry import backproject as plane_backproject
    from cast_sim.reconstruct.plane import fit_support_plane, world_from_camera_for_plane

    k = intrinsics
    K = np.array([[k["fx"], 0, k["cx"]], [0, k["fy"], k["cy"]], [0, 0, 1.0]])  # noqa: N806
    points = plane_backproject(depth, k["fx"], k["fy"], k["cx"], k["cy"])
    plane = fit_support_plane(points, exclude=masks > 0)
    world_from_camera = world_from_camera_for_plane(plane, backproject(depth, K, masks > 0))
    objects = []
    for mask_id in [int(i) for i in np.unique(masks) if i]:
        cam = backproject(depth, K, masks == mask_id)
        if len(cam) < 10:
            continue
        world = cam @ world_from_camera[:3, :3].T + world_from_camera[:3, 3]
        try:
            hull = trimesh.convex.convex_hull(world)
        except Exception:  # noqa: BLE001 - a flat sliver of points has no hull
            continue
        if hull.volume <= 1e-9:
            continue
        lo, hi = hull.bounds
        world_from_object = np.eye(4)
        world_from_object[:3, 3] = [(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, lo[2]]
        mesh = hull.copy().apply_translation(-world_from_object[:3, 3])
        label = labels.get(str(mask_id), "object")
        colour = rgb[masks == mask_id].mean(0) / 255.0
        objects.append(SceneObject(
            name=f"{slugify(label)}_{mask_id}", label=label, mask_id=mask_id, mesh=mesh,
            world_from_object=world_from_object, initial_world_from_object=world_from_object,
            collision=(mesh,), collision_method="convex", completion="convex-hull",
            visible_points=len(cam), color=(float(colour[0]), float(colour[1]), float(colour[2]), 1.0),
        ))
    if not objects:
        raise BaselineError("naive baseline: no mask had enough depth points for a convex hull")
    camera = Camera(width=int(depth.shape[1]), height=int(depth.shape[0]), fx=k["fx"], fy=k["fy"],
                    cx=k["cx"], cy=k["cy"], world_from_camera=world_from_camera)
    return Scene(camera=camera, objects=tuple(objects), photo=rgb, masks=masks.astype(np.uint16),
                 depth=depth.astype(np.float32), inputs={"baseline": "naive"})


def export_baseline(scene: Scene, out_dir: str | Path) -> Scene:
    """Write ``scene`` with cast-sim's exporter (MJCF and URDF, the files the metrics read)."""
    from cast_sim.export import export

    return export(scene, Path(out_dir), formats=("mjcf", "urdf")).scene


def simulate_to_rest(scene_xml: str | Path, names: list[str], max_seconds: float = 4.0,
                     rest_speed: float = 2e-3) -> dict[str, np.ndarray]:
    """Simulate an exported MJCF until every body is slow; ``{name: world_from_object}``."""
    model = mujoco.MjModel.from_xml_path(str(scene_xml))
    data = mujoco.MjData(model)
    if model.nkey:
        mujoco.mj_resetDataKeyframe(model, data, 0)
    check = max(1, int(0.05 / model.opt.timestep))
    for step in range(1, int(max_seconds / model.opt.timestep) + 1):
        mujoco.mj_step(model, data)
        if step % check == 0 and data.time > 0.5 and np.abs(data.qvel).max() < rest_speed:
            break
    poses = {}
    for n in names:
        b = model.body(n).id
        m = np.eye(4)
        m[:3, :3] = data.xmat[b].reshape(3, 3)
        m[:3, 3] = data.xpos[b]
        poses[n] = m
    return poses


def simulation_only(naive: Scene, naive_dir: str | Path, out_dir: str | Path) -> Scene:
    """The exported naive scene, simulated to rest in MuJoCo and exported at rest."""
    poses = simulate_to_rest(Path(naive_dir) / "scene.xml", naive.names)
    objects = [replace(o, world_from_object=poses[o.name], initial_world_from_object=poses[o.name])
               for o in naive.objects]
    return export_baseline(naive.with_objects(objects), out_dir)
