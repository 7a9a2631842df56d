"""``cast-sim decompose``: convex-decompose any meshes into an obj2mjcf-style folder each.

``DIR/<name>/`` holds ``visual.obj`` (with ``visual.mtl`` and ``texture.png`` when the
input is textured), ``collision_<k>.obj`` (one convex part each), ``<name>.xml`` (an MJCF
with one free body: visual geom with the input's material or texture, convex collision
geoms, explicit inertial) and ``<name>.urdf`` (the same body for PyBullet, Drake, ROS),
both of which load on their own. ``<name>`` is the file's stem as a slug, so that no mesh
name reaches outside ``DIR``. Same collision code, workers and cache as the scene export.
``DIR`` may hold anything; each ``DIR/<name>/`` is an output folder of its own
(:mod:`cast_sim.outdir`): replaced only when cast-sim made it.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np
import trimesh

from cast_sim.errors import ExportError, InputError
from cast_sim.export.collision import decompose_meshes, geometry_only
from cast_sim.export.mass import DEFAULT_DENSITY, mass_properties
from cast_sim.export.mjcf import _explicit_xml, full_inertia
from cast_sim.export.options import ExportOptions
from cast_sim.export.urdf import check_urdf, link_urdf
from cast_sim.outdir import check_target, claim_output
from cast_sim.progress import Progress
from cast_sim.scene import SceneObject, slugify, write_visual

DEFAULT_RGBA = (0.7, 0.7, 0.7, 1.0)
"""Colour of a mesh that carries no material."""


@dataclass(frozen=True)
class MassSpec:
    """How heavy each decomposed body is: a density, or a total mass."""

    density: float = DEFAULT_DENSITY
    """kg/m^3, used when ``mass`` is None."""
    mass: float | None = None
    """kg: every body weighs this (its density follows from its volume)."""

    def __post_init__(self) -> None:
        if not (math.isfinite(self.density) and self.density > 0):
            raise InputError(None, f"--density {self.density}: expected kg/m^3 > 0")
        if self.mass is not None and not (math.isfinite(self.mass) and self.mass > 0):
            raise InputError(None, f"--mass {self.mass}: expected kg > 0")


def _read_mesh(path: Path) -> trimesh.Trimesh:
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "no such mesh file")
    try:
        mesh = trimesh.load(path, force="mesh")
    except Exception as e:  # noqa: BLE001 - trimesh raises many types for bad files
        raise InputError(path, f"not a readable mesh ({type(e).__name__}: {e})") from None
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise InputError(path, "expected a triangle mesh (OBJ, STL, PLY, GLB, OFF...), found no faces")
    return mesh


def load_mesh_file(path: Path) -> trimesh.Trimesh:
    """Read one mesh file (any format trimesh reads) as geometry, or raise :class:`InputError`."""
    return geometry_only(_read_mesh(path))


def appearance(mesh: trimesh.Trimesh) -> tuple[tuple[float, float, float, float], np.ndarray | None]:
    """(rgba, texture image or None) of a loaded mesh's material, colours or texture."""
    visual = mesh.visual
    if isinstance(visual, trimesh.visual.TextureVisuals):
        material = visual.material
        image = getattr(material, "image", None) or getattr(material, "baseColorTexture", None)
        if image is not None and getattr(visual, "uv", None) is not None:
            return (1.0, 1.0, 1.0, 1.0), np.asarray(image.convert("RGB"))
        for attr in ("baseColorFactor", "diffuse", "main_color"):
            colour = getattr(material, attr, None)
            if colour is not None:
                c = np.asarray(colour, float).ravel()
                c = c / 255.0 if c.max() > 1.0 else c
                return (*np.clip(c[:3], 0, 1), float(c[3]) if len(c) > 3 else 1.0), None
    if isinstance(visual, trimesh.visual.ColorVisuals) and visual.kind is not None:
        c = np.asarray(visual.face_colors, float).mean(axis=0) / 255.0
        return (float(c[0]), float(c[1]), float(c[2]), float(c[3])), None
    return DEFAULT_RGBA, None


def _body(name: str, label: str, mesh: trimesh.Trimesh, parts, masses: MassSpec,
          friction: float) -> SceneObject:
    """The decomposed mesh as a scene object at the origin, with its mass and appearance."""
    solid = geometry_only(mesh)
    mass, com, inertia, _ = mass_properties(solid, masses.density)
    density = masses.density
    if masses.mass is not None:  # inertia scales with mass at a fixed shape
        scale = masses.mass / mass
        mass, inertia, density = masses.mass, inertia * scale, density * scale
    rgba, texture = appearance(mesh)
    if texture is None:
        mesh = solid
    return SceneObject(
        name=name, label=label, mask_id=0, mesh=mesh, world_from_object=np.eye(4),
        initial_world_from_object=np.eye(4),
        collision=tuple(parts), mass=float(mass), density=float(density), friction=friction,
        center_of_mass=np.asarray(com, float), inertia=np.asarray(inertia, float),
        color=tuple(float(c) for c in rgba), texture=texture,
    )


def _write_mjcf(o: SceneObject, folder: Path) -> Path:
    spec = mujoco.MjSpec()
    spec.modelname = o.name
    spec.modelfiledir = str(folder.resolve())
    spec.compiler.boundmass = 1e-4
    spec.compiler.boundinertia = 1e-9
    visual = spec.add_default("visual", spec.default)
    visual.geom.type = mujoco.mjtGeom.mjGEOM_MESH
    visual.geom.group = 2
    visual.geom.contype = 0
    visual.geom.conaffinity = 0
    visual.geom.density = 0.0
    collision = spec.add_default("collision", spec.default)
    collision.geom.type = mujoco.mjtGeom.mjGEOM_MESH
    collision.geom.group = 3
    collision.geom.friction = [o.friction, 0.005, 0.0001]
    mat = spec.add_material(name=f"{o.name}_material", rgba=list(o.color))
    if o.texture is not None:
        tex = spec.add_texture(name=f"{o.name}_texture", type=mujoco.mjtTexture.mjTEXTURE_2D,
                               file="texture.png")
        mat.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = tex.name
    spec.add_mesh(name=f"{o.name}_visual", file="visual.obj", inertia=mujoco.mjtMeshInertia.mjMESH_INERTIA_SHELL)
    body = spec.worldbody.add_body(name=o.name)
    body.add_freejoint(name=f"{o.name}_joint")
    body.explicitinertial = True
    body.mass = float(o.mass)
    body.ipos = np.asarray(o.center_of_mass, float).tolist()
    body.fullinertia = full_inertia(o.inertia)
    body.add_geom(name=f"{o.name}_visual", default=visual, type=mujoco.mjtGeom.mjGEOM_MESH,
                  meshname=f"{o.name}_visual", material=mat.name, group=2, contype=0,
                  conaffinity=0, density=0.0)
    for k in range(len(o.collision)):
        spec.add_mesh(name=f"{o.name}_collision_{k}", file=f"collision_{k}.obj",
                      inertia=mujoco.mjtMeshInertia.mjMESH_INERTIA_CONVEX)
        body.add_geom(name=f"{o.name}_collision_{k}", default=collision, type=mujoco.mjtGeom.mjGEOM_MESH,
                      meshname=f"{o.name}_collision_{k}", group=3)
    try:
        spec.compile()
    except Exception as e:
        raise ExportError(f"{folder}: MuJoCo rejected the decomposed model: {e}") from e
    path = folder / f"{o.name}.xml"
    path.write_text(_explicit_xml(spec.to_xml(), spec))
    return path


def _write_urdf(o: SceneObject, folder: Path) -> Path:
    path = folder / f"{o.name}.urdf"
    link_urdf(o.name, mass=float(o.mass), center_of_mass=o.center_of_mass, inertia=o.inertia,
              rgba=np.asarray(o.color, float), friction=o.friction, visual="visual.obj",
              collisions=[f"collision_{k}.obj" for k in range(len(o.collision))],
              ).write(str(path), xml_declaration=True, pretty_print=True)
    check_urdf(path)
    return path


def decompose_files(
    meshes: Sequence[Path],
    out_dir: Path,
    options: ExportOptions | None = None,
    progress: Progress | None = None,
    *,
    overwrite: bool = False,
    masses: MassSpec | None = None,
) -> list[Path]:
    """Decompose mesh files in parallel (cached) into ``out_dir/<name>/`` folders.

    Every target folder is checked before any decomposition starts.

    Args:
        meshes: Mesh files (their stems, as slugs, must be distinct).
        out_dir: Output root (created when missing).
        options: ``coacd``, ``jobs``, ``cache_dir``, ``cache`` and ``friction`` are used.
        progress: Called with one line per mesh.
        overwrite: Replace a ``out_dir/<name>/`` cast-sim did not make.
        masses: Density or mass of every body (default: :data:`DEFAULT_DENSITY`).

    Returns:
        The written MJCF files, in input order (each with a ``.urdf`` beside it).

    Raises:
        InputError: A file is missing or not a mesh, two files share a name, or a target
            folder may not be written.
    """
    options = options or ExportOptions()
    masses = masses or MassSpec()
    paths = [Path(p) for p in meshes]
    names = [slugify(p.stem) for p in paths]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise InputError(None, f"meshes must have distinct file names (stems); repeated: {', '.join(dup)}")
    root = Path(out_dir)
    if root.exists() and not root.is_dir():
        raise InputError(root, "exists and is not a folder; expected the output folder (--out)")
    targets = [root / n for n in names]
    for target in targets:
        check_target(target, overwrite=overwrite, inputs=paths, root=root)
    loaded = [_read_mesh(p) for p in paths]
    decs = decompose_meshes(
        [geometry_only(m) for m in loaded], options.coacd, jobs=options.resolved_jobs(),
        cache_dir=options.resolved_cache_dir(), use_cache=options.cache, names=names,
        progress=progress,
    )
    written = []
    for name, path, target, mesh, dec in zip(names, paths, targets, loaded, decs, strict=True):
        o = _body(name, path.stem, mesh, dec.parts, masses, options.friction)
        with claim_output(target, overwrite=overwrite, inputs=paths, root=root) as staging:
            folder = staging.path
            write_visual(o, folder)
            for k, part in enumerate(dec.parts):
                part.export(folder / f"collision_{k}.obj", file_type="obj", include_normals=False)
            xml = _write_mjcf(o, folder)
            _write_urdf(o, folder)
        written.append(root / name / xml.name)
    return written


__all__ = ["MassSpec", "appearance", "decompose_files", "load_mesh_file"]
