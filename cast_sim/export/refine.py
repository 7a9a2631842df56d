"""Refining convex parts where they stand off the object's surface, up to the part cap, and
joining the parts that no tolerance needs apart.

CoACD's threshold bounds a part's concavity relative to the object's size, so the hull of
a bowl's floor cut together with the foot of its wall spans the hollow, above the floor by
up to the threshold's share of the bowl's size, and whatever lies in the bowl rests on it.
Lowering the threshold for the whole object multiplies its parts everywhere, and CoACD's
time with them. Here the parts that stand off the surface most are split again, one at a
time, until every part is within a tolerance of the surface or the part budget is spent.

Stand-off is the distance of a part's surface outside the object's, counted where the part
faces up (only what faces up holds something; the hull of a bowl's foot bulging into the
hollow under it is harmless) and integrated over the part's area.

A part is split into the hulls of the solid on either side of a plane: its own vertices,
the points where its edges cross the plane (those that lie in the solid), where the
object's surface crosses the plane inside it, and the object's surface samples inside it
on that side. The planes tried are the surface at the foot of the worst stand-off (it cuts
a floor free of the wall rising around it; the rim of wall left above spans the hollow as
far as before, so it is scored two halvings ahead: a ring's halves span the hollow too,
its quarters do not) and the halvings across the part's principal axes (one ahead).

The same relative metric cuts a flat or gently curved side into parts that keep well within
the collision tolerance together; every part costs the engine on every step. Two parts are
joined when the bridge of their joint hull (its facets with corners on both: the facets with
every corner on one part are that part's own) keeps to the tolerance but for a sliver of
the joint's area (:func:`merge_within`).
"""

from __future__ import annotations

import heapq
from collections.abc import Callable
from dataclasses import dataclass
from functools import cached_property

import numpy as np
import trimesh

from cast_sim.geometry import Raycaster

MIN_PART_VOLUME = 1e-10
"""Convex parts smaller than this (m^3) are slivers and are dropped (MuJoCo rejects them)."""
SAMPLE_SPACING = 2e-3
"""Spacing (m) of the samples on the object's surface and on each part's hull."""
MAX_HULL_SAMPLES = 400
"""At most this many stand-off samples per part."""
INSIDE_EPS = 2e-4
"""Where a part's edge crosses a cut, the crossing belongs to the solid when it is at most
this far (m) outside the object's surface."""
MIN_GAIN = 0.1
"""A split must cut the part's integrated stand-off by at least this fraction."""
MIN_SCORE = 2.5e-8
"""Parts whose integrated stand-off is below this (m^3; 0.5 mm over 50 mm^2) are not split."""
MERGE_SLACK = 0.005
"""Two parts are joined when their joint hull adds at most this share of its area beyond the
tolerance (the joint of two parts of a flat side adds none; one across a hollow adds its
whole bridge)."""
MIN_BASE_PARTS = 3
"""Parts standing on the object's base are not joined below this many: MuJoCo and Drake
touch two convex parts at one point, so a base that is one part rests on one point."""
LOOKAHEAD_HALVINGS = 1
"""How many of a part's halvings (the best at once) are scored a halving ahead: looking ahead
costs most, and the others rarely win."""


@dataclass
class _Part:
    """A convex part being refined: its hull and how far it stands off the surface."""

    vertices: np.ndarray
    """(n, 3) hull vertices."""
    planes: np.ndarray
    """(m, 4) facet planes, n . x + c <= 0 inside."""
    edges: np.ndarray
    """(k, 2) vertex index pairs of the hull's edges."""
    inside: np.ndarray
    """The object's surface samples inside the hull."""
    score: float
    """Stand-off integrated over the hull's area (m^3)."""
    worst: float
    """Largest stand-off (m)."""
    worst_point: np.ndarray


class SurfaceQuery:
    """A closed surface's signed distance, closest points and dense samples (open3d BVH)."""

    def __init__(self, mesh: trimesh.Trimesh, seed: int = 0) -> None:
        self._raycaster = Raycaster([mesh])
        self._mesh = mesh
        self._seed = seed

    @cached_property
    def samples(self) -> np.ndarray:
        """The surface's vertices and samples every :data:`SAMPLE_SPACING` or so."""
        mesh = self._mesh
        count = int(np.clip(mesh.area / SAMPLE_SPACING**2, 2000, 200_000))
        samples, _ = trimesh.sample.sample_surface(mesh, count, seed=self._seed)
        return np.vstack([np.asarray(mesh.vertices, float), samples])

    def distance(self, points: np.ndarray) -> np.ndarray:
        """Signed distance (m, positive outside)."""
        return self._raycaster.signed_distance(points).astype(float)

    def beyond(self, points: np.ndarray, tolerance: float) -> np.ndarray:
        """Which points lie more than ``tolerance`` (m) outside: the sign (a ray cast) only
        for the points farther than that from the surface."""
        points = np.asarray(points, float)
        far = self._raycaster.distance(points) > tolerance
        if far.any():
            far[far] = self._raycaster.signed_distance(points[far]) > tolerance
        return far

    def section(self, origin: np.ndarray, normal: np.ndarray) -> np.ndarray:
        """Points where the surface crosses the plane (the ends of its section's segments)."""
        segments = trimesh.intersections.mesh_plane(self._mesh, normal, origin)
        return np.asarray(segments, float).reshape(-1, 3)

    def foot(self, point: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The closest surface point to ``point`` and the outward normal there."""
        ans = self._raycaster.closest(np.asarray(point, np.float32).reshape(1, 3))
        face = int(ans["primitive_ids"][0])
        return ans["points"][0].astype(float), np.asarray(self._mesh.face_normals[face], float)


def _hull_samples(triangles: np.ndarray, normals: np.ndarray,
                  rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Points spread evenly over the facets (outward ``normals``), and how far each one's
    facet faces up (0-1)."""
    cross = np.cross(triangles[:, 1] - triangles[:, 0], triangles[:, 2] - triangles[:, 0])
    areas = 0.5 * np.linalg.norm(cross, axis=1)
    n = int(np.clip(areas.sum() / SAMPLE_SPACING**2, 64, MAX_HULL_SAMPLES))
    face = rng.choice(len(triangles), size=n, p=areas / areas.sum())
    u, v = rng.random(n), rng.random(n)
    flip = u + v > 1.0
    u[flip], v[flip] = 1.0 - u[flip], 1.0 - v[flip]
    t = triangles[face]
    # Only what faces up can hold something: walls steeper than 60 degrees count for nothing.
    up = np.clip(2.0 * normals[face, 2] - 1.0, 0.0, 1.0)
    return t[:, 0] + u[:, None] * (t[:, 1] - t[:, 0]) + v[:, None] * (t[:, 2] - t[:, 0]), up


def _make(points: np.ndarray, surface: SurfaceQuery, rng: np.random.Generator,
          candidates: np.ndarray | None = None) -> _Part | None:
    """The part that is the hull of ``points`` (None if degenerate); its surface samples are
    among ``candidates`` (those of a part it was cut from: the cut's hull lies inside it)."""
    from scipy.spatial import ConvexHull, QhullError

    try:
        hull = ConvexHull(points)
    except (QhullError, ValueError):
        return None
    if hull.volume < MIN_PART_VOLUME:
        return None
    # Re-index on the hull's own vertices: later cuts only look at those.
    keep = hull.vertices
    index = np.full(len(points), -1)
    index[keep] = np.arange(len(keep))
    simplices = index[hull.simplices]
    vertices = np.asarray(points, float)[keep]
    edges = np.unique(np.sort(np.concatenate([simplices[:, [0, 1]], simplices[:, [1, 2]],
                                              simplices[:, [2, 0]]]), axis=1), axis=0)
    samples, up = _hull_samples(vertices[simplices], hull.equations[:, :3], rng)
    standoff = np.clip(surface.distance(samples), 0.0, None) * up
    k = int(np.argmax(standoff))
    if candidates is None:
        lo, hi = vertices.min(axis=0), vertices.max(axis=0)
        candidates = surface.samples[np.all((surface.samples >= lo) & (surface.samples <= hi), axis=1)]
    planes = hull.equations
    inside = candidates[np.all(candidates @ planes[:, :3].T + planes[:, 3] <= 1e-6, axis=1)]
    return _Part(vertices=vertices, planes=planes, edges=edges, inside=inside,
                 score=float(standoff.mean() * hull.area),
                 worst=float(standoff[k]), worst_point=samples[k])


def _halves(part: _Part, origin: np.ndarray, normal: np.ndarray, surface: SurfaceQuery,
            rng: np.random.Generator) -> tuple[_Part, _Part] | None:
    """The parts of ``part``'s solid on either side of the plane (None if one is empty)."""
    v = part.vertices
    s = (v - origin) @ normal
    edges = part.edges
    a, b = s[edges[:, 0]], s[edges[:, 1]]
    cross = edges[a * b < 0]
    t = s[cross[:, 0]] / (s[cross[:, 0]] - s[cross[:, 1]])
    cuts = v[cross[:, 0]] + t[:, None] * (v[cross[:, 1]] - v[cross[:, 0]])
    # A part's vertices lie on or in the solid. Where its edges cross the plane they may span
    # the hollow: those crossings are left out. The crossings that are kept, and the points
    # where the object's surface crosses the plane inside the part, outline the cut: both
    # halves get them.
    cuts = cuts[surface.distance(cuts) <= INSIDE_EPS]
    section = surface.section(origin, normal)
    section = section[np.all(section @ part.planes[:, :3].T + part.planes[:, 3] <= 1e-6, axis=1)]
    side_inside = (part.inside - origin) @ normal
    out = []
    for sign in (1.0, -1.0):
        pts = np.vstack([v[sign * s >= 0.0], cuts, section, part.inside[sign * side_inside >= 0.0]])
        if len(pts) < 4:
            return None
        half = _make(pts, surface, rng, part.inside)
        if half is None:
            return None
        out.append(half)
    return out[0], out[1]


def _halvings(part: _Part, surface: SurfaceQuery, rng: np.random.Generator,
              count: int = 3) -> list[tuple[_Part, _Part]]:
    """``part`` halved across each of its ``count`` longest principal axes."""
    pts = np.vstack([part.vertices, part.inside])
    centre = pts.mean(axis=0)
    axes = np.linalg.svd(pts - centre, full_matrices=False)[2][:count]
    found = []
    for axis in axes:
        origin = centre + axis * float(np.median((pts - centre) @ axis))
        if (halves := _halves(part, origin, axis, surface, rng)) is not None:
            found.append(halves)
    return found


def _outlook(part: _Part, surface: SurfaceQuery, rng: np.random.Generator, depth: int) -> float:
    """The stand-off left after up to ``depth`` rounds of halving ``part`` across its longest
    axis: a ring's halves span its hollow as far as the ring did, its quarters do not."""
    if depth <= 0:
        return part.score
    options = _halvings(part, surface, rng, count=1)
    if not options:
        return part.score
    a, b = options[0]
    return min(part.score, _outlook(a, surface, rng, depth - 1) + _outlook(b, surface, rng, depth - 1))


def _best_split(part: _Part, surface: SurfaceQuery, rng: np.random.Generator) -> tuple[_Part, _Part] | None:
    """The split of ``part`` that cuts its stand-off most, looking a halving or two ahead;
    None when none cuts it by :data:`MIN_GAIN`."""
    options: list[tuple[float, tuple[_Part, _Part]]] = []
    foot, normal = surface.foot(part.worst_point)
    if (cut := _halves(part, foot, normal, surface, rng)) is not None:
        rim, floor = cut  # the + side faces the hollow: what stands above the foot
        options.append((floor.score + _outlook(rim, surface, rng, 2), cut))
    halvings = sorted(_halvings(part, surface, rng), key=lambda halves: halves[0].score + halves[1].score)
    for a, b in halvings[:LOOKAHEAD_HALVINGS]:
        options.append((_outlook(a, surface, rng, 1) + _outlook(b, surface, rng, 1), (a, b)))
    if not options:
        return None
    score, best = min(options, key=lambda option: option[0])
    return best if score <= (1.0 - MIN_GAIN) * part.score else None


def refine_parts(parts: list[trimesh.Trimesh], mesh: trimesh.Trimesh, tolerance: float,
                 max_parts: int, seed: int = 0) -> list[np.ndarray]:
    """Split the parts standing off ``mesh``'s surface by more than ``tolerance`` (m).

    Worst first (integrated stand-off), while there are fewer than ``max_parts`` parts.

    Args:
        parts: Convex parts of ``mesh`` (CoACD's).
        mesh: The closed surface they approximate.
        tolerance: Largest stand-off (m) left alone.
        max_parts: Part budget.
        seed: Seed of the surface samples (the result is deterministic for a seed).

    Returns:
        The vertices of each refined part (convex hulls to be taken): the parts left whole
        first, in their order, then the pieces of those that were split.
    """
    if tolerance <= 0.0 or len(parts) >= max_parts:
        return [np.asarray(p.vertices, float) for p in parts]
    rng = np.random.default_rng(seed)
    surface = SurfaceQuery(mesh, seed)
    kept: list[np.ndarray] = []
    pieces: list[_Part] = []
    queue: list[tuple[float, int, _Part]] = []
    for p in parts:
        made = _make(np.asarray(p.vertices, float), surface, rng)
        if made is None or made.worst <= tolerance or made.score < MIN_SCORE:
            kept.append(np.asarray(p.vertices, float))
        else:
            heapq.heappush(queue, (-made.score, len(queue), made))
    counter = len(queue)
    while queue and len(kept) + len(pieces) + len(queue) < max_parts:
        _, _, part = heapq.heappop(queue)
        split = _best_split(part, surface, rng)
        if split is None:
            pieces.append(part)
            continue
        for half in split:
            if half.worst <= tolerance or half.score < MIN_SCORE:
                pieces.append(half)
            else:
                counter += 1
                heapq.heappush(queue, (-half.score, counter, half))
    pieces += [part for _, _, part in sorted(queue, key=lambda item: item[1])]
    return kept + [part.vertices for part in pieces]


@dataclass(frozen=True)
class PartFit:
    """How closely convex parts follow the closed surface they stand for, to a tolerance."""

    worst_excess: float
    """The farthest (m) any part's surface stands outside the surface."""
    excess_share: float
    """Share of the parts' surface area more than the tolerance outside the surface."""
    coverage: float
    """Share of the surface (its vertices and even samples) within the tolerance of a part."""


def covered_samples(parts: list[trimesh.Trimesh], surface: SurfaceQuery, tolerance: float) -> np.ndarray:
    """Which of ``surface.samples`` lie within ``tolerance`` (m) of a part: inside it grown by
    ``tolerance`` along its facets' normals."""
    samples = surface.samples
    covered = np.zeros(len(samples), bool)
    for p in parts:
        triangles = np.asarray(p.triangles, float)
        normals = np.asarray(p.face_normals, float)
        offsets = -np.einsum("ij,ij->i", normals, triangles[:, 0])
        lo, hi = p.bounds[0] - tolerance, p.bounds[1] + tolerance
        near = np.flatnonzero(~covered & np.all((samples >= lo) & (samples <= hi), axis=1))
        if len(near):
            covered[near] = np.all(samples[near] @ normals.T + offsets <= tolerance, axis=1)
    return covered


def part_fit(parts: list[trimesh.Trimesh], surface: SurfaceQuery, tolerance: float,
             seed: int = 0, coverage: bool = True) -> PartFit:
    """How far ``parts`` stand outside ``surface`` and how much of it they cover to
    ``tolerance`` (m, :func:`covered_samples`; ``coverage=False``: not measured, 1)."""
    rng = np.random.default_rng(seed)
    worst, beyond, area = 0.0, 0.0, 0.0
    for p in parts:
        on_hull, _ = _hull_samples(np.asarray(p.triangles, float), np.asarray(p.face_normals, float), rng)
        outside = surface.distance(np.vstack([on_hull, np.asarray(p.vertices, float)]))
        worst = max(worst, float(outside.max()))
        beyond += float(p.area) * float(np.mean(outside[:len(on_hull)] > tolerance))
        area += float(p.area)
    covered = covered_samples(parts, surface, tolerance) if coverage else np.ones(1, bool)
    return PartFit(worst_excess=max(worst, 0.0), excess_share=beyond / area if area else 0.0,
                   coverage=float(covered.mean()) if len(covered) else 1.0)


def _bridge(joint, first: int, rng: np.random.Generator) -> tuple[np.ndarray, float]:
    """The joint hull's (scipy's) bridge: samples on the facets with corners from both parts
    (points ``[:first]`` and the rest; a facet with its corners on one part lies on that
    part's own surface), and their area (m^2)."""
    from_first = joint.simplices < first
    bridge = from_first.any(axis=1) & ~from_first.all(axis=1)
    if not bridge.any():
        return np.zeros((0, 3)), 0.0
    triangles = joint.points[joint.simplices[bridge]]
    area = 0.5 * float(np.linalg.norm(np.cross(triangles[:, 1] - triangles[:, 0],
                                               triangles[:, 2] - triangles[:, 0]), axis=1).sum())
    samples, _ = _hull_samples(triangles, joint.equations[bridge, :3], rng)
    return samples, area


def merge_within(parts: list[trimesh.Trimesh], surface: SurfaceQuery, tolerance: float,
                 join: Callable[[np.ndarray], trimesh.Trimesh | None], seed: int = 0,
                 on_base: Callable[[np.ndarray], bool] | None = None) -> list[trimesh.Trimesh]:
    """Join neighbouring parts while the bridge of their joint hull puts at most
    :data:`MERGE_SLACK` of the joint's area beyond ``tolerance`` outside ``surface`` (the
    fewest parts to the tolerance), and while at least :data:`MIN_BASE_PARTS` parts stand on
    the base (``on_base`` of a part's points says whether it does).

    Greedy: each step joins the pair (parts whose boxes come within the tolerance) whose
    bridge stands least beyond the tolerance, then adds least volume. ``join`` makes the
    part from the two parts' points (the caller's vertex cap).
    """
    from scipy.spatial import ConvexHull, QhullError

    rng = np.random.default_rng(seed)
    points = [np.asarray(p.vertices, float) for p in parts]
    hulls: list[trimesh.Trimesh] = list(parts)
    lo = [p.min(axis=0) - tolerance for p in points]
    hi = [p.max(axis=0) + tolerance for p in points]
    volume = [float(p.volume) for p in parts]
    alive = set(range(len(points)))
    base = [on_base is not None and bool(on_base(p)) for p in points]
    cost: dict[tuple[int, int], tuple[float, float]] = {}

    def consider(pairs: list[tuple[int, int]]) -> None:
        found, samples = [], []
        for i, j in pairs:
            if np.any(lo[i] > hi[j]) or np.any(lo[j] > hi[i]):
                continue
            try:
                joint = ConvexHull(np.vstack([points[i], points[j]]))
            except (QhullError, ValueError):
                continue
            on_bridge, area = _bridge(joint, len(points[i]), rng)
            found.append((i, j, area, float(joint.area), float(joint.volume) - volume[i] - volume[j]))
            samples.append(on_bridge)
        if not found:
            return
        # One distance query for every pair's bridge.
        beyond = surface.beyond(np.vstack(samples), tolerance)
        ends = np.cumsum([len(x) for x in samples])
        for (i, j, area, joint_area, added), part in zip(found, np.split(beyond, ends[:-1]), strict=True):
            stands = area * float(part.mean()) if len(part) else 0.0
            if stands <= MERGE_SLACK * joint_area:
                cost[(i, j)] = (stands, added)

    consider([(i, j) for i in range(len(points)) for j in range(i + 1, len(points))])
    while cost:
        i, j = min(cost, key=cost.__getitem__)
        if base[i] and base[j] and sum(base[k] for k in alive) <= MIN_BASE_PARTS:
            del cost[(i, j)]
            continue
        cost = {pair: c for pair, c in cost.items() if i not in pair and j not in pair}
        made = join(np.vstack([points[i], points[j]]))
        if made is None:
            continue
        alive -= {i, j}
        hulls.append(made)
        base.append(base[i] or base[j])
        points.append(np.asarray(made.vertices, float))
        lo.append(points[-1].min(axis=0) - tolerance)
        hi.append(points[-1].max(axis=0) + tolerance)
        volume.append(float(made.volume))
        new = len(points) - 1
        consider([(k, new) for k in sorted(alive)])
        alive.add(new)
    return [hulls[k] for k in sorted(alive)]
