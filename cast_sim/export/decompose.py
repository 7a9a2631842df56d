"""``cast-sim decompose``: convex-decompose any meshes into an obj2mjcf-style folder each.

``DIR/<stem>/visual.obj``, ``DIR/<stem>/collision_<k>.obj`` and ``DIR/<stem>/<stem>.xml``,
an MJCF with one free body (visual geom, convex collision geoms, explicit inertial from
the mesh at the default density) that compiles in MuJoCo. Same collision code, workers
and cache as the scene export.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path

import mujoco
import trimesh

from cast_sim.errors import ExportError, InputError
from cast_sim.export.collision import decompose_meshes, geometry_only
from cast_sim.export.mass import DEFAULT_DENSITY, mass_properties
from cast_sim.export.mjcf import _explicit_xml, full_inertia
from cast_sim.export.options import ExportOptions
from cast_sim.scene import slugify


def load_mesh_file(path: Path) -> trimesh.Trimesh:
    """Read one mesh file (any format trimesh reads), or raise :class:`InputError` naming it."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "no such mesh file")
    try:
        mesh = trimesh.load(path, force="mesh")
    except Exception as e:  # noqa: BLE001 - trimesh raises many types for bad files
        raise InputError(path, f"not a readable mesh ({type(e).__name__}: {e})") from None
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise InputError(path, "expected a triangle mesh (OBJ, STL, PLY, GLB, OFF...), found no faces")
    return geometry_only(mesh)


def _write_mjcf(name: str, folder: Path, n_parts: int, mesh: trimesh.Trimesh, friction: float) -> Path:
    mass, com, inertia, _ = mass_properties(mesh, DEFAULT_DENSITY)
    spec = mujoco.MjSpec()
    spec.modelname = name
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
    collision.geom.friction = [friction, 0.005, 0.0001]
    spec.add_mesh(name=f"{name}_visual", file="visual.obj", inertia=mujoco.mjtMeshInertia.mjMESH_INERTIA_SHELL)
    body = spec.worldbody.add_body(name=name)
    body.add_freejoint(name=f"{name}_joint")
    body.explicitinertial = True
    body.mass = mass
    body.ipos = com.tolist()
    body.fullinertia = full_inertia(inertia)
    body.add_geom(name=f"{name}_visual", default=visual, type=mujoco.mjtGeom.mjGEOM_MESH,
                  meshname=f"{name}_visual", group=2, contype=0, conaffinity=0, density=0.0)
    for k in range(n_parts):
        spec.add_mesh(name=f"{name}_collision_{k}", file=f"collision_{k}.obj",
                      inertia=mujoco.mjtMeshInertia.mjMESH_INERTIA_CONVEX)
        body.add_geom(name=f"{name}_collision_{k}", default=collision, type=mujoco.mjtGeom.mjGEOM_MESH,
                      meshname=f"{name}_collision_{k}", group=3)
    try:
        spec.compile()
    except Exception as e:  # noqa: BLE001 - MuJoCo's ValueError carries the reason
        raise ExportError(f"{folder}: MuJoCo rejected the decomposed model: {e}") from e
    path = folder / f"{folder.name}.xml"
    path.write_text(_explicit_xml(spec.to_xml(), spec))
    return path


def decompose_files(
    meshes: Sequence[Path],
    out_dir: Path,
    options: ExportOptions = ExportOptions(),
    progress: Callable[[str], None] | None = None,
) -> list[Path]:
    """Decompose mesh files in parallel (cached) into ``out_dir/<stem>/`` folders.

    Args:
        meshes: Mesh files (stems must be distinct).
        out_dir: Output folder (created).
        options: ``coacd``, ``jobs``, ``cache_dir``, ``cache`` and ``friction`` are used.
        progress: Called with one line per mesh.

    Returns:
        The written MJCF files, in input order.

    Raises:
        InputError: A file is missing or not a mesh, or two files share a stem.
    """
    paths = [Path(p) for p in meshes]
    stems = [p.stem for p in paths]
    dup = sorted({s for s in stems if stems.count(s) > 1})
    if dup:
        raise InputError(None, f"meshes must have distinct file names (stems); repeated: {', '.join(dup)}")
    loaded = [load_mesh_file(p) for p in paths]
    decs = decompose_meshes(
        loaded, options.coacd, jobs=options.resolved_jobs(), cache_dir=options.resolved_cache_dir(),
        use_cache=options.cache, names=stems, progress=progress,
    )
    out_dir = Path(out_dir)
    written = []
    for stem, mesh, dec in zip(stems, loaded, decs, strict=True):
        folder = out_dir / stem
        folder.mkdir(parents=True, exist_ok=True)
        for stale in folder.glob("collision_*.obj"):
            stale.unlink()
        mesh.export(folder / "visual.obj", file_type="obj", include_normals=False)
        for k, part in enumerate(dec.parts):
            part.export(folder / f"collision_{k}.obj", file_type="obj", include_normals=False)
        written.append(_write_mjcf(slugify(stem), folder, len(dec.parts), mesh, options.friction))
    return written


__all__ = ["decompose_files", "load_mesh_file"]
