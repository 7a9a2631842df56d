"""URDF writer (yourdfpy): one ``urdf/<name>.urdf`` per object.

Robot name = link name = object name; the link frame is the object frame. The link
carries the explicit inertial (mass, centre of mass, full inertia tensor), the visual
mesh with its material colour, one collision element per convex part and the object's
friction as PyBullet's ``<contact><lateral_friction/></contact>`` extension. Mesh paths
are relative to the URDF file (``../objects/<name>/...``), so the folder can be moved.
The URDF has no world pose: the manifest's ``world_from_object`` places it (a floating
base). Load it in PyBullet with ``flags=URDF_USE_INERTIA_FROM_FILE``, or PyBullet
recomputes the inertia from the hulls. PyBullet multiplies the frictions of the two
bodies in contact: on a ground of lateral friction 1 the object's own coefficient acts.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import yourdfpy
from lxml import etree

from cast_sim.errors import ExportError
from cast_sim.scene import Scene, SceneObject

URDF_DIR = "urdf"


def build_urdf(o: SceneObject, urdf_dir: Path, scene_dir: Path) -> yourdfpy.URDF:
    """The yourdfpy model of one object, mesh paths relative to ``urdf_dir``."""
    if o.mass is None or o.inertia is None or o.center_of_mass is None or not o.collision:
        raise ExportError(
            f"{o.name}: cannot write URDF without collision parts and mass properties "
            "(run compute_collision and compute_mass first, or call export())"
        )
    rel = Path(os.path.relpath(scene_dir, urdf_dir))
    com = np.eye(4)
    com[:3, 3] = np.asarray(o.center_of_mass, float)
    link = yourdfpy.Link(
        name=o.name,
        inertial=yourdfpy.Inertial(origin=com, mass=float(o.mass), inertia=np.asarray(o.inertia, float)),
        visuals=[
            yourdfpy.Visual(
                name=f"{o.name}_visual",
                origin=np.eye(4),
                geometry=yourdfpy.Geometry(mesh=yourdfpy.Mesh(filename=(rel / o.mesh_path()).as_posix())),
                material=yourdfpy.Material(
                    name=f"{o.name}_material", color=yourdfpy.Color(rgba=np.asarray(o.color, float))
                ),
            )
        ],
        collisions=[
            yourdfpy.Collision(
                name=f"{o.name}_collision_{k}",
                origin=np.eye(4),
                geometry=yourdfpy.Geometry(mesh=yourdfpy.Mesh(filename=(rel / path).as_posix())),
            )
            for k, path in enumerate(o.collision_paths())
        ],
    )
    robot = yourdfpy.Robot(name=o.name, links=[link])
    # yourdfpy passes every mesh path through its filename handler when writing; the default one
    # resolves it against mesh_dir (writing an absolute path, into the temporary export folder) or
    # the working directory (warning "Unable to resolve filename"). Write the paths as given.
    return yourdfpy.URDF(
        robot=robot, build_scene_graph=False, load_meshes=False,
        filename_handler=yourdfpy.filename_handler_null,
    )


def urdf_xml(o: SceneObject, urdf_dir: Path, scene_dir: Path) -> etree._ElementTree:
    """The URDF document of one object: :func:`build_urdf` plus the link's contact friction.

    URDF itself has no friction; PyBullet (and Gazebo-style loaders) read
    ``<contact><lateral_friction value=.../></contact>`` inside the link.
    """
    tree = build_urdf(o, urdf_dir, scene_dir).write_xml()
    link = tree.getroot().find("link")
    contact = etree.SubElement(link, "contact")
    etree.SubElement(contact, "lateral_friction", value=repr(float(o.friction)))
    return tree


def _unresolved_meshes(path: Path, model: yourdfpy.URDF) -> list[str]:
    """Mesh file names of ``model`` that do not exist relative to the URDF file at ``path``."""
    names = [
        g.geometry.mesh.filename
        for link in model.robot.links
        for g in [*link.visuals, *link.collisions]
        if g.geometry is not None and g.geometry.mesh is not None
    ]
    return [n for n in names if not (path.parent / n).is_file()]


def write_urdfs(scene: Scene, out_dir: Path) -> list[str]:
    """Write and validate one URDF per object; returns their paths relative to ``out_dir``.

    The meshes must already be in ``out_dir`` (written by :func:`cast_sim.scene.save`).
    """
    out_dir = Path(out_dir)
    urdf_dir = out_dir / URDF_DIR
    urdf_dir.mkdir(parents=True, exist_ok=True)
    for stale in urdf_dir.glob("*.urdf"):
        stale.unlink()
    written = []
    for o in scene.objects:
        path = urdf_dir / f"{o.name}.urdf"
        urdf_xml(o, urdf_dir, out_dir).write(str(path), xml_declaration=True, pretty_print=True)
        check = yourdfpy.URDF.load(
            str(path), build_scene_graph=False, load_meshes=False,
            filename_handler=yourdfpy.filename_handler_null,
        )
        if not check.validate():
            raise ExportError(f"{path}: yourdfpy rejects the written URDF: {'; '.join(check.errors)}")
        if missing := _unresolved_meshes(path, check):
            raise ExportError(
                f"{path}: mesh file(s) {', '.join(missing)} do not exist relative to the URDF "
                "(write the meshes with cast_sim.scene.save before the URDFs)"
            )
        written.append(f"{URDF_DIR}/{o.name}.urdf")
    return written
