"""The scene relation graph: who supports whom, who touches whom.

Inferred from the reconstructed geometry (the collision parts when export's
decomposition has run, else the visual meshes) at ``world_from_object``, or
read from a user file; a VLM backend adds its own through :func:`merge_relations`.
The fine relations (docs/method.md) map to :class:`~cast_sim.scene.Relation` kinds:
stack, lean, hang, clamped and contained are ``support`` (directed, parent
static); edge/point is ``contact``; edges in both directions fold into one
``contact``.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cast_sim.correct.options import RelationOptions
from cast_sim.correct.sdf import ObjectShape, object_shape
from cast_sim.diagnostics import Diagnostics
from cast_sim.errors import InputError
from cast_sim.jsonfile import JsonProblem, read_json
from cast_sim.scene import PLANE, RELATION_DETAILS, RELATION_KINDS, Relation, Scene

log = logging.getLogger(__name__)

# ----------------------------------------------------------------------------- tuned constants

SAME_HEIGHT = 1e-3
"""Two objects each holding the other whose lowest points differ by less than this (m) stand
at the same height: the clearer of their contact normals decides which is the parent."""

HELD_PLANE_DIVISOR = 4.0
"""An object a stack or container already holds from below rests on the plane too only when
it comes within ``contact_tol`` / this of it."""

BELOW_TOL = 1e-6
"""A surface whose top is no more than this (m) above an object's lowest point is under it."""


def plane_normal(scene: Scene) -> np.ndarray:
    """The support plane's unit normal (up)."""
    n = np.asarray(scene.support_plane.normal, dtype=float)
    return n / np.linalg.norm(n)


def world_points(shape: ObjectShape, world_from_object: np.ndarray) -> np.ndarray:
    """The shape's sample points in the world frame."""
    return shape.points @ world_from_object[:3, :3].T + world_from_object[:3, 3]


def pair_distances(
    target: ObjectShape, world_from_target: np.ndarray, query: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Signed distances of world points to ``target`` and the world-frame gradients."""
    r, t = world_from_target[:3, :3], world_from_target[:3, 3]
    d, g = target.sdf.query((query - t) @ r)
    return d, g @ r.T


def penetration(
    a: ObjectShape, world_from_a: np.ndarray, b: ObjectShape, world_from_b: np.ndarray
) -> tuple[float, np.ndarray]:
    """How deep ``a`` and ``b`` interpenetrate, and which way ``a`` should move out.

    Measured on both shapes' surface samples and edge points (only those inside the
    other's bounding box are queried), as the deepest point of either inside the other.

    Returns:
        ``(depth, direction)``: depth in metres (0 when apart) and the world unit vector
        along which moving ``a`` (or ``b`` the other way) separates them, from the
        other's outward normals at the penetrating points, weighted by depth (zero when
        apart).
    """
    depth, push = 0.0, np.zeros(3)
    for sign, (s, pose, t, target_pose) in ((1.0, (a, world_from_a, b, world_from_b)),
                                             (-1.0, (b, world_from_b, a, world_from_a))):
        pts = world_points_all(s, pose)
        lo, hi = world_bounds(t, target_pose)
        pts = pts[np.all((pts >= lo) & (pts <= hi), axis=1)]
        if not len(pts):
            continue
        d, g = pair_distances(t, target_pose, pts)
        inside = d < 0
        if inside.any():
            depth = max(depth, float(-d.min()))
            push += sign * (g[inside] * -d[inside, None]).sum(0)
    norm = float(np.linalg.norm(push))
    return depth, (push / norm if norm > 0 else push)


def world_points_all(shape: ObjectShape, world_from_object: np.ndarray) -> np.ndarray:
    """The shape's surface samples and edge points in the world frame."""
    pts = np.concatenate([shape.points, shape.edge_points])
    return pts @ world_from_object[:3, :3].T + world_from_object[:3, 3]


def world_bounds(shape: ObjectShape, world_from_object: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World axis-aligned bounds ``(lo, hi)`` of the object's hull's box at a pose."""
    corners = np.array(np.meshgrid(*zip(*shape.hull.bounds), indexing="ij")).reshape(3, -1).T
    w = corners @ world_from_object[:3, :3].T + world_from_object[:3, 3]
    return w.min(0), w.max(0)


@dataclass(frozen=True)
class RestingFacet:
    """The convex-hull facet an object would rest on over a flat support.

    Attributes:
        normal: Outward facet normal in the object frame.
        tilt_deg: Angle between the facet's outward normal and the downward support normal.
        stable: The centre of mass projects inside the facet.
        tip_deg: How far the object, standing on the facet, can be tilted before its centre
            of mass passes the facet's nearest edge (negative when it is outside already).
    """

    normal: np.ndarray
    tilt_deg: float
    stable: bool
    tip_deg: float = 0.0


def resting_facet(shape: ObjectShape, world_from_object: np.ndarray, up: np.ndarray) -> RestingFacet:
    """The hull facet nearest to facing down on which the object can stand (COM over it).

    A rigid body on a flat surface rests on a face of its convex hull, and stands
    still only if its centre of mass projects inside that face; this picks, among
    such faces, the one closest to the current orientation.
    """
    hull = shape.hull
    grouped = set()
    groups: list[tuple[np.ndarray, np.ndarray]] = []
    for faces, normal in zip(hull.facets, hull.facets_normal):
        groups.append((np.asarray(faces), np.asarray(normal)))
        grouped.update(int(f) for f in faces)
    for f in range(len(hull.faces)):
        if f not in grouped:
            groups.append((np.array([f]), np.asarray(hull.face_normals[f])))
    down_obj = -(world_from_object[:3, :3].T @ up)
    best: RestingFacet | None = None
    fallback: RestingFacet | None = None
    for faces, normal in sorted(groups, key=lambda g: -float(g[1] @ down_obj)):
        tilt = float(np.degrees(np.arccos(np.clip(normal @ down_obj, -1.0, 1.0))))
        tris = hull.triangles[faces]
        # Project the COM onto the facet plane along its normal, test each triangle.
        foot = shape.com - ((shape.com - tris[0, 0]) @ normal) * normal
        stable = bool(_inside_any_triangle(foot, tris, normal))
        if fallback is not None and not stable:
            continue  # neither returned nor kept: spare the edge distance
        margin = _edge_distance(foot, hull.vertices, hull.faces[faces])
        tip = float(np.degrees(np.arctan2(margin, float(np.linalg.norm(shape.com - foot)))))
        cand = RestingFacet(normal=normal, tilt_deg=tilt, stable=stable, tip_deg=tip if stable else -tip)
        if fallback is None:
            fallback = cand
        if stable:
            best = cand
            break
    return best or fallback  # type: ignore[return-value]


def _edge_distance(p: np.ndarray, vertices: np.ndarray, faces: np.ndarray) -> float:
    """Distance from ``p`` (in the facet's plane) to the facet's boundary: the edges of its
    triangles that no other of its triangles shares."""
    edges = np.sort(faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    unique, count = np.unique(edges, axis=0, return_counts=True)
    a, b = vertices[unique[count == 1, 0]], vertices[unique[count == 1, 1]]
    ab = b - a
    t = np.clip(np.einsum("ij,ij->i", p - a, ab) / np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-18), 0.0, 1.0)
    return float(np.linalg.norm(a + t[:, None] * ab - p, axis=1).min())


def _inside_any_triangle(p: np.ndarray, tris: np.ndarray, normal: np.ndarray) -> bool:
    a, b, c = tris[:, 0], tris[:, 1], tris[:, 2]
    s1 = np.cross(b - a, p - a) @ normal
    s2 = np.cross(c - b, p - b) @ normal
    s3 = np.cross(a - c, p - c) @ normal
    eps = -1e-9
    return bool(np.any((s1 >= eps) & (s2 >= eps) & (s3 >= eps)))


def _fraction_inside_hull(shape: ObjectShape, world_from_object: np.ndarray, query: np.ndarray) -> float:
    r, t = world_from_object[:3, :3], world_from_object[:3, 3]
    local = (query - t) @ r
    hull = shape.hull
    offsets = np.einsum("ij,ij->i", hull.face_normals, hull.triangles[:, 0])
    inside = np.all(local @ hull.face_normals.T - offsets < 0.0, axis=1)
    return float(inside.mean())


def infer_relations(scene: Scene, options: RelationOptions = RelationOptions(), *,
                    samples_per_object: int = 400, seed: int = 0) -> tuple[Relation, ...]:
    """Infer support and contact relations from the scene's geometry.

    Args:
        scene: The scene (poses at ``world_from_object``).
        options: Tolerances of the inference.
        samples_per_object: Surface points sampled per object for the distance tests.
        seed: Seed of the surface sampling (object ``k`` is sampled with ``seed + k``).

    Returns:
        The relations, ``source="geometry"``, at most one per pair.
    """
    shapes = {
        o.name: object_shape(o, samples_per_object, seed + k)
        for k, o in enumerate(scene.objects)
    }
    return infer_relations_from_shapes(scene, shapes, options)[0]


@dataclass(frozen=True)
class _Layout:
    """The objects where their relations are inferred.

    Attributes:
        shapes: Shape per object.
        poses: world_from_object per object.
        pts: World sample points per object.
        up: The support plane's unit normal.
        tilted: Whether the object's nearest resting facet is tilted more than ``lean_tilt_deg``.
        bottom: Height of the object's lowest point along ``up``.
    """

    shapes: dict[str, ObjectShape]
    poses: dict[str, np.ndarray]
    pts: dict[str, np.ndarray]
    up: np.ndarray
    tilted: dict[str, bool]
    bottom: dict[str, float]


def infer_relations_from_shapes(
    scene: Scene, shapes: dict[str, ObjectShape], options: RelationOptions
) -> tuple[tuple[Relation, ...], list[str]]:
    """:func:`infer_relations` over prebuilt shapes; also returns warnings."""
    up = plane_normal(scene)
    offset = float(scene.support_plane.offset)
    poses = {o.name: o.world_from_object for o in scene.objects}
    pts = {n: world_points(s, poses[n]) for n, s in shapes.items()}
    tilted = {n: resting_facet(s, poses[n], up).tilt_deg > options.lean_tilt_deg for n, s in shapes.items()}
    layout = _Layout(shapes, poses, pts, up, tilted, {n: float((p @ up).min()) for n, p in pts.items()})
    names = scene.names
    rels: list[Relation] = []
    for ia, a in enumerate(names):
        for b in names[ia + 1 :]:
            rel = _pair_relation(layout, a, b, options)
            if rel is not None:
                rels.append(rel)
    heights = {n: float((p @ up).min() - offset) for n, p in pts.items()}
    rels += _plane_supports(names, rels, heights, options)
    below, warnings = _supports_below(names, rels, layout, heights, options)
    return fold_directions([*rels, *below]), warnings


def _pair_relation(layout: _Layout, a: str, b: str, options: RelationOptions) -> Relation | None:
    """The relation of two objects from their geometry (None: they do not touch)."""
    shapes, poses, pts, up = layout.shapes, layout.poses, layout.pts, layout.up
    lo = np.maximum(pts[a].min(0), pts[b].min(0))
    hi = np.minimum(pts[a].max(0), pts[b].max(0))
    if np.any(lo - hi > options.contact_tol):
        return None  # bounding boxes too far apart to touch
    d_ab, g_ab = pair_distances(shapes[a], poses[a], pts[b])
    d_ba, g_ba = pair_distances(shapes[b], poses[b], pts[a])
    nearest = float(min(d_ab.min(), d_ba.min()))
    if nearest > options.contact_tol:
        return None
    in_a = _fraction_inside_hull(shapes[a], poses[a], pts[b])
    in_b = _fraction_inside_hull(shapes[b], poses[b], pts[a])
    if in_a >= options.contained_fraction and in_a >= in_b:
        return Relation(a, b, "support", "contained")
    if in_b >= options.contained_fraction:
        return Relation(b, a, "support", "contained")
    # Which of the two tops the other rests on, from each side's surface under the other:
    # a parent's outward normal faces up where its child touches it. Each side alone can be
    # fooled: where one object sank into the other, its normals at the other's points mix
    # sideways, down (its bottom) and up (an inner floor), while the other's normals under
    # it point up.
    cos_stack = np.cos(np.radians(options.stack_angle_deg))
    a_up = _contact_up(g_ab, d_ab, up, options.contact_tol)  # a's surface where b touches it
    b_up = _contact_up(g_ba, d_ba, up, options.contact_tol)
    a_holds = a_up >= cos_stack or b_up <= -cos_stack
    b_holds = b_up >= cos_stack or a_up <= -cos_stack
    if a_holds and b_holds:
        # Contradictory, as when one sank deep into the other (points nearer the far
        # side): a parent stands lower than what it holds; else the clearer side decides.
        rise = layout.bottom[b] - layout.bottom[a]
        lower = rise if abs(rise) > SAME_HEIGHT else a_up - b_up
        a_holds, b_holds = lower >= 0.0, lower < 0.0
    if a_holds:
        return Relation(a, b, "support", "stack")
    if b_holds:
        return Relation(b, a, "support", "stack")
    if layout.tilted[b] and not layout.tilted[a]:
        return Relation(a, b, "support", "lean")
    if layout.tilted[a] and not layout.tilted[b]:
        return Relation(b, a, "support", "lean")
    if nearest <= options.touch_tol:
        return Relation(a, b, "contact", "edge")
    return None


def _plane_supports(names: Sequence[str], rels: Sequence[Relation], heights: dict[str, float],
                    options: RelationOptions) -> list[Relation]:
    """The plane's support of each object whose lowest point is near it."""
    held = {r.child for r in rels if r.kind == "support" and r.detail in ("stack", "contained")}
    out: list[Relation] = []
    for n in names:
        # Something already holding it from below makes a near plane a coincidence
        # (a mug on a plate is within contact_tol of the table) unless it really touches.
        tol = options.contact_tol / HELD_PLANE_DIVISOR if n in held else options.contact_tol
        if heights[n] < tol:
            out.append(Relation(PLANE, n, "support", "stack"))
    return out


def _supports_below(names: Sequence[str], rels: Sequence[Relation], layout: _Layout, heights: dict[str, float],
                    options: RelationOptions) -> tuple[list[Relation], list[str]]:
    """A support for each object nothing supports: the nearest surface under it within
    ``max_support_gap``; the others are left unsupported, with a warning."""
    out: list[Relation] = []
    warnings: list[str] = []
    diag = Diagnostics(log, warnings)
    supported = {r.child for r in rels if r.kind == "support"}
    for n in names:
        if n in supported:
            continue
        parent, gap = _nearest_below(n, names, layout.pts, layout.up, heights[n])
        if gap <= options.max_support_gap:
            out.append(Relation(parent, n, "support", "stack"))
        else:
            msg = (
                f"correct: {n} has nothing below it within {options.max_support_gap * 1000:.0f} mm "
                f"(nearest: {parent} at {gap * 1000:.0f} mm); left unsupported"
            )
            diag.warn(msg)
    return out, warnings


def _contact_up(normals: np.ndarray, d: np.ndarray, up: np.ndarray, tol: float) -> float:
    """Up component of the mean outward normal of a surface where the other object's points
    are within ``tol`` of it (0 when none are)."""
    near = d < tol
    if not near.any():
        return 0.0
    n = normals[near].mean(0)
    return float(n @ up / max(np.linalg.norm(n), 1e-12))


def _nearest_below(
    name: str, names: Sequence[str], pts: dict[str, np.ndarray], up: np.ndarray, plane_gap: float
) -> tuple[str, float]:
    """The surface under ``name`` with the smallest vertical gap (an object or the plane)."""
    me = pts[name]
    bottom = float((me @ up).min())
    best, gap = PLANE, plane_gap
    lo, hi = me.min(0), me.max(0)
    for other in names:
        if other == name:
            continue
        p = pts[other]
        # Only objects overlapping the footprint (in x-y) can hold it from below.
        if np.any(p.min(0)[:2] > hi[:2]) or np.any(p.max(0)[:2] < lo[:2]):
            continue
        top = float((p @ up).max())
        if top <= bottom + BELOW_TOL and bottom - top < gap:
            best, gap = other, bottom - top
    return best, gap


def fold_directions(relations: Iterable[Relation]) -> tuple[Relation, ...]:
    """One relation per pair; supports in both directions become one ``contact`` (docs/method.md)."""
    out: dict[frozenset[str], Relation] = {}
    for r in relations:
        key = frozenset((r.parent, r.child))
        prev = out.get(key)
        if prev is None:
            out[key] = r
        elif prev.kind == "support" and r.kind == "support" and prev.parent != r.parent:
            out[key] = Relation(prev.parent, prev.child, "contact", "edge", prev.source)
    return tuple(out.values())


def load_relations(path: Path, scene: Scene) -> tuple[Relation, ...]:
    """Read a user relations file: a JSON list of ``{parent, child, kind[, detail]}``.

    ``kind`` is ``support`` or ``contact``, or a fine relation (``stack``, ``lean``,
    ``hang``, ``clamped``, ``contained``, ``edge``) which maps to its kind. The
    support plane is called ``support_plane``.

    Raises:
        InputError: The file is missing, not JSON, or names an unknown object or kind.
    """
    path = Path(path)
    valid_names = [*scene.names, PLANE]
    valid_kinds = [*RELATION_KINDS, *RELATION_DETAILS]
    hint = f"objects are: {', '.join(valid_names)}; kinds are: {', '.join(valid_kinds)}"

    def field(value: object) -> str:  # names and kinds are strings; other JSON never matches
        return value if isinstance(value, str) else json.dumps(value)[:100]

    def quote(text: str) -> str:  # a short one-line repr for a message
        r = repr(text)
        return r if len(r) <= 80 else r[:77] + "..."

    try:
        if path.is_fifo() or path.is_char_device() or path.is_block_device() or path.is_socket():
            raise InputError(path, "expected a relations JSON file, got a device, pipe or socket")
        doc = read_json(path)
    except (FileNotFoundError, NotADirectoryError):
        raise InputError(path, "relations file not found") from None
    except IsADirectoryError:
        raise InputError(path, "expected a relations JSON file, got a folder") from None
    except JsonProblem as e:
        raise InputError(path, f"{e}; expected a JSON list of {{parent, child, kind}} objects") from None
    except (OSError, ValueError) as e:
        reason = getattr(e, "strerror", None) or type(e).__name__
        raise InputError(path, f"cannot read the relations file ({reason})") from None
    if not isinstance(doc, list):
        raise InputError(path, f"expected a JSON list of {{parent, child, kind}} objects; {hint}")
    out: list[Relation] = []
    for k, item in enumerate(doc):
        if not isinstance(item, dict) or not {"parent", "child", "kind"} <= item.keys():
            raise InputError(path, f"entry {k}: expected {{parent, child, kind[, detail]}}; {hint}")
        parent, child, kind = (field(item[f]) for f in ("parent", "child", "kind"))
        for role, n in (("parent", parent), ("child", child)):
            if n not in valid_names:
                raise InputError(path, f"entry {k}: unknown {role} {quote(n)}; {hint}")
        if child == PLANE:
            raise InputError(path, f"entry {k}: the support plane cannot be a child; {hint}")
        if parent == child:
            raise InputError(path, f"entry {k}: {parent!r} cannot relate to itself")
        if kind in RELATION_DETAILS:
            detail = kind
            kind = "contact" if detail == "edge" else "support"
        elif kind in RELATION_KINDS:
            detail = field(item.get("detail", "edge" if kind == "contact" else "stack"))
        else:
            raise InputError(path, f"entry {k}: unknown kind {quote(kind)}; {hint}")
        if detail not in RELATION_DETAILS:
            raise InputError(
                path, f"entry {k}: unknown detail {quote(detail)}; details are: {', '.join(RELATION_DETAILS)}"
            )
        if kind == "contact" and PLANE in (parent, child):
            raise InputError(path, f"entry {k}: the support plane can only be a support parent")
        out.append(Relation(parent, child, kind, detail, source="user"))
    return fold_directions(out)


@dataclass(frozen=True)
class Override:
    """A stated relation (the user's, the VLM's) replacing a different one of the same pair.

    Attributes:
        relation: The stated relation, which is kept.
        replaced: The relation it replaces.
    """

    relation: Relation
    replaced: Relation

    @property
    def message(self) -> str:
        """The override in words (the correction report's ``messages``)."""
        return f"{self.relation.source} relation {_describe(self.relation)} overrides geometric {_describe(self.replaced)}"


def merge_relations(
    geometric: Iterable[Relation], other: Iterable[Relation]
) -> tuple[tuple[Relation, ...], list[Override]]:
    """Overlay ``other`` (user or VLM relations) on the geometric ones.

    For every pair ``other`` mentions, its relation replaces the geometric one;
    each disagreement is reported.

    Returns:
        ``(relations, overrides)``: the merged relations (one per pair) and one
        :class:`Override` per conflict.
    """
    other = fold_directions(other)
    stated = {frozenset((r.parent, r.child)): r for r in other}
    overrides: list[Override] = []
    kept: list[Relation] = []
    for g in geometric:
        o = stated.get(frozenset((g.parent, g.child)))
        if o is None:
            kept.append(g)
            continue
        same = (o.kind, o.detail) == (g.kind, g.detail) and (
            o.kind == "contact" or (o.parent, o.child) == (g.parent, g.child)
        )
        if not same:
            overrides.append(Override(o, g))
    return fold_directions([*kept, *other]), overrides


def _describe(r: Relation) -> str:
    arrow = "<->" if r.kind == "contact" else "->"
    return f"{r.parent} {arrow} {r.child} ({r.kind}/{r.detail})"


def relation_distances(
    rel: Relation, shapes: dict[str, ObjectShape], poses: dict[str, np.ndarray], scene: Scene
) -> tuple[float, float]:
    """``(penetration, gap)`` of a related pair in metres (each >= 0, at most one > 0).

    Penetration is the deepest point (surface sample or edge point) of either object
    inside the other; the gap is the smallest distance between the surfaces' samples
    when they do not touch.
    """
    child = world_points(shapes[rel.child], poses[rel.child])
    if rel.parent == PLANE:
        d = child @ plane_normal(scene) - float(scene.support_plane.offset)
        lowest = float(d.min())
    else:
        depth, _ = penetration(shapes[rel.parent], poses[rel.parent], shapes[rel.child], poses[rel.child])
        if depth > 0.0:
            return depth, 0.0
        d_pc, _ = pair_distances(shapes[rel.parent], poses[rel.parent], child)
        parent = world_points(shapes[rel.parent], poses[rel.parent])
        d_cp, _ = pair_distances(shapes[rel.child], poses[rel.child], parent)
        lowest = float(min(d_pc.min(), d_cp.min()))
    return max(0.0, -lowest), max(0.0, lowest)
