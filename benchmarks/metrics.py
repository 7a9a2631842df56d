"""Fidelity and physics metrics of an exported scene against the ground truth.

Everything here is independent of cast-sim's validator: the exported files
(``scene.json``, ``scene.xml``, ``urdf/*.urdf``) are loaded and settled by short
MuJoCo and PyBullet loops of our own. Only the stability verdict itself is shared
(:func:`cast_sim.validate.report.judge`) so the benchmark and cast-sim's report agree
on what "stable" means.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import mujoco
import numpy as np
import trimesh
from scipy.optimize import linear_sum_assignment
from scipy.spatial import cKDTree

from benchmarks.scenes import GTScene
from cast_sim.validate.report import judge


@dataclass(frozen=True)
class MetricOptions:
    """Thresholds and sample counts of the metrics."""

    fscore_threshold: float = 0.01
    """Distance under which a surface point counts as matched, metres."""
    samples_per_object: int = 3000
    """Surface points sampled per mesh for Chamfer and F-score."""
    mask_iou_found: float = 0.5
    """Mask IoU above which a matched object counts as found."""
    settle_seconds: float = 2.0
    """Simulated time of the drift test, seconds."""
    translation_tol: float = 0.01
    """Stable when the object moved less than this, metres."""
    rotation_tol_deg: float = 5.0
    """Stable when the object turned less than this, degrees."""
    seed: int = 0
    """Seed of the surface sampling."""
    bad_object_chamfer: float = 0.015
    """An object whose Chamfer exceeds this is counted as badly reconstructed, metres."""
    inversion_margin: float = 0.005
    """A supporter's base must lie this far above its child's base to count as placed above it, metres."""
    base_percentile: float = 2.0
    """Percentile of the world z of a mesh's surface samples taken as its base (a stray
    sliver of vertices below the object does not move it)."""
    protocol_seeds: int = 3
    """Perturbed settles per engine for the field's stability protocols (:func:`protocols`)."""
    perturb_xy: float = 1e-3
    """Each object's start is shifted by up to this in x and in y (uniform), metres."""
    perturb_lift: float = 1e-3
    """... lifted by up to this (uniform), metres ..."""
    perturb_yaw_deg: float = 1.0
    """... and turned about the vertical by up to this (uniform), degrees."""


# ------------------------------------------------------------------------- geometry


def sample_surface(mesh: trimesh.Trimesh, count: int, seed: int = 0) -> np.ndarray:
    """``count`` points uniformly on the surface (area-weighted, seeded)."""
    points, _ = trimesh.sample.sample_surface(mesh, count, seed=seed)
    return np.asarray(points, float)


def chamfer_fscore(a: np.ndarray, b: np.ndarray, threshold: float = 0.01) -> tuple[float, float]:
    """Chamfer distance (mean of the two directed mean distances) and F-score.

    Args:
        a: N x 3 points (e.g. the prediction).
        b: M x 3 points (e.g. the ground truth).
        threshold: F-score distance threshold, metres.

    Returns:
        ``(chamfer_m, fscore)``; F-score is the harmonic mean of the fraction of ``a``
        within ``threshold`` of ``b`` (precision) and of ``b`` within it of ``a`` (recall).
    """
    if len(a) == 0 or len(b) == 0:
        return float("inf"), 0.0
    d_ab, _ = cKDTree(b).query(a)
    d_ba, _ = cKDTree(a).query(b)
    chamfer = 0.5 * (float(d_ab.mean()) + float(d_ba.mean()))
    precision, recall = float((d_ab < threshold).mean()), float((d_ba < threshold).mean())
    f = 0.0 if precision + recall == 0 else 2 * precision * recall / (precision + recall)
    return chamfer, f


def box_iou(a_min: np.ndarray, a_max: np.ndarray, b_min: np.ndarray, b_max: np.ndarray) -> float:
    """IoU of two axis-aligned 3D boxes given by their corners."""
    lo, hi = np.maximum(a_min, b_min), np.minimum(a_max, b_max)
    inter = float(np.prod(np.clip(hi - lo, 0, None)))
    va, vb = float(np.prod(np.asarray(a_max) - a_min)), float(np.prod(np.asarray(b_max) - b_min))
    union = va + vb - inter
    return inter / union if union > 0 else 0.0


def match_masks(gt: np.ndarray, pred: np.ndarray) -> list[tuple[int, int, float]]:
    """Hungarian matching of instance masks by IoU.

    Returns:
        ``(gt_id, pred_id, iou)`` for every matched pair with IoU > 0.
    """
    gt_ids = [int(i) for i in np.unique(gt) if i]
    pred_ids = [int(i) for i in np.unique(pred) if i]
    if not gt_ids or not pred_ids:
        return []
    iou = np.zeros((len(gt_ids), len(pred_ids)))
    for r, g in enumerate(gt_ids):
        gm = gt == g
        for c, p in enumerate(pred_ids):
            pm = pred == p
            union = np.count_nonzero(gm | pm)
            iou[r, c] = np.count_nonzero(gm & pm) / union if union else 0.0
    rows, cols = linear_sum_assignment(-iou)
    return [(gt_ids[r], pred_ids[c], float(iou[r, c])) for r, c in zip(rows, cols) if iou[r, c] > 0]


def base_height(points_world: np.ndarray, percentile: float = 2.0) -> float:
    """Height of an object's base: a low percentile of the world z of its surface samples."""
    return float(np.percentile(points_world[:, 2], percentile))


def inverted_supports(relations: tuple[dict[str, str], ...] | list[dict[str, str]],
                      gt_world: dict[str, np.ndarray], pred_world: dict[str, np.ndarray],
                      options: MetricOptions = MetricOptions()) -> list[dict[str, Any]]:
    """The ground-truth supports that the prediction turns upside down.

    A support relation of the ground truth (``kind`` ``support``, the child resting on its
    parent's top or inner floor, ``detail`` ``stack`` or ``contained``; a lean is not a
    vertical order) is inverted when the predicted parent's base lies more than
    ``options.inversion_margin`` above the predicted child's base: the supporter ended up
    above what it holds. Bases are :func:`base_height` of the surface samples in the
    ground-truth world (z up). Only pairs whose two objects were both predicted, and whose
    ground-truth child base is above the parent's, are judged.

    Args:
        relations: The ground truth's relations.
        gt_world: ``{name: surface samples (N x 3, world)}`` of the ground-truth objects.
        pred_world: ``{gt name: surface samples}`` of the predicted object matched to each.
        options: The margin and base percentile.

    Returns:
        One ``{"parent", "child", "parent_base", "child_base"}`` (predicted bases, metres)
        per inverted pair.
    """
    out = []
    for r in relations:
        if r.get("kind") != "support" or r.get("detail") not in ("stack", "contained"):
            continue
        parent, child = r["parent"], r["child"]
        if parent not in pred_world or child not in pred_world or parent not in gt_world or child not in gt_world:
            continue
        if base_height(gt_world[child], options.base_percentile) <= base_height(gt_world[parent], options.base_percentile):
            continue
        p, c = (base_height(pred_world[k], options.base_percentile) for k in (parent, child))
        if p - c > options.inversion_margin:
            out.append({"parent": parent, "child": child, "parent_base": p, "child_base": c})
    return out


# ------------------------------------------------------------------------- exported files


@dataclass(frozen=True)
class ExportedObject:
    name: str
    mask_id: int
    mesh: trimesh.Trimesh  # object frame
    world_from_object: np.ndarray


def read_export(out_dir: str | Path, poses: dict[str, np.ndarray] | None = None
                ) -> tuple[np.ndarray, list[ExportedObject], np.ndarray | None]:
    """``(world_from_camera, objects, masks)`` from an exported folder's own files
    (``poses`` overrides the exported poses of the objects it names)."""
    root = Path(out_dir)
    manifest = json.loads((root / "scene.json").read_text())
    world_from_camera = np.asarray(manifest["camera"]["world_from_camera"], float)
    objects = []
    for o in manifest["objects"]:
        mesh = trimesh.load(root / o["mesh"], force="mesh", process=False)
        pose = (poses or {}).get(o["name"], o["world_from_object"])
        objects.append(ExportedObject(o["name"], int(o["mask_id"]), mesh, np.asarray(pose, float)))
    masks_file = root / manifest.get("files", {}).get("masks", "masks.png")
    masks = cv2.imread(str(masks_file), cv2.IMREAD_UNCHANGED) if masks_file.exists() else None
    return world_from_camera, objects, masks


def poses_before_loop(out_dir: str | Path) -> dict[str, np.ndarray]:
    """The poses the settle loop started from, of the objects it moved (its first repair of
    each); empty when it moved nothing."""
    manifest = json.loads((Path(out_dir) / "scene.json").read_text())
    loop = manifest.get("correction", {}).get("settle_loop") or {}
    out: dict[str, np.ndarray] = {}
    for r in loop.get("repairs", []):
        out.setdefault(r["object"], np.asarray(r["before_world_from_object"], float))
    return out


def fidelity(gt: GTScene, out_dir: str | Path, options: MetricOptions = MetricOptions(),
             poses: dict[str, np.ndarray] | None = None) -> dict[str, Any]:
    """Chamfer, F-score, box IoU and objects found, in the camera frame (``poses``
    overrides exported poses, e.g. :func:`poses_before_loop`).

    Both sides share the camera: ground truth goes through ``gt.world_from_camera``,
    the prediction through the camera pose it wrote itself. Boxes are axis-aligned in
    the ground-truth world (z up), i.e. gravity-aligned.
    """
    pred_world_from_camera, pred, pred_masks = read_export(out_dir, poses)
    cam_from_pred_world = np.linalg.inv(pred_world_from_camera)
    gt_cam_from_world = np.linalg.inv(gt.world_from_camera)
    seed = options.seed
    gt_cam = {o.mask_id: o.mesh.copy().apply_transform(gt_cam_from_world @ o.world_from_object) for o in gt.objects}
    pred_cam = {o.mask_id: o.mesh.copy().apply_transform(cam_from_pred_world @ o.world_from_object) for o in pred}
    gt_pts = {k: sample_surface(m, options.samples_per_object, seed) for k, m in gt_cam.items()}
    pred_pts = {k: sample_surface(m, options.samples_per_object, seed) for k, m in pred_cam.items()}

    all_gt = np.concatenate(list(gt_pts.values()))
    all_pred = np.concatenate(list(pred_pts.values())) if pred_pts else np.zeros((0, 3))
    scene_cd, scene_f = chamfer_fscore(all_pred, all_gt, options.fscore_threshold)

    matches = match_masks(gt.masks, pred_masks) if pred_masks is not None else []
    by_gt = {g: (p, iou) for g, p, iou in matches if p in pred_cam}
    per_object = []
    for o in gt.objects:
        row: dict[str, Any] = {"name": o.name, "label": o.label, "unit": o.unit,
                               "failure_class": failure_class(o.unit), "found": False, "mask_iou": 0.0}
        if o.mask_id in by_gt:
            p, iou = by_gt[o.mask_id]
            cd, f = chamfer_fscore(pred_pts[p], gt_pts[o.mask_id], options.fscore_threshold)
            # Gravity-aligned boxes: both meshes in the ground-truth world frame.
            g = gt_cam[o.mask_id].copy().apply_transform(gt.world_from_camera)
            q = pred_cam[p].copy().apply_transform(gt.world_from_camera)
            row.update(found=iou > options.mask_iou_found, mask_iou=round(iou, 4), chamfer=cd, fscore=f,
                       box_iou=box_iou(g.bounds[0], g.bounds[1], q.bounds[0], q.bounds[1]))
        per_object.append(row)
    matched = [r for r in per_object if "chamfer" in r]

    def mean(key: str) -> float | None:
        return float(np.mean([r[key] for r in matched])) if matched else None

    world = gt.world_from_camera
    gt_world = {o.name: gt_pts[o.mask_id] @ world[:3, :3].T + world[:3, 3] for o in gt.objects}
    pred_world = {o.name: pred_pts[by_gt[o.mask_id][0]] @ world[:3, :3].T + world[:3, 3]
                  for o in gt.objects if o.mask_id in by_gt}
    inverted = inverted_supports(gt.relations, gt_world, pred_world, options)
    return {
        "scene_chamfer": scene_cd, "scene_fscore": scene_f,
        "object_chamfer": mean("chamfer"), "object_fscore": mean("fscore"), "box_iou": mean("box_iou"),
        "worst_object_chamfer": max((r["chamfer"] for r in matched), default=None),
        "objects_over_chamfer": sum(r["chamfer"] > options.bad_object_chamfer for r in matched),
        "inverted_supports": len(inverted), "inverted": inverted,
        "support_pairs": sum(1 for r in gt.relations if r.get("kind") == "support"
                             and r.get("detail") in ("stack", "contained")),
        "found": sum(r["found"] for r in per_object), "objects": len(per_object),
        "predicted": len(pred), "per_object": per_object,
    }


def failure_class(unit: str) -> str:
    """The hard case a ground-truth unit exercises (``shapes.FAILURE_CLASSES``), or ``""``."""
    from benchmarks.shapes import HARD_UNITS

    spec = HARD_UNITS.get(unit)
    return spec.failure_class if spec is not None else ""


# ------------------------------------------------------------------------- physics


def _mj_pose(data: mujoco.MjData, body_id: int) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3] = data.xmat[body_id].reshape(3, 3)
    m[:3, 3] = data.xpos[body_id]
    return m


def max_penetration_mujoco(model: mujoco.MjModel, data: mujoco.MjData) -> float:
    """Largest penetration depth (m, >= 0) among the contacts of the current state."""
    mujoco.mj_forward(model, data)
    depths = [-float(data.contact[i].dist) for i in range(data.ncon)]
    return max([0.0, *depths])


_RAISE = 0.001  # rays start this far above each vertex, so a vertex touching its support still sees it


def clearance_mujoco(model: mujoco.MjModel, data: mujoco.MjData, body_id: int) -> float:
    """How far (m, >= 0) a body's colliding geometry hovers above whatever is under it.

    A vertical ray goes down from every vertex of the body's colliding geoms (boxes,
    meshes) to the first colliding geom of another body, or the floor; the least of
    those drops is the gap; 0 when it touches or is sunk into anything (a contact).
    Visual geoms (group 2) are neither sources nor targets.
    """
    mujoco.mj_forward(model, data)
    for c in data.contact[: data.ncon]:
        if body_id in (model.geom_bodyid[c.geom1], model.geom_bodyid[c.geom2]):
            return 0.0  # touching or sunk into something
    groups = np.array([1, 1, 0, 1, 1, 1], np.uint8)
    geom_id = np.zeros(1, np.int32)
    best = np.inf
    for g in np.flatnonzero(model.geom_bodyid == body_id):
        if model.geom_group[g] == 2 or not (model.geom_contype[g] or model.geom_conaffinity[g]):
            continue
        if model.geom_type[g] == mujoco.mjtGeom.mjGEOM_MESH:
            mid = model.geom_dataid[g]
            local = model.mesh_vert[model.mesh_vertadr[mid]:model.mesh_vertadr[mid] + model.mesh_vertnum[mid]]
        elif model.geom_type[g] == mujoco.mjtGeom.mjGEOM_BOX:
            local = np.array(np.meshgrid(*[[-h, h] for h in model.geom_size[g]])).reshape(3, -1).T
        else:
            continue
        world = data.geom_xpos[g] + local @ data.geom_xmat[g].reshape(3, 3).T
        for p in world[np.argsort(world[:, 2])]:
            d = mujoco.mj_ray(model, data, p + [0.0, 0.0, _RAISE], np.array([0.0, 0.0, -1.0]), groups, 1,
                              body_id, geom_id)
            if d >= 0:
                best = min(best, max(0.0, d - _RAISE))
            if best == 0.0:
                return 0.0
    return float(best)


def settle_mujoco_file(scene_xml: str | Path, names: list[str], seconds: float,
                       start: dict[str, np.ndarray] | None = None,
                       snapshots: tuple[float, ...] = ()) -> dict[str, Any]:
    """Load an exported MJCF, measure the t = 0 penetration, then simulate.

    Args:
        scene_xml: The exported ``scene.xml``.
        names: Object (body) names to track.
        seconds: Simulated time.
        start: ``{name: world_from_object}`` to start from instead of the keyframe.
        snapshots: Simulated times at which the poses are also kept.

    Returns:
        ``{"penetration": m, "clearance": {name: m}, "poses": {name: (initial, final)},
        "snapshots": {t: {name: pose}}}``: the t = 0 penetration, each object's gap above
        what is under it at t = 0 (:func:`clearance_mujoco`), and the poses.
    """
    from scipy.spatial.transform import Rotation

    model = mujoco.MjModel.from_xml_path(str(scene_xml))
    data = mujoco.MjData(model)
    if model.nkey:
        mujoco.mj_resetDataKeyframe(model, data, 0)
    ids = {n: model.body(n).id for n in names}
    for n, world_from_object in (start or {}).items():
        joint = model.body_jntadr[ids[n]]
        adr = model.jnt_qposadr[joint]
        x, y, z, w = Rotation.from_matrix(world_from_object[:3, :3]).as_quat()
        data.qpos[adr:adr + 7] = [*world_from_object[:3, 3], w, x, y, z]
    penetration = max_penetration_mujoco(model, data)
    clearance = {n: clearance_mujoco(model, data, b) for n, b in ids.items()}
    initial = {n: _mj_pose(data, b) for n, b in ids.items()}
    at = _snapshot_steps(snapshots, model.opt.timestep)
    kept: dict[float, dict[str, np.ndarray]] = {}
    for step in range(1, int(round(seconds / model.opt.timestep)) + 1):
        mujoco.mj_step(model, data)
        if step in at:
            kept[at[step]] = {n: _mj_pose(data, b) for n, b in ids.items()}
    return {"penetration": penetration, "clearance": clearance, "snapshots": kept,
            "poses": {n: (initial[n], _mj_pose(data, b)) for n, b in ids.items()}}


def _snapshot_steps(snapshots: tuple[float, ...], dt: float) -> dict[int, float]:
    return {max(1, int(round(t / dt))): t for t in snapshots}


def settle_pybullet_files(urdfs: dict[str, tuple[Path, np.ndarray]], seconds: float,
                          snapshots: tuple[float, ...] = ()) -> dict[str, Any]:
    """Load exported URDFs at their manifest poses on a plane and simulate.

    PyBullet reports a base's pose at its inertial frame, so the object frame is
    recovered through the base's local inertial offset.

    Args:
        urdfs: ``{name: (urdf path, world_from_object)}``.
        seconds: Simulated time.
        snapshots: Simulated times at which the poses are also kept.

    Returns:
        ``{"poses": {name: (initial, final)}, "snapshots": {t: {name: pose}}}`` of the
        object frames.
    """
    import pybullet_data

    from cast_sim.validate.pybullet_settle import import_pybullet

    pb = import_pybullet()  # the same engine, without its build-time banner in the bench log

    client = pb.connect(pb.DIRECT)
    try:
        pb.setGravity(0, 0, -9.81, physicsClientId=client)
        dt = 1.0 / 240.0
        pb.setTimeStep(dt, physicsClientId=client)
        pb.setAdditionalSearchPath(pybullet_data.getDataPath(), physicsClientId=client)
        pb.loadURDF("plane.urdf", physicsClientId=client)
        bodies = {}
        for name, (path, world_from_object) in urdfs.items():
            # SciPy order (x, y, z, w) is PyBullet's.
            from scipy.spatial.transform import Rotation

            q_xyzw = Rotation.from_matrix(world_from_object[:3, :3]).as_quat()
            bodies[name] = pb.loadURDF(str(path), basePosition=world_from_object[:3, 3].tolist(),
                                       baseOrientation=q_xyzw.tolist(), flags=pb.URDF_USE_INERTIA_FROM_FILE,
                                       physicsClientId=client)

        def pose(body: int) -> np.ndarray:
            pos, orn = pb.getBasePositionAndOrientation(body, physicsClientId=client)
            info = pb.getDynamicsInfo(body, -1, physicsClientId=client)
            world_from_inertial = np.eye(4)
            world_from_inertial[:3, :3] = np.array(pb.getMatrixFromQuaternion(orn)).reshape(3, 3)
            world_from_inertial[:3, 3] = pos
            object_from_inertial = np.eye(4)
            object_from_inertial[:3, :3] = np.array(pb.getMatrixFromQuaternion(info[4])).reshape(3, 3)
            object_from_inertial[:3, 3] = info[3]
            return world_from_inertial @ np.linalg.inv(object_from_inertial)

        initial = {n: pose(b) for n, b in bodies.items()}
        at = _snapshot_steps(snapshots, dt)
        kept: dict[float, dict[str, np.ndarray]] = {}
        for step in range(1, int(round(seconds / dt)) + 1):
            pb.stepSimulation(physicsClientId=client)
            if step in at:
                kept[at[step]] = {n: pose(b) for n, b in bodies.items()}
        return {"poses": {n: (initial[n], pose(b)) for n, b in bodies.items()}, "snapshots": kept}
    finally:
        pb.disconnect(client)


def physics(out_dir: str | Path, options: MetricOptions = MetricOptions()) -> dict[str, Any]:
    """Penetration at t = 0 (MuJoCo) and per-object drift after ``settle_seconds`` in both engines."""
    root = Path(out_dir)
    manifest = json.loads((root / "scene.json").read_text())
    names = [o["name"] for o in manifest["objects"]]
    result: dict[str, Any] = {}
    mjcf = root / manifest.get("files", {}).get("mjcf", "scene.xml")
    engines: dict[str, dict[str, Any]] = {}
    try:
        mj = settle_mujoco_file(mjcf, names, options.settle_seconds)
        result["penetration"] = mj["penetration"]
        result["clearance"] = mj["clearance"]
        result["float"] = max(mj["clearance"].values(), default=0.0)
        engines["mujoco"] = mj["poses"]
    except Exception as e:  # noqa: BLE001 - a broken export is a result, not a crash
        result["mujoco_error"] = f"{type(e).__name__}: {e}"
    try:
        urdfs = {o["name"]: (root / o["urdf"], np.asarray(o["world_from_object"], float))
                 for o in manifest["objects"]}
        engines["pybullet"] = settle_pybullet_files(urdfs, options.settle_seconds)["poses"]
    except Exception as e:  # noqa: BLE001
        result["pybullet_error"] = f"{type(e).__name__}: {e}"
    for engine, poses in engines.items():
        rows = []
        for name, (a, b) in poses.items():
            t, r, ok = judge(a, b, options.translation_tol, options.rotation_tol_deg)
            rows.append({"name": name, "translation": t, "rotation_deg": r, "stable": ok})
        result[engine] = {
            "stable_fraction": float(np.mean([r["stable"] for r in rows])) if rows else None,
            "mean_translation": float(np.mean([r["translation"] for r in rows])) if rows else None,
            "max_translation": float(np.max([r["translation"] for r in rows])) if rows else None,
            "mean_rotation_deg": float(np.mean([r["rotation_deg"] for r in rows])) if rows else None,
            "per_object": rows,
        }
    return result


# ------------------------------------------------------------------------- the field's protocols

PROTOCOLS = {
    "ours": "drift <= 1 cm and rotation <= 5 deg after 2 s (cast-sim's judge)",
    "phyrecon": "tilt < 5 deg and drop < 5 cm after 3.3 s (PhyRecon)",
    "sceneeval": "displacement <= 1 cm and rotation <= 0.1 rad after 2 s (SceneEval)",
}
"""The stability protocols :func:`protocols` scores, each over perturbed starts."""
PHYRECON_SECONDS = 3.3
SHORT_SECONDS = 2.0


def perturbed(poses: dict[str, np.ndarray], rng: np.random.Generator,
              options: MetricOptions = MetricOptions()) -> dict[str, np.ndarray]:
    """Each pose shifted, lifted and turned about the vertical by a small uniform amount."""
    from scipy.spatial.transform import Rotation

    out = {}
    for name, world_from_object in poses.items():
        m = world_from_object.copy()
        yaw = Rotation.from_euler("z", rng.uniform(-1, 1) * options.perturb_yaw_deg, degrees=True)
        m[:3, :3] = yaw.as_matrix() @ m[:3, :3]
        m[:2, 3] += rng.uniform(-1, 1, 2) * options.perturb_xy
        m[2, 3] += rng.uniform(0, 1) * options.perturb_lift
        out[name] = m
    return out


def protocol_verdicts(start: np.ndarray, at_short: np.ndarray, at_long: np.ndarray,
                      options: MetricOptions = MetricOptions()) -> dict[str, tuple[bool, float]]:
    """``{protocol: (stable, displacement m)}`` of one object from its start pose, its pose
    after :data:`SHORT_SECONDS` and after :data:`PHYRECON_SECONDS`."""
    translation, rotation_deg, ours = judge(start, at_short, options.translation_tol, options.rotation_tol_deg)
    up = at_long[:3, :3] @ start[:3, :3].T @ np.array([0.0, 0.0, 1.0])
    tilt_deg = float(np.degrees(np.arccos(np.clip(up[2], -1.0, 1.0))))
    drop = float(start[2, 3] - at_long[2, 3])
    long_displacement = float(np.linalg.norm(at_long[:3, 3] - start[:3, 3]))
    return {
        "ours": (bool(ours), translation),
        "phyrecon": (tilt_deg < 5.0 and drop < 0.05, long_displacement),
        "sceneeval": (translation <= 0.01 and np.radians(rotation_deg) <= 0.1, translation),
    }


def protocols(out_dir: str | Path, options: MetricOptions = MetricOptions()) -> dict[str, Any]:
    """Stability by :data:`PROTOCOLS` in MuJoCo and PyBullet, over ``protocol_seeds``
    perturbed starts: ``{engine: {protocol: {stable_fraction, mean_displacement,
    max_displacement}}}`` (fractions over objects x seeds; displacements in metres)."""
    root = Path(out_dir)
    manifest = json.loads((root / "scene.json").read_text())
    names = [o["name"] for o in manifest["objects"]]
    poses = {o["name"]: np.asarray(o["world_from_object"], float) for o in manifest["objects"]}
    mjcf = root / manifest.get("files", {}).get("mjcf", "scene.xml")
    verdicts: dict[str, dict[str, list[tuple[bool, float]]]] = {}
    for seed in range(options.protocol_seeds):
        start = perturbed(poses, np.random.default_rng(seed), options)
        runs = {}
        try:
            runs["mujoco"] = settle_mujoco_file(mjcf, names, PHYRECON_SECONDS, start=start,
                                                snapshots=(SHORT_SECONDS,))
        except Exception as e:  # noqa: BLE001 - a broken export is a result, not a crash
            verdicts.setdefault("mujoco_error", {})[str(e)[:200]] = []
        try:
            urdfs = {o["name"]: (root / o["urdf"], start[o["name"]]) for o in manifest["objects"]}
            runs["pybullet"] = settle_pybullet_files(urdfs, PHYRECON_SECONDS, snapshots=(SHORT_SECONDS,))
        except Exception as e:  # noqa: BLE001
            verdicts.setdefault("pybullet_error", {})[str(e)[:200]] = []
        for engine, run in runs.items():
            short = run["snapshots"][SHORT_SECONDS]
            for name, (initial, final) in run["poses"].items():
                for protocol, verdict in protocol_verdicts(initial, short[name], final, options).items():
                    verdicts.setdefault(engine, {}).setdefault(protocol, []).append(verdict)
    out: dict[str, Any] = {}
    for engine, by_protocol in verdicts.items():
        if engine.endswith("_error"):
            out[engine] = sorted(by_protocol)
            continue
        out[engine] = {
            protocol: {
                "stable_fraction": float(np.mean([ok for ok, _ in rows])),
                "mean_displacement": float(np.mean([d for _, d in rows])),
                "max_displacement": float(np.max([d for _, d in rows])),
            }
            for protocol, rows in by_protocol.items()
        }
    return out


STEP_COUNT = 1000
"""MuJoCo steps timed per scene (2 s at the exported 2 ms step), from the exported start."""
STEP_REPEATS = 3
"""Each scene's steps are timed this many times; the median is kept."""


def _one_hull_model(scene_xml: Path) -> mujoco.MjModel:
    """The exported scene with each object's collision parts replaced by one mesh of all their
    vertices (MuJoCo collides a mesh as its convex hull): one hull per object."""
    spec = mujoco.MjSpec.from_file(str(scene_xml))
    files = {m.name: m.file for m in spec.meshes}
    for body in spec.bodies:
        parts = [g for g in body.geoms if g.type == mujoco.mjtGeom.mjGEOM_MESH and "_collision_" in g.meshname]
        if len(parts) < 2:
            continue
        # The parts are written in the object (body) frame, at the body's origin.
        points = np.vstack([trimesh.load(scene_xml.parent / files[g.meshname], force="mesh").vertices
                            for g in parts])
        hull = spec.add_mesh(name=f"{body.name}_one_hull", uservert=points.ravel().tolist())
        for g in parts[1:]:
            spec.delete(g)
        parts[0].meshname = hull.name
    return spec.compile()


def _step_ms(model: mujoco.MjModel) -> float:
    """Median wall time of one MuJoCo step (ms) over :data:`STEP_COUNT` steps from the start."""
    import time

    times = []
    for _ in range(STEP_REPEATS):
        data = mujoco.MjData(model)
        mujoco.mj_forward(model, data)
        t0 = time.perf_counter()
        for _ in range(STEP_COUNT):
            mujoco.mj_step(model, data)
        times.append((time.perf_counter() - t0) / STEP_COUNT * 1000.0)
    return float(np.median(times))


def collision_cost(out_dir: str | Path) -> dict[str, Any]:
    """The exported collision's size, fit and MuJoCo cost: parts and fit per object (from
    ``scene.json``), ms per step of the scene and of its one-hull-per-object version."""
    root = Path(out_dir)
    doc = json.loads((root / "scene.json").read_text())
    objects = [{"name": o["name"], "method": o.get("collision_method", ""), "parts": len(o.get("collision", [])),
                **{k: o.get("collision_fit", {}).get(k) for k in ("worst_excess_mm", "excess_share", "coverage",
                                                                  "tolerance_mm")}}
               for o in doc["objects"]]
    exported = mujoco.MjModel.from_xml_path(str(root / "scene.xml"))
    return {"objects": objects, "step_ms": _step_ms(exported), "one_hull_step_ms": _step_ms(_one_hull_model(root / "scene.xml"))}
