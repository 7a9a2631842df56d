"""Mass, centre of mass and inertia from each object's watertight visual mesh.

The mass properties come from the visual mesh, never from the union of the convex
parts (overlapping hulls over-count volume). Density comes from a small table of
common object labels (bulk densities of hollow or porous objects, i.e. their mass
divided by their enclosed volume), the ``density`` option overrides it.
"""

from __future__ import annotations

import logging
import re
from dataclasses import replace

import numpy as np
import trimesh

from cast_sim.diagnostics import Diagnostics
from cast_sim.errors import ExportError
from cast_sim.export.collision import geometry_only
from cast_sim.export.options import ExportOptions
from cast_sim.scene import Scene, SceneObject

log = logging.getLogger(__name__)

DEFAULT_DENSITY = 500.0
"""kg/m^3 for labels the table does not know."""

# Effective densities (mass / closed mesh volume, kg/m^3) of typical household objects: a
# closed box or bottle mesh encloses air, so its effective density is far below its material's.
DENSITY_BY_LABEL: dict[str, float] = {
    "mug": 2000.0,  # ceramic; the mesh is the walls (open cavity), ~0.3 kg for a 8 cm mug
    "cup": 1500.0,
    "glass": 1500.0,
    "can": 350.0,  # thin aluminium shell, empty
    "bottle": 300.0,  # plastic shell, empty
    "book": 700.0,  # paper
    "box": 150.0,  # cardboard box, empty
    "carton": 150.0,
    "plate": 2000.0,  # ceramic, solid mesh
    "bowl": 1500.0,
    "apple": 800.0,
    "orange": 850.0,
    "banana": 950.0,
    "fruit": 850.0,
    "toy": 300.0,
    "block": 650.0,  # wooden block
    "cube": 650.0,
    "ball": 200.0,
    "remote": 600.0,
    "phone": 1500.0,
    "keyboard": 500.0,
    "mouse": 400.0,
    "laptop": 900.0,
    "vase": 800.0,
    "pot": 1000.0,
    "plant": 400.0,
    "sponge": 50.0,
    "lego": 500.0,
}


def density_for_label(label: str) -> float:
    """Table density of the first word of ``label`` the table knows (plural ``s`` tolerated)."""
    for word in re.findall(r"[a-z]+", label.lower()):
        for w in (word, word.rstrip("s"), word[:-2] if word.endswith("es") else word):
            if w in DENSITY_BY_LABEL:
                return DENSITY_BY_LABEL[w]
    return DEFAULT_DENSITY


def require_physics(o: SceneObject, fmt: str) -> None:
    """Raise ExportError naming what ``o`` lacks for a simulator format: collision parts, mass,
    inertia, centre of mass (filled by compute_collision and compute_mass)."""
    missing = [
        f for f, v in (("collision", o.collision), ("mass", o.mass), ("inertia", o.inertia),
                       ("center_of_mass", o.center_of_mass)) if v is None or (f == "collision" and not v)
    ]  # fmt: skip
    if missing:
        raise ExportError(
            f"{o.name}: cannot write {fmt} without {', '.join(missing)} (run compute_collision and "
            "compute_mass first, or call export())"
        )


def mass_properties(mesh: trimesh.Trimesh, density: float) -> tuple[float, np.ndarray, np.ndarray, str | None]:
    """(mass, centre of mass, inertia about the centre of mass, warning) of a solid mesh.

    A mesh that is not watertight is measured through its convex hull, which over-estimates
    the volume; the returned warning says so.
    """
    solid = geometry_only(mesh)
    warning = None
    if not solid.is_volume:
        if not solid.is_winding_consistent:
            trimesh.repair.fix_winding(solid)
        trimesh.repair.fix_inversion(solid)
        if not solid.is_volume:
            solid = solid.convex_hull
            warning = "mesh is not watertight; mass and inertia from its convex hull"
    solid.density = density
    props = solid.mass_properties
    inertia = np.asarray(props["inertia"], float)
    inertia = 0.5 * (inertia + inertia.T)
    return float(props["mass"]), np.asarray(props["center_mass"], float), inertia, warning


def compute_mass(scene: Scene, options: ExportOptions = ExportOptions()) -> Scene:
    """Set density, mass, centre of mass, inertia and friction of every object.

    Args:
        scene: The scene (meshes in the object frame).
        options: ``density`` overrides the per-label table; ``friction`` is set on every object.

    Returns:
        The scene with the mass properties filled; non-watertight meshes are warned about.
    """
    objects: list[SceneObject] = []
    warnings: list[str] = []
    diag = Diagnostics(log, warnings)
    for o in scene.objects:
        density = options.density if options.density is not None else density_for_label(o.label)
        mass, com, inertia, warning = mass_properties(o.mesh, density)
        if warning:
            msg = f"{o.name}: {warning}"
            diag.warn(msg)
        objects.append(
            replace(
                o, density=density, mass=mass, center_of_mass=com, inertia=inertia,
                friction=options.friction,
            )
        )
    out = scene.with_objects(objects)
    for w in warnings:
        out = out.with_warning(w)
    return out
