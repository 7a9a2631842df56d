"""Conform an object's hidden underside to what it rests on, instead of moving the object.

The reconstruction is pixel-aligned where the camera saw the object; its underside
(facing the support, never in view from above the table) is inferred, and so is the top
of what it rests on where the object hides it. When the two disagree by a fraction of a
millimetre (a can's base 0.2 mm into the book under it, a box 0.5 mm above the box
below), moving the object to make them touch moves its visible surface, which was
right, by that much. Reshaping the underside to lie on the support leaves the object
where the photo shows it and makes the contact exact, on the collision parts the
simulators use as well as on the visual mesh.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import replace

import numpy as np
import trimesh
from scipy.spatial import QhullError

from cast_sim.geometry import contact_polygon
from cast_sim.scene import SceneObject

Distance = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]
"""World points (N x 3) -> (signed distance to the supports, negative inside; unit gradient)."""

# ----------------------------------------------------------------------------- tuned constants

TOUCH = 2e-5
"""Distance (m) within which a vertex counts as on the support."""

BAND = 0.005
"""Height (m, plus ``BAND_SHIFTS`` times the largest shift) above an object's lowest point
within which its vertices may be reshaped."""

BAND_SHIFTS = 4.0
"""See ``BAND``."""

BASE_REACH = 1.5
"""A base standing off its supports by ``gap`` comes down with its vertices within
``BASE_REACH * gap`` of them (the lowest, within half the gap above the lowest)."""

ONTO_STEPS = 3
"""Newton steps moving a vertex along the normal onto the supports' surface."""

MIN_UP_GRADIENT = 0.3
"""Floor of the supports' gradient component along the normal in a Newton step: a steep face
(a bowl's wall) cannot send a vertex far."""

MIN_PART_VOLUME = 1e-12
"""A reshaped convex part of less volume (m^3) is flattened away and dropped."""


def _onto(world: np.ndarray, distance: Distance, up: np.ndarray, moving: np.ndarray) -> np.ndarray:
    """Move the ``moving`` vertices along ``up`` onto the supports' surface (a few Newton steps).

    A step divides the signed distance by the gradient's component along ``up``, floored so
    that a steep face of the support (a bowl's wall) cannot send a vertex far.
    """
    out = world.copy()
    idx = np.flatnonzero(moving)
    for _ in range(ONTO_STEPS):
        if not len(idx):
            break
        d, g = distance(out[idx])
        step = -d / np.maximum(g @ up, MIN_UP_GRADIENT)
        out[idx] += step[:, None] * up
        idx = idx[np.abs(d) > TOUCH]
    return out


def conform_underside(obj: SceneObject, world_from_object: np.ndarray, distance: Distance, up: np.ndarray,
                      max_shift: float, extend: bool = True) -> tuple[SceneObject, float] | None:
    """Reshape ``obj``'s underside so that, at ``world_from_object``, it just rests on its supports.

    The visual mesh and the convex parts (taken together) are reshaped each on its own. Where
    one is inside the supports, every vertex of it inside rises along ``up`` onto their
    surface: the hidden volume the reconstruction put there is cut off. Where one stands off
    them, the vertices of its base (the lowest, within half the gap) come down onto them.

    Args:
        obj: The object (mesh and collision parts in its frame).
        world_from_object: The pose at which it must rest.
        distance: Signed distance (and gradient) of world points to the supports.
        up: The support normal.
        max_shift: Largest move of a vertex (m); more than that is no disagreement of
            hidden surfaces, and the object is left for the pose optimiser to move.
        extend: Whether a base standing off the supports may be extended down to them.
            Only a flat base should: extended, a rounded underside gets a foot.

    Returns:
        The reshaped object and the signed shift (m; positive: cut off, negative: extended),
        or None when it does not apply: nothing to do, a vertex would move more than
        ``max_shift``, the centre of mass would not stand over the new contact, or a
        face of the mesh would turn over.
    """
    r, t = world_from_object[:3, :3], world_from_object[:3, 3]
    geoms = [obj.mesh, *obj.collision]
    worlds = [np.asarray(g.vertices) @ r.T + t for g in geoms]
    dists = _low_distances(worlds, distance, up, max_shift)
    moving = _moving(worlds, dists, extend)
    if not any(m.any() for m in moving):
        return None
    moved = [_onto(w, distance, up, m) if m.any() else w for w, m in zip(worlds, moving)]
    rises = [float(((a - b) @ up)[m].max(initial=0.0)) - float(((b - a) @ up)[m].max(initial=0.0))
             for a, b, m in zip(moved, worlds, moving)]
    signed = max(rises, key=abs)
    shift = abs(signed)
    if shift > max_shift:
        return None

    # What it rests on: the vertices brought onto the supports, and those already within the
    # shift of them (off them by less, it could rock by no more than that).
    contact = np.concatenate([w[m | (d < shift + TOUCH)] for w, m, d in zip(moved, moving, dists)])
    com = obj.mesh.center_mass @ r.T + t
    if not _over(com, contact, up):
        return None
    local = [(w - t) @ r for w in moved]
    mesh = obj.mesh.copy()
    mesh.vertices = local[0]
    # Only vertices move, so the mesh stays closed; no face may turn over.
    flipped = np.einsum("ij,ij->i", mesh.face_normals, obj.mesh.face_normals) < 0.0
    if flipped.any() or (obj.mesh.is_volume and not mesh.is_volume):
        return None
    parts = _reshaped_parts(obj.collision, local[1:], moving[1:])
    if obj.collision and not parts:
        return None
    return replace(obj, mesh=mesh, collision=tuple(parts), collision_fit={}), signed


def _low_distances(worlds: list[np.ndarray], distance: Distance, up: np.ndarray, max_shift: float) -> list[np.ndarray]:
    """Distance to the supports of each geometry's vertices near the bottom (inf elsewhere).

    Only what is near the bottom can rest on the supports: the distance of the rest (most of
    a visual mesh's vertices) is not computed. A side sunk into a support higher up is not
    the underside's; the pose's snap clears it.
    """
    bottom = min(float((w @ up).min()) for w in worlds)
    dists = []
    for w in worlds:
        d = np.full(len(w), np.inf)
        low = w @ up < bottom + BAND + BAND_SHIFTS * max_shift
        if low.any():
            d[low] = distance(w[low])[0]
        dists.append(d)
    return dists


def _moving(worlds: list[np.ndarray], dists: list[np.ndarray], extend: bool) -> list[np.ndarray]:
    """Which vertices of each geometry (visual mesh first) move onto the supports.

    The visual mesh and the convex parts (together) each on their own: a bowl's parts may
    stand off the table where its visual mesh rests on it. Inside the supports, every vertex
    inside rises; standing off them (and ``extend``), the base comes down.
    """
    moving = []
    for group in ([0], list(range(1, len(worlds)))):
        if not group:
            continue
        lowest = min(float(dists[i].min()) for i in group)
        for i in group:
            if lowest < -TOUCH:
                moving.append(dists[i] < 0)
            elif lowest > TOUCH and extend:
                moving.append(dists[i] < BASE_REACH * lowest)
            else:
                moving.append(np.zeros(len(worlds[i]), bool))
    return moving


def _reshaped_parts(parts: Sequence[trimesh.Trimesh], local: list[np.ndarray],
                    moving: list[np.ndarray]) -> list[trimesh.Trimesh]:
    """The convex parts over their moved vertices (object frame); parts flattened away are dropped."""
    out = []
    for part, verts, m in zip(parts, local, moving):
        if not m.any():
            out.append(part)
            continue
        try:
            p = trimesh.convex.convex_hull(verts)
        except QhullError:
            continue  # flattened onto the support entirely: nothing of it is left above
        if p.is_volume and p.volume > MIN_PART_VOLUME:
            out.append(p)
    return out


def _over(com: np.ndarray, contact: np.ndarray, up: np.ndarray) -> bool:
    """Whether ``com`` projects along ``up`` inside the convex hull of the ``contact`` points."""
    polygon = contact_polygon(contact, up)
    return polygon is not None and polygon.margin(com) >= 0.0
