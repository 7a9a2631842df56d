"""Household shapes built from convex pieces, so their true collision geometry is exact.

Every builder returns a :class:`Shape` in its object frame (origin at the bottom
centre, z up). The pieces are the ground-truth collision geometry (MuJoCo collides
each one as the convex body it is); the visual mesh is their boolean union.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import trimesh


@dataclass(frozen=True)
class Shape:
    """One object as a set of convex pieces.

    Attributes:
        label: What it is (``mug``, ``book``...).
        pieces: Convex meshes in the object frame; their union is the object.
        support_height: Height of the top surface another object can rest on, or None.
        support_radius: Radius of the free region on that surface (for a child's footprint).
    """

    label: str
    pieces: tuple[trimesh.Trimesh, ...]
    support_height: float | None = None
    support_radius: float = 0.0

    @property
    def footprint_radius(self) -> float:
        """Largest horizontal distance of any vertex from the object's z axis."""
        v = np.concatenate([p.vertices for p in self.pieces])
        return float(np.max(np.linalg.norm(v[:, :2], axis=1)))

    @property
    def height(self) -> float:
        return float(max(p.vertices[:, 2].max() for p in self.pieces))

    def union(self) -> trimesh.Trimesh:
        """The visual mesh: the watertight union of the pieces (manifold3d)."""
        if len(self.pieces) == 1:
            return self.pieces[0].copy()
        mesh = trimesh.boolean.union(list(self.pieces), engine="manifold")
        mesh.merge_vertices()
        return mesh


def _hull(points: np.ndarray) -> trimesh.Trimesh:
    return trimesh.convex.convex_hull(np.asarray(points, float))


def _box(extents: tuple[float, float, float], centre: tuple[float, float, float]) -> trimesh.Trimesh:
    return trimesh.creation.box(extents=extents, transform=trimesh.transformations.translation_matrix(centre))


def _cylinder(radius: float, z0: float, z1: float, sections: int = 24) -> trimesh.Trimesh:
    return _frustum(radius, radius, z0, z1, sections)


def _frustum(r0: float, r1: float, z0: float, z1: float, sections: int = 24) -> trimesh.Trimesh:
    a = np.linspace(0.0, 2 * np.pi, sections, endpoint=False)
    ring = np.stack([np.cos(a), np.sin(a)], axis=1)
    bottom = np.column_stack([ring * r0, np.full(sections, z0)])
    top = np.column_stack([ring * max(r1, 1e-4), np.full(sections, z1)])
    return _hull(np.concatenate([bottom, top]))


def _ring(r_in0: float, r_out0: float, r_in1: float, r_out1: float, z0: float, z1: float,
          segments: int = 16) -> list[trimesh.Trimesh]:
    """A (possibly flared) tube wall as convex annular sectors that overlap slightly.

    The overlap keeps the boolean union free of coplanar slivers; each sector's hull
    fills its inner chord, which is part of the true shape by definition.
    """
    pieces = []
    step = 2 * np.pi / segments
    for k in range(segments):
        a = np.linspace(k * step - 0.04 * step, (k + 1) * step + 0.04 * step, 3)
        c, s = np.cos(a), np.sin(a)
        pts = []
        for r, z in ((r_in0, z0), (r_out0, z0), (r_in1, z1), (r_out1, z1)):
            pts.append(np.column_stack([r * c, r * s, np.full(3, z)]))
        pieces.append(_hull(np.concatenate(pts)))
    return pieces


def box(rng: np.random.Generator) -> Shape:
    e = (rng.uniform(0.05, 0.12), rng.uniform(0.05, 0.10), rng.uniform(0.04, 0.12))
    return Shape("box", (_box(e, (0, 0, e[2] / 2)),), support_height=e[2], support_radius=min(e[:2]) / 2)


def book(rng: np.random.Generator) -> Shape:
    e = (rng.uniform(0.14, 0.21), rng.uniform(0.10, 0.15), rng.uniform(0.02, 0.045))
    return Shape("book", (_box(e, (0, 0, e[2] / 2)),), support_height=e[2], support_radius=min(e[:2]) / 2)


def can(rng: np.random.Generator) -> Shape:
    r, h = rng.uniform(0.028, 0.04), rng.uniform(0.08, 0.13)
    return Shape("can", (_cylinder(r, 0.0, h),), support_height=h, support_radius=r)


def bottle(rng: np.random.Generator) -> Shape:
    r, h = rng.uniform(0.03, 0.042), rng.uniform(0.10, 0.15)
    neck_r, shoulder = r * rng.uniform(0.3, 0.4), rng.uniform(0.03, 0.05)
    neck = rng.uniform(0.025, 0.04)
    pieces = (
        _cylinder(r, 0.0, h),
        _frustum(r, neck_r, h - 0.002, h + shoulder),
        _cylinder(neck_r, h + shoulder - 0.002, h + shoulder + neck, 16),
    )
    return Shape("bottle", pieces)


def mug(rng: np.random.Generator) -> Shape:
    r, h, wall = rng.uniform(0.035, 0.045), rng.uniform(0.08, 0.11), rng.uniform(0.005, 0.007)
    base = rng.uniform(0.008, 0.012)
    pieces = [_cylinder(r, 0.0, base + 0.001)]
    pieces += _ring(r - wall, r, r - wall, r, 0.0, h)
    # A C-shaped handle on +x: two arms and an upright, overlapping the wall.
    reach, t, w = rng.uniform(0.025, 0.032), 0.008, 0.012
    z_lo, z_hi = h * 0.2, h * 0.8
    x0 = r - wall / 2
    pieces.append(_box((reach + wall / 2, w, t), (x0 + (reach + wall / 2) / 2, 0, z_lo + t / 2)))
    pieces.append(_box((reach + wall / 2, w, t), (x0 + (reach + wall / 2) / 2, 0, z_hi - t / 2)))
    pieces.append(_box((t, w, z_hi - z_lo), (x0 + reach + wall / 2 - t / 2, 0, (z_lo + z_hi) / 2)))
    return Shape("mug", tuple(pieces))


def bowl(rng: np.random.Generator) -> Shape:
    r_foot, r_top, h = rng.uniform(0.03, 0.04), rng.uniform(0.065, 0.085), rng.uniform(0.045, 0.065)
    wall, base = 0.006, 0.008
    pieces = [_cylinder(r_foot + 0.002, 0.0, base)]
    pieces += _ring(r_foot - wall, r_foot, r_top - wall, r_top, 0.0, h, segments=20)
    return Shape("bowl", tuple(pieces), support_height=base, support_radius=r_foot - wall)


def plate(rng: np.random.Generator) -> Shape:
    r, base = rng.uniform(0.085, 0.11), rng.uniform(0.008, 0.011)
    rim_h, wall = rng.uniform(0.01, 0.016), 0.006
    pieces = [_cylinder(r - wall * 2, 0.0, base, 32)]
    pieces += _ring(r - wall * 3, r - wall * 2, r - wall, r, 0.0, base + rim_h, segments=20)
    return Shape("plate", tuple(pieces), support_height=base, support_radius=r - 3 * wall)


def cone(rng: np.random.Generator) -> Shape:
    r, h = rng.uniform(0.035, 0.05), rng.uniform(0.07, 0.11)
    return Shape("cone", (_frustum(r, 0.004, 0.0, h),))


def bracket(rng: np.random.Generator) -> Shape:
    length, width, t = rng.uniform(0.07, 0.11), rng.uniform(0.04, 0.06), rng.uniform(0.008, 0.012)
    up = rng.uniform(0.05, 0.08)
    # Centred so the origin is the bottom centre of the bounding box.
    pieces = (
        _box((length, width, t), (0, 0, t / 2)),
        _box((t, width, up), (-length / 2 + t / 2, 0, up / 2)),
    )
    return Shape("bracket", pieces)


def fruit(rng: np.random.Generator) -> Shape:
    """A round fruit (an orange, an apple): a slightly squashed ellipsoid."""
    r = rng.uniform(0.022, 0.032)
    sphere = trimesh.creation.icosphere(subdivisions=2)
    v = sphere.vertices * np.array([r, r * rng.uniform(0.92, 1.0), r * rng.uniform(0.85, 1.0)])
    v[:, 2] -= v[:, 2].min()
    return Shape("fruit", (_hull(v),))


def block(rng: np.random.Generator) -> Shape:
    """A box tall enough for a book to lean on."""
    e = (rng.uniform(0.06, 0.10), rng.uniform(0.08, 0.14), rng.uniform(0.09, 0.14))
    return Shape("box", (_box(e, (0, 0, e[2] / 2)),), support_height=e[2], support_radius=min(e[:2]) / 2)


SINGLES: dict[str, Callable[[np.random.Generator], Shape]] = {
    "box": box, "book": book, "can": can, "bottle": bottle, "mug": mug,
    "bowl": bowl, "plate": plate, "cone": cone, "bracket": bracket,
}  # fmt: skip
"""Builders of single objects, by label."""

STACKS: dict[str, tuple[str, str]] = {
    "mug_on_plate": ("plate", "mug"),
    "can_on_book": ("book", "can"),
    "box_on_box": ("box", "box"),
}
"""Stacks: (bottom, top) builder names."""

CONTAINED: dict[str, tuple[str, Callable[[np.random.Generator], Shape]]] = {
    "fruit_in_bowl": ("bowl", fruit),
}
"""Objects inside another, resting on its inner floor: (container builder name, content builder)."""

LEANS: dict[str, tuple[Callable[[np.random.Generator], Shape], str]] = {
    "book_against_box": (block, "book"),
}
"""Objects leaning against another: (what it leans on, builder name of what leans)."""


def small_box(rng: np.random.Generator, max_half: float) -> Shape:
    """A box that fits on a surface of half-size ``max_half``."""
    e = (rng.uniform(0.6, 0.9) * 2 * max_half, rng.uniform(0.5, 0.85) * 2 * max_half, rng.uniform(0.03, 0.07))
    return Shape("box", (_box(e, (0, 0, e[2] / 2)),), support_height=e[2], support_radius=min(e[:2]) / 2)
