"""URDF writer (yourdfpy): one ``urdf/<name>.urdf`` per object.

Robot name = link name = object name; the link frame is the object frame. The link
carries the explicit inertial (mass, centre of mass, full inertia tensor), the visual
mesh with its material colour and one collision element per convex part. The URDF has
no world pose: the manifest's ``world_from_object`` places it (a floating base). Load it
in PyBullet with ``flags=URDF_USE_INERTIA_FROM_FILE``, or PyBullet recomputes the
inertia from the hulls.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import yourdfpy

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
    return yourdfpy.URDF(robot=robot, build_scene_graph=False, load_meshes=False, mesh_dir=str(urdf_dir))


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
        model = build_urdf(o, urdf_dir, out_dir)
        path = urdf_dir / f"{o.name}.urdf"
        model.write_xml_file(str(path))
        check = yourdfpy.URDF.load(
            str(path), build_scene_graph=False, load_meshes=False, mesh_dir=str(urdf_dir)
        )
        if not check.validate():
            raise ExportError(f"{path}: yourdfpy rejects the written URDF: {'; '.join(check.errors)}")
        written.append(f"{URDF_DIR}/{o.name}.urdf")
    return written
