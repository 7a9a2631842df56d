"""Household shapes built from convex pieces, so their true collision geometry is exact.

Every builder returns a :class:`Shape` in its object frame (origin at the bottom
centre, z up). The pieces are the ground-truth collision geometry (MuJoCo collides
each one as the convex body it is); the visual mesh is their boolean union, except for
the meshes shipped by ``pybullet_data`` (:func:`organic`), whose own surface is the
visual and metric mesh and whose shipped convex decomposition collides.

:data:`HARD_UNITS` are the placement units of the cases reconstruction finds hard
(hidden supports, colour-similar stacks, containers with contents, tapered and curved
bodies, free-form meshes), each a holder and what it holds.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np
import trimesh

# ------------------------------------------------------------------------- tuned constants

HIDDEN_SUPPORT_MAX_RATIO = 1.2
"""A hidden support's footprint area is at most this times that of what stands on it."""
SIMILAR_HSV_STEP = (3.0, 10.0, 10.0)
"""Largest hue, saturation and value difference (OpenCV 0-180 / 0-255 scales) between
the two halves of a colour-similar stack: close enough that colour alone does not part them."""
ORGANIC_SIZE = (0.07, 0.13)
"""Range of the longest side of a shipped free-form mesh once scaled to the table, metres."""
ORGANIC_UP = {"duck": "y", "teddy": "y", "bunny": "y", "blob": "z"}
"""The axis of each shipped mesh that points up when it stands (its file's convention)."""
BLOB_COUNT = 1000
"""Free-form objects ``pybullet_data/random_urdfs/000`` to ``999``, each a union of convex hulls."""


@dataclass(frozen=True)
class Shape:
    """One object as a set of convex pieces.

    Attributes:
        label: What it is (``mug``, ``book``...).
        pieces: Convex meshes in the object frame; their union is the object.
        support_height: Height of the top surface another object can rest on, or None.
        support_radius: Radius of the free region on that surface (for a child's footprint).
        visual: The visual and metric mesh when it is not the union of the pieces (a shipped
            mesh whose convex decomposition only approximates it); rendered, never collided.
    """

    label: str
    pieces: tuple[trimesh.Trimesh, ...]
    support_height: float | None = None
    support_radius: float = 0.0
    visual: trimesh.Trimesh | None = None

    @property
    def footprint_radius(self) -> float:
        """Largest horizontal distance of any vertex from the object's z axis."""
        v = np.concatenate([p.vertices for p in self.pieces])
        return float(np.max(np.linalg.norm(v[:, :2], axis=1)))

    @property
    def height(self) -> float:
        return float(max(p.vertices[:, 2].max() for p in self.pieces))

    def union(self) -> trimesh.Trimesh:
        """The visual mesh: ``visual`` if given, else the watertight union of the pieces (manifold3d)."""
        if self.visual is not None:
            return self.visual.copy()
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
    return Shape("mug", _mug_pieces(r, h, wall, base, rng.uniform(0.025, 0.032)))


def _mug_pieces(r: float, h: float, wall: float, base: float, reach: float) -> tuple[trimesh.Trimesh, ...]:
    """Floor, wall and a C-shaped handle on +x (two arms and an upright, overlapping the wall)."""
    pieces = [_cylinder(r, 0.0, base + 0.001)]
    pieces += _ring(r - wall, r, r - wall, r, 0.0, h)
    t, w = 0.008, 0.012
    z_lo, z_hi = h * 0.2, h * 0.8
    x0 = r - wall / 2
    pieces.append(_box((reach + wall / 2, w, t), (x0 + (reach + wall / 2) / 2, 0, z_lo + t / 2)))
    pieces.append(_box((reach + wall / 2, w, t), (x0 + (reach + wall / 2) / 2, 0, z_hi - t / 2)))
    pieces.append(_box((t, w, z_hi - z_lo), (x0 + reach + wall / 2 - t / 2, 0, (z_lo + z_hi) / 2)))
    return tuple(pieces)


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


# ------------------------------------------------------------------------- hard cases


def footprint_area(shape: Shape) -> float:
    """Area of the convex outline of a shape on the table, in its object frame."""
    from shapely import MultiPoint

    return float(MultiPoint(np.concatenate([p.vertices for p in shape.pieces])[:, :2]).convex_hull.area)


def _open_box(label: str, e: tuple[float, float, float], wall: float, floor: float) -> Shape:
    """An open-top box (a crate, a tray): a floor and four walls that overlap at the corners."""
    x, y, h = e
    pieces = (
        _box((x, y, floor), (0, 0, floor / 2)),
        _box((wall, y, h), (-(x - wall) / 2, 0, h / 2)),
        _box((wall, y, h), ((x - wall) / 2, 0, h / 2)),
        _box((x, wall, h), (0, -(y - wall) / 2, h / 2)),
        _box((x, wall, h), (0, (y - wall) / 2, h / 2)),
    )
    return Shape(label, pieces, support_height=h, support_radius=min(x, y) / 2)


def crate(rng: np.random.Generator, outer: tuple[float, float] | None = None) -> Shape:
    """An open-top crate; ``outer`` fixes its footprint (another crate's, to stack on it)."""
    x, y = outer if outer is not None else (rng.uniform(0.12, 0.19), rng.uniform(0.09, 0.14))
    return _open_box("crate", (x, y, rng.uniform(0.05, 0.09)), rng.uniform(0.006, 0.009), 0.008)


def tray(rng: np.random.Generator) -> Shape:
    """A low open box whose floor holds a few objects; its support is the floor's top."""
    e = (rng.uniform(0.17, 0.24), rng.uniform(0.12, 0.16), rng.uniform(0.02, 0.03))
    floor = rng.uniform(0.006, 0.008)
    shape = _open_box("tray", e, 0.006, floor)
    return Shape("tray", shape.pieces, support_height=floor, support_radius=min(e[:2]) / 2 - 0.006)


def ball(rng: np.random.Generator, radius: float) -> Shape:
    sphere = trimesh.creation.icosphere(subdivisions=2, radius=radius)
    return Shape("ball", (_hull(sphere.vertices - [0.0, 0.0, sphere.vertices[:, 2].min()]),))


def _lathe(label: str, radii: np.ndarray, zs: np.ndarray, sections: int = 24) -> Shape:
    """A body of revolution as one frustum per profile segment (each convex), 1 mm overlapping."""
    pieces = [_frustum(radii[k], radii[k + 1], max(0.0, zs[k] - 0.001), zs[k + 1], sections)
              for k in range(len(zs) - 1)]
    return Shape(label, tuple(pieces))


def frustum(rng: np.random.Generator) -> Shape:
    """A solid truncated cone, narrowing upward (a lamp base) or widening (a pail upside down)."""
    r, h = rng.uniform(0.03, 0.05), rng.uniform(0.06, 0.12)
    ratio = rng.uniform(0.45, 0.75)
    r0, r1 = (r, r * ratio) if rng.random() < 0.5 else (r * ratio, r)
    return Shape("frustum", (_frustum(r0, r1, 0.0, h),))


def round_bottle(rng: np.random.Generator) -> Shape:
    """A bottle whose shoulder curves (a quarter ellipse) into its neck, with a lip."""
    r, body = rng.uniform(0.03, 0.042), rng.uniform(0.07, 0.12)
    neck_r, shoulder, neck = r * rng.uniform(0.3, 0.4), rng.uniform(0.035, 0.06), rng.uniform(0.02, 0.04)
    theta = np.linspace(0.0, np.pi / 2, 6)
    radii = np.concatenate([[r], neck_r + (r - neck_r) * np.cos(theta), [neck_r, neck_r + 0.002, neck_r + 0.002]])
    zs = np.concatenate([[0.0], body + shoulder * np.sin(theta), [body + shoulder + neck] * 1,
                         [body + shoulder + neck + 0.001, body + shoulder + neck + 0.005]])
    return _lathe("bottle", radii, zs)


def vase(rng: np.random.Generator) -> Shape:
    """A solid vase: a foot, a belly, a waisted neck and a flared lip (a smooth profile)."""
    h, foot = rng.uniform(0.11, 0.18), rng.uniform(0.025, 0.035)
    belly, waist, lip = foot * rng.uniform(1.3, 1.7), foot * rng.uniform(0.55, 0.8), foot * rng.uniform(0.8, 1.1)
    control_z = np.array([0.0, rng.uniform(0.3, 0.45), rng.uniform(0.75, 0.85), 1.0]) * h
    control_r = np.array([foot, belly, waist, lip])
    zs = np.linspace(0.0, h, 12)
    # A monotone cubic through the control points: smooth, and it never overshoots them.
    from scipy.interpolate import PchipInterpolator

    return _lathe("vase", PchipInterpolator(control_z, control_r)(zs), zs)


def tapered_cup(rng: np.random.Generator) -> Shape:
    """A hollow cup that widens upward (a paper cup), floor included."""
    r0, h, wall = rng.uniform(0.025, 0.032), rng.uniform(0.07, 0.1), 0.004
    r1 = r0 * rng.uniform(1.3, 1.5)
    pieces = [_cylinder(r0, 0.0, 0.006)]
    pieces += _ring(r0 - wall, r0, r1 - wall, r1, 0.0, h, segments=20)
    return Shape("cup", tuple(pieces), support_height=0.006, support_radius=r0 - wall)


def _pybullet_data() -> Path:
    import pybullet_data

    return Path(pybullet_data.getDataPath())


@lru_cache(maxsize=32)
def _shipped(name: str, index: int) -> tuple[trimesh.Trimesh | None, tuple[trimesh.Trimesh, ...]]:
    """A shipped mesh as it is in its file: (visual mesh or None for the pieces' union, convex pieces)."""
    root = _pybullet_data()

    def load(rel: str) -> trimesh.Trimesh:
        mesh = trimesh.load(root / rel, force="mesh")
        mesh.merge_vertices(merge_tex=True, merge_norm=True)  # texture seams split a closed surface
        return mesh

    if name == "duck":
        return load("duck.obj"), tuple(load("duck_vhacd.obj").split(only_watertight=False))
    if name == "teddy":
        return None, tuple(load("teddy2_VHACD_CHs.obj").split(only_watertight=False))
    if name == "bunny":
        # No decomposition ships with it: its convex hull collides, exact for where it rests on the table.
        mesh = load("bunny.obj")
        return mesh, (mesh.convex_hull,)
    return None, tuple(load(f"random_urdfs/{index:03d}/{index:03d}.obj").split(only_watertight=False))


def organic(name: str) -> Callable[[np.random.Generator], Shape]:
    """Builder of a free-form mesh shipped with pybullet_data, scaled to a tabletop size.

    ``blob`` draws one of the ``random_urdfs`` objects. The mesh is turned so its file's up
    axis points up, scaled so its longest side is drawn from :data:`ORGANIC_SIZE`, and
    put with its bottom centre at the origin; pieces and visual move together.
    """

    def build(rng: np.random.Generator) -> Shape:
        index = int(rng.integers(BLOB_COUNT)) if name == "blob" else 0
        visual, pieces = _shipped(name, index)
        m = np.eye(4)
        if ORGANIC_UP[name] == "y":
            m = trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0])  # file y -> world z
        moved = [p.copy().apply_transform(m) for p in pieces]
        mesh = visual.copy().apply_transform(m) if visual is not None else None
        lo, hi = _bounds(moved if mesh is None else [mesh, *moved])
        scale = rng.uniform(*ORGANIC_SIZE) / float(np.max(hi - lo))
        fit = trimesh.transformations.scale_matrix(scale)
        fit[:3, 3] = -scale * np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, lo[2]])
        moved = [_hull(p.apply_transform(fit).vertices) for p in moved]
        if mesh is None:
            mesh = trimesh.boolean.union(moved, engine="manifold") if len(moved) > 1 else moved[0].copy()
            mesh.merge_vertices()
        else:
            mesh.apply_transform(fit)
        return Shape(name, tuple(moved), visual=mesh)

    return build


def _bounds(meshes: list[trimesh.Trimesh]) -> tuple[np.ndarray, np.ndarray]:
    v = np.concatenate([m.vertices for m in meshes])
    return v.min(0), v.max(0)


@dataclass(frozen=True)
class Held:
    """What a hard unit's holder holds, placed in the holder's frame."""

    shape: Shape
    """The held object."""
    xy: tuple[float, float] = (0.0, 0.0)
    """Offset of its axis from the holder's, metres."""
    yaw: float | None = None
    """Its yaw relative to the holder's, radians; None draws it freely."""


HardBuild = Callable[[np.random.Generator], tuple[Shape, tuple[Held, ...]]]


@dataclass(frozen=True)
class HardUnit:
    """A placement unit of a hard case: a holder and what it holds."""

    failure_class: str
    """Which of :data:`FAILURE_CLASSES` it exercises."""
    build: HardBuild
    """Builds the holder and what it holds from a generator."""
    objects: int = 1
    """How many objects it adds to a scene."""
    detail: str = "stack"
    """How the holder holds the rest: ``"stack"`` (on its top) or ``"contained"`` (on its inner floor)."""
    similar_colour: bool = False
    """What it holds takes nearly the holder's colour (:data:`SIMILAR_HSV_STEP`)."""


def _jitter(rng: np.random.Generator, degrees: float) -> float:
    return float(np.radians(rng.uniform(-degrees, degrees)))


def _book_under_box(rng: np.random.Generator) -> tuple[Shape, tuple[Held, ...]]:
    """A book with a box of about its footprint on it: the book shows only as a band below the box."""
    x, y, t = rng.uniform(0.12, 0.2), rng.uniform(0.09, 0.14), rng.uniform(0.02, 0.04)
    support = Shape("book", (_box((x, y, t), (0, 0, t / 2)),), support_height=t, support_radius=min(x, y) / 2)
    e = (x * rng.uniform(0.93, 1.02), y * rng.uniform(0.93, 1.02), rng.uniform(0.05, 0.1))
    top = Shape("box", (_box(e, (0, 0, e[2] / 2)),), support_height=e[2], support_radius=min(e[:2]) / 2)
    return support, (Held(top, tuple(rng.uniform(-0.003, 0.003, 2)), _jitter(rng, 4.0)),)


def _book_under_mug(rng: np.random.Generator) -> tuple[Shape, tuple[Held, ...]]:
    """A small book just larger than the mug on it, the handle along the book's length."""
    r, h, wall = rng.uniform(0.035, 0.045), rng.uniform(0.08, 0.11), rng.uniform(0.005, 0.007)
    reach = rng.uniform(0.025, 0.032)
    cup = Shape("mug", _mug_pieces(r, h, wall, rng.uniform(0.008, 0.012), reach))
    x, y, t = (2 * r + reach) * rng.uniform(0.95, 1.05), 2 * r * rng.uniform(1.0, 1.12), rng.uniform(0.015, 0.03)
    shrink = min(1.0, np.sqrt(HIDDEN_SUPPORT_MAX_RATIO * footprint_area(cup) / (x * y)))
    x, y = x * shrink, y * shrink
    support = Shape("book", (_box((x, y, t), (0, 0, t / 2)),), support_height=t, support_radius=min(x, y) / 2)
    return support, (Held(cup, (-reach / 2, 0.0), _jitter(rng, 6.0)),)


def _crate_on_crate(rng: np.random.Generator) -> tuple[Shape, tuple[Held, ...]]:
    """A crate on a crate of the same footprint, resting on its rim, aligned within a few degrees."""
    low = crate(rng)
    v = low.pieces[0].vertices
    outer = (float(np.ptp(v[:, 0])) * rng.uniform(0.99, 1.04), float(np.ptp(v[:, 1])) * rng.uniform(0.99, 1.04))
    return low, (Held(crate(rng, outer), (0.0, 0.0), _jitter(rng, 2.0)),)


def _box_on_box(rng: np.random.Generator) -> tuple[Shape, tuple[Held, ...]]:
    low = box(rng)
    return low, (Held(small_box(rng, low.support_radius)),)


def _ball_in_mug(rng: np.random.Generator) -> tuple[Shape, tuple[Held, ...]]:
    """A low mug with a ball on its floor that rises above the rim, so the camera sees both."""
    r, h, wall, base = rng.uniform(0.042, 0.048), rng.uniform(0.05, 0.06), rng.uniform(0.005, 0.007), 0.01
    cup = Shape("mug", _mug_pieces(r, h, wall, base, rng.uniform(0.025, 0.032)),
                support_height=base + 0.001, support_radius=r - wall)
    radius = min(0.92 * (r - wall), max((r - wall) * rng.uniform(0.78, 0.9), (h - base) / 2 + 0.006))
    return cup, (Held(ball(rng, radius)),)


def _objects_in_tray(rng: np.random.Generator) -> tuple[Shape, tuple[Held, ...]]:
    """A tray with two objects side by side on its floor (a small box, a short can or a fruit)."""
    holder = tray(rng)
    v = np.concatenate([p.vertices for p in holder.pieces])
    half_x, inner_y = float(v[:, 0].max()) - 0.006, 2 * holder.support_radius
    slot = min(half_x, inner_y)  # each content gets half the inner length
    held = []
    for k, kind in enumerate(rng.choice(["box", "can", "fruit"], 2)):
        if kind == "box":
            e = (slot * rng.uniform(0.55, 0.8), slot * rng.uniform(0.5, 0.75), rng.uniform(0.03, 0.06))
            content = Shape("box", (_box(e, (0, 0, e[2] / 2)),))
        elif kind == "can":
            rc, hc = min(rng.uniform(0.025, 0.032), 0.4 * slot), rng.uniform(0.06, 0.1)
            content = Shape("can", (_cylinder(rc, 0.0, hc),))
        else:
            content = fruit(rng)
        held.append(Held(content, ((k - 0.5) * half_x, 0.0), _jitter(rng, 20.0)))
    return holder, tuple(held)


def _single(build: Callable[[np.random.Generator], Shape]) -> HardBuild:
    return lambda rng: (build(rng), ())


FAILURE_CLASSES = ("hidden_support", "similar_colour", "container", "tapered", "organic")
"""The hard cases of reconstruction that :data:`HARD_UNITS` exercise."""

HARD_UNITS: dict[str, HardUnit] = {
    "book_under_box": HardUnit("hidden_support", _book_under_box, 2),
    "book_under_mug": HardUnit("hidden_support", _book_under_mug, 2),
    "crate_under_crate": HardUnit("hidden_support", _crate_on_crate, 2),
    "similar_box_on_box": HardUnit("similar_colour", _box_on_box, 2, similar_colour=True),
    "similar_crate_on_crate": HardUnit("similar_colour", _crate_on_crate, 2, similar_colour=True),
    "ball_in_mug": HardUnit("container", _ball_in_mug, 2, "contained"),
    "objects_in_tray": HardUnit("container", _objects_in_tray, 3, "contained"),
    "cone": HardUnit("tapered", _single(cone)),
    "frustum": HardUnit("tapered", _single(frustum)),
    "round_bottle": HardUnit("tapered", _single(round_bottle)),
    "vase": HardUnit("tapered", _single(vase)),
    "tapered_cup": HardUnit("tapered", _single(tapered_cup)),
    "duck": HardUnit("organic", _single(organic("duck"))),
    "teddy": HardUnit("organic", _single(organic("teddy"))),
    "bunny": HardUnit("organic", _single(organic("bunny"))),
    "blob": HardUnit("organic", _single(organic("blob"))),
}
"""Units of the hard cases, by name: hidden supports (footprint at most
:data:`HIDDEN_SUPPORT_MAX_RATIO` that of what stands on them), colour-similar stacks,
containers with contents, tapered and curved bodies, free-form shipped meshes."""
