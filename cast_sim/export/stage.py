"""The export stage: collision parts, mass and inertia, appearance, the formats, the preview."""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from cast_sim.errors import ExportError
from cast_sim.export.appearance import bake_appearance
from cast_sim.export.collision import (
    compute_collision,
    geometry_only,
)
from cast_sim.export.mass import compute_mass
from cast_sim.export.options import ExportOptions
from cast_sim.export.preview import write_preview
from cast_sim.progress import Progress
from cast_sim.scene import Scene, save

log = logging.getLogger(__name__)

FORMATS = ("mjcf", "urdf", "usd", "sdf")
_FILE_KEYS = ("mjcf", "mjcf_objects", "urdf", "usd", "usd_objects", "sdf", "preview")


@dataclass(frozen=True)
class ExportResult:
    """What :func:`export` wrote.

    Attributes:
        scene: The exported scene (collision, mass, colours and ``files`` filled).
        out_dir: The scene folder.
        files: Format -> path(s) relative to ``out_dir`` (also in ``scene.files``).
    """

    scene: Scene
    out_dir: Path
    files: dict[str, Any]


def resolve_formats(formats: Sequence[str] | str) -> tuple[str, ...]:
    """Validate format names (``all`` expands to every format), keeping :data:`FORMATS` order."""
    names = [formats] if isinstance(formats, str) else list(formats)
    wanted = set()
    for f in names:
        f = f.strip().lower()
        if f == "all":
            wanted.update(FORMATS)
        elif f in FORMATS:
            wanted.add(f)
        else:
            raise ExportError(f"unknown format {f!r}; valid formats: {', '.join(FORMATS)}, all")
    if not wanted:
        raise ExportError(f"no format selected; valid formats: {', '.join(FORMATS)}, all")
    return tuple(f for f in FORMATS if f in wanted)


def _with_mass(scene: Scene, options: ExportOptions) -> Scene:
    """Mass properties for objects that lack them (all objects when ``density`` overrides)."""
    if options.density is None and all(
        o.mass is not None and o.inertia is not None and o.center_of_mass is not None for o in scene.objects
    ):
        return scene.with_objects([replace(o, friction=options.friction) for o in scene.objects])
    computed = compute_mass(scene, options)
    if options.density is not None:
        return computed
    objects = [
        replace(o, friction=options.friction) if o.mass is not None and o.inertia is not None
        and o.center_of_mass is not None else c
        for o, c in zip(scene.objects, computed.objects, strict=True)
    ]
    return replace(computed, objects=tuple(objects))


def _simplify_visuals(scene: Scene, options: ExportOptions) -> Scene:
    """Visual meshes welded and decimated within ``options.visual_tolerance``.

    A texture baked again afterwards is laid on the simplified faces; a kept texture pins
    its UVs, so that mesh is only welded. Runs after collision and mass, which use the full
    mesh.
    """
    if options.visual_tolerance == 0:
        return scene
    from cast_sim.export.visual_mesh import simplify_visual_mesh

    rebaked = scene.photo is not None and options.texture_size > 0
    objects = []
    for o in scene.objects:
        mesh = geometry_only(o.mesh) if rebaked or o.texture is None else o.mesh
        objects.append(replace(o, mesh=simplify_visual_mesh(mesh, options.visual_tolerance).mesh))
    return scene.with_objects(objects)


def export(
    scene: Scene,
    out_dir: str | Path,
    formats: Sequence[str] = FORMATS,
    options: ExportOptions = ExportOptions(),
    progress: Progress | None = None,
) -> ExportResult:
    """Write the scene folder: meshes, ``scene.json`` and the chosen simulator formats.

    Args:
        scene: A (corrected) scene; collision parts and mass properties are computed for
            objects that lack them.
        out_dir: The scene folder (created; files of the chosen formats are overwritten).
        formats: Any of ``mjcf``, ``urdf``, ``usd``, ``sdf`` (or ``all``).
        options: Export options.
        progress: Called with short progress lines.

    Returns:
        The :class:`ExportResult`; ``scene.files`` lists every file written.

    Raises:
        ExportError: Unknown format, or a writer failed (the message says which).
    """
    fmts = resolve_formats(formats)
    say = progress or (lambda _msg: None)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)

    scene = compute_collision(scene, options, progress=progress)
    scene = _with_mass(scene, options)
    scene = _simplify_visuals(scene, options)
    if scene.photo is not None:
        say("baking appearance")
        scene = bake_appearance(scene, options)
    return write_formats(scene, out, fmts, options, progress=progress)


def write_formats(
    scene: Scene,
    out_dir: str | Path,
    formats: Sequence[str] = FORMATS,
    options: ExportOptions = ExportOptions(),
    progress: Progress | None = None,
    *,
    meshes: bool = True,
) -> ExportResult:
    """Write an export-ready scene (collision parts and mass properties filled): meshes,
    ``scene.json``, the chosen formats and the preview (``options.preview``).

    :func:`export` ends here; the settle loop calls it again after it has moved objects
    (``meshes=False`` when no object's shape changed, so the meshes are not rewritten).
    """
    from cast_sim.export.mjcf import MJCF_FILE, object_mjcf_paths, write_mjcf
    from cast_sim.export.urdf import write_urdfs
    from cast_sim.export.usd import USD_FILE, object_usd_path, write_usd

    fmts = resolve_formats(formats)
    say = progress or (lambda _msg: None)
    out = Path(out_dir)
    files: dict[str, Any] = {k: v for k, v in scene.files.items() if k not in _FILE_KEYS}
    scene = replace(scene, files=files)
    save(scene, out, meshes=meshes)

    if "mjcf" in fmts:
        say("writing MJCF")
        write_mjcf(scene, out, options)
        files["mjcf"] = MJCF_FILE
        files["mjcf_objects"] = object_mjcf_paths(scene)
    if "urdf" in fmts:
        say("writing URDF")
        files["urdf"] = write_urdfs(scene, out)
    if "usd" in fmts:
        say("writing USD")
        write_usd(scene, out, options)
        files["usd"] = USD_FILE
        files["usd_objects"] = [object_usd_path(o.name) for o in scene.objects]
    if "sdf" in fmts:
        from cast_sim.export.sdf import SDF_FILE, write_sdf

        say("writing SDFormat")
        write_sdf(scene, out)
        files["sdf"] = SDF_FILE
    scene = replace(scene, files=dict(files))
    if options.preview:
        return add_preview(scene, out, fmts, progress)
    save(scene, out, meshes=False)
    return ExportResult(scene=scene, out_dir=out, files=dict(files))


def add_preview(
    scene: Scene, out_dir: str | Path, formats: Sequence[str], progress: Progress | None = None
) -> ExportResult:
    """Render ``preview.png`` of a written scene folder (a warning when it cannot be) and
    save ``scene.json`` listing it."""
    out = Path(out_dir)
    files = dict(scene.files)
    if "mjcf" not in resolve_formats(formats):
        scene = scene.with_warning("preview skipped: it renders scene.xml (add the mjcf format)")
    else:
        (progress or (lambda _msg: None))("rendering preview")
        if write_preview(out, scene) is None:
            scene = scene.with_warning("preview skipped: MuJoCo offscreen rendering unavailable")
        else:
            files["preview"] = "preview.png"
    scene = replace(scene, files=files)
    save(scene, out, meshes=False)
    return ExportResult(scene=scene, out_dir=out, files=files)
