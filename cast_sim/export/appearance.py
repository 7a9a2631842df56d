"""Appearance: bake the photo onto each object's visual mesh as a texture.

The UV atlas is a triangle-soup atlas: the faces are paired into the cells of a square
grid, each face taking one half of its cell, so every face gets its own undistorted
chart with no packing search (fast, deterministic, any topology). Each texel is mapped
back to its 3-D point, projected into the photo with ``scene.camera`` and kept when the
point faces the camera, is not occluded by any object (open3d ray casting) and falls in
the object's mask; texels the camera never saw take the object's mean photo colour.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, replace

import numpy as np
import trimesh

from cast_sim.diagnostics import Diagnostics
from cast_sim.export.collision import geometry_only
from cast_sim.export.options import ExportOptions
from cast_sim.geometry import PIXEL_CENTER, Raycaster
from cast_sim.scene import Scene, SceneObject

log = logging.getLogger(__name__)

# ----------------------------------------------------------------------------- constants
_MIN_CELL_PX = 4.0
"""A face's chart smaller than this (px per grid cell) is too small to carry a colour."""
_MAX_TEXTURE = 2048
"""Largest texture side (px) a mesh with many faces may grow its texture to."""
_GUTTER_PX = 1.0
"""Margin (px) between a chart and its cell's edges, so texture filtering does not bleed."""
MIN_DEPTH = 1e-6
"""A point is in front of the camera when its camera-frame depth exceeds this, m."""
SEEN_SLACK = 2e-3
"""A texel is seen when the first hit of the ray from the eye is at most this much (m), plus
:data:`SEEN_SLACK_PER_M` per metre of distance, nearer than the texel itself."""
SEEN_SLACK_PER_M = 2e-3
"""The part of the seen-test slack that grows with the distance from the eye (m per m)."""


def atlas_layout(n_faces: int, size: int) -> tuple[np.ndarray, float, int]:
    """Pixel corners (F x 3 x 2, x right, y down) of each face's chart, the cell size, grid side.

    Face ``2c`` takes the lower-left half of cell ``c``, face ``2c + 1`` the upper-right half;
    a gutter keeps texture filtering from bleeding across charts.
    """
    n_cells = (n_faces + 1) // 2
    grid = int(np.ceil(np.sqrt(n_cells)))
    cell = size / grid
    g, d = _GUTTER_PX, _GUTTER_PX
    lower = np.array([[g, g], [cell - g - d, g], [g, cell - g - d]])
    upper = np.array([[cell - g, cell - g], [g + d, cell - g], [cell - g, g + d]])
    f = np.arange(n_faces)
    c = f // 2
    origin = np.stack([(c % grid) * cell, (c // grid) * cell], axis=1)
    corners = np.where((f % 2 == 0)[:, None, None], lower[None], upper[None]) + origin[:, None, :]
    return corners, cell, grid


def _texel_barycentrics(size: int, cell: float, grid: int, n_faces: int) -> tuple[np.ndarray, np.ndarray]:
    """Face index and barycentric coordinates of every texel centre (clamped onto its chart).

    Clamping makes gutter texels copy the nearest chart point, which dilates the charts.
    """
    ys, xs = np.mgrid[0:size, 0:size]
    px = np.stack([xs.ravel() + PIXEL_CENTER, ys.ravel() + PIXEL_CENTER], axis=1)
    col = np.minimum((px[:, 0] // cell).astype(int), grid - 1)
    row = np.minimum((px[:, 1] // cell).astype(int), grid - 1)
    local = px - np.stack([col, row], axis=1) * cell
    upper = local.sum(axis=1) > cell
    face = 2 * (row * grid + col) + upper
    face = np.minimum(face, n_faces - 1)
    corners, _, _ = atlas_layout(n_faces, size)
    tri = corners[face]  # T x 3 x 2
    v0, v1, v2 = tri[:, 0], tri[:, 1], tri[:, 2]
    e1, e2, r = v1 - v0, v2 - v0, px - v0
    det = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]
    b1 = (r[:, 0] * e2[:, 1] - r[:, 1] * e2[:, 0]) / det
    b2 = (e1[:, 0] * r[:, 1] - e1[:, 1] * r[:, 0]) / det
    bary = np.clip(np.stack([1 - b1 - b2, b1, b2], axis=1), 0.0, None)
    bary /= bary.sum(axis=1, keepdims=True)
    return face, bary


def _object_mask(scene: Scene, o: SceneObject) -> np.ndarray | None:
    if scene.masks is None:
        return None
    mask = np.asarray(scene.masks) == o.mask_id
    return mask if mask.any() else None


def _mean_colour(photo: np.ndarray, mask: np.ndarray | None, fallback: np.ndarray | None) -> np.ndarray | None:
    if mask is not None:
        return photo[mask].reshape(-1, 3).astype(float).mean(axis=0)
    return fallback


def _raycaster(scene: Scene, geoms: list[trimesh.Trimesh]) -> Raycaster:
    """A ray caster of every object's surface, world frame."""
    return Raycaster([g.copy().apply_transform(o.world_from_object)
                      for o, g in zip(scene.objects, geoms, strict=True)])


def _texture_side(name: str, requested: int, n_faces: int) -> tuple[int, str | None]:
    """The texture side for ``n_faces`` charts: ``requested`` doubled until each chart gets
    :data:`_MIN_CELL_PX`, at most :data:`_MAX_TEXTURE`; 0 (and why) when they do not fit."""
    size = requested
    if size > 0:
        while size < _MAX_TEXTURE and size / np.ceil(np.sqrt((n_faces + 1) / 2)) < _MIN_CELL_PX:
            size *= 2
        if size / np.ceil(np.sqrt((n_faces + 1) / 2)) < _MIN_CELL_PX:
            return 0, f"{name}: {n_faces} faces do not fit a {_MAX_TEXTURE} px texture; colour only"
    return size, None


@dataclass(frozen=True)
class _View:
    """The photo and the camera the texels are looked up through."""

    photo: np.ndarray
    scale: np.ndarray
    camera_from_world: np.ndarray
    eye: np.ndarray
    fx: float
    fy: float
    cx: float
    cy: float


def _view(scene: Scene) -> _View:
    photo = np.asarray(scene.photo)[..., :3]
    h_img, w_img = photo.shape[:2]
    cam = scene.camera
    return _View(
        photo=photo, scale=np.array([w_img / cam.width, h_img / cam.height]),
        camera_from_world=np.linalg.inv(cam.world_from_camera), eye=cam.world_from_camera[:3, 3],
        fx=cam.fx, fy=cam.fy, cx=cam.cx, cy=cam.cy,
    )


def _sample_photo(
    view: _View, rc: Raycaster, o: SceneObject, g: trimesh.Trimesh, face: np.ndarray, bary: np.ndarray,
    mask: np.ndarray | None,
) -> tuple[np.ndarray, np.ndarray]:
    """The texels the camera sees of ``o`` (indices into the atlas) and their photo colours.

    A texel is seen when its point faces the eye, lies in front of the camera, projects into
    the photo (and the object's mask) and is the first surface the ray from the eye meets.
    """
    photo, eye, camera_from_world = view.photo, view.eye, view.camera_from_world
    h_img, w_img = photo.shape[:2]
    rot, trans = o.world_from_object[:3, :3], o.world_from_object[:3, 3]
    tri_world = g.vertices[g.faces] @ rot.T + trans  # F x 3 x 3
    face_normals = g.face_normals @ rot.T
    # Facing the eye and lying in front of the camera are affine in the point, so a face
    # none of whose corners passes a test has no texel that does: skip those texels.
    corner_facing = np.einsum("fd,fkd->fk", face_normals, eye - tri_world) > 0
    corner_depth = tri_world @ camera_from_world[2, :3] + camera_from_world[2, 3]
    maybe = corner_facing.any(axis=1) & (corner_depth > MIN_DEPTH).any(axis=1)
    sub = np.flatnonzero(maybe[face])
    f_sub = face[sub]
    points = np.einsum("tk,tkd->td", bary[sub], tri_world[f_sub])
    to_eye = eye - points
    facing = (face_normals[f_sub] * to_eye).sum(axis=1) > 0
    pc = points @ camera_from_world[:3, :3].T + camera_from_world[:3, 3]
    in_front = pc[:, 2] > MIN_DEPTH
    uv = np.full((len(points), 2), -1.0)
    uv[in_front] = (pc[in_front, :2] / pc[in_front, 2:3]) * [view.fx, view.fy] + [view.cx, view.cy]
    pix = np.floor(uv * view.scale).astype(int)
    inside = in_front & (pix[:, 0] >= 0) & (pix[:, 0] < w_img) & (pix[:, 1] >= 0) & (pix[:, 1] < h_img)
    candidate = facing & inside
    if mask is not None:
        candidate[candidate] = mask[pix[candidate, 1], pix[candidate, 0]]
    seen = np.zeros(len(points), bool)
    idx = np.flatnonzero(candidate)
    if len(idx):
        dist = np.linalg.norm(to_eye[idx], axis=1)
        dirs = -to_eye[idx] / dist[:, None]
        rays = np.concatenate([np.broadcast_to(eye, dirs.shape), dirs], axis=1).astype(np.float32)
        t_hit = rc.first_hit(rays)
        seen[idx] = t_hit >= dist - (SEEN_SLACK + SEEN_SLACK_PER_M * dist)
    sampled = photo[pix[seen, 1], pix[seen, 0]].astype(float)
    return sub[seen], sampled


def _textured(g: trimesh.Trimesh, corners: np.ndarray, size: int, texture: np.ndarray) -> trimesh.Trimesh:
    """``g`` as a triangle soup carrying the atlas UVs and the baked texture."""
    from PIL import Image

    n_faces = len(g.faces)
    # UVs in the OBJ/trimesh convention: origin bottom-left, v up (image row 0 is v = 1).
    uvs = corners.reshape(-1, 2) / size
    uvs[:, 1] = 1.0 - uvs[:, 1]
    return trimesh.Trimesh(
        vertices=g.vertices[g.faces].reshape(-1, 3),
        faces=np.arange(3 * n_faces).reshape(n_faces, 3),
        visual=trimesh.visual.TextureVisuals(uv=uvs, image=Image.fromarray(texture)),
        process=False,
    )


def bake_appearance(scene: Scene, options: ExportOptions = ExportOptions()) -> Scene:
    """Give every object its photo colours: a baked texture (UVs on the mesh) and a mean colour.

    Args:
        scene: A scene with ``photo`` (and ideally ``masks``); without a photo it is returned
            unchanged.
        options: ``texture_size`` (0 = mean colour only).

    Returns:
        The scene with ``color`` set to each object's mean photo colour and, when textured,
        ``mesh`` replaced by the same surface carrying UVs and ``texture`` the baked image.
    """
    if scene.photo is None or not scene.objects:
        return scene
    view = _view(scene)
    geoms = [geometry_only(o.mesh) for o in scene.objects]
    rc = _raycaster(scene, geoms)

    objects: list[SceneObject] = []
    warnings: list[str] = []
    diag = Diagnostics(log, warnings)
    layouts: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]] = {}
    for o, g in zip(scene.objects, geoms, strict=True):
        mask = _object_mask(scene, o)
        mean = _mean_colour(view.photo, mask, None)
        n_faces = len(g.faces)
        size, warning = _texture_side(o.name, options.texture_size, n_faces)
        if warning is not None:
            diag.warn(warning)
        if size == 0:
            colour = mean if mean is not None else np.asarray(o.color[:3]) * 255
            objects.append(replace(o, color=(*(colour / 255.0).tolist(), 1.0)))
            continue

        corners, cell, grid = atlas_layout(n_faces, size)
        if (size, n_faces) not in layouts:  # the completion meshes share a face count
            layouts[size, n_faces] = _texel_barycentrics(size, cell, grid, n_faces)
        face, bary = layouts[size, n_faces]
        texel_ids, sampled = _sample_photo(view, rc, o, g, face, bary, mask)
        if mean is None:
            mean = sampled.mean(axis=0) if len(sampled) else np.asarray(o.color[:3]) * 255
        texels = np.broadcast_to(mean, (size * size, 3)).copy()
        texels[texel_ids] = sampled
        texture = np.clip(np.round(texels), 0, 255).astype(np.uint8).reshape(size, size, 3)
        objects.append(replace(o, mesh=_textured(g, corners, size, texture), texture=texture,
                               color=(*(mean / 255.0).tolist(), 1.0)))
    out = scene.with_objects(objects)
    for w in warnings:
        out = out.with_warning(w)
    return out
