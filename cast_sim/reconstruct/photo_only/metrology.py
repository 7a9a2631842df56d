"""Single-view metrology: a synthetic metric depth map from masks, a camera and its height.

With the support plane known in the camera frame (up normal from the vanishing
line, and the camera height), every support pixel gets its depth by ray-plane
intersection. Each object's footprint comes from its contact points (the lowest
mask pixel of each column, cast onto the plane it stands on), classed as round
(a circle through the front arc: it revolves) or boxy (one or two straight edges:
it extrudes). Its height is the one that makes the solid's projected top meet the
mask's top. The object's pixels then get the depth of that solid's visible front
surface, ray-cast with Open3D, so the RGB-D completion downstream sees a sensible
partial surface.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
import trimesh
from scipy import ndimage
from skimage.measure import points_in_poly

from cast_sim.diagnostics import Diagnostics
from cast_sim.geometry import PIXEL_CENTER, Raycaster, pixel_rays
from cast_sim.reconstruct.photo_only.silhouette import fit_best_prism

log = logging.getLogger(__name__)

# Tuned constants of the single-view measurement (angles in degrees, lengths in pixels
# where they say so, else dimensionless).
MIN_CONTACTS = 3
"""Fewest contact columns (lowest pixels over what the object stands on) that place an object."""
BELOW_ROWS = 3
"""Rows under a column's lowest pixel looked at for what the object stands on."""
SIDE_EDGE_DEG = 12.0
"""A run of lowest pixels whose tangent points within this of the vertical vanishing point
is a silhouette's vertical side (a box's edge), not a contact, and is trimmed off."""
OUTLINE_SECTIONS = 48
"""Points of a round footprint's outline (and sections of its cylinder)."""
ONE_FACE_RATIO = 1.5
"""A boxy contact curve is one straight edge (a frontal face) when one line fits it within
this factor of the residual of two edges meeting at a corner."""
BARELY_SEEN_FACE = 0.35
"""A box's second face shorter than this fraction of its first is barely seen: its length
is unreliable and the main face is extruded instead."""
TOP_EDGE_TOL_PX = 2.0
"""Lowest pixels within this many rows of a parent's upper outline run along it (behind it)."""
PARENT_SLACK = (1.15, 1.6)
"""Growth of a parent's footprint when testing whether a child's contacts fall inside it:
the first when less than :data:`PARENT_SLACK_SHARE` of the child's bottom rests on the
parent's pixels, the second otherwise (a footprint from one view is rough)."""
PARENT_SLACK_SHARE = 0.8
"""See :data:`PARENT_SLACK`."""
ON_PARENT_FRACTION = 0.5
"""A child stands on its parent when at least this share of its contacts fall inside the grown footprint."""
HEIGHT_SEARCH_CAMERA_HEIGHTS = 4.0
"""The height bisection searches [0, this x the camera height]."""
HEIGHT_SEARCH_STEPS = 40
"""Bisection steps of the height search (the bracket shrinks 2^40-fold)."""
TOP_OUTLINE_SAMPLES = 96
"""Points of a round top outline projected to find its highest image row."""


@dataclass(frozen=True)
class ObjectEstimate:
    """One object as measured from a single view, in the plane frame (z up, camera foot at 0).

    Attributes:
        mask_id: Id in the masks image.
        shape: ``round`` (revolved) or ``box`` (extruded).
        footprint: K x 2 outline of the footprint (plane frame, metres).
        base_z: Height of the surface it stands on (0 for the table, metres).
        height: Height of the object above ``base_z``, metres.
        supported_by: Mask id of the object it stands on, 0 for the support plane.
        contact_points: Number of columns whose lowest pixel met the surface below.
        height_clamped: The measured height was below the plausible minimum and raised to it.
    """

    mask_id: int
    shape: str
    footprint: np.ndarray
    base_z: float
    height: float
    supported_by: int
    contact_points: int
    height_clamped: bool = False


@dataclass(frozen=True)
class Metrology:
    """Result of :func:`synthesise_depth`.

    Attributes:
        depth: H x W float32 metres along camera z, NaN where unknown.
        objects: Per-object estimates, in mask id order.
        camera_from_plane: 4x4 rigid transform from the plane frame to the OpenCV camera.
        warnings: Problems worth telling the user.
    """

    depth: np.ndarray
    objects: tuple[ObjectEstimate, ...]
    camera_from_plane: np.ndarray
    warnings: tuple[str, ...]


def camera_from_plane(n_up: np.ndarray, camera_height: float) -> np.ndarray:
    """The plane frame (z = n_up, x = optical axis projected on the plane, origin below the camera)."""
    n = n_up / np.linalg.norm(n_up)
    fwd = np.array([0.0, 0.0, 1.0]) - n[2] * n
    fwd /= np.linalg.norm(fwd)
    m = np.eye(4)
    m[:3, :3] = np.column_stack([fwd, np.cross(n, fwd), n])
    m[:3, 3] = -camera_height * n
    return m


def _rays(u: np.ndarray, v: np.ndarray, K: np.ndarray, plane_from_cam: np.ndarray) -> np.ndarray:  # noqa: N803
    """Ray directions in the plane frame for pixels (u, v), scaled so that camera z = 1."""
    return pixel_rays(u, v, K) @ plane_from_cam[:3, :3].T


def _hit_height(dirs: np.ndarray, origin: np.ndarray, z: float) -> tuple[np.ndarray, np.ndarray]:
    """Intersect rays with the horizontal plane at height z: (points N x 3, t = camera depth)."""
    dz = dirs[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (z - origin[2]) / dz
    t = np.where((dz < -1e-9) & (t > 0), t, np.nan)
    return origin + t[..., None] * dirs, t


def _bottom_contacts(m: np.ndarray, masks: np.ndarray, support: np.ndarray,
                     vertical_vp: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Lowest pixel of each column and what lies just below it (0 = support, k = object, -1 other)."""
    h = m.shape[0]
    cols = np.flatnonzero(m.any(0))
    rows = h - 1 - np.argmax(m[::-1, cols], axis=0)
    # Along a silhouette's side (a box's vertical edge) the lowest pixel of a column is not a
    # contact. Vertical edges point at the vertical vanishing point: trim such runs at both ends.
    if len(cols) >= 5 and vertical_vp is not None:
        smooth = ndimage.uniform_filter1d(rows.astype(float), 5, mode="nearest")
        tangent = np.column_stack([np.ones(len(cols)), np.gradient(smooth)])
        pts = np.column_stack([cols + PIXEL_CENTER, smooth + 1.0])  # the bottom edge of the lowest pixel
        to_vp = vertical_vp[None, :2] - pts * vertical_vp[2]
        cos = np.abs((tangent * to_vp).sum(1)) / (np.linalg.norm(tangent, axis=1)
                                                   * np.maximum(np.linalg.norm(to_vp, axis=1), 1e-12))
        steep = cos > np.cos(np.radians(SIDE_EDGE_DEG))
        if not steep.all():
            first = int(np.argmax(~steep))
            last = len(cols) - int(np.argmax(~steep[::-1]))
            cols, rows = cols[first:last], rows[first:last]
    below = np.full(len(cols), -1)
    for k, (c, r) in enumerate(zip(cols, rows)):
        r2 = min(h - 1, r + BELOW_ROWS)
        if r2 == r:
            continue
        labels = masks[r + 1:r2 + 1, c]
        others = labels[(labels > 0) & (labels != masks[r, c])]
        if len(others):
            below[k] = int(others[0])
        elif support[r + 1:r2 + 1, c].any():
            below[k] = 0
    return cols, rows, below


def _fit_footprint(q: np.ndarray, view: np.ndarray) -> tuple[str, np.ndarray]:
    """Class the contact curve (N x 2, sorted along the lateral axis) as round or boxy; its outline."""
    lateral = np.array([-view[1], view[0]])
    s = q @ lateral
    order = np.argsort(s)
    q, s = q[order], s[order]
    width = float(s[-1] - s[0])
    if width <= 1e-6 or len(q) < 4:
        r = max(width / 2, 1e-3)
        c = q.mean(0) + view * r
        return "round", c + r * np.column_stack([np.cos(np.linspace(0, 2 * np.pi, OUTLINE_SECTIONS)),
                                                 np.sin(np.linspace(0, 2 * np.pi, OUTLINE_SECTIONS))])
    # Round: the front arc of a circle of radius width/2. The depth semi-axis b is fitted
    # (an ellipse) so that a few degrees of pitch error do not make a round thing boxy.
    r = width / 2
    s0 = (s[0] + s[-1]) / 2
    dv = q @ view
    arc = np.sqrt(np.clip(1 - ((s - s0) / r) ** 2, 0, 1))
    a_mat = np.column_stack([np.ones_like(arc), -arc])
    (dc, b), *_ = np.linalg.lstsq(a_mat, dv, rcond=None)
    e_round = float(np.sqrt(np.mean((a_mat @ np.array([dc, b]) - dv) ** 2))) if b > 0 else np.inf
    c = s0 * lateral + (dv.min() + r) * view
    # Boxy: two straight edges meeting at a corner (or one edge when a face is frontal).
    best = (np.inf, 0)
    for k in range(2, len(q) - 2):
        err = max(_line_residual(q[:k + 1]), _line_residual(q[k:]))
        if err < best[0]:
            best = (err, k)
    e_one = _line_residual(q)
    if e_round < min(best[0], e_one):
        theta = np.linspace(0, 2 * np.pi, OUTLINE_SECTIONS, endpoint=False)
        return "round", c + r * np.column_stack([np.cos(theta), np.sin(theta)])
    if e_one <= best[0] * ONE_FACE_RATIO or best[1] == 0:
        a, b = q[0], q[-1]
        edge = b - a
        back = view - (view @ edge) / (edge @ edge) * edge
        back /= np.linalg.norm(back)
        d = np.linalg.norm(edge)  # one face seen: extrude it back by its own width
        return "box", np.array([a, b, b + back * d, a + back * d])
    a, corner, b = q[0], q[best[1]], q[-1]
    la, lb = np.linalg.norm(corner - a), np.linalg.norm(b - corner)
    if min(la, lb) < BARELY_SEEN_FACE * max(la, lb):
        # The second face is barely seen: its length is unreliable, extrude the main face.
        p0, p1 = (a, corner) if la >= lb else (corner, b)
        edge = p1 - p0
        back = view - (view @ edge) / (edge @ edge) * edge
        back /= np.linalg.norm(back)
        d = np.linalg.norm(edge)
        return "box", np.array([p0, p1, p1 + back * d, p0 + back * d])
    return "box", np.array([a, corner, b, a + (b - corner)])


def _along_top_edge(parent: np.ndarray, cols: np.ndarray, rows: np.ndarray,
                    tol_px: float = TOP_EDGE_TOL_PX) -> bool:
    """Whether an object's lowest pixels over ``parent`` run along the parent's upper outline.

    Standing on a parent's top, an object's bottom lies inside the top face: beside the
    object the parent's outline (the top's far edge) shows higher in the image. Touching
    the parent from behind, the object's bottom is hidden by the parent and its lowest
    pixels are the parent's outline itself, which then continues level with them on
    either side (a can behind a book). Undecided (False) when the parent shows on
    neither side.
    """
    if len(cols) < 3:
        return False
    width = int(cols.max() - cols.min() + 1)
    reach = max(3, width // 4)
    side = np.r_[np.arange(cols.min() - reach - 1, cols.min() - 1), np.arange(cols.max() + 2, cols.max() + reach + 2)]
    side = side[(side >= 0) & (side < parent.shape[1])]
    side = side[parent[:, side].any(0)]
    if len(side) < 3:
        return False
    tops = np.argmax(parent[:, side], axis=0).astype(float)
    # The outline through both sides (a line), or level with the one side that shows.
    if side.min() < cols.min() and side.max() > cols.max():
        slope, icpt = np.polyfit(side.astype(float), tops, 1)
        edge = slope * cols + icpt
    else:
        edge = np.full(len(cols), np.median(tops))
    return bool(np.median(rows - edge) < tol_px)


def _visible_top(m: np.ndarray, mask_id: int, masks: np.ndarray | None = None) -> float:
    """Top row of the mask over the columns whose top is not hidden by another object."""
    cols = np.flatnonzero(m.any(0))
    tops = np.argmax(m[:, cols], axis=0)
    if masks is not None:
        above = masks[np.maximum(tops - 2, 0), cols]
        free = (above == 0) | (above == mask_id)
        if free.any():
            return float(tops[free].min())
    return float(tops.min())


def _line_residual(p: np.ndarray) -> float:
    if len(p) < 2:
        return 0.0
    c = p - p.mean(0)
    return float(np.linalg.svd(c, compute_uv=False)[-1] / np.sqrt(len(p)))


def _solid(shape: str, footprint: np.ndarray, base_z: float, height: float) -> trimesh.Trimesh:
    if shape == "round":
        c = footprint.mean(0)
        r = float(np.linalg.norm(footprint - c, axis=1).mean())
        m = trimesh.creation.cylinder(radius=r, height=height, sections=OUTLINE_SECTIONS)
        m.apply_translation((c[0], c[1], base_z + height / 2))
        return m
    poly = np.asarray(footprint)
    m = trimesh.creation.extrude_triangulation(
        poly, np.array([[0, 1, 2], [0, 2, 3]]), height) if len(poly) == 4 else None
    if m is None or not m.is_volume:
        m = trimesh.convex.convex_hull(np.vstack([np.column_stack([poly, np.zeros(len(poly))]),
                                                  np.column_stack([poly, np.full(len(poly), height)])]))
    m.apply_translation((0, 0, base_z))
    return m


def _top_row(shape: str, footprint: np.ndarray, z: float, K: np.ndarray,  # noqa: N803
             cam_from_plane: np.ndarray) -> float:
    """Image row of the highest point of the solid's top outline at height z."""
    if shape == "round":
        c = footprint.mean(0)
        r = float(np.linalg.norm(footprint - c, axis=1).mean())
        theta = np.linspace(0, 2 * np.pi, TOP_OUTLINE_SAMPLES, endpoint=False)
        pts = c + r * np.column_stack([np.cos(theta), np.sin(theta)])
    else:
        pts = footprint
    p = np.column_stack([pts, np.full(len(pts), z)]) @ cam_from_plane[:3, :3].T + cam_from_plane[:3, 3]
    p = p[p[:, 2] > 1e-6]
    if not len(p):
        return -np.inf
    return float((K[1, 1] * p[:, 1] / p[:, 2] + K[1, 2]).min())


def _solve_height(shape: str, footprint: np.ndarray, base_z: float, top_row: float,
                  K: np.ndarray, cam_from_plane: np.ndarray, camera_height: float) -> float:  # noqa: N803
    lo, hi = 0.0, HEIGHT_SEARCH_CAMERA_HEIGHTS * camera_height
    for _ in range(HEIGHT_SEARCH_STEPS):
        mid = (lo + hi) / 2
        if _top_row(shape, footprint, base_z + mid, K, cam_from_plane) > top_row:
            lo = mid
        else:
            hi = mid
    return (lo + hi) / 2


@dataclass(frozen=True)
class _Survey:
    """What every object of one photo is measured against: its masks, the camera and the support plane."""

    masks: np.ndarray  # H x W instance masks
    K: np.ndarray  # 3 x 3 intrinsics
    cam_from_plane: np.ndarray  # 4 x 4 plane frame -> OpenCV camera
    plane_from_cam: np.ndarray  # its inverse
    camera_height: float  # metres above the support plane
    min_height: float  # no object comes out lower than this, metres
    min_height_ratio: float  # nor lower than this fraction of its footprint's extent

    @property
    def origin(self) -> np.ndarray:
        """The camera centre in the plane frame."""
        return self.plane_from_cam[:3, 3]


@dataclass(frozen=True)
class _Contacts:
    """An object's lowest pixel per column and what lies just below it (see :func:`_bottom_contacts`)."""

    cols: np.ndarray
    rows: np.ndarray
    below: np.ndarray  # 0 = support, k = object k, -1 = anything else


def synthesise_depth(masks: np.ndarray, support: np.ndarray, K: np.ndarray,  # noqa: N803
                     n_up: np.ndarray, camera_height: float, min_height: float = 0.008,
                     min_height_ratio: float = 0.08) -> Metrology:
    """Synthetic metric depth of the support plane and of every object's front surface.

    Args:
        masks: H x W uint16 instance masks.
        support: H x W bool, pixels of the support surface.
        K: 3x3 intrinsics.
        n_up: Unit up normal of the support plane in the camera frame.
        camera_height: Camera height above the support plane, metres.
        min_height: No object comes out lower than this, metres.
        min_height_ratio: Nor lower than this fraction of its footprint's extent.

    Returns:
        The :class:`Metrology`.
    """
    diag = Diagnostics(log)
    cam_from_plane = camera_from_plane(n_up, camera_height)
    survey = _Survey(masks=masks, K=K, cam_from_plane=cam_from_plane, plane_from_cam=np.linalg.inv(cam_from_plane),
                     camera_height=camera_height, min_height=min_height, min_height_ratio=min_height_ratio)
    depth = _table_depth(survey, support)
    ids = [int(i) for i in np.unique(masks) if i != 0]
    vertical_vp = K @ n_up  # homogeneous image point of the vertical direction
    contacts = {i: _Contacts(*_bottom_contacts(masks == i, masks, support, vertical_vp)) for i in ids}
    done = _estimate_objects(survey, ids, contacts, diag)
    for i, est in done.items():
        vs, us, t = _front_surface_depth(survey, est, masks == i)
        depth[vs, us] = t.astype(np.float32)
    for i in ids:
        if i not in done:
            msg = f"photo-only: object {i} has no visible contact with a surface; no depth for it"
            diag.warn(msg)
    objects = tuple(done[i] for i in sorted(done))
    return Metrology(depth=depth, objects=objects, camera_from_plane=cam_from_plane,
                     warnings=diag.messages)


def _table_depth(survey: _Survey, support: np.ndarray) -> np.ndarray:
    """H x W float32 depth of the support plane's pixels (ray-plane intersection), NaN elsewhere.

    Free pixels in a region of non-support that touches the photo's top row are the
    background beyond the table, above its far edge, and get no depth.
    """
    masks = survey.masks
    h, w = masks.shape
    u, v = np.meshgrid(np.arange(w) + PIXEL_CENTER, np.arange(h) + PIXEL_CENTER)
    dirs = _rays(u, v, survey.K, survey.plane_from_cam)
    _, t_plane = _hit_height(dirs, survey.origin, 0.0)
    depth = np.full((h, w), np.nan, np.float32)
    free = masks == 0
    lab, _ = ndimage.label(free & ~support)
    background = np.isin(lab, np.unique(lab[0][lab[0] > 0]))
    table = free & ~background
    depth[table] = t_plane[table]
    return depth


def _estimate_objects(survey: _Survey, ids: list[int], contacts: dict[int, _Contacts],
                      diag: Diagnostics) -> dict[int, ObjectEstimate]:
    """Every object's estimate: those standing on the table first, then those standing on them (a cup on a saucer)."""
    done: dict[int, ObjectEstimate] = {}
    pending = list(ids)
    while pending:
        progressed = []
        for i in pending:
            below = contacts[i].below
            on_objects = below[below > 0]
            parent = int(np.bincount(on_objects).argmax()) if len(on_objects) > (below == 0).sum() else 0
            if parent and parent not in done and parent in pending:
                continue  # its supporter first
            est = _estimate_object(survey, i, contacts[i], parent if parent in done else 0, done, diag)
            if est is not None:
                done[i] = est
            progressed.append(i)
        if not progressed:  # a cycle of "stands on": break it by putting the first on the table
            i = pending[0]
            est = _estimate_object(survey, i, contacts[i], 0, done, diag)
            if est is not None:
                done[i] = est
            progressed.append(i)
        pending = [i for i in pending if i not in progressed]
    return done


def _front_surface_depth(survey: _Survey, est: ObjectEstimate,
                         m: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rows, columns and depth of an object's pixels: the front surface of its solid, ray-cast."""
    K, plane_from_cam, origin = survey.K, survey.plane_from_cam, survey.origin  # noqa: N806
    solid = _solid(est.shape, est.footprint, est.base_z, est.height)
    solid.apply_transform(survey.cam_from_plane)
    vs, us = np.nonzero(m)
    d_cam = pixel_rays(us + PIXEL_CENTER, vs + PIXEL_CENTER, K)
    rays = np.concatenate([np.zeros_like(d_cam), d_cam], -1).astype(np.float32)
    t = Raycaster([solid]).first_hit(rays)  # d_cam has z = 1: t is depth
    miss = ~np.isfinite(t)
    if miss.any():
        # Mask pixels outside the prior solid (a handle, a lid): a vertical plane through
        # the footprint's centre, facing the camera.
        c = est.footprint.mean(0)
        view = c / max(np.linalg.norm(c), 1e-9)
        dp = d_cam[miss] @ plane_from_cam[:3, :3].T
        denom = dp[:, :2] @ view
        with np.errstate(divide="ignore", invalid="ignore"):
            tt = ((c - origin[:2]) @ view) / denom
        tt = np.where(denom > 1e-9, tt, np.nan)
        # Nothing of it lies below the surface it stands on: a point that would is where
        # the ray meets that surface (else the RGB-D path sees the object reach under its
        # support and puts it on the table, through its support).
        _, t_base = _hit_height(dp, origin, est.base_z)
        below = np.isfinite(t_base) & (origin[2] + tt * dp[:, 2] < est.base_z)
        t[miss] = np.where(below, t_base, tt)
    return vs, us, t



def _contact_columns(mask_id: int, contacts: _Contacts, parent: int, diag: Diagnostics) -> np.ndarray | None:
    """Which of the object's columns touch what it stands on (``parent``, 0 = the table); None if too few."""
    below = contacts.below
    sel = below == parent
    if sel.sum() < MIN_CONTACTS:
        sel = below >= 0
    if sel.sum() < MIN_CONTACTS and not parent and len(contacts.cols) >= MIN_CONTACTS:
        # Nothing recognisable below it (a dark shadow of another colour, glare): its lowest
        # pixels are still the best guess of where it stands.
        diag.warn(f"photo-only: object {mask_id} shows no clear contact with the support; "
                  "assuming its lowest pixels touch the table")
        sel = np.ones(len(contacts.cols), bool)
    if sel.sum() < MIN_CONTACTS:
        return None
    if not parent and (below > 0).sum() > sel.sum():
        diag.warn(f"photo-only: object {mask_id}'s bottom is hidden behind another object; "
                  "its distance is a guess")
    return sel


def _stands_on_parent(survey: _Survey, contacts: _Contacts, parent: ObjectEstimate, parent_id: int,
                      pts: np.ndarray, t: np.ndarray) -> bool:
    """Whether the contacts (cast onto the parent's top at ``pts``) stand on it rather than hide behind it.

    On it, the contacts fall inside its footprint. A parent's footprint from one view is
    rough (a box seen at a corner): the more of the child's bottom rests on the parent's
    pixels, the more slack it gets.
    """
    outline = parent.footprint
    c = outline.mean(0)
    on_parent = float((contacts.below == parent_id).mean())
    grown = c + (outline - c) * (PARENT_SLACK[0] if on_parent < PARENT_SLACK_SHARE else PARENT_SLACK[1])
    ok = np.isfinite(t)
    inside = points_in_poly(pts[ok, :2], grown) if ok.any() else np.zeros(0, bool)
    on = contacts.below == parent_id
    if _along_top_edge(survey.masks == parent_id, contacts.cols[on], contacts.rows[on]):
        inside = np.zeros(0, bool)  # behind it, touching it: see _along_top_edge
    return bool(len(inside)) and not inside.mean() < ON_PARENT_FRACTION


def _estimate_object(survey: _Survey, mask_id: int, contacts: _Contacts, parent: int,
                     done: dict[int, ObjectEstimate], diag: Diagnostics) -> ObjectEstimate | None:
    """One object's footprint, shape and height from its contacts with what it stands on (``parent``, 0 = table)."""
    origin = survey.origin
    base_z = done[parent].base_z + done[parent].height if parent else 0.0
    sel = _contact_columns(mask_id, contacts, parent, diag)
    if sel is None:
        return None
    d = _rays(contacts.cols[sel] + PIXEL_CENTER, contacts.rows[sel] + 1.0, survey.K, survey.plane_from_cam)
    pts, t = _hit_height(d, origin, base_z)
    if parent and not _stands_on_parent(survey, contacts, done[parent], parent, pts, t):
        diag.warn(f"photo-only: object {mask_id}'s bottom is hidden behind object {parent}; "
                  "its distance is a guess (it is placed just behind it)")
        base_z = 0.0
        pts, t = _hit_height(d, origin, base_z)
        parent = 0
    ok = np.isfinite(t)
    if ok.sum() < MIN_CONTACTS:
        return None
    q = pts[ok, :2]
    view = q.mean(0) - origin[:2]
    view /= max(np.linalg.norm(view), 1e-9)
    shape, outline = _fit_footprint(q, view)
    m = survey.masks == mask_id
    top = _visible_top(m, mask_id, survey.masks)
    if top <= 0:
        diag.warn(f"photo-only: object {mask_id} is cut by the top of the photo; its height is a lower bound")
    height = _solve_height(shape, outline, base_z, top, survey.K, survey.cam_from_plane, survey.camera_height)
    fit = fit_best_prism(_initial_prisms(shape, outline, height, q, view), base_z, m,
                         (survey.masks > 0) & ~m, survey.K, survey.cam_from_plane)
    shape, outline, height = fit.shape, fit.footprint, fit.height
    floor = plausible_min_height(outline, survey.min_height, survey.min_height_ratio)
    clamped = height < floor
    if clamped:
        # A flared rim (a plate, a bowl) overhangs its foot: the lowest silhouette pixel is the
        # rim, so the footprint lands too far back and the solved height collapses to ~0.
        diag.warn(f"photo-only: object {mask_id} measured {height * 1000:.1f} mm tall; "
                  f"raised to the plausible minimum {floor * 1000:.1f} mm for its footprint")
        height = floor
    return ObjectEstimate(mask_id=mask_id, shape=shape, footprint=outline, base_z=base_z,
                          height=height, supported_by=parent, contact_points=int(ok.sum()),
                          height_clamped=clamped)


def _initial_prisms(shape: str, outline: np.ndarray, height: float, q: np.ndarray,
                    view: np.ndarray) -> dict[str, tuple[np.ndarray, float]]:
    """Starting cylinder and box for the silhouette fit, from the contact-curve estimate."""
    lateral = np.array([-view[1], view[0]])
    s = q @ lateral
    r = max(float(np.ptp(s)) / 2, 1e-3)
    if shape == "round":
        c = outline.mean(0)
        circle = outline
    else:
        c = float((s.min() + s.max()) / 2) * lateral + (float((q @ view).min()) + r) * view
        theta = np.linspace(0, 2 * np.pi, OUTLINE_SECTIONS, endpoint=False)
        circle = c + r * np.column_stack([np.cos(theta), np.sin(theta)])
    if shape == "box" and len(outline) == 4:
        box = outline
    else:
        box = c + r * np.array([-lateral - view, lateral - view, lateral + view, -lateral + view])
    return {"round": (circle, height), "box": (box, height)}


def plausible_min_height(footprint: np.ndarray, min_height: float, min_height_ratio: float) -> float:
    """The smallest height a solid standing on ``footprint`` is given, metres.

    Args:
        footprint: K x 2 outline (metres).
        min_height: Absolute floor, metres.
        min_height_ratio: Floor as a fraction of the footprint's largest extent.

    Returns:
        ``max(min_height, min_height_ratio * extent)``.
    """
    extent = float(np.ptp(footprint, axis=0).max()) if len(footprint) else 0.0
    return max(min_height, min_height_ratio * extent)
