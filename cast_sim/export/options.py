"""Options of the export stage (built by the CLI, passed to :func:`cast_sim.export.export`)."""

from __future__ import annotations

import numbers
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from cast_sim import checks
from cast_sim.checks import OptionError

PREPROCESS_MODES = ("auto", "on", "off")
"""The choices of :attr:`CoacdOptions.preprocess_mode`."""
MIN_DECIMATE_FACES = 100
"""Fewest triangles :attr:`CoacdOptions.decimate_faces` simplifies a mesh to (0 = never)."""


@dataclass(frozen=True)
class CoacdOptions:
    """Parameters of the CoACD convex decomposition and of the caps applied after it."""

    threshold: float = 0.05
    """CoACD concavity threshold (smaller = tighter hulls, more parts, slower)."""
    max_hulls: int = 64
    """At most this many convex parts per object. Extra parts from CoACD are merged greedily
    (see :func:`cast_sim.export.collision.cap_parts`); below the cap, the parts that stand off
    the surface are split until they are within ``refine_tolerance`` of it or the cap is
    reached (see :func:`cast_sim.export.refine.refine_parts`). A hollow object needs the parts
    below the cap: CoACD's parts of a bowl's floor stand above the bowl's surface by up to its
    threshold, merging them raises the floor further, and whatever lies in the bowl then
    rests on parts that are not there; refining them brings them within
    ``refine_tolerance``."""
    refine_tolerance: float = 5e-4
    """Parts standing off the object's surface by more than this (m) are split while the part
    cap allows (0 = keep CoACD's parts as they are)."""
    max_hull_vertices: int = 64
    """At most this many vertices per convex part (PhysX refuses hulls above 64 vertices)."""
    merge_to_tolerance: bool = True
    """After the caps, join neighbouring parts while their joint hull keeps to
    ``tolerance_mm`` (see :func:`cast_sim.export.refine.merge_within`): CoACD cuts a flat or
    gently curved side into many parts its concavity metric does not need, and every part
    costs the engine on every step."""
    tolerance_mm: float = 2.0
    """Collision tolerance, mm: how far a part's surface may stand outside the visual mesh and
    the mesh outside the parts. A body with a profile about a vertical axis (a solid of
    revolution, a box, a body a little out of round) is built from that profile with the
    fewest parts that keep to it (:mod:`cast_sim.export.construct`); every object's parts are
    measured against it (``collision_fit`` in scene.json). The default is about the surface
    relief a completion keeps after smoothing (a single hull of a completed cone already
    stands 1.5-2.3 mm off it in places), so that the parts follow the shape and not its
    dents."""
    construct: bool = True
    """Build the parts of a body from its profile about a vertical axis instead of searching
    for them with CoACD (when the built parts keep to ``tolerance_mm``; else CoACD runs)."""
    preprocess_mode: str = "auto"
    """CoACD manifold preprocessing: ``on``, ``off`` (much faster, for meshes that are already
    manifold) or ``auto`` (``off`` when trimesh finds the mesh watertight, else ``on``)."""
    preprocess_resolution: int = 50
    """Voxel resolution of CoACD's manifold preprocessing (only used when preprocessing runs)."""
    resolution: int = 1000
    """CoACD sampling resolution for the concavity metric (CoACD's own default is 2000)."""
    mcts_nodes: int = 10
    """Children explored per node of CoACD's Monte-Carlo tree search (CoACD default 20)."""
    mcts_iterations: int = 30
    """Search iterations of CoACD's Monte-Carlo tree search (CoACD default 150)."""
    mcts_max_depth: int = 3
    """Maximum depth of CoACD's Monte-Carlo tree search."""
    decimate_faces: int = 1500
    """Meshes with more triangles are simplified to this many (quadric decimation) before
    CoACD; 0 = never, else at least 100. CoACD's time grows with the triangle count, and a
    marching-cubes completion finer than this carries no shape that changes the parts by
    more than a millimetre."""
    coacd_merge: bool = False
    """Let CoACD merge its parts down to ``max_hulls`` (concavity-driven: about a third of its
    time on a mug). False leaves the merge to cast-sim's cap (least added hull volume), which
    is much faster and hugs the surface as closely."""
    seed: int = 0
    """Random seed; a fixed seed gives identical parts (and makes the cache meaningful)."""
    timeout_s: float = 120.0
    """Wall seconds one object's decomposition may take before its worker is killed and the convex
    hull is used instead (with a warning). A concave completion takes seconds of CPU; the
    margin is for a machine shared with other work, where wall time runs far beyond CPU time."""
    convex_volume_ratio: float = 0.95
    """Skip CoACD when mesh volume / convex hull volume is above this, in [0, 1], or when the
    hull keeps within ``tolerance_mm`` of the mesh (but for a sliver of its area): the object
    is nearly convex and its (capped) hull is the collision shape."""

    def __post_init__(self) -> None:
        c = "CoacdOptions"
        checks.choice(c, "preprocess_mode", self.preprocess_mode, PREPROCESS_MODES)
        checks.number(c, "threshold", self.threshold, 0, 1, lo_open=True)
        checks.integer(c, "max_hulls", self.max_hulls, 1)
        checks.number(c, "refine_tolerance", self.refine_tolerance, 0, note="metres, 0 = off")
        # MuJoCo crashes on maxhullvert=3, and a 3-D hull needs 4 points anyway.
        checks.integer(c, "max_hull_vertices", self.max_hull_vertices, 4)
        checks.number(c, "tolerance_mm", self.tolerance_mm, 0, 50, lo_open=True, note="millimetres")
        checks.boolean(c, "construct", self.construct)
        checks.boolean(c, "merge_to_tolerance", self.merge_to_tolerance)
        for name in ("preprocess_resolution", "resolution", "mcts_nodes", "mcts_iterations",
                     "mcts_max_depth"):
            checks.integer(c, name, getattr(self, name), 1)
        v = self.decimate_faces
        if not (isinstance(v, numbers.Integral) and not isinstance(v, bool)
                and (v == 0 or v >= MIN_DECIMATE_FACES)):
            raise OptionError(c, "decimate_faces", v,
                              f"0 (never) or an integer >= {MIN_DECIMATE_FACES}")
        checks.boolean(c, "coacd_merge", self.coacd_merge)
        checks.integer(c, "seed", self.seed)
        checks.number(c, "timeout_s", self.timeout_s, 0, lo_open=True, note="seconds")
        checks.number(c, "convex_volume_ratio", self.convex_volume_ratio, 0, 1)

    @property
    def tolerance(self) -> float:
        """:attr:`tolerance_mm` in metres."""
        return self.tolerance_mm / 1000.0

    def key(self) -> dict[str, Any]:
        """The parameters that change the parts (what the cache key is built from)."""
        d = asdict(self)
        d.pop("timeout_s")
        return d


def default_cache_dir() -> Path:
    """``$CAST_SIM_CACHE`` when set, else ``~/.cache/cast-sim``."""
    env = os.environ.get("CAST_SIM_CACHE")
    return Path(env) if env else Path.home() / ".cache" / "cast-sim"


@dataclass(frozen=True)
class ExportOptions:
    """Options of the export stage."""

    coacd: CoacdOptions = field(default_factory=CoacdOptions)
    """Convex decomposition parameters and caps."""
    jobs: int = 0
    """Worker processes for CoACD (0 = one per CPU core)."""
    density: float | None = None
    """Density in kg/m^3 for every object, overriding the per-label table (None = table)."""
    friction: float = 0.8
    """Sliding friction coefficient of every object (and of the floor)."""
    cache_dir: Path | None = None
    """Folder of the persistent CoACD cache (None = ``$CAST_SIM_CACHE`` or ``~/.cache/cast-sim``)."""
    cache: bool = True
    """Read and write the CoACD cache (False recomputes every decomposition)."""
    preview: bool = True
    """Render ``preview.png`` (photo | reconstruction from the ``input`` camera)."""
    texture_size: int = 512
    """Side in pixels of each object's baked texture (0 = no texture, per-object colour only)."""
    floor_size: float = 5.0
    """Half-extent in metres of the floor in MJCF (visual only: MuJoCo planes are infinite) and
    of the USD ground collider."""
    visual_tolerance: float = 5e-4
    """Largest surface deviation (m) the written visual meshes may have from the reconstructed
    ones: they are welded and decimated within it (0 = written as reconstructed). Collision
    parts and mass properties always come from the full mesh."""

    def __post_init__(self) -> None:
        c = "ExportOptions"
        checks.instance(c, "coacd", self.coacd, CoacdOptions)
        checks.integer(c, "jobs", self.jobs, 0, note="0 = all cores")
        if self.density is not None:
            checks.number(c, "density", self.density, 0, lo_open=True, note="kg/m^3")
        # 0 is a frictionless contact: valid, if rarely wanted.
        checks.number(c, "friction", self.friction, 0)
        checks.boolean(c, "cache", self.cache)
        checks.boolean(c, "preview", self.preview)
        checks.integer(c, "texture_size", self.texture_size, 0, note="pixels, 0 = no texture")
        checks.number(c, "floor_size", self.floor_size, 0, lo_open=True, note="metres")
        checks.number(c, "visual_tolerance", self.visual_tolerance, 0, note="metres, 0 = off")

    def resolved_cache_dir(self) -> Path:
        return Path(self.cache_dir) if self.cache_dir is not None else default_cache_dir()

    def resolved_jobs(self) -> int:
        return self.jobs if self.jobs > 0 else max(1, os.cpu_count() or 1)
