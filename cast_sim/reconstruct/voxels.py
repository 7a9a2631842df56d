"""Voxel grid helpers for single-view shape completion: carving and meshing.

A :class:`Grid` is an axis-aligned box of cubic voxels in the world frame whose
bottom face lies on the object's support height. Occupancy grids are boolean
arrays indexed ``[ix, iy, iz]``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh
from scipy import ndimage

from cast_sim.errors import ReconstructError
from cast_sim.geometry import PIXEL_CENTER, Raycaster

# Tuned constants of the voxel helpers.
MIN_Z_CAM = 1e-9
"""Points nearer the camera's image plane than this (metres, or behind it) project nowhere."""
GRID_PAD = 2
"""Empty voxels padded around a field before meshing, so the iso-surface is closed."""
ISO_GUARD = 1e-3
"""Field samples within this of the iso-level are pushed off it (see :func:`to_mesh`)."""


@dataclass(frozen=True)
class Grid:
    """A world-aligned voxel grid.

    Attributes:
        origin: World position of the corner of voxel (0, 0, 0), metres.
        voxel: Edge length of one voxel, metres.
        shape: Number of voxels along x, y, z.
    """

    origin: np.ndarray
    voxel: float
    shape: tuple[int, int, int]

    def centers(self) -> np.ndarray:
        """World coordinates of every voxel centre, shape ``(*shape, 3)``."""
        axes = [self.origin[k] + (np.arange(self.shape[k]) + 0.5) * self.voxel for k in range(3)]
        return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)

    def axis(self, k: int) -> np.ndarray:
        """Voxel centre coordinates along axis ``k``."""
        return self.origin[k] + (np.arange(self.shape[k]) + 0.5) * self.voxel

    def index(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Integer voxel indices of world ``points`` (N x 3) and a mask of those inside."""
        idx = np.floor((points - self.origin) / self.voxel).astype(np.int64)
        inside = np.all((idx >= 0) & (idx < np.asarray(self.shape)), axis=1)
        return idx, inside


def project(points_world: np.ndarray, K: np.ndarray, world_from_camera: np.ndarray,
            width: int, height: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Pixel rows, columns and camera depth of world points, and which land in the image.

    Returns:
        ``(rows, cols, z_cam, valid)``; rows/cols are clipped into the image where invalid.
    """
    camera_from_world = np.linalg.inv(world_from_camera)
    p = points_world @ camera_from_world[:3, :3].T + camera_from_world[:3, 3]
    z = p[:, 2]
    safe_z = np.where(z > MIN_Z_CAM, z, 1.0)
    u = K[0, 0] * p[:, 0] / safe_z + K[0, 2]
    v = K[1, 1] * p[:, 1] / safe_z + K[1, 2]
    # Pixel j spans [j, j + 1) because its centre is at j + PIXEL_CENTER.
    cols = np.floor(u + PIXEL_CENTER - 0.5).astype(np.int64)
    rows = np.floor(v + PIXEL_CENTER - 0.5).astype(np.int64)
    valid = (z > MIN_Z_CAM) & (cols >= 0) & (cols < width) & (rows >= 0) & (rows < height)
    return np.clip(rows, 0, height - 1), np.clip(cols, 0, width - 1), z, valid


def free_space(grid: Grid, depth: np.ndarray, K: np.ndarray, world_from_camera: np.ndarray,
               margin: float, samples: int = 2, floor: np.ndarray | None = None) -> np.ndarray:
    """Fraction of each voxel the camera saw through (in front of the observed depth).

    ``samples``**3 points spread inside each voxel are projected; a point is seen
    through when its pixel has valid depth farther than the point by more than
    ``margin``. The fraction, not a yes/no, keeps voxels that straddle a surface
    partly solid, so the iso-surface lands where the surface is.

    A pixel that sees the grid's floor (the support plane, ``floor``) is judged by height
    instead: the camera looks down on the support, so every point of that pixel's ray above
    the floor lies in front of what it sees. The depth margin would leave a band just above
    the support uncarved (about ``margin`` high), and a flaring object (a bowl under its near
    wall) would keep a thin skirt there, out to its rim.

    Args:
        grid: The voxel grid.
        depth: H x W metres along camera z, NaN where missing.
        K: 3 x 3 intrinsics.
        world_from_camera: 4 x 4 OpenCV camera -> world.
        margin: Depth tolerance, metres (noise and voxel discretisation).
        samples: Sub-samples per voxel edge.
        floor: H x W bool, the pixels that see the support at the grid's floor height
            (``grid.origin[2]``); None judges every pixel by depth.

    Returns:
        Float grid in [0, 1], 1 = entirely observed free space.
    """
    h, w = depth.shape
    camera_from_world = np.linalg.inv(world_from_camera)
    rot = camera_from_world[:3, :3]
    centers_world = grid.centers().reshape(-1, 3)
    centers = centers_world @ rot.T + camera_from_world[:3, 3]
    offsets = ((np.arange(samples) + 0.5) / samples - 0.5) * grid.voxel
    seen = np.zeros(len(centers), np.float32)
    d = np.nan_to_num(depth, nan=-np.inf, posinf=-np.inf, neginf=-np.inf)
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2] + PIXEL_CENTER - 0.5, K[1, 2] + PIXEL_CENTER - 0.5
    for ox in offsets:
        for oy in offsets:
            for oz in offsets:
                p = centers + rot @ np.array([ox, oy, oz])  # the offset is in world axes
                z = p[:, 2]
                safe = np.where(z > MIN_Z_CAM, z, 1.0)
                cols = np.floor(fx * p[:, 0] / safe + cx).astype(np.int64)
                rows = np.floor(fy * p[:, 1] / safe + cy).astype(np.int64)
                valid = (z > MIN_Z_CAM) & (cols >= 0) & (cols < w) & (rows >= 0) & (rows < h)
                rows, cols = np.clip(rows, 0, h - 1), np.clip(cols, 0, w - 1)
                in_front = z < d[rows, cols] - margin
                if floor is not None:
                    in_front = np.where(floor[rows, cols], centers_world[:, 2] + oz > grid.origin[2], in_front)
                seen += valid & in_front
    return (seen / samples**3).reshape(grid.shape)


def column_tops(grid: Grid, points: np.ndarray, closing: int, sub: int = 2) -> np.ndarray:
    """Highest visible point above each sub-column (``-inf`` where none), gaps closed.

    Columns are split ``sub`` x ``sub`` so that :func:`column_field` can tell how
    much of a voxel column the object covers.

    Args:
        grid: The voxel grid.
        points: Visible world points of the object (N x 3).
        closing: Half-width in sub-columns of the grey closing that fills sampling
            gaps between depth pixels without growing the footprint.
        sub: Sub-columns per voxel edge.

    Returns:
        ``(nx * sub, ny * sub)`` heights.
    """
    nx, ny = grid.shape[0] * sub, grid.shape[1] * sub
    idx = np.floor((points[:, :2] - grid.origin[:2]) / (grid.voxel / sub)).astype(np.int64)
    keep = (idx[:, 0] >= 0) & (idx[:, 0] < nx) & (idx[:, 1] >= 0) & (idx[:, 1] < ny)
    tops = np.full((nx, ny), -np.inf)
    np.maximum.at(tops, (idx[keep, 0], idx[keep, 1]), points[keep, 2])
    if closing > 0:
        size = 2 * closing + 1
        low = grid.origin[2] - 1.0  # finite stand-in for "no point" so the filters stay exact
        filled = ndimage.grey_closing(np.where(np.isfinite(tops), tops, low), size=(size, size))
        tops = np.where(filled > low + 0.5, filled, -np.inf)
    return tops


def column_field(grid: Grid, sub_tops: np.ndarray) -> np.ndarray:
    """Fraction of each voxel below its sub-columns' tops ("support below"), in [0, 1]."""
    sub = sub_tops.shape[0] // grid.shape[0]
    z_low = grid.axis(2) - 0.5 * grid.voxel
    field = np.zeros(grid.shape, np.float32)
    for a in range(sub):
        for b in range(sub):
            t = sub_tops[a::sub, b::sub]
            field += np.clip((t[:, :, None] - z_low[None, None, :]) / grid.voxel, 0.0, 1.0)
    return field / sub**2


def height_field(grid: Grid, height: np.ndarray | float) -> np.ndarray:
    """Fraction of each voxel below ``height`` (per column or scalar), in [0, 1]."""
    z_low = grid.axis(2) - 0.5 * grid.voxel
    h = np.broadcast_to(np.asarray(height, float), grid.shape[:2])
    return np.clip((h[:, :, None] - z_low[None, None, :]) / grid.voxel, 0.0, 1.0).astype(np.float32)


def clean(occupied: np.ndarray) -> np.ndarray:
    """Largest 26-connected component with its interior voids filled."""
    labels, n = ndimage.label(occupied, structure=np.ones((3, 3, 3), bool))
    if n == 0:
        return occupied
    sizes = np.bincount(labels.ravel())
    sizes[0] = 0
    return ndimage.binary_fill_holes(labels == np.argmax(sizes))


def surface_distance(occupied: np.ndarray, grid: Grid, points: np.ndarray) -> np.ndarray:
    """Distance (metres) from each point to the nearest boundary voxel centre of ``occupied``."""
    from scipy.spatial import cKDTree

    boundary = occupied & ~ndimage.binary_erosion(occupied, border_value=0)
    if not boundary.any():
        return np.full(len(points), np.inf)
    centers = grid.origin + (np.argwhere(boundary) + 0.5) * grid.voxel
    return cKDTree(centers).query(points)[0]


def to_mesh(field: np.ndarray, grid: Grid, smooth_sigma: float = 0.5) -> trimesh.Trimesh:
    """Watertight triangle mesh of an occupancy field in [0, 1] (marching cubes at 0.5).

    The grid is padded with empty voxels on every side, so the iso-surface is
    closed; a fully occupied first layer puts the bottom face on the grid floor
    (the support height).
    """
    from skimage.measure import marching_cubes

    padded = np.pad(field.astype(np.float32), GRID_PAD)
    if smooth_sigma > 0:
        padded = ndimage.gaussian_filter(padded, smooth_sigma)
    # Samples exactly at the iso-level put vertices on grid points, shared by several
    # cells; merged, they leave degenerate faces and non-manifold edges.
    near = np.abs(padded - 0.5) < ISO_GUARD
    padded[near] = np.where(padded[near] >= 0.5, 0.5 + ISO_GUARD, 0.5 - ISO_GUARD)
    if not padded.max() > 0.5:
        # A solid a voxel or two thick: the smoothing spreads it below the iso-level.
        raise ReconstructError(f"the completed solid is too thin to mesh at a {grid.voxel * 1000:.1f} mm voxel")
    verts, faces, _, _ = marching_cubes(padded, level=0.5, spacing=(grid.voxel,) * 3)
    verts = verts + grid.origin + (0.5 - GRID_PAD) * grid.voxel
    mesh = trimesh.Trimesh(verts, faces, process=True)
    if mesh.volume < 0:
        mesh.invert()
    return mesh


def inside(mesh: trimesh.Trimesh, points: np.ndarray) -> np.ndarray:
    """Which points lie inside a watertight mesh (open3d ray parity; fast for many points)."""
    if not len(points):
        return np.zeros(0, bool)
    return Raycaster([mesh]).occupancy(points) > 0
