"""Settle an exported scene's ``scene.xml`` in MuJoCo and measure how each object moves."""

from __future__ import annotations

import logging
import time
from pathlib import Path

import mujoco
import numpy as np

from cast_sim.errors import ValidationError
from cast_sim.export.mjcf import quat_wxyz
from cast_sim.scene import Scene
from cast_sim.validate.motion import (
    EngineNotes,
    MotionTracker,
    PoseCallback,
    bounding_radius,
    engine_report,
    note_start_offsets,
    run_steps,
    step_counts,
)
from cast_sim.validate.report import DEFAULT_OPTIONS, Contact, EngineReport, ValidateOptions

log = logging.getLogger(__name__)

# ----------------------------------------------------------------------------- constants
ENGINE = "mujoco"
"""This engine's name in :data:`cast_sim.validate.report.ENGINES` and in the reports."""
FLOOR = "floor"
"""Name the reports give to every body fixed to the world (the floor plane, a fixed table)."""
KEYFRAME = "initial"
"""The ``scene.xml`` keyframe holding the objects' ``scene.json`` poses."""


def _load_model(scene_dir: Path, scene: Scene) -> mujoco.MjModel:
    xml = scene_dir / scene.files.get("mjcf", "scene.xml")
    if not xml.is_file():
        raise ValidationError(f"{xml}: no MJCF here; export the scene first (cast-sim export)")
    try:
        return mujoco.MjModel.from_xml_path(str(xml))
    except ValueError as e:
        raise ValidationError(f"{xml}: MuJoCo cannot load it ({e})") from None


def _object_body_ids(model: mujoco.MjModel, scene_dir: Path, names: list[str]) -> list[int]:
    """The body id of each object; ValidationError naming the bodies when one is missing."""
    body_names = {model.body(i).name for i in range(model.nbody)}
    missing = [n for n in names if n not in body_names]
    if missing:
        raise ValidationError(
            f"{scene_dir / 'scene.xml'}: no body for object(s) {', '.join(missing)}; bodies are: "
            f"{', '.join(sorted(body_names - {'world'})) or '(none)'}"
        )
    return [model.body(n).id for n in names]


def _reset(model: mujoco.MjModel, data: mujoco.MjData, note: EngineNotes) -> None:
    """Reset to keyframe :data:`KEYFRAME` (else, noted, to the default poses) and forward."""
    key_names = [model.key(i).name for i in range(model.nkey)]
    if KEYFRAME in key_names:
        mujoco.mj_resetDataKeyframe(model, data, model.key(KEYFRAME).id)
    else:
        note(
            f"scene.xml has no keyframe {KEYFRAME!r} (keyframes: {', '.join(key_names) or 'none'}); "
            "started from the bodies' default poses"
        )
        mujoco.mj_resetData(model, data)
    mujoco.mj_forward(model, data)


def _place(
    model: mujoco.MjModel, data: mujoco.MjData, body_ids: list[int], poses: list[np.ndarray]
) -> None:
    """Set each body's free joint to its ``world_from_object`` pose, at rest, and forward."""
    for body_id, world_from_object in zip(body_ids, poses):
        adr = int(model.jnt_qposadr[model.body_jntadr[body_id]])
        data.qpos[adr:adr + 3] = world_from_object[:3, 3]
        data.qpos[adr + 3:adr + 7] = quat_wxyz(world_from_object[:3, :3])
        vadr = int(model.jnt_dofadr[model.body_jntadr[body_id]])
        data.qvel[vadr:vadr + 6] = 0.0
    mujoco.mj_forward(model, data)


def _count_warnings(data: mujoco.MjData, note: EngineNotes) -> int:
    """How many MuJoCo warnings the run raised (each kind noted once with its count)."""
    warnings = 0
    for k in range(int(mujoco.mjtWarning.mjNWARNING)):
        count = int(data.warning[k].number)
        if count:
            note(f"{mujoco.mjtWarning(k).name} raised {count} time(s)")
            warnings += count
    return warnings


def _body_name(model: mujoco.MjModel, geom_id: int) -> str:
    body = int(model.geom_bodyid[geom_id])
    if body == 0:
        # Anything fixed to the world (the floor plane, a fixed table) counts as the floor.
        return FLOOR
    return model.body(body).name


def initial_contacts(model: mujoco.MjModel, data: mujoco.MjData) -> tuple[Contact, ...]:
    """The body pairs in contact after ``mj_forward``, with the deepest overlap of each pair."""
    deepest: dict[tuple[str, str], float] = {}
    for k in range(data.ncon):
        c = data.contact[k]
        a, b = sorted((_body_name(model, c.geom1), _body_name(model, c.geom2)))
        depth = max(0.0, -float(c.dist))
        deepest[(a, b)] = max(deepest.get((a, b), 0.0), depth)
    return tuple(Contact(a, b, d) for (a, b), d in sorted(deepest.items()))


def _world_from_body(data: mujoco.MjData, body_id: int) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3] = data.xmat[body_id].reshape(3, 3)
    m[:3, 3] = data.xpos[body_id]
    return m


def kinetic_energy(model: mujoco.MjModel, data: mujoco.MjData, body_id: int) -> float:
    """Translational plus rotational kinetic energy of one body, J."""
    velocity = np.zeros(6)
    # Local (inertial-frame) velocity at the centre of mass, so the diagonal body_inertia applies.
    mujoco.mj_objectVelocity(model, data, mujoco.mjtObj.mjOBJ_BODY, body_id, velocity, 1)
    w, v = velocity[:3], velocity[3:]
    return float(
        0.5 * model.body_mass[body_id] * v @ v + 0.5 * w @ (model.body_inertia[body_id] * w)
    )


def settle_mujoco(
    scene_dir: Path,
    scene: Scene,
    options: ValidateOptions = DEFAULT_OPTIONS,
    on_poses: PoseCallback | None = None,
    start: dict[str, np.ndarray] | None = None,
) -> EngineReport:
    """Load ``scene.xml``, reset to keyframe ``initial`` and step for ``options.seconds``.

    Args:
        scene_dir: The exported scene folder.
        scene: The scene loaded from it (its ``world_from_object`` poses are the reference).
        options: Tolerances, duration, rest threshold and logging rate.
        on_poses: Called with ``(sim_time, {name: world_from_object})`` every
            ``options.log_every`` simulated seconds (and at t = 0 and at the end).
        start: ``{name: world_from_object}`` to start from instead of the keyframe (a
            perturbed or repaired scene); the drifts are measured from these poses.

    Returns:
        The MuJoCo :class:`EngineReport`.

    Raises:
        ValidationError: ``scene.xml`` is missing or does not load, or lacks an object's body.
    """
    t0 = time.perf_counter()
    scene_dir = Path(scene_dir)
    model = _load_model(scene_dir, scene)
    data = mujoco.MjData(model)
    names = scene.names
    body_ids = _object_body_ids(model, scene_dir, names)
    note = EngineNotes(ENGINE, log)
    _reset(model, data, note)
    if start is not None:
        _place(model, data, body_ids, [start[n] for n in names])
    contacts = initial_contacts(model, data)

    def poses() -> dict[str, np.ndarray]:
        return {n: _world_from_body(data, b) for n, b in zip(names, body_ids)}

    reference = dict(start) if start is not None else {o.name: o.world_from_object for o in scene.objects}
    note_start_offsets(poses(), reference, note)

    dt = float(model.opt.timestep)
    steps, log_stride = step_counts(options, dt)
    radii = [bounding_radius(o.mesh) for o in scene.objects]
    tracker = MotionTracker(names, radii, options.rest_speed)
    velocities = np.zeros((len(names), 6))  # rotation:translation per body

    def advance(_step: int) -> float:
        mujoco.mj_step(model, data)
        return float(data.time)

    def measure() -> tuple[np.ndarray, np.ndarray]:
        for i, bid in enumerate(body_ids):
            # mjOBJ_BODY: velocity of the centre of mass (xipos), rotation part first.
            mujoco.mj_objectVelocity(model, data, mujoco.mjtObj.mjOBJ_BODY, bid, velocities[i], 0)
        return np.linalg.norm(velocities[:, 3:], axis=1), np.linalg.norm(velocities[:, :3], axis=1)

    run_steps(steps, log_stride, tracker, advance, measure, poses, on_poses)
    kinetic = np.array([kinetic_energy(model, data, bid) for bid in body_ids])
    final = poses()
    objects = tracker.results(
        reference, final, kinetic, options.translation_tol, options.rotation_tol_deg
    )
    warnings = _count_warnings(data, note)
    return engine_report(
        ENGINE, objects=objects, contacts=contacts, warnings=warnings,
        seconds=time.perf_counter() - t0, sim_seconds=steps * dt, final=final, options=options,
        notes=note.notes,
    )
