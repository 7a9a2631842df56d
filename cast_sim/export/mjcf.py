"""MJCF writer (MuJoCo MjSpec): ``scene.xml`` with floor, light, ``input`` camera and objects.

Naming contract (the validator relies on it): body ``<name>`` (body frame = object frame)
with a free joint ``<name>_joint``; mesh assets and geoms ``<name>_visual`` (class
``visual``) and ``<name>_collision_<k>`` (class ``collision``); an explicit inertial per
body; keyframe ``initial`` with the corrected poses; floor plane ``floor`` at z = 0;
camera ``input``. Mesh paths are relative to the scene folder.

Solver choices, for quiet resting contacts of stacked convex meshes:
``implicitfast`` integration (stable with the stiff contacts of light objects), elliptic
friction cones with ``impratio`` 10 (less creep on sloped supports than pyramidal cones),
the Newton solver with generous iterations (contacts converge every step instead of
buzzing), timestep 2 ms.
"""

from __future__ import annotations

from pathlib import Path

import mujoco
import numpy as np
from scipy.spatial.transform import Rotation

from cast_sim.errors import ExportError
from cast_sim.export.options import ExportOptions
from cast_sim.scene import Camera, Scene, SceneObject

MJCF_FILE = "scene.xml"
TIMESTEP = 0.002
_TORSIONAL, _ROLLING = 0.005, 0.0001  # MuJoCo's default torsional / rolling friction
_MAX_OFFSCREEN = 4096

# MuJoCo cameras look along -z with y up; OpenCV cameras look along +z with y down.
_OPENCV_FROM_MUJOCO_CAMERA = np.diag([1.0, -1.0, -1.0])


def quat_wxyz(rotation: np.ndarray) -> list[float]:
    """Unit quaternion (w, x, y, z) of a 3x3 rotation (SciPy is x, y, z, w: converted here)."""
    x, y, z, w = Rotation.from_matrix(rotation).as_quat()
    return [float(w), float(x), float(y), float(z)]


def full_inertia(inertia: np.ndarray) -> list[float]:
    """MuJoCo ``fullinertia`` order: ixx, iyy, izz, ixy, ixz, iyz."""
    i = np.asarray(inertia, float)
    return [i[0, 0], i[1, 1], i[2, 2], i[0, 1], i[0, 2], i[1, 2]]


def input_camera_pose(camera: Camera) -> tuple[list[float], list[float]]:
    """(pos, quat wxyz) of the MuJoCo camera that sees what the OpenCV camera saw."""
    world_from_mj = camera.world_from_camera[:3, :3] @ _OPENCV_FROM_MUJOCO_CAMERA
    return camera.world_from_camera[:3, 3].tolist(), quat_wxyz(world_from_mj)


def _check_ready(o: SceneObject) -> None:
    missing = [
        f for f, v in (("collision", o.collision), ("mass", o.mass), ("inertia", o.inertia),
                       ("center_of_mass", o.center_of_mass)) if v is None or (f == "collision" and not v)
    ]  # fmt: skip
    if missing:
        raise ExportError(
            f"{o.name}: cannot write MJCF without {', '.join(missing)} (run compute_collision and "
            "compute_mass first, or call export())"
        )


def build_spec(scene: Scene, out_dir: Path, options: ExportOptions = ExportOptions()) -> mujoco.MjSpec:
    """The MjSpec of ``scene``, its mesh/texture paths relative to ``out_dir``.

    The meshes (``objects/<name>/visual.obj``, ``collision_<k>.obj``, ``texture.png``)
    must already be in ``out_dir`` (written by :func:`cast_sim.scene.save`).
    """
    for o in scene.objects:
        _check_ready(o)
    spec = mujoco.MjSpec()
    spec.modelname = "cast_sim_scene"
    spec.modelfiledir = str(Path(out_dir).resolve())
    spec.meshdir = "."
    spec.texturedir = "."
    spec.compiler.degree = False
    # Reconstructed parts can be tiny (a few mm): keep them simulable instead of failing.
    spec.compiler.boundmass = 1e-4
    spec.compiler.boundinertia = 1e-9

    opt = spec.option
    opt.timestep = TIMESTEP
    opt.gravity = list(scene.gravity)
    opt.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    opt.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
    opt.impratio = 10.0
    opt.solver = mujoco.mjtSolver.mjSOL_NEWTON
    opt.iterations = 100
    opt.ls_iterations = 50

    cam = scene.camera
    spec.visual.global_.offwidth = int(min(max(cam.width, 640), _MAX_OFFSCREEN))
    spec.visual.global_.offheight = int(min(max(cam.height, 480), _MAX_OFFSCREEN))

    main = spec.default
    visual = spec.add_default("visual", main)
    visual.geom.type = mujoco.mjtGeom.mjGEOM_MESH
    visual.geom.group = 2
    visual.geom.contype = 0
    visual.geom.conaffinity = 0
    visual.geom.density = 0.0
    visual.geom.mass = 0.0
    collision = spec.add_default("collision", main)
    collision.geom.type = mujoco.mjtGeom.mjGEOM_MESH
    collision.geom.group = 3
    collision.geom.friction = [options.friction, _TORSIONAL, _ROLLING]

    grid = spec.add_texture(
        name="floor_grid", type=mujoco.mjtTexture.mjTEXTURE_2D, builtin=mujoco.mjtBuiltin.mjBUILTIN_CHECKER,
        rgb1=[0.55, 0.55, 0.55], rgb2=[0.45, 0.45, 0.45], width=256, height=256,
    )
    floor_mat = spec.add_material(name="floor", texrepeat=[10, 10], texuniform=True)
    floor_mat.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = grid.name

    world = spec.worldbody
    world.add_light(
        name="sun", type=mujoco.mjtLightType.mjLIGHT_DIRECTIONAL, pos=[0, 0, 3], dir=[0.2, 0.3, -1.0],
        diffuse=[0.7, 0.7, 0.7], ambient=[0.3, 0.3, 0.3],
        castshadow=False,  # a directional shadow map over the floor speckles (shadow acne)
    )
    world.add_geom(
        name="floor", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[options.floor_size, options.floor_size, 0.05],
        material="floor", friction=[options.friction, _TORSIONAL, _ROLLING],
    )
    pos, quat = input_camera_pose(cam)
    # fovy reproduces the vertical field of view; an off-centre principal point is not
    # representable with fovy and is ignored (the preview shifts by cx - width/2 pixels).
    world.add_camera(name="input", pos=pos, quat=quat, fovy=cam.fovy_deg)

    qpos: list[float] = []
    for o in scene.objects:
        _add_object(spec, o)
        t = o.world_from_object
        qpos += [*t[:3, 3].tolist(), *quat_wxyz(t[:3, :3])]
    spec.add_key(name="initial", qpos=qpos)
    return spec


def _add_object(spec: mujoco.MjSpec, o: SceneObject) -> None:
    rgba = [1.0, 1.0, 1.0, 1.0] if o.texture is not None else list(o.color)
    mat = spec.add_material(name=f"{o.name}_material", rgba=rgba, specular=0.2, shininess=0.3)
    if o.texture is not None:
        tex = spec.add_texture(
            name=f"{o.name}_texture", type=mujoco.mjtTexture.mjTEXTURE_2D,
            file=f"objects/{o.name}/texture.png",
        )
        mat.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = tex.name
    # The visual mesh may be a triangle soup (texture atlas): shell inertia never fails on it.
    spec.add_mesh(
        name=f"{o.name}_visual", file=o.mesh_path(), inertia=mujoco.mjtMeshInertia.mjMESH_INERTIA_SHELL
    )
    for k, path in enumerate(o.collision_paths()):
        spec.add_mesh(
            name=f"{o.name}_collision_{k}", file=path, inertia=mujoco.mjtMeshInertia.mjMESH_INERTIA_CONVEX
        )

    t = o.world_from_object
    body = spec.worldbody.add_body(name=o.name, pos=t[:3, 3].tolist(), quat=quat_wxyz(t[:3, :3]))
    body.add_freejoint(name=f"{o.name}_joint")
    body.explicitinertial = True
    body.mass = float(o.mass)  # type: ignore[arg-type]
    body.ipos = np.asarray(o.center_of_mass, float).tolist()
    body.fullinertia = full_inertia(o.inertia)  # type: ignore[arg-type]
    visual = spec.find_default("visual")
    collision = spec.find_default("collision")
    body.add_geom(
        name=f"{o.name}_visual", default=visual, type=mujoco.mjtGeom.mjGEOM_MESH,
        meshname=f"{o.name}_visual", material=mat.name, group=2, contype=0, conaffinity=0,
        density=0.0, mass=0.0,
    )
    for k in range(len(o.collision)):
        body.add_geom(
            name=f"{o.name}_collision_{k}", default=collision, type=mujoco.mjtGeom.mjGEOM_MESH,
            meshname=f"{o.name}_collision_{k}", group=3, rgba=[*o.color[:3], 0.5],
            friction=[o.friction, _TORSIONAL, _ROLLING],
        )


def write_mjcf(scene: Scene, out_dir: Path, options: ExportOptions = ExportOptions()) -> Path:
    """Compile the scene's MjSpec (to catch errors here, not in the user's viewer) and write it.

    Returns:
        The path of ``scene.xml``.
    """
    out_dir = Path(out_dir)
    spec = build_spec(scene, out_dir, options)
    try:
        spec.compile()
        xml = spec.to_xml()
    except Exception as e:  # noqa: BLE001 - MuJoCo raises plain ValueError with its message
        raise ExportError(f"MuJoCo rejected the scene: {e}") from e
    path = out_dir / MJCF_FILE
    path.write_text(_explicit_xml(xml, spec))
    return path


def _explicit_xml(xml: str, spec: mujoco.MjSpec) -> str:
    """MuJoCo's writer drops values equal to its defaults; spell out the ones readers look for.

    The keyframe's qpos (equal to the bodies' poses, so omitted) and the visual class's zero
    density/mass. Re-indented with 2 spaces.
    """
    import xml.etree.ElementTree as ET

    root = ET.fromstring(xml)
    for key in root.iter("key"):
        if key.get("name") == "initial" and key.get("qpos") is None:
            qpos = spec.key("initial").qpos
            key.set("qpos", " ".join(f"{v:.9g}" for v in qpos))
    for default in root.iter("default"):
        if default.get("class") == "visual":
            geom = default.find("geom")
            if geom is not None:
                geom.set("density", "0")
                geom.set("mass", "0")
    ET.indent(root, space="  ")
    return ET.tostring(root, encoding="unicode") + "\n"
