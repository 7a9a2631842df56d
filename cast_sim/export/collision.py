"""Collision geometry: parts built from a profile, or CoACD in worker processes; cached, capped.

A body with a profile about a vertical axis has its parts built from it
(``construct.py``: instant, within the tolerance); nearly convex meshes are their hull.
Everything else is decomposed by CoACD, each mesh in its own short-lived worker process (a
plain Python script that imports only numpy and coacd, see ``_coacd_worker.py``): CoACD has
known crashes in long loops, and a worker that crashes or exceeds the timeout is killed
without taking the others down. Results are cached on disk keyed by the mesh geometry and
the parameters. Every part is capped to ``max_hull_vertices`` vertices (PhysX's limit is 64)
and each object to ``max_hulls`` parts; below that cap, CoACD's parts that stand off the
object's surface are split, then neighbours whose joint hull keeps to the tolerance are
joined (``refine.py``). Every object's parts are measured against its
mesh (``collision_fit``).
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import pickle
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor, as_completed
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import trimesh

from cast_sim.decimate import decimate_watertight
from cast_sim.errors import ExportError
from cast_sim.export.construct import profile_parts, residual_parts
from cast_sim.export.options import CoacdOptions, ExportOptions
from cast_sim.export.refine import (
    MIN_PART_VOLUME,
    PartFit,
    SurfaceQuery,
    covered_samples,
    merge_within,
    part_fit,
    refine_parts,
)
from cast_sim.progress import Progress, report_count
from cast_sim.scene import Scene, SceneObject

log = logging.getLogger(__name__)

# ----------------------------------------------------------------------------- constants
_CACHE_VERSION = "coacd-v11"
"""Part of every cache key: bumped whenever the parts computed for the same mesh change."""
DECOMPOSE_STEP = "convex decomposition"
"""The step name :func:`decompose_meshes` counts objects under (see :mod:`cast_sim.progress`)."""
HULL_SNAP_DECIMALS = 5
"""Points are snapped to this many decimals of a metre (10 um) when qhull's hull of the raw
points does not close (near-coincident marching-cubes vertices)."""
FLAT_TOL = 1e-4
"""Hull vertices within this distance (m) of a common plane form a flat side (a base, a top)."""
FLAT_ANGLE_DEG = 10.0
"""A hull face joins a flat side only when its normal is within this angle of the side's."""
FLAT_MIN_AREA = 0.02
"""Sides with less than this fraction of the hull's area are not kept whole."""
FLAT_SEEDS = 8
"""Outline vertices of each flat side that the vertex cap keeps first."""
LEVEL_TOL = 3e-4
"""Vertices within this distance (m) of an object's lowest (highest) height form its base (top)."""
PROFILE_COMPLETION = "rotational"
"""The completion (``carve+rotational``) whose objects' parts are built from their profile."""
BUILT_EXCESS_SHARE = 0.02
"""A mesh's hull is its one part when at most this share of the hull's area stands more than
the tolerance outside the mesh (a book whose pages dip a little); parts built from a profile
are kept when at most this share of their area does..."""
BUILT_COVERAGE = 0.98
"""...and they cover at least this share of its surface to the tolerance, with the parts of
what the profile leaves out (a mug's handle: :func:`residual_parts`)."""



@dataclass(frozen=True)
class Decomposition:
    """The collision parts of one mesh and how they were obtained.

    Attributes:
        parts: Convex parts in the mesh's frame.
        method: ``coacd``, ``convex`` (nearly convex, CoACD skipped), ``profile`` (built
            from the object's profile about a vertical axis, CoACD skipped) or ``hull-fallback``.
        cached: True when the parts came from the cache (CoACD did not run).
        seconds: Wall time spent on this mesh (0 for a cache hit).
        warning: Why CoACD was abandoned, for ``hull-fallback``.
        fit: How closely the parts follow the mesh, to the options' tolerance.
    """

    parts: tuple[trimesh.Trimesh, ...]
    method: str
    cached: bool = False
    seconds: float = 0.0
    warning: str | None = None
    fit: PartFit | None = None


def fit_record(fit: PartFit | None, tolerance: float) -> dict[str, float]:
    """What ``scene.json`` ``collision_fit`` says of a fit (empty without one)."""
    if fit is None:
        return {}
    return {"tolerance_mm": round(tolerance * 1000, 3), "worst_excess_mm": round(fit.worst_excess * 1000, 3),
            "excess_share": round(fit.excess_share, 4), "coverage": round(fit.coverage, 4)}


def geometry_only(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    """The mesh's geometry with vertices merged (texture seams split vertices)."""
    return trimesh.Trimesh(np.asarray(mesh.vertices, float), np.asarray(mesh.faces), process=True)


def _hull(points: np.ndarray) -> trimesh.Trimesh | None:
    points = np.asarray(points, float)
    h = _hull_once(points)
    if h is None and len(points) >= 4:
        # Near-coincident points (marching-cubes vertices a few nm apart) can make qhull
        # return facets that do not close; snapping them merges them and keeps the shape.
        h = _hull_once(np.unique(np.round(points, HULL_SNAP_DECIMALS), axis=0))
    return h


def _hull_once(points: np.ndarray) -> trimesh.Trimesh | None:
    try:
        with np.errstate(invalid="ignore", divide="ignore"):
            h = trimesh.convex.convex_hull(points)
    except Exception:  # noqa: BLE001 - qhull fails on flat/degenerate point sets
        return None
    if len(h.faces) < 4 or not h.is_volume or h.volume < MIN_PART_VOLUME:
        return None
    return h


def _farthest_points(points: np.ndarray, k: int) -> np.ndarray:
    centre = points.mean(axis=0)
    chosen = [int(np.argmax(np.linalg.norm(points - centre, axis=1)))]
    d = np.linalg.norm(points - points[chosen[0]], axis=1)
    for _ in range(k - 1):
        i = int(np.argmax(d))
        chosen.append(i)
        d = np.minimum(d, np.linalg.norm(points - points[i], axis=1))
    return points[chosen]



def flat_sides(hull: trimesh.Trimesh) -> list[np.ndarray]:
    """The hull's flat sides large enough to stand on or hold something, largest first.

    A completion's flat base or top is flat only to tens of micrometres once decimated, so
    qhull splits it into many faces a fraction of a degree apart. A side is grown from the
    largest face not yet in one, over adjacent faces within :data:`FLAT_ANGLE_DEG` of its
    area-weighted normal while all its vertices stay within :data:`FLAT_TOL` of a plane.

    Returns:
        Per side of at least :data:`FLAT_MIN_AREA` of the hull's area, largest first, its
        vertex indices.
    """
    vertices = np.asarray(hull.vertices, float)
    faces = np.asarray(hull.faces)
    normals = np.asarray(hull.face_normals)
    areas = np.asarray(hull.area_faces)
    neighbours: list[list[int]] = [[] for _ in range(len(faces))]
    for f, g in np.asarray(hull.face_adjacency):
        neighbours[f].append(int(g))
        neighbours[g].append(int(f))
    cos_flat = np.cos(np.radians(FLAT_ANGLE_DEG))
    grouped = np.zeros(len(faces), bool)
    sides: list[tuple[float, np.ndarray, np.ndarray]] = []
    for seed in np.argsort(-areas):
        if grouped[seed]:
            continue
        grouped[seed] = True
        frontier = [int(seed)]
        weighted, n, area = normals[seed] * areas[seed], normals[seed], float(areas[seed])
        members = list(faces[seed])
        while frontier:
            for g in neighbours[frontier.pop()]:
                if grouped[g] or normals[g] @ n < cos_flat:
                    continue
                trial = weighted + normals[g] * areas[g]
                m = trial / np.linalg.norm(trial)
                if np.ptp(vertices[[*members, *faces[g]]] @ m) > FLAT_TOL:
                    continue
                grouped[g] = True
                frontier.append(g)
                weighted, n, area = trial, m, area + float(areas[g])
                members.extend(faces[g])
        if area >= 0.25 * FLAT_MIN_AREA * areas.sum():  # smaller pieces cannot add up to a side
            sides.append((area, n, np.unique(members)))
    # One flat side can come out in pieces where a noisy strip breaks the growth (a box's
    # base in two halves): pieces in one plane are joined.
    merged: list[tuple[float, np.ndarray, np.ndarray]] = []
    for area, n, idx in sorted(sides, key=lambda side: -side[0]):
        for k, (area_k, n_k, idx_k) in enumerate(merged):
            both = np.union1d(idx_k, idx)
            if n @ n_k >= cos_flat and np.ptp(vertices[both] @ n_k) <= 2.0 * FLAT_TOL:
                merged[k] = (area_k + area, n_k, both)
                break
        else:
            merged.append((area, n, idx))
    large = [side for side in merged if side[0] >= FLAT_MIN_AREA * areas.sum()]
    return [idx for _, _, idx in sorted(large, key=lambda side: -side[0])]


def _affine_distance(points: np.ndarray, chosen: list[int]) -> np.ndarray:
    """Distance of each point from the affine span of ``points[chosen]``."""
    rel = points - points[chosen[0]]
    if len(chosen) > 1:
        q, _ = np.linalg.qr((points[chosen[1:]] - points[chosen[0]]).T)
        rel = rel - (rel @ q) @ q.T
    return np.linalg.norm(rel, axis=1)


def _greedy_inner_hull(points: np.ndarray, k: int, seeds: Sequence[int] = ()) -> np.ndarray | None:
    """Indices of at most ``k`` of ``points`` (2-D or 3-D) whose hull approximates theirs best.

    Starts from ``seeds`` (completed to a simplex with the points farthest from their span)
    and adds, one at a time, the point farthest outside the current hull (the largest error).
    The subset's hull lies inside the full one and its worst deviation shrinks evenly over
    the surface. None when qhull fails on the set (degenerate), for the caller to fall back.
    """
    from scipy.spatial import ConvexHull, QhullError

    dim = points.shape[1]
    chosen = list(dict.fromkeys(int(s) for s in seeds))[:k]
    if not chosen:
        chosen = [int(np.argmax(np.linalg.norm(points - points.mean(axis=0), axis=1)))]
    while np.linalg.matrix_rank(points[chosen] - points[chosen[0]], tol=1e-9) < dim:
        d = _affine_distance(points, chosen)
        if d.max() < 1e-9:
            return None
        chosen.append(int(np.argmax(d)))
    try:
        hull = ConvexHull(points[chosen], incremental=True)
        while len(chosen) < k:
            eq = hull.equations
            dist = (points @ eq[:, :dim].T + eq[:, dim]).max(axis=1)
            dist[chosen] = -np.inf
            i = int(np.argmax(dist))
            if dist[i] <= 1e-9:
                break
            chosen.append(i)
            hull.add_points(points[i : i + 1])
        hull.close()
    except QhullError:
        return None
    return np.asarray(chosen)


def _side_seeds(vertices: np.ndarray, sides: list[np.ndarray], budget: int) -> list[int]:
    """Up to :data:`FLAT_SEEDS` outline vertices of each flat side, largest side first."""
    seeds: list[int] = []
    for idx in sides:
        if len(seeds) + 3 > budget:
            break
        pts = vertices[idx]
        centred = pts - pts.mean(axis=0)
        basis = np.linalg.svd(centred, full_matrices=False)[2][:2]
        keep = _greedy_inner_hull(centred @ basis.T, min(FLAT_SEEDS, budget - len(seeds)))
        if keep is not None:
            seeds.extend(int(i) for i in idx[keep])
    return seeds


def _level_sides(vertices: np.ndarray) -> list[np.ndarray]:
    """The vertices within :data:`LEVEL_TOL` of the lowest and of the highest height.

    Objects are built upright (object frame z up, the bottom on the support), so what they
    stand on and what holds things up are level in their own frame; a completion's base is
    level only to a fraction of a millimetre once smoothed and decimated, and qhull may then
    split it into pieces no flat side joins.
    """
    z = vertices[:, 2]
    sides = [np.nonzero(z <= z.min() + LEVEL_TOL)[0], np.nonzero(z >= z.max() - LEVEL_TOL)[0]]
    return [idx for idx in sides if len(idx) >= 3]


def _extremes(vertices: np.ndarray) -> list[int]:
    """The lowest and the highest vertex: kept, the capped hull keeps the object's height."""
    return [int(np.argmin(vertices[:, 2])), int(np.argmax(vertices[:, 2]))]


def capped_hull(points: np.ndarray, max_vertices: int) -> trimesh.Trimesh | None:
    """Convex hull of ``points`` with at most ``max_vertices`` vertices (None if degenerate).

    Above the cap the hull is rebuilt from a subset of its vertices: the outline of the base
    and the top (:func:`_level_sides`) and of each flat side (:func:`flat_sides`) first,
    then greedily the vertex farthest outside
    (:func:`_greedy_inner_hull`). The capped hull lies inside the full one, keeps each flat
    side it can stand on or hold something with whole and at its height, and deviates as
    little as the cap allows elsewhere. CoACD's own vertex cap and a farthest-point subset
    rounded a bottle's base (its lowest hull vertices 1-10 mm apart in height) and shaved a
    box's top by the height of its bevel; the correction then tilted the bottle up to
    5 degrees and sank what stood on the box.
    """
    h = _hull(points)
    if h is None or len(h.vertices) <= max_vertices:
        return h
    vertices = np.asarray(h.vertices, float)
    sides = [*_level_sides(vertices), *flat_sides(h)]
    seeds = [*_extremes(vertices), *_side_seeds(vertices, sides, max_vertices // 2)]
    keep = _greedy_inner_hull(vertices, max_vertices, seeds)
    return _hull(_farthest_points(vertices, max_vertices) if keep is None else vertices[keep])


SurfaceDistance = Callable[[np.ndarray], np.ndarray]
"""Signed distance (m, positive outside) of points to the mesh being decomposed."""


def surface_distance(mesh: trimesh.Trimesh) -> SurfaceDistance | None:
    """Signed distance to ``mesh`` (open3d BVH), or None when it is not closed (no inside)."""
    if not is_closed(mesh):
        return None
    return SurfaceQuery(mesh).distance


def _bulge(a: np.ndarray, b: np.ndarray, a_planes: np.ndarray, b_planes: np.ndarray,
           outside: SurfaceDistance | None = None) -> tuple[float, float]:
    """How far the joint hull of two parts reaches outside both: (deepest, added volume).

    The depth is measured at the joint hull's face centroids and edge midpoints that lie
    outside both parts (the faces bridging them): with ``outside``, as their distance outside
    the object's own surface; else as the distance outside the nearer part's facet planes.
    Against the parts alone the error compounds: the wall segments of a bowl's foot joined
    two at a time, each join bulging little beyond the last, into a ring whose hull was a
    disc 6 mm above the bowl's floor.
    """
    from scipy.spatial import ConvexHull, QhullError

    pts = np.vstack([a, b])
    try:
        hull = ConvexHull(pts)
    except (QhullError, ValueError):
        return 0.0, 0.0
    tri = pts[hull.simplices]
    samples = np.concatenate([tri.mean(1), (tri + np.roll(tri, 1, axis=1)).reshape(-1, 3) / 2])
    out_a = np.max(samples @ a_planes[:, :3].T + a_planes[:, 3], axis=1)
    out_b = np.max(samples @ b_planes[:, :3].T + b_planes[:, 3], axis=1)
    beyond = np.clip(np.minimum(out_a, out_b), 0.0, None)
    if outside is not None:
        bridge = samples[beyond > 1e-4]
        depth = float(np.clip(outside(bridge), 0.0, None).max()) if len(bridge) else 0.0
    else:
        depth = float(beyond.max())
    return depth, float(hull.volume)


def _planes(points: np.ndarray) -> np.ndarray:
    from scipy.spatial import ConvexHull, QhullError

    try:
        return ConvexHull(points).equations  # outward unit normals n and offsets c: n . x + c <= 0 inside
    except (QhullError, ValueError):
        return np.zeros((0, 4))


def cap_parts(parts: Sequence[trimesh.Trimesh], coacd: CoacdOptions,
              surface: trimesh.Trimesh | None = None) -> list[trimesh.Trimesh]:
    """Apply both caps: re-hull each part to the vertex cap, then merge down to ``max_hulls``
    (:func:`_merge_to_cap`) or, below it and given the object's closed ``surface``, refine the
    parts that stand off the surface (:func:`cast_sim.export.refine.refine_parts`) up to
    ``max_hulls``; then, given a closed ``surface``, join the neighbours whose joint hull keeps
    to the tolerance (:func:`cast_sim.export.refine.merge_within`)."""
    capped = [h for p in parts if (h := capped_hull(p.vertices, coacd.max_hull_vertices)) is not None]
    closed = surface is not None and is_closed(surface)
    if len(capped) > coacd.max_hulls:
        capped = _merge_to_cap(capped, coacd, surface)
    elif closed and coacd.refine_tolerance > 0.0:
        refined = refine_parts(capped, surface, coacd.refine_tolerance, coacd.max_hulls, coacd.seed)
        capped = [h for v in refined if (h := capped_hull(v, coacd.max_hull_vertices)) is not None]
    if closed and coacd.merge_to_tolerance and len(capped) > 1:
        lowest = float(surface.vertices[:, 2].min())
        capped = merge_within(capped, SurfaceQuery(surface, coacd.seed), coacd.tolerance,
                              lambda points: capped_hull(points, coacd.max_hull_vertices), coacd.seed,
                              on_base=lambda points: points[:, 2].min() <= lowest + LEVEL_TOL)
    return capped


def _merge_to_cap(capped: list[trimesh.Trimesh], coacd: CoacdOptions,
                  surface: trimesh.Trimesh | None) -> list[trimesh.Trimesh]:
    """``capped`` merged down to ``max_hulls`` parts.

    Greedy over all pairs: each step joins the two parts whose joint hull reaches least far
    outside them (to 0.1 mm; then the least added volume), so neighbours along a flat side go
    first and the cuts across a concavity (a mug's opening, a bowl's hollow) are kept longest.
    Depth first, because that is how far the collision surface stands off the object: merging
    by added volume alone put 3-5 mm bumps on a bowl's floor (thin but wide parts cost more
    volume than a short, deep bridge), and a fruit in it rocked. Given the object's closed
    ``surface``, the depth is measured against it (see :func:`_bulge`).
    """
    outside = surface_distance(surface) if surface is not None else None
    hulls = list(capped)
    points = [np.asarray(h.vertices, float) for h in capped]
    planes = [_planes(p) for p in points]
    volumes = [float(h.volume) for h in capped]
    alive = list(range(len(points)))
    cost: dict[tuple[int, int], tuple[float, float]] = {}

    def pair_cost(i: int, j: int) -> tuple[float, float]:
        if not len(planes[i]) or not len(planes[j]):
            return 0.0, 0.0  # a flat sliver: merging it costs nothing
        depth, volume = _bulge(points[i], points[j], planes[i], planes[j], outside)
        return round(depth, 4), volume - volumes[i] - volumes[j]

    for a in range(len(alive)):
        for b in range(a + 1, len(alive)):
            cost[(alive[a], alive[b])] = pair_cost(alive[a], alive[b])
    while len(alive) > coacd.max_hulls:
        i, j = min(cost, key=cost.__getitem__)
        merged = capped_hull(np.vstack([points[i], points[j]]), coacd.max_hull_vertices)
        alive = [k for k in alive if k not in (i, j)]
        cost = {pair: c for pair, c in cost.items() if i not in pair and j not in pair}
        if merged is None:  # degenerate union of two slivers: drop both
            continue
        hulls.append(merged)
        points.append(np.asarray(merged.vertices, float))
        planes.append(_planes(points[-1]))
        volumes.append(float(merged.volume))
        new = len(points) - 1
        for k in alive:
            cost[(k, new)] = pair_cost(k, new)
        alive.append(new)
    return [hulls[k] for k in alive]


def simplified(mesh: trimesh.Trimesh, max_faces: int) -> trimesh.Trimesh:
    """``mesh`` decimated to ``max_faces`` triangles (quadric error), or ``mesh`` itself when it
    is already small enough, ``max_faces`` is 0, or every decimation would open it up.

    CoACD is only given watertight meshes without preprocessing; a decimation that breaks
    watertightness would make it remesh (slow) or cut the wrong solid.
    """
    if max_faces <= 0 or len(mesh.faces) <= max_faces:
        return mesh
    return decimate_watertight(mesh, max_faces) or mesh


def _cache_key(mesh: trimesh.Trimesh, coacd: CoacdOptions) -> str:
    h = hashlib.sha256()
    h.update(_CACHE_VERSION.encode())
    h.update(np.ascontiguousarray(mesh.vertices, dtype=np.float64).tobytes())
    h.update(np.ascontiguousarray(mesh.faces, dtype=np.int64).tobytes())
    h.update(json.dumps(coacd.key(), sort_keys=True).encode())
    return h.hexdigest()


def _cache_read(path: Path) -> Decomposition | None:
    if not path.is_file():
        return None
    try:
        with np.load(path) as z:
            n = int(z["n"])
            method = str(z["method"])
            parts = tuple(
                trimesh.Trimesh(z[f"v{k}"], z[f"f{k}"], process=False) for k in range(n)
            )
            fit = PartFit(*(float(v) for v in z["fit"])) if "fit" in z else None
    except Exception as e:  # noqa: BLE001 - a corrupt entry is recomputed
        log.warning("ignoring unreadable CoACD cache entry %s (%s)", path, e)
        return None
    return Decomposition(parts=parts, method=method, cached=True, fit=fit)


def _cache_write(path: Path, d: Decomposition) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    arrays: dict[str, Any] = {"n": np.array(len(d.parts)), "method": np.array(d.method)}
    if d.fit is not None:
        arrays["fit"] = np.array([d.fit.worst_excess, d.fit.excess_share, d.fit.coverage])
    for k, p in enumerate(d.parts):
        arrays[f"v{k}"] = np.asarray(p.vertices, np.float64)
        arrays[f"f{k}"] = np.asarray(p.faces, np.int64)
    tmp = path.with_name(f"{path.stem}.{os.getpid()}.tmp.npz")
    np.savez(tmp, **arrays)
    os.replace(tmp, path)


_WORKER = Path(__file__).with_name("_coacd_worker.py")


def _worker_params(mesh: trimesh.Trimesh, coacd: CoacdOptions) -> dict[str, Any]:
    params = coacd.key()
    if params["preprocess_mode"] == "auto":
        # CoACD's manifold remeshing is useless on closed meshes and costly: it turns a
        # 1200-triangle mug into 105 000 triangles, and the cut then takes 30 s, not 4 s.
        params["preprocess_mode"] = "off" if is_closed(mesh) else "on"
    return params


def is_closed(mesh: trimesh.Trimesh) -> bool:
    """True when the surface is closed and consistently wound: every edge is shared by an even
    number of faces. Weaker than watertight: it admits the few non-manifold edges where the
    convex pieces of a boolean union touch along an edge, which CoACD cuts without remeshing."""
    if mesh.is_watertight:
        return bool(mesh.is_winding_consistent)
    _, counts = np.unique(mesh.edges_sorted, axis=0, return_counts=True)
    return bool(len(counts) and np.all(counts % 2 == 0) and mesh.is_winding_consistent)


class _Workers:
    """The live CoACD worker processes of one :func:`decompose_meshes` call.

    An interrupt (Ctrl-C, SIGTERM) reaches only the main thread, which waits on the
    threads that wait on the workers: :meth:`stop` kills every live worker and keeps queued
    jobs from starting, so the interrupt takes effect at once instead of after the queue.
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._live: set[subprocess.Popen] = set()
        self.stopped = False

    def start(self, env: dict[str, str] | None) -> subprocess.Popen | None:
        """A new worker, or None once stopped."""
        with self._lock:
            if self.stopped:
                return None
            proc = subprocess.Popen(
                [sys.executable, str(_WORKER)], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                stderr=subprocess.PIPE, env=env,
            )
            self._live.add(proc)
            return proc

    def done(self, proc: subprocess.Popen) -> None:
        with self._lock:
            self._live.discard(proc)

    def stop(self) -> None:
        """Kill every live worker; later :meth:`start` calls return None."""
        with self._lock:
            self.stopped = True
            live = list(self._live)
        for proc in live:
            proc.kill()


def _run_one(
    mesh: trimesh.Trimesh, params: dict[str, Any], timeout_s: float, threads: int = 0,
    workers: _Workers | None = None,
) -> tuple[str, Any, float]:
    """CoACD on one mesh in a fresh worker process: (status, parts or message, seconds).

    Status is ``ok``, ``error`` (CoACD raised), ``timeout`` (worker killed), ``crash`` or
    ``cancelled`` (``workers`` was stopped). ``threads`` > 0 caps CoACD's OpenMP threads.
    """
    job = pickle.dumps((np.asarray(mesh.vertices), np.asarray(mesh.faces), params))
    env = None
    if threads > 0:
        # CoACD parallelises over its pool of parts with OpenMP; workers running side by side
        # with one thread per core each would oversubscribe the cores (and spin-wait).
        env = {**os.environ, "OMP_NUM_THREADS": str(threads)}
    workers = workers or _Workers()
    t0 = time.monotonic()
    proc = workers.start(env)
    if proc is None:
        return "cancelled", "decomposition stopped", 0.0
    try:
        stdout, stderr = proc.communicate(job, timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.communicate()
        return "timeout", f"no result after {timeout_s:g} s", time.monotonic() - t0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        workers.done(proc)
    seconds = time.monotonic() - t0
    if workers.stopped:
        return "cancelled", "decomposition stopped", seconds
    if proc.returncode != 0 or not stdout:
        tail = stderr.decode(errors="replace").strip().splitlines()[-1:] or [""]
        return "crash", f"worker exit code {proc.returncode} {tail[0]}".strip(), seconds
    status, payload = pickle.loads(stdout)
    return status, payload, seconds


@dataclass(frozen=True)
class _Job:
    """One mesh queued for CoACD."""

    index: int
    mesh: trimesh.Trimesh
    """The mesh CoACD cuts (simplified to ``decimate_faces``)."""
    params: dict[str, Any]
    volume_ratio: float


@dataclass(frozen=True)
class _Batch:
    """What every step of one :func:`decompose_meshes` call shares."""

    coacd: CoacdOptions
    geoms: list[trimesh.Trimesh]
    keys: list[str]
    names: list[str]
    cache_root: Path
    use_cache: bool
    say: Progress

    built: list[bool] = field(default_factory=list)
    """Per mesh, whether its parts may be built from a profile."""
    surfaces: dict[int, SurfaceQuery] = field(default_factory=dict)

    def cache_path(self, i: int) -> Path:
        return self.cache_root / f"{self.keys[i]}.npz"

    def surface(self, i: int) -> SurfaceQuery:
        """Mesh ``i``'s distance queries (built once, shared by its construction and fit)."""
        if i not in self.surfaces:
            self.surfaces[i] = SurfaceQuery(self.geoms[i], self.coacd.seed)
        return self.surfaces[i]


def _without_coacd(batch: _Batch, i: int) -> Decomposition | _Job:
    """Mesh ``i``'s parts from the cache or, nearly convex, its capped hull; else its CoACD job.

    Raises:
        ExportError: The mesh is flat or degenerate.
    """
    g, coacd = batch.geoms[i], batch.coacd
    t0 = time.monotonic()
    if batch.use_cache and (hit := _cache_read(batch.cache_path(i))) is not None:
        batch.say(f"{batch.names[i]}: {len(hit.parts)} part(s) from cache")
        return hit
    hull = capped_hull(g.vertices, coacd.max_hull_vertices)
    if hull is None:
        raise ExportError(
            f"{batch.names[i]}: mesh is flat or degenerate (expected a solid with a convex hull "
            "of non-zero volume)"
        )
    volume_ratio = g.volume / g.convex_hull.volume if g.is_volume else 0.0
    fit = _fit(batch, i, [hull])
    if volume_ratio > coacd.convex_volume_ratio or (fit is not None and fit.excess_share <= BUILT_EXCESS_SHARE):
        d = Decomposition(parts=(hull,), method="convex", seconds=time.monotonic() - t0, fit=fit)
        if batch.use_cache:
            _cache_write(batch.cache_path(i), d)
        why = (f"volume ratio {volume_ratio:.3f}" if volume_ratio > coacd.convex_volume_ratio
               else f"its hull within {coacd.tolerance_mm:g} mm of it")
        batch.say(f"{batch.names[i]}: nearly convex ({why}), 1 part")
        return d
    if batch.built[i] and (built := _built(batch, i)) is not None:
        d = replace(built, seconds=time.monotonic() - t0)
        if batch.use_cache:
            _cache_write(batch.cache_path(i), d)
        batch.say(f"{batch.names[i]}: {len(d.parts)} part(s) built from its profile")
        return d
    small = simplified(g, coacd.decimate_faces)
    return _Job(i, small, _worker_params(small, coacd), volume_ratio)


def _fit(batch: _Batch, i: int, parts: Sequence[trimesh.Trimesh]) -> PartFit | None:
    """How closely ``parts`` follow mesh ``i`` (None when the mesh is not closed)."""
    g = batch.geoms[i]
    if not is_closed(g):
        return None
    return part_fit(list(parts), batch.surface(i), batch.coacd.tolerance, batch.coacd.seed)


def _built(batch: _Batch, i: int) -> Decomposition | None:
    """Mesh ``i``'s parts built from its profile (:func:`profile_parts`), when they keep to
    the tolerance; None when it has no such profile or they miss it."""
    g, coacd = batch.geoms[i], batch.coacd
    if not is_closed(g):
        return None
    points = profile_parts(g, coacd.tolerance, coacd.max_hulls, coacd.max_hull_vertices,
                           batch.surface(i), coacd.seed)
    if points is None:
        return None
    parts = [h for p in points if (h := capped_hull(p, coacd.max_hull_vertices)) is not None]
    fit = _fit(batch, i, parts)
    if fit is not None and fit.coverage < BUILT_COVERAGE:
        # What the profile leaves out (a handle) gets parts of its own.
        surface = batch.surface(i)
        left = surface.samples[~covered_samples(parts, surface, coacd.tolerance)]
        extra = residual_parts(left, surface, coacd.tolerance, coacd.max_hulls - len(parts), coacd.seed)
        if extra:
            parts += [h for p in extra if (h := capped_hull(p, coacd.max_hull_vertices)) is not None]
            fit = _fit(batch, i, parts)
    if not parts or fit is None or fit.excess_share > BUILT_EXCESS_SHARE or fit.coverage < BUILT_COVERAGE:
        log.debug("%s: profile parts missed the mesh (%s); CoACD instead", batch.names[i], fit)
        return None
    return Decomposition(parts=tuple(parts), method="profile", fit=fit)


def _from_coacd(batch: _Batch, idx: int, status: str, payload: Any, seconds: float) -> Decomposition:
    """Mesh ``idx``'s decomposition from its worker's answer: CoACD's parts capped, or (when
    CoACD failed or left nothing with volume) the capped convex hull with a warning."""
    coacd = batch.coacd
    parts: list[trimesh.Trimesh] = []
    if status == "ok":
        parts = cap_parts([trimesh.Trimesh(v, f, process=True) for v, f in payload], coacd,
                          batch.geoms[idx])
        if not parts:
            status, payload = "error", "CoACD returned no part with volume"
    if status == "ok":
        d = Decomposition(parts=tuple(parts), method="coacd", seconds=seconds,
                          fit=_fit(batch, idx, parts))
        if batch.use_cache:
            _cache_write(batch.cache_path(idx), d)
        batch.say(f"{batch.names[idx]}: CoACD {len(parts)} part(s) in {seconds:.1f} s")
        return d
    hull = capped_hull(batch.geoms[idx].vertices, coacd.max_hull_vertices)
    assert hull is not None  # checked before queueing
    msg = f"{batch.names[idx]}: CoACD {status} ({payload}); using the convex hull as collision"
    log.warning(msg)
    batch.say(msg)
    return Decomposition(parts=(hull,), method="hull-fallback", seconds=seconds, warning=msg,
                         fit=_fit(batch, idx, [hull]))


def _run_coacd(
    batch: _Batch, todo: list[_Job], n_parallel: int, threads: int,
    on_wait: Callable[[], None] | None, on_done: Callable[[int, str, Any, float], None],
) -> None:
    """CoACD on every job, in order, in ``n_parallel`` worker processes of ``threads`` OpenMP
    threads each; ``on_done`` is called as each one finishes.

    An interrupt kills the live workers and drops the queued jobs before it propagates.
    """
    # Threads only wait on the worker processes; CoACD runs in the processes.
    workers = _Workers()
    pool = ThreadPoolExecutor(max_workers=n_parallel)
    try:
        futures = {
            pool.submit(_run_one, job.mesh, job.params, batch.coacd.timeout_s, threads, workers):
                job.index
            for job in todo
        }
        if on_wait is not None:
            on_wait()
        for fut in as_completed(futures):
            on_done(futures[fut], *fut.result())
    except BaseException:
        workers.stop()
        pool.shutdown(wait=True, cancel_futures=True)
        raise
    pool.shutdown(wait=True)


def decompose_meshes(
    meshes: Sequence[trimesh.Trimesh],
    coacd: CoacdOptions = CoacdOptions(),
    *,
    jobs: int = 0,
    cache_dir: Path | None = None,
    use_cache: bool = True,
    names: Sequence[str] | None = None,
    progress: Progress | None = None,
    on_wait: Callable[[], None] | None = None,
    profiles: Sequence[bool] | None = None,
) -> list[Decomposition]:
    """Convex parts of every mesh: cache, else convex skip, else built from a profile, else
    CoACD in workers, else hull.

    Args:
        meshes: Meshes to decompose (any frame; parts come back in the same frame).
        coacd: Decomposition parameters and caps.
        jobs: Worker processes (0 = one per core).
        cache_dir: Cache folder (None = ``$CAST_SIM_CACHE`` or ``~/.cache/cast-sim``).
        use_cache: Read and write the cache.
        names: Names used in progress and warning messages (default ``mesh_<i>``).
        progress: Called with one line per finished mesh.
        on_wait: Called once, just before this thread starts waiting on CoACD workers
            (not at all when every mesh is cached or convex): a caller's chance to use the
            idle time.
        profiles: Per mesh, whether its parts may be built from a profile (with
            ``coacd.construct``); None = every mesh's may.

    Returns:
        One :class:`Decomposition` per mesh, in order. Failures become ``hull-fallback``
        with ``warning`` set (and logged); nothing raises for a mesh CoACD cannot handle.
    """
    names = list(names) if names is not None else [f"mesh_{i}" for i in range(len(meshes))]
    cache_root = (Path(cache_dir) if cache_dir is not None else ExportOptions().resolved_cache_dir()) / "coacd"
    n_workers = jobs if jobs > 0 else max(1, os.cpu_count() or 1)
    geoms = [geometry_only(m) for m in meshes]
    built = [coacd.construct and (profiles is None or bool(profiles[i])) for i in range(len(meshes))]
    keys = [_cache_key(g, replace(coacd, construct=b)) for g, b in zip(geoms, built, strict=True)]
    batch = _Batch(coacd=coacd, geoms=geoms, keys=keys, built=built,
                   names=names, cache_root=cache_root, use_cache=use_cache,
                   say=progress or (lambda _msg: None))

    results: list[Decomposition | None] = [None] * len(meshes)
    todo: list[_Job] = []
    for i in range(len(geoms)):
        done = _without_coacd(batch, i)
        if isinstance(done, _Job):
            todo.append(done)
        else:
            results[i] = done

    def on_done(idx: int, status: str, payload: Any, seconds: float) -> None:
        results[idx] = _from_coacd(batch, idx, status, payload, seconds)
        report_count(progress, DECOMPOSE_STEP, sum(r is not None for r in results), len(results))

    if todo:
        # The most concave meshes need the most cuts: start them first so that the last worker
        # to finish is not one that started late on a long job.
        todo.sort(key=lambda job: job.volume_ratio)
        n_parallel = min(n_workers, len(todo))
        batch.say(f"CoACD: {len(todo)} mesh(es) in {n_parallel} worker process(es)")
        report_count(progress, DECOMPOSE_STEP, len(results) - len(todo), len(results))
        _run_coacd(batch, todo, n_parallel, max(1, n_workers // n_parallel), on_wait, on_done)
    return [r for r in results if r is not None]


def builds_from_profile(o: SceneObject) -> bool:
    """Whether an object's parts may be built from its profile: its completion is of
    revolution (the completion knows the shape; a box or a free-form body stays CoACD's), or
    it has no completion on record (a mesh from elsewhere: the built parts are measured)."""
    return not o.completion or o.completion.endswith(PROFILE_COMPLETION)


def compute_collision(
    scene: Scene, options: ExportOptions = ExportOptions(), progress: Progress | None = None,
    on_wait: Callable[[], None] | None = None,
) -> Scene:
    """Fill ``collision`` and ``collision_method`` of every object whose ``collision`` is empty.

    Args:
        scene: The scene (meshes in the object frame).
        options: Export options (``coacd``, ``jobs``, ``cache_dir``, ``cache``).
        progress: Called with one line per object.
        on_wait: See :func:`decompose_meshes`.

    Returns:
        The scene with collision parts; CoACD failures are recorded with
        ``collision_method="hull-fallback"`` and a scene warning.
    """
    todo = [o for o in scene.objects if not o.collision]
    if not todo:
        return _fill_fits(scene, options.coacd)
    decs = decompose_meshes(
        [o.mesh for o in todo],
        options.coacd,
        jobs=options.resolved_jobs(),
        cache_dir=options.resolved_cache_dir(),
        use_cache=options.cache,
        names=[o.name for o in todo],
        progress=progress,
        on_wait=on_wait,
        profiles=[builds_from_profile(o) for o in todo],
    )
    by_name = {o.name: d for o, d in zip(todo, decs, strict=True)}
    objects = []
    for o in scene.objects:
        d = by_name.get(o.name)
        objects.append(o if d is None else replace(o, collision=d.parts, collision_method=d.method,
                                                   collision_fit=fit_record(d.fit, options.coacd.tolerance)))
    out = _fill_fits(scene.with_objects(objects), options.coacd)
    for d in decs:
        if d.warning:
            out = out.with_warning(d.warning)
    return out


def _fill_fits(scene: Scene, coacd: CoacdOptions) -> Scene:
    """Measure the fit of every object whose parts have none (reshaped since they were made:
    the correction's conform moves a mesh and its parts together)."""
    objects = []
    for o in scene.objects:
        if o.collision and not o.collision_fit and is_closed(g := geometry_only(o.mesh)):
            fit = part_fit(list(o.collision), SurfaceQuery(g, coacd.seed), coacd.tolerance, coacd.seed)
            o = replace(o, collision_fit=fit_record(fit, coacd.tolerance))
        objects.append(o)
    return scene.with_objects(objects)
