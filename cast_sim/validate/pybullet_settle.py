"""Settle an exported scene's URDFs in PyBullet and measure how each object moves."""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from cast_sim.errors import ValidationError
from cast_sim.scene import Scene
from cast_sim.validate.motion import (  # noqa: F401 - FELL_THROUGH: importable from here too
    FELL_THROUGH,
    EngineNotes,
    MotionTracker,
    PoseCallback,
    bounding_radius,
    engine_report,
    left_simulation,
    run_steps,
    step_counts,
)
from cast_sim.validate.report import DEFAULT_OPTIONS, Contact, EngineReport, ValidateOptions

log = logging.getLogger(__name__)

# ----------------------------------------------------------------------------- constants
ENGINE = "pybullet"
"""This engine's name in :data:`cast_sim.validate.report.ENGINES` and in the reports."""
FLOOR = "floor"
"""Name the reports give to the ground plane (and to any body that is not an object)."""
TIMESTEP = 1.0 / 240.0
"""PyBullet's default step, s."""
FLOOR_URDF = "plane.urdf"
"""The ground PyBullet users load (``pybullet_data``'s: a 200 m box whose top is z = 0, with
lateral friction 1): its box-against-hull contacts are what their simulations see, and they
differ from an infinite ``GEOM_PLANE``'s enough to tip a body that rests on one and not the
other."""
FLOOR_FRICTION = 1.0
"""PyBullet multiplies the two frictions of a contact: a floor of 1 makes the object's own
friction coefficient the one that acts against the floor (``plane.urdf``'s own value too)."""


def _rigid(position: np.ndarray, quat_xyzw: np.ndarray) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3] = Rotation.from_quat(quat_xyzw).as_matrix()
    m[:3, 3] = position
    return m


def load_floor(pybullet: Any, cid: int) -> int:
    """The static ground (:data:`FLOOR_URDF`, top at z = 0) of friction
    :data:`FLOOR_FRICTION` and restitution 0; its body id."""
    import pybullet_data

    plane = pybullet.loadURDF(
        str(Path(pybullet_data.getDataPath()) / FLOOR_URDF), useFixedBase=True, physicsClientId=cid
    )
    pybullet.changeDynamics(
        plane, -1, lateralFriction=FLOOR_FRICTION, restitution=0.0, physicsClientId=cid
    )
    return plane


def import_pybullet():
    """Import pybullet without its "build time" banner (printed by its C code on stderr)."""
    import os
    import sys

    if "pybullet" in sys.modules:
        return sys.modules["pybullet"]
    sys.stdout.flush()
    sys.stderr.flush()
    saved = {fd: os.dup(fd) for fd in (1, 2)}
    try:
        with open(os.devnull, "w") as devnull:
            for fd in saved:
                os.dup2(devnull.fileno(), fd)
            import pybullet
    finally:
        for fd, copy in saved.items():
            os.dup2(copy, fd)
            os.close(copy)
    return pybullet


@dataclass(frozen=True)
class _World:
    """The objects loaded in one PyBullet client, in ``scene.objects`` order."""

    pybullet: Any
    cid: int
    plane: int
    names: list[str]
    bodies: list[int]
    com_from_link: list[np.ndarray]
    masses: np.ndarray
    inertia_diag: np.ndarray

    def state(self) -> tuple[dict[str, np.ndarray], list[tuple[np.ndarray, np.ndarray, np.ndarray]]]:
        """Each object's ``world_from_object`` pose, and its (world_from_com, linear, angular)."""
        pybullet, cid = self.pybullet, self.cid
        poses, raw = {}, []
        for name, body, com_link in zip(self.names, self.bodies, self.com_from_link):
            position, quat_xyzw = pybullet.getBasePositionAndOrientation(body, physicsClientId=cid)
            # PyBullet's base pose is the centre-of-mass frame; bring it back to the link frame.
            world_from_com = _rigid(np.asarray(position), np.asarray(quat_xyzw))
            poses[name] = world_from_com @ com_link
            linear, angular = pybullet.getBaseVelocity(body, physicsClientId=cid)
            raw.append((world_from_com, np.asarray(linear), np.asarray(angular)))
        return poses, raw

    def speeds(self) -> tuple[np.ndarray, np.ndarray]:
        """Centre-of-mass speeds and angular speeds of the objects, world frame."""
        pybullet, cid = self.pybullet, self.cid
        # (n, 2, 3): linear then angular velocity of each centre of mass, world frame.
        speeds = np.array([pybullet.getBaseVelocity(b, physicsClientId=cid) for b in self.bodies])
        speeds = np.linalg.norm(speeds.reshape(len(self.bodies), 2, 3), axis=2)
        return speeds[:, 0], speeds[:, 1]


def _urdf_paths(scene_dir: Path, scene: Scene) -> list[Path]:
    """Each object's ``urdf/<name>.urdf``; ValidationError when one is missing."""
    urdfs = [scene_dir / "urdf" / f"{o.name}.urdf" for o in scene.objects]
    missing = [str(u.relative_to(scene_dir)) for u in urdfs if not u.is_file()]
    if missing:
        raise ValidationError(
            f"{scene_dir}: missing URDF file(s) {', '.join(missing)}; export with --format urdf"
        )
    return urdfs


def _load_world(
    pybullet: Any, cid: int, scene: Scene, urdfs: list[Path], poses: dict[str, np.ndarray]
) -> _World:
    """The ground users load (:data:`FLOOR_URDF`) and every object's URDF at its pose in
    ``poses``, under the scene's gravity."""
    pybullet.setGravity(*scene.gravity, physicsClientId=cid)
    pybullet.setTimeStep(TIMESTEP, physicsClientId=cid)
    plane = load_floor(pybullet, cid)
    bodies: list[int] = []
    link_from_com: list[np.ndarray] = []
    for o, urdf in zip(scene.objects, urdfs):
        world_from_object = poses[o.name]
        quat_xyzw = Rotation.from_matrix(
            world_from_object[:3, :3]
        ).as_quat()  # SciPy and PyBullet: xyzw
        try:
            # basePosition/baseOrientation place the URDF link frame (== the object frame).
            body = pybullet.loadURDF(
                str(urdf),
                basePosition=world_from_object[:3, 3].tolist(),
                baseOrientation=quat_xyzw.tolist(),
                flags=pybullet.URDF_USE_INERTIA_FROM_FILE,
                physicsClientId=cid,
            )
        except pybullet.error as e:
            raise ValidationError(f"{urdf}: PyBullet cannot load it ({e})") from None
        pybullet.changeDynamics(
            body, -1, lateralFriction=o.friction, restitution=0.0, physicsClientId=cid
        )
        info = pybullet.getDynamicsInfo(body, -1, physicsClientId=cid)
        link_from_com.append(_rigid(np.asarray(info[3]), np.asarray(info[4])))
        bodies.append(body)
    return _World(
        pybullet=pybullet, cid=cid, plane=plane, names=scene.names, bodies=bodies,
        com_from_link=[np.linalg.inv(m) for m in link_from_com],
        masses=np.array([pybullet.getDynamicsInfo(b, -1, physicsClientId=cid)[0] for b in bodies]),
        inertia_diag=np.array(
            [pybullet.getDynamicsInfo(b, -1, physicsClientId=cid)[2] for b in bodies]
        ),
    )


def _initial_contacts(world: _World, margin: float) -> tuple[Contact, ...]:
    """The body pairs within ``margin`` at t = 0, with the overlap beyond the margin of each."""
    pybullet, cid = world.pybullet, world.cid
    by_id = {world.plane: FLOOR, **{b: n for b, n in zip(world.bodies, world.names)}}
    pybullet.performCollisionDetection(physicsClientId=cid)
    deepest: dict[tuple[str, str], float] = {}
    for point in pybullet.getContactPoints(physicsClientId=cid):
        distance = float(point[8])
        if distance > margin:
            continue
        a, b = sorted((by_id.get(point[1], FLOOR), by_id.get(point[2], FLOOR)))
        # Bullet reports resting shapes ~1 margin deep: only what lies beyond it is overlap.
        depth = max(0.0, -distance - margin)
        deepest[(a, b)] = max(deepest.get((a, b), 0.0), depth)
    return tuple(Contact(a, b, d) for (a, b), d in sorted(deepest.items()))


def _final_energy(
    world: _World, raw: list[tuple[np.ndarray, np.ndarray, np.ndarray]], note: EngineNotes
) -> tuple[np.ndarray, int]:
    """Each object's kinetic energy at the end, J, and how many left the simulation (noted)."""
    kinetic = np.zeros(len(world.names))
    issues = 0
    for i, (world_from_com, v, w_world) in enumerate(raw):
        w_com = world_from_com[:3, :3].T @ w_world  # inertia is diagonal in the COM frame
        kinetic[i] = 0.5 * world.masses[i] * v @ v + 0.5 * w_com @ (world.inertia_diag[i] * w_com)
        message = left_simulation(world.names[i], world_from_com, world_from_com[2, 3])
        if message is not None:
            note(message)
            issues += 1
    return kinetic, issues


def settle_pybullet(
    scene_dir: Path,
    scene: Scene,
    options: ValidateOptions = DEFAULT_OPTIONS,
    on_poses: PoseCallback | None = None,
    start: dict[str, np.ndarray] | None = None,
) -> EngineReport:
    """Load each ``urdf/<name>.urdf`` at its manifest pose on a ground plane and step.

    Runs in its own DIRECT client (no GUI, safe to call repeatedly or in parallel
    processes) with 1/240 s steps for ``options.seconds``.

    Args:
        scene_dir: The exported scene folder.
        scene: The scene loaded from it (poses, frictions, gravity).
        options: Tolerances, duration, rest threshold, logging rate, collision margin.
        on_poses: Called with ``(sim_time, {name: world_from_object})`` every
            ``options.log_every`` simulated seconds (and at t = 0 and at the end).
        start: ``{name: world_from_object}`` to start from instead of the manifest poses (a
            perturbed or repaired scene); the drifts are measured from these poses.

    Returns:
        The PyBullet :class:`EngineReport`.

    Raises:
        ValidationError: A URDF is missing or PyBullet cannot load it.
    """
    t0 = time.perf_counter()
    scene_dir = Path(scene_dir)
    urdfs = _urdf_paths(scene_dir, scene)
    pybullet = import_pybullet()
    cid = pybullet.connect(pybullet.DIRECT)
    note = EngineNotes(ENGINE, log)
    try:
        reference = dict(start) if start is not None else {o.name: o.world_from_object for o in scene.objects}
        world = _load_world(pybullet, cid, scene, urdfs, reference)
        contacts = _initial_contacts(world, options.pybullet_margin)
        steps, log_stride = step_counts(options, TIMESTEP)
        tracker = MotionTracker(
            world.names, [bounding_radius(o.mesh) for o in scene.objects], options.rest_speed
        )

        def advance(step: int) -> float:
            pybullet.stepSimulation(physicsClientId=cid)
            return step * TIMESTEP

        run_steps(steps, log_stride, tracker, advance, world.speeds,
                  lambda: world.state()[0], on_poses)
        final, raw = world.state()
        kinetic, issues = _final_energy(world, raw, note)
    finally:
        pybullet.disconnect(physicsClientId=cid)

    objects = tracker.results(
        reference,
        final,
        kinetic,
        options.translation_tol,
        options.rotation_tol_deg,
    )
    return engine_report(
        ENGINE, objects=objects, contacts=contacts, warnings=issues,
        seconds=time.perf_counter() - t0, sim_seconds=steps * TIMESTEP, final=final, options=options,
        notes=note.notes,
    )
