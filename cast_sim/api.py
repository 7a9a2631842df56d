"""The Python API: the whole pipeline in one call, and each stage on a scene folder.

    from cast_sim.api import export_photo
    scene = export_photo("photo.png", "out/", depth="depth.png", intrinsics="K.json")

Each stage is also a plain function (``reconstruct``, ``correct``, ``export``,
``validate``); this module only chains them, times them and writes the output
folder atomically (a failure leaves nothing half-written).
"""

from __future__ import annotations

import importlib
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path

from cast_sim.outdir import claim_output
from cast_sim.progress import Progress, or_silent
from cast_sim.scene import Scene


def reconstruct_photo(
    photo: str | Path,
    *,
    depth: str | Path | None = None,
    depth_scale: float = 0.001,
    intrinsics: str | Path | None = None,
    fov: float | None = None,
    masks: str | Path | None = None,
    labels: str | Path | None = None,
    options=None,
    progress: Progress | None = None,
    max_pixels: int | None = None,
) -> Scene:
    """Load the inputs and reconstruct the scene (no correction, nothing written).

    Args:
        photo: PNG or JPEG photo.
        depth: Optional depth map (16-bit PNG in units of ``depth_scale`` m, .npy/.npz metres).
        depth_scale: Metres per unit of a PNG depth map.
        intrinsics: Optional JSON ``{fx, fy, cx, cy}``.
        fov: Horizontal field of view in degrees (when no intrinsics file).
        masks: Optional instance masks (label PNG, folder of binary PNGs, .npz).
        labels: Optional JSON ``{mask id: label}``.
        options: ``ReconstructOptions``.
        progress: Called with a short message at each step.
        max_pixels: Largest photo, depth map or mask accepted (None: the loader's default).
    """
    from cast_sim.reconstruct import ReconstructOptions, load_inputs, reconstruct

    limit = {} if max_pixels is None else {"max_pixels": max_pixels}
    inputs = load_inputs(
        photo, depth=depth, depth_scale=depth_scale, intrinsics=intrinsics, fov=fov,
        masks=masks, labels=labels, **limit,
    )
    return reconstruct(inputs, options or ReconstructOptions(), progress=progress)


def _preload(module: str) -> threading.Thread | None:
    """Import ``module`` in a background thread, or None when it is already imported.

    The correction's optimiser imports torch, which takes seconds. Started when the convex
    decomposition begins to wait for its CoACD worker processes, the import runs while this
    thread is idle and costs no wall time; started earlier, it would compete with the
    decomposition for the interpreter lock. A failed import is left to the stage itself,
    which imports the module again and raises the real error.
    """
    if module in sys.modules:
        return None

    def run() -> None:
        try:
            importlib.import_module(module)
        except Exception:  # noqa: BLE001 - re-raised by the stage's own import
            pass

    thread = threading.Thread(target=run, name=f"preload {module}", daemon=True)
    thread.start()
    return thread


def export_scene(
    scene: Scene,
    out_dir: str | Path,
    *,
    formats: Sequence[str] | None = None,
    correct: bool = True,
    validate: bool = True,
    correct_options=None,
    export_options=None,
    validate_options=None,
    progress: Progress | None = None,
    overwrite: bool = False,
) -> Scene:
    """Decompose, correct, export and (optionally) validate a reconstructed scene.

    The folder is claimed first (see :mod:`cast_sim.outdir`: an existing folder cast-sim did
    not make is refused unless ``overwrite``), built beside ``out_dir`` and renamed into
    place at the end.

    Returns:
        The exported scene (with ``validation`` filled when ``validate``).

    Raises:
        InputError: ``out_dir`` may not be written (before any work starts).
    """
    with claim_output(out_dir, overwrite=overwrite) as staging:
        return build_scene_folder(
            scene, staging.path, formats=formats, correct=correct, validate=validate,
            correct_options=correct_options, export_options=export_options,
            validate_options=validate_options, progress=progress, final_dir=staging.target,
        )


def build_scene_folder(
    scene: Scene,
    folder: str | Path,
    *,
    formats: Sequence[str] | None = None,
    correct: bool = True,
    validate: bool = True,
    correct_options=None,
    export_options=None,
    validate_options=None,
    progress: Progress | None = None,
    final_dir: str | Path | None = None,
) -> Scene:
    """:func:`export_scene`'s work, written straight into ``folder`` (a claimed staging folder).

    ``final_dir`` is the folder ``folder`` becomes once it is committed: paths printed and
    recorded (the Rerun recording's) name it, not the staging folder. With ``correct``, the
    settle loop (:mod:`cast_sim.validate.repair`, ``correct_options.settle_loop``) checks the written
    scene in the simulators and repairs what moves before the validation.

    Returns:
        The exported scene (with ``validation`` filled when ``validate``).
    """
    from cast_sim.export import FORMATS, ExportOptions, export

    say = or_silent(progress)
    tmp = Path(folder)
    export_options = export_options or ExportOptions()
    formats = tuple(formats or FORMATS)
    if validate:
        from cast_sim.validate import ValidateOptions

        validate_options = validate_options or ValidateOptions()
    # The preview's last panel is the MuJoCo-settled scene: when validation settles in MuJoCo,
    # render the preview once, after it, instead of once here and again there.
    settled_preview = (
        validate and export_options.preview and "mjcf" in formats
        and validate_options.preview and "mujoco" in validate_options.engines
    )
    scene, t_collision = _collision_and_correction(
        scene, export_options, correct, correct_options, say
    )
    loop, loop_reports = None, {}
    if correct:
        from cast_sim.correct import CorrectOptions
        from cast_sim.validate.repair import loop_engines

        loop = (correct_options or CorrectOptions()).settle_loop
        if loop.rounds == 0 or not loop_engines(loop, formats):
            loop = None
    t1 = time.perf_counter()
    say("writing " + ", ".join(formats))
    # A preview rendered before the settle loop could show poses the loop then repairs.
    result = export(
        scene, tmp, formats=formats,
        options=replace(export_options, preview=False) if settled_preview or loop else export_options,
        progress=say,
    )
    scene = result.scene.with_timing("export", time.perf_counter() - t1 + t_collision)
    if loop is not None:
        from cast_sim.validate.repair import settle_loop

        say("settle loop: checking the scene in the simulators")
        scene, loop_reports = settle_loop(tmp, scene, formats, export_options, loop, progress=say)
        if export_options.preview and not settled_preview:
            from cast_sim.export import add_preview

            scene = add_preview(scene, tmp, formats, progress=say).scene
    if validate:
        from cast_sim.validate.run import validate_scene

        say("settling in the simulators")
        # The scene in memory is the one just written: no need to read the folder back. The
        # settle loop's last check settled exactly this scene: the same runs are not repeated.
        report, scene = validate_scene(
            tmp, scene, validate_options, progress=say, make_preview=settled_preview,
            final_dir=final_dir, settled=_same_check(loop, loop_reports, validate_options),
        )
        scene = replace(scene, validation=report.to_json())
    else:
        from cast_sim.scene import save

        save(scene, tmp, meshes=False)
    return scene


def _same_check(loop, reports: dict, validate_options) -> dict:
    """The settle loop's last check reports when they are the validation's runs (the same
    duration and tolerances; the loop checks with the default margin and rest speed)."""
    from cast_sim.validate import ValidateOptions

    if loop is None:
        return {}
    default, v = ValidateOptions(), validate_options
    same = (loop.seconds, loop.translation_tol, loop.rotation_tol_deg, default.pybullet_margin,
            default.rest_speed) == (v.seconds, v.translation_tol, v.rotation_tol_deg,
                                    v.pybullet_margin, v.rest_speed)
    return dict(reports) if same else {}


def _collision_and_correction(
    scene: Scene, export_options, correct: bool, correct_options, say: Progress
) -> tuple[Scene, float]:
    """The convex decomposition, then (when ``correct``) the pose correction; returns the
    scene and the decomposition's wall time, s (counted in the export stage's timing).

    The correction's optimiser is imported in the background while the decomposition waits
    for its CoACD workers (see :func:`_preload`).
    """
    from cast_sim.correct import CorrectOptions
    from cast_sim.correct import correct as correct_stage
    from cast_sim.export import compute_collision

    t0 = time.perf_counter()
    say("convex decomposition")
    preloads: list[threading.Thread] = []

    def preload_optimiser() -> None:
        if (thread := _preload("cast_sim.correct.optimize")) is not None:
            preloads.append(thread)

    scene = compute_collision(scene, export_options, progress=say,
                              on_wait=preload_optimiser if correct else None)
    t_collision = time.perf_counter() - t0
    if correct:
        for thread in preloads:
            thread.join()
        say("correcting poses")
        scene = correct_stage(
            scene, correct_options or CorrectOptions(), progress=say
        )
    return scene, t_collision


def export_photo(
    photo: str | Path,
    out_dir: str | Path,
    *,
    depth: str | Path | None = None,
    depth_scale: float = 0.001,
    intrinsics: str | Path | None = None,
    fov: float | None = None,
    masks: str | Path | None = None,
    labels: str | Path | None = None,
    formats: Sequence[str] | None = None,
    correct: bool = True,
    validate: bool = True,
    reconstruct_options=None,
    correct_options=None,
    export_options=None,
    validate_options=None,
    progress: Progress | None = None,
    overwrite: bool = False,
    root: str | Path | None = None,
    max_pixels: int | None = None,
) -> Scene:
    """Photo (+ depth, + masks) to an exported, validated scene folder at ``out_dir``.

    ``out_dir`` is claimed before reconstruction starts (an unusable or foreign folder fails
    at once; ``overwrite`` and ``root`` as in :func:`cast_sim.outdir.claim_output`). See
    :func:`reconstruct_photo` for the inputs and :func:`export_scene` for the rest.
    """
    inputs = (photo, depth, intrinsics, masks, labels)
    with claim_output(out_dir, overwrite=overwrite, inputs=inputs, root=root) as staging:
        scene = reconstruct_photo(
            photo, depth=depth, depth_scale=depth_scale, intrinsics=intrinsics, fov=fov,
            masks=masks, labels=labels, options=reconstruct_options, progress=progress,
            max_pixels=max_pixels,
        )
        return build_scene_folder(
            scene, staging.path, formats=formats, correct=correct, validate=validate,
            correct_options=correct_options, export_options=export_options,
            validate_options=validate_options, progress=progress, final_dir=staging.target,
        )
