"""Reconstruction: photo (+ depth, + masks) -> a Scene of watertight meshes with poses.

The stage is ``reconstruct(inputs, options) -> Scene``. With a depth map it fits
the support plane, fixes the world frame (z up, plane at z = 0), segments what
stands on the plane when no masks are given, and completes each object's shape.
Without depth, the photo-only estimator produces intrinsics, masks and a
synthetic depth map first, and the same RGB-D path runs on them.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import trimesh

from cast_sim.errors import ReconstructError
from cast_sim.reconstruct.inputs import Inputs, load_inputs
from cast_sim.reconstruct.plane import (
    PlaneOptions,
    backproject,
    fit_support_plane,
    world_from_camera_for_plane,
)
from cast_sim.reconstruct.segment import SegmentOptions, segment_rgbd
from cast_sim.reconstruct.shape import CompletionOptions, complete_object
from cast_sim.reconstruct.voxels import inside
from cast_sim.scene import Camera, Scene, SceneObject, slugify

__all__ = ["Inputs", "ReconstructOptions", "load_inputs", "reconstruct"]

log = logging.getLogger(__name__)

Progress = Callable[[str], None]


@dataclass(frozen=True)
class ReconstructOptions:
    """Options of the reconstruction stage."""

    plane: PlaneOptions = field(default_factory=PlaneOptions)
    """RANSAC fit of the support plane."""
    segment: SegmentOptions = field(default_factory=SegmentOptions)
    """Segmentation of the depth points when no masks are given."""
    completion: CompletionOptions = field(default_factory=CompletionOptions)
    """Shape completion of each object from its partial view."""
    photo_only: object | None = None
    """Single-view estimation (a ``PhotoOnlyOptions``; None = its defaults) used when no
    depth is given. Typed loosely so the RGB-D path never imports the photo-only code."""
    min_object_points: int = 60
    """Objects whose mask holds fewer valid depth points are dropped with a warning."""
    min_thickness: float = 0.003
    """Completed meshes thinner than this (m) in any direction are dropped with a warning:
    a simulator cannot rest anything on a sheet."""
    depth_model: str | None = None
    """Learned depth weights (a ``save_pretrained`` folder or a Hugging Face id from the
    cache) used when no depth map is given, instead of the photo-only estimator."""
    depth: object | None = None
    """How that model is run and made metric (a ``cast_sim.backends.depth.DepthOptions``;
    None = its defaults). Typed loosely so the core never imports the backends."""
    segment_model: object | None = None
    """Open-vocabulary segmentation (a ``cast_sim.backends.segment.SegmentModelOptions``)
    used when no masks are given, instead of the geometric segmentation."""
    vlm_filter: object | None = None
    """A ``cast_sim.backends.vlm.VlmOptions``: ask the VLM which segmented detections are
    real objects and drop the others (never applied to masks given by the user)."""
    generator: object | None = None
    """A ``cast_sim.backends.generators.GeneratorOptions``: an image-to-3D model whose mesh,
    aligned to the visible points, replaces the shape completion of every object (the
    completion is the fallback, with a warning, when it fails on one object)."""


def _unique_names(labels: list[str]) -> list[str]:
    counts: dict[str, int] = {}
    names = []
    for label in labels:
        base = slugify(label)
        k = counts.get(base, 0)
        counts[base] = k + 1
        names.append(f"{base}_{k}")
    return names


def _mean_colour(photo: np.ndarray, mask: np.ndarray) -> tuple[float, float, float, float]:
    rgb = photo[mask].astype(float).mean(axis=0) / 255.0 if mask.any() else np.full(3, 0.7)
    return (float(rgb[0]), float(rgb[1]), float(rgb[2]), 1.0)


def _vlm_filter(
    photo: np.ndarray,
    masks: np.ndarray,
    labels: dict[int, str],
    options: ReconstructOptions,
    warnings: list[str],
    record: dict,
    say: Progress,
) -> tuple[np.ndarray, dict[int, str]]:
    """Masks and labels without the detections the VLM does not call real objects."""
    from cast_sim.backends.vlm import vlm_real_objects

    say("asking the VLM which detections are real objects")
    ids = [int(i) for i in np.unique(masks) if i != 0]
    keep, msgs = vlm_real_objects(photo, masks, labels, options.vlm_filter)  # type: ignore[arg-type]
    warnings.extend(msgs)
    dropped = sorted(set(ids) - keep)
    record["vlm_filter"] = {"model": options.vlm_filter.model,  # type: ignore[attr-defined]
                            "samples": options.vlm_filter.samples,  # type: ignore[attr-defined]
                            "kept": sorted(keep), "dropped": dropped}
    if not keep:
        raise ReconstructError("the VLM detection filter kept no object (see the warnings); "
                               "run without --vlm-filter or change the prompt")
    out = np.where(np.isin(masks, dropped), 0, masks).astype(masks.dtype)
    return out, {k: v for k, v in labels.items() if k in keep}


def _generate(generator: object, name: str, label: str, photo: np.ndarray, mask: np.ndarray,
              visible: np.ndarray, camera: Camera, world_from_camera: np.ndarray,
              options: ReconstructOptions, warnings: list[str], record: dict) -> tuple[trimesh.Trimesh | None, str]:
    """The generator's mesh of one object aligned in the world, or None (warned) when it failed."""
    from cast_sim.backends.generators import crop_input, generate_object
    from cast_sim.errors import BackendError

    gopts = options.generator
    item = crop_input(name, label, photo, mask, visible, gopts.margin)  # type: ignore[attr-defined]
    try:
        gen = generate_object(generator, item, camera.K, world_from_camera, mask, gopts)  # type: ignore[arg-type]
    except BackendError as e:
        msg = f"{name}: {e}; falling back to shape completion"
        log.warning(msg)
        warnings.append(msg)
        return None, ""
    warnings.extend(f"{name}: {w}" for w in gen.warnings)
    a = gen.alignment
    record["generator"]["objects"][name] = {
        "scale": round(a.scale, 6), "chamfer_mm": round(a.chamfer * 1e3, 3),
        "silhouette_iou": None if a.silhouette_iou is None else round(a.silhouette_iou, 4),
    }
    return gen.mesh_world, gen.method


def _exclusive(completed: list, masks: np.ndarray, depth: np.ndarray, K: np.ndarray,  # noqa: N803
               world_from_camera: np.ndarray, options: CompletionOptions, say: Callable[[str], None],
               warnings: list[str]) -> list:
    """Complete again, against the others, each carved object whose mesh overlaps another's.

    Each object is completed alone, so two can fill the same hidden space; the second
    completion hands each contested voxel to the object whose view explains it better
    (:func:`cast_sim.reconstruct.shape.complete_object`'s ``neighbours``).
    """
    carved = {c[0]: c[4] for c in completed if c[5].startswith("carve")}
    out = []
    for entry in completed:
        mask_id, name, mesh = entry[0], entry[3], entry[4]
        if mask_id not in carved:
            out.append(entry)
            continue
        samples = mesh.sample(2000, seed=mask_id).astype(np.float32)
        lo, hi = mesh.bounds
        overlapping = {}
        for mid, other in carved.items():
            o_lo, o_hi = other.bounds
            if mid == mask_id or np.any(np.maximum(lo, o_lo) > np.minimum(hi, o_hi)):
                continue
            if inside(other, samples).any():
                overlapping[mid] = other
        if not overlapping:
            out.append(entry)
            continue
        say(f"completing {name} again against the objects it overlaps")
        try:
            comp = complete_object(mask_id, masks, depth, K, world_from_camera, options, neighbours=overlapping)
        except ReconstructError as e:
            msg = f"{name}: completion against its neighbours failed ({e}); kept the first one"
            log.warning(msg)
            warnings.append(msg)
            out.append(entry)
            continue
        out.append((*entry[:4], comp.mesh_world, comp.method, comp.visible_points))
    return out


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
    say = progress or (lambda _msg: None)
    t0 = time.perf_counter()
    warnings = list(inputs.warnings)
    fx, fy, cx, cy = inputs.fx, inputs.fy, inputs.cx, inputs.cy
    intrinsics_source = inputs.intrinsics_source
    depth, masks = inputs.depth, inputs.masks
    # Paths in scene.json are relative to the scene folder (photo.png, depth.npy, masks.png
    # are copies written by save); the user's original files are recorded as sources.
    input_record: dict = {"photo_source": str(inputs.photo_path), "intrinsics_source": intrinsics_source}
    if inputs.depth_path is not None:
        input_record["depth_source_file"] = str(inputs.depth_path)
    if inputs.masks_path is not None:
        input_record["masks_source_file"] = str(inputs.masks_path)

    labels_in = dict(inputs.labels)
    for given, model, what in ((depth, options.depth_model, "depth model"),
                               (masks, options.segment_model, "segmentation model")):
        if given is not None and model is not None:
            msg = f"the {what} is not used: the input already has its {'depth' if what[0] == 'd' else 'masks'}"
            log.warning(msg)
            warnings.append(msg)
    if masks is None and options.segment_model is not None:
        from cast_sim.backends.segment import segment_photo

        say("segmenting the photo with the open-vocabulary model")
        seg = segment_photo(inputs.photo, options.segment_model)  # type: ignore[arg-type]
        masks = seg.masks
        labels_in = {**seg.labels, **labels_in}
        warnings.extend(seg.warnings)
        input_record.update(seg.record())
        if options.vlm_filter is not None:
            masks, labels_in = _vlm_filter(inputs.photo, masks, labels_in, options, warnings, input_record, say)

    if depth is None and options.depth_model is not None:
        from cast_sim.backends.depth import DepthOptions, estimate_depth

        say(f"estimating depth with {options.depth_model}")
        est = estimate_depth(
            inputs.photo, options.depth_model, fx, fy, cx, cy,
            options=options.depth or DepthOptions(), masks=masks,  # type: ignore[arg-type]
        )
        depth = est.depth
        if est.backend.startswith("moge"):
            fx, fy, cx, cy, intrinsics_source = est.fx, est.fy, est.cx, est.cy, "moge"
        for w in est.warnings:
            warnings.append(f"depth model: {w}")
        input_record.update(est.record())
        input_record["intrinsics_source"] = intrinsics_source
        if not np.isfinite(depth).any():
            raise ReconstructError(f"the depth model {options.depth_model!r} gave no valid depth")
    elif depth is None:
        from cast_sim.reconstruct.photo_only import PhotoOnlyOptions, estimate_from_photo

        say("estimating depth from the photo alone")
        known = None if intrinsics_source == "default" else (fx, fy, cx, cy)
        est = estimate_from_photo(
            inputs.photo, known_intrinsics=known, intrinsics_source=intrinsics_source,
            labels=labels_in,
            options=options.photo_only or PhotoOnlyOptions(),  # type: ignore[arg-type]
        )
        fx, fy, cx, cy, intrinsics_source = est.fx, est.fy, est.cx, est.cy, est.intrinsics_source
        depth = est.depth
        if masks is None:
            masks = est.masks
        warnings.extend(est.warnings)
        input_record.update(
            {"depth_source": "estimated", "intrinsics_source": intrinsics_source,
             "depth_estimate": est.assumptions}
        )
    else:
        input_record["depth_source"] = "file"

    say("fitting the support plane")
    points_cam = backproject(depth, fx, fy, cx, cy)
    exclude = masks > 0 if masks is not None else None
    plane = fit_support_plane(points_cam, exclude=exclude, options=options.plane)
    if exclude is not None:
        obj_pts = points_cam[exclude]
    else:
        # Without masks, "objects" are what stands a little above the plane; walls and the
        # background beyond the table would pull the world origin away from the objects.
        height = plane.signed_distance(points_cam)
        obj_pts = points_cam[(height > 0.005) & (height < 0.4)]
    obj_pts = obj_pts[np.isfinite(obj_pts).all(axis=1)]
    world_from_camera = world_from_camera_for_plane(plane, obj_pts if len(obj_pts) else None)
    camera = Camera(
        width=int(inputs.photo.shape[1]), height=int(inputs.photo.shape[0]),
        fx=fx, fy=fy, cx=cx, cy=cy, world_from_camera=world_from_camera,
        intrinsics_source=intrinsics_source,
    )
    points_world = points_cam @ world_from_camera[:3, :3].T + world_from_camera[:3, 3]

    if masks is None:
        say("segmenting the objects on the support plane")
        seg = segment_rgbd(points_world, inputs.photo, options=options.segment)
        masks = seg.masks
        warnings.extend(seg.warnings)
        input_record["masks_source"] = "segmented"
        if options.vlm_filter is not None:
            masks, labels_in = _vlm_filter(inputs.photo, masks, labels_in, options, warnings, input_record, say)
    else:
        input_record.setdefault("masks_source", "file")

    ids = [int(i) for i in np.unique(masks) if i != 0]
    if not ids:
        raise ReconstructError(
            "no object found on the support plane (give --masks, or check the depth map)"
        )
    valid = np.isfinite(depth)
    kept: list[tuple[int, np.ndarray]] = []
    for mask_id in ids:
        m = masks == mask_id
        n = int((m & valid).sum())
        if n < options.min_object_points:
            msg = f"object {mask_id}: only {n} depth points under its mask; dropped"
            log.warning(msg)
            warnings.append(msg)
            continue
        kept.append((mask_id, m))
    if not kept:
        raise ReconstructError("no object has enough depth points to be reconstructed")

    labels = [labels_in.get(mid, "object") for mid, _ in kept]
    names = _unique_names(labels)
    objects: list[SceneObject] = []
    generator = None
    if options.generator is not None:
        from cast_sim.backends.generators import load_generator

        say(f"loading the object generator {options.generator.name}")  # type: ignore[attr-defined]
        generator = load_generator(options.generator)  # type: ignore[arg-type]
        input_record["generator"] = {"name": options.generator.name, "objects": {}}  # type: ignore[attr-defined]
    completed: list[tuple[int, np.ndarray, str, str, trimesh.Trimesh, str, int]] = []
    for i, ((mask_id, m), label, name) in enumerate(zip(kept, labels, names)):
        mesh_world: trimesh.Trimesh | None = None
        if generator is not None:
            say(f"generating {name} with {generator.name} ({i + 1}/{len(kept)})")
            mesh_world, method = _generate(generator, name, label, inputs.photo, m, points_world[m & valid],
                                           camera, world_from_camera, options, warnings, input_record)
            visible_points = int((m & valid).sum())
        if mesh_world is None:
            say(f"completing {name} ({i + 1}/{len(kept)})")
            try:
                comp = complete_object(mask_id, masks, depth, camera.K, world_from_camera, options.completion)
            except ReconstructError as e:
                # One unusable mask (a sliver, a few depth pixels) costs that object, not the scene.
                msg = f"{name}: not completed ({e}); dropped"
                log.warning(msg)
                warnings.append(msg)
                continue
            warnings.extend(f"{name}: {w}" for w in comp.warnings)
            mesh_world, method, visible_points = comp.mesh_world, comp.method, comp.visible_points
        completed.append((mask_id, m, label, name, mesh_world, method, visible_points))
    if options.completion.exclusive:
        completed = _exclusive(completed, masks, depth, camera.K, world_from_camera, options.completion, say,
                               warnings)
    for mask_id, m, label, name, mesh_world, method, visible_points in completed:
        extent = mesh_world.extents if len(mesh_world.vertices) else np.zeros(3)
        if (not mesh_world.is_watertight or extent.min() < options.min_thickness
                or abs(mesh_world.volume) < options.min_thickness**3):
            msg = (f"{name}: completed mesh is too thin to simulate (extents "
                   f"{', '.join(f'{e * 1000:.1f}' for e in extent)} mm); dropped")
            log.warning(msg)
            warnings.append(msg)
            continue
        lo, hi = mesh_world.bounds
        # Object frame: bottom centre of the bounding box, axes parallel to the world's.
        world_from_object = np.eye(4)
        world_from_object[:3, 3] = [(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, lo[2]]
        mesh = mesh_world.copy()
        mesh.apply_translation(-world_from_object[:3, 3])
        objects.append(
            SceneObject(
                name=name, label=label, mask_id=mask_id, mesh=mesh,
                world_from_object=world_from_object,
                initial_world_from_object=world_from_object.copy(),
                color=_mean_colour(inputs.photo, m),
                completion=method, visible_points=visible_points,
            )
        )

    if not objects:
        raise ReconstructError("no object could be completed into a solid mesh")
    scene = Scene(
        camera=camera, objects=tuple(objects), photo=inputs.photo,
        masks=masks.astype(np.uint16), depth=depth.astype(np.float32),
        inputs=input_record, warnings=tuple(warnings),
    )
    return scene.with_timing("reconstruct", time.perf_counter() - t0)
