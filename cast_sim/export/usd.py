"""USD writer (pxr + UsdPhysics): ``scene.usda`` for Isaac Sim and any UsdPhysics engine.

Z up, metres, kilograms. ``/World/PhysicsScene`` holds gravity; ``/World/ground`` is a
static thin box collider whose top face is z = 0. Each object is an Xform
``/World/<prim name>`` at ``world_from_object`` with RigidBodyAPI and MassAPI (mass,
centre of mass, principal moments and axes from the eigen-decomposition of the inertia
tensor), a ``visual`` mesh with a UsdPreviewSurface (baked texture when there is one)
and its convex parts as ``collision_<k>`` meshes (purpose guide, CollisionAPI,
MeshCollisionAPI ``convexHull``). Object names are slugs that may contain ``-`` or start
with a digit, which USD prim names cannot: :func:`prim_name` maps them.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import trimesh
from pxr import Gf, Sdf, UsdGeom, UsdPhysics, UsdShade, Vt
from scipy.spatial.transform import Rotation

from cast_sim.errors import ExportError
from cast_sim.export.options import ExportOptions
from cast_sim.scene import Scene, SceneObject

USD_FILE = "scene.usda"
_GROUND_THICKNESS = 0.1


def prim_name(name: str) -> str:
    """A valid USD prim name for an object name (``-`` -> ``_``, ``_`` prefix before a digit)."""
    n = re.sub(r"[^A-Za-z0-9_]", "_", name)
    return f"_{n}" if n[0].isdigit() else n


def principal_axes(inertia: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(principal moments, rotation whose columns are the principal axes, det +1)."""
    moments, axes = np.linalg.eigh(0.5 * (inertia + inertia.T))
    if np.linalg.det(axes) < 0:
        axes[:, 2] *= -1
    return np.clip(moments, 0.0, None), axes


def _quatf(rotation: np.ndarray) -> Gf.Quatf:
    x, y, z, w = Rotation.from_matrix(rotation).as_quat()  # SciPy xyzw -> USD (w, (x, y, z))
    return Gf.Quatf(float(w), Gf.Vec3f(float(x), float(y), float(z)))


def _quatd(rotation: np.ndarray) -> Gf.Quatd:
    x, y, z, w = Rotation.from_matrix(rotation).as_quat()
    return Gf.Quatd(float(w), Gf.Vec3d(float(x), float(y), float(z)))


def _define_mesh(stage, path: Sdf.Path, mesh: trimesh.Trimesh) -> UsdGeom.Mesh:
    prim = UsdGeom.Mesh.Define(stage, path)
    prim.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(np.asarray(mesh.vertices, np.float32)))
    prim.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(np.full(len(mesh.faces), 3, np.int32)))
    prim.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(np.asarray(mesh.faces, np.int32).ravel()))
    prim.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
    prim.CreateOrientationAttr(UsdGeom.Tokens.rightHanded)
    lo, hi = mesh.bounds
    prim.CreateExtentAttr([Gf.Vec3f(*map(float, lo)), Gf.Vec3f(*map(float, hi))])
    return prim


def _material(stage, path: Sdf.Path, o: SceneObject) -> UsdShade.Material:
    mat = UsdShade.Material.Define(stage, path)
    shader = UsdShade.Shader.Define(stage, path.AppendChild("surface"))
    shader.CreateIdAttr("UsdPreviewSurface")
    shader.CreateInput("roughness", Sdf.ValueTypeNames.Float).Set(0.7)
    shader.CreateInput("metallic", Sdf.ValueTypeNames.Float).Set(0.0)
    if o.texture is not None:
        reader = UsdShade.Shader.Define(stage, path.AppendChild("st_reader"))
        reader.CreateIdAttr("UsdPrimvarReader_float2")
        reader.CreateInput("varname", Sdf.ValueTypeNames.Token).Set("st")
        tex = UsdShade.Shader.Define(stage, path.AppendChild("texture"))
        tex.CreateIdAttr("UsdUVTexture")
        tex.CreateInput("file", Sdf.ValueTypeNames.Asset).Set(f"./objects/{o.name}/texture.png")
        tex.CreateInput("sourceColorSpace", Sdf.ValueTypeNames.Token).Set("sRGB")
        tex.CreateInput("st", Sdf.ValueTypeNames.Float2).ConnectToSource(reader.ConnectableAPI(), "result")
        tex.CreateOutput("rgb", Sdf.ValueTypeNames.Float3)
        shader.CreateInput("diffuseColor", Sdf.ValueTypeNames.Color3f).ConnectToSource(
            tex.ConnectableAPI(), "rgb"
        )
    else:
        shader.CreateInput("diffuseColor", Sdf.ValueTypeNames.Color3f).Set(Gf.Vec3f(*o.color[:3]))
    mat.CreateSurfaceOutput().ConnectToSource(shader.ConnectableAPI(), "surface")
    return mat


def _physics_material(stage, path: Sdf.Path, friction: float) -> UsdShade.Material:
    mat = UsdShade.Material.Define(stage, path)
    api = UsdPhysics.MaterialAPI.Apply(mat.GetPrim())
    api.CreateStaticFrictionAttr(float(friction))
    api.CreateDynamicFrictionAttr(float(friction))
    api.CreateRestitutionAttr(0.0)
    return mat


def _bind_physics(prim, material: UsdShade.Material) -> None:
    UsdShade.MaterialBindingAPI.Apply(prim).Bind(
        material, UsdShade.Tokens.weakerThanDescendants, "physics"
    )


def _add_object(stage, o: SceneObject) -> None:
    if o.mass is None or o.inertia is None or o.center_of_mass is None or not o.collision:
        raise ExportError(
            f"{o.name}: cannot write USD without collision parts and mass properties "
            "(run compute_collision and compute_mass first, or call export())"
        )
    root = Sdf.Path("/World").AppendChild(prim_name(o.name))
    xform = UsdGeom.Xform.Define(stage, root)
    t = o.world_from_object
    xform.AddTranslateOp(UsdGeom.XformOp.PrecisionDouble).Set(Gf.Vec3d(*map(float, t[:3, 3])))
    xform.AddOrientOp(UsdGeom.XformOp.PrecisionDouble).Set(_quatd(t[:3, :3]))
    prim = xform.GetPrim()
    prim.SetCustomDataByKey("cast_sim:name", o.name)
    UsdPhysics.RigidBodyAPI.Apply(prim)
    mass = UsdPhysics.MassAPI.Apply(prim)
    moments, axes = principal_axes(np.asarray(o.inertia, float))
    mass.CreateMassAttr(float(o.mass))
    mass.CreateCenterOfMassAttr(Gf.Vec3f(*map(float, o.center_of_mass)))  # type: ignore[arg-type]
    mass.CreateDiagonalInertiaAttr(Gf.Vec3f(*map(float, moments)))
    mass.CreatePrincipalAxesAttr(_quatf(axes))

    visual = _define_mesh(stage, root.AppendChild("visual"), o.mesh)
    visual.CreateDisplayColorPrimvar(UsdGeom.Tokens.constant).Set([Gf.Vec3f(*o.color[:3])])
    uv = getattr(o.mesh.visual, "uv", None)
    if o.texture is not None and uv is not None and len(uv) == len(o.mesh.vertices):
        st = UsdGeom.PrimvarsAPI(visual).CreatePrimvar(
            "st", Sdf.ValueTypeNames.TexCoord2fArray, UsdGeom.Tokens.vertex
        )
        st.Set(Vt.Vec2fArray.FromNumpy(np.asarray(uv, np.float32)))
    mat = _material(stage, root.AppendChild("looks").AppendChild("material"), o)
    UsdShade.MaterialBindingAPI.Apply(visual.GetPrim()).Bind(mat)

    phys = _physics_material(stage, root.AppendChild("looks").AppendChild("physics"), o.friction)
    for k, part in enumerate(o.collision):
        col = _define_mesh(stage, root.AppendChild(f"collision_{k}"), part)
        col.CreatePurposeAttr(UsdGeom.Tokens.guide)
        UsdPhysics.CollisionAPI.Apply(col.GetPrim())
        UsdPhysics.MeshCollisionAPI.Apply(col.GetPrim()).CreateApproximationAttr(
            UsdPhysics.Tokens.convexHull
        )
        _bind_physics(col.GetPrim(), phys)


def write_usd(scene: Scene, out_dir: Path, options: ExportOptions = ExportOptions()) -> Path:
    """Write ``scene.usda`` (textures referenced relative to ``out_dir``); returns its path."""
    from pxr import Usd

    path = Path(out_dir) / USD_FILE
    stage = Usd.Stage.CreateNew(str(path))
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z)
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    UsdPhysics.SetStageKilogramsPerUnit(stage, 1.0)
    world = UsdGeom.Xform.Define(stage, "/World")
    stage.SetDefaultPrim(world.GetPrim())

    physics = UsdPhysics.Scene.Define(stage, "/World/PhysicsScene")
    g = np.asarray(scene.gravity, float)
    g_norm = float(np.linalg.norm(g))
    physics.CreateGravityDirectionAttr(Gf.Vec3f(*map(float, g / g_norm)) if g_norm > 0 else Gf.Vec3f(0, 0, -1))
    physics.CreateGravityMagnitudeAttr(g_norm)

    ground = UsdGeom.Cube.Define(stage, "/World/ground")
    ground.CreateSizeAttr(1.0)
    ground.AddTranslateOp().Set(Gf.Vec3d(0.0, 0.0, -_GROUND_THICKNESS / 2))
    ground.AddScaleOp().Set(Gf.Vec3f(2 * options.floor_size, 2 * options.floor_size, _GROUND_THICKNESS))
    ground.CreateDisplayColorAttr([Gf.Vec3f(0.5, 0.5, 0.5)])
    UsdPhysics.CollisionAPI.Apply(ground.GetPrim())  # no RigidBodyAPI: a static collider
    _bind_physics(ground.GetPrim(), _physics_material(stage, Sdf.Path("/World/ground_physics"), options.friction))

    used: set[str] = set()
    for o in scene.objects:
        pn = prim_name(o.name)
        if pn in used:
            raise ExportError(f"{o.name}: USD prim name {pn!r} collides with another object's; rename one")
        used.add(pn)
        _add_object(stage, o)
    stage.GetRootLayer().Save()
    return path
