"""Options of the correction stage, in a module without torch or open3d.

The CLI builds these before it knows whether the correction runs at all, so
importing them must stay cheap (a bad input should fail in well under a second).
Each class checks its fields in ``__post_init__`` with :mod:`cast_sim.checks`: a wrong value
is refused with an :class:`~cast_sim.checks.OptionError` naming the field, the valid range and
the value given.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

from cast_sim import checks

MAX_SEED = 2**63 - 1
"""Largest seed: torch's generator takes 64-bit seeds, and an object's sampling seed adds its index."""


@dataclass(frozen=True)
class RelationOptions:
    """How relations are inferred from geometry.

    Attributes:
        contact_tol: Surfaces closer than this (m) may touch (a stack, a lean, or a
            container); penetrating ones always do.
        touch_tol: Two objects side by side, neither resting on the other, are in edge
            contact (reported in ``scene.json``) when their surfaces come within this (m).
            Inferred contacts, and any pair nearer than ``contact_tol``, are kept from
            interpenetrating; an inferred contact is pulled back no further than the gap
            it was observed at, a stated one (the user's, the VLM's) shut: the
            reconstruction is pixel-aligned, so a gap the view shows is real.
        stack_angle_deg: A contact whose mean normal is within this angle of the
            support plane's normal is a stack (the lower object supports the upper).
        contained_fraction: A child with at least this fraction of its surface
            inside the parent's convex hull is contained in it (a spoon in a mug).
        lean_tilt_deg: An object whose nearest resting facet is tilted more than this
            from the support normal cannot stand alone: a lateral contact makes it lean.
        max_support_gap: An object touching nothing below it is supported by the
            nearest surface under it (an object or the plane) within this gap (m);
            beyond it the object is left unsupported, with a warning.

    Every field is read wherever relations are inferred; how the objects' surfaces are
    sampled is not a tolerance of the inference: the correction samples per
    ``CorrectOptions.samples_per_object`` and ``.seed``, and
    :func:`~cast_sim.correct.relations.infer_relations` takes its own.
    """

    contact_tol: float = 0.01
    touch_tol: float = 0.002
    stack_angle_deg: float = 35.0
    contained_fraction: float = 0.6
    lean_tilt_deg: float = 20.0
    max_support_gap: float = 0.03

    def __post_init__(self) -> None:
        owner = "RelationOptions"
        for name in ("contact_tol", "touch_tol", "max_support_gap"):
            checks.number(owner, name, getattr(self, name), 0)
        # A stack's normal is within this of up: beyond 90 deg "up" would take in "down".
        checks.number(owner, "stack_angle_deg", self.stack_angle_deg, 0, 90)
        checks.number(owner, "lean_tilt_deg", self.lean_tilt_deg, 0, 180)
        checks.number(owner, "contained_fraction", self.contained_fraction, 0, 1, lo_open=True)


LOOP_ENGINES = ("mujoco", "pybullet")
"""The engines the settle loop can check in (the exported MJCF and URDF)."""


@dataclass(frozen=True)
class SettleLoopOptions:
    """Options of the settle loop (:mod:`cast_sim.validate.repair`): after the export, the
    scene is settled in the simulators and what moves is repaired, round by round.

    Attributes:
        rounds: Most settle checks (the first diagnoses; each later one follows a repair).
            0 turns the loop off.
        budget_s: CPU seconds of this process after which no further round starts (CPU
            time, not wall time: a busy machine does not cut the loop short).
        engines: The engines that check, a subset of :data:`LOOP_ENGINES` (one whose
            format is not exported is skipped).
        seconds: Simulated time of each check, s.
        translation_tol: An object moved farther than this in a check is repaired, m.
        rotation_tol_deg: ... or turned more than this, deg.
    """

    rounds: int = 5
    budget_s: float = 10.0
    engines: tuple[str, ...] = LOOP_ENGINES
    seconds: float = 2.0
    translation_tol: float = 0.01
    rotation_tol_deg: float = 5.0

    def __post_init__(self) -> None:
        owner = "SettleLoopOptions"
        checks.integer(owner, "rounds", self.rounds, 0, note="0 = no settle loop")
        for name in ("budget_s", "seconds", "translation_tol", "rotation_tol_deg"):
            checks.number(owner, name, getattr(self, name), 0, lo_open=True)
        if not isinstance(self.engines, tuple) or not self.engines:
            raise checks.OptionError(owner, "engines", self.engines,
                                     f"a non-empty tuple of {', '.join(LOOP_ENGINES)}")
        checks.choices(owner, "engines", self.engines, LOOP_ENGINES)


@dataclass(frozen=True)
class CorrectOptions:
    """Options of the pose correction.

    Attributes:
        iterations: Most optimiser steps per support level.
        lr: Adam step size (metres for translations, radians for rotations).
        lr_final: The step size decays exponentially to ``lr * lr_final`` at the last step.
        contact_weight: Weight of the penetration terms (mean and deepest point) and of
            the paper's contact term pulling apart objects together.
        support_weight: Weight of the paper's support term ``|min D_parent(child)|``.
        flat_weight: Weight of the flat-support term pulling the band
            ``0 < D < flat_sigma`` of the child flush with a flat support.
        prior_weight: Weight (1/m) of the quadratic pose prior
            ``|delta|^2 + (radius * |omega|)^2`` keeping each pose near the observed one.
        stability_weight: Weight of the stability terms: resting facet flush with the
            support normal, centre of mass inside the contact polygon.
        flat_sigma: Width (m) of the near-contact band of the flat-support term.
        flush_max_tilt_deg: A resting facet tilted more than this from a flat support is
            taken as intended (the object leans) and is not turned flush.
        flush_min_tilt_deg: A resting facet tilted less than this is flush already. Turning
            it would cost fidelity (the whole object turns about its centre of mass) for a
            rock that a simulator settles within a fraction of a millimetre: a capped
            convex hull's base is level only to a few tenths of a degree.
        flush_min_tip_deg: A resting facet the object would tip off within this angle is a
            facet of a rounded body's hull (a fruit's tip at 7-8 deg, a box's at 25 deg or
            more): such an underside standing off its support is moved down to it, never
            extended (see ``conform_max``).
        contact_band: Child points closer than this (m) to a flat support form its
            contact polygon.
        conform_max: A supported object moved along the support normal by at most this
            (m; and by at least 0.1 mm, below which a move costs nothing) is put back at its
            observed height and its underside reshaped to rest on the support instead
            (:mod:`cast_sim.correct.conform`): the underside and the top it rests on are
            hidden and inferred, what the photo shows of the object is not, and moving it
            moved that. 0 turns it off.
        samples_per_object: Surface points sampled per object (plus its hull vertices).
        tol: Early stop when the loss improved by less than this (m) over ``patience`` steps.
        patience: Steps over which the improvement is measured for early stopping.
        snap: Translate supported objects along the support normal to touch it exactly.
        separate: Push apart, across the support normal, pairs still interpenetrating after
            the optimiser (measured on edge points as well as surface samples).
        seed: Seed of the surface sampling and of torch.
        relations_file: Optional user relations file (JSON list of ``{parent, child, kind}``)
            overriding the inferred relations pair by pair.
        relation_options: How relations are inferred from geometry.
        vlm: A ``cast_sim.backends.vlm.VlmOptions``: ask that vision-language model for
            the relation graph and let its majority-voted relations override the geometric
            ones (None = geometry only). Typed loosely so the core never imports the
            backends; handled by :func:`cast_sim.correct.correct`.
        settle_loop: The settle loop that checks the exported scene in the simulators and
            repairs what moves (run by the export pipeline after the files are written).
    """

    iterations: int = 150
    lr: float = 1.5e-3
    lr_final: float = 0.03
    contact_weight: float = 1.0
    support_weight: float = 1.0
    flat_weight: float = 0.5
    prior_weight: float = 5.0
    stability_weight: float = 1.0
    flat_sigma: float = 0.005
    flush_max_tilt_deg: float = 15.0
    flush_min_tilt_deg: float = 0.5
    flush_min_tip_deg: float = 10.0
    contact_band: float = 0.002
    conform_max: float = 0.0015
    samples_per_object: int = 300
    tol: float = 2e-6
    patience: int = 8
    snap: bool = True
    separate: bool = True
    seed: int = 0
    relations_file: Path | None = None
    relation_options: RelationOptions = field(default_factory=RelationOptions)
    vlm: object | None = None
    settle_loop: SettleLoopOptions = field(default_factory=SettleLoopOptions)

    def __post_init__(self) -> None:
        owner = "CorrectOptions"
        # At least one step per level: with none, a level's loss stays infinite.
        checks.integer(owner, "iterations", self.iterations, 1)
        checks.integer(owner, "patience", self.patience, 1)
        checks.integer(owner, "samples_per_object", self.samples_per_object, 1)
        checks.integer(owner, "seed", self.seed, 0, MAX_SEED)
        checks.number(owner, "lr", self.lr, 0, lo_open=True)
        # The step size decays to lr * lr_final: it may shrink, never grow, never vanish.
        checks.number(owner, "lr_final", self.lr_final, 0, 1, lo_open=True)
        for name in ("contact_weight", "support_weight", "flat_weight", "prior_weight", "stability_weight",
                     "flat_sigma", "contact_band", "conform_max", "tol"):
            checks.number(owner, name, getattr(self, name), 0)
        for name in ("flush_max_tilt_deg", "flush_min_tilt_deg"):  # a facet's tilt is in [0, 180] deg
            checks.number(owner, name, getattr(self, name), 0, 180)
        # How far an object tips before its centre of mass passes an edge is below 90 deg.
        checks.number(owner, "flush_min_tip_deg", self.flush_min_tip_deg, 0, 90)
        checks.boolean(owner, "snap", self.snap)
        checks.boolean(owner, "separate", self.separate)
        if self.relations_file is not None:
            checks.instance(owner, "relations_file", self.relations_file, (str, os.PathLike),
                            "a path or None")
        checks.instance(owner, "relation_options", self.relation_options, RelationOptions,
                        "a RelationOptions")
        checks.instance(owner, "settle_loop", self.settle_loop, SettleLoopOptions,
                        "a SettleLoopOptions")
