"""Pose correction: the paper's contact, support and flat-support costs, plus stability.

Poses are optimised level by level through the support graph (the plane first,
then what rests on it, then what rests on that), each level with its supports
held static, so a stack is solved from the bottom up. Each object's pose is a
small rigid motion about its centre of mass (axis-angle ``omega`` and
translation ``delta``) applied to the observed pose, which a quadratic prior
keeps near zero: the reconstruction is pixel-aligned, so only the motion the
constraints need is made.

Beyond the paper (plausible at one instant), the result must stand still in a
simulator, so for an object resting on a flat support (the plane, or a flat top
of another object):

- its resting facet (the convex-hull face it stands on, with the centre of mass
  over it) is turned flush with the support, so it rests on a patch, not a point
  or an edge, and does not rock (unless it is within a fraction of a degree of
  flush already: then it only may not tilt further);
- the near-contact band is pulled flush (the paper's flat-support term);
- the centre of mass is pulled inside the polygon of contact points when the
  support is smaller than the object (overhang).

The paper's contact term pulls the closest points of a pair shut. A contact
the user or the VLM states is closed so; an inferred one is pulled only back to
the gap it was observed at (none if interpenetrating): a gap the pixel-aligned
depth shows is real, and closing it would move both objects away from where the
photo has them for no gain in stability.

A final snap translates each supported object along the support normal so its
lowest point touches the support exactly (the optimiser stops within a fraction
of a millimetre; the snap makes the contact exact, up to the sampling), and a
separation pushes apart, across the support normal, every pair still
interpenetrating, measured on edge points too (what sampled surface points miss
when two boxes cross corner through side).

Last, where the correction moved a supported object along the support normal by no
more than ``conform_max`` (a fraction of a millimetre: where its hidden underside and the
hidden top under it disagree), the object goes back to its observed height and its
underside is reshaped to rest on the support instead (:mod:`cast_sim.correct.conform`),
so that what the photo shows of it stays where the photo has it.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch
from scipy.spatial import ConvexHull, QhullError

from cast_sim.correct.conform import conform_underside
from cast_sim.correct.options import CorrectOptions
from cast_sim.correct.relations import (
    Override,
    infer_relations_from_shapes,
    load_relations,
    merge_relations,
    pair_distances,
    penetration,
    plane_normal,
    relation_distances,
    resting_facet,
    world_bounds,
    world_points,
    world_points_all,
)
from cast_sim.correct.report import (
    Corrected,
    CorrectionReport,
    LevelCorrection,
    ObjectCorrection,
    ObjectFacts,
    RelationCorrection,
    Stability,
    relation_key,
)
from cast_sim.correct.sdf import ObjectShape, object_shape
from cast_sim.diagnostics import Diagnostics
from cast_sim.errors import CorrectError
from cast_sim.geometry import ContactPolygon, contact_polygon, plane_basis
from cast_sim.progress import Progress, report_count
from cast_sim.scene import PLANE, Relation, Scene, SceneObject

log = logging.getLogger(__name__)

# ----------------------------------------------------------------------------- tuned constants
# The benchmark's fidelity and stability figures are sensitive to these: change one only
# with a benchmark run.

POLYGON_EVERY = 10
"""Optimiser steps between two rebuilds of the contact polygons (the first step builds them)."""

UNDERSIDE_FACING = 0.7
"""A child point belongs to the underside (the flat-support term's band) when its normal's
component down the support normal exceeds this."""

UPWARD_MIN_FRACTION = 0.5
"""A child rests on a parent's top when at least this fraction of its points near the parent
meet the parent's surface where it faces up (else they are mostly side contacts)."""

FLAT_AGREE_DEG = 10.0
"""A parent's top under a child is flat when its upward normals there agree within this angle..."""

FLAT_AGREE_FRACTION = 0.9
"""... at more than this fraction of the points."""

RESTING_GRID = 0.002
"""Spacing (m) of the rays sampling a support's top under a child's footprint."""

RESTING_BAND = 0.003
"""Height (m) above a child's lowest point within which its hull points form its footprint."""

SNAP_STEPS = 4
"""Most translations of a snap (each to the nearest support measured anew)."""

SNAP_TOL = 2e-5
"""A snap stops when the nearest support is within this (m); a re-snap shorter than this is no move."""

SNAP_WARN = 0.005
"""A final snap longer than this (m) is reported: the optimiser had not converged."""

SEPARATION_TOL = 5e-5
"""Pairs interpenetrating less than this (m) after the optimiser are left as they are."""

SEPARATION_ROUNDS = 10
"""Most rounds of pushes of one separation."""

SEPARATION_PASSES = 3
"""Most alternations of a separation and the re-snaps it calls for."""

MIN_ACROSS = 0.3
"""A penetration whose way out has less than this component across the support normal is
cleared by the snap (along the normal), not by a sideways push."""

MAX_PUSH_RATIO = 3.0
"""A sideways push clears a penetration along the normal by moving across at most this many
times its depth."""

CONFORM_MIN = 1e-4
"""A move along the support normal smaller than this (m) is kept as a move, not conformed."""

CONFORM_SINK_TOL = 1e-4
"""A reshaped object may come this much (m) nearer a neighbour it already sinks into (or touches)."""



def correct_poses(scene: Scene, options: CorrectOptions = CorrectOptions(),
                  progress: Progress | None = None) -> Corrected:
    """Correct the poses of ``scene`` so that nothing floats, sinks or interpenetrates.

    The observed poses are the objects' ``initial_world_from_object`` (so re-running
    the stage starts from the reconstruction again). Relations are inferred from the
    geometry; relations already in the scene from a user or VLM source, then those of
    ``options.relations_file``, override them pair by pair. ``options.vlm`` is not
    read: :func:`cast_sim.correct.correct` handles it.

    Args:
        scene: The scene to correct.
        options: Optimiser options.
        progress: Told each step as it starts (:mod:`cast_sim.progress`); a display that can
            count is also told how many support levels are done.

    Returns:
        The scene with corrected ``world_from_object``, the relations used, the
        correction report in ``correction`` and ``timings["correct"]``; the report as a
        record; and the stated relations that overrode geometric ones.

    Raises:
        InputError: The relations file is invalid.
        CorrectError: The support relations form a cycle.
    """
    t_start = time.perf_counter()
    torch.manual_seed(options.seed)
    threads = torch.get_num_threads()
    # The tensors here are tiny (a few hundred points): intra-op threads only add
    # synchronisation, which costs far more than the work on a loaded machine.
    torch.set_num_threads(1)
    try:
        return _correct_poses(scene, options, progress, t_start)
    finally:
        torch.set_num_threads(threads)


def _correct_poses(scene: Scene, options: CorrectOptions, progress: Progress | None, t_start: float) -> Corrected:
    observed = scene.with_objects(
        [replace(o, world_from_object=o.initial_world_from_object) for o in scene.objects]
    )
    shapes = {
        o.name: object_shape(o, options.samples_per_object, options.seed + k)
        for k, o in enumerate(observed.objects)
    }
    geometric, warnings = infer_relations_from_shapes(observed, shapes, options.relation_options)
    relations, overrides = _stated_relations(scene, geometric, options)
    for o in overrides:
        log.info("correct: %s", o.message)

    poses0 = {o.name: o.initial_world_from_object.copy() for o in scene.objects}
    optimized = optimize_poses(observed, shapes, relations, options, progress)
    warnings += optimized.warnings
    rel_report = tuple(
        _relation_correction(r, scene, (shapes, poses0), (optimized.shapes, optimized.poses)) for r in relations
    )
    obj_report = {
        name: _object_correction(poses0[name], optimized.poses[name], shape, optimized.facts.get(name))
        for name, shape in optimized.shapes.items()
    }
    seconds = time.perf_counter() - t_start
    report = CorrectionReport(
        relations=rel_report,
        objects=obj_report,
        levels=optimized.levels,
        iterations=optimized.iterations,
        seconds=round(seconds, 4),
        messages=tuple(o.message for o in overrides),
        options={
            **{k: (str(v) if isinstance(v, Path) else v)
               for k, v in vars(options).items()
               if k not in ("relation_options", "vlm", "settle_loop")},
            "settle_loop": {k: list(v) if isinstance(v, tuple) else v
                            for k, v in vars(options.settle_loop).items()},
        },
    )
    objects = [
        replace(optimized.conformed.get(o.name, o), world_from_object=optimized.poses[o.name],
                initial_world_from_object=poses0[o.name])
        for o in scene.objects
    ]
    out = replace(scene, objects=tuple(objects), relations=relations, correction=report.to_json())
    for w in warnings:
        out = out.with_warning(w)
    if progress is not None:
        progress("correction done")
    return Corrected(out.with_timing("correct", seconds), report, overrides)


def _stated_relations(
    scene: Scene, geometric: tuple[Relation, ...], options: CorrectOptions
) -> tuple[tuple[Relation, ...], tuple[Override, ...]]:
    """The geometric relations overridden by the scene's stated ones, then by the relations file's."""
    other = [r for r in scene.relations if r.source != "geometry"]
    relations, overrides = merge_relations(geometric, other)
    if options.relations_file is not None:
        user = load_relations(Path(options.relations_file), scene)
        relations, more = merge_relations(relations, user)
        overrides += more
    return relations, tuple(overrides)


Placed = tuple[dict[str, ObjectShape], dict[str, np.ndarray]]
"""Shapes and world_from_object of every object at one moment of the correction."""


def _relation_correction(r: Relation, scene: Scene, before: Placed, after: Placed) -> RelationCorrection:
    pen0, gap0 = relation_distances(r, *before, scene)
    pen1, gap1 = relation_distances(r, *after, scene)
    return RelationCorrection(
        relation=relation_key(r), parent=r.parent, child=r.child, kind=r.kind, detail=r.detail, source=r.source,
        penetration_mm_before=round(pen0 * 1e3, 3), gap_mm_before=round(gap0 * 1e3, 3),
        penetration_mm_after=round(pen1 * 1e3, 3), gap_mm_after=round(gap1 * 1e3, 3),
    )


def _object_correction(before: np.ndarray, after: np.ndarray, shape: ObjectShape,
                       facts: ObjectFacts | None) -> ObjectCorrection:
    moved, rotated = motion(before, after, shape.com)
    return ObjectCorrection(round(moved * 1e3, 3), round(rotated, 3), shape.source, facts or ObjectFacts())


def motion(before: np.ndarray, after: np.ndarray, com: np.ndarray) -> tuple[float, float]:
    """How far an object moved: ``(centre-of-mass displacement m, rotation deg)``."""
    c0 = before[:3, :3] @ com + before[:3, 3]
    c1 = after[:3, :3] @ com + after[:3, 3]
    r = after[:3, :3] @ before[:3, :3].T
    angle = np.degrees(np.arccos(np.clip((np.trace(r) - 1.0) / 2.0, -1.0, 1.0)))
    return float(np.linalg.norm(c1 - c0)), float(angle)



def support_levels(names: list[str], relations: tuple[Relation, ...]) -> dict[str, int]:
    """Level of each object in the support graph (0 = on the plane or free; parents first).

    Raises:
        CorrectError: The support relations form a cycle.
    """
    parents: dict[str, set[str]] = {n: set() for n in names}
    for r in relations:
        if r.kind == "support" and r.parent != PLANE:
            parents[r.child].add(r.parent)
    level: dict[str, int] = {}
    visiting: list[str] = []

    def visit(n: str) -> int:
        if n in level:
            return level[n]
        if n in visiting:
            cycle = " -> ".join([*visiting[visiting.index(n) :], n])
            raise CorrectError(
                f"support relations form a cycle ({cycle}); make one of them a contact "
                "(kinds: support, contact)"
            )
        visiting.append(n)
        level[n] = 1 + max((visit(p) for p in parents[n]), default=-1)
        visiting.pop()
        return level[n]

    for n in names:
        visit(n)
    return level


def _rotation(w: torch.Tensor) -> torch.Tensor:
    """Rodrigues' formula for the axis-angle vector ``w``, smooth through ``w = 0``."""
    theta2 = (w * w).sum()
    theta = torch.sqrt(theta2 + 1e-30)
    z = torch.zeros((), dtype=w.dtype)
    k = torch.stack(
        [torch.stack([z, -w[2], w[1]]), torch.stack([w[2], z, -w[0]]), torch.stack([-w[1], w[0], z])]
    )
    a = torch.sin(theta) / theta
    b = 2.0 * torch.sin(theta / 2.0) ** 2 / (theta2 + 1e-30)  # (1 - cos) / theta^2 without cancellation
    return torch.eye(3, dtype=w.dtype) + a * k + b * (k @ k)


@dataclass
class _Body:
    """One object during optimisation: observed pose, current pose, parameters, shape."""

    shape: ObjectShape
    observed: np.ndarray
    pose0: np.ndarray
    params: torch.Tensor | None = None

    cached: tuple[torch.Tensor, torch.Tensor] | None = None

    def rt(self) -> tuple[torch.Tensor, torch.Tensor]:
        """The current rotation and translation as tensors (cached until :meth:`reset`)."""
        if self.cached is None:
            self.cached = self._rt()
        return self.cached

    def reset(self) -> None:
        self.cached = None

    def _rt(self) -> tuple[torch.Tensor, torch.Tensor]:
        r0 = torch.tensor(self.pose0[:3, :3])
        t0 = torch.tensor(self.pose0[:3, 3])
        if self.params is None:
            return r0, t0
        c0 = r0 @ torch.as_tensor(self.shape.com) + t0
        r = _rotation(self.params[:3])
        # Rotate about the centre of mass so rotations do not drag the object sideways.
        return r @ r0, r @ (t0 - c0) + c0 + self.params[3:]

    def prior(self) -> torch.Tensor:
        """``|COM shift|^2 + radius^2 * |R - R_observed|_F^2 / 2`` (~ radius^2 * angle^2)."""
        r, t = self.rt()
        com = torch.as_tensor(self.shape.com)
        r_obs = torch.as_tensor(self.observed[:3, :3])
        c_obs = r_obs @ com + torch.as_tensor(self.observed[:3, 3])
        return ((r @ com + t - c_obs) ** 2).sum() + 0.5 * self.shape.radius**2 * ((r - r_obs) ** 2).sum()

    def matrix(self) -> np.ndarray:
        r, t = self.rt()
        m = np.eye(4)
        m[:3, :3] = r.detach().numpy()
        m[:3, 3] = t.detach().numpy()
        return m

    def align(self, facet_normal: np.ndarray, support_normal: np.ndarray) -> float:
        """Rotate about the COM so the facet's outward normal points down the support normal.

        Returns:
            The rotation angle in degrees.
        """
        v = self.pose0[:3, :3] @ facet_normal
        axis = np.cross(v, -support_normal)
        s, c = np.linalg.norm(axis), float(v @ -support_normal)
        if s < 1e-12:
            return 0.0
        k = axis / s
        kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
        rot = np.eye(3) + s * kx + (1 - c) * kx @ kx
        com = self.pose0[:3, :3] @ self.shape.com + self.pose0[:3, 3]
        self.pose0[:3, :3] = rot @ self.pose0[:3, :3]
        self.pose0[:3, 3] = com - self.pose0[:3, :3] @ self.shape.com
        self.reset()
        return float(np.degrees(np.arctan2(s, c)))


class _Adam:
    """Adam (Kingma & Ba) with an exponentially decaying step size, over pose parameters.

    The second moment is shared by each 3-vector (a rotation, a translation), so a step
    follows the gradient's direction: per-coordinate Adam steps every coordinate by about
    the learning rate whatever its share of the gradient, so two boxes pushed apart along
    x would also slide along y on the sampling's slight asymmetry.

    ``torch.optim.Adam`` would not do this, and its first construction imports
    ``torch._dynamo``, which costs seconds (more than the whole correction) on a loaded machine.
    """

    def __init__(self, params: list[torch.Tensor], lr: float, decay: float,
                 betas: tuple[float, float] = (0.9, 0.999), eps: float = 1e-8) -> None:
        self.params, self.lr, self.decay, self.betas, self.eps = params, lr, decay, betas, eps
        self.m = [torch.zeros_like(p) for p in params]
        self.v = [torch.zeros((p.numel() // 3, 1), dtype=p.dtype) for p in params]
        self.steps = 0

    def zero_grad(self) -> None:
        for p in self.params:
            p.grad = None

    @torch.no_grad()
    def step(self) -> None:
        b1, b2 = self.betas
        self.steps += 1
        c1, c2 = 1.0 - b1**self.steps, 1.0 - b2**self.steps
        for p, m, v in zip(self.params, self.m, self.v):
            if p.grad is None:
                continue
            g = p.grad.view(-1, 3)
            m.mul_(b1).add_(p.grad, alpha=1.0 - b1)
            v.mul_(b2).add_((g * g).sum(dim=1, keepdim=True), alpha=1.0 - b2)
            p.sub_((self.lr * (m.view(-1, 3) / c1) / ((v / c2).sqrt() + self.eps)).view(-1))
        self.lr *= self.decay


# ----------------------------------------------------------------------------- the problem


@dataclass(frozen=True)
class Problem:
    """What the pose optimisation solves; fixed while it runs.

    Attributes:
        names: The objects, in scene order.
        objects: The objects at their observed poses, by name.
        relations: The relation graph to satisfy.
        levels: Each object's level in the support graph (:func:`support_levels`).
        related: The objects in a relation: only they move.
        n_levels: How many levels hold a related object.
        up: The support plane's unit normal.
        up_t: ``up`` as a tensor.
        offset: The support plane's offset along ``up``.
        options: The optimiser's options.
    """

    names: tuple[str, ...]
    objects: dict[str, SceneObject]
    relations: tuple[Relation, ...]
    levels: dict[str, int]
    related: frozenset[str]
    n_levels: int
    up: np.ndarray
    up_t: torch.Tensor
    offset: float
    options: CorrectOptions


def make_problem(scene: Scene, relations: tuple[Relation, ...], options: CorrectOptions) -> Problem:
    """The :class:`Problem` of ``scene`` at its observed poses (``world_from_object``).

    Raises:
        CorrectError: The support relations form a cycle.
    """
    up = plane_normal(scene)
    levels = support_levels(scene.names, relations)
    related = frozenset({n for r in relations for n in (r.parent, r.child)} - {PLANE})
    return Problem(
        names=tuple(scene.names), objects={o.name: o for o in scene.objects}, relations=relations,
        levels=levels, related=related, n_levels=1 + max((levels[n] for n in related), default=-1),
        up=up, up_t=torch.as_tensor(up), offset=float(scene.support_plane.offset), options=options,
    )


Bodies = dict[str, "_Body"]
"""Every object's body by name, in scene order: the state the correction moves."""


@dataclass(frozen=True)
class Level:
    """One level of the support graph: what moves, against what held still.

    Attributes:
        index: The level.
        movers: Its objects (scene order).
        supports: The support relations of the movers.
        contacts: The contacts of a mover with an object of this level or below.
    """

    index: int
    movers: tuple[str, ...]
    supports: tuple[Relation, ...]
    contacts: tuple[Relation, ...]


def make_level(problem: Problem, index: int) -> Level | None:
    """Level ``index`` of ``problem``, or None when no related object is on it."""
    movers = tuple(n for n in problem.names if n in problem.related and problem.levels[n] == index)
    if not movers:
        return None
    rels, levels = problem.relations, problem.levels
    supports = tuple(r for r in rels if r.kind == "support" and r.child in movers)
    contacts = tuple(
        r
        for r in rels
        if r.kind == "contact"
        and (r.parent in movers or r.child in movers)
        and levels[r.parent] <= index
        and levels[r.child] <= index
    )
    return Level(index, movers, supports, contacts)


@dataclass(frozen=True)
class Facet:
    """A resting facet the stability term keeps flush with its flat support.

    Attributes:
        normal: The facet's outward normal, object frame.
        support_normal: The support's world normal.
        slack: Tilt (rad) allowed before the term pulls: the observed tilt of a facet flush
            already, else 0.
    """

    normal: torch.Tensor
    support_normal: torch.Tensor
    slack: float


@dataclass(frozen=True)
class ContactTerm:
    """The contact term of one side of a contact: ``b``'s points pulled to ``a``'s surface.

    Attributes:
        a: The object whose distance field is measured.
        b: The object whose points are measured.
        gap: The gap they are pulled back to (m): a stated contact's 0, an inferred one's
            observed gap.
    """

    a: str
    b: str
    gap: float


Polygon = tuple[torch.Tensor, torch.Tensor, torch.Tensor]
"""A contact polygon as half-planes ``A x <= b`` in the support plane: ``(basis, A, b)``."""


@dataclass(frozen=True)
class LevelTerms:
    """The cost terms of one level's optimisation (see :func:`level_loss`).

    Attributes:
        level: The level.
        neighbours: Unrelated pairs near each other, kept apart.
        flat: Children on flat supports, with the support's world normal.
        facets: Resting facets kept flush.
        contacts: Contact terms.
    """

    level: Level
    neighbours: list[tuple[str, str]]
    flat: dict[str, np.ndarray]
    facets: dict[str, Facet]
    contacts: list[ContactTerm]


@dataclass(frozen=True)
class Optimized:
    """What :func:`optimize_poses` returns.

    Attributes:
        poses: Corrected world_from_object per object (scene order).
        shapes: Each object's shape at the end (a conformed object's is rebuilt).
        conformed: The objects whose underside was reshaped, by name.
        levels: Per level, the optimiser's steps and loss.
        iterations: Steps over all levels.
        facts: What else was done to each object.
        warnings: Warnings for the scene.
    """

    poses: dict[str, np.ndarray]
    shapes: dict[str, ObjectShape]
    conformed: dict[str, SceneObject]
    levels: tuple[LevelCorrection, ...]
    iterations: int
    facts: dict[str, ObjectFacts]
    warnings: tuple[str, ...]


# ----------------------------------------------------------------------------- the solve


def optimize_poses(
    scene: Scene,
    shapes: dict[str, ObjectShape],
    relations: tuple[Relation, ...],
    options: CorrectOptions,
    progress: Progress | None = None,
) -> Optimized:
    """Optimise the poses of the related objects, level by level from the bottom up.

    Args:
        scene: The scene at its observed poses (``world_from_object``).
        shapes: The objects' shapes (not changed: a reshaped object's new shape is
            in the result).
        relations: The relation graph to satisfy.
        options: Optimiser options.
        progress: Told each step as it starts (:mod:`cast_sim.progress`); a display that can
            count is also told how many support levels are done.

    Returns:
        The corrected poses, the final shapes, the objects whose underside was reshaped,
        per-level iterations, per-object facts and warnings.
    """
    problem = make_problem(scene, relations, options)
    bodies: Bodies = {
        o.name: _Body(shapes[o.name], o.world_from_object.copy(), o.world_from_object.copy())
        for o in scene.objects
    }
    facts: dict[str, ObjectFacts] = {}
    conformed: dict[str, SceneObject] = {}
    warnings: list[str] = []
    levels: list[LevelCorrection] = []
    for index in range(problem.n_levels):
        level = make_level(problem, index)
        if level is None:
            continue
        solved = solve_level(problem, bodies, level)
        for name, found in solved.facts:
            facts[name] = facts.get(name, ObjectFacts()).with_facts(**found)
        conformed.update(solved.conformed)
        warnings += solved.warnings
        levels.append(solved.report)
        if progress is not None:
            progress(f"corrected level {index} ({', '.join(level.movers)})")
            report_count(progress, "correcting support levels", index + 1, problem.n_levels)
    return Optimized(
        poses={n: b.pose0 for n, b in bodies.items()}, shapes={n: b.shape for n, b in bodies.items()},
        conformed=conformed, levels=tuple(levels), iterations=sum(lv.iterations for lv in levels),
        facts=facts, warnings=tuple(warnings),
    )


@dataclass(frozen=True)
class SolvedLevel:
    """What :func:`solve_level` did.

    Attributes:
        report: The level's steps and loss.
        facts: ``(object, facts)`` in the order found (an object may come more than once).
        conformed: The objects whose underside was reshaped.
        warnings: Warnings for the scene.
    """

    report: LevelCorrection
    facts: list[tuple[str, dict[str, object]]]
    conformed: dict[str, SceneObject]
    warnings: list[str]


def solve_level(problem: Problem, bodies: Bodies, level: Level) -> SolvedLevel:
    """Move the objects of ``level`` (their supports held still) and settle them.

    The steps, in order: start from the nearest stable rest (:func:`_start_level`), descend
    the level's loss (:func:`_descend`), snap onto the supports, separate what still
    interpenetrates (:func:`_separate_level`), conform undersides (:func:`_conform`), and
    measure how each rests (:func:`_stability`).
    """
    options = problem.options
    facts: list[tuple[str, dict[str, object]]] = []
    warnings: list[str] = []
    diag = Diagnostics(log, warnings)
    neighbours = _neighbours(problem, bodies, level)
    flat = _flat_supports(problem, bodies, level.supports)
    facets, aligned = _start_level(problem, bodies, level, flat)
    facts += [(n, {"aligned_deg": round(deg, 3)}) for n, deg in aligned.items()]
    with torch.no_grad():  # after the turn and snap that start each level
        contacts = [
            ContactTerm(a, b, 0.0 if r.source != "geometry" else
                        max(0.0, float(_sdf_to(problem, bodies, a, _world_t(bodies[b])).min())))
            for r in level.contacts
            for a, b in ((r.parent, r.child), (r.child, r.parent))
        ]
    terms = LevelTerms(level, neighbours, flat, facets, contacts)
    iterations, loss = _descend(problem, bodies, terms)
    snapped: dict[str, float] = {}
    if options.snap:
        for child in level.movers:
            parents = _beneath(child, level.supports)
            if parents:
                shift = _snap(bodies[child], parents, bodies, problem.up, problem.offset,
                              _obstacles(child, parents, bodies, problem.relations))
                snapped[child] = shift
                if abs(shift) > SNAP_WARN:
                    msg = (f"correct: {child} was snapped {shift * 1000:.1f} mm onto its support "
                           "(optimiser had not converged)")
                    diag.warn(msg)
    if options.separate:
        separated, snapped, stuck = _separate_level(problem, bodies, level, snapped)
        if stuck is not None:
            diag.warn(stuck)
        facts += [(n, {"separated_mm": round(shift * 1e3, 3)}) for n, shift in separated.items()]
    conformed: dict[str, SceneObject] = {}
    if options.conform_max > 0:
        for child in level.movers:
            done = _conform(problem, bodies, child, _beneath(child, level.supports))
            if done is not None:
                bodies[child], conformed[child], shift = done
                facts.append((child, {"conformed_mm": round(shift * 1e3, 3)}))
    for child, normal in flat.items():
        found: dict[str, object] = {"stability": _stability(problem, bodies, child, normal, level.supports)}
        if child in snapped:
            found["snap_mm"] = round(snapped[child] * 1e3, 3)
        facts.append((child, found))
    report = LevelCorrection(level.index, level.movers, iterations, round(loss, 8))
    return SolvedLevel(report, facts, conformed, warnings)


def _start_level(problem: Problem, bodies: Bodies, level: Level,
                 flat: dict[str, np.ndarray]) -> tuple[dict[str, Facet], dict[str, float]]:
    """Turn each child's resting facet flush with its flat support and snap it onto its supports.

    Returns:
        ``(facets, aligned)``: the facets the stability term keeps flush, and the angle
        (deg) each turned child was turned by.
    """
    options = problem.options
    facets: dict[str, Facet] = {}
    aligned: dict[str, float] = {}
    for child, normal in flat.items():
        facet = resting_facet(bodies[child].shape, bodies[child].pose0, normal)
        if facet.tilt_deg < options.flush_min_tilt_deg:
            # Flush already: only kept from tilting further than observed.
            facets[child] = Facet(torch.tensor(facet.normal), torch.tensor(normal), float(np.radians(facet.tilt_deg)))
        elif facet.tilt_deg <= options.flush_max_tilt_deg:
            facets[child] = Facet(torch.tensor(facet.normal), torch.tensor(normal), 0.0)
            # Start from the nearest stable rest: facet flush, touching the support.
            aligned[child] = bodies[child].align(facet.normal, normal)
        if options.snap:
            parents = _beneath(child, level.supports)
            _snap(bodies[child], parents, bodies, problem.up, problem.offset,
                  _obstacles(child, parents, bodies, problem.relations))
    return facets, aligned


def _descend(problem: Problem, bodies: Bodies, terms: LevelTerms) -> tuple[int, float]:
    """Adam over the movers' pose parameters; the movers are left at the best step's poses.

    Returns:
        ``(steps taken, best loss)``.
    """
    options = problem.options
    movers = terms.level.movers
    params = []
    for n in movers:
        params.append(torch.zeros(6, dtype=torch.float64, requires_grad=True))
        bodies[n].params = params[-1]
    decay = options.lr_final ** (1.0 / max(options.iterations - 1, 1))
    opt = _Adam(params, lr=options.lr, decay=decay)
    history: list[float] = []
    best = (float("inf"), [p.detach().clone() for p in params])
    it = 0
    polygons: dict[str, Polygon | None] = {}
    for it in range(1, options.iterations + 1):
        for b in bodies.values():
            b.reset()
        opt.zero_grad()
        if it % POLYGON_EVERY == 1:
            polygons = {c: _support_polygon(problem, bodies, c, n, terms.level.supports) for c, n in terms.flat.items()}
        loss = level_loss(problem, bodies, terms, polygons)
        loss.backward()
        value = float(loss.detach())
        if value < best[0]:
            best = (value, [p.detach().clone() for p in params])
        opt.step()
        history.append(value)
        if len(history) > options.patience and history[-options.patience - 1] - min(
            history[-options.patience :]
        ) < options.tol:
            break
    with torch.no_grad():
        for p, b in zip(params, best[1]):
            p.copy_(b)
    for b in bodies.values():
        b.reset()
    for n in movers:
        bodies[n].pose0 = bodies[n].matrix()
        bodies[n].params = None
        bodies[n].reset()
    return it, best[0]


# ----------------------------------------------------------------------------- the cost terms


def _world_t(body: _Body) -> torch.Tensor:
    """The body's sample points in the world frame, differentiable in its pose."""
    r, t = body.rt()
    return torch.as_tensor(body.shape.points) @ r.T + t


def _sdf_to(problem: Problem, bodies: Bodies, name: str, pts: torch.Tensor) -> torch.Tensor:
    """Signed distance of world points to object ``name`` (or the plane), differentiable."""
    if name == PLANE:
        return pts @ problem.up_t - problem.offset
    r, t = bodies[name].rt()
    return bodies[name].shape.sdf.distance((pts - t) @ r)


def _penetration(d: torch.Tensor) -> torch.Tensor:
    """Penetration term: mean depth of the points inside plus the deepest one's."""
    depth = torch.relu(-d)
    count = (d < 0).sum().clamp(min=1)
    return depth.sum() / count + depth.max()


def _support_cost(d: torch.Tensor) -> torch.Tensor:
    """The paper's support term ``|min D_parent(child)|``: the child just touches its support."""
    return d.min().abs()


def _flat_cost(d: torch.Tensor, body: _Body, support_normal: np.ndarray, sigma: float) -> torch.Tensor | None:
    """The paper's flat-support term: the mean of the child's underside band ``0 < D < sigma``."""
    # Only the child's underside: its side walls always lie in the band near a flush contact.
    with torch.no_grad():
        rot, _ = body.rt()
        facing = (torch.as_tensor(body.shape.normals) @ rot.T) @ torch.as_tensor(-support_normal)
    band = d[(d > 0) & (d < sigma) & (facing > UNDERSIDE_FACING)]
    return band.mean() if len(band) else None


def _contact_cost(d: torch.Tensor, gap: float) -> torch.Tensor:
    """The paper's contact term, no tighter than ``gap``, plus penetration."""
    return _penetration(d) + torch.relu(d.min() - gap)


def _flush_cost(body: _Body, facet: Facet) -> torch.Tensor:
    """Tilt (~ the angle, rad) of the resting facet from its support beyond the slack."""
    r, _ = body.rt()
    cos = -(r @ facet.normal) @ facet.support_normal
    tilt = torch.sqrt(2.0 * (1.0 - cos) + 1e-12)  # ~ the angle, radians
    return torch.relu(tilt - facet.slack)


def _overhang_cost(body: _Body, polygon: Polygon) -> torch.Tensor:
    """How far the centre of mass projects outside the contact polygon (0 inside)."""
    basis, a, b = polygon
    r, t = body.rt()
    c2 = basis @ (r @ torch.as_tensor(body.shape.com) + t)
    return torch.relu((a @ c2 - b).max())


def level_loss(problem: Problem, bodies: Bodies, terms: LevelTerms,
               polygons: dict[str, Polygon | None]) -> torch.Tensor:
    """The loss of one level at the bodies' current parameters.

    The terms are added one by one in a fixed order (support relations, contacts,
    neighbours, facets, polygons, priors): the sum, and so the result, is reproducible.
    """
    options = problem.options
    movers = terms.level.movers
    loss = torch.zeros((), dtype=torch.float64)
    pts = {n: _world_t(bodies[n]) for n in movers}

    def points(n: str) -> torch.Tensor:
        if n not in pts:
            pts[n] = _world_t(bodies[n])
        return pts[n]

    def distance(a: str, b: str) -> torch.Tensor:  # of b's points to a
        return _sdf_to(problem, bodies, a, points(b))

    for r in terms.level.supports:
        d = distance(r.parent, r.child)
        loss = loss + options.support_weight * _support_cost(d)
        loss = loss + options.contact_weight * _penetration(d)
        if r.parent != PLANE:
            loss = loss + options.contact_weight * _penetration(distance(r.child, r.parent))
        if r.child in terms.flat:
            flat = _flat_cost(d, bodies[r.child], terms.flat[r.child], options.flat_sigma)
            if flat is not None:
                loss = loss + options.flat_weight * flat
    for c in terms.contacts:
        loss = loss + options.contact_weight * _contact_cost(distance(c.a, c.b), c.gap)
    for a, b in terms.neighbours:
        loss = loss + options.contact_weight * (_penetration(distance(a, b)) + _penetration(distance(b, a)))
    for child, facet in terms.facets.items():
        loss = loss + options.stability_weight * bodies[child].shape.radius * _flush_cost(bodies[child], facet)
    for child, poly in polygons.items():
        if poly is not None:
            loss = loss + options.stability_weight * _overhang_cost(bodies[child], poly)
    for n in movers:
        loss = loss + options.prior_weight * bodies[n].prior()
    return loss


# ----------------------------------------------------------------------------- the geometry of a level


def _neighbours(problem: Problem, bodies: Bodies, level: Level) -> list[tuple[str, str]]:
    """Unrelated pairs with a mover whose bounding boxes come within ``contact_tol``: kept apart only.

    Objects of higher levels are left out: they move later, against this level held still.
    """
    tol = problem.options.relation_options.contact_tol
    related = {frozenset((r.parent, r.child)) for r in problem.relations}
    boxes = {}
    for n, b in bodies.items():
        if problem.levels.get(n, 0) <= level.index:
            p = world_points(b.shape, b.pose0)
            boxes[n] = (p.min(0), p.max(0))
    out: list[tuple[str, str]] = []
    names = list(boxes)
    for i, a in enumerate(names):
        for b in names[i + 1 :]:
            if (a not in level.movers and b not in level.movers) or frozenset((a, b)) in related:
                continue
            (lo_a, hi_a), (lo_b, hi_b) = boxes[a], boxes[b]
            if np.all(np.maximum(lo_a, lo_b) - np.minimum(hi_a, hi_b) <= tol):
                out.append((a, b))
    return out


def _descendants(name: str, relations: tuple[Relation, ...]) -> list[str]:
    """Everything resting on ``name``, directly or through others."""
    out: list[str] = []
    todo = [name]
    while todo:
        n = todo.pop()
        for r in relations:
            if r.kind == "support" and r.parent == n and r.child not in out:
                out.append(r.child)
                todo.append(r.child)
    return out


def _separate_level(
    problem: Problem, bodies: Bodies, level: Level, snapped: dict[str, float]
) -> tuple[dict[str, float], dict[str, float], str | None]:
    """Push apart the pairs still interpenetrating, and re-snap what was pushed or is sunk.

    Sideways pushes and snaps along the normal, in turn: a pushed object may hang over or
    sink into something of another height, and a snapped one come down against a
    neighbour. It ends resting on the highest of what is under it.

    Returns:
        ``(separated, snapped, stuck)``: the sideways shift per object (m; what rests on a
        mover moves along), ``snapped`` with the re-snaps added, and the last pass's
        warning of a pair it could not clear (or None).
    """
    snapped = dict(snapped)
    separated: dict[str, float] = {}
    # Neighbours again, where the objects are now: one corrected far (a photo-only guess a
    # few centimetres above its support) can end up against objects it was not near.
    neighbours = _neighbours(problem, bodies, level)
    pairs = [(r.parent, r.child) for r in (*level.supports, *level.contacts) if r.parent != PLANE] + neighbours
    stuck: str | None = None
    for _ in range(SEPARATION_PASSES):
        shifts, sunk_into, stuck = _separate(problem, bodies, level.movers, pairs)
        for n, shift in shifts.items():
            separated[n] = separated.get(n, 0.0) + shift
        resnapped = False
        for n in level.movers:
            parents = _beneath(n, level.supports)
            sunk = sunk_into.get(n, []) if parents else []
            if problem.options.snap and parents and (n in shifts or sunk):
                shift = _snap(bodies[n], parents + sunk, bodies, problem.up, problem.offset,
                              _obstacles(n, parents + sunk, bodies, problem.relations))
                snapped[n] = snapped.get(n, 0.0) + shift
                resnapped = resnapped or abs(shift) > SNAP_TOL
        if not resnapped:
            break
    return separated, snapped, stuck


def _separate(problem: Problem, bodies: Bodies, movers: Sequence[str], pairs: list[tuple[str, str]],
              rounds: int = SEPARATION_ROUNDS) -> tuple[dict[str, float], dict[str, list[str]], str | None]:
    """Push apart, across the support normal, the pairs still interpenetrating.

    A mover of a pair moves (both half way when both are movers), and what rests on
    it moves along, so a stack stays a stack. Penetration along the normal is the snap's:
    those pairs are returned for it.

    Returns:
        ``(shifts, sunk, stuck)``: the shift per object (m), per object what it is sunk
        into from above (as the last round found it), and the warning of a pair it cannot
        clear (None when it cleared all; not logged: the caller runs it more than once and
        logs what is left).
    """
    up = problem.up
    # What moves with each mover: itself and everything resting on it.
    carried = {n: (n, *_descendants(n, problem.relations)) for n in movers}
    shifted: dict[str, np.ndarray] = {}
    sunk: dict[str, list[str]] = {}
    worst, worst_pair = 0.0, ("", "")
    for _ in range(rounds):
        worst = 0.0
        sunk = {}
        for a, b in pairs:
            moving = [n for n in (a, b) if n in movers]
            if not moving:
                continue
            depth, direction = penetration(bodies[a].shape, bodies[a].pose0, bodies[b].shape, bodies[b].pose0)
            if depth <= SEPARATION_TOL:
                continue
            across = direction - (direction @ up) * up
            reach = float(np.linalg.norm(across))
            if reach < MIN_ACROSS:  # mostly along the support normal: the snap's job
                above, below = (a, b) if direction @ up > 0 else (b, a)  # direction: the way a moves out
                lifted = world_points_all(bodies[above].shape, bodies[above].pose0)
                if float(pair_distances(bodies[below].shape, bodies[below].pose0, lifted)[0].min()) < -SEPARATION_TOL:
                    sunk.setdefault(above, []).append(below)
                    continue
                # Only the lower one's points are in the upper one (a box under a bowl's flaring
                # wall): the snap, measuring the upper one's points, sees nothing to lift it off.
                # Apart across, from centre to centre.
                ca = bodies[a].pose0[:3, :3] @ bodies[a].shape.com + bodies[a].pose0[:3, 3]
                cb = bodies[b].pose0[:3, :3] @ bodies[b].shape.com + bodies[b].pose0[:3, 3]
                across = (ca - cb) - ((ca - cb) @ up) * up
                if float(np.linalg.norm(across)) < 1e-9:
                    continue
                across, reach = across / np.linalg.norm(across), 1.0
            if depth > worst:
                worst, worst_pair = depth, (a, b)
            # Moving across by depth / reach clears a penetration of that depth along the normal.
            step = across / reach * (min(depth / reach, MAX_PUSH_RATIO * depth) + SEPARATION_TOL / 2) / len(moving)
            for n, sign in ((a, 1.0), (b, -1.0)):
                if n not in moving:
                    continue
                for m in carried[n]:
                    bodies[m].pose0[:3, 3] += sign * step
                    bodies[m].reset()
                    shifted[m] = shifted.get(m, np.zeros(3)) + sign * step
        if worst == 0.0:
            break
    stuck = None
    if worst > 0.0:
        stuck = (f"correct: {worst_pair[0]} and {worst_pair[1]} still interpenetrate by {worst * 1000:.2f} mm "
                 f"after {rounds} rounds of separation (boxed in by their neighbours?)")
    return {n: float(np.linalg.norm(v)) for n, v in shifted.items()}, sunk, stuck


def _contact_polygon(child_pts: np.ndarray, d: np.ndarray, normal: np.ndarray, band: float) -> ContactPolygon | None:
    """The contact polygon of the points within ``band`` of the support (distances ``d``)."""
    return contact_polygon(child_pts[np.abs(d) < band], normal)


def _support_distance(problem: Problem, bodies: Bodies, child: str, pts: np.ndarray,
                      supports: Sequence[Relation]) -> np.ndarray:
    """Distance of ``child``'s world points ``pts`` to the nearest of its (static) supports."""
    ds = []
    for r in supports:
        if r.child != child:
            continue
        if r.parent == PLANE:
            ds.append(pts @ problem.up - problem.offset)
        else:
            ds.append(pair_distances(bodies[r.parent].shape, bodies[r.parent].pose0, pts)[0])
    return np.min(ds, axis=0)


def _support_polygon(problem: Problem, bodies: Bodies, child: str, normal: np.ndarray,
                     supports: Sequence[Relation]) -> Polygon | None:
    """The contact polygon of ``child`` on its flat supports, as torch half-planes (or None)."""
    body = bodies[child]
    pose = body.pose0 if body.params is None else body.matrix()
    pts = world_points(body.shape, pose)
    poly = _contact_polygon(pts, _support_distance(problem, bodies, child, pts, supports),
                            normal, problem.options.contact_band)
    if poly is None:
        return None
    basis, a, b = (torch.as_tensor(np.ascontiguousarray(x)) for x in (poly.basis, poly.a, poly.b))
    return basis, a, b


def _flat_supports(problem: Problem, bodies: Bodies, supports: Sequence[Relation]) -> dict[str, np.ndarray]:
    """Children resting on flat supports (stacks), with the support's world normal.

    Something contained counts when what it rests on is flat under it (a fruit on a
    bowl's floor): a round object is what rocks and rolls most when it does not rest on
    a patch. A child that also leans on something is left out: it is held by the two
    together, so neither its resting facet flush nor its centre of mass over the contact
    on the floor alone is what keeps it up (turned flush, a leaning book would be stood up
    on its edge).
    """
    up, options = problem.up, problem.options
    out: dict[str, np.ndarray] = {}
    cos_stack = np.cos(np.radians(options.relation_options.stack_angle_deg))
    leaning = {r.child for r in supports if r.detail == "lean"}
    for r in supports:
        if r.detail not in ("stack", "contained") or r.child in leaning:
            continue
        if r.parent == PLANE:
            out[r.child] = up
            continue
        child, parent = bodies[r.child], bodies[r.parent]
        d, g = pair_distances(parent.shape, parent.pose0, world_points(child.shape, child.pose0))
        near = d < min(d.min(), 0.0) + options.flat_sigma
        upward = g[near][g[near] @ up >= cos_stack]
        if not len(upward) or len(upward) < UPWARD_MIN_FRACTION * near.sum():
            continue  # mostly side contacts: not resting on a top surface
        n = upward.mean(0)
        n /= max(np.linalg.norm(n), 1e-12)
        if np.mean(upward @ n > np.cos(np.radians(FLAT_AGREE_DEG))) > FLAT_AGREE_FRACTION:
            rest = _resting_plane(child.shape, child.pose0, parent.shape, parent.pose0, n)
            out.setdefault(r.child, n if rest is None else rest)
    return out


def _resting_plane(child: ObjectShape, child_pose: np.ndarray, parent: ObjectShape, parent_pose: np.ndarray,
                   normal: np.ndarray, spacing: float = RESTING_GRID, band: float = RESTING_BAND) -> np.ndarray | None:
    """Normal of the plane a flat-bottomed child settles on over the parent's actual top.

    A support's collision parts (convex decomposition) are never exactly flat: the
    top under the child undulates by a millimetre or two, so the mean normal there
    is not what the child rests on. A rigid flat bottom rests on the upper convex
    envelope of the support's top under its footprint, on the envelope face over
    which its centre of mass lies. The support's top is sampled by rays cast down
    along ``normal`` on a grid over the child's footprint (its hull points within
    ``band`` of its lowest point). Returns None when the envelope is degenerate
    (then the top is flat to the sampling and ``normal`` is right).
    """
    basis = plane_basis(normal)
    pts = world_points(child, child_pose)
    h = pts @ normal
    foot = (pts[h < h.min() + band] @ basis.T)
    if len(foot) < 3:
        return None
    try:
        foot_hull = ConvexHull(foot)
    except QhullError:
        return None
    lo, hi = foot.min(0), foot.max(0)
    u, v = np.meshgrid(np.arange(lo[0], hi[0] + spacing, spacing), np.arange(lo[1], hi[1] + spacing, spacing))
    uv = np.stack([u.ravel(), v.ravel()], 1)
    a, b = foot_hull.equations[:, :2], foot_hull.equations[:, 2]
    uv = uv[np.all(uv @ a.T + b <= 1e-9, axis=1)]
    if len(uv) < 3:
        return None
    start = h.min() + 2 * band  # above the support's top under the child, below the child's body
    origins = uv @ basis + start * normal
    r, t = parent_pose[:3, :3], parent_pose[:3, 3]
    hit = parent.sdf.first_hit((origins - t) @ r, np.broadcast_to(-normal @ r, origins.shape).copy())
    ok = np.isfinite(hit)
    if ok.sum() < 3:
        return None
    top = np.column_stack([uv[ok], start - hit[ok]])  # (u, v, height along normal)
    if np.ptp(top[:, 2]) < 1e-5:
        return None
    try:
        env = ConvexHull(top)
    except QhullError:
        return None
    com = child_pose[:3, :3] @ child.com + child_pose[:3, 3]
    best = _face_over(env, top, basis @ com)
    if best is None:
        return None
    n = best[0] * basis[0] + best[1] * basis[1] + best[2] * normal
    return n / np.linalg.norm(n)


def _face_over(env: ConvexHull, top: np.ndarray, c2: np.ndarray) -> np.ndarray | None:
    """The plane ``(a, b, c)`` of the upper face of the envelope ``env`` of ``top`` over the 2-D point ``c2``."""
    for eq, simplex in zip(env.equations, env.simplices):
        if eq[2] <= 1e-6:
            continue  # not an upper face
        tri = top[simplex, :2]
        m = np.column_stack([tri[1] - tri[0], tri[2] - tri[0]])
        if abs(np.linalg.det(m)) < 1e-12:
            continue
        w = np.linalg.solve(m, c2 - tri[0])
        if w.min() >= -1e-9 and w.sum() <= 1 + 1e-9:
            return eq[:3]
    return None


# ----------------------------------------------------------------------------- snap and conform


def _beneath(child: str, supports: Sequence[Relation]) -> list[str]:
    """The supports ``child`` rests on from below: the ones a snap along the normal brings it onto.

    What it leans on holds it from the side: measured along the normal, a lean contact a
    fraction of a millimetre deep would lift a leaning object off the table. Such parents
    stay obstacles of the snap (it stops on their top if it comes down onto it). A child
    held by leans alone keeps them.
    """
    mine = [r for r in supports if r.child == child]
    below = [r.parent for r in mine if r.detail != "lean"]
    return below or [r.parent for r in mine]


def _obstacles(child: str, parents: Sequence[str], bodies: Bodies, relations: tuple[Relation, ...]) -> list[str]:
    """What ``child`` may come down onto besides its supports: everything not resting on it."""
    skip = {child, *parents, *_descendants(child, relations)}
    return [n for n in bodies if n not in skip]


def _drop(pts: np.ndarray, obstacles: Sequence[str], bodies: Bodies, up: np.ndarray) -> float:
    """How far points can move down ``up`` before one meets an obstacle (inf: none below)."""
    best = np.inf
    for o in obstacles:
        r, t = bodies[o].pose0[:3, :3], bodies[o].pose0[:3, 3]
        local = (pts - t) @ r
        # Points already in it are left out: a side overlap is the separation's, not a floor.
        outside = local[bodies[o].shape.sdf.query(local)[0] > 0]
        if len(outside):
            best = min(best, float(bodies[o].shape.sdf.ray_distance(outside, r.T @ -up).min()))
    return best


def _snap(body: _Body, parents: Sequence[str], bodies: Bodies, up: np.ndarray, offset: float,
          obstacles: Sequence[str] = ()) -> float:
    """Translate ``body`` along ``up`` until its nearest support just touches; the shift (m).

    Coming down, it stops on any of ``obstacles`` met first (a neighbour of another height).
    ``body`` need not be in ``bodies`` (which holds its supports and obstacles).
    """
    total = 0.0
    for _ in range(SNAP_STEPS):
        # Edge points too: a box's edge can sink into a parent's top between its samples.
        pts = world_points_all(body.shape, body.pose0)
        dmin = min(
            float((pts @ up - offset).min()) if p == PLANE
            else float(pair_distances(bodies[p].shape, bodies[p].pose0, pts)[0].min())
            for p in parents
        )
        if dmin > 0 and obstacles:
            dmin = min(dmin, _drop(pts, obstacles, bodies, up))
        if abs(dmin) < SNAP_TOL:
            break
        body.pose0[:3, 3] -= dmin * up
        body.reset()
        total -= dmin
    return total


def _conform(problem: Problem, bodies: Bodies, name: str,
             parents: Sequence[str]) -> tuple[_Body, SceneObject, float] | None:
    """Take the correction's move along the support normal back and reshape the underside instead.

    Returns:
        ``(body, object, shift)``: the object's new body (its shape rebuilt, at its observed
        height, snapped), the reshaped object and the shift of its underside; or None (the
        object keeps its body): no support beneath it, a move larger than
        ``options.conform_max``, or a reshaped object that would sink into a neighbour.
        ``bodies`` is not changed.
    """
    options, up = problem.options, problem.up
    if not parents:
        return None
    body = bodies[name]
    com = body.shape.com
    rise = float((body.pose0[:3, :3] @ com + body.pose0[:3, 3] - body.observed[:3, :3] @ com - body.observed[:3, 3]) @ up)
    # Too far to be hidden surfaces disagreeing; or too little to matter (a move that small
    # costs the photo nothing, and reshaping costs a rebuilt shape).
    if abs(rise) > options.conform_max or abs(rise) < CONFORM_MIN:
        return None
    pose = body.pose0.copy()
    pose[:3, 3] -= rise * up

    def distance(pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        best_d, best_g = np.full(len(pts), np.inf), np.tile(up, (len(pts), 1))
        for p in parents:
            if p == PLANE:
                d, g = pts @ up - problem.offset, np.tile(up, (len(pts), 1))
            else:
                d, g = pair_distances(bodies[p].shape, bodies[p].pose0, pts)
            closer = d < best_d
            best_d[closer], best_g[closer] = d[closer], g[closer]
        return best_d, best_g

    # A rounded underside standing off its support is moved down to it, not given a foot.
    flat_base = resting_facet(body.shape, pose, up).tip_deg >= options.flush_min_tip_deg
    done = conform_underside(problem.objects[name], pose, distance, up, options.conform_max + 2 * options.contact_band,
                             extend=flat_base)
    if done is None:
        return None
    obj, shift = done
    shape = object_shape(obj, options.samples_per_object, options.seed + problem.names.index(name))
    candidate = _Body(shape, body.observed, pose)
    old_pts = world_points_all(body.shape, body.pose0)
    tol = options.relation_options.contact_tol
    lo, hi = old_pts.min(0) - tol, old_pts.max(0) + tol
    obstacles = []
    for other in _obstacles(name, parents, bodies, problem.relations):
        o_lo, o_hi = world_bounds(bodies[other].shape, bodies[other].pose0)
        if np.all(o_lo <= hi) and np.all(lo <= o_hi):  # only what is near can be sunk into
            obstacles.append(other)
    if options.snap:
        # The new faces span the support between vertices laid on it (across a ridge of its
        # top): the snap, measuring edge points too, lifts the object off that last bit.
        _snap(candidate, parents, bodies, up, problem.offset, obstacles)
    new_pts = world_points_all(shape, candidate.pose0)
    for other in obstacles:
        before = float(pair_distances(bodies[other].shape, bodies[other].pose0, old_pts)[0].min())
        after = float(pair_distances(bodies[other].shape, bodies[other].pose0, new_pts)[0].min())
        if after < min(before, 0.0) - CONFORM_SINK_TOL:
            return None
    return candidate, obj, shift


def _stability(problem: Problem, bodies: Bodies, child: str, normal: np.ndarray,
               supports: Sequence[Relation]) -> Stability:
    """Resting-facet tilt and whether the COM projects inside the contact polygon."""
    body = bodies[child]
    pose = body.pose0
    facet = resting_facet(body.shape, pose, normal)
    pts = world_points(body.shape, pose)
    d = _support_distance(problem, bodies, child, pts, supports)
    poly = _contact_polygon(pts, d, normal, problem.options.contact_band)
    inside = None
    margin = None
    if poly is not None:
        margin = poly.margin(pose[:3, :3] @ body.shape.com + pose[:3, 3])
        inside = margin >= 0.0
    return Stability(round(facet.tilt_deg, 3), inside, None if margin is None else round(margin * 1e3, 3))
