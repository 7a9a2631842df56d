"""Convex parts by construction from a body's profile about a vertical axis: instant, and
within a tolerance.

A completion of revolution (a bowl, a plate, a cup, a bottle, a cone) is known up to its
profile: at height z its solid is the radial interval ``[r_in, r_out]`` about a vertical axis
(``r_in`` = 0 where the axis runs through it). Its convex parts are built from that profile,
not searched for:

1. **Axis**: the common centre of the circles that the outermost surface points of each
   height layer lie on (points beyond the body, a handle's, are left out).
2. **Profile**: rays from the axis outwards at every (angle, height) sample give ``r_in``
   (0 when the axis is inside the solid) and ``r_out`` (where the ray leaves that solid). The
   profile is their median over the angles; each angle keeps how far it departs from it. It
   runs from the lowest to the highest height most rays meet; a height between them that
   most rays pass through (a slit where a completion's halves barely join) is bridged.
3. **Pieces of the profile**: the (r, z) section is cut, at its deepest pocket, by a
   horizontal or a vertical line (the one whose pieces make fewer parts) until every piece is
   convex to the tolerance (the deepest pocket under its hull): a bowl's section into its
   floor and a few pieces of its wall. A sliver a cut leaves along another piece is dropped.
4. **Parts**: a piece that reaches the axis turns into three wedges (a bowl's floor, a
   bottle's body: three contact points under it, where one part would rest on one); a piece
   off the axis (a wall) into the fewest angular sectors whose chord across its inner side,
   centred on it (its ends inside the wall, its middle outside), keeps within
   :data:`CHORD_SHARE` of the tolerance on either side
   (``r tan^2(pi / 2K) |n_r| <= CHORD_SHARE tolerance``, ``n_r`` the radial part of the
   inner side's normal: a vertical wall takes the whole chord, a plate's shallow rim a
   fraction), more while the sectors measured against the mesh stand off farther and more
   sectors bring that down. At every angle a
   piece's points follow that angle's own radii, so a body a little out of round (or any
   body whose solid is one radial interval per angle and height: a box, an L-shaped block)
   is followed too.

What the profile leaves out (a mug's handle) gets parts of its own from the surface the
profile's parts leave uncovered (:func:`residual_parts`). The caller measures all of them
against the mesh (:func:`cast_sim.export.refine.part_fit`) and decomposes it by search
instead when they miss it (a free-form body).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np
import trimesh

from cast_sim.export.refine import SurfaceQuery, part_fit
from cast_sim.geometry import Raycaster

# ----------------------------------------------------------------------------- constants
AXIS_LAYERS = 24
"""Height layers of the axis fit."""
AXIS_SECTORS = 32
"""Angular sectors per layer whose outermost surface point lies on the layer's circle."""
AXIS_ROUNDS = 3
"""Rounds of the axis fit (each re-picks the outermost points about the new centre)."""
AXIS_BEYOND = 1.15
"""Points farther than this times their layer's median outer radius are no wall (a handle)."""
AXIS_SAMPLES = 6000
"""Surface samples of the axis fit."""
PROFILE_ANGLES = 64
"""Angles at which the profile is read and revolved (an arc of 360/64 deg has its chord
within 0.12 % of the radius of it)."""
PROFILE_STEP_SHARE = 1.0 / 48.0
"""Height step of the profile, as a share of the object's height..."""
PROFILE_STEP_RANGE = (5e-4, 3e-3)
"""...within these metres, and never coarser than the tolerance."""
PROFILE_PERCENTILE = 50.0
"""Per height the profile's outer radius is this percentile of the rays' (and its inner one
the complementary percentile): the median splits a body's out-of-roundness between the
parts' excess and the surface they leave uncovered."""
EDGE_INSET = 1e-4
"""Rays at the base and the top run this far (m) inside; their points are put back on the
base and top planes, so that the parts stand exactly where the object does."""
RAY_EXIT_STEP = 1e-5
"""A ray re-cast from where it entered the solid starts this far (m) beyond the entry."""
MIN_HIT_SHARE = 0.5
"""A height at which fewer rays than this share meet the solid is beyond the profile's ends
(above a rim that is not level, a rounded top) or, between heights that they meet, a slit
in the wall that the profile bridges."""
MIN_ROWS = 3
"""Fewer complete profile heights than this is no profile."""
AXIS_TOUCH = 1e-6
"""A profile piece reaching within this (m) of the axis revolves whole."""
AXIS_PIECE_SECTORS = 3
"""Wedges a profile piece that reaches the axis (a floor, a bottle's body) is cut into: three
parts under a base are three contact points on what it stands on."""
REDUNDANT_SHARE = 0.5
"""A profile piece that lies within this share of the tolerance of the other pieces is
dropped..."""
REDUNDANT_AREA = 1e-3
"""...to this share of its area."""
CHORD_SHARE = 0.75
"""A wall's sectors are as few as keep the sagitta of their chord across its inner side
within twice this share of the tolerance: the chord is centred on the inner side (its ends
inside the wall, its middle outside), so the parts stand outside the surface by, and leave
it uncovered by, at most this share of the tolerance each; the rest is the outline's
simplification's and the angles' in between."""
MIN_SECTORS = 3
"""A wall is cut into at least this many sectors (fewer do not make a convex part each)."""
MAX_SECTORS = 48
"""More sectors than this per wall piece is no construction."""
SECTOR_EXCESS_SHARE = 0.01
"""A wall's sectors are multiplied while more than this share of their area stands more than
the tolerance outside the mesh..."""
SECTOR_GROWTH = 1.25
"""...by this factor each time..."""
SECTOR_PROGRESS = 0.8
"""...while each time that share falls below this share of the last one's."""
OUTLINE_SIMPLIFY = 0.25
"""A profile piece's outline is simplified to this share of the tolerance before it is turned."""
MIN_TURN_ANGLES = 16
"""A piece that reaches the axis turns to at least this many angles (a chord within 2 % of
the radius), whatever its outline's vertex count."""
RESIDUAL_LINK = 6e-3
"""Surface points the profile's parts leave uncovered, closer than this (m), are one piece of
what the profile leaves out (3 sample spacings of :class:`SurfaceQuery`)."""
RESIDUAL_MIN_POINTS = 30
"""A piece of fewer uncovered points (about 1 cm^2) gets no part of its own."""
RESIDUAL_MIN_SPLIT = 16
"""A piece of fewer points is hulled whole, whatever it stands off."""
MAX_PIECES = 24
"""More profile pieces than this (a profile too wavy for the tolerance) is no construction."""


def _axis_center(mesh: trimesh.Trimesh, seed: int) -> np.ndarray | None:
    """The (x, y) the mesh's outer wall turns about; None when no layer fits a circle."""
    points, _ = trimesh.sample.sample_surface(mesh, AXIS_SAMPLES, seed=seed)
    points = np.vstack([points, np.asarray(mesh.vertices, float)])
    lo, hi = float(points[:, 2].min()), float(points[:, 2].max())
    layer = np.minimum(((points[:, 2] - lo) / max(hi - lo, 1e-9) * AXIS_LAYERS).astype(np.int64),
                       AXIS_LAYERS - 1)
    center = np.median(points[:, :2], axis=0)
    fitted = None
    for _ in range(AXIS_ROUNDS):
        rel = points[:, :2] - center
        rad = np.hypot(rel[:, 0], rel[:, 1])
        sector = ((np.arctan2(rel[:, 1], rel[:, 0]) + np.pi) / (2 * np.pi) * AXIS_SECTORS).astype(np.int64)
        cell = layer * AXIS_SECTORS + np.minimum(sector, AXIS_SECTORS - 1)
        order = np.lexsort((rad, cell))
        last = np.r_[cell[order][1:] != cell[order][:-1], True]
        wall = order[last]  # the outermost point of each (layer, sector) cell
        median = np.zeros(AXIS_LAYERS)
        for k in np.unique(layer[wall]):
            median[k] = np.median(rad[wall][layer[wall] == k])
        wall = wall[rad[wall] <= AXIS_BEYOND * median[layer[wall]]]
        layers, inverse = np.unique(layer[wall], return_inverse=True)
        if len(wall) < 3 * len(layers) + 2:
            break
        # x^2 + y^2 = 2 c . (x, y) + k_layer: linear in the centre c and one constant per layer.
        a = np.zeros((len(wall), 2 + len(layers)))
        a[:, :2] = 2 * points[wall, :2]
        a[np.arange(len(wall)), 2 + inverse] = 1.0
        sol, *_ = np.linalg.lstsq(a, (points[wall, :2] ** 2).sum(1), rcond=None)
        center = sol[:2]
        fitted = center
    return fitted


def _rays(caster: Raycaster, center: np.ndarray, angles: np.ndarray,
          heights: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(r_in, r_out)``, each (angles, heights): the first solid interval along a horizontal
    ray from the axis; NaN where the ray meets no solid."""
    a, z = np.meshgrid(angles, heights, indexing="ij")
    direction = np.stack([np.cos(a), np.sin(a), np.zeros_like(a)], axis=-1).reshape(-1, 3)
    origin = np.column_stack([np.broadcast_to(center, (direction.shape[0], 2)), z.ravel()])
    inside = caster.occupancy(origin) > 0.5
    first = caster.first_hit(np.hstack([origin, direction])).astype(float)
    first[~np.isfinite(first)] = np.nan
    # Where the axis is outside the solid the first hit is where the ray enters it: cast on.
    entered = np.nan_to_num(first) + RAY_EXIT_STEP
    exit_ = caster.first_hit(np.hstack([origin + direction * entered[:, None], direction])).astype(float)
    r_in = np.where(inside, 0.0, first)
    r_out = np.where(inside, first, entered + exit_)
    r_out[~np.isfinite(r_out) | ~np.isfinite(r_in)] = np.nan
    r_in[np.isnan(r_out)] = np.nan
    return r_in.reshape(a.shape), r_out.reshape(a.shape)


@dataclass(frozen=True)
class Profile:
    """A solid's profile about its vertical axis."""

    center: np.ndarray
    """(x, y) of the axis, m."""
    z: np.ndarray
    """Heights, m: the first the base, the last the top of the profile."""
    r_in: np.ndarray
    """Inner radius per height, m (0 where the axis is inside the solid)."""
    r_out: np.ndarray
    """Outer radius per height, m."""
    angles: np.ndarray
    """The angles the rays ran at, rad."""
    dr_in: np.ndarray
    """(angles, heights): how far each angle's inner radius lies beyond ``r_in``, m."""
    dr_out: np.ndarray
    """(angles, heights): how far each angle's outer radius lies beyond ``r_out``, m."""

    def warp(self, k: np.ndarray, rz: np.ndarray) -> np.ndarray:
        """The radii of the section's points ``rz`` at the angles of index ``k`` (one row per
        angle): each moved by its angle's departure from the profile, the inner side's where it
        lies on the inner side, the outer side's on the outer one, in proportion between."""
        r, z = rz[:, 0], rz[:, 1]
        r_in = np.interp(z, self.z, self.r_in)
        r_out = np.interp(z, self.z, self.r_out)
        share = np.clip((r - r_in) / np.maximum(r_out - r_in, 1e-9), 0.0, 1.0)
        d_in = np.stack([np.interp(z, self.z, self.dr_in[i]) for i in k])
        d_out = np.stack([np.interp(z, self.z, self.dr_out[i]) for i in k])
        moved = r + (1.0 - share) * d_in + share * d_out
        return np.where(r <= AXIS_TOUCH, 0.0, np.maximum(moved, 0.0))

    def section(self):
        """The (r, z) section as a shapely polygon: up the outside, down the inside."""
        from shapely.geometry import Polygon

        outer = np.column_stack([self.r_out, self.z])
        inner = np.column_stack([self.r_in, self.z])[::-1]
        return Polygon(np.vstack([outer, inner])).buffer(0)


def read_profile(mesh: trimesh.Trimesh, tolerance: float, seed: int = 0) -> Profile | None:
    """The mesh's axis and profile (module docstring, steps 1 and 2); None when it has no
    axis or no profile over :data:`MIN_ROWS` heights."""
    center = _axis_center(mesh, seed)
    if center is None:
        return None
    lo, hi = mesh.bounds
    height = float(hi[2] - lo[2])
    step = min(float(np.clip(height * PROFILE_STEP_SHARE, *PROFILE_STEP_RANGE)),
               max(tolerance, PROFILE_STEP_RANGE[0]))
    z = np.linspace(lo[2], hi[2], max(2, int(np.ceil(height / step)) + 1))
    cast = z.copy()
    cast[0], cast[-1] = lo[2] + EDGE_INSET, hi[2] - EDGE_INSET
    angles = np.linspace(0.0, 2 * np.pi, PROFILE_ANGLES, endpoint=False)
    r_in, r_out = _rays(Raycaster([mesh]), center, angles, cast)
    hit = np.isfinite(r_out).mean(axis=0) >= MIN_HIT_SHARE
    if hit.sum() < MIN_ROWS:
        return None
    # From the lowest to the highest height that nearly every ray meets (a base or a top
    # that is not level has a few heights that only some rays meet below or above it). A
    # height between them that most rays pass through is a slit in the wall (where a
    # completion's seen and unseen halves join): the profile bridges it from the heights
    # beside, and the fit of the parts judges the bridge.
    found = np.flatnonzero(hit)
    rows = slice(int(found[0]), int(found[-1]) + 1)
    r_in, r_out = r_in[:, rows], r_out[:, rows]
    met, heights = hit[rows], z[rows]
    for r in (r_in, r_out):
        r[:, ~met] = np.nan
        for row in np.flatnonzero(met & np.isnan(r).any(axis=0)):  # the few rays that missed
            miss = np.isnan(r[:, row])
            r[miss, row] = np.interp(angles[miss], angles[~miss], r[~miss, row], period=2 * np.pi)
        for i in range(len(angles)):  # the slits: from the heights below and above
            r[i, ~met] = np.interp(heights[~met], heights[met], r[i, met])
    outer = np.percentile(r_out, PROFILE_PERCENTILE, axis=0)
    inner = np.percentile(r_in, 100.0 - PROFILE_PERCENTILE, axis=0)
    if not (inner < outer).all():
        return None
    return Profile(center=np.asarray(center, float), z=z[rows], r_in=inner, r_out=outer,
                   angles=angles, dr_in=r_in - inner, dr_out=r_out - outer)


def _pocket(piece) -> tuple[float, np.ndarray]:
    """The deepest pocket of a polygon under its hull: (depth m, the polygon vertex there)."""
    import shapely

    vertices = np.asarray(piece.exterior.coords)[:-1]
    depth = shapely.distance(shapely.points(vertices), piece.convex_hull.exterior)
    k = int(np.argmax(depth))
    return float(depth[k]), vertices[k]


def _split(piece, at: np.ndarray) -> list[list]:
    """The ways of cutting ``piece`` by a horizontal or a vertical line through ``at``."""
    from shapely.geometry import LineString
    from shapely.ops import split

    (r0, z0, r1, z1), pad = piece.bounds, 1.0
    lines = [LineString([(r0 - pad, at[1]), (r1 + pad, at[1])]),
             LineString([(at[0], z0 - pad), (at[0], z1 + pad)])]
    ways = []
    for line in lines:
        parts = [g for g in split(piece, line).geoms if g.area > 0.0]
        if len(parts) > 1:
            ways.append(parts)
    return ways


def _estimate(piece, tolerance: float) -> int:
    """How many parts a profile piece turns into (step 4 of the module docstring)."""
    rz = np.asarray(piece.exterior.coords)[:-1]
    return AXIS_PIECE_SECTORS if rz[:, 0].min() <= AXIS_TOUCH else _sectors(rz, tolerance)


def _redundant(piece, others: list, tolerance: float) -> bool:
    """Whether all of ``piece`` lies within half the tolerance of ``others`` (a sliver a cut
    left along another piece: the surface it carries is theirs to cover)."""
    from shapely.ops import unary_union

    if not others:
        return False
    near = unary_union(others).buffer(REDUNDANT_SHARE * tolerance)
    return piece.difference(near).area <= REDUNDANT_AREA * piece.area


def profile_pieces(section, tolerance: float) -> list | None:
    """The section cut into pieces convex to ``tolerance`` (module docstring, step 3): each
    cut the one of the two through the deepest pocket whose pieces turn into fewer parts
    (then: that leaves the shallower pockets); pieces left within half the tolerance of the
    others are dropped. None when that takes more than :data:`MAX_PIECES`."""
    done: list = []
    todo = [g for g in getattr(section, "geoms", [section]) if g.area > 0.0]
    while todo:
        piece = todo.pop()
        depth, at = _pocket(piece)
        if depth <= tolerance:
            done.append(piece)
        else:
            ways = _split(piece, at)
            if not ways:
                return None
            todo += min(ways, key=lambda parts: (sum(_estimate(g, tolerance) for g in parts),
                                                 max(_pocket(g)[0] for g in parts), len(parts)))
        if len(done) + len(todo) > MAX_PIECES:
            return None
    kept = list(done)
    for piece in sorted(done, key=lambda g: g.area):  # the smallest first
        rest = [g for g in kept if g is not piece]
        if _redundant(piece, rest, tolerance):
            kept = rest
    return kept


def _revolve(profile: Profile, rz: np.ndarray, k: np.ndarray) -> np.ndarray:
    """The points of the (r, z) polygon ``rz`` turned to the profile's angles of index ``k``,
    each following its angle's radii (:meth:`Profile.warp`)."""
    r = profile.warp(k, rz)
    a = profile.angles[k][:, None]
    c = profile.center
    return np.stack([c[0] + r * np.cos(a), c[1] + r * np.sin(a),
                     np.broadcast_to(rz[:, 1], r.shape)], axis=-1).reshape(-1, 3)


def _inner_reach(rz: np.ndarray) -> float:
    """How far a chord's sagitta across the piece's inner side stands off it, per unit of the
    radial sagitta: per edge facing the axis, ``r |n_r|`` (``n_r`` the radial part of its
    outward normal; a vertical wall takes the whole chord, a plate's shallow rim a fraction)."""
    closed = np.vstack([rz, rz[:1]])
    d = np.diff(closed, axis=0)
    length = np.hypot(d[:, 0], d[:, 1])
    ok = length > 0
    # Counter-clockwise ring (shapely's orient): outward normal (dz, -dr) / length.
    n_r = np.where(ok, d[:, 1] / np.where(ok, length, 1.0), 0.0)
    facing = n_r < 0.0
    if not facing.any():
        return 0.0
    return float((np.maximum(closed[:-1, 0], closed[1:, 0])[facing] * -n_r[facing]).max())


def _sectors(rz: np.ndarray, tolerance: float, angles: int = PROFILE_ANGLES) -> int:
    """The fewest sectors (each spanning whole steps of ``angles`` rays) whose centred chord
    across the piece's inner side keeps within ``CHORD_SHARE tolerance`` of it on both sides:
    the chord across a sector of half-angle ``t``, centred (:func:`_centred`), stands
    ``r tan^2(t / 2)`` off the arc of radius ``r``."""
    reach = _inner_reach(rz)
    allowance = CHORD_SHARE * tolerance
    if reach <= allowance:
        return MIN_SECTORS
    widest = 4.0 * np.arctan(np.sqrt(allowance / reach))  # the widest sector's angle
    steps = max(1, int(np.floor(widest / (2.0 * np.pi / angles))))
    return max(MIN_SECTORS, int(np.ceil(angles / steps)))


def _centred(profile: Profile, rz: np.ndarray, angle: float) -> np.ndarray:
    """``rz`` with the points of its inner side moved out so that the chord across ``angle``
    (rad, the widest sector's) runs as far inside the wall at its ends as outside it in its
    middle, ``r tan^2(angle / 4)`` (never past the middle of the wall). Points on the outer
    side stay."""
    r, z = rz[:, 0], rz[:, 1]
    r_in = np.interp(z, profile.z, profile.r_in)
    r_out = np.interp(z, profile.z, profile.r_out)
    inner = 1.0 - np.clip((r - r_in) / np.maximum(r_out - r_in, 1e-9), 0.0, 1.0)
    shift = np.minimum(r * np.tan(0.25 * angle) ** 2, 0.5 * (r_out - r_in))
    return np.column_stack([r + inner * shift, z])


def _beyond(parts: list[np.ndarray], surface: SurfaceQuery, tolerance: float, seed: int) -> float:
    """Share of the hulls' area of ``parts`` more than ``tolerance`` outside ``surface``."""
    hulls = [trimesh.convex.convex_hull(p) for p in parts]
    return part_fit(hulls, surface, tolerance, seed, coverage=False).excess_share


def _spread(indices: np.ndarray, count: int) -> np.ndarray:
    """At most ``count`` of ``indices``, the first and the last among them, evenly spread."""
    if len(indices) <= count:
        return indices
    return indices[np.unique(np.round(np.linspace(0, len(indices) - 1, max(count, 2))).astype(int))]


def profile_parts(mesh: trimesh.Trimesh, tolerance: float, max_parts: int, max_vertices: int,
                  surface: SurfaceQuery | None = None, seed: int = 0) -> list[np.ndarray] | None:
    """The convex parts of a body built from its profile about a vertical axis (module
    docstring).

    Args:
        mesh: A closed mesh, upright (its axis along z, as a completion's object frame is).
        tolerance: Largest distance (m) a part may stand outside the solid: each profile
            piece's pocket and each sector's chord.
        max_parts: More parts than this is no construction.
        max_vertices: Points per part are kept near this (a piece's outline is simplified to
            a quarter of the tolerance and turned to as many angles as that allows), so that
            capping its hull to the engines' vertex limit has little left to do.
        surface: ``mesh``'s :class:`SurfaceQuery`: with it, a wall's sectors are multiplied
            while more than :data:`SECTOR_EXCESS_SHARE` of their area stands beyond the
            tolerance.
        seed: Seed of the surface samples.

    Returns:
        Each part's points (hulls to be taken), or None when the mesh has no axis or no
        profile, or it needs more than ``max_parts`` parts.
    """
    from shapely.geometry.polygon import orient

    profile = read_profile(mesh, tolerance, seed)
    if profile is None:
        return None
    pieces = profile_pieces(profile.section(), tolerance)
    if pieces is None:
        return None
    every = np.arange(len(profile.angles))
    parts: list[np.ndarray] = []
    for piece in pieces:
        outline = piece.simplify(tolerance * OUTLINE_SIMPLIFY, preserve_topology=True)
        rz = np.asarray(orient(outline, 1.0).exterior.coords)[:-1]
        off_axis = max(1, int((rz[:, 0] > AXIS_TOUCH).sum()))
        if rz[:, 0].min() <= AXIS_TOUCH:
            # A floor or a body is turned whole, but in AXIS_PIECE_SECTORS wedges: each pair
            # of convex parts touches at one point in MuJoCo and Drake, and a flat base that
            # is one part rests on one point.
            bounds = np.round(np.linspace(0, len(every), AXIS_PIECE_SECTORS + 1)).astype(int)
            for a, b in itertools.pairwise(bounds):
                wedge = every[np.arange(a, b + 1) % len(every)]
                parts.append(_revolve(profile, rz, _spread(wedge, max(MIN_TURN_ANGLES // AXIS_PIECE_SECTORS + 1,
                                                                      max_vertices // off_axis))))
            continue
        sectors = _sectors(rz, tolerance)
        ring, share = None, np.inf
        while True:
            if sectors > MAX_SECTORS:
                if ring is None:
                    return None
                break
            # Sector bounds on the rays' angles, as evenly as they fall.
            bounds = np.round(np.linspace(0, len(every), sectors + 1)).astype(int)
            centred = _centred(profile, rz, float(np.diff(bounds).max()) * 2.0 * np.pi / len(every))
            trial = [_revolve(profile, centred, _spread(every[np.arange(a, b + 1) % len(every)],
                                                        max(2, max_vertices // off_axis)))
                     for a, b in itertools.pairwise(bounds)]
            if surface is None:
                ring = trial
                break
            # The chord is measured, not only predicted: a wall that is not a clean cone (a
            # curved or a dented one) stands off its chord farther than the formula says. What
            # more sectors do not bring down is the profile's own departure from the mesh (a
            # slit it bridges): the fit of all the parts judges that.
            beyond = _beyond(trial, surface, tolerance, seed)
            if ring is not None and beyond > SECTOR_PROGRESS * share:
                break
            ring, share = trial, beyond
            if beyond <= SECTOR_EXCESS_SHARE:
                break
            sectors = max(sectors + 1, int(np.ceil(sectors * SECTOR_GROWTH)))
        parts += ring
        if len(parts) > max_parts:
            return None
    return parts if len(parts) <= max_parts else None


def residual_parts(points: np.ndarray, surface: SurfaceQuery, tolerance: float, budget: int,
                   seed: int = 0) -> list[np.ndarray] | None:
    """Parts for what a body's profile leaves out (a mug's handle), from the surface points it
    does not cover: each cluster of them is hulled and halved across its longest axis until
    its hulls keep to ``tolerance`` (the same measure as the sectors'); clusters of fewer than
    :data:`RESIDUAL_MIN_POINTS` points are left (within the coverage the caller allows).

    Returns:
        The parts' points, or None when they would take more than ``budget`` parts.
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    if len(points) < RESIDUAL_MIN_POINTS:
        return []
    pairs = cKDTree(points).query_pairs(RESIDUAL_LINK, output_type="ndarray")
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(len(points),) * 2)
    _, label = connected_components(graph, directed=False)
    parts: list[np.ndarray] = []
    todo = [points[label == k] for k in np.unique(label) if (label == k).sum() >= RESIDUAL_MIN_POINTS]
    while todo:
        piece = todo.pop()
        if len(piece) < RESIDUAL_MIN_SPLIT or _beyond([piece], surface, tolerance, seed) <= SECTOR_EXCESS_SHARE:
            parts.append(piece)
        else:
            centre = piece.mean(axis=0)
            axis = np.linalg.svd(piece - centre, full_matrices=False)[2][0]
            side = (piece - centre) @ axis
            cut = float(np.median(side))
            todo += [piece[side <= cut], piece[side > cut]]
        if len(parts) + len(todo) > budget:
            return None
    return parts
