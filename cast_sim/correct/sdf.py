"""Signed distance to watertight meshes, differentiable for torch.

Choice: exact queries with open3d's ``RaycastingScene`` (:class:`cast_sim.geometry.Raycaster`) (closest point on the
surface + ray-parity occupancy) wrapped in a custom :class:`torch.autograd.Function`,
rather than a precomputed grid. The shapes corrected here have thin walls (a mug's
6 mm wall, a plate's rim) and the targets are millimetric (< 1 mm penetration,
< 2 mm gap): a grid fine enough for that costs ~10^6-10^7 voxels per object to
build, while a BVH is built in milliseconds and answers the few thousand queries
per iteration exactly. The gradient of an exact SDF is the unit vector from the
closest surface point to the query, times the sign; on the surface itself (where
that vector vanishes) the closest face's normal is used.

An object is the union of its convex collision parts when it has them (that is
what the simulators collide), else its visual mesh; the SDF of a union is the
minimum over the parts.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
import trimesh

from cast_sim.geometry import Raycaster
from cast_sim.scene import SceneObject

# ----------------------------------------------------------------------------- tuned constants

_ON_SURFACE = 1e-7
"""Below this distance (m) the query is on the surface and the face normal is the gradient."""

EDGE_SPACING = 0.002
"""Spacing (m) of the points laid along the collision parts' edges (see ``ObjectShape.edge_points``)."""

SHARP_EDGE_DEG = 1.0
"""Edges between faces meeting at less than this angle (the triangles of one hull face) are
no edges of the solid: no edge points are laid along them."""

OCCUPANCY_RAYS = 3
"""Rays of the parity vote telling inside from outside a non-convex mesh (odd: no ties)."""

BURIED_TOL = 1e-5
"""A surface sample of one part deeper than this (m) inside another is not on the union's surface."""

PART_BOX_PAD = 1e-9
"""Padding (m) of each convex part's bounding box in the inside test."""


class MeshSDF:
    """Signed distance (negative inside) to a union of watertight meshes in one frame.

    With ``convex=True`` (collision parts) one BVH over all parts gives the closest
    surface point outside, and the parts' face planes give the exact inside
    distance (for a convex polytope it is the largest face-plane value), so a
    query costs one closest-point call however many parts there are. Otherwise
    each mesh gets its own BVH and the sign comes from a ray-parity vote.

    Args:
        parts: Watertight triangle meshes; the represented solid is their union.
        convex: The parts are convex (true for decomposed collision parts).
    """

    def __init__(self, parts: Sequence[trimesh.Trimesh], convex: bool = False) -> None:
        if not parts:
            raise ValueError("MeshSDF needs at least one mesh")
        self.convex = convex
        groups = [list(parts)] if convex else [[p] for p in parts]
        self._scenes: list[Raycaster] = []
        self._normals: list[np.ndarray] = []
        for group in groups:
            merged = trimesh.util.concatenate(group) if len(group) > 1 else group[0]
            self._scenes.append(Raycaster([merged]))
            self._normals.append(np.asarray(merged.face_normals, dtype=np.float64))
        if convex:
            self._plane_n = np.concatenate([p.face_normals for p in parts]).astype(np.float64)
            self._plane_d = np.concatenate(
                [np.einsum("ij,ij->i", p.face_normals, p.triangles[:, 0]) for p in parts]
            )
            counts = np.array([len(p.faces) for p in parts])
            self._part_faces = list(zip(np.concatenate([[0], np.cumsum(counts)[:-1]]), np.cumsum(counts)))
            # Outside a part's bounding box a point is outside the part: only the parts
            # whose box holds it are tested (a bowl has 64 parts of up to 124 faces).
            self._part_lo = np.array([p.vertices.min(0) for p in parts]) - PART_BOX_PAD
            self._part_hi = np.array([p.vertices.max(0) for p in parts]) + PART_BOX_PAD
            self._lo, self._hi = self._part_lo.min(0), self._part_hi.max(0)

    def ray_distance(self, origins: np.ndarray, direction: np.ndarray) -> np.ndarray:
        """How far each ray from ``origins`` along the unit ``direction`` travels to the surface (inf: never)."""
        return self.first_hit(origins, np.broadcast_to(direction, origins.shape))

    def query(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Signed distances and their gradients (outward unit normals) at ``points``.

        Args:
            points: N x 3 query points in the meshes' frame.

        Returns:
            ``(distance, gradient)``: N signed distances (m, negative inside) and the
            N x 3 gradient of the distance with respect to the points.
        """
        p = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 3)
        best_d = np.full(len(p), np.inf)
        best_g = np.zeros((len(p), 3))
        for scene, normals in zip(self._scenes, self._normals):
            closest = scene.closest(p)
            c = closest["points"].astype(np.float64)
            prim = closest["primitive_ids"].astype(np.int64)
            diff = p - c
            dist = np.linalg.norm(diff, axis=1)
            if self.convex:
                inside = np.zeros(len(p), dtype=bool)
            else:
                # Odd ray counts make the parity vote robust to rays grazing edges.
                inside = scene.occupancy(p, nsamples=OCCUPANCY_RAYS) > 0.5
            sign = np.where(inside, -1.0, 1.0)
            d = sign * dist
            g = np.where(
                (dist < _ON_SURFACE)[:, None],
                normals[prim],
                sign[:, None] * diff / np.maximum(dist, _ON_SURFACE)[:, None],
            )
            better = d < best_d
            best_d = np.where(better, d, best_d)
            best_g = np.where(better[:, None], g, best_g)
        if self.convex:
            # Only points inside the parts' bounding box can be inside a part.
            cand = np.nonzero(np.all((p >= self._lo) & (p <= self._hi), axis=1))[0]
            if len(cand):
                q = p[cand]
                inner = np.zeros(len(cand))  # the deepest part's largest face-plane value
                face = np.full(len(cand), -1)
                for (start, end), lo, hi in zip(self._part_faces, self._part_lo, self._part_hi):
                    sel = np.nonzero(np.all((q >= lo) & (q <= hi), axis=1))[0]
                    if not len(sel):
                        continue
                    values = q[sel] @ self._plane_n[start:end].T - self._plane_d[start:end]
                    deepest = values.max(axis=1)
                    better = deepest < inner[sel]
                    rows = sel[better]
                    inner[rows] = deepest[better]
                    # The gradient is the nearest face of the part the point is deepest in.
                    face[rows] = start + np.argmax(values[better], axis=1)
                inside = face >= 0
                if inside.any():
                    rows = cand[inside]
                    best_d[rows] = inner[inside]
                    best_g[rows] = self._plane_n[face[inside]]
        return best_d, best_g

    def first_hit(self, origins: np.ndarray, directions: np.ndarray) -> np.ndarray:
        """Distance along each ray to the first surface it meets (``inf`` when it misses).

        Args:
            origins: N x 3 ray origins in the meshes' frame.
            directions: N x 3 unit ray directions in the meshes' frame.
        """
        rays = np.concatenate([origins, directions], axis=1).astype(np.float32)
        hit = np.full(len(origins), np.inf)
        for scene in self._scenes:
            hit = np.minimum(hit, scene.first_hit(rays).astype(np.float64))
        return hit

    def distance(self, points: torch.Tensor) -> torch.Tensor:
        """Differentiable signed distance of N x 3 torch points (any float dtype)."""
        return _SignedDistance.apply(points, self)


class _SignedDistance(torch.autograd.Function):
    @staticmethod
    def forward(ctx, points: torch.Tensor, sdf: MeshSDF) -> torch.Tensor:  # type: ignore[override]
        d, g = sdf.query(points.detach().cpu().numpy())
        ctx.save_for_backward(torch.as_tensor(g, dtype=points.dtype, device=points.device))
        return torch.as_tensor(d, dtype=points.dtype, device=points.device)

    @staticmethod
    def backward(ctx, grad_out: torch.Tensor) -> tuple[torch.Tensor, None]:  # type: ignore[override]
        (g,) = ctx.saved_tensors
        return grad_out[:, None] * g, None


@dataclass(frozen=True)
class ObjectShape:
    """What correction needs of one object, all in the object frame.

    Attributes:
        name: The object's name.
        sdf: Signed distance to the collision parts' union (or the visual mesh).
        points: Surface samples plus the convex-hull vertices (where the deepest
            penetration into a flat surface always lies).
        normals: Outward unit normal at each point (hull vertices: the hull's vertex normal).
        hull: Convex hull of the geometry (what the object rests on when on a flat support).
        com: Centre of mass.
        radius: Largest distance of a sample from the centre of mass (scales rotations to metres).
        source: ``collision`` or ``visual``: which geometry was used.
        edge_points: Points every ``EDGE_SPACING`` along the sharp edges of the collision
            parts (or of the visual mesh without parts), and their vertices. Two polytopes
            crossing edge to edge (a box's corner through a book's side, both flat on the
            table) overlap where no vertex is and few surface samples fall; an edge point
            always lies in the overlap, so the deepest penetration is measured on these.
    """

    name: str
    sdf: MeshSDF
    points: np.ndarray
    normals: np.ndarray
    hull: trimesh.Trimesh
    com: np.ndarray
    radius: float
    source: str
    edge_points: np.ndarray


def object_shape(obj: SceneObject, samples: int, seed: int = 0) -> ObjectShape:
    """Build the :class:`ObjectShape` of ``obj`` (collision parts when present, else the mesh).

    Args:
        obj: The object.
        samples: How many surface points to sample (area-weighted, seeded).
        seed: Seed of the surface sampling.
    """
    parts = tuple(obj.collision) if obj.collision else (obj.mesh,)
    convex = bool(obj.collision)
    sdf = MeshSDF(parts, convex=convex)
    rng = np.random.default_rng(seed)
    areas = np.array([p.area for p in parts])
    counts = np.maximum(1, np.round(samples * areas / max(areas.sum(), 1e-12))).astype(int)
    surface, normals = [], []
    for p, k in zip(parts, counts):
        pts, faces = trimesh.sample.sample_surface(p, int(k), seed=rng)
        surface.append(pts)
        normals.append(p.face_normals[faces])
    surface, normals = np.concatenate(surface), np.concatenate(normals)
    if len(parts) > 1:
        # Points of one part buried inside another are not on the union's surface.
        d, _ = sdf.query(surface)
        keep = d > -BURIED_TOL
        surface, normals = surface[keep], normals[keep]
    hull = trimesh.util.concatenate(parts).convex_hull if len(parts) > 1 else parts[0].convex_hull
    points = np.concatenate([surface, np.asarray(hull.vertices)])
    normals = np.concatenate([normals, np.asarray(hull.vertex_normals)])
    if obj.center_of_mass is not None:
        com = np.asarray(obj.center_of_mass, dtype=float)
    else:
        vols = np.array([abs(p.volume) if p.is_watertight else 0.0 for p in parts])
        if vols.sum() > 0:
            centres = np.array([p.center_mass if v > 0 else np.zeros(3) for p, v in zip(parts, vols)])
            com = (vols[:, None] * centres).sum(0) / vols.sum()
        else:
            com = np.asarray(hull.centroid, dtype=float)
    radius = float(np.linalg.norm(points - com, axis=1).max())
    edges = np.concatenate([_edge_points(p, EDGE_SPACING) for p in parts])
    return ObjectShape(
        name=obj.name, sdf=sdf, points=points, normals=normals, hull=hull, com=com, radius=radius,
        source="collision" if convex else "visual", edge_points=edges,
    )


def _edge_points(mesh: trimesh.Trimesh, spacing: float) -> np.ndarray:
    """The vertices of ``mesh`` and points at most ``spacing`` apart along its sharp edges."""
    v = np.asarray(mesh.vertices, dtype=float)
    # Edges between coplanar triangles of a hull face are no edges of the solid.
    e = mesh.face_adjacency_edges[mesh.face_adjacency_angles > np.radians(SHARP_EDGE_DEG)]
    a, b = v[e[:, 0]], v[e[:, 1]]
    pieces = np.maximum(np.ceil(np.linalg.norm(b - a, axis=1) / spacing).astype(int), 1)
    inner = pieces - 1  # points strictly between the two ends of each edge
    seg = np.repeat(np.arange(len(e)), inner)
    k = np.arange(int(inner.sum())) - np.repeat(np.cumsum(inner) - inner, inner) + 1  # 1 .. inner per edge
    t = k / pieces[seg]
    return np.concatenate([v, a[seg] + t[:, None] * (b[seg] - a[seg])])
