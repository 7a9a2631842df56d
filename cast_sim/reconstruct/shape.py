"""Single-view shape completion: a watertight mesh of the whole object from one RGB-D view.

The method is space carving on a world-frame voxel grid, completed by shape priors:

1. The object's depth pixels are lifted to world points; the support height below
   it is the plane z = 0 or the top of another object seen under and around it.
2. Carving: a voxel is *empty* when the camera saw through it (it projects to a
   pixel whose observed depth is beyond it, whoever's pixel it is). The hidden
   volume under each visible top reaches down to the support ("support below").
   Cavities (holes in the top view through which free space was seen) stay open
   down to a floor as thick as the wall around them.
3. Priors fill what the view could not see (behind occluders, behind the object):
   an ellipsoid (a fruit: the one prior rounded underneath), rotational symmetry
   about a vertical axis, a box, mirror symmetry about a vertical plane, or a vertical
   extrusion; and, for a flat object leaning on another
   (a book against a box), a box tilted to its visible faces instead of a wedge filled
   down from them to the table. Each candidate is scored by how well it
   explains the observations and the best acceptable one is kept; otherwise the
   plain carving is used. No candidate may fill observed free space.
4. Cleanup (largest component, interior voids filled), marching cubes, Taubin
   smoothing, quadric simplification while staying watertight.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Mapping
from dataclasses import dataclass

import numpy as np
import trimesh
from scipy import ndimage
from skimage.morphology import convex_hull_image

from cast_sim.decimate import decimate_watertight
from cast_sim.diagnostics import Diagnostics
from cast_sim.errors import InputError, ReconstructError
from cast_sim.geometry import backproject_pixels, ransac_plane
from cast_sim.reconstruct.options import CompletionOptions
from cast_sim.reconstruct.voxels import (
    Grid,
    clean,
    column_field,
    column_tops,
    free_space,
    inside,
    project,
    surface_distance,
    to_mesh,
)

log = logging.getLogger(__name__)

# Tuned constants of the completion (lengths in voxels where they say so).


TIE_SCORE = 0.01
"""Priors scoring within this of the best one tie with it (the earlier in the order wins)."""

MAX_VOXELS = 8_000_000
"""Largest voxel grid one object may use (memory and time stay bounded)."""

BASE_BAND = 0.6
"""Downward-facing surface within this many voxels of the support is its flat base."""

MIN_POINTS = 30
"""Fewer visible depth points than this cannot be completed meaningfully."""

MIN_VOXELS = 8
"""A completion left with fewer occupied voxels than this is no object (a wrong mask)."""

ADAPTIVE_VOXELS = 48.0
"""With ``voxel_size=None`` the voxel is the object's largest extent over this ..."""
MIN_ADAPTIVE_VOXEL_M = 0.002
"""... and at least this many metres."""

SCORE_SAMPLES = 4000
"""Visible points (subsampled) a candidate shape is scored on."""
NEAR_SURFACE_VOXELS = 1.5
"""A visible point within this many voxels of a candidate's surface is explained by it."""

FIRM_RING = 0.03
"""A ring of the rotational prior is empty when more than this share of it is firmly seen empty."""

MIN_TILT_DEG = 8.0
"""A box is a tilted box's only when none of its axes is within this of the vertical; an
upright box is the other priors' to complete."""

BENEATH_SHARE = 0.5
"""A support seen only beneath an object: at least this share of its points near the object's
bottom lie in the object's own columns, under the object's points there..."""
BENEATH_MIN_POINTS = 30
"""...and at least this many of them..."""
BENEATH_MEETS = 0.25
"""...and in at least this share of those columns its top is within two voxels of the
object's lowest point (the band's top edge meets the object's bottom edge; a face seen at
an angle spreads over the columns behind that edge, lower down)."""
BIG = 1e9
"""A finite stand-in for "no point here" in height maps, so grey filters stay exact."""

AXIS_SECTORS = 32
"""Angular sectors in which the wall-axis fit keeps each layer's outermost seen point."""
AXIS_ROUNDS = 3
"""Rounds of the wall-axis fit (each re-picks the outermost points about the new centre)."""
AXIS_MAX_RMS = 0.25
"""The wall-axis fit stands only when the walls' points lie on its circles to this RMS
(voxels). Clean walls of revolution fit to about a tenth of a voxel; where some layers'
outermost seen points are an inner wall (the far inside of a bowl, its outside hidden) the
circles disagree by the wall's thickness, and the footprint's circle is the better axis."""

TAUBIN_LAMBDA = 0.5
"""Shrink step of the Taubin smoothing of a carved surface (a Laplacian step of this size)."""
TAUBIN_NU = 0.53
"""Inflate step of the Taubin smoothing: slightly larger than ``TAUBIN_LAMBDA``, so a pair of
steps removes the voxel steps without shrinking the surface (trimesh subtracts it)."""
TAUBIN_STEPS = 4
"""Taubin steps (alternating shrink and inflate: an even count ends on an inflate)."""

DOMINANT_PLANE_TRIALS = 200
"""RANSAC hypotheses per face of the tilted-box prior (on at most 3000 sampled points)."""


@dataclass(frozen=True)
class Completion:
    """A completed object.

    Attributes:
        mesh_world: Watertight, manifold mesh in the world frame (z up, support at z = 0).
        method: ``"carve"`` or ``"carve+<prior>"``; recorded in scene.json ``completion``.
        visible_points: How many depth points of this object were used.
        score: Agreement of the chosen shape with the view, in [0, 1]: the fraction of
            visible points within 1.5 voxels of the completed surface, times the fraction
            of the prior's raw (uncarved) volume that does not lie in observed free space.
            For plain carving the second factor is 1.
        warnings: Problems met on the way (already logged), for the glue to record in the Scene.
    """

    mesh_world: trimesh.Trimesh
    method: str
    visible_points: int
    score: float
    warnings: tuple[str, ...] = ()


@dataclass(frozen=True)
class _View:
    """Everything the carving and the priors need about one object in one view."""

    grid: Grid
    points: np.ndarray  # visible world points of the object, N x 3
    seen: np.ndarray  # fraction of each voxel observed as free space
    empty: np.ndarray  # seen > 0.5
    field: np.ndarray  # carving as an occupancy fraction (support below, cavities open, free space out)
    carve: np.ndarray  # field >= 0.5
    top_z: float  # robust top height of the object
    hidden_tops: np.ndarray  # M x 3 tops given to columns hidden under objects resting on this one
    wall: float  # estimated wall/floor thickness of cavities, metres (0 = no cavity)
    firm_empty: np.ndarray  # empty and more than one voxel from the carving (see _contradiction)
    others: np.ndarray  # visible world points of every other object, M x 3
    other_ids: np.ndarray  # their mask ids, M
    pixel: float  # one pixel's footprint at the object's median range, metres


def complete_object(mask_id: int, masks: np.ndarray, depth: np.ndarray, K: np.ndarray,
                    world_from_camera: np.ndarray,
                    options: CompletionOptions = CompletionOptions(),
                    neighbours: dict[int, trimesh.Trimesh] | None = None) -> Completion:
    """Complete one object's shape from a single RGB-D view.

    Args:
        mask_id: The object's id in ``masks``.
        masks: H x W uint16 instance masks of all objects (0 = background).
        depth: H x W float32 metres along camera z (NaN = missing).
        K: 3 x 3 camera intrinsics.
        world_from_camera: 4 x 4 OpenCV camera -> world (z up, support plane z = 0).
        options: Completion options.
        neighbours: Other objects' completed meshes (world frame) by mask id. Hidden
            volume this object's prior fills inside one of them goes to whichever of the
            two has visible points nearer (see :func:`_contested`).

    Returns:
        The completed mesh with the chosen method and its score.

    Raises:
        InputError: On mismatched image sizes, or a voxel grid too large.
        ReconstructError: When the object has too few depth points or the result is degenerate.
    """
    if masks.shape != depth.shape:
        raise InputError(None, f"masks {masks.shape} and depth {depth.shape} must have the same size")
    rng = np.random.default_rng(options.seed)
    view = _object_view(mask_id, masks, depth, K, world_from_camera, options)
    method, score, occupied = _choose_shape(mask_id, view, options, rng)
    occupied = occupied & ~(_above_hidden_tops(view) & ~view.carve)
    if neighbours:
        occupied = occupied & ~_contested(view, occupied, neighbours)
    occupied = clean(occupied)
    if occupied.sum() < MIN_VOXELS:
        raise ReconstructError(f"object {mask_id}: completion left fewer than {MIN_VOXELS} voxels "
                               f"(voxel {view.grid.voxel * 1000:.1f} mm); is the mask right?")
    diag = Diagnostics(log)
    mesh = _finish(to_mesh(_occupancy_field(view, occupied), view.grid), view.grid.origin[2], view.grid.voxel,
                   options.max_faces, diag)
    return Completion(mesh_world=mesh, method=method, visible_points=len(view.points), score=float(score),
                      warnings=tuple(f"object {mask_id}: {w}" for w in diag.messages))


def _object_view(mask_id: int, masks: np.ndarray, depth: np.ndarray, K: np.ndarray,  # noqa: N803
                 world_from_camera: np.ndarray, options: CompletionOptions) -> _View:
    """The carved view of one object, its grid reaching down to a round object's own bottom.

    A round object touches its support at its lowest point, which the ellipsoid fit
    gives; the support read from around it is no floor there (around a fruit in a bowl
    it is the bowl's wall, above the floor the fruit rests on), and a grid starting at
    that support would cut the fruit's underside off flat.
    """
    view = _carve(mask_id, masks, depth, K, world_from_camera, options)
    if "ellipsoid" in options.priors and (fit := _fit_ellipsoid(view.points, view.grid.voxel)) is not None:
        bottom = float(fit[0][2] - 1.0 / np.sqrt(fit[1][2, 2]))
        if bottom < view.grid.origin[2] - view.grid.voxel:
            view = _carve(mask_id, masks, depth, K, world_from_camera, options, support=max(bottom, 0.0))
    return view


def _choose_shape(mask_id: int, view: _View, options: CompletionOptions,
                  rng: np.random.Generator) -> tuple[str, float, np.ndarray]:
    """The best acceptable prior's (method, score, occupancy), else the plain carving's.

    A prior is acceptable when its score reaches ``options.min_score`` and it fills at most
    ``options.max_contradiction`` of observed free space. Near-ties (within
    :data:`TIE_SCORE`) go to the earlier prior in ``options.priors`` (the more specific one).
    """
    candidates: list[tuple[float, str, np.ndarray]] = []
    carve_score = _score(view, view.carve, None, rng)
    for name in options.priors:
        raw, occupied = _PRIOR_BUILDERS[name](view)
        if raw is None or not occupied.any():
            continue
        s = _score(view, occupied, raw, rng)
        log.debug("object %d: prior %s score %.3f", mask_id, name, s)
        if s >= options.min_score and _contradiction(view, raw) <= options.max_contradiction:
            candidates.append((s, name, occupied))
    if not candidates:
        return "carve", carve_score, view.carve
    best = max(c[0] for c in candidates)
    s, name, occupied = next(c for c in candidates if c[0] >= best - TIE_SCORE)
    return f"carve+{name}", s, occupied


def _occupancy_field(view: _View, occupied: np.ndarray) -> np.ndarray:
    """The occupancy fraction marching cubes meshes, for the chosen voxels.

    Observed voxels keep their partial occupancy so the surface lands between voxel
    centres where the view put it; prior-filled ones are solid unless partly seen through,
    and ramp down through the top layer so the surface lands at the seen top height, not
    up to half a voxel above it (where an object resting on this one would be lifted).
    Carved voxels the chosen shape leaves out are empty: kept just under the iso-level,
    they would pull the surface most of a voxel out to their centres.
    """
    ramp = np.clip(0.5 + (view.top_z - view.grid.axis(2)) / view.grid.voxel, 0.0, 1.0)[None, None, :]
    field = np.where(occupied, np.where(view.carve, view.field, np.minimum(1.0 - view.seen, ramp)),
                     np.where(view.carve, 0.0, view.field))
    field[~ndimage.binary_dilation(occupied)] = 0.0
    return field


# ----------------------------------------------------------------------------- carving


def _carve(mask_id: int, masks: np.ndarray, depth: np.ndarray, K: np.ndarray,
           world_from_camera: np.ndarray, options: CompletionOptions, support: float | None = None) -> _View:
    valid = np.isfinite(depth) & (depth > 0)
    own = (masks == mask_id) & valid
    n = int(own.sum())
    if n < MIN_POINTS:
        raise ReconstructError(f"object {mask_id}: only {n} pixels with depth in its mask "
                               f"(need at least {MIN_POINTS})")
    points = _lift(own, depth, K, world_from_camera)
    other_pix = (masks != mask_id) & (masks != 0) & valid
    others = _lift(other_pix, depth, K, world_from_camera)
    other_ids = masks[other_pix]  # boolean indexing visits pixels in _lift's (row-major) order

    lo, hi = np.percentile(points, 0.5, axis=0), np.percentile(points, 99.5, axis=0)
    extent_xy = float(max(hi[0] - lo[0], hi[1] - lo[1]))
    z_min_own = float(lo[2])
    voxel = _voxel_size(lo, hi, options)
    # The grid reaches under what rests on this object: it hides the rest of this one.
    resting = _resting_here(points, others, other_ids, options)
    for oid in resting:
        upper = others[other_ids == oid]
        lo[:2] = np.minimum(lo[:2], np.percentile(upper[:, :2], 0.5, axis=0))
        hi[:2] = np.maximum(hi[:2], np.percentile(upper[:, :2], 99.5, axis=0))
    if support is None:
        support = _support_height(points, others, other_ids, z_min_own, voxel)
    points = points[points[:, 2] >= support - voxel]
    top_z = float(np.percentile(points[:, 2], 99.5))
    if resting:  # its top is hidden under their bottoms, which its seen band reaches up to
        top_z = max(top_z, *resting.values())

    margin = 0.25 * max(extent_xy, top_z - support) + 2 * voxel
    origin = np.array([lo[0] - margin, lo[1] - margin, support])
    size = np.array([hi[0] + margin, hi[1] + margin, top_z + voxel]) - origin
    shape = tuple(int(s) for s in np.maximum(np.ceil(size / voxel), 1).astype(int))
    if np.prod(shape) > MAX_VOXELS:
        raise InputError(None, f"object {mask_id}: a {voxel * 1000:.2f} mm voxel gives a {shape} grid "
                               f"(more than {MAX_VOXELS} voxels); set a larger completion voxel_size or None")
    grid = Grid(origin=origin, voxel=float(voxel), shape=shape)  # type: ignore[arg-type]

    seen = free_space(grid, depth, K, world_from_camera, margin=0.5 * voxel,
                      floor=_sees_floor(mask_id, masks, depth, K, world_from_camera, support, 0.5 * voxel))
    empty = seen > 0.5
    # Gaps between depth samples on the object, in sub-columns: one pixel's footprint at its range.
    pixel = float(np.median(depth[own])) / float(K[0, 0])
    closing = int(np.ceil(1.5 * pixel / (voxel / 2)))
    sub_tops = column_tops(grid, points, closing, sub=2)
    height_px, width_px = depth.shape

    def behind(oid: int, pts: np.ndarray) -> np.ndarray:
        rows, cols, z, ok = project(pts, K, world_from_camera, width_px, height_px)
        d = depth[rows, cols]
        return ok & (masks[rows, cols] == oid) & np.isfinite(d) & (d < z - 0.5 * voxel)

    sub_tops, hidden_tops = _fill_under_occluders(grid, sub_tops, others, other_ids, closing, support, top_z,
                                                  behind, resting)
    cavities = _open_cavities(grid, sub_tops, empty)
    field = column_field(grid, cavities.sub_tops) * (1.0 - seen)
    carve = field >= 0.5
    firm_empty = empty & ~ndimage.binary_dilation(carve, structure=np.ones((3, 3, 3), bool))
    return _View(grid=grid, points=points, seen=seen, empty=empty, field=field, carve=carve,
                 top_z=top_z, hidden_tops=hidden_tops, wall=cavities.wall, firm_empty=firm_empty,
                 others=others, other_ids=other_ids, pixel=pixel)


def _contested(view: _View, occupied: np.ndarray, neighbours: dict[int, trimesh.Trimesh]) -> np.ndarray:
    """Voxels the prior filled that a neighbour's completion holds and its view explains better.

    Two objects completed one at a time can both fill the same hidden space (a box's
    unseen back and a plate's unseen rim behind it), and the overlap comes out as an
    interpenetration that the correction can only remove by moving both, visible
    surfaces and all. The carving (what lies under this object's own visible tops)
    is never given up; of the rest, a voxel inside a neighbour's mesh goes to the
    object whose visible points are nearer.
    """
    from scipy.spatial import cKDTree

    g = view.grid
    candidates = occupied & ~view.carve
    idx = np.argwhere(candidates)
    lost = np.zeros_like(occupied)
    if not len(idx):
        return lost
    centres = g.origin + (idx + 0.5) * g.voxel
    own = cKDTree(view.points).query(centres)[0]
    taken = np.zeros(len(idx), bool)
    for mask_id, mesh in neighbours.items():
        pts = view.others[view.other_ids == mask_id]
        lo, hi = mesh.bounds
        near = np.all((centres >= lo) & (centres <= hi), axis=1) & ~taken
        if not len(pts) or not near.any():
            continue
        sel = np.flatnonzero(near)[inside(mesh, centres[near])]
        taken[sel] = cKDTree(pts).query(centres[sel])[0] < own[sel]
    lost[tuple(idx[taken].T)] = True
    return lost


def _above_hidden_tops(view: _View) -> np.ndarray:
    """Voxels above the filled top of the columns hidden under an object resting on this one.

    The priors fill up to the object's top height, but an object resting on it has its
    bottom there: on noisy depth the robust top height (the 99.5th percentile of the
    points) lies above the true top, and a prior filled up to it would reach into the
    object standing on it.
    """
    g = view.grid
    above = np.zeros(g.shape, bool)
    if not len(view.hidden_tops):
        return above
    cap = column_tops(g, view.hidden_tops, closing=0, sub=1)
    hidden = np.isfinite(cap)
    above[hidden] = g.axis(2)[None, :] > cap[hidden][:, None]
    return above


def _sees_floor(mask_id: int, masks: np.ndarray, depth: np.ndarray, K: np.ndarray,
                world_from_camera: np.ndarray, height: float, tolerance: float) -> np.ndarray:
    """Pixels outside the object's mask whose observed point lies within ``tolerance`` of
    ``height`` (metres): the table, or the top of the object this one rests on, seen around it
    (:func:`cast_sim.reconstruct.voxels.free_space` judges their rays by height)."""
    pixels = (masks != mask_id) & np.isfinite(depth) & (depth > 0)
    floor = np.zeros(depth.shape, bool)
    floor[pixels] = np.abs(_lift(pixels, depth, K, world_from_camera)[:, 2] - height) <= tolerance
    return floor


def _lift(pixels: np.ndarray, depth: np.ndarray, K: np.ndarray, world_from_camera: np.ndarray) -> np.ndarray:
    rows, cols = np.nonzero(pixels)
    cam = backproject_pixels(rows, cols, depth[rows, cols].astype(np.float64), K)
    return cam @ world_from_camera[:3, :3].T + world_from_camera[:3, 3]


def _support_height(points: np.ndarray, others: np.ndarray, other_ids: np.ndarray, z_min_own: float,
                    voxel: float) -> float:
    """Height the object's hidden volume reaches down to: z = 0 or the top of an object below.

    Other objects' points count when they lie under or just around the object's
    footprint and no higher than the object's lowest visible point (plus a tolerance):
    a support seen around the object (a plate under a mug), or one seen only beneath it
    (:func:`_support_beneath`: a crate under a crate of the same size).
    """
    if len(others) == 0:
        return 0.0
    tol = 2.0 * voxel
    beneath = _support_beneath(points, others, other_ids, z_min_own, voxel)
    if beneath is not None:
        return beneath
    extent = float((points[:, :2].max(0) - points[:, :2].min(0)).max())
    ring = int(np.ceil(max(4 * voxel, 0.15 * extent) / voxel))  # the view shows the lower top only around
    lo, hi = points[:, :2].min(0) - (ring + 1) * voxel, points[:, :2].max(0) + (ring + 1) * voxel
    near = np.all((others[:, :2] >= lo) & (others[:, :2] <= hi), axis=1) & (others[:, 2] <= z_min_own + tol)
    if near.sum() < 10:
        return 0.0
    # Keep only points under the footprint or in a ring around it.
    cells = np.floor((points[:, :2] - lo) / voxel).astype(int)
    foot = np.zeros(tuple(np.floor((hi - lo) / voxel).astype(int) + 1), bool)
    foot[cells[:, 0], cells[:, 1]] = True
    # The footprint's convex hull, not just its filled holes: where an object standing on
    # this one hides it (a mug on a plate) and something beside it hides its rim (a bottle
    # touching the plate), the hidden part is no hole, and the mug's lower wall, all around
    # the plate's centre, counted as a support under the plate.
    inner = ndimage.binary_fill_holes(ndimage.binary_closing(foot)) | convex_hull_image(foot)
    foot = ndimage.binary_dilation(inner, iterations=ring)
    oc = np.floor((others[near, :2] - lo) / voxel).astype(int)
    ok = np.all((oc >= 0) & (oc < foot.shape), axis=1)
    below = others[near][ok][foot[oc[ok, 0], oc[ok, 1]]]
    if len(below) < 10:
        return 0.0
    # A support shows around the object; an object merely in front (hiding the bottom)
    # shows on one side only. Ask for at least 7 of 16 directions around the footprint,
    # counting only what lies outside it: an object standing on this one (a mug in the
    # middle of a plate whose lower rim is hidden) is all inside the footprint, in
    # every direction from its centre, and is no support.
    oc = np.floor((below[:, :2] - lo) / voxel).astype(int)
    outside = below[~inner[oc[:, 0], oc[:, 1]]]
    d = outside[:, :2] - points[:, :2].mean(0)
    sectors = np.floor((np.arctan2(d[:, 1], d[:, 0]) + np.pi) / (2 * np.pi) * 16).astype(int) % 16
    covered = int((np.bincount(sectors, minlength=16) >= 2).sum())
    log.debug("support candidates: %d points in %d/16 directions", len(below), covered)
    if covered < 7:
        return 0.0
    return float(np.clip(np.percentile(below[:, 2], 90), 0.0, max(z_min_own, 0.0)))


def _support_beneath(points: np.ndarray, others: np.ndarray, other_ids: np.ndarray, z_min_own: float,
                     voxel: float) -> float | None:
    """The object's lowest seen height when another object is seen right beneath it
    (:func:`_rests_on`); the support's top is hidden, and the object resting on it says
    where it is."""
    near = others[:, 2] <= z_min_own + 2.0 * voxel
    for oid in np.unique(other_ids[near]):
        if _rests_on(points, z_min_own, others[near & (other_ids == oid)], voxel):
            log.debug("support beneath: object %d", oid)
            return max(z_min_own, 0.0)
    return None


def _resting_here(points: np.ndarray, others: np.ndarray, other_ids: np.ndarray,
                  options: CompletionOptions) -> dict[int, float]:
    """The other objects that rest on this one by :func:`_rests_on` (a crate on a crate),
    judged at the other's own voxel size as its completion judges its support, with their
    bottom heights (the height their completion takes as its support)."""
    resting: dict[int, float] = {}
    lo, hi = points[:, :2].min(0), points[:, :2].max(0)
    for oid in np.unique(other_ids):
        upper = others[other_ids == oid]
        if len(upper) < MIN_POINTS or not _overlap_xy(upper, lo, hi, options):
            continue
        voxel = _voxel_size(np.percentile(upper, 0.5, axis=0), np.percentile(upper, 99.5, axis=0), options)
        z_min = float(np.percentile(upper[:, 2], 0.5))
        if _rests_on(upper, z_min, points[points[:, 2] <= z_min + 2.0 * voxel], voxel):
            resting[int(oid)] = max(z_min, 0.0)
    return resting


def _overlap_xy(upper: np.ndarray, lo: np.ndarray, hi: np.ndarray, options: CompletionOptions) -> bool:
    """Whether ``upper``'s points come within one of its voxels of the box ``lo``-``hi`` in x
    and y: :func:`_rests_on` finds nothing under an object that does not (a cheap test first,
    so that the pairs of a cluttered scene cost little). The voxel bound uses the points'
    full extent, never smaller than the percentile extent :func:`_voxel_size` uses."""
    u_lo, u_hi = upper[:, :2].min(0), upper[:, :2].max(0)
    extent = max(float((u_hi - u_lo).max()), float(upper[:, 2].max()))
    pad = max(options.voxel_size or 0.0, MIN_ADAPTIVE_VOXEL_M, extent / ADAPTIVE_VOXELS)
    return bool(np.all(u_lo - pad <= hi) and np.all(lo <= u_hi + pad))


def _voxel_size(lo: np.ndarray, hi: np.ndarray, options: CompletionOptions) -> float:
    """The completion's voxel for an object whose seen points span ``lo``-``hi`` (their 0.5th
    and 99.5th percentiles): ``options.voxel_size``, or :data:`ADAPTIVE_VOXELS` across its
    larger seen extent (width or height above the table)."""
    extent = max(float(hi[0] - lo[0]), float(hi[1] - lo[1]), float(hi[2]))
    return options.voxel_size or max(MIN_ADAPTIVE_VOXEL_M, extent / ADAPTIVE_VOXELS)


def _rests_on(upper: np.ndarray, z_min_upper: float, lower: np.ndarray, voxel: float) -> bool:
    """Whether the object seen as ``upper`` points rests on the one seen as ``lower`` points
    (those near the upper's bottom), though the lower shows no ring around it.

    A support about as wide as what rests on it shows only as a band below it, on the side
    the camera sees: its points lie in the upper object's own columns, under the upper's
    lowest point there, and along the band's top edge reach up to it (within a column). An
    object merely in front (hiding the bottom) stands in columns of its own; one the upper
    leans over (a box under a leaning book) lies far below it.
    """
    if len(lower) < BENEATH_MIN_POINTS:
        return False
    lo = upper[:, :2].min(0)
    cells = np.floor((upper[:, :2] - lo) / voxel).astype(np.int64)
    lowest = np.full(tuple(cells.max(0) + 1), np.inf)
    np.minimum.at(lowest, (cells[:, 0], cells[:, 1]), upper[:, 2])
    oc = np.floor((lower[:, :2] - lo) / voxel).astype(np.int64)
    inside = np.all((oc >= 0) & (oc < lowest.shape), axis=1)
    under = np.zeros(len(lower), bool)
    above = lowest[oc[inside, 0], oc[inside, 1]]
    under[inside] = np.isfinite(above) & (above >= lower[inside, 2])
    if under.sum() < BENEATH_MIN_POINTS or under.mean() < BENEATH_SHARE:
        return False
    # The lowest point within a column of each, so a support a voxel narrower still meets
    # the sides of what overhangs it.
    nearby = ndimage.grey_erosion(np.where(np.isfinite(lowest), lowest, BIG), size=(3, 3), mode="nearest")
    gap = np.full(lowest.shape, np.inf)
    np.minimum.at(gap, (oc[under, 0], oc[under, 1]), nearby[oc[under, 0], oc[under, 1]] - lower[under, 2])
    gap = gap[np.isfinite(gap)]
    return bool(np.mean(gap <= 2.0 * voxel) >= BENEATH_MEETS)


def _fill_under_occluders(grid: Grid, sub_tops: np.ndarray, others: np.ndarray, other_ids: np.ndarray,
                          closing: int, support: float, top_z: float,
                          behind: Callable[[int, np.ndarray], np.ndarray] | None = None,
                          resting: Mapping[int, float] | None = None,
                          ) -> tuple[np.ndarray, np.ndarray]:
    """Extend the object under the objects resting on it (a mug on a plate), up to their bottom.

    The view cannot see the part of this object under an object standing on it, so
    those columns have no visible top; left empty they become a hole (or, when the
    occluder's shadow reaches the object's edge, a notch no prior closes) and the
    object on top rests on the hole's rim. They are filled to the object's own top
    around the occluder, but never above the occluder's lowest visible point: the
    occluder's bottom is there, so this object cannot reach higher. With ``behind``
    (which of some world points the view has behind a given object), the occluder's
    shadow gets that floor too: the columns inside this object's visible outline whose
    top, at that height, the occluder hides (under a fruit in a bowl whose near side a box
    hides, the bowl's floor continues on the fruit's far side instead of leaving a gap).
    An object in ``resting`` (id -> bottom height; seen resting on this one though it covers
    more than this one's visible outline: a crate on a crate of its size) is filled under
    wherever it is, up to that bottom.

    Returns:
        The sub-column tops with those columns filled, and the filled tops as
        world points (sub-column centres), for the priors that read visible tops.
    """
    resting = resting or {}
    sub = sub_tops.shape[0] // grid.shape[0]
    foot = np.isfinite(sub_tops)
    none = np.zeros((0, 3))
    if foot.sum() < 3 or len(others) == 0:
        return sub_tops, none
    from scipy.spatial import ConvexHull, QhullError
    from skimage.measure import points_in_poly

    own_cells = np.argwhere(foot)
    try:
        # A polygon test, not Delaunay.find_simplex: on integer cells lying exactly on
        # simplex edges find_simplex falls back to a brute-force walk, tens of seconds an object.
        hull = own_cells[ConvexHull(own_cells).vertices]
    except QhullError:
        return sub_tops, none
    sub_tops = sub_tops.copy()
    filled = np.zeros_like(foot)
    ring = max(2 * sub, 2)
    cell = grid.voxel / sub
    outline = np.zeros_like(foot)
    if behind is not None:
        every = np.argwhere(~foot)
        outline[tuple(every[points_in_poly(every, hull)].T)] = True
    for oid in np.unique(other_ids):
        pts = others[other_ids == oid]
        bottom = resting.get(int(oid), float(np.percentile(pts[:, 2], 1.0)))
        # Resting on this object: its bottom is above our support and not above our top.
        if not (support + grid.voxel <= bottom <= top_z + grid.voxel):
            continue
        occ = ndimage.binary_fill_holes(np.isfinite(column_tops(grid, pts, closing, sub=sub)))
        cells = np.argwhere(occ)
        if len(cells) < 4 or (int(oid) not in resting and np.mean(points_in_poly(cells, hull)) < 0.5):
            continue  # mostly beside this object, not on it
        around = ndimage.binary_dilation(occ, iterations=ring) & ~occ & foot
        if int(oid) in resting:
            height = bottom  # nothing of this one shows around it: its top is under the other's bottom
        elif around.sum() < 4:
            continue
        else:
            # The low end of what shows around it: a plate's floor is flat around its mug, but a
            # bowl's floor gives way to its wall close around a fruit, and a median would raise
            # the floor hidden under the fruit into a bump it rocks on.
            height = min(float(np.percentile(sub_tops[around], 10)), bottom)
        hidden = occ & ~foot
        # The shadow gets a floor only: what stands higher there (a bowl's far wall behind
        # the fruit) is the priors' to fill, so it is no hidden top capping them.
        shadow = np.zeros_like(foot)
        cand = np.argwhere(outline & ~occ & ~filled & ~np.isfinite(sub_tops))
        if len(cand):
            xyz = np.column_stack([grid.origin[:2] + (cand + 0.5) * cell, np.full(len(cand), height)])
            shadow[tuple(cand[behind(int(oid), xyz)].T)] = True
        if not (hidden | shadow).any():
            continue
        sub_tops[hidden | shadow] = height
        filled |= hidden
        log.debug("filled %d sub-columns under object %d and %d in its shadow to z = %.1f mm (its bottom %.1f mm)",
                  int(hidden.sum()), int(oid), int(shadow.sum()), height * 1e3, bottom * 1e3)
    cx, cy = np.nonzero(filled)
    tops = np.stack([grid.origin[0] + (cx + 0.5) * cell, grid.origin[1] + (cy + 0.5) * cell, sub_tops[cx, cy]], 1)
    return sub_tops, tops


@dataclass(frozen=True)
class _Cavities:
    sub_tops: np.ndarray  # column tops with cavity floors and filled gaps
    wall: float  # median wall thickness around the cavities, metres (0 = none)


def _open_cavities(grid: Grid, sub_tops: np.ndarray, empty: np.ndarray) -> _Cavities:
    """Holes in the top view: cavities get a floor, occlusion gaps get filled.

    A hole in the footprint through which free space was seen below the rim is a
    cavity (a mug seen from above): its hidden lower part stays empty down to a
    floor as thick as the thinnest wall around it. A hole with no free space seen
    (something lay across the top) is filled to the height of its rim.
    """
    sub = sub_tops.shape[0] // grid.shape[0]
    cell = grid.voxel / sub
    foot = np.isfinite(sub_tops)
    solid = ndimage.binary_fill_holes(foot)
    labels, n = ndimage.label(solid & ~foot)
    if n == 0:
        return _Cavities(sub_tops, 0.0)
    inward = ndimage.distance_transform_edt(solid) * cell
    z = grid.axis(2)
    walls = []
    sub_tops = sub_tops.copy()
    min_cells = (2 * sub) ** 2  # smaller holes are gaps between depth samples
    for k in range(1, n + 1):
        hole = labels == k
        ring = ndimage.binary_dilation(hole) & foot
        if hole.sum() < min_cells:
            sub_tops[hole] = np.median(sub_tops[ring]) if ring.any() else -np.inf
            continue
        rim = float(np.median(sub_tops[ring])) if ring.any() else float(z[-1])
        hx, hy = np.nonzero(hole)
        columns = np.unique(np.stack([hx // sub, hy // sub], 1), axis=0)
        seen = empty[columns[:, 0], columns[:, 1]][:, z < rim - grid.voxel].any(axis=1)
        if seen.mean() > 0.5:
            # Wall thickness all along the cavity's edge (median: robust to a handle's root);
            # distances are from sub-cell centres, so the wall ends half a cell earlier.
            edge = hole & ~ndimage.binary_erosion(hole)
            wall = float(max(np.median(inward[edge]) - 0.5 * cell, cell))
            walls.append(wall)
            # Where the floor shows beside the hidden part (a bowl seen from the side, its near
            # rim hiding the near part of its floor) it runs on under it at the height it shows.
            sub_tops[hole] = min(grid.origin[2] + wall, float(np.percentile(sub_tops[ring], 10)))
        else:
            sub_tops[hole] = rim
    return _Cavities(sub_tops, float(np.median(walls)) if walls else 0.0)


# ----------------------------------------------------------------------------- priors
# Each builder returns (raw prior volume or None when the prior does not apply,
# the candidate occupancy). Candidates never fill observed free space.


def _footprint(view: _View) -> np.ndarray:
    return view.carve.any(axis=2)


def _prior_rotational(view: _View) -> tuple[np.ndarray | None, np.ndarray]:
    """A solid of revolution about a vertical axis, its profile read from the seen points.

    Two estimates of the axis compete: the circle of the footprint's outline (right when the
    top or the rim is seen all round: cylinders, bowls) and the common centre of the seen
    walls' arcs, height by height (right when the footprint is only the seen front: a cone
    or a bottle's shoulder). The one whose solid more of the seen points lie on wins; near
    ties go to the walls' axis, which does not assume the outline was seen all round.
    """
    g = view.grid
    foot = ndimage.binary_fill_holes(_footprint(view))
    boundary = foot & ~ndimage.binary_erosion(foot)
    bx, by = np.nonzero(boundary)
    if len(bx) < 12:
        return None, view.carve
    fit = _fit_circle(np.stack([g.axis(0)[bx], g.axis(1)[by]], axis=1), g.voxel)
    if fit is None:
        return None, view.carve
    wall = _fit_wall_axis(view, *fit)
    best: tuple[float, np.ndarray, np.ndarray] | None = None
    for center, radius in ([wall] if wall is not None else []) + [fit]:
        raw, occupied = _revolve(view, center, radius)
        near = _near_surface(view, occupied, view.points)
        if best is None or near > best[0] + TIE_SCORE:
            best = (near, raw, occupied)
    return best[1], best[2]


def _fit_wall_axis(view: _View, center: np.ndarray, radius: float) -> tuple[np.ndarray, float] | None:
    """The vertical axis the seen walls turn about (centre, widest radius), starting from the
    footprint's circle ``center``/``radius``; None when the walls do not fit one.

    The outermost seen point per layer and angular sector (about the current centre) lies on
    the wall; ``x^2 + y^2 = 2 c . (x, y) + k_layer`` is linear in the centre ``c`` and one
    constant per layer. Points beyond the body (a handle) are left out. A round with too few
    layers or sectors, or residuals over :data:`AXIS_MAX_RMS`, ends the fit at the round before.
    """
    g, pts = view.grid, view.points
    layer = np.floor((pts[:, 2] - g.origin[2]) / g.voxel).astype(np.int64)
    fitted: tuple[np.ndarray, float] | None = None
    for _ in range(AXIS_ROUNDS):
        rel = pts[:, :2] - center
        rad = np.hypot(rel[:, 0], rel[:, 1])
        sector = np.floor((np.arctan2(rel[:, 1], rel[:, 0]) + np.pi) / (2 * np.pi) * AXIS_SECTORS).astype(np.int64)
        body = (rad <= radius + 1.5 * g.voxel) & (layer >= 0)
        cell = layer * AXIS_SECTORS + np.minimum(sector, AXIS_SECTORS - 1)
        order = np.lexsort((rad, cell))
        order = order[body[order]]
        last = np.r_[cell[order][1:] != cell[order][:-1], True]
        wall = order[last]  # the outermost point of each (layer, sector) cell
        layers, inverse, counts = np.unique(layer[wall], return_inverse=True, return_counts=True)
        if len(wall) < 12 or (counts >= 3).sum() < 3:
            break
        a = np.zeros((len(wall), 2 + len(layers)))
        a[:, :2] = 2 * pts[wall, :2]
        a[np.arange(len(wall)), 2 + inverse] = 1.0
        b = (pts[wall, :2] ** 2).sum(1)
        sol, *_ = np.linalg.lstsq(a, b, rcond=None)
        new_center = sol[:2]
        radii = np.sqrt(np.maximum(sol[2:] + new_center @ new_center, 0.0))
        res = np.abs(np.hypot(*(pts[wall, :2] - new_center).T) - radii[inverse])
        if np.sqrt(np.mean(res**2)) > AXIS_MAX_RMS * g.voxel:
            break
        center, radius = new_center, float(radii.max())
        fitted = (center, radius)
    return fitted


def _revolve(view: _View, center: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray]:
    """The rotational prior about ``center`` (raw solid, and the occupancy it gives)."""
    g = view.grid
    c = g.centers()
    r = np.hypot(c[..., 0] - center[0], c[..., 1] - center[1])
    rb = np.floor(r / g.voxel).astype(np.int64)
    nz = g.shape[2]
    nr = int(rb.max()) + 1
    zi = np.broadcast_to(np.arange(nz), g.shape)
    flat = (rb * nz + zi).ravel()
    ring_count = np.bincount(flat, minlength=nr * nz).reshape(nr, nz)
    ring_empty = np.bincount(flat, weights=view.empty.ravel(), minlength=nr * nz).reshape(nr, nz)
    empty_frac = ring_empty / np.maximum(ring_count, 1)
    ring_firm = np.bincount(flat, weights=view.firm_empty.ravel(), minlength=nr * nz).reshape(nr, nz)
    firm_frac = ring_firm / np.maximum(ring_count, 1)
    # Visible radial profile: the highest visible point in each radial bin (from all angles),
    # with the tops of columns hidden under objects resting on this one.
    tops = np.concatenate([view.points, view.hidden_tops])
    pr = np.floor(np.hypot(tops[:, 0] - center[0], tops[:, 1] - center[1]) / g.voxel).astype(int)
    keep = pr < nr
    prof_top = np.full(nr, -np.inf)
    np.maximum.at(prof_top, pr[keep], tops[keep, 2])
    prof_top = ndimage.grey_closing(np.where(np.isfinite(prof_top), prof_top, g.origin[2] - 1.0), size=3)
    prof_top = np.where(prof_top > g.origin[2] - 0.5, prof_top, -np.inf)
    z = g.axis(2)
    inside = np.arange(nr) * g.voxel <= radius + g.voxel
    solid = (z[None, :] <= prof_top[:, None]) & inside[:, None]
    # Inner radial bins with no visible top but seen-through above: a cavity, keep its floor.
    seen_any = (empty_frac > 0.2).any(axis=1)
    cavity = inside & ~np.isfinite(prof_top) & seen_any
    if view.wall > 0:
        solid[cavity] = (z <= g.origin[2] + view.wall)[None, :]
    # Symmetry: free space seen at some angles of a ring is free all round. What the view
    # cannot see (the far side, behind or under the object) is open to the profile; under a
    # flaring bowl's near wall the camera sees the table, so the profile does not fill down
    # to it there (it would come out too wide underneath, or be rejected as contradicted).
    solid &= (empty_frac < 0.2) & (firm_frac < FIRM_RING)
    raw = solid[np.minimum(rb, nr - 1), zi]
    # Parts off the body (a handle) come from the carving, unchanged.
    appendage = view.carve & (r > radius + 1.5 * g.voxel)
    return raw, (raw | appendage) & ~view.empty


def _fit_circle(xy: np.ndarray, voxel: float) -> tuple[np.ndarray, float] | None:
    """Trimmed algebraic circle fit; None when the points are not round enough."""
    keep = np.ones(len(xy), bool)
    for _ in range(4):
        p = xy[keep]
        a = np.column_stack([2 * p, np.ones(len(p))])
        b = (p**2).sum(1)
        sol, *_ = np.linalg.lstsq(a, b, rcond=None)
        center = sol[:2]
        radius = float(np.sqrt(max(sol[2] + center @ center, 0.0)))
        res = np.abs(np.linalg.norm(xy - center, axis=1) - radius)
        keep = res < max(1.5 * voxel, 2.5 * np.median(res[keep]))
    if radius < 2 * voxel or keep.mean() < 0.6:
        return None
    if np.sqrt(np.mean(res[keep] ** 2)) > 1.0 * voxel:
        return None
    angles = np.arctan2(*(xy[keep] - center).T[::-1])
    if len(np.unique(np.floor((angles + np.pi) / (np.pi / 8)))) < 10:  # boundary covers < 10/16 of the turn
        return None
    return center, radius


def _prior_mirror(view: _View) -> tuple[np.ndarray | None, np.ndarray]:
    g = view.grid
    fx, fy = np.nonzero(_footprint(view))
    if len(fx) < 4:
        return None, view.carve
    xy = np.stack([g.axis(0)[fx], g.axis(1)[fy]], axis=1)
    mean = xy.mean(0)
    _, vecs = np.linalg.eigh(np.cov((xy - mean).T))
    c = g.centers()
    best: tuple[float, np.ndarray] | None = None
    for k in range(2):
        normal = vecs[:, k]  # mirror plane through the centroid, normal along one principal axis
        d = (c[..., 0] - mean[0]) * normal[0] + (c[..., 1] - mean[1]) * normal[1]
        mx = c[..., 0] - 2 * d * normal[0]
        my = c[..., 1] - 2 * d * normal[1]
        ix = np.floor((mx - g.origin[0]) / g.voxel).astype(int)
        iy = np.floor((my - g.origin[1]) / g.voxel).astype(int)
        ok = (ix >= 0) & (ix < g.shape[0]) & (iy >= 0) & (iy < g.shape[1])
        iz = np.broadcast_to(np.arange(g.shape[2]), g.shape)
        mirrored = np.zeros(g.shape, bool)
        mirrored[ok] = view.carve[ix[ok], iy[ok], iz[ok]]
        bad = (mirrored & view.empty).sum() / max(mirrored.sum(), 1)
        if best is None or bad < best[0]:
            best = (bad, mirrored)
    assert best is not None
    raw = view.carve | best[1]
    return raw, raw & ~view.empty


def _prior_box(view: _View) -> tuple[np.ndarray | None, np.ndarray]:
    import cv2

    g = view.grid
    fx, fy = np.nonzero(_footprint(view))
    if len(fx) < 4:
        return None, view.carve
    xy = np.stack([g.axis(0)[fx], g.axis(1)[fy]], axis=1).astype(np.float32)
    (cx, cy), (w, h), angle = cv2.minAreaRect(xy)
    theta = np.radians(angle)
    axes = np.array([[np.cos(theta), np.sin(theta)], [-np.sin(theta), np.cos(theta)]])
    c = g.centers()
    rel = np.stack([c[..., 0] - cx, c[..., 1] - cy], axis=-1)
    # The rectangle spans the footprint's voxel centres; the iso-surface puts the faces half a
    # voxel out, on the voxel faces. Widening it as well would inflate each tilted side by up
    # to half a voxel, and the box would sink into its neighbours.
    half = np.array([w, h]) / 2 + 0.01 * g.voxel  # the corners' own centres, against rounding
    inside = (np.abs(rel @ axes[0]) <= half[0]) & (np.abs(rel @ axes[1]) <= half[1])
    raw = inside & (c[..., 2] <= view.top_z)
    return raw, raw & ~view.empty


def _dominant_plane(points: np.ndarray, tol: float, rng: np.random.Generator,
                    trials: int = DOMINANT_PLANE_TRIALS) -> tuple[np.ndarray, np.ndarray]:
    """RANSAC plane (:func:`cast_sim.geometry.ransac_plane`): its unit normal refitted to
    every inlier, and the inlier mask (``+z`` and no inliers when there is no plane)."""
    n, best = ransac_plane(points, tol, trials, rng)
    if n is None:
        return np.array([0.0, 0.0, 1.0]), best
    if best.sum() >= 3:
        q = points[best]
        n = np.linalg.svd(q - q.mean(0), full_matrices=False)[2][2]
    return n, best


def _prior_tilted(view: _View) -> tuple[np.ndarray | None, np.ndarray]:
    """A box with no axis upright: a book or a board leaning on something.

    Two visible faces at right angles give the box's axes (a leaning book shows its
    cover, or only its top edge above what it leans on, and one more face); the visible
    points give its extents along each, which includes the thickness the second face
    shows; it then reaches down, along its steepest axis, to the support. With one face
    in view there is no thickness to read, and the prior does not apply.
    """
    g = view.grid
    pts = view.points
    if len(pts) < 50:
        return None, view.carve
    rng = np.random.default_rng(len(pts))
    sample = pts[rng.choice(len(pts), min(len(pts), 3000), replace=False)]
    tol = 0.75 * g.voxel
    n1, in1 = _dominant_plane(sample, tol, rng)
    rest = sample[~in1]
    n2, in2 = _dominant_plane(rest, tol, rng)
    if in1.mean() < 0.3 or in2.sum() < max(30, 0.05 * len(sample)) or abs(n1 @ n2) > np.cos(np.radians(75.0)):
        return None, view.carve
    n2 = n2 - (n2 @ n1) * n1
    n2 /= np.linalg.norm(n2)
    axes = np.stack([n1, n2, np.cross(n1, n2)])
    axes *= np.where(axes[:, 2] < 0, -1.0, 1.0)[:, None]  # each axis pointing up (or level)
    if np.degrees(np.arccos(np.clip(axes[:, 2].max(), -1.0, 1.0))) < MIN_TILT_DEG:
        return None, view.carve
    # Points in both planes (edges) and all the others: the box spans everything seen.
    proj = sample @ axes.T
    lo, hi = np.percentile(proj, 0.5, axis=0), np.percentile(proj, 99.5, axis=0)
    if (hi - lo)[:2].min() < 1.5 * g.voxel:
        return None, view.carve
    # Down the steepest axis until the lowest corner meets the support (the part below
    # is hidden: behind what it leans on, or under the top edge).
    k = int(np.argmax(axes[:, 2]))
    others = [j for j in range(3) if j != k]
    rest_z = sum(min(lo[j] * axes[j, 2], hi[j] * axes[j, 2]) for j in others)
    lo[k] = min(lo[k], (g.origin[2] - rest_z) / axes[k, 2])
    # The extents are of depth samples, at pixel centres: the outermost lie half a pixel's
    # footprint inside the faces, on average, so the box is widened by that much (by half a
    # voxel it would be too thick and sink into what it leans on; not at all, too thin and
    # stand off it). The iso-surface of the voxels whose centres lie within the extents
    # falls about on them.
    c = g.centers() @ axes.T
    half = 0.5 * view.pixel
    raw = np.all((c >= lo - half) & (c <= hi + half), axis=-1)
    return raw, raw & ~view.empty


def _fit_ellipsoid(points: np.ndarray, voxel: float) -> tuple[np.ndarray, np.ndarray] | None:
    """Trimmed algebraic fit of an ellipsoid with a vertical axis; None when the points are not one.

    The quadric ``a x^2 + 2b xy + c y^2 + d z^2 + e x + f y + g z = 1`` (points centred
    first, so the constant is far from zero) is linear in its seven coefficients. A vertical
    axis keeps the fit well posed from the upper half alone, which is all a camera above a
    resting object sees.

    Returns:
        ``(centre, M)``: the solid is ``(p - centre)^T M (p - centre) <= 1``.
    """
    mean = points.mean(0)
    q = points - mean
    keep = np.ones(len(q), bool)
    for _ in range(4):
        x, y, z = q[keep].T
        a = np.column_stack([x * x, 2 * x * y, y * y, z * z, x, y, z])
        coef, *_ = np.linalg.lstsq(a, np.ones(len(x)), rcond=None)
        m = np.array([[coef[0], coef[1], 0.0], [coef[1], coef[2], 0.0], [0.0, 0.0, coef[3]]])
        if np.any(np.linalg.eigvalsh(m) <= 0):
            return None
        centre = -0.5 * np.linalg.solve(m, coef[4:])
        k = 1.0 + centre @ m @ centre
        if k <= 0:
            return None
        m = m / k
        semi = 1.0 / np.sqrt(np.linalg.eigvalsh(m))
        # Radial distance to the surface, to first order: (|u|_M - 1) times the radius along u.
        u = q - centre
        r_m = np.sqrt(np.einsum("ni,ij,nj->n", u, m, u))
        res = np.abs(1.0 - 1.0 / np.maximum(r_m, 1e-12)) * np.linalg.norm(u, axis=1)
        keep = res < max(1.5 * voxel, 2.5 * float(np.median(res[keep])))
    if semi.min() < 2 * voxel or keep.mean() < 0.9:
        return None
    if np.sqrt(np.mean(res[keep] ** 2)) > 0.5 * voxel:
        return None
    return centre + mean, m


def _prior_ellipsoid(view: _View) -> tuple[np.ndarray | None, np.ndarray]:
    """A round object (a fruit, a ball): an ellipsoid through the visible points.

    The only prior with an underside: the carving fills every column down to the
    support, which makes a fruit in a bowl a dome on a flat-bottomed column whose rim
    sinks into the bowl's wall. Below the support the solid is cut off (the grid
    starts there), so a dome resting on the table completes as a dome.
    """
    if len(view.points) < 50 or len(view.hidden_tops):
        return None, view.carve
    fit = _fit_ellipsoid(view.points, view.grid.voxel)
    if fit is None:
        return None, view.carve
    centre, m = fit
    u = view.grid.centers() - centre
    raw = np.einsum("...i,ij,...j->...", u, m, u) <= 1.0
    return raw, raw & ~view.empty


def _prior_extrude(view: _View) -> tuple[np.ndarray | None, np.ndarray]:
    g = view.grid
    foot = _footprint(view)
    if not foot.any():
        return None, view.carve
    raw = foot[:, :, None] & (g.axis(2) <= view.top_z)[None, None, :]
    return raw, raw & ~view.empty


_PRIOR_BUILDERS: dict[str, Callable[[_View], tuple[np.ndarray | None, np.ndarray]]] = {
    "tilted": _prior_tilted,
    "ellipsoid": _prior_ellipsoid,
    "rotational": _prior_rotational,
    "mirror": _prior_mirror,
    "box": _prior_box,
    "extrude": _prior_extrude,
}


# ----------------------------------------------------------------------------- scoring


def _contradiction(view: _View, raw: np.ndarray) -> float:
    """Share of a prior's raw volume lying in observed free space, beyond one voxel of the carving.

    The voxels around the carving are partly seen through wherever a surface is seen at a
    grazing angle (a box's sides): a prior whose faces sit one voxel out there is right, not
    contradicted. Without this margin a correct box loses to an extrusion of its visible
    footprint that misses the occluded corner.
    """
    return float((raw & view.firm_empty).sum() / max(raw.sum(), 1))


def _score(view: _View, occupied: np.ndarray, raw: np.ndarray | None, rng: np.random.Generator) -> float:
    pts = view.points
    if len(pts) > SCORE_SAMPLES:
        pts = pts[rng.choice(len(pts), SCORE_SAMPLES, replace=False)]
    free = 1.0 if raw is None else 1.0 - _contradiction(view, raw)
    return _near_surface(view, occupied, pts) * free


def _near_surface(view: _View, occupied: np.ndarray, points: np.ndarray) -> float:
    """Fraction of ``points`` within :data:`NEAR_SURFACE_VOXELS` of ``occupied``'s surface."""
    return float(np.mean(surface_distance(occupied, view.grid, points) <= NEAR_SURFACE_VOXELS * view.grid.voxel))


# ----------------------------------------------------------------------------- meshing


def _finish(mesh: trimesh.Trimesh, support: float, voxel: float, max_faces: int,
            diag: Diagnostics) -> trimesh.Trimesh:
    """Smooth lightly, simplify to ``max_faces`` if that keeps it watertight, sit it flat on its support."""
    if not mesh.is_watertight:
        raise ReconstructError("marching cubes produced a mesh that is not watertight")
    smoothed = mesh.copy()
    trimesh.smoothing.filter_taubin(smoothed, lamb=TAUBIN_LAMBDA, nu=TAUBIN_NU, iterations=TAUBIN_STEPS)
    if smoothed.is_watertight and smoothed.is_volume:
        mesh = smoothed
    if len(mesh.faces) > max_faces:
        simplified = decimate_watertight(mesh, max_faces)
        if simplified is not None:
            mesh = simplified
        else:
            msg = (f"simplification to {max_faces} faces broke watertightness; "
                   f"kept the unsimplified mesh ({len(mesh.faces)} faces)")
            diag.warn(msg)
    v = mesh.vertices.copy()
    v[:, 2] = np.maximum(v[:, 2], support)  # smoothing may push the bottom a hair below its support
    # The carving fills every column down to the support, so the base is flat; the iso-surface
    # and the smoothing leave it wavy by up to half a voxel, and an object standing on a few
    # bumps rocks (a narrow column topples). Only z changes, so no face turns over.
    flat = v.copy()
    flat[(v[:, 2] < support + BASE_BAND * voxel) & (mesh.vertex_normals[:, 2] < -0.5), 2] = support
    # Two base vertices one above the other would merge when flattened: then keep the wavy base.
    for verts in (flat, v):
        out = trimesh.Trimesh(verts, mesh.faces, process=True)
        if out.volume < 0:
            out.invert()
        if out.is_watertight and out.is_volume:
            break
    return out
