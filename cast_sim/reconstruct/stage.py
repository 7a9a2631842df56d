"""The reconstruction stage (:mod:`cast_sim.reconstruct`): inputs to a Scene."""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, replace

import numpy as np
import trimesh

from cast_sim.diagnostics import Diagnostics
from cast_sim.errors import ReconstructError
from cast_sim.geometry import backproject, intrinsics_matrix
from cast_sim.progress import Progress, or_silent
from cast_sim.reconstruct.inputs import Inputs
from cast_sim.reconstruct.options import CompletionOptions, ReconstructOptions
from cast_sim.reconstruct.plane import (
    PlaneOptions,
    fit_support_plane,
    world_from_camera_for_plane,
)
from cast_sim.reconstruct.segment import segment_rgbd
from cast_sim.reconstruct.shape import complete_object
from cast_sim.reconstruct.voxels import inside
from cast_sim.scene import Camera, Scene, SceneObject, slugify

log = logging.getLogger(__name__)


OBJECT_BAND_M = (0.005, 0.4)
"""Without masks, the points this high above the support plane (metres, both ends
excluded) are the objects the world origin is centred under: walls and the background
beyond the table lie outside the band."""
EXCLUSIVE_SAMPLES = 2000
"""Surface samples of a carved mesh tested against the other carved meshes for overlap."""


@dataclass(frozen=True)
class Observation:
    """What the reconstruction sees of the scene: the photo and what goes with it.

    Built from the :class:`Inputs`, then completed one step at a time (masks from a
    model, depth from a model or the photo alone, masks from the geometry); each step
    returns a new Observation and records where what it added came from.

    Attributes:
        photo: H x W x 3 uint8 RGB.
        depth: H x W metres along camera z, NaN where missing; None until a step gives it.
        fx: Focal length x, pixels.
        fy: Focal length y, pixels.
        cx: Principal point x, pixels.
        cy: Principal point y, pixels.
        intrinsics_source: Where the intrinsics came from (``file``, ``exif``, ``fov``,
            ``default``, ``vanishing_points``, ``moge``, ...).
        masks: H x W label image (0 = background), or None until a step gives it.
        labels: Mask id -> label text.
    """

    photo: np.ndarray
    depth: np.ndarray | None
    fx: float
    fy: float
    cx: float
    cy: float
    intrinsics_source: str
    masks: np.ndarray | None
    labels: dict[int, str]

    @property
    def K(self) -> np.ndarray:  # noqa: N802 - the usual name of the intrinsic matrix
        """The 3x3 intrinsic matrix."""
        return intrinsics_matrix(self.fx, self.fy, self.cx, self.cy)


@dataclass(frozen=True)
class WorldFrame:
    """The world frame the support plane defines, and the observation's points in it.

    Attributes:
        camera: The camera, ``world_from_camera`` included.
        world_from_camera: 4 x 4 rigid transform from the OpenCV camera frame to the world.
        points_world: H x W x 3 world points of every pixel, NaN where the depth is missing.
    """

    camera: Camera
    world_from_camera: np.ndarray
    points_world: np.ndarray


@dataclass(frozen=True)
class ObjectDraft:
    """One object before it becomes a :class:`~cast_sim.scene.SceneObject`: its mesh in the world.

    Attributes:
        mask_id: Id in the masks image.
        mask: H x W bool, its pixels.
        label: Label text.
        name: Unique name in the scene.
        mesh_world: Its mesh in the world frame.
        method: How the mesh was made (``carve...`` or the generator's method).
        visible_points: How many depth points of the object were used.
    """

    mask_id: int
    mask: np.ndarray
    label: str
    name: str
    mesh_world: trimesh.Trimesh
    method: str
    visible_points: int


def reconstruct(
    inputs: Inputs,
    options: ReconstructOptions = ReconstructOptions(),
    progress: Progress | None = None,
) -> Scene:
    """Reconstruct a scene from loaded inputs.

    Args:
        inputs: Photo, optional depth, masks, labels and intrinsics (:func:`load_inputs`).
        options: Reconstruction options.
        progress: Called with a short message at each step.

    Returns:
        A Scene whose objects have watertight meshes in their object frames and
        ``world_from_object == initial_world_from_object`` (correction comes later).

    Raises:
        ReconstructError: No support plane, or no object could be reconstructed.
    """
    say = or_silent(progress)
    t0 = time.perf_counter()
    diag = Diagnostics(log, list(inputs.warnings))
    record = _sources_record(inputs)
    obs = _given_observation(inputs)
    _warn_unused_models(obs, options, diag)
    obs = _masks_from_model(obs, options, diag, record, say)
    obs = _with_depth(obs, options, diag, record, say)
    frame = _world_frame(obs, options.plane, say)
    obs = _masks_from_geometry(obs, frame, options, diag, record, say)
    kept = _objects_with_depth(obs, options, diag)
    drafts = _draft_objects(obs, frame, kept, options, diag, record, say)
    if options.completion.exclusive:
        drafts = _exclusive(drafts, obs, frame, options.completion, say, diag)
    objects = _scene_objects(drafts, obs.photo, options, diag)
    if not objects:
        raise ReconstructError("no object could be completed into a solid mesh")
    assert obs.masks is not None and obs.depth is not None
    scene = Scene(
        camera=frame.camera, objects=tuple(objects), photo=obs.photo,
        masks=obs.masks.astype(np.uint16), depth=obs.depth.astype(np.float32),
        inputs=record, warnings=diag.messages,
    )
    return scene.with_timing("reconstruct", time.perf_counter() - t0)


# ------------------------------------------------------------------------ the observation



def _sources_record(inputs: Inputs) -> dict:
    """The start of ``scene.json`` ``inputs``: the user's files, by what they hold.

    Paths in scene.json are relative to the scene folder (photo.png, depth.npy, masks.png
    are copies written by save); the user's original files are recorded as sources.
    """
    record: dict = {"photo_source": str(inputs.photo_path), "intrinsics_source": inputs.intrinsics_source}
    if inputs.depth_path is not None:
        record["depth_source_file"] = str(inputs.depth_path)
    if inputs.masks_path is not None:
        record["masks_source_file"] = str(inputs.masks_path)
    return record


def _given_observation(inputs: Inputs) -> Observation:
    return Observation(
        photo=inputs.photo, depth=inputs.depth, fx=inputs.fx, fy=inputs.fy, cx=inputs.cx, cy=inputs.cy,
        intrinsics_source=inputs.intrinsics_source, masks=inputs.masks, labels=dict(inputs.labels),
    )


def _warn_unused_models(obs: Observation, options: ReconstructOptions, diag: Diagnostics) -> None:
    """A model asked for what the input already has is not run: say so."""
    for given, model, what in ((obs.depth, options.depth_model, "depth model"),
                               (obs.masks, options.segment_model, "segmentation model")):
        if given is not None and model is not None:
            diag.warn(f"the {what} is not used: the input already has its "
                      f"{'depth' if what[0] == 'd' else 'masks'}")


def _masks_from_model(obs: Observation, options: ReconstructOptions, diag: Diagnostics, record: dict,
                      say: Progress) -> Observation:
    """Masks and labels from the open-vocabulary model, when asked for and none are given."""
    if obs.masks is not None or options.segment_model is None:
        return obs
    from cast_sim.backends.segment import segment_photo

    say("segmenting the photo with the open-vocabulary model")
    seg = segment_photo(obs.photo, options.segment_model)  # type: ignore[arg-type]
    masks, labels = seg.masks, {**seg.labels, **obs.labels}
    diag.extend(seg.warnings)
    record.update(seg.record())
    if options.vlm_filter is not None:
        masks, labels = _vlm_filter(obs.photo, masks, labels, options, diag, record, say)
    return replace(obs, masks=masks, labels=labels)


def _with_depth(obs: Observation, options: ReconstructOptions, diag: Diagnostics, record: dict,
                say: Progress) -> Observation:
    """The observation with its depth: the given one, else a depth model's, else the photo-only estimate's."""
    if obs.depth is not None:
        record["depth_source"] = "file"
        return obs
    if options.depth_model is not None:
        return _depth_from_model(obs, options, diag, record, say)
    return _depth_from_photo(obs, options, diag, record, say)


def _depth_from_model(obs: Observation, options: ReconstructOptions, diag: Diagnostics, record: dict,
                      say: Progress) -> Observation:
    from cast_sim.backends.depth import DepthOptions, estimate_depth

    say(f"estimating depth with {options.depth_model}")
    est = estimate_depth(
        obs.photo, options.depth_model, obs.fx, obs.fy, obs.cx, obs.cy,  # type: ignore[arg-type]
        options=options.depth or DepthOptions(), masks=obs.masks,  # type: ignore[arg-type]
    )
    if est.backend.startswith("moge"):  # MoGe estimates the intrinsics along with the depth
        obs = replace(obs, fx=est.fx, fy=est.fy, cx=est.cx, cy=est.cy, intrinsics_source="moge")
    for w in est.warnings:
        diag.record(f"depth model: {w}")
    record.update(est.record())
    record["intrinsics_source"] = obs.intrinsics_source
    if not np.isfinite(est.depth).any():
        raise ReconstructError(f"the depth model {options.depth_model!r} gave no valid depth")
    return replace(obs, depth=est.depth)


def _depth_from_photo(obs: Observation, options: ReconstructOptions, diag: Diagnostics, record: dict,
                      say: Progress) -> Observation:
    """Depth, intrinsics and (when none are given) masks from the photo-only estimator."""
    from cast_sim.reconstruct.photo_only import PhotoOnlyOptions, estimate_from_photo

    say("estimating depth from the photo alone")
    known = None if obs.intrinsics_source == "default" else (obs.fx, obs.fy, obs.cx, obs.cy)
    est = estimate_from_photo(
        obs.photo, known_intrinsics=known, intrinsics_source=obs.intrinsics_source,
        labels=obs.labels,
        options=options.photo_only or PhotoOnlyOptions(),  # type: ignore[arg-type]
    )
    diag.extend(est.warnings)
    record.update({"depth_source": "estimated", "intrinsics_source": est.intrinsics_source,
                   "depth_estimate": est.assumptions})
    return replace(obs, fx=est.fx, fy=est.fy, cx=est.cx, cy=est.cy, intrinsics_source=est.intrinsics_source,
                   depth=est.depth, masks=est.masks if obs.masks is None else obs.masks)


def _world_frame(obs: Observation, options: PlaneOptions, say: Progress) -> WorldFrame:
    """Fit the support plane and set the world frame on it (z up, the plane at z = 0)."""
    assert obs.depth is not None
    say("fitting the support plane")
    points_cam = backproject(obs.depth, obs.fx, obs.fy, obs.cx, obs.cy)
    exclude = obs.masks > 0 if obs.masks is not None else None
    plane = fit_support_plane(points_cam, exclude=exclude, options=options)
    if exclude is not None:
        obj_pts = points_cam[exclude]
    else:
        # Without masks, "objects" are what stands a little above the plane; walls and the
        # background beyond the table would pull the world origin away from the objects.
        height = plane.signed_distance(points_cam)
        obj_pts = points_cam[(height > OBJECT_BAND_M[0]) & (height < OBJECT_BAND_M[1])]
    obj_pts = obj_pts[np.isfinite(obj_pts).all(axis=1)]
    world_from_camera = world_from_camera_for_plane(plane, obj_pts if len(obj_pts) else None)
    camera = Camera(
        width=int(obs.photo.shape[1]), height=int(obs.photo.shape[0]),
        fx=obs.fx, fy=obs.fy, cx=obs.cx, cy=obs.cy, world_from_camera=world_from_camera,
        intrinsics_source=obs.intrinsics_source,
    )
    points_world = points_cam @ world_from_camera[:3, :3].T + world_from_camera[:3, 3]
    return WorldFrame(camera=camera, world_from_camera=world_from_camera, points_world=points_world)


def _masks_from_geometry(obs: Observation, frame: WorldFrame, options: ReconstructOptions,
                         diag: Diagnostics, record: dict, say: Progress) -> Observation:
    """Masks of what stands on the support plane, when no step has given any."""
    if obs.masks is not None:
        record.setdefault("masks_source", "file")
        return obs
    say("segmenting the objects on the support plane")
    seg = segment_rgbd(frame.points_world, obs.photo, options=options.segment)
    masks, labels = seg.masks, obs.labels
    diag.extend(seg.warnings)
    record["masks_source"] = "segmented"
    if options.vlm_filter is not None:
        masks, labels = _vlm_filter(obs.photo, masks, labels, options, diag, record, say)
    return replace(obs, masks=masks, labels=labels)


def _vlm_filter(
    photo: np.ndarray,
    masks: np.ndarray,
    labels: dict[int, str],
    options: ReconstructOptions,
    diag: Diagnostics,
    record: dict,
    say: Progress,
) -> tuple[np.ndarray, dict[int, str]]:
    """Masks and labels without the detections the VLM does not call real objects."""
    from cast_sim.backends.vlm import vlm_real_objects

    say("asking the VLM which detections are real objects")
    ids = [int(i) for i in np.unique(masks) if i != 0]
    keep, msgs = vlm_real_objects(photo, masks, labels, options.vlm_filter)  # type: ignore[arg-type]
    diag.extend(msgs)
    dropped = sorted(set(ids) - keep)
    record["vlm_filter"] = {"model": options.vlm_filter.model,  # type: ignore[attr-defined]
                            "samples": options.vlm_filter.samples,  # type: ignore[attr-defined]
                            "kept": sorted(keep), "dropped": dropped}
    if not keep:
        raise ReconstructError("the VLM detection filter kept no object (see the warnings); "
                               "run without --vlm-filter or change the prompt")
    out = np.where(np.isin(masks, dropped), 0, masks).astype(masks.dtype)
    return out, {k: v for k, v in labels.items() if k in keep}


# ---------------------------------------------------------------------------- the objects


def _objects_with_depth(obs: Observation, options: ReconstructOptions,
                        diag: Diagnostics) -> list[tuple[int, np.ndarray]]:
    """(mask id, its pixels) of every object with enough depth points under its mask."""
    assert obs.masks is not None and obs.depth is not None
    ids = [int(i) for i in np.unique(obs.masks) if i != 0]
    if not ids:
        raise ReconstructError(
            "no object found on the support plane (give --masks, or check the depth map)"
        )
    valid = np.isfinite(obs.depth)
    kept: list[tuple[int, np.ndarray]] = []
    for mask_id in ids:
        m = obs.masks == mask_id
        n = int((m & valid).sum())
        if n < options.min_object_points:
            diag.warn(f"object {mask_id}: only {n} depth points under its mask; dropped")
            continue
        kept.append((mask_id, m))
    if not kept:
        raise ReconstructError("no object has enough depth points to be reconstructed")
    return kept


def _unique_names(labels: list[str]) -> list[str]:
    counts: dict[str, int] = {}
    names = []
    for label in labels:
        base = slugify(label)
        k = counts.get(base, 0)
        counts[base] = k + 1
        names.append(f"{base}_{k}")
    return names


def _draft_objects(obs: Observation, frame: WorldFrame, kept: list[tuple[int, np.ndarray]],
                   options: ReconstructOptions, diag: Diagnostics, record: dict,
                   say: Progress) -> list[ObjectDraft]:
    """A world mesh of every kept object: the generator's when one is asked for, else the completion's.

    An object whose completion fails is dropped with a warning: one unusable mask (a
    sliver, a few depth pixels) costs that object, not the scene.
    """
    assert obs.masks is not None and obs.depth is not None
    labels = [obs.labels.get(mid, "object") for mid, _ in kept]
    names = _unique_names(labels)
    generator = _load_generator(options, record, say)
    valid = np.isfinite(obs.depth)
    drafts: list[ObjectDraft] = []
    for i, ((mask_id, m), label, name) in enumerate(zip(kept, labels, names)):
        mesh_world: trimesh.Trimesh | None = None
        if generator is not None:
            say(f"generating {name} with {generator.name} ({i + 1}/{len(kept)})")
            mesh_world, method = _generate(generator, name, label, obs.photo, m, frame.points_world[m & valid],
                                           frame, options, diag, record)
            visible_points = int((m & valid).sum())
        if mesh_world is None:
            say(f"completing {name} ({i + 1}/{len(kept)})")
            try:
                comp = complete_object(mask_id, obs.masks, obs.depth, frame.camera.K, frame.world_from_camera,
                                       options.completion)
            except ReconstructError as e:
                diag.warn(f"{name}: not completed ({e}); dropped")
                continue
            diag.extend(f"{name}: {w}" for w in comp.warnings)
            mesh_world, method, visible_points = comp.mesh_world, comp.method, comp.visible_points
        drafts.append(ObjectDraft(mask_id=mask_id, mask=m, label=label, name=name, mesh_world=mesh_world,
                                  method=method, visible_points=visible_points))
    return drafts


def _load_generator(options: ReconstructOptions, record: dict, say: Progress) -> object | None:
    """The image-to-3D generator asked for (its record started in ``record``), or None."""
    if options.generator is None:
        return None
    from cast_sim.backends.generators import load_generator

    say(f"loading the object generator {options.generator.name}")  # type: ignore[attr-defined]
    generator = load_generator(options.generator)  # type: ignore[arg-type]
    record["generator"] = {"name": options.generator.name, "objects": {}}  # type: ignore[attr-defined]
    return generator


def _generate(generator: object, name: str, label: str, photo: np.ndarray, mask: np.ndarray,
              visible: np.ndarray, frame: WorldFrame, options: ReconstructOptions, diag: Diagnostics,
              record: dict) -> tuple[trimesh.Trimesh | None, str]:
    """The generator's mesh of one object aligned in the world, or None (warned) when it failed."""
    from cast_sim.backends.generators import crop_input, generate_object
    from cast_sim.errors import BackendError

    gopts = options.generator
    item = crop_input(name, label, photo, mask, visible, gopts.margin)  # type: ignore[attr-defined]
    try:
        gen = generate_object(generator, item, frame.camera.K, frame.world_from_camera, mask,
                              gopts)  # type: ignore[arg-type]
    except BackendError as e:
        diag.warn(f"{name}: {e}; falling back to shape completion")
        return None, ""
    diag.extend(f"{name}: {w}" for w in gen.warnings)
    a = gen.alignment
    record["generator"]["objects"][name] = {
        "scale": round(a.scale, 6), "chamfer_mm": round(a.chamfer * 1e3, 3),
        "silhouette_iou": None if a.silhouette_iou is None else round(a.silhouette_iou, 4),
    }
    return gen.mesh_world, gen.method


def _overlapping_carved(draft: ObjectDraft, carved: dict[int, trimesh.Trimesh]) -> dict[int, trimesh.Trimesh]:
    """The other carved meshes that hold some of ``draft``'s surface samples."""
    mesh = draft.mesh_world
    samples = mesh.sample(EXCLUSIVE_SAMPLES, seed=draft.mask_id).astype(np.float32)
    lo, hi = mesh.bounds
    overlapping = {}
    for mid, other in carved.items():
        o_lo, o_hi = other.bounds
        if mid == draft.mask_id or np.any(np.maximum(lo, o_lo) > np.minimum(hi, o_hi)):
            continue
        if inside(other, samples).any():
            overlapping[mid] = other
    return overlapping


def _exclusive(drafts: list[ObjectDraft], obs: Observation, frame: WorldFrame, options: CompletionOptions,
               say: Progress, diag: Diagnostics) -> list[ObjectDraft]:
    """Complete again, against the others, each carved object whose mesh overlaps another's.

    Each object is completed alone, so two can fill the same hidden space; the second
    completion hands each contested voxel to the object whose view explains it better
    (:func:`cast_sim.reconstruct.shape.complete_object`'s ``neighbours``).
    """
    carved = {d.mask_id: d.mesh_world for d in drafts if d.method.startswith("carve")}
    out = []
    for draft in drafts:
        overlapping = _overlapping_carved(draft, carved) if draft.mask_id in carved else {}
        if not overlapping:
            out.append(draft)
            continue
        say(f"completing {draft.name} again against the objects it overlaps")
        try:
            comp = complete_object(draft.mask_id, obs.masks, obs.depth, frame.camera.K,  # type: ignore[arg-type]
                                   frame.world_from_camera, options, neighbours=overlapping)
        except ReconstructError as e:
            diag.warn(f"{draft.name}: completion against its neighbours failed ({e}); kept the first one")
            out.append(draft)
            continue
        out.append(replace(draft, mesh_world=comp.mesh_world, method=comp.method,
                           visible_points=comp.visible_points))
    return out


def _mean_colour(photo: np.ndarray, mask: np.ndarray) -> tuple[float, float, float, float]:
    rgb = photo[mask].astype(float).mean(axis=0) / 255.0 if mask.any() else np.full(3, 0.7)
    return (float(rgb[0]), float(rgb[1]), float(rgb[2]), 1.0)


def _scene_objects(drafts: list[ObjectDraft], photo: np.ndarray, options: ReconstructOptions,
                   diag: Diagnostics) -> list[SceneObject]:
    """The drafts as SceneObjects in their object frames; meshes too thin to simulate are dropped (warned)."""
    objects: list[SceneObject] = []
    for d in drafts:
        mesh_world = d.mesh_world
        extent = mesh_world.extents if len(mesh_world.vertices) else np.zeros(3)
        if (not mesh_world.is_watertight or extent.min() < options.min_thickness
                or abs(mesh_world.volume) < options.min_thickness**3):
            diag.warn(f"{d.name}: completed mesh is too thin to simulate (extents "
                      f"{', '.join(f'{e * 1000:.1f}' for e in extent)} mm); dropped")
            continue
        lo, hi = mesh_world.bounds
        # Object frame: bottom centre of the bounding box, axes parallel to the world's.
        world_from_object = np.eye(4)
        world_from_object[:3, 3] = [(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, lo[2]]
        mesh = mesh_world.copy()
        mesh.apply_translation(-world_from_object[:3, 3])
        objects.append(
            SceneObject(
                name=d.name, label=d.label, mask_id=d.mask_id, mesh=mesh,
                world_from_object=world_from_object,
                initial_world_from_object=world_from_object.copy(),
                color=_mean_colour(photo, d.mask),
                completion=d.method, visible_points=d.visible_points,
            )
        )
    return objects
