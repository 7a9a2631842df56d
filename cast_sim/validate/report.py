"""Validation options, the stability judgement and the report (JSON and a rich table).

:func:`judge` is the one place that decides whether an object is stable; the
benchmark harness imports it so that the project's report and the benchmark agree.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from rich.table import Table

from cast_sim import checks
from cast_sim.checks import OptionError
from cast_sim.errors import ValidationError

ENGINES = ("mujoco", "pybullet", "drake")
"""The physics engines the validator can settle a scene in (Drake is an optional extra)."""
DEFAULT_ENGINES = ("mujoco", "pybullet")
"""The engines a validation runs when none are chosen: the ones every install has."""
ENGINE_FORMAT = {"mujoco": "mjcf", "pybullet": "urdf", "drake": "sdf"}
"""The exported format each engine loads."""


@dataclass(frozen=True)
class ValidateOptions:
    """Options of the validation stage.

    Attributes:
        engines: Which engines to settle in, a subset of :data:`ENGINES`, in order
            (default :data:`DEFAULT_ENGINES`).
        seconds: Simulated time of each settle run, s.
        translation_tol: An object is stable when its frame origin moved at most this far, m.
        rotation_tol_deg: ... and its orientation turned at most this much (geodesic angle), deg.
        rerun: Write a Rerun recording of the runs here; a bare file name goes inside the
            scene folder. None: no recording.
        rest_speed: An object is at rest when its centre of mass moves slower than this and
            no point of its bounding sphere turns faster than this, m/s.
        log_every: Simulated time between two poses logged to the Rerun recording, s
            (the engines step much faster; this keeps the file small).
        pybullet_margin: PyBullet's collision margin, m: resting objects float about this
            high and initial contacts within it are touching, not penetrating.
        preview: Re-render ``preview.png`` with the MuJoCo-settled poses as its last panel,
            when the folder has a preview (rendering costs a few seconds on a CPU).
        rerun_collision: Log each object's convex collision parts in the Rerun recording
            (beside the visual mesh, in their own view tab).
    """

    engines: tuple[str, ...] = DEFAULT_ENGINES
    seconds: float = 2.0
    translation_tol: float = 0.01
    rotation_tol_deg: float = 5.0
    rerun: Path | None = None
    rest_speed: float = 0.005
    log_every: float = 0.02
    pybullet_margin: float = 0.0015
    preview: bool = True
    rerun_collision: bool = True

    def __post_init__(self) -> None:
        owner = "ValidateOptions"
        if not self.engines or any(e not in ENGINES for e in self.engines):
            # A ValidationError, as for any engine validate() cannot run; worded as OptionError.
            raise ValidationError(f"{owner}.engines must be one or more of {', '.join(ENGINES)}, "
                                  f"got {self.engines!r}")
        for name in ("seconds", "translation_tol", "rotation_tol_deg", "rest_speed", "log_every"):
            checks.number(owner, name, getattr(self, name), 0, lo_open=True)
        checks.number(owner, "pybullet_margin", self.pybullet_margin, 0, note="metres")
        for name in ("preview", "rerun_collision"):
            checks.boolean(owner, name, getattr(self, name))
        if self.rerun is not None and Path(self.rerun).suffix != ".rrd":
            raise OptionError(owner, "rerun", self.rerun, "a file named *.rrd (a Rerun recording is "
                                                          "never written over another kind of file)")


DEFAULT_OPTIONS = ValidateOptions()
"""The defaults, shared as the default argument of the stage functions."""


@dataclass(frozen=True)
class ObjectStability:
    """How one object moved while settling in one engine.

    Attributes:
        name: The object's name.
        translation_drift: Distance between the initial and final frame origins, m.
        rotation_drift_deg: Geodesic angle between the initial and final orientations, deg.
        peak_speed: Highest speed of the centre of mass during the run, m/s.
        time_to_rest: Simulated time from which the object stayed at rest to the end, s;
            None when it was still moving at the end.
        final_kinetic_energy: Translational plus rotational kinetic energy at the end, J.
        stable: Both drifts within the tolerances (see :func:`judge`).
    """

    name: str
    translation_drift: float
    rotation_drift_deg: float
    peak_speed: float
    time_to_rest: float | None
    final_kinetic_energy: float
    stable: bool

    def to_json(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "translation_drift": round(float(self.translation_drift), 6),
            "rotation_drift_deg": round(float(self.rotation_drift_deg), 4),
            "peak_speed": round(float(self.peak_speed), 6),
            "time_to_rest": None
            if self.time_to_rest is None
            else round(float(self.time_to_rest), 4),
            "final_kinetic_energy": float(f"{self.final_kinetic_energy:.6g}"),
            "stable": bool(self.stable),
        }


@dataclass(frozen=True)
class Contact:
    """One pair of bodies touching at t = 0 and how deep they overlap.

    Attributes:
        a: First body (an object name or ``floor``), the smaller name of the pair.
        b: Second body.
        penetration: Deepest overlap over the pair's contact points, m (0 when touching).
    """

    a: str
    b: str
    penetration: float

    def to_json(self) -> dict[str, Any]:
        return {"a": self.a, "b": self.b, "penetration": round(float(self.penetration), 6)}


@dataclass(frozen=True)
class EngineReport:
    """The settle run of one engine.

    Attributes:
        engine: One of :data:`ENGINES`.
        stable_fraction: Fraction of the objects judged stable (1.0 for an empty scene).
        max_penetration: Deepest overlap between two bodies (objects or floor) at t = 0, m.
        contacts: The pairs touching at t = 0, with their deepest penetration.
        warnings: MuJoCo: the number of solver warnings raised; PyBullet and Drake: the
            number of objects that left the simulation (non-finite state or fell through
            the floor).
        seconds: Wall time of the run (load, settle, metrics), s.
        sim_seconds: Simulated time, s.
        objects: Per-object results, in scene order.
        final_world_from_object: The poses at the end of the run (not serialised).
        translation_tol: The tolerance the objects were judged with, m.
        rotation_tol_deg: The tolerance the objects were judged with, deg.
        notes: What went wrong in the run itself (a missing keyframe, solver warnings,
            objects that left the simulation); also logged and added to the scene's warnings.
    """

    engine: str
    stable_fraction: float
    max_penetration: float
    contacts: tuple[Contact, ...]
    warnings: int
    seconds: float
    sim_seconds: float
    objects: tuple[ObjectStability, ...]
    final_world_from_object: dict[str, np.ndarray] = field(
        default_factory=dict, repr=False, compare=False
    )
    translation_tol: float = ValidateOptions.translation_tol
    rotation_tol_deg: float = ValidateOptions.rotation_tol_deg
    notes: tuple[str, ...] = ()

    @property
    def unstable(self) -> list[str]:
        """Names of the objects that are not stable."""
        return [o.name for o in self.objects if not o.stable]

    def to_json(self) -> dict[str, Any]:
        return {
            "stable_fraction": round(float(self.stable_fraction), 4),
            "max_penetration": round(float(self.max_penetration), 6),
            "warnings": int(self.warnings),
            "seconds": round(float(self.seconds), 4),
            "sim_seconds": float(self.sim_seconds),
            "tolerances": {
                "translation": float(self.translation_tol),
                "rotation_deg": float(self.rotation_tol_deg),
            },
            "notes": list(self.notes),
            "contacts": [c.to_json() for c in self.contacts],
            "objects": [o.to_json() for o in self.objects],
        }


@dataclass(frozen=True)
class StabilityReport:
    """The validation of a scene: one :class:`EngineReport` per engine.

    Attributes:
        engines: Engine name -> its report, in the order run.
        tolerances: ``{"translation": m, "rotation_deg": deg}`` used by :func:`judge`.
    """

    engines: dict[str, EngineReport]
    tolerances: dict[str, float]

    @property
    def all_stable(self) -> bool:
        """True when every object is stable in every engine."""
        return all(not r.unstable for r in self.engines.values())

    def to_json(self) -> dict[str, Any]:
        """``{engine: report}``, what ``report.json`` and ``scene.json`` ``validation`` hold."""
        return {name: r.to_json() for name, r in self.engines.items()}


def rotation_angle_deg(a_rotation: np.ndarray, b_rotation: np.ndarray) -> float:
    """Geodesic angle between two 3x3 rotations, degrees."""
    r = np.asarray(a_rotation, float).T @ np.asarray(b_rotation, float)
    # atan2 of the skew and symmetric parts stays accurate near 0 deg, where arccos does not.
    sin = np.linalg.norm([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]]) / 2.0
    cos = (np.trace(r) - 1.0) / 2.0
    return float(np.degrees(np.arctan2(sin, cos)))


def judge(
    initial_world_from_object: np.ndarray,
    final_world_from_object: np.ndarray,
    translation_tol: float = ValidateOptions.translation_tol,
    rotation_tol_deg: float = ValidateOptions.rotation_tol_deg,
) -> tuple[float, float, bool]:
    """Judge whether an object stayed where it started.

    Args:
        initial_world_from_object: The pose the simulation started from (4x4).
        final_world_from_object: The pose at the end (4x4).
        translation_tol: Largest allowed move of the object frame origin, m.
        rotation_tol_deg: Largest allowed geodesic rotation, deg.

    Returns:
        ``(translation_drift_m, rotation_drift_deg, stable)``; stable when both drifts are
        within their tolerances and finite.
    """
    a = np.asarray(initial_world_from_object, float)
    b = np.asarray(final_world_from_object, float)
    translation = float(np.linalg.norm(b[:3, 3] - a[:3, 3]))
    if not (np.all(np.isfinite(a)) and np.all(np.isfinite(b))):
        return float("inf"), float("inf"), False
    rotation = rotation_angle_deg(a[:3, :3], b[:3, :3])
    return (
        translation,
        rotation,
        bool(translation <= translation_tol and rotation <= rotation_tol_deg),
    )


def _fraction_style(fraction: float) -> str:
    return "green" if fraction >= 1.0 else ("yellow" if fraction >= 0.95 else "red")


def render_table(report: StabilityReport) -> Table:
    """A rich table: one row per object, per engine its drifts, time to rest and verdict."""
    engines = list(report.engines.values())
    tol = report.tolerances
    table = Table(
        title="Settle validation",
        caption=(
            f"stable: drift <= {tol['translation'] * 1000:g} mm and <= {tol['rotation_deg']:g} deg; "
            + "; ".join(
                f"{r.engine}: max penetration {r.max_penetration * 1000:.1f} mm, {r.warnings} warnings, "
                f"{r.seconds:.2f} s wall for {r.sim_seconds:g} s"
                for r in engines
            )
        ),
        show_footer=True,
    )
    table.add_column("object", footer="stable")
    for r in engines:
        style = _fraction_style(r.stable_fraction)
        table.add_column(f"{r.engine}\nmove mm", justify="right")
        table.add_column("turn deg", justify="right")
        table.add_column("peak m/s", justify="right")
        table.add_column("rest s", justify="right")
        table.add_column(
            "ok", justify="center", footer=f"[{style}]{r.stable_fraction:.0%}[/{style}]"
        )
    names = [o.name for o in engines[0].objects] if engines else []
    for i, name in enumerate(names):
        cells = [name]
        for r in engines:
            o = r.objects[i]
            rest = "-" if o.time_to_rest is None else f"{o.time_to_rest:.2f}"
            mark = "[green]yes[/green]" if o.stable else "[red]NO[/red]"
            cells += [
                f"{o.translation_drift * 1000:.1f}",
                f"{o.rotation_drift_deg:.1f}",
                f"{o.peak_speed:.3f}",
                rest,
                mark,
            ]
        table.add_row(*cells)
    return table
