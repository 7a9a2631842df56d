"""Tiny ray-cast renderer of trimesh scenes for tests: RGB, metric depth, instance masks.

Shared by the reconstruction tests; the benchmark has its own MuJoCo renderer.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d
import trimesh


@dataclass(frozen=True)
class Rendered:
    rgb: np.ndarray  # H x W x 3 uint8
    depth: np.ndarray  # H x W float32 metres along camera z, NaN where nothing was hit
    masks: np.ndarray  # H x W uint16, 0 = plane/background, k = meshes[k-1]
    K: np.ndarray  # 3 x 3
    world_from_camera: np.ndarray  # 4 x 4, OpenCV camera frame


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray = np.array([0.0, 0.0, 1.0])) -> np.ndarray:
    """``world_from_camera`` of an OpenCV camera at ``eye`` looking at ``target``."""
    z = np.asarray(target, float) - np.asarray(eye, float)
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    m = np.eye(4)
    m[:3, :3] = np.stack([x, y, z], axis=1)
    m[:3, 3] = eye
    return m


def orbit_camera(elevation_deg: float, azimuth_deg: float, distance: float,
                 target: np.ndarray = np.zeros(3)) -> np.ndarray:
    el, az = np.radians(elevation_deg), np.radians(azimuth_deg)
    eye = np.asarray(target, float) + distance * np.array(
        [np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)]
    )
    return look_at(eye, target)


def render(
    meshes: list[trimesh.Trimesh],
    colors: list[tuple[int, int, int]],
    world_from_camera: np.ndarray,
    width: int = 320,
    height: int = 240,
    fov_x_deg: float = 60.0,
    plane_size: float = 2.0,
    plane_color: tuple[int, int, int] = (180, 170, 150),
    plane: bool = True,
) -> Rendered:
    """Ray-cast world-frame ``meshes`` (plus a plane at z = 0) from an OpenCV camera."""
    fx = width / 2.0 / np.tan(np.radians(fov_x_deg) / 2.0)
    K = np.array([[fx, 0, width / 2.0], [0, fx, height / 2.0], [0, 0, 1.0]])
    scene = o3d.t.geometry.RaycastingScene()
    all_meshes = list(meshes)
    all_colors = list(colors)
    if plane:
        slab = trimesh.creation.box((plane_size, plane_size, 0.02))
        slab.apply_translation((0, 0, -0.01))
        all_meshes.append(slab)
        all_colors.append(plane_color)
    for m in all_meshes:
        scene.add_triangles(
            o3d.core.Tensor(np.asarray(m.vertices, np.float32)),
            o3d.core.Tensor(np.asarray(m.faces, np.uint32)),
        )
    u, v = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
    dirs_cam = np.stack([(u - K[0, 2]) / fx, (v - K[1, 2]) / fx, np.ones_like(u)], -1)
    r = world_from_camera[:3, :3]
    dirs_world = dirs_cam @ r.T
    origins = np.broadcast_to(world_from_camera[:3, 3], dirs_world.shape)
    rays = np.concatenate([origins, dirs_world], -1).astype(np.float32)
    ans = scene.cast_rays(o3d.core.Tensor(rays))
    t = ans["t_hit"].numpy()
    gid = ans["geometry_ids"].numpy().astype(np.int64)
    normals = ans["primitive_normals"].numpy()
    hit = np.isfinite(t)
    depth = np.where(hit, t, np.nan).astype(np.float32)  # dirs_cam has z = 1: t is camera z
    masks = np.zeros((height, width), np.uint16)
    n_obj = len(meshes)
    obj_hit = hit & (gid < n_obj)
    masks[obj_hit] = (gid[obj_hit] + 1).astype(np.uint16)
    palette = np.array(all_colors + [(0, 0, 0)], float)
    gid_safe = np.where(hit, gid, len(all_colors))
    base = palette[gid_safe]
    light = np.array([0.3, 0.2, 0.93])
    light /= np.linalg.norm(light)
    shade = 0.55 + 0.45 * np.abs((normals * light).sum(-1))
    rgb = np.clip(base * np.where(hit, shade, 1.0)[..., None], 0, 255).astype(np.uint8)
    return Rendered(rgb=rgb, depth=depth, masks=masks, K=K, world_from_camera=world_from_camera)


def mug_parts(radius: float = 0.04, height: float = 0.09, wall: float = 0.006,
              base: float = 0.008) -> tuple[trimesh.Trimesh, trimesh.Trimesh]:
    """A mug's cup and its handle (the handle ends at the cup's wall), bottom at z = 0."""
    outer = trimesh.creation.cylinder(radius=radius, height=height, sections=48)
    outer.apply_translation((0, 0, height / 2))
    inner = trimesh.creation.cylinder(radius=radius - wall, height=height, sections=48)
    inner.apply_translation((0, 0, height / 2 + base))
    cup = outer.difference(inner, engine="manifold")
    handle = trimesh.creation.torus(major_radius=0.025, minor_radius=0.006,
                                    major_sections=32, minor_sections=12)
    handle.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, (1, 0, 0)))
    handle.apply_translation((radius + 0.012, 0, height / 2))
    return cup, handle.difference(outer, engine="manifold")


def mug(radius: float = 0.04, height: float = 0.09, wall: float = 0.006,
        base: float = 0.008) -> trimesh.Trimesh:
    """A watertight mug with a handle, bottom at z = 0 (built with manifold booleans)."""
    cup, handle = mug_parts(radius, height, wall, base)
    return cup.union(handle, engine="manifold")
