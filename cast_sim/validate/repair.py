"""The settle loop: settle the exported scene in MuJoCo and PyBullet, say why each object
that moves moves, repair it with the smallest change, and settle again.

    scene, reports = settle_loop(scene_dir, scene, formats, export_options, SettleLoopOptions())

One round is a check and, when something moved, a diagnosis and a repair:

1. **Check.** Each engine settles the exported models (``scene.xml``, ``urdf/``) from the
   current poses for ``options.seconds`` and judges every object (:func:`judge`).
2. **Diagnose** each object that moved beyond the tolerance in any engine, or that starts
   more than :data:`PENETRATION_CAUSE` inside another body (see :data:`CAUSES`): it overlaps a neighbour or the floor at t = 0 (``sinks`` or ``pops``),
   rests with its centre of mass outside its contact patch (``rolls``, or ``topples`` when
   tall), moves without turning (``slides``), or only moved because something it touches
   moved (``knocked``).
3. **Repair** with the smallest change that can work, escalating per object over the rounds
   (:data:`LADDERS`): push an overlapping object out along the contact normal; extend the
   hidden base along gravity down to the support under the centre of mass (nothing visible
   moves; refused where the depth map saw through that space); re-seat the object in its
   settled orientation back where the photo put it (pushed out of what it would then start
   inside); as a last resort accept the settled pose (of it and of what it knocked), never
   one that moves the visible surface farther than :data:`SETTLED_MAX_MOVE`.

The loop ends when both engines agree that everything stays, or when ``rounds`` checks or
``budget_s`` CPU seconds of this process are used up (said in a warning; CPU time, not wall
time, so that what else runs on the machine does not change the scene); repairs that leave
as many objects moving as an earlier check found are undone. Every repair is recorded in ``scene.json``
(``correction.settle_loop``) with its cause, what changed and how far the visible surface
moved; every refused settled pose too.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import mujoco
import numpy as np
import trimesh

from cast_sim.correct.options import SettleLoopOptions
from cast_sim.geometry import contact_polygon
from cast_sim.progress import Progress, or_silent
from cast_sim.scene import Scene, SceneObject
from cast_sim.validate.mujoco_settle import settle_mujoco
from cast_sim.validate.pybullet_settle import settle_pybullet
from cast_sim.validate.report import (
    ENGINE_FORMAT,
    EngineReport,
    ValidateOptions,
    rotation_angle_deg,
)

log = logging.getLogger(__name__)

DEFAULT_OPTIONS = SettleLoopOptions()
"""The defaults, shared as the default argument of :func:`settle_loop`."""

# ----------------------------------------------------------------------------- constants
CAUSES = ("sinks", "pops", "rolls", "topples", "slides", "knocked")
"""Why an object moves: it starts inside a neighbour or the floor and is pushed down
(``sinks``) or out (``pops``); its centre of mass lies outside its contact patch and it
turns over (``rolls``, ``topples`` when tall); it moves without turning (``slides``: a
tilted support); or it is only moved by a neighbour that moves on its own (``knocked``)."""
LADDERS = {
    "sinks": ("separate", "reseat", "settled"),
    "pops": ("separate", "reseat", "settled"),
    "rolls": ("extend_base", "reseat", "settled"),
    "topples": ("extend_base", "reseat", "settled"),
    "slides": ("settled",),
    "knocked": ("wait", "reseat", "settled"),
}
"""The repairs tried for each cause, one per round, smallest change first. ``separate``
pushes the object out of its deepest overlap; ``extend_base`` extends its hidden bottom
along gravity to meet its support under its centre of mass (a collision part: the visible
surface does not move); ``reseat`` keeps the settled orientation (the contact the engine
found) and puts the centre of mass back where the photo put it; ``settled`` accepts the
settled pose; neither moves the visible surface farther than :data:`SETTLED_MAX_MOVE`.
``wait`` leaves an object knocked by a neighbour to that neighbour's repair. A sliding
object turns no differently when re-seated, hence straight to its settled pose."""
_SETTLE = {"mujoco": settle_mujoco, "pybullet": settle_pybullet}
PENETRATION_CAUSE = 5e-4
"""Two bodies overlapping deeper than this at t = 0, m, are pushed apart by the engines
(PyBullet's margin hides up to 1.5 mm of it from its own contact report)."""
SEPARATION_CLEARANCE = 2e-4
"""A separated object ends this far outside its neighbour, m."""
SEPARATION_PASSES = 4
"""Separate, re-measure, separate again: the deepest contact changes as the object moves."""
CONTACT_BAND = 1e-3
"""Collision vertices within this of the floor or of another object form the contact patch, m."""
BASE_RADIUS_SHARES = (0.3, 0.15, 0.08)
"""An extended base's disc under the centre of mass, as shares of the narrowest footprint
width (never past the footprint's edge), widest first: a narrower one is tried when a wider
one would show or start inside the support."""
BASE_DISC_POINTS = 16
"""Points on that disc's rim."""
BASE_RAY_START = 0.01
"""The rays finding an object's underside start this far below its lowest point, m."""
BASE_OVERLAP = 5e-4
"""An extended base reaches this far up into the object (no seam between the parts), m."""
BASE_PROBES = 200
"""Surface points of an extended base checked for overlap with the other objects."""
MAX_EXTEND = 0.015
"""Without a depth map, the most an object's hidden bottom is extended down to its
support, m: a larger gap would likely show."""
MAX_EXTEND_SEEN = 0.05
"""With a depth map, the most an object's bottom is extended (the depth map says whether
the part would show), m."""
SEEN_MARGIN = 0.005
"""A point of an extended base this far in front of the measured depth would have been seen, m."""
SEEN_SHARE = 0.02
"""An extended base with more of its surface than this seen is refused (depth noise and the
pixel grid leave a few stray points)."""
SETTLED_MAX_MOVE = 0.02
"""A repair that moves an object's visible surface farther than this (mean, m; twice the
judge's tolerance) is not made: the object stays where the photo put it and is reported as
still moving."""
TALL_RATIO = 1.5
"""An object this many times taller than its narrowest footprint width topples, not rolls."""
VISIBLE_SAMPLES = 2000
"""Surface samples that measure how far the visible surface of a repaired object moved."""


@dataclass(frozen=True)
class Diagnosis:
    """Why one object moved in one round."""

    name: str
    cause: str
    """One of :data:`CAUSES`."""
    engine: str
    """The engine it moved most in (its settled pose is that engine's)."""
    translation_drift: float
    """How far its frame origin moved there, m."""
    rotation_drift_deg: float
    """How far it turned there, deg."""
    detail: str
    """The evidence, in words."""
    partner: str | None = None
    """The body it overlaps (``sinks``/``pops``) or that knocked it (``knocked``)."""


@dataclass(frozen=True)
class Repair:
    """One repair of one object, as recorded in ``scene.json``."""

    round: int
    name: str
    cause: str
    repair: str
    """One of the repairs in :data:`LADDERS`."""
    engine: str
    detail: str
    translation_mm: float
    """How far the object's frame moved, mm."""
    rotation_deg: float
    """How far it turned, deg."""
    visible_moved_mm: float
    """Mean distance from its camera-facing surface before to its surface after, mm."""
    before_world_from_object: np.ndarray
    after_world_from_object: np.ndarray

    def to_json(self) -> dict[str, Any]:
        return {
            "round": self.round, "object": self.name, "cause": self.cause, "repair": self.repair,
            "engine": self.engine, "detail": self.detail,
            "translation_mm": round(self.translation_mm, 3),
            "rotation_deg": round(self.rotation_deg, 3),
            "visible_moved_mm": round(self.visible_moved_mm, 3),
            "before_world_from_object": np.round(self.before_world_from_object, 9).tolist(),
            "after_world_from_object": np.round(self.after_world_from_object, 9).tolist(),
        }


# ----------------------------------------------------------------------------- geometry
def _world_vertices(o: SceneObject, world_from_object: np.ndarray) -> np.ndarray:
    """Every collision part's vertices at ``world_from_object`` (the visual mesh's when none)."""
    parts = o.collision or (o.mesh,)
    v = np.concatenate([np.asarray(p.vertices, float) for p in parts])
    return v @ world_from_object[:3, :3].T + world_from_object[:3, 3]


def _world_com(o: SceneObject, world_from_object: np.ndarray) -> np.ndarray:
    com = np.zeros(3) if o.center_of_mass is None else np.asarray(o.center_of_mass, float)
    return world_from_object[:3, :3] @ com + world_from_object[:3, 3]


def _com_margin(o: SceneObject, world_from_object: np.ndarray, others: list[trimesh.Trimesh]) -> float:
    """How far (m) the centre of mass projects inside its contact patch along gravity
    (negative outside; -inf when the patch is a point or a line). The patch is the hull of
    the collision vertices within :data:`CONTACT_BAND` of the floor or of ``others`` (the
    other objects' collision parts, world frame)."""
    from cast_sim.geometry import Raycaster

    v = _world_vertices(o, world_from_object)
    near = v[:, 2] <= CONTACT_BAND
    if others:
        near |= Raycaster(others).distance(v) <= CONTACT_BAND
    polygon = contact_polygon(v[near], np.array([0.0, 0.0, 1.0]))
    if polygon is None:
        return -np.inf
    return polygon.margin(_world_com(o, world_from_object))


def _others(scene: Scene, poses: dict[str, np.ndarray], name: str) -> list[trimesh.Trimesh]:
    """The collision parts of every object but ``name`` at ``poses``, world frame."""
    return [part.copy().apply_transform(poses[o.name]) for o in scene.objects if o.name != name
            for part in (o.collision or (o.mesh,))]


def _is_tall(o: SceneObject, world_from_object: np.ndarray) -> bool:
    v = _world_vertices(o, world_from_object)
    extent = np.ptp(v, axis=0)
    return bool(extent[2] >= TALL_RATIO * max(min(extent[0], extent[1]), 1e-9))


class _Overlaps:
    """MuJoCo's collision detection on the exported ``scene.xml`` at chosen poses: the
    deepest overlap of each object with any other body, and its normal."""

    def __init__(self, scene_dir: Path, scene: Scene) -> None:
        from cast_sim.validate.mujoco_settle import _load_model, _object_body_ids

        self.model = _load_model(scene_dir, scene)
        self.data = mujoco.MjData(self.model)
        self.names = scene.names
        self.body_ids = _object_body_ids(self.model, scene_dir, self.names)
        self.index = {b: n for b, n in zip(self.body_ids, self.names)}

    def deepest(self, poses: dict[str, np.ndarray], name: str) -> tuple[float, np.ndarray, str]:
        """The deepest overlap of ``name`` at ``poses``: (depth m, unit normal pointing out of
        the other body towards ``name``, the other body's name or ``floor``)."""
        from cast_sim.validate.mujoco_settle import _place

        _place(self.model, self.data, self.body_ids, [poses[n] for n in self.names])
        best = (0.0, np.array([0.0, 0.0, 1.0]), "floor")
        target = self.body_ids[self.names.index(name)]
        for k in range(self.data.ncon):
            c = self.data.contact[k]
            b1 = int(self.model.geom_bodyid[c.geom1])
            b2 = int(self.model.geom_bodyid[c.geom2])
            if target not in (b1, b2) or b1 == b2 or -float(c.dist) <= best[0]:
                continue
            normal = np.array(c.frame[:3], float)  # from geom1 to geom2
            other = b2 if b1 == target else b1
            if b1 == target:
                normal = -normal
            best = (-float(c.dist), normal, self.index.get(other, "floor"))
        return best


def _visible_moved(o: SceneObject, before: np.ndarray, after: np.ndarray, camera_position: np.ndarray) -> float:
    """Mean distance (m) from the camera-facing surface at ``before`` to the surface at ``after``."""
    if np.allclose(before, after):
        return 0.0
    from scipy.spatial import cKDTree

    points, faces = trimesh.sample.sample_surface_even(o.mesh, VISIBLE_SAMPLES, seed=0)
    normals = o.mesh.face_normals[faces]
    b = points @ before[:3, :3].T + before[:3, 3]
    facing = np.einsum("ij,ij->i", normals @ before[:3, :3].T, camera_position - b) > 0
    if not facing.any():
        facing[:] = True
    a = points @ after[:3, :3].T + after[:3, 3]
    distance, _ = cKDTree(a).query(b[facing])
    return float(distance.mean())


# ----------------------------------------------------------------------------- diagnosis
def _worst_engine(name: str, reports: dict[str, EngineReport]) -> tuple[str, float, float]:
    """The engine ``name`` moved most in (drifts over the tolerances), with its drifts (the
    first engine's when it stayed in all of them: an overlap flagged it)."""
    best: tuple[str, float, float, float] | None = None
    for engine, report in reports.items():
        s = next(x for x in report.objects if x.name == name)
        score = s.translation_drift / report.translation_tol + s.rotation_drift_deg / report.rotation_tol_deg
        if best is None or score > best[3]:
            best = (engine, s.translation_drift, s.rotation_drift_deg, score)
    assert best is not None
    return best[:3]


def _touching(reports: dict[str, EngineReport], engine: str, name: str) -> set[str]:
    """The objects ``name`` touches at t = 0 in ``engine`` (not the floor)."""
    out = set()
    for c in reports[engine].contacts:
        if name in (c.a, c.b):
            out.add(c.b if c.a == name else c.a)
    return out - {name, "floor"}


def movers(scene: Scene, reports: dict[str, EngineReport], overlaps: _Overlaps | None) -> list[str]:
    """The objects to repair: those that moved in any engine, and those that start inside a
    neighbour or the floor deeper than :data:`PENETRATION_CAUSE` (the engines push them out,
    if not always beyond the tolerance)."""
    moved = {n for r in reports.values() for n in r.unstable}
    if overlaps is not None:
        poses = {o.name: o.world_from_object for o in scene.objects}
        moved |= {n for n in scene.names if overlaps.deepest(poses, n)[0] > PENETRATION_CAUSE}
    return sorted(moved, key=scene.names.index)


def diagnose(
    scene: Scene, reports: dict[str, EngineReport], overlaps: _Overlaps | None,
    names: list[str] | None = None,
) -> list[Diagnosis]:
    """Why each of the :func:`movers` (``names`` when already found) moves (see :data:`CAUSES`)."""
    poses = {o.name: o.world_from_object for o in scene.objects}
    by_name = {o.name: o for o in scene.objects}
    names = movers(scene, reports, overlaps) if names is None else names
    own: dict[str, Diagnosis] = {}
    rest: list[str] = []
    for name in names:
        o = by_name[name]
        engine, drift, turn = _worst_engine(name, reports)
        depth, _, partner = (overlaps.deepest(poses, name) if overlaps is not None
                             else (0.0, None, "floor"))
        if depth > PENETRATION_CAUSE:
            final = reports[engine].final_world_from_object[name]
            cause = "pops" if final[2, 3] >= poses[name][2, 3] else "sinks"
            own[name] = Diagnosis(name, cause, engine, drift, turn,
                                  f"starts {depth * 1000:.1f} mm inside {partner}", partner)
            continue
        margin = _com_margin(o, poses[name], _others(scene, poses, name))
        if margin < 0:
            cause = "topples" if _is_tall(o, poses[name]) else "rolls"
            detail = ("centre of mass outside its contact patch" if np.isinf(margin) else
                      f"centre of mass {-margin * 1000:.1f} mm outside its contact patch")
            own[name] = Diagnosis(name, cause, engine, drift, turn, detail)
            continue
        rest.append(name)
    out = dict(own)
    for name in rest:
        engine, drift, turn = _worst_engine(name, reports)
        knockers = sorted(_touching(reports, engine, name) & set(own))
        if knockers:
            out[name] = Diagnosis(name, "knocked", engine, drift, turn,
                                  f"touches {', '.join(knockers)}, which moved on its own", knockers[0])
        elif turn <= reports[engine].rotation_tol_deg:
            out[name] = Diagnosis(name, "slides", engine, drift, turn, "moved without turning")
        else:
            o = by_name[name]
            cause = "topples" if _is_tall(o, poses[name]) else "rolls"
            out[name] = Diagnosis(name, cause, engine, drift, turn,
                                  f"turned {turn:.1f} deg on a contact patch that holds its centre of mass")
    return [out[n] for n in names]


# ----------------------------------------------------------------------------- repairs
def _separate(o: SceneObject, poses: dict[str, np.ndarray], overlaps: _Overlaps) -> tuple[np.ndarray, str]:
    """Push ``o`` out of its deepest overlaps along their normals."""
    pose = poses[o.name].copy()
    moved = np.zeros(3)
    trial = dict(poses)
    for _ in range(SEPARATION_PASSES):
        trial[o.name] = pose
        depth, normal, _ = overlaps.deepest(trial, o.name)
        if depth <= PENETRATION_CAUSE / 2:
            break
        step = normal * (depth + SEPARATION_CLEARANCE)
        pose = pose.copy()
        pose[:3, 3] += step
        moved += step
    return pose, f"pushed {np.linalg.norm(moved) * 1000:.1f} mm out of its overlap"


def _shows(part: trimesh.Trimesh, scene: Scene) -> float:
    """Share of ``part``'s surface (world frame) the camera would have seen: in the image and
    more than :data:`SEEN_MARGIN` in front of the depth it measured there (where it saw the
    table or another object through the space the part fills)."""
    from cast_sim.reconstruct.voxels import project

    cam = scene.camera
    points = trimesh.sample.sample_surface_even(part, BASE_PROBES, seed=0)[0]
    rows, cols, z, ok = project(points, cam.K, cam.world_from_camera, cam.width, cam.height)
    seen = np.asarray(scene.depth, float)[rows, cols]
    ok &= np.isfinite(seen) & (seen > 0)
    return float(np.mean(ok & (z < seen - SEEN_MARGIN)))


def _extend_base(
    o: SceneObject, pose: np.ndarray, others: list[trimesh.Trimesh], scene: Scene
) -> tuple[SceneObject, str] | None:
    """``o`` with one more collision part: its hidden bottom extended along gravity to meet
    what is under it (the floor at z = 0 or ``others``, collision parts in the world frame),
    over a disc under its centre of mass. The part spans, at each point of the disc, from the
    object's underside down to the first surface below, so the object rests on a patch that
    holds its centre of mass. The disc is the widest of :data:`BASE_RADIUS_SHARES` of the
    narrowest footprint width (inside the footprint) whose part would not show (``scene``'s
    depth map saw through the space it fills: :func:`_shows`; without a depth map, a gap
    over :data:`MAX_EXTEND`) and would not start inside the support. None when no disc
    passes, or the centre of mass does not project inside the footprint."""
    from cast_sim.geometry import Raycaster

    v = _world_vertices(o, pose)
    footprint = contact_polygon(v, np.array([0.0, 0.0, 1.0]))
    com = _world_com(o, pose)
    inside = -np.inf if footprint is None else footprint.margin(com)
    if inside <= 0:
        return None
    below = v[:, 2].min() - BASE_RAY_START
    own = Raycaster([part.copy().apply_transform(pose) for part in (o.collision or (o.mesh,))])
    under = Raycaster(others) if others else None
    has_depth = scene.depth is not None and np.shape(scene.depth) == (scene.camera.height, scene.camera.width)
    width = float(np.ptp(v[:, :2], axis=0).min())
    for share in BASE_RADIUS_SHARES:  # the widest base that stays hidden and clear of the support
        radius = min(inside, share * width)
        angles = np.linspace(0.0, 2.0 * np.pi, BASE_DISC_POINTS, endpoint=False)
        xy = np.vstack([com[:2], com[:2] + radius * np.column_stack([np.cos(angles), np.sin(angles)])])
        up = np.column_stack([xy, np.full(len(xy), below), np.tile([0.0, 0.0, 1.0], (len(xy), 1))])
        underside = below + own.first_hit(up).astype(float)
        ok = np.isfinite(underside)
        support = np.zeros(len(xy))  # the floor
        if under is not None:
            down = np.column_stack([xy, underside, np.tile([0.0, 0.0, -1.0], (len(xy), 1))])
            down[~ok, 2] = below
            hit = under.first_hit(down).astype(float)
            support = np.maximum(support, np.where(np.isfinite(hit), down[:, 2] - hit, 0.0))
        gap = underside - support
        ok &= (gap >= 0) & (gap <= (MAX_EXTEND_SEEN if has_depth else MAX_EXTEND))
        if not ok[0] or ok.sum() < 4:
            continue
        top = np.column_stack([xy[ok], underside[ok] + BASE_OVERLAP])
        bottom = np.column_stack([xy[ok], support[ok]])
        try:
            part = trimesh.convex.convex_hull(np.vstack([top, bottom]))
        except Exception:  # noqa: BLE001 - qhull: degenerate points
            continue
        if not part.is_volume or part.volume <= 0:
            continue
        if has_depth and _shows(part, scene) > SEEN_SHARE:
            continue
        if under is not None:
            # Chords between points on a convex support's top pass inside it: such a base
            # would start inside its support (and pop), so it is no repair.
            probe = np.vstack([part.vertices, trimesh.sample.sample_surface_even(part, BASE_PROBES, seed=0)[0]])
            if -under.signed_distance(probe).min() > PENETRATION_CAUSE:
                continue
        part.apply_transform(np.linalg.inv(pose))
        extended = replace(o, collision=(*o.collision, part))
        return extended, (f"extended its hidden base down to its support, a disc of {radius * 2000:.0f} mm "
                          f"under its centre of mass (gap up to {gap[ok].max() * 1000:.1f} mm)")
    return None


def _reseat(o: SceneObject, start: np.ndarray, settled: np.ndarray) -> np.ndarray:
    """The settled orientation (the contact the engine found), the centre of mass moved back
    over where it started (height from the settled pose)."""
    pose = settled.copy()
    shift = _world_com(o, start) - _world_com(o, settled)
    pose[:2, 3] += shift[:2]
    return pose


# ----------------------------------------------------------------------------- the loop
@dataclass
class _State:
    """What the loop carries from round to round."""

    scene: Scene
    max_parts: int
    """The cap on collision parts per object (``CoacdOptions.max_hulls``): a base extension
    that would pass it is no repair."""
    step: dict[str, int] = field(default_factory=dict)
    """How far along its cause's ladder each object is."""
    repairs: list[Repair] = field(default_factory=list)
    shapes_changed: bool = False
    refused: list[dict[str, Any]] = field(default_factory=list)
    """Settled poses not accepted (too far from the photo's): recorded and said in the warning."""


def _check(scene_dir: Path, scene: Scene, engines: Sequence[str], options: ValidateOptions) -> dict[str, EngineReport]:
    start = {o.name: o.world_from_object for o in scene.objects}
    return {e: _SETTLE[e](scene_dir, scene, options, start=start) for e in engines}


def _repair_round(
    state: _State, reports: dict[str, EngineReport], overlaps: _Overlaps | None, round_: int,
    moving: list[str],
) -> bool:
    """Diagnose and repair ``moving`` (the check's :func:`movers`); True when something changed."""
    scene = state.scene
    poses = {o.name: o.world_from_object for o in scene.objects}
    camera = scene.camera.world_from_camera[:3, 3]
    objects = {o.name: o for o in scene.objects}
    diagnoses = diagnose(scene, reports, overlaps, moving)
    knocked_by: dict[str, list[str]] = {}
    for d in diagnoses:
        if d.cause == "knocked" and d.partner is not None:
            knocked_by.setdefault(d.partner, []).append(d.name)
    changed = False
    done: set[str] = set()  # repaired this round (a knocked one with its knocker's settled poses)
    for d in diagnoses:
        if d.name in done:
            continue
        ladder = LADDERS[d.cause]
        step = state.step.get(d.name, 0)
        repair = ladder[min(step, len(ladder) - 1)]
        state.step[d.name] = step + 1
        o = objects[d.name]
        before = poses[d.name]
        settled = reports[d.engine].final_world_from_object[d.name]
        detail = ""
        after = before
        if repair == "wait":
            continue
        if repair == "separate" and overlaps is None:
            repair = "reseat"  # no MuJoCo model to measure the overlap with
        if repair == "separate":
            after, detail = _separate(o, poses, overlaps)
        elif repair == "extend_base":
            current = scene.with_objects(list(objects.values()))
            extended = (None if len(o.collision) >= state.max_parts
                        else _extend_base(o, before, _others(current, poses, d.name), scene))
            if extended is None:
                repair = "reseat"
                state.step[d.name] += 1
            else:
                objects[d.name], detail = extended
                state.shapes_changed = True
        if repair == "reseat":
            after = _reseat(o, before, settled)
            if _visible_moved(o, before, after, camera) > SETTLED_MAX_MOVE:
                repair = "settled"  # turned so far that re-seating moves what the photo shows
                detail = "re-seated its visible surface would move too far"
            elif overlaps is not None:
                trial = dict(poses)
                trial[d.name] = after
                depth, _, partner = overlaps.deepest(trial, d.name)
                if depth > PENETRATION_CAUSE:
                    # Re-seated inside what holds it: pushed out along the overlap's normal.
                    pushed, pushed_detail = _separate(o, trial, overlaps)
                    trial[d.name] = pushed
                    left, _, _ = overlaps.deepest(trial, d.name)
                    if left > PENETRATION_CAUSE or _visible_moved(o, before, pushed, camera) > SETTLED_MAX_MOVE:
                        repair, after = "settled", settled
                        detail = f"re-seated it would start {depth * 1000:.1f} mm inside {partner}"
                    else:
                        after = pushed
                        detail = (f"settled orientation, centre of mass back where the photo put it, "
                                  f"{pushed_detail} with {partner}")
            if repair == "reseat" and not detail:
                detail = "settled orientation, centre of mass back where the photo put it"
        if repair == "settled":
            after = settled
        moved = _visible_moved(o, before, after, camera)
        if moved > SETTLED_MAX_MOVE:
            state.refused.append({"round": round_, "object": d.name, "cause": d.cause, "repair": repair,
                                  "detail": f"{d.detail}; {detail or 'no smaller repair held'}",
                                  "visible_moved_mm": round(moved * 1000, 1)})
            continue
        if repair == "settled":
            detail = detail or f"accepted its settled pose in {d.engine}"
            for other in knocked_by.get(d.name, []):
                if other in done:
                    continue
                done.add(other)
                other_after = reports[d.engine].final_world_from_object[other]
                state.repairs.append(_record(round_, objects[other], "knocked", "settled", d.engine,
                                             f"settled with {d.name}", poses[other], other_after, camera))
                poses[other] = other_after
        poses[d.name] = after
        done.add(d.name)
        log.info("settle loop round %d: %s %s -> %s (%s)", round_, d.name, d.cause, repair, detail)
        state.repairs.append(_record(round_, o, d.cause, repair, d.engine,
                                     f"{d.detail}; {detail}", before, after, camera, moved))
        changed = True
    state.scene = scene.with_objects(
        [replace(objects[o.name], world_from_object=poses[o.name]) for o in scene.objects]
    )
    return changed


def _record(round_: int, o: SceneObject, cause: str, repair: str, engine: str, detail: str,
            before: np.ndarray, after: np.ndarray, camera: np.ndarray,
            moved: float | None = None) -> Repair:
    """The record of one repair; ``moved`` (m) when the visible move is measured already."""
    return Repair(
        round=round_, name=o.name, cause=cause, repair=repair, engine=engine, detail=detail,
        translation_mm=float(np.linalg.norm(after[:3, 3] - before[:3, 3]) * 1000),
        rotation_deg=rotation_angle_deg(before[:3, :3], after[:3, :3]),
        visible_moved_mm=(_visible_moved(o, before, after, camera) if moved is None else moved) * 1000,
        before_world_from_object=before.copy(), after_world_from_object=after.copy(),
    )


def loop_engines(options: SettleLoopOptions, formats: Sequence[str]) -> tuple[str, ...]:
    """The loop's engines whose file is among the exported ``formats``."""
    return tuple(e for e in options.engines if ENGINE_FORMAT[e] in formats)


def settle_loop(
    scene_dir: str | Path,
    scene: Scene,
    formats: Sequence[str],
    export_options: Any,
    options: SettleLoopOptions = DEFAULT_OPTIONS,
    progress: Progress | None = None,
) -> tuple[Scene, dict[str, EngineReport]]:
    """Check the exported scene in the simulators and repair what moves (module docstring).

    Args:
        scene_dir: The folder :func:`cast_sim.export.export` has just written.
        scene: The exported scene.
        formats: The formats written (the loop rewrites them after a repair).
        export_options: The ``ExportOptions`` they were written with.
        options: Rounds, budget, engines and each check's duration and tolerances.
        progress: Called with a line per round.

    Returns:
        The scene (repaired poses and shapes, ``correction["settle_loop"]`` filled; its files
        rewritten when anything changed) and the last check's reports (empty when the loop
        did not run).
    """
    from cast_sim.export import write_formats

    say = or_silent(progress)
    scene_dir = Path(scene_dir)
    engines = loop_engines(options, formats)
    check = ValidateOptions(
        engines=engines or ("mujoco",), seconds=options.seconds, preview=False,
        translation_tol=options.translation_tol, rotation_tol_deg=options.rotation_tol_deg,
    )
    if options.rounds == 0 or not engines or not scene.objects:
        return scene, {}
    t0 = time.perf_counter()
    cpu0 = time.process_time()
    state = _State(scene, max_parts=export_options.coacd.max_hulls)
    overlaps = _Overlaps(scene_dir, scene) if "mujoco" in engines else None
    first: dict[str, float] = {}
    reports: dict[str, EngineReport] = {}
    status = "rounds"
    checks_run = 0
    best: tuple[list[str], int, Scene, dict[str, EngineReport], int] | None = None
    moving: list[str] = []
    for round_ in range(1, options.rounds + 1):
        reports = _check(scene_dir, state.scene, engines, check)
        checks_run += 1
        if not first:
            first = {e: r.stable_fraction for e, r in reports.items()}
        moving = movers(state.scene, reports, overlaps)
        if best is None or len(moving) < len(best[0]):
            best = (moving, checks_run, state.scene, reports, len(state.repairs))
        if not moving:
            status = "stable"
            break
        say(f"settle loop, round {round_}: {len(moving)} to repair ({', '.join(moving)})")
        if round_ == options.rounds:
            break
        if time.process_time() - cpu0 > options.budget_s:
            status = "budget"
            break
        if not _repair_round(state, reports, overlaps, round_, moving):
            status = "no repair"
            break
        if state.shapes_changed:
            # The engines load the collision parts from the files: write them before the next check.
            write_formats(state.scene, scene_dir, [f for f in formats if f in ("mjcf", "urdf")],
                          replace(export_options, preview=False), meshes=True)
            overlaps = _Overlaps(scene_dir, state.scene) if overlaps is not None else None
    reverted = None
    still = moving
    if best is not None and best[1] != checks_run and len(moving) >= len(best[0]):
        # Repairs that left as many objects moving as an earlier check found are no repairs:
        # back to that check's scene (the smallest change that was as good).
        still, reverted, state.scene, reports, kept = best
        state.repairs = state.repairs[:kept]
        state.shapes_changed = True  # the files hold the later shapes: write the kept ones
    record = {
        "status": status,
        "checks": checks_run,
        "reverted_to_check": reverted,
        "seconds": round(time.perf_counter() - t0, 3),
        "cpu_seconds": round(time.process_time() - cpu0, 3),
        "engines": list(engines),
        "stable_before": {e: round(f, 4) for e, f in first.items()},
        "stable_after": {e: round(r.stable_fraction, 4) for e, r in reports.items()},
        "still_moving": still,
        "repairs": [r.to_json() for r in state.repairs],
        "refused": state.refused,
    }
    scene = replace(state.scene, correction={**state.scene.correction, "settle_loop": record})
    if still:
        why = {"budget": "the time budget ran out", "no repair": "no repair left"}.get(status, "the rounds ran out")
        far = dict.fromkeys(f"{r['object']} ({r['repair']} {r['visible_moved_mm']:.0f} mm away)"
                            for r in state.refused)
        refused = f"; not moved that far from the photo: {', '.join(far)}" if far else ""
        scene = scene.with_warning(
            f"settle loop: {', '.join(still)} still move(s) after {checks_run} check(s) ({why}{refused})"
        )
    if state.repairs or reverted is not None:
        say(f"settle loop: {len(state.repairs)} repair(s), "
            f"{'everything stays' if not still else f'{len(still)} still moving'}")
        scene = write_formats(scene, scene_dir, formats, replace(export_options, preview=False),
                              meshes=state.shapes_changed).scene
    return scene.with_timing("settle_loop", time.perf_counter() - t0), reports
