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
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from scipy.spatial import ConvexHull, QhullError

from cast_sim.correct.conform import conform_underside
from cast_sim.correct.options import CorrectOptions
from cast_sim.correct.relations import (
    infer_relations_from_shapes,
    load_relations,
    merge_relations,
    pair_distances,
    penetration,
    plane_basis,
    plane_normal,
    resting_facet,
    world_bounds,
    world_points,
    world_points_all,
)
from cast_sim.correct.report import motion, relation_distances, relation_key
from cast_sim.correct.sdf import ObjectShape, object_shape
from cast_sim.errors import CorrectError
from cast_sim.scene import PLANE, Relation, Scene

log = logging.getLogger(__name__)

SEPARATION_TOL = 5e-5
"""Pairs interpenetrating less than this (m) after the optimiser are left as they are."""

CONFORM_MIN = 1e-4
"""A move along the support normal smaller than this (m) is kept as a move, not conformed."""

MIN_ACROSS = 0.3
"""A penetration whose way out has less than this component across the support normal is
cleared by the snap (along the normal), not by a sideways push."""

Progress = Callable[[float, str], None]
"""Progress callback: ``(fraction done in [0, 1], message)``."""



def correct(scene: Scene, options: CorrectOptions = CorrectOptions(), progress: Progress | None = None) -> Scene:
    """Correct the poses of ``scene`` so that nothing floats, sinks or interpenetrates.

    The observed poses are the objects' ``initial_world_from_object`` (so re-running
    the stage starts from the reconstruction again). Relations are inferred from the
    geometry; relations already in the scene from a user or VLM source, then those of
    ``options.relations_file``, override them pair by pair.

    Args:
        scene: The scene to correct.
        options: Optimiser options.
        progress: Optional callback ``(fraction, message)``.

    Returns:
        The scene with corrected ``world_from_object``, the relations used, the
        correction report in ``correction`` and ``timings["correct"]``.

    Raises:
        InputError: The relations file is invalid.
        CorrectError: The support relations form a cycle.
    """
    t_start = time.perf_counter()
    torch.manual_seed(options.seed)
    threads = torch.get_num_threads()
    # The tensors here are tiny (a few hundred points): intra-op threads only add
    # synchronisation, which costs 10-30x on a loaded 2-core machine.
    torch.set_num_threads(1)
    try:
        return _correct(scene, options, progress, t_start)
    finally:
        torch.set_num_threads(threads)


def _correct(scene: Scene, options: CorrectOptions, progress: Progress | None, t_start: float) -> Scene:
    observed = scene.with_objects(
        [replace(o, world_from_object=o.initial_world_from_object) for o in scene.objects]
    )
    shapes = {
        o.name: object_shape(o, options.samples_per_object, options.seed + k)
        for k, o in enumerate(observed.objects)
    }
    geometric, warnings = infer_relations_from_shapes(observed, shapes, options.relation_options)
    other = [r for r in scene.relations if r.source != "geometry"]
    messages: list[str] = []
    relations, msgs = merge_relations(geometric, other)
    messages += msgs
    if options.relations_file is not None:
        user = load_relations(Path(options.relations_file), scene)
        relations, msgs = merge_relations(relations, user)
        messages += msgs
    for m in messages:
        log.info("correct: %s", m)

    poses0 = {o.name: o.initial_world_from_object.copy() for o in scene.objects}
    shapes_observed = dict(shapes)  # optimize_poses swaps in the shapes it conforms
    poses, stats = optimize_poses(observed, shapes, relations, options, progress)
    warnings += stats.pop("warnings")
    conformed = stats.pop("conformed")

    rel_report = []
    for r in relations:
        pen0, gap0 = relation_distances(r, shapes_observed, poses0, scene)
        pen1, gap1 = relation_distances(r, shapes, poses, scene)
        rel_report.append(
            {
                "relation": relation_key(r), "parent": r.parent, "child": r.child,
                "kind": r.kind, "detail": r.detail, "source": r.source,
                "penetration_mm_before": round(pen0 * 1e3, 3), "gap_mm_before": round(gap0 * 1e3, 3),
                "penetration_mm_after": round(pen1 * 1e3, 3), "gap_mm_after": round(gap1 * 1e3, 3),
            }
        )  # fmt: skip
    obj_report = {}
    for name, shape in shapes.items():
        moved, rotated = motion(poses0[name], poses[name], shape.com)
        obj_report[name] = {
            "moved_mm": round(moved * 1e3, 3),
            "rotated_deg": round(rotated, 3),
            "geometry": shape.source,
            **stats["objects"].get(name, {}),
        }
    seconds = time.perf_counter() - t_start
    report: dict[str, Any] = {
        "relations": rel_report,
        "objects": obj_report,
        "levels": stats["levels"],
        "iterations": stats["iterations"],
        "seconds": round(seconds, 4),
        "messages": messages,
        "options": {
            k: (str(v) if isinstance(v, Path) else v)
            for k, v in vars(options).items()
            if k not in ("relation_options", "vlm")
        },
    }
    objects = [
        replace(conformed.get(o.name, o), world_from_object=poses[o.name], initial_world_from_object=poses0[o.name])
        for o in scene.objects
    ]
    out = replace(scene, objects=tuple(objects), relations=relations, correction=report)
    for w in warnings:
        out = out.with_warning(w)
    if progress is not None:
        progress(1.0, "correction done")
    return out.with_timing("correct", seconds)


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
    the learning rate whatever its share of the gradient, and two boxes pushed apart along
    x also slid 2.7 mm along y on the sampling's slight asymmetry.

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


def _penetration(d: torch.Tensor) -> torch.Tensor:
    depth = torch.relu(-d)
    count = (d < 0).sum().clamp(min=1)
    return depth.sum() / count + depth.max()


def optimize_poses(
    scene: Scene,
    shapes: dict[str, ObjectShape],
    relations: tuple[Relation, ...],
    options: CorrectOptions,
    progress: Progress | None = None,
) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """Optimise the poses of the related objects, level by level from the bottom up.

    Args:
        scene: The scene at its observed poses (``world_from_object``).
        shapes: The objects' shapes. The shape of an object whose underside is reshaped
            (``options.conform_max``) is replaced in this dict.
        relations: The relation graph to satisfy.
        options: Optimiser options.
        progress: Optional callback ``(fraction, message)``.

    Returns:
        ``(poses, stats)``: corrected world_from_object per object, and per-level
        iterations, per-object stability facts, warnings and (``conformed``) the objects
        whose underside was reshaped, by name.
    """
    up = plane_normal(scene)
    offset = float(scene.support_plane.offset)
    names = scene.names
    bodies = {
        o.name: _Body(shapes[o.name], o.world_from_object.copy(), o.world_from_object.copy())
        for o in scene.objects
    }
    objects = {o.name: o for o in scene.objects}
    levels = support_levels(names, relations)
    related = {n for r in relations for n in (r.parent, r.child)} - {PLANE}
    n_levels = 1 + max((levels[n] for n in related), default=-1)
    up_t = torch.as_tensor(up)
    warnings: list[str] = []
    level_stats: list[dict[str, Any]] = []
    obj_stats: dict[str, dict[str, Any]] = {}
    total_iters = 0

    def world(n: str) -> torch.Tensor:
        r, t = bodies[n].rt()
        return torch.as_tensor(shapes[n].points) @ r.T + t

    def sdf_to(n: str, pts: torch.Tensor) -> torch.Tensor:
        if n == PLANE:
            return pts @ up_t - offset
        r, t = bodies[n].rt()
        return shapes[n].sdf.distance((pts - t) @ r)

    for level in range(n_levels):
        movers = [n for n in names if n in related and levels[n] == level]
        if not movers:
            continue
        supports = [r for r in relations if r.kind == "support" and r.child in movers]
        contacts = [
            r
            for r in relations
            if r.kind == "contact"
            and (r.parent in movers or r.child in movers)
            and levels[r.parent] <= level
            and levels[r.child] <= level
        ]
        neighbours = _neighbours(movers, levels, level, relations, bodies, shapes,
                                 options.relation_options.contact_tol)
        flat = _flat_supports(supports, bodies, shapes, up, offset, options)
        facets = {}
        for child, normal in flat.items():
            facet = resting_facet(shapes[child], bodies[child].pose0, normal)
            if facet.tilt_deg < options.flush_min_tilt_deg:
                # Flush already: only kept from tilting further than observed.
                facets[child] = (torch.tensor(facet.normal), torch.tensor(normal), float(np.radians(facet.tilt_deg)))
            elif facet.tilt_deg <= options.flush_max_tilt_deg:
                facets[child] = (torch.tensor(facet.normal), torch.tensor(normal), 0.0)
                # Start from the nearest stable rest: facet flush, touching the support.
                obj_stats.setdefault(child, {})["aligned_deg"] = round(bodies[child].align(facet.normal, normal), 3)
            if options.snap:
                parents = _beneath(child, supports)
                _snap(child, parents, bodies, shapes, up, offset, None, _obstacles(child, parents, bodies, relations))
        with torch.no_grad():  # after the turn and snap that start each level
            contact_terms = [
                (a, b, 0.0 if r.source != "geometry" else max(0.0, float(sdf_to(a, world(b)).min())))
                for r in contacts
                for a, b in ((r.parent, r.child), (r.child, r.parent))
            ]
        for n in movers:
            bodies[n].params = torch.zeros(6, dtype=torch.float64, requires_grad=True)
        params = [bodies[n].params for n in movers]
        decay = options.lr_final ** (1.0 / max(options.iterations - 1, 1))
        opt = _Adam(params, lr=options.lr, decay=decay)
        history: list[float] = []
        best = (float("inf"), [p.detach().clone() for p in params])
        it = 0
        polygons: dict[str, Any] = {}
        for it in range(1, options.iterations + 1):
            for b in bodies.values():
                b.reset()
            opt.zero_grad()
            if it % 10 == 1:
                polygons = {
                    c: _support_polygon(c, n, supports, bodies, shapes, up, offset, options)
                    for c, n in flat.items()
                }
            loss = _level_loss(movers, supports, contact_terms, neighbours, flat, facets, polygons, bodies, shapes,
                               world, sdf_to, options)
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
        snapped: dict[str, float] = {}
        separated: dict[str, float] = {}
        if options.snap:
            for child in movers:
                parents = _beneath(child, supports)
                if parents:
                    snapped[child] = _snap(child, parents, bodies, shapes, up, offset, warnings,
                                           _obstacles(child, parents, bodies, relations))
        if options.separate:
            # Neighbours again, where the objects are now: one corrected far (a photo-only
            # guess 3 cm above its support) can end up against objects it was not near.
            neighbours = _neighbours(movers, levels, level, relations, bodies, shapes,
                                     options.relation_options.contact_tol)
            pairs = [(r.parent, r.child) for r in (*supports, *contacts) if r.parent != PLANE] + neighbours
            # Sideways pushes and snaps along the normal, in turn: a pushed object may hang
            # over or sink into something of another height, and a snapped one come down
            # against a neighbour. It ends resting on the highest of what is under it.
            for _ in range(3):
                stuck: list[str] = []  # only the last pass's "could not clear" counts
                shifts, sunk_into = _separate(movers, pairs, relations, bodies, shapes, up, stuck)
                for n, shift in shifts.items():
                    separated[n] = separated.get(n, 0.0) + shift
                resnapped = False
                for n in movers:
                    parents = _beneath(n, supports)
                    sunk = sunk_into.get(n, []) if parents else []
                    if options.snap and parents and (n in shifts or sunk):
                        shift = _snap(n, parents + sunk, bodies, shapes, up, offset, None,
                                      _obstacles(n, parents + sunk, bodies, relations))
                        snapped[n] = snapped.get(n, 0.0) + shift
                        resnapped = resnapped or abs(shift) > 2e-5
                if not resnapped:
                    break
            for msg in stuck:
                log.warning(msg)
                warnings.append(msg)
            for n, shift in separated.items():
                obj_stats.setdefault(n, {})["separated_mm"] = round(shift * 1e3, 3)
        if options.conform_max > 0:
            for child in movers:
                parents = _beneath(child, supports)
                done = _conform(child, parents, objects, bodies, shapes, up, offset, relations, options)
                if done is not None:
                    objects[child], shift = done
                    obj_stats.setdefault(child, {})["conformed_mm"] = round(shift * 1e3, 3)
        for child, normal in flat.items():
            obj_stats.setdefault(child, {}).update(_stability(child, normal, supports, bodies, shapes, up, offset, options))
            if child in snapped:
                obj_stats[child]["snap_mm"] = round(snapped[child] * 1e3, 3)
        total_iters += it
        level_stats.append({"level": level, "objects": movers, "iterations": it, "loss": round(best[0], 8)})
        if progress is not None:
            progress((level + 1) / n_levels, f"corrected level {level} ({', '.join(movers)})")

    poses = {n: b.pose0 for n, b in bodies.items()}
    conformed = {n: objects[n] for n in obj_stats if "conformed_mm" in obj_stats[n]}
    return poses, {"levels": level_stats, "iterations": total_iters, "objects": obj_stats, "warnings": warnings,
                   "conformed": conformed}


def _level_loss(movers, supports, contacts, neighbours, flat, facets, polygons, bodies, shapes, world, sdf_to,  # noqa: ANN001
                options) -> torch.Tensor:
    loss = torch.zeros((), dtype=torch.float64)
    pts = {n: world(n) for n in movers}

    def points(n: str) -> torch.Tensor:
        if n not in pts:
            pts[n] = world(n)
        return pts[n]

    for r in supports:
        d = sdf_to(r.parent, points(r.child))
        loss = loss + options.support_weight * d.min().abs() + options.contact_weight * _penetration(d)
        if r.parent != PLANE:
            loss = loss + options.contact_weight * _penetration(sdf_to(r.child, points(r.parent)))
        if r.child in flat:
            # Only the child's underside: its side walls always lie in the band near a flush contact.
            with torch.no_grad():
                rot, _ = bodies[r.child].rt()
                facing = (torch.as_tensor(shapes[r.child].normals) @ rot.T) @ torch.as_tensor(-flat[r.child])
            band = d[(d > 0) & (d < options.flat_sigma) & (facing > 0.7)]
            if len(band):
                loss = loss + options.flat_weight * band.mean()
    for a, b, gap in contacts:
        d = sdf_to(a, points(b))
        loss = loss + options.contact_weight * (_penetration(d) + torch.relu(d.min() - gap))
    for a, b in neighbours:
        loss = loss + options.contact_weight * (_penetration(sdf_to(a, points(b))) + _penetration(sdf_to(b, points(a))))
    for child, (facet_n, support_n, slack) in facets.items():
        r, _ = bodies[child].rt()
        cos = -(r @ facet_n) @ support_n
        tilt = torch.sqrt(2.0 * (1.0 - cos) + 1e-12)  # ~ the angle, radians
        loss = loss + options.stability_weight * shapes[child].radius * torch.relu(tilt - slack)
    for child, poly in polygons.items():
        if poly is not None:
            basis, a, b = poly
            r, t = bodies[child].rt()
            c2 = basis @ (r @ torch.as_tensor(shapes[child].com) + t)
            loss = loss + options.stability_weight * torch.relu((a @ c2 - b).max())
    for n in movers:
        loss = loss + options.prior_weight * bodies[n].prior()
    return loss


def _neighbours(movers, levels, level, relations, bodies, shapes, tol) -> list[tuple[str, str]]:  # noqa: ANN001
    """Unrelated pairs with a mover whose bounding boxes come within ``tol``: kept apart only.

    Objects of higher levels are left out: they move later, against this level held still.
    """
    related = {frozenset((r.parent, r.child)) for r in relations}
    boxes = {}
    for n, b in bodies.items():
        if levels.get(n, 0) <= level:
            p = world_points(shapes[n], b.pose0)
            boxes[n] = (p.min(0), p.max(0))
    out: list[tuple[str, str]] = []
    names = list(boxes)
    for i, a in enumerate(names):
        for b in names[i + 1 :]:
            if (a not in movers and b not in movers) or frozenset((a, b)) in related:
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


def _separate(movers, pairs, relations, bodies, shapes, up, warnings,  # noqa: ANN001
              rounds: int = 10) -> tuple[dict[str, float], dict[str, list[str]]]:
    """Push apart, across ``up``, the pairs still interpenetrating.

    A mover of a pair moves (both half way when both are movers), and what rests on
    it moves along, so a stack stays a stack. Penetration along ``up`` is the snap's:
    those pairs are returned for it. A pair it cannot clear is reported in ``warnings``
    (not logged: the caller runs it more than once and logs what is left).

    Returns:
        ``(shifts, sunk)``: the shift per object (m), and per object what it is sunk
        into from above (as the last round found it).
    """
    # What moves with each mover: itself and everything resting on it.
    carried = {n: (n, *_descendants(n, relations)) for n in movers}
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
            depth, direction = penetration(shapes[a], bodies[a].pose0, shapes[b], bodies[b].pose0)
            if depth <= SEPARATION_TOL:
                continue
            across = direction - (direction @ up) * up
            reach = float(np.linalg.norm(across))
            if reach < MIN_ACROSS:  # mostly along the support normal: the snap's job
                above, below = (a, b) if direction @ up > 0 else (b, a)  # direction: the way a moves out
                lifted = world_points_all(shapes[above], bodies[above].pose0)
                if float(pair_distances(shapes[below], bodies[below].pose0, lifted)[0].min()) < -SEPARATION_TOL:
                    sunk.setdefault(above, []).append(below)
                    continue
                # Only the lower one's points are in the upper one (a box under a bowl's flaring
                # wall): the snap, measuring the upper one's points, sees nothing to lift it off,
                # and the pair stayed 9.5 mm deep. Apart across, from centre to centre.
                ca = bodies[a].pose0[:3, :3] @ shapes[a].com + bodies[a].pose0[:3, 3]
                cb = bodies[b].pose0[:3, :3] @ shapes[b].com + bodies[b].pose0[:3, 3]
                across = (ca - cb) - ((ca - cb) @ up) * up
                if float(np.linalg.norm(across)) < 1e-9:
                    continue
                across, reach = across / np.linalg.norm(across), 1.0
            if depth > worst:
                worst, worst_pair = depth, (a, b)
            # Moving across by depth / reach clears a penetration of that depth along the normal.
            step = across / reach * (min(depth / reach, 3.0 * depth) + SEPARATION_TOL / 2) / len(moving)
            for n, sign in ((a, 1.0), (b, -1.0)):
                if n not in moving:
                    continue
                for m in carried[n]:
                    bodies[m].pose0[:3, 3] += sign * step
                    bodies[m].reset()
                    shifted[m] = shifted.get(m, np.zeros(3)) + sign * step
        if worst == 0.0:
            break
    if worst > 0.0 and warnings is not None:
        msg = (f"correct: {worst_pair[0]} and {worst_pair[1]} still interpenetrate by {worst * 1000:.2f} mm "
               f"after {rounds} rounds of separation (boxed in by their neighbours?)")
        warnings.append(msg)
    return {n: float(np.linalg.norm(v)) for n, v in shifted.items()}, sunk


def _contact_polygon(child_pts: np.ndarray, d: np.ndarray, normal: np.ndarray, band: float):  # noqa: ANN202
    """Half-planes ``A x <= b`` (2-D, in the support plane's basis) of the contact polygon."""
    basis = plane_basis(normal)
    near = child_pts[np.abs(d) < band] @ basis.T
    if len(near) < 3:
        return None
    try:
        hull = ConvexHull(near)
    except QhullError:
        return None
    return basis, hull.equations[:, :2], -hull.equations[:, 2]


def _support_distance(child, pts, supports, bodies, shapes, up, offset) -> np.ndarray:  # noqa: ANN001
    """Distance of ``child``'s world points ``pts`` to the nearest of its (static) supports."""
    ds = []
    for r in supports:
        if r.child != child:
            continue
        if r.parent == PLANE:
            ds.append(pts @ up - offset)
        else:
            ds.append(pair_distances(shapes[r.parent], bodies[r.parent].pose0, pts)[0])
    return np.min(ds, axis=0)


def _support_polygon(child, normal, supports, bodies, shapes, up, offset, options):  # noqa: ANN001, ANN202
    """The contact polygon of ``child`` on its flat supports, as torch half-planes (or None)."""
    pose = bodies[child].pose0 if bodies[child].params is None else bodies[child].matrix()
    pts = world_points(shapes[child], pose)
    poly = _contact_polygon(pts, _support_distance(child, pts, supports, bodies, shapes, up, offset),
                            normal, options.contact_band)
    if poly is None:
        return None
    return tuple(torch.as_tensor(np.ascontiguousarray(x)) for x in poly)


def _flat_supports(supports, bodies, shapes, up, offset, options) -> dict[str, np.ndarray]:  # noqa: ANN001
    """Children resting on flat supports (stacks), with the support's world normal.

    Something contained counts when what it rests on is flat under it (a fruit on a
    bowl's floor): a round object is what rocks and rolls most when it does not rest on
    a patch. A child that also leans on something is left out: it is held by the two together, so
    neither its resting facet flush nor its centre of mass over the contact on the floor
    alone is what keeps it up (a book leaning at 35 degrees was turned and lifted 5 cm
    towards standing upright on its edge).
    """
    out: dict[str, np.ndarray] = {}
    cos_stack = np.cos(np.radians(options.relation_options.stack_angle_deg))
    leaning = {r.child for r in supports if r.detail == "lean"}
    for r in supports:
        if r.detail not in ("stack", "contained") or r.child in leaning:
            continue
        if r.parent == PLANE:
            out[r.child] = up
            continue
        child = world_points(shapes[r.child], bodies[r.child].pose0)
        d, g = pair_distances(shapes[r.parent], bodies[r.parent].pose0, child)
        near = d < min(d.min(), 0.0) + options.flat_sigma
        upward = g[near][g[near] @ up >= cos_stack]
        if not len(upward) or len(upward) < 0.5 * near.sum():
            continue  # mostly side contacts: not resting on a top surface
        n = upward.mean(0)
        n /= max(np.linalg.norm(n), 1e-12)
        # Flat: the parent's upward normals under the child agree within ~10 deg.
        if np.mean(upward @ n > np.cos(np.radians(10.0))) > 0.9:
            rest = _resting_plane(shapes[r.child], bodies[r.child].pose0, shapes[r.parent], bodies[r.parent].pose0, n)
            out.setdefault(r.child, n if rest is None else rest)
    return out


def _resting_plane(child, child_pose, parent, parent_pose, normal, spacing=0.002, band=0.003):  # noqa: ANN001, ANN202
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
    c2 = basis @ com
    best = None
    for eq, simplex in zip(env.equations, env.simplices):
        if eq[2] <= 1e-6:
            continue  # not an upper face
        tri = top[simplex, :2]
        m = np.column_stack([tri[1] - tri[0], tri[2] - tri[0]])
        if abs(np.linalg.det(m)) < 1e-12:
            continue
        w = np.linalg.solve(m, c2 - tri[0])
        if w.min() >= -1e-9 and w.sum() <= 1 + 1e-9:
            best = eq[:3]
            break
    if best is None:
        return None
    n = best[0] * basis[0] + best[1] * basis[1] + best[2] * normal
    return n / np.linalg.norm(n)


def _beneath(child: str, supports: list[Relation]) -> list[str]:
    """The supports ``child`` rests on from below: the ones a snap along the normal brings it onto.

    What it leans on holds it from the side: measured along the normal, a lean contact a
    fraction of a millimetre deep lifted a leaning book 1.6 mm off the table. Such
    parents stay obstacles of the snap (it stops on their top if it comes down onto it).
    A child held by leans alone keeps them.
    """
    mine = [r for r in supports if r.child == child]
    below = [r.parent for r in mine if r.detail != "lean"]
    return below or [r.parent for r in mine]


def _obstacles(child, parents, bodies, relations) -> list[str]:  # noqa: ANN001
    """What ``child`` may come down onto besides its supports: everything not resting on it."""
    skip = {child, *parents, *_descendants(child, relations)}
    return [n for n in bodies if n not in skip]


def _drop(pts, obstacles, bodies, shapes, up) -> float:  # noqa: ANN001
    """How far points can move down ``up`` before one meets an obstacle (inf: none below)."""
    best = np.inf
    for o in obstacles:
        r, t = bodies[o].pose0[:3, :3], bodies[o].pose0[:3, 3]
        local = (pts - t) @ r
        # Points already in it are left out: a side overlap is the separation's, not a floor.
        outside = local[shapes[o].sdf.query(local)[0] > 0]
        if len(outside):
            best = min(best, float(shapes[o].sdf.ray_distance(outside, r.T @ -up).min()))
    return best


def _snap(child, parents, bodies, shapes, up, offset, warnings, obstacles=()) -> float:  # noqa: ANN001
    """Translate ``child`` along ``up`` until its nearest support just touches; the shift (m).

    Coming down, it stops on any of ``obstacles`` met first (a neighbour of another height).
    """
    total = 0.0
    for _ in range(4):
        # Edge points too: a box's edge can sink into a parent's top between its samples.
        pts = world_points_all(shapes[child], bodies[child].pose0)
        dmin = min(
            float((pts @ up - offset).min()) if p == PLANE else float(pair_distances(shapes[p], bodies[p].pose0, pts)[0].min())
            for p in parents
        )
        if dmin > 0 and obstacles:
            dmin = min(dmin, _drop(pts, obstacles, bodies, shapes, up))
        if abs(dmin) < 2e-5:
            break
        bodies[child].pose0[:3, 3] -= dmin * up
        bodies[child].reset()
        total -= dmin
    if warnings is not None and abs(total) > 0.005:
        msg = f"correct: {child} was snapped {total * 1000:.1f} mm onto its support (optimiser had not converged)"
        log.warning(msg)
        warnings.append(msg)
    return total


def _conform(child, parents, objects, bodies, shapes, up, offset, relations, options):  # noqa: ANN001, ANN202
    """Take the correction's move along the support normal back and reshape the underside instead.

    Returns ``(reshaped object, shift)`` and updates ``bodies`` and ``shapes``, or None (the
    object keeps its corrected pose and shape): no support beneath it, a move larger than
    ``options.conform_max``, or a reshaped object that would sink into a neighbour.
    """
    if not parents:
        return None
    body = bodies[child]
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
                d, g = pts @ up - offset, np.tile(up, (len(pts), 1))
            else:
                d, g = pair_distances(shapes[p], bodies[p].pose0, pts)
            closer = d < best_d
            best_d[closer], best_g[closer] = d[closer], g[closer]
        return best_d, best_g

    # A rounded underside standing off its support is moved down to it, not given a foot.
    flat_base = resting_facet(body.shape, pose, up).tip_deg >= options.flush_min_tip_deg
    done = conform_underside(objects[child], pose, distance, up, options.conform_max + 2 * options.contact_band,
                             extend=flat_base)
    if done is None:
        return None
    obj, shift = done
    shape = object_shape(obj, options.samples_per_object, options.seed + list(bodies).index(child))
    old_pts, old_pose = world_points_all(shapes[child], body.pose0), body.pose0
    shapes[child] = shape
    bodies[child] = _Body(shape, body.observed, pose)
    lo, hi = old_pts.min(0) - options.relation_options.contact_tol, old_pts.max(0) + options.relation_options.contact_tol
    obstacles = []
    for other in _obstacles(child, parents, bodies, relations):
        o_lo, o_hi = world_bounds(shapes[other], bodies[other].pose0)
        if np.all(o_lo <= hi) and np.all(lo <= o_hi):  # only what is near can be sunk into
            obstacles.append(other)
    if options.snap:
        # The new faces span the support between vertices laid on it (across a ridge of its
        # top): the snap, measuring edge points too, lifts the object off that last bit.
        _snap(child, parents, bodies, shapes, up, offset, None, obstacles)
    new_pts = world_points_all(shape, bodies[child].pose0)
    for other in obstacles:
        before = float(pair_distances(shapes[other], bodies[other].pose0, old_pts)[0].min())
        after = float(pair_distances(shapes[other], bodies[other].pose0, new_pts)[0].min())
        if after < min(before, 0.0) - 1e-4:
            shapes[child], bodies[child] = body.shape, _Body(body.shape, body.observed, old_pose)
            return None
    return obj, shift


def _stability(child, normal, supports, bodies, shapes, up, offset, options) -> dict[str, Any]:  # noqa: ANN001
    """Resting-facet tilt and whether the COM projects inside the contact polygon."""
    pose = bodies[child].pose0
    facet = resting_facet(shapes[child], pose, normal)
    pts = world_points(shapes[child], pose)
    d = _support_distance(child, pts, supports, bodies, shapes, up, offset)
    poly = _contact_polygon(pts, d, normal, options.contact_band)
    inside = None
    margin = None
    if poly is not None:
        basis, a, b = poly
        com = pose[:3, :3] @ shapes[child].com + pose[:3, 3]
        margin = float(-(a @ (basis @ com) - b).max())
        inside = margin >= 0.0
    return {
        "facet_tilt_deg": round(facet.tilt_deg, 3),
        "com_inside_support": inside,
        "com_margin_mm": None if margin is None else round(margin * 1e3, 3),
    }
