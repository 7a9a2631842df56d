"""Settle an exported scene's ``scene.sdf`` in Drake and measure how each object moves.

Drake is optional (``pip install 'cast-sim[drake]'``): it is imported only when this
engine runs. The plant is discrete (:data:`TIMESTEP`) and solved by Drake's convex SAP
solver in its ``sap`` approximation, whose linear (relaxation-time) contact dissipation
brings an object that lands or topples to rest: with the ``lagged`` or ``similar``
approximations (Hunt-Crossley dissipation) a box dropped 10 cm still chattered a tenth
of a millimetre above the floor after 1 s; with ``sap`` it rests after 0.4 s.

Contact model: hydroelastic with point-contact fallback, as ``scene.sdf`` declares it
(a compliant floor slab, rigid convex parts). Each part rests on the floor on a pressure
patch; with point contact alone a part touches the floor at one point (its deepest) and
a flat-bottomed object hops between its corners: the example's cones, bottle and bowl
never came to rest (they buzzed at up to 9 mm/s). Object on object (rigid on rigid) is
point contact between the convex parts, exact (GJK/EPA) and cheap; compliant objects
would need a tetrahedral mesh and a modulus per part.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np

from cast_sim.errors import ValidationError
from cast_sim.scene import Scene
from cast_sim.validate.motion import (  # noqa: F401 - FELL_THROUGH, START_OFFSET: importable here
    FELL_THROUGH,
    START_OFFSET,
    EngineNotes,
    MotionTracker,
    PoseCallback,
    bounding_radius,
    engine_report,
    left_simulation,
    note_start_offsets,
    run_steps,
    step_counts,
)
from cast_sim.validate.report import DEFAULT_OPTIONS, Contact, EngineReport, ValidateOptions

log = logging.getLogger(__name__)

# ----------------------------------------------------------------------------- constants
ENGINE = "drake"
"""This engine's name in :data:`cast_sim.validate.report.ENGINES` and in the reports."""
FLOOR = "floor"
"""Name the reports give to every body that is not an object (the ``support_plane`` slab)."""
TIMESTEP = 0.002
"""Discrete time step of the plant, s: MuJoCo's. 1 ms costs twice as much and damps no
better (the dropped box of the tests was still moving after 1 s)."""
CONTACT_MODEL = "hydroelastic_with_fallback"
"""Drake contact model (see the module docstring)."""
CONTACT_APPROXIMATION = "sap"
"""Drake's discrete contact approximation (see the module docstring)."""
CONTACT_DISTANCE = 1e-4
"""Bodies closer than this at t = 0 are touching (Drake's distances are exact: no margin), m."""
INSTALL_HINT = "pip install 'cast-sim[drake]'"
"""How to install the optional engine."""
_IGNORED_PARSER_WARNINGS = ("Ignoring unsupported SDFormat element in world: gravity",)
"""Drake parser warnings about what ``scene.sdf`` holds for other readers (not logged)."""


def import_drake() -> SimpleNamespace:
    """The pydrake names this engine uses.

    Raises:
        ValidationError: Drake is not installed (the message says how to install it).
    """
    try:
        from pydrake.multibody.parsing import Parser
        from pydrake.multibody.plant import AddMultibodyPlant, MultibodyPlantConfig
        from pydrake.systems.analysis import Simulator
        from pydrake.systems.framework import DiagramBuilder
    except ImportError as e:
        raise ValidationError(
            f"the drake engine needs Drake, which is not installed ({e}); {INSTALL_HINT}"
        ) from None
    return SimpleNamespace(
        AddMultibodyPlant=AddMultibodyPlant,
        DiagramBuilder=DiagramBuilder,
        MultibodyPlantConfig=MultibodyPlantConfig,
        Parser=Parser,
        Simulator=Simulator,
    )


class _DropParserWarnings(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        message = record.getMessage()
        return not any(text in message for text in _IGNORED_PARSER_WARNINGS)


def _add_models(drake: SimpleNamespace, plant: Any, scene_dir: Path, scene: Scene) -> str:
    """Parse the scene's SDF into ``plant``; returns what was parsed (for messages).

    ``scene.sdf`` (or the file ``scene.files["sdf"]`` names) when the folder has one; a
    folder exported without the sdf format gets the document :mod:`cast_sim.export.sdf`
    writes, built from ``scene.json`` in memory with absolute mesh paths.
    """
    from cast_sim.export.sdf import SDF_FILE, sdf_text

    listed = scene.files.get("sdf")
    path = scene_dir / (listed or SDF_FILE)
    parser = drake.Parser(plant)
    drake_log = logging.getLogger("drake")
    quiet = _DropParserWarnings()
    drake_log.addFilter(quiet)
    try:
        if path.is_file():
            parser.AddModels(str(path))
            return str(path)
        if listed:
            raise ValidationError(
                f"{path}: scene.json lists this SDF but it is missing; re-export the scene"
            )
        log.info("%s: no %s; settling the SDF built from scene.json", scene_dir, SDF_FILE)
        parser.AddModelsFromString(sdf_text(scene, mesh_dir=scene_dir), "sdf")
        return f"the SDF built from {scene_dir / 'scene.json'}"
    except RuntimeError as e:
        raise ValidationError(f"{path}: Drake cannot load it ({e})") from None
    finally:
        drake_log.removeFilter(quiet)


def _object_bodies(plant: Any, scene_dir: Path, names: list[str], source: str) -> list[Any]:
    """The free body of each object: model instance ``<name>``, body ``<name>``."""
    bodies, missing = [], []
    for name in names:
        if plant.HasModelInstanceNamed(name):
            instance = plant.GetModelInstanceByName(name)
            if plant.HasBodyNamed(name, instance):
                bodies.append(plant.GetBodyByName(name, instance))
                continue
        missing.append(name)
    if missing:
        found = sorted(
            plant.GetModelInstanceName(plant.get_body(i).model_instance()) + "::"
            + plant.get_body(i).name()
            for i in plant.GetFloatingBaseBodies()
        )
        raise ValidationError(
            f"{source}: no model and body for object(s) {', '.join(missing)}; free bodies are: "
            f"{', '.join(found) or '(none)'}"
        )
    return bodies


def _build(drake: SimpleNamespace, scene_dir: Path, scene: Scene) -> tuple[Any, Any, Any, str]:
    """The diagram builder, the finalised plant holding the scene, its scene graph, and what
    was parsed (for messages)."""
    builder = drake.DiagramBuilder()
    plant, scene_graph = drake.AddMultibodyPlant(
        drake.MultibodyPlantConfig(
            time_step=TIMESTEP,
            contact_model=CONTACT_MODEL,
            discrete_contact_approximation=CONTACT_APPROXIMATION,
        ),
        builder,
    )
    source = _add_models(drake, plant, scene_dir, scene)
    # Drake ignores SDFormat's world <gravity>: the plant takes the scene's.
    plant.mutable_gravity_field().set_gravity_vector(np.asarray(scene.gravity, float))
    try:
        plant.Finalize()
    except RuntimeError as e:
        raise ValidationError(f"{source}: Drake cannot build the plant ({e})") from None
    return builder, plant, scene_graph, source


def _final_energy(
    context: Any, bodies: list[Any], names: list[str], final: dict[str, np.ndarray],
    note: EngineNotes,
) -> tuple[np.ndarray, int]:
    """Each object's kinetic energy at the end, J, and how many left the simulation (noted)."""
    kinetic = np.zeros(len(names))
    issues = 0
    for i, body in enumerate(bodies):
        world_from_body = body.EvalPoseInWorld(context)
        # Spatial inertia about the body origin, in world axes, against the body's spatial
        # velocity (rotational part first, like Drake's 6-vectors): 1/2 V.M.V.
        inertia = body.CalcSpatialInertiaInBodyFrame(context).ReExpress(
            world_from_body.rotation()
        )
        velocity = body.EvalSpatialVelocityInWorld(context).get_coeffs()
        kinetic[i] = 0.5 * velocity @ inertia.CopyToFullMatrix6() @ velocity
        z = float((world_from_body @ body.CalcCenterOfMassInBodyFrame(context))[2])
        message = left_simulation(names[i], final[names[i]], z)
        if message is not None:
            note(message)
            issues += 1
    return kinetic, issues


def _initial_contacts(
    query: Any, plant: Any, body_names: dict[Any, str]
) -> tuple[Contact, ...]:
    """The body pairs within :data:`CONTACT_DISTANCE` at t = 0, with their deepest overlap."""
    inspector = query.inspector()

    def name(geometry_id: Any) -> str:
        body = plant.GetBodyFromFrameId(inspector.GetFrameId(geometry_id))
        return body_names.get(body.index(), FLOOR)

    pairs: list[tuple[Any, Any, float]]
    try:
        pairs = [
            (p.id_A, p.id_B, max(0.0, -float(p.distance)))
            for p in query.ComputeSignedDistancePairwiseClosestPoints(CONTACT_DISTANCE)
        ]
    except RuntimeError:
        # Signed distance is not defined for every shape pair (a non-convex mesh of a
        # hand-edited SDF, say): the penetration query covers every pair, overlap only.
        pairs = [(p.id_A, p.id_B, float(p.depth)) for p in query.ComputePointPairPenetration()]
    deepest: dict[tuple[str, str], float] = {}
    for id_a, id_b, depth in pairs:
        a, b = sorted((name(id_a), name(id_b)))
        if a != b:
            deepest[(a, b)] = max(deepest.get((a, b), 0.0), depth)
    return tuple(Contact(a, b, d) for (a, b), d in sorted(deepest.items()))


def settle_drake(
    scene_dir: Path,
    scene: Scene,
    options: ValidateOptions = DEFAULT_OPTIONS,
    on_poses: PoseCallback | None = None,
) -> EngineReport:
    """Load ``scene.sdf`` into a discrete Drake ``MultibodyPlant`` and step it.

    Steps :data:`TIMESTEP` for ``options.seconds`` from the SDF's poses, under the
    scene's gravity, and judges each object with :func:`cast_sim.validate.report.judge`
    against its ``scene.json`` pose, like the other engines.

    Args:
        scene_dir: The exported scene folder.
        scene: The scene loaded from it (its ``world_from_object`` poses are the reference).
        options: Tolerances, duration, rest threshold and logging rate.
        on_poses: Called with ``(sim_time, {name: world_from_object})`` every
            ``options.log_every`` simulated seconds (and at t = 0 and at the end).

    Returns:
        The Drake :class:`EngineReport`; ``warnings`` counts the objects that left the
        simulation (non-finite state or fell through the floor).

    Raises:
        ValidationError: Drake is not installed, the SDF does not load or lacks an
            object's body, or the simulation fails.
    """
    start = time.perf_counter()
    scene_dir = Path(scene_dir)
    drake = import_drake()
    names = scene.names
    builder, plant, scene_graph, source = _build(drake, scene_dir, scene)
    bodies = _object_bodies(plant, scene_dir, names, source)
    simulator = drake.Simulator(builder.Build())
    root = simulator.get_mutable_context()
    context = plant.GetMyContextFromRoot(root)
    query = scene_graph.get_query_output_port().Eval(scene_graph.GetMyContextFromRoot(root))
    contacts = _initial_contacts(query, plant, {b.index(): n for b, n in zip(bodies, names)})
    note = EngineNotes(ENGINE, log)

    def poses() -> dict[str, np.ndarray]:
        return {n: b.EvalPoseInWorld(context).GetAsMatrix4() for n, b in zip(names, bodies)}

    reference = {o.name: o.world_from_object for o in scene.objects}
    note_start_offsets(poses(), reference, note)

    def speeds() -> tuple[np.ndarray, np.ndarray]:
        linear = [b.CalcCenterOfMassTranslationalVelocityInWorld(context) for b in bodies]
        angular = [b.EvalSpatialVelocityInWorld(context).rotational() for b in bodies]
        return np.linalg.norm(linear, axis=1), np.linalg.norm(angular, axis=1)

    def advance(step: int) -> float:
        try:
            simulator.AdvanceTo(step * TIMESTEP)
        except RuntimeError as e:
            raise ValidationError(
                f"{source}: the Drake simulation failed at t = {(step - 1) * TIMESTEP:.3f} s ({e})"
            ) from None
        return step * TIMESTEP

    steps, log_stride = step_counts(options, TIMESTEP)
    tracker = MotionTracker(
        names, [bounding_radius(o.mesh) for o in scene.objects], options.rest_speed
    )
    simulator.Initialize()
    run_steps(steps, log_stride, tracker, advance, speeds, poses, on_poses)
    final = poses()
    kinetic, issues = _final_energy(context, bodies, names, final, note)
    objects = tracker.results(
        reference, final, kinetic, options.translation_tol, options.rotation_tol_deg
    )
    return engine_report(
        ENGINE, objects=objects, contacts=contacts, warnings=issues,
        seconds=time.perf_counter() - start, sim_seconds=steps * TIMESTEP, final=final, options=options,
        notes=note.notes,
    )
