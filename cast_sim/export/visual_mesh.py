"""Lighter visual meshes: weld duplicate vertices, then decimate within a bounded surface error.

:func:`simplify_visual_mesh` is a pure function (mesh in, mesh and measurements out, no
files). It welds vertices that are exact duplicates (same position and, on a mesh that
carries texture coordinates, same UV: a vertex on a UV seam stays split), then, on a mesh
without UVs, runs quadric edge-collapse decimation (Garland-Heckbert, Open3D) to the
fewest faces whose surface stays within ``tolerance`` of the original, measured
(symmetric, Hausdorff-like) on every vertex and on sampled surface points of both meshes.
A watertight input gives a watertight output. When no decimation meets the bounds the
welded mesh is returned, which is the original surface exactly.

A mesh with UVs is welded only: every collapse would have to move a seam vertex and its
charts with it. The textures cast-sim bakes are triangle-soup atlases (one chart per
face), so the export decimates before it bakes (:func:`cast_sim.export.bake_appearance`
lays its atlas on whatever faces it is given).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh

from cast_sim.errors import ExportError
from cast_sim.geometry import Raycaster

# ----------------------------------------------------------------------------- constants
MAX_DEVIATION = 5e-4
"""Largest distance (m) the simplified surface may stand from the original, either way.
Half a millimetre is below the reconstruction's own error (millimetres) and below half a
pixel for an object 0.7 m from a 580 px focal-length camera."""
MIN_FACES = 64
"""Never decimate below this many triangles (a closed object needs a few dozen to stay a
recognisable solid, and the search stops there)."""
DEVIATION_SAMPLES = 10000
"""Surface points sampled on each mesh (besides every vertex) to measure the deviation."""
SEARCH_STEPS = 5
"""Bisection steps over the target face count after the halving phase: the count is then
within 1/32 of the bracket of the fewest acceptable faces (each step costs a decimation and a
deviation measurement, some 50 ms on 4000 faces)."""
_SEED = 0  # sampling is seeded: the same mesh always simplifies the same way


@dataclass(frozen=True)
class SimplifiedMesh:
    """What :func:`simplify_visual_mesh` made.

    Attributes:
        mesh: The welded (and, when ``decimated``, simplified) mesh.
        faces_before: Triangles of the input.
        vertices_before: Vertices of the input.
        max_deviation: Measured largest surface distance (m) between ``mesh`` and the input
            (0.0 when only welded: the surface is the input's).
        decimated: Whether faces were removed.
    """

    mesh: trimesh.Trimesh
    faces_before: int
    vertices_before: int
    max_deviation: float
    decimated: bool


def _uv(mesh: trimesh.Trimesh) -> np.ndarray | None:
    uv = getattr(mesh.visual, "uv", None)
    if not isinstance(mesh.visual, trimesh.visual.TextureVisuals) or uv is None or len(uv) != len(mesh.vertices):
        return None
    return np.asarray(uv, float)


def weld(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    """``mesh`` with exactly duplicated vertices merged, degenerate and unused ones dropped.

    Two vertices merge when their positions are equal and, if the mesh carries per-vertex
    UVs, their UVs are equal too (a texture seam keeps its two vertices). Face order and
    winding are kept; the texture (image, material) is carried over.
    """
    vertices = np.asarray(mesh.vertices, float)
    faces = np.asarray(mesh.faces, np.int64)
    if len(faces) == 0:
        raise ExportError("cannot weld a mesh without faces")
    uv = _uv(mesh)
    key = vertices if uv is None else np.concatenate([vertices, uv], axis=1)
    _, first, inverse = np.unique(key, axis=0, return_index=True, return_inverse=True)
    inverse = inverse.reshape(-1)
    # Keep the first occurrence's order so a mesh without duplicates comes back unchanged.
    order = np.argsort(first)
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    new_faces = rank[inverse][faces]
    keep = (new_faces[:, 0] != new_faces[:, 1]) & (new_faces[:, 1] != new_faces[:, 2]) & (
        new_faces[:, 0] != new_faces[:, 2]
    )
    new_faces = new_faces[keep]
    kept = first[order]
    used = np.zeros(len(kept), bool)
    used[new_faces.ravel()] = True
    remap = np.cumsum(used) - 1
    new_faces = remap[new_faces]
    kept = kept[used]
    visual = None
    if uv is not None:
        material = getattr(mesh.visual, "material", None)
        visual = trimesh.visual.TextureVisuals(uv=uv[kept], material=material)
    return trimesh.Trimesh(vertices[kept], new_faces, visual=visual, process=False)


class _Surface:
    """A mesh with its distance query and its probe points (every vertex plus seeded samples)."""

    def __init__(self, mesh: trimesh.Trimesh, samples: int) -> None:
        self._raycaster = Raycaster([mesh])
        points, _ = trimesh.sample.sample_surface(mesh, samples, seed=_SEED)
        self.probes = np.concatenate([np.asarray(mesh.vertices, float), np.asarray(points, float)])

    def distance(self, points: np.ndarray) -> np.ndarray:
        return self._raycaster.distance(points).astype(float)


def _deviation(a: _Surface, b: _Surface) -> float:
    return float(max(b.distance(a.probes).max(), a.distance(b.probes).max()))


def surface_deviation(a: trimesh.Trimesh, b: trimesh.Trimesh, samples: int = DEVIATION_SAMPLES) -> float:
    """Largest distance (m) from either surface to the other, over every vertex and ``samples``
    seeded surface points of each mesh (a lower bound of the Hausdorff distance that meets it
    at the vertices, where decimation error peaks)."""
    return _deviation(_Surface(a, samples), _Surface(b, samples))


def _decimate(mesh: trimesh.Trimesh, target: int) -> trimesh.Trimesh:
    import open3d as o3d

    o3m = o3d.geometry.TriangleMesh(
        o3d.utility.Vector3dVector(np.asarray(mesh.vertices, float)),
        o3d.utility.Vector3iVector(np.asarray(mesh.faces, np.int32)),
    )
    out = o3m.simplify_quadric_decimation(target_number_of_triangles=int(target))
    out.remove_degenerate_triangles()
    out.remove_duplicated_triangles()
    out.remove_unreferenced_vertices()
    return trimesh.Trimesh(np.asarray(out.vertices), np.asarray(out.triangles), process=True)


def simplify_visual_mesh(
    mesh: trimesh.Trimesh,
    tolerance: float = MAX_DEVIATION,
    min_faces: int = MIN_FACES,
    samples: int = DEVIATION_SAMPLES,
) -> SimplifiedMesh:
    """Weld ``mesh`` and, when it has no UVs, decimate it to the fewest faces within ``tolerance``.

    Args:
        mesh: A triangle mesh (object frame, metres); not modified.
        tolerance: Largest allowed surface deviation, m (see :func:`surface_deviation`).
        min_faces: Lower bound of the face-count search.
        samples: Surface samples per mesh for the deviation measurement.

    Returns:
        The :class:`SimplifiedMesh`: the decimated mesh when one meets the tolerance (and is
        watertight when ``mesh`` was), else the welded mesh.

    Raises:
        ExportError: ``tolerance`` is not a positive finite number, or the mesh has no faces.
    """
    if not (np.isfinite(tolerance) and tolerance > 0):
        raise ExportError(f"visual mesh tolerance must be a positive number of metres, got {tolerance}")
    welded = weld(mesh)
    before = (len(mesh.faces), len(mesh.vertices))
    if _uv(welded) is not None or len(welded.faces) <= min_faces:
        return SimplifiedMesh(welded, *before, max_deviation=0.0, decimated=False)
    closed = welded.is_watertight
    original = _Surface(welded, samples)

    def attempt(target: int) -> tuple[trimesh.Trimesh, float] | None:
        candidate = _decimate(welded, target)
        if len(candidate.faces) == 0 or len(candidate.faces) >= len(welded.faces):
            return None
        if closed and not (candidate.is_watertight and candidate.is_volume):
            return None
        deviation = _deviation(original, _Surface(candidate, samples))
        return (candidate, deviation) if deviation <= tolerance else None

    # Halve the face count while the result stays within bounds, then bisect between the
    # last success (hi) and the first failure (lo).
    best: tuple[trimesh.Trimesh, float] | None = None
    hi, lo = len(welded.faces), min_faces
    target = hi // 2
    while target >= min_faces:
        result = attempt(target)
        if result is None:
            lo = target
            break
        best, hi = result, target
        target //= 2
    for _ in range(SEARCH_STEPS):
        mid = (lo + hi) // 2
        if mid <= lo or mid >= hi:
            break
        result = attempt(mid)
        if result is None:
            lo = mid
        else:
            best, hi = result, mid
    if best is None:
        return SimplifiedMesh(welded, *before, max_deviation=0.0, decimated=False)
    return SimplifiedMesh(best[0], *before, max_deviation=best[1], decimated=True)
