"""Scene export: MJCF / URDF / USD round-trips, naming contract, quiet settling, appearance."""

from __future__ import annotations

import json
from pathlib import Path

import mujoco
import numpy as np
import pybullet
import pytest
import synth
import trimesh
import yourdfpy
from pxr import Usd, UsdGeom, UsdPhysics

from cast_sim.errors import ExportError, InputError
from cast_sim.export import CoacdOptions, ExportOptions, compute_mass, decompose_files, export
from cast_sim.export.mjcf import build_spec
from cast_sim.export.usd import prim_name
from cast_sim.scene import Camera, Scene, SceneObject, load

# Same values as test_collision.FAST: the session cache decomposes the mug once.
FAST = CoacdOptions(threshold=0.1, resolution=500, mcts_iterations=30, mcts_nodes=8, mcts_max_depth=2)
COLOURS = {"box_0": (200, 60, 50), "mug_1": (50, 90, 200)}


def make_scene() -> Scene:
    """A box and a mug resting on z = 0, seen by a camera, with a ray-cast photo and masks."""
    box = trimesh.creation.box((0.12, 0.08, 0.06))
    box.apply_translation((0, 0, 0.03))
    placed = {"box_0": (box, (0.0, -0.08), 0.3, "box"), "mug_1": (synth.mug(), (0.02, 0.09), 1.0, "mug")}
    objects, world = [], []
    for i, (name, (mesh, xy, yaw, label)) in enumerate(placed.items()):
        pose = trimesh.transformations.rotation_matrix(yaw, (0, 0, 1))
        pose[:2, 3] = xy
        objects.append(SceneObject(name, label, i + 1, mesh, pose, pose))
        world.append(mesh.copy().apply_transform(pose))
    wfc = synth.orbit_camera(35, 180, 0.6)
    r = synth.render(world, list(COLOURS.values()), wfc, width=160, height=120)
    cam = Camera(160, 120, r.K[0, 0], r.K[1, 1], r.K[0, 2], r.K[1, 2], wfc)
    return Scene(camera=cam, objects=tuple(objects), photo=r.rgb, masks=r.masks, depth=r.depth)


@pytest.fixture(scope="module")
def exported(tmp_path_factory: pytest.TempPathFactory):
    out = tmp_path_factory.mktemp("export") / "scene"
    return export(make_scene(), out, options=ExportOptions(coacd=FAST, texture_size=256))


def test_files_listed_and_scene_json_reloads(exported) -> None:
    out = exported.out_dir
    files = exported.scene.files
    assert files["mjcf"] == "scene.xml" and files["usd"] == "scene.usda" and files["preview"] == "preview.png"
    assert files["urdf"] == ["urdf/box_0.urdf", "urdf/mug_1.urdf"]
    for f in ["scene.xml", "scene.usda", "preview.png", *files["urdf"]]:
        assert (out / f).is_file(), f
    doc = json.loads((out / "scene.json").read_text())
    assert doc["files"]["urdf"] == files["urdf"]
    back = load(out)
    assert back.names == ["box_0", "mug_1"]
    box, mug = back.objects
    assert box.collision_method == "convex" and len(box.collision) == 1
    assert mug.collision_method == "profile" and len(mug.collision) > 2  # body, handle
    for a, b in zip(exported.scene.objects, back.objects, strict=True):
        assert a.mass == pytest.approx(b.mass)
        assert np.allclose(a.inertia, b.inertia) and np.allclose(a.center_of_mass, b.center_of_mass)
        assert b.texture is not None and b.texture.shape == (256, 256, 3)


def test_mass_properties_from_visual_mesh() -> None:
    scene = compute_mass(make_scene())
    box = scene.object("box_0")
    assert box.density == 150.0  # cardboard box, from the label table
    assert box.mass == pytest.approx(0.12 * 0.08 * 0.06 * 150.0)
    assert np.allclose(box.center_of_mass, [0, 0, 0.03], atol=1e-9)
    m, (a, b, c) = box.mass, (0.12, 0.08, 0.06)
    assert np.allclose(box.inertia, np.diag([m * (b * b + c * c), m * (a * a + c * c), m * (a * a + b * b)]) / 12)
    mug = scene.object("mug_1")
    assert mug.mass == pytest.approx(synth.mug().volume * mug.density)
    heavy = compute_mass(make_scene(), ExportOptions(density=1000.0, friction=0.5))
    assert all(o.density == 1000.0 and o.friction == 0.5 for o in heavy.objects)


def test_mjcf_file_equals_in_memory_model_and_follows_naming(exported) -> None:
    out = exported.out_dir
    from_file = mujoco.MjModel.from_xml_path(str(out / "scene.xml"))
    in_memory = build_spec(exported.scene, out, ExportOptions(coacd=FAST)).compile()
    for attr in ("nbody", "ngeom", "nmesh", "njnt", "nkey", "ncam"):
        assert getattr(from_file, attr) == getattr(in_memory, attr), attr
    for attr in ("body_mass", "body_inertia", "body_ipos", "geom_size", "key_qpos", "cam_pos", "cam_quat",
                 "geom_friction", "mesh_vertnum"):
        assert np.allclose(getattr(from_file, attr), getattr(in_memory, attr)), attr
    for attr in ("cam_intrinsic", "cam_sensorsize", "cam_resolution"):
        assert np.allclose(getattr(from_file, attr), getattr(in_memory, attr), rtol=1e-5), attr
    # Every object also has its own model file, beside its meshes, compiling on its own.
    for o in exported.scene.objects:
        alone = mujoco.MjModel.from_xml_path(str(out / "objects" / o.name / f"{o.name}.xml"))
        assert alone.nbody == 2 and alone.body(o.name).mass[0] == pytest.approx(o.mass, rel=1e-5)
        assert alone.ngeom == 1 + len(o.collision)

    m = from_file
    for o in exported.scene.objects:
        body = m.body(o.name)
        assert body.mass[0] == pytest.approx(o.mass)
        assert m.joint(f"{o.name}_joint").type[0] == mujoco.mjtJoint.mjJNT_FREE
        vis = m.geom(f"{o.name}_visual")
        assert vis.group[0] == 2 and vis.contype[0] == 0 and vis.conaffinity[0] == 0
        for k in range(len(o.collision)):
            col = m.geom(f"{o.name}_collision_{k}")
            assert col.group[0] == 3 and col.bodyid[0] == body.id
            assert m.mesh(f"{o.name}_collision_{k}").vertnum[0] <= 64
        # Principal moments of the exported inertia match the mesh tensor's eigenvalues.
        assert np.allclose(np.sort(body.inertia), np.linalg.eigvalsh(o.inertia), rtol=1e-6)
    key = m.key("initial")
    data = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, data, key.id)
    mujoco.mj_forward(m, data)
    for o in exported.scene.objects:
        assert np.allclose(data.body(o.name).xpos, o.world_from_object[:3, 3], atol=1e-9)
        assert np.allclose(data.body(o.name).xmat.reshape(3, 3), o.world_from_object[:3, :3], atol=1e-6)
    assert m.geom("floor").type[0] == mujoco.mjtGeom.mjGEOM_PLANE
    assert "  <worldbody>" in (out / "scene.xml").read_text()  # 2-space indentation


def test_input_camera_reproduces_the_photo_projection(exported) -> None:
    m = mujoco.MjModel.from_xml_path(str(exported.out_dir / "scene.xml"))
    data = mujoco.MjData(m)
    mujoco.mj_forward(m, data)
    cam = exported.scene.camera
    assert m.cam_fovy[m.camera("input").id] == pytest.approx(cam.fovy_deg, rel=1e-5)  # 6 digits in XML
    pos, rot = data.cam("input").xpos, data.cam("input").xmat.reshape(3, 3)
    camera_from_world = np.linalg.inv(cam.world_from_camera)
    for o in exported.scene.objects:
        p = o.world_mesh.centroid
        x, y, z = rot.T @ (p - pos)  # MuJoCo camera: looks along -z, y up
        f = cam.height / 2 / np.tan(np.radians(m.cam_fovy[0]) / 2)
        uv_mujoco = np.array([cam.width / 2 + f * x / -z, cam.height / 2 - f * y / -z])
        pc = camera_from_world[:3, :3] @ p + camera_from_world[:3, 3]
        uv_opencv = (cam.K @ pc)[:2] / pc[2]
        assert np.allclose(uv_mujoco, uv_opencv, atol=0.5)
    # The camera carries the photo's focal lengths and principal point (MuJoCo measures the
    # principal offset from the image centre, positive towards the left and the top).
    cid = m.camera("input").id
    sensor, intrinsic = m.cam_sensorsize[cid], m.cam_intrinsic[cid]
    px_per_m = np.array([cam.width, cam.height]) / sensor
    assert np.allclose(intrinsic[:2] * px_per_m, [cam.fx, cam.fy], rtol=1e-5)
    principal = np.array([cam.width, cam.height]) / 2 - intrinsic[2:] * px_per_m
    assert np.allclose(principal, [cam.cx, cam.cy], atol=1e-3)


def test_mjcf_steps_one_second_quietly(exported) -> None:
    m = mujoco.MjModel.from_xml_path(str(exported.out_dir / "scene.xml"))
    data = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, data, m.key("initial").id)
    start = {o.name: data.body(o.name).xpos.copy() for o in exported.scene.objects}
    mujoco.mj_forward(m, data)
    start = {name: data.body(name).xpos.copy() for name in start}
    for _ in range(int(round(1.0 / m.opt.timestep))):
        mujoco.mj_step(m, data)
    assert [w.number for w in data.warning] == [0] * len(data.warning)
    for name, p0 in start.items():
        assert np.linalg.norm(data.body(name).xpos - p0) < 5e-3, name


def test_urdfs_validate_and_load_in_pybullet_with_file_inertia(exported) -> None:
    out = exported.out_dir
    client = pybullet.connect(pybullet.DIRECT)
    try:
        for o, rel in zip(exported.scene.objects, exported.scene.files["urdf"], strict=True):
            path = out / rel
            model = yourdfpy.URDF.load(str(path), build_scene_graph=False, load_meshes=False,
                                       mesh_dir=str(path.parent))
            assert model.validate(), model.errors
            assert model.robot.name == o.name and model.robot.links[0].name == o.name
            assert len(model.robot.links[0].collisions) == len(o.collision)
            body = pybullet.loadURDF(str(path), flags=pybullet.URDF_USE_INERTIA_FROM_FILE,
                                     physicsClientId=client)
            mass, _, inertia, ipos, _ = pybullet.getDynamicsInfo(body, -1, physicsClientId=client)[:5]
            assert mass == pytest.approx(o.mass)
            assert np.allclose(np.sort(inertia), np.linalg.eigvalsh(o.inertia), rtol=1e-5)
            assert np.allclose(ipos, o.center_of_mass, atol=1e-9)
    finally:
        pybullet.disconnect(client)


def test_usd_reopens_with_physics_schemas(exported) -> None:
    stage = Usd.Stage.Open(str(exported.out_dir / "scene.usda"))
    assert UsdGeom.GetStageUpAxis(stage) == UsdGeom.Tokens.z
    assert UsdGeom.GetStageMetersPerUnit(stage) == 1.0
    assert UsdPhysics.GetStageKilogramsPerUnit(stage) == 1.0
    scenes = [p for p in stage.Traverse() if p.IsA(UsdPhysics.Scene)]
    assert len(scenes) == 1
    assert UsdPhysics.Scene(scenes[0]).GetGravityMagnitudeAttr().Get() == pytest.approx(9.81)
    ground = stage.GetPrimAtPath("/World/ground")
    assert ground.HasAPI(UsdPhysics.CollisionAPI) and not ground.HasAPI(UsdPhysics.RigidBodyAPI)
    for o in exported.scene.objects:
        prim = stage.GetPrimAtPath(f"/World/{prim_name(o.name)}")
        assert prim.HasAPI(UsdPhysics.RigidBodyAPI) and prim.HasAPI(UsdPhysics.MassAPI)
        mass = UsdPhysics.MassAPI(prim)
        assert mass.GetMassAttr().Get() == pytest.approx(o.mass)
        q = mass.GetPrincipalAxesAttr().Get()
        from scipy.spatial.transform import Rotation

        axes = Rotation.from_quat([*q.GetImaginary(), q.GetReal()]).as_matrix()
        moments = np.array(mass.GetDiagonalInertiaAttr().Get())
        assert np.allclose(axes @ np.diag(moments) @ axes.T, o.inertia, atol=1e-9)
        world = np.array(UsdGeom.Xformable(prim).ComputeLocalToWorldTransform(Usd.TimeCode.Default())).T
        assert np.allclose(world, o.world_from_object, atol=1e-6)
        parts = [c for c in prim.GetChildren() if c.GetName().startswith("collision_")]
        assert len(parts) == len(o.collision)
        for c in parts:
            assert c.HasAPI(UsdPhysics.CollisionAPI) and c.HasAPI(UsdPhysics.MeshCollisionAPI)
            assert UsdPhysics.MeshCollisionAPI(c).GetApproximationAttr().Get() == UsdPhysics.Tokens.convexHull
            assert UsdGeom.Imageable(c).GetPurposeAttr().Get() == UsdGeom.Tokens.guide
        visual = UsdGeom.Mesh(prim.GetChild("visual"))
        assert UsdGeom.PrimvarsAPI(visual).GetPrimvar("st").IsDefined()
        # The object comes from its own asset, referenced under the pose.
        asset = exported.out_dir / "objects" / o.name / f"{o.name}.usd"
        assert [a.layer.realPath for a in prim.GetPrimStack()][-1] == str(asset.resolve())
        tex = stage.GetPrimAtPath(prim.GetPath().AppendPath("Looks/material/texture"))
        assert tex.GetAttribute("inputs:sourceColorSpace").Get() == "sRGB"


def test_appearance_matches_the_photo(exported) -> None:
    for o in exported.scene.objects:
        expected = np.array(COLOURS[o.name]) / 255
        # Mean photo colour: the flat colour scaled by the renderer's shading (0.55-1).
        assert np.argmax(o.color[:3]) == np.argmax(expected), o.name
        assert o.texture is not None
    # The MuJoCo render from the input camera shows each object in its photo colour.
    from PIL import Image

    preview = np.asarray(Image.open(exported.out_dir / "preview.png").convert("RGB"))
    cam = exported.scene.camera
    assert preview.shape == (cam.height, 2 * cam.width + 4, 3)
    render = preview[:, cam.width + 4:]
    masks = exported.scene.masks
    for o in exported.scene.objects:
        inside = render[masks == o.mask_id].astype(float).mean(axis=0)
        assert np.argmax(inside) == np.argmax(COLOURS[o.name]), o.name


def test_unknown_format_lists_valid_ones(tmp_path: Path) -> None:
    with pytest.raises(ExportError, match="mjcf, urdf, usd, sdf"):
        export(make_scene(), tmp_path / "x", formats=("obj",))


def test_decompose_files_writes_compilable_folders(tmp_path: Path) -> None:
    a = trimesh.creation.box((0.10, 0.03, 0.03))
    a.apply_translation((0.05, 0.0, 0.015))
    b = trimesh.creation.box((0.03, 0.03, 0.08))
    b.apply_translation((0.015, 0.0, 0.04))
    bracket_path = tmp_path / "bracket.obj"  # concave, and cheap for CoACD
    a.union(b, engine="manifold").export(bracket_path)
    box_path = tmp_path / "crate.stl"
    trimesh.creation.box((0.2, 0.1, 0.1)).export(box_path)
    written = decompose_files([bracket_path, box_path], tmp_path / "out", ExportOptions(coacd=FAST))
    assert [p.name for p in written] == ["bracket.xml", "crate.xml"]
    for xml in written:
        model = mujoco.MjModel.from_xml_path(str(xml))
        parts = sorted(xml.parent.glob("collision_*.obj"))
        assert parts and model.nmesh == len(parts) + 1
        assert model.body_mass[1] > 0
    assert len(list((tmp_path / "out" / "crate").glob("collision_*.obj"))) == 1
    assert len(list((tmp_path / "out" / "bracket").glob("collision_*.obj"))) >= 2
    bad = tmp_path / "broken.obj"
    bad.write_text("this is not a mesh\n")
    with pytest.raises(InputError, match="broken.obj"):
        decompose_files([bad], tmp_path / "out2")
