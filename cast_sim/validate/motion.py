"""What the engines' settle runs share: the stepping loop, motion bookkeeping (peak speed,
time to rest, drifts), the notes of a run and the report builder.

Each engine (:mod:`.mujoco_settle`, :mod:`.pybullet_settle`, :mod:`.drake_settle`) loads the
scene its own way and supplies three callables to :func:`run_steps`: advance one step, the
objects' speeds, their poses. The loop itself, and so the step count, the logging rate and
the rest bookkeeping, is the same for every engine.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence

import numpy as np
import trimesh

from cast_sim.validate.report import Contact, EngineReport, ObjectStability, ValidateOptions, judge

PoseCallback = Callable[[float, dict[str, np.ndarray]], None]
"""Called with ``(sim_time_s, {name: world_from_object})`` at the logging rate."""

# ----------------------------------------------------------------------------- constants
FELL_THROUGH = 0.05
"""An object whose centre of mass ends this far below the floor fell through it, m."""
START_OFFSET = 1e-3
"""A body that starts farther than this from its ``scene.json`` pose gets a note, m."""


class EngineNotes:
    """The notes of one settle run: each is logged as a warning and kept for the report.

    Args:
        engine: The engine's name, prefixed to every note (``mujoco: ...``).
        logger: The engine module's logger.
    """

    def __init__(self, engine: str, logger: logging.Logger) -> None:
        self.engine = engine
        self.logger = logger
        self.notes: list[str] = []

    def __call__(self, message: str) -> None:
        self.logger.warning("%s: %s", self.engine, message)
        self.notes.append(f"{self.engine}: {message}")


def note_start_offsets(
    poses: dict[str, np.ndarray], reference: dict[str, np.ndarray], note: Callable[[str], None]
) -> None:
    """Note every body that starts more than :data:`START_OFFSET` from its reference pose."""
    for name, world_from_body in poses.items():
        offset = float(np.linalg.norm(world_from_body[:3, 3] - reference[name][:3, 3]))
        if offset > START_OFFSET:
            note(f"{name} starts {offset * 1000:.1f} mm from its scene.json pose")


def left_simulation(name: str, world_from_body: np.ndarray, com_z: float) -> str | None:
    """Why ``name`` left the simulation (a non-finite pose, or its centre of mass at height
    ``com_z`` fell through the floor), or None while it is still in it."""
    if not np.all(np.isfinite(world_from_body)) or com_z < -FELL_THROUGH:
        return f"{name} left the simulation (centre of mass at z = {com_z:.3f} m)"
    return None


def step_counts(options: ValidateOptions, timestep: float) -> tuple[int, int]:
    """Steps of ``timestep`` s in ``options.seconds``, and steps between two logged poses."""
    return max(1, round(options.seconds / timestep)), max(1, round(options.log_every / timestep))


def run_steps(
    steps: int,
    log_stride: int,
    tracker: MotionTracker,
    advance: Callable[[int], float],
    speeds: Callable[[], tuple[np.ndarray, np.ndarray]],
    poses: Callable[[], dict[str, np.ndarray]],
    on_poses: PoseCallback | None,
) -> None:
    """Step ``steps`` times, tracking every object's motion and logging poses.

    Args:
        steps: How many steps.
        log_stride: Poses go to ``on_poses`` every this many steps (and at t = 0 and at the end).
        tracker: Records the speeds after every step.
        advance: Advances the engine by step ``k`` (1-based); returns the simulated time, s.
        speeds: The objects' centre-of-mass speeds (m/s) and angular speeds (rad/s) now.
        poses: The objects' ``world_from_object`` poses now.
        on_poses: Called with ``(sim_time, poses)``; None logs nothing.
    """
    if on_poses is not None:
        on_poses(0.0, poses())
    for step in range(1, steps + 1):
        sim_time = advance(step)
        tracker.update(sim_time, *speeds())
        if on_poses is not None and (step % log_stride == 0 or step == steps):
            on_poses(sim_time, poses())


def bounding_radius(mesh: trimesh.Trimesh) -> float:
    """Half the diagonal of the mesh's bounding box, m (how far a point can be from its centre)."""
    return float(np.linalg.norm(mesh.extents) / 2.0)


class MotionTracker:
    """Accumulates, step by step, how fast each object moves.

    Args:
        names: Object names, in the order the speed arrays are given.
        radii: Each object's bounding radius, m (turns angular speed into a point speed).
        rest_speed: Below this linear and point speed an object is at rest, m/s.
    """

    def __init__(self, names: Sequence[str], radii: Sequence[float], rest_speed: float) -> None:
        self.names = list(names)
        self.radii = np.asarray(radii, float)
        self.rest_speed = float(rest_speed)
        n = len(self.names)
        self.peak_speed = np.zeros(n)
        # Time since which each object has been at rest without interruption; NaN while moving.
        self.rest_since = np.zeros(n)

    def update(self, sim_time: float, linear_speed: np.ndarray, angular_speed: np.ndarray) -> None:
        """Record one step: centre-of-mass speeds (m/s) and angular speeds (rad/s)."""
        linear = np.asarray(linear_speed, float)
        angular = np.asarray(angular_speed, float)
        # NaN speeds (a blown-up state) must count as moving, hence the negated comparison.
        moving = ~((linear <= self.rest_speed) & (angular * self.radii <= self.rest_speed))
        self.peak_speed = np.fmax(self.peak_speed, np.where(np.isfinite(linear), linear, np.inf))
        self.rest_since[moving] = np.nan
        just_stopped = ~moving & np.isnan(self.rest_since)
        self.rest_since[just_stopped] = sim_time

    def results(
        self,
        initial_world_from_object: dict[str, np.ndarray],
        final_world_from_object: dict[str, np.ndarray],
        final_kinetic_energy: np.ndarray,
        translation_tol: float,
        rotation_tol_deg: float,
    ) -> tuple[ObjectStability, ...]:
        """The per-object verdicts at the end of the run."""
        out = []
        for i, name in enumerate(self.names):
            translation, rotation, stable = judge(
                initial_world_from_object[name],
                final_world_from_object[name],
                translation_tol,
                rotation_tol_deg,
            )
            rest = self.rest_since[i]
            out.append(
                ObjectStability(
                    name=name,
                    translation_drift=translation,
                    rotation_drift_deg=rotation,
                    peak_speed=float(self.peak_speed[i]),
                    time_to_rest=None if np.isnan(rest) else float(rest),
                    final_kinetic_energy=float(final_kinetic_energy[i]),
                    stable=stable,
                )
            )
        return tuple(out)


def stable_fraction(objects: Sequence[ObjectStability]) -> float:
    """Fraction of stable objects; an empty scene is trivially stable."""
    return 1.0 if not objects else sum(o.stable for o in objects) / len(objects)


def engine_report(
    engine: str, *, objects: Sequence[ObjectStability], contacts: Sequence[Contact], warnings: int,
    seconds: float, sim_seconds: float, final: dict[str, np.ndarray], options: ValidateOptions,
    notes: Sequence[str],
) -> EngineReport:
    """The report of one finished settle run, the same for every engine."""
    return EngineReport(
        engine=engine,
        stable_fraction=stable_fraction(objects),
        max_penetration=max((c.penetration for c in contacts), default=0.0),
        contacts=tuple(contacts),
        warnings=warnings,
        seconds=seconds,
        sim_seconds=sim_seconds,
        objects=tuple(objects),
        final_world_from_object=final,
        translation_tol=options.translation_tol,
        rotation_tol_deg=options.rotation_tol_deg,
        notes=tuple(notes),
    )
