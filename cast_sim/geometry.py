"""Camera and mesh geometry shared by every stage: pixels, rays, ray casting, contact polygons.

Conventions (docs/conventions.md): the camera frame is OpenCV (x right, y down, z forward);
pixel (i, j) of an H x W image is sampled at continuous image coordinates
(j + :data:`PIXEL_CENTER`, i + :data:`PIXEL_CENTER`), as MuJoCo renders; ``K`` is the 3 x 3
pinhole intrinsic matrix ``[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]`` in pixels, so a camera
point (x, y, z) lands at image coordinates (fx x / z + cx, fy y / z + cy).

The functions keep the exact floating-point form their callers rely on (the order of the
operations, the float32 tensors open3d is given): the stages' outputs are bit-identical
through them. open3d is imported inside :class:`Raycaster` (see docs/conventions.md, Imports).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from typing import Protocol

import numpy as np

PIXEL_CENTER = 0.5
"""Pixel (i, j) is sampled at continuous image coordinates (j + 0.5, i + 0.5), the
convention of MuJoCo's renderer and of tests/synth.py (principal point W/2, H/2)."""


def intrinsics_matrix(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    """The 3 x 3 intrinsic matrix ``K`` of a pinhole camera (pixels)."""
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def pixel_rays(u: np.ndarray, v: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Camera-frame ray directions through image coordinates ``(u, v)``, scaled to z = 1.

    ``(u, v)`` are continuous image coordinates (a pixel's centre is its index plus
    :data:`PIXEL_CENTER`); the result has their shape plus a last axis of 3, float64. Along
    such a ray the distance parameter is the camera depth.
    """
    return np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u, float)], -1)


def backproject(depth: np.ndarray, fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    """Camera-frame points of every pixel of a depth map.

    Args:
        depth: H x W metres along the camera z axis; NaN (or non-positive) = missing.
        fx: Focal length along x, pixels.
        fy: Focal length along y, pixels.
        cx: Principal point x, pixels.
        cy: Principal point y, pixels.

    Returns:
        H x W x 3 float64 points in the OpenCV camera frame (x right, y down, z
        forward), NaN where the depth is missing. Pixel centres are at
        ``index + PIXEL_CENTER``.
    """
    z = np.asarray(depth, dtype=np.float64)
    if z.ndim != 2:
        raise ValueError(f"depth must be H x W, got shape {z.shape}")
    z = np.where(np.isfinite(z) & (z > 0), z, np.nan)
    h, w = z.shape
    u = np.arange(w, dtype=np.float64) + PIXEL_CENTER
    v = np.arange(h, dtype=np.float64) + PIXEL_CENTER
    x = (u[None, :] - cx) / fx * z
    y = (v[:, None] - cy) / fy * z
    return np.stack([x, y, z], axis=-1)


def backproject_pixels(rows: np.ndarray, cols: np.ndarray, z: np.ndarray, K: np.ndarray) -> np.ndarray:
    """N x 3 camera-frame points of pixels ``(rows, cols)`` (integer indices) at depths ``z``.

    The same arithmetic, pixel by pixel, as :func:`backproject`.
    """
    x = (cols + PIXEL_CENTER - K[0, 2]) / K[0, 0] * z
    y = (rows + PIXEL_CENTER - K[1, 2]) / K[1, 1] * z
    return np.stack([x, y, z], axis=1)


RANSAC_BATCH_VALUES = 2_000_000
"""Point-hypothesis distances computed at once by :func:`ransac_plane` (bounded memory)."""
DEGENERATE_NORM = 1e-12
"""A sampled triple whose cross product is shorter than this is collinear: no plane."""


def ransac_plane(points: np.ndarray, threshold: float, iterations: int,
                 rng: np.random.Generator) -> tuple[np.ndarray | None, np.ndarray]:
    """The plane through three of ``points`` that most points lie within ``threshold`` of.

    Each of ``iterations`` hypotheses is three distinct points drawn by ``rng`` (one
    ``rng.choice`` per hypothesis, in order), so a seeded generator gives the same plane on
    every run and machine; ties go to the earliest hypothesis; collinear triples score
    nothing. Hypotheses are scored in batches of at most :data:`RANSAC_BATCH_VALUES`
    distances.

    Returns:
        ``(unit normal, inlier mask)`` of the best hypothesis (the normal's sign is that of
        its triple's cross product), or ``(None, no inliers)`` when fewer than three points
        are given or every triple is collinear.
    """
    pts = np.asarray(points, dtype=np.float64)
    n_points = len(pts)
    best_normal, best = None, np.zeros(n_points, bool)
    if n_points < 3 or iterations < 1:
        return best_normal, best
    best_count = 0
    batch = max(1, min(iterations, RANSAC_BATCH_VALUES // n_points))
    for start in range(0, iterations, batch):
        triples = np.stack([rng.choice(n_points, 3, replace=False)
                            for _ in range(min(batch, iterations - start))])
        a, b, c = pts[triples[:, 0]], pts[triples[:, 1]], pts[triples[:, 2]]
        normals = np.cross(b - a, c - a)
        norms = np.linalg.norm(normals, axis=1)
        usable = norms >= DEGENERATE_NORM
        normals[usable] /= norms[usable, None]
        offsets = np.einsum("ij,ij->i", normals, a)
        counts = (np.abs(pts @ normals.T - offsets) < threshold).sum(axis=0)
        counts[~usable] = 0
        i = int(np.argmax(counts))
        if counts[i] > best_count:
            best_count, best_normal = int(counts[i]), normals[i].copy()
            best = np.abs(pts @ best_normal - offsets[i]) < threshold
    return best_normal, best


def plane_basis(normal: np.ndarray) -> np.ndarray:
    """Two orthonormal rows spanning the plane perpendicular to the unit ``normal``."""
    a = np.array([1.0, 0.0, 0.0]) if abs(normal[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(normal, a)
    e1 /= np.linalg.norm(e1)
    return np.stack([e1, np.cross(normal, e1)])


@dataclass(frozen=True)
class ContactPolygon:
    """The convex hull of contact points seen along a normal: half-planes ``a x <= b``.

    ``x`` is a point's 2-D coordinates ``basis @ p`` in the plane perpendicular to the normal.
    """

    basis: np.ndarray
    """2 x 3 orthonormal rows spanning the plane (:func:`plane_basis` of the normal)."""
    a: np.ndarray
    """K x 2 outward unit normals of the hull's edges."""
    b: np.ndarray
    """K offsets: ``a x <= b`` inside."""

    def margin(self, point: np.ndarray) -> float:
        """How far (m) the 3-D ``point``, projected along the normal, lies inside the polygon
        (its distance to the nearest edge line; negative outside)."""
        return float(-(self.a @ (self.basis @ point) - self.b).max())


def contact_polygon(points: np.ndarray, normal: np.ndarray) -> ContactPolygon | None:
    """The :class:`ContactPolygon` of N x 3 contact ``points`` seen along the unit ``normal``.

    None when fewer than 3 points or when they are degenerate (collinear in the plane).
    """
    from scipy.spatial import ConvexHull, QhullError

    basis = plane_basis(normal)
    flat = points @ basis.T
    if len(flat) < 3:
        return None
    try:
        hull = ConvexHull(flat)
    except QhullError:
        return None
    return ContactPolygon(basis, hull.equations[:, :2], -hull.equations[:, 2])


class TriangleMesh(Protocol):
    """What :class:`Raycaster` reads of a mesh (a ``trimesh.Trimesh`` has both)."""

    @property
    def vertices(self) -> np.ndarray: ...

    @property
    def faces(self) -> np.ndarray: ...


class Raycaster:
    """An open3d ``RaycastingScene`` over triangle meshes: ray casts and distance queries.

    Vertices go to open3d as float32 and faces as uint32; queries are float32 too and the
    answers come back as open3d gives them (float32 distances). Meshes are added in the
    order given, so geometry id k is mesh k.
    """

    def __init__(self, meshes: Iterable[TriangleMesh]) -> None:
        import open3d as o3d  # lazily, as every open3d user: docs/conventions.md, Imports

        self._tensor = o3d.core.Tensor
        self.scene = o3d.t.geometry.RaycastingScene()
        for mesh in meshes:
            self.scene.add_triangles(self._tensor(np.asarray(mesh.vertices, np.float32)),
                                     self._tensor(np.asarray(mesh.faces, np.uint32)))

    def first_hit(self, rays: np.ndarray) -> np.ndarray:
        """Distance along each ray (rows ``origin, direction``, N x 6) to the first surface, inf on a miss.

        The distance is in units of the direction's length.
        """
        return self.scene.cast_rays(self._tensor(np.asarray(rays, np.float32)))["t_hit"].numpy()

    def closest(self, points: np.ndarray) -> dict[str, np.ndarray]:
        """open3d's closest-point answer for N x 3 ``points``: ``points``, ``primitive_ids``,
        ``primitive_normals``, ... as arrays."""
        ans = self.scene.compute_closest_points(self._tensor(np.asarray(points, np.float32)))
        return {key: value.numpy() for key, value in ans.items()}

    def distance(self, points: np.ndarray) -> np.ndarray:
        """Unsigned distance of N x 3 ``points`` to the surface."""
        return self.scene.compute_distance(self._tensor(np.asarray(points, np.float32))).numpy()

    def signed_distance(self, points: np.ndarray) -> np.ndarray:
        """Signed distance of N x 3 ``points`` (positive outside a watertight surface)."""
        return self.scene.compute_signed_distance(self._tensor(np.asarray(points, np.float32))).numpy()

    def occupancy(self, points: np.ndarray, nsamples: int = 1) -> np.ndarray:
        """Share of ``nsamples`` rays per point voting inside (ray parity; watertight meshes)."""
        query = self._tensor(np.asarray(points, np.float32))
        return self.scene.compute_occupancy(query, nsamples=nsamples).numpy()
