"""MJCF export, Menagerie conventions: per-object model files, the assembled scene.xml, the
``input`` camera's intrinsics (rendered pixel for pixel), sRGB textures; and the visual-mesh
simplification of :mod:`cast_sim.export.visual_mesh`."""

from __future__ import annotations

import json
import re
from pathlib import Path

import mujoco
import numpy as np
import pytest
import synth
import trimesh
from PIL import Image

from cast_sim.export.mjcf import MJCF_FILE, object_mjcf_path, write_mjcf
from cast_sim.export.visual_mesh import MAX_DEVIATION, simplify_visual_mesh, surface_deviation, weld
from cast_sim.scene import Camera, Scene, SceneObject, load, save

GEOM = int(mujoco.mjtObj.mjOBJ_GEOM)


def _objects(scene_dir: Path) -> list[dict]:
    return json.loads((scene_dir / "scene.json").read_text())["objects"]


def _no_warnings(data: mujoco.MjData) -> list[int]:
    return [w.number for w in data.warning]


def _segmentation(model: mujoco.MjModel, width: int, height: int, key: str | None = "initial") -> np.ndarray:
    """Geom id per pixel (-1 = background) rendered through ``input``."""
    model.vis.global_.offwidth = max(model.vis.global_.offwidth, width)
    model.vis.global_.offheight = max(model.vis.global_.offheight, height)
    data = mujoco.MjData(model)
    if key is not None:
        mujoco.mj_resetDataKeyframe(model, data, model.key(key).id)
    mujoco.mj_forward(model, data)
    with mujoco.Renderer(model, height, width) as renderer:
        renderer.enable_segmentation_rendering()
        renderer.update_scene(data, camera="input")
        seg = renderer.render()
    return np.where(seg[..., 1] == GEOM, seg[..., 0], -1)


def _pinhole_ids(meshes: list[trimesh.Trimesh], cam: Camera, width: int, height: int) -> np.ndarray:
    """Index of the first world-frame mesh hit by the ray through each pixel centre (-1 = none),
    with the OpenCV pinhole model of ``cam`` scaled to ``width`` x ``height``."""
    import open3d as o3d

    rc = o3d.t.geometry.RaycastingScene()
    for m in meshes:
        rc.add_triangles(o3d.core.Tensor(np.asarray(m.vertices, np.float32)),
                         o3d.core.Tensor(np.asarray(m.faces, np.uint32)))
    sx, sy = width / cam.width, height / cam.height
    v, u = np.mgrid[0:height, 0:width]
    rays_cam = np.stack([(u + 0.5 - cam.cx * sx) / (cam.fx * sx), (v + 0.5 - cam.cy * sy) / (cam.fy * sy),
                         np.ones(u.shape)], axis=-1).reshape(-1, 3)
    dirs = rays_cam @ cam.world_from_camera[:3, :3].T
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    origin = np.broadcast_to(cam.world_from_camera[:3, 3], dirs.shape)
    hit = rc.cast_rays(o3d.core.Tensor(np.concatenate([origin, dirs], axis=1).astype(np.float32)))
    ids = hit["geometry_ids"].numpy().astype(np.int64).reshape(height, width)
    ids[ids == rc.INVALID_ID] = -1
    return ids


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / max((a | b).sum(), 1))


# ------------------------------------------------------------------ per-object model files


def test_each_object_model_compiles_on_its_own(exported_example: Path) -> None:
    scene_model = mujoco.MjModel.from_xml_path(str(exported_example / MJCF_FILE))
    for o in _objects(exported_example):
        name = o["name"]
        path = exported_example / "objects" / name / f"{name}.xml"
        text = path.read_text()
        # Asset paths are relative to the object's folder; textures are declared sRGB.
        assert 'file="visual.obj"' in text and "objects/" not in text, name
        assert all(cs == "linear" for cs in re.findall(r'<texture[^>]*colorspace="(\w+)"', text)), name
        m = mujoco.MjModel.from_xml_path(str(path))
        assert m.nbody == 2 and m.body(1).name == name
        assert m.joint(f"{name}_joint").type[0] == mujoco.mjtJoint.mjJNT_FREE
        assert m.body(name).mass[0] == pytest.approx(o["mass"], rel=1e-5)  # 6 digits in XML
        vis = m.geom(f"{name}_visual")
        assert vis.group[0] == 2 and vis.contype[0] == 0 and vis.conaffinity[0] == 0
        parts = [m.geom(g) for g in range(m.ngeom) if m.geom(g).name.startswith(f"{name}_collision_")]
        assert parts and all(p.group[0] == 3 for p in parts)
        # scene.xml is assembled from the same spec: same inertial, same meshes.
        body = scene_model.body(name)
        assert np.allclose(body.inertia, m.body(name).inertia) and np.allclose(body.ipos, m.body(name).ipos)
        for k in range(m.nmesh):
            mesh = m.mesh(k)
            assert scene_model.mesh(mesh.name).vertnum[0] == mesh.vertnum[0]
        assert [c.attrib for c in _classes(text)] == [{"class": "visual"}, {"class": "collision"}]


def _classes(text: str) -> list:
    import xml.etree.ElementTree as ET

    root = ET.fromstring(text)
    return list(root.find("default"))


def test_object_models_attach_into_a_foreign_scene_and_step_quietly(exported_example: Path) -> None:
    parent = mujoco.MjSpec()
    parent.worldbody.add_geom(name="ground", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[3, 3, 0.1])
    table = parent.worldbody.add_body(name="crate", pos=[-1.0, 0.0, 0.05])
    table.add_geom(type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.05, 0.05, 0.05])
    scene = load(exported_example)
    # The objects resting on the floor, at their scene poses, moved 1 m along x.
    on_floor = [o for o in scene.objects if abs(o.world_from_object[2, 3]) < 1e-9]
    assert len(on_floor) >= 2
    for o in on_floor:
        child = mujoco.MjSpec.from_file(str(exported_example / object_mjcf_path(o)))
        t = o.world_from_object
        frame = parent.worldbody.add_frame(pos=(t[:3, 3] + [1.0, 0, 0]).tolist(),
                                           quat=mujoco_quat(t[:3, :3]))
        parent.attach(child, prefix=f"{o.name}/", frame=frame)
    m = parent.compile()
    data = mujoco.MjData(m)
    mujoco.mj_forward(m, data)
    start = {o.name: data.body(f"{o.name}/{o.name}").xpos.copy() for o in on_floor}
    for _ in range(250):
        mujoco.mj_step(m, data)
    assert _no_warnings(data) == [0] * len(data.warning)
    for o in on_floor:
        assert m.geom(f"{o.name}/{o.name}_visual").group[0] == 2
        assert np.linalg.norm(data.body(f"{o.name}/{o.name}").xpos - start[o.name]) < 5e-3, o.name


def mujoco_quat(rotation: np.ndarray) -> list[float]:
    q = np.empty(4)
    mujoco.mju_mat2Quat(q, np.asarray(rotation, float).ravel())
    return q.tolist()


def test_an_object_model_can_be_included_from_another_folder(exported_example: Path, tmp_path: Path) -> None:
    name = _objects(exported_example)[0]["name"]
    included = (exported_example / "objects" / name / f"{name}.xml").resolve()
    host = tmp_path / "host.xml"
    host.write_text(
        f'<mujoco>\n  <include file="{included}"/>\n'
        '  <worldbody><geom name="ground" type="plane" size="1 1 0.1"/></worldbody>\n</mujoco>\n'
    )
    m = mujoco.MjModel.from_xml_path(str(host))
    assert m.body(name).id == 1 and m.geom(f"{name}_visual").id > 0


# ---------------------------------------------------------------------------- scene.xml


def test_scene_keeps_names_keyframe_camera_and_menagerie_visuals(exported_example: Path) -> None:
    text = (exported_example / MJCF_FILE).read_text()
    m = mujoco.MjModel.from_xml_path(str(exported_example / MJCF_FILE))
    scene = load(exported_example)
    names = {m.body(i).name for i in range(1, m.nbody)}
    assert names == set(scene.names)
    for o in scene.objects:
        assert m.joint(f"{o.name}_joint").type[0] == mujoco.mjtJoint.mjJNT_FREE
        assert m.geom(f"{o.name}_visual").bodyid[0] == m.body(o.name).id
        for k in range(len(o.collision)):
            assert m.geom(f"{o.name}_collision_{k}").bodyid[0] == m.body(o.name).id
    # No attach prefix or frame survives; exactly the scene's two classes.
    assert "/" not in "".join(re.findall(r'name="([^"]*)"', text)) and "<frame" not in text
    assert [c.attrib for c in _classes(text)] == [{"class": "visual"}, {"class": "collision"}]
    data = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, data, m.key("initial").id)
    mujoco.mj_forward(m, data)
    for o in scene.objects:
        assert np.allclose(data.body(o.name).xpos, o.world_from_object[:3, 3], atol=1e-8)
        assert np.allclose(data.body(o.name).xmat.reshape(3, 3), o.world_from_object[:3, :3], atol=1e-6)
    cam = m.camera("input")
    assert m.cam_sensorsize[cam.id][1] > 0  # intrinsics, not fovy
    assert np.allclose(m.cam_resolution[cam.id], [scene.camera.width, scene.camera.height])
    assert m.cam_fovy[cam.id] == pytest.approx(scene.camera.fovy_deg, rel=1e-5)
    # Menagerie's scene look: soft headlight, haze, skybox; photo textures pass through.
    assert np.allclose(m.vis.headlight.diffuse, 0.6) and np.allclose(m.vis.headlight.specular, 0)
    assert np.allclose(m.vis.rgba.haze, [0.15, 0.25, 0.35, 1])
    assert mujoco.mjtTexture.mjTEXTURE_SKYBOX in set(m.tex_type)
    assert re.findall(r'<texture[^>]*colorspace="linear"[^>]*name="(\w+)_texture"', text) == scene.names


def test_input_camera_render_matches_the_photo_masks(exported_example: Path) -> None:
    scene = load(exported_example)
    cam = scene.camera
    m = mujoco.MjModel.from_xml_path(str(exported_example / MJCF_FILE))
    ids = _segmentation(m, cam.width, cam.height)
    pinhole = _pinhole_ids([o.world_mesh for o in scene.objects], cam, cam.width, cam.height)
    masks = np.asarray(Image.open(exported_example / "masks.png"))
    report = {}
    for i, o in enumerate(scene.objects):
        rendered = ids == m.geom(f"{o.name}_visual").id
        mask = masks == o.mask_id
        iou_projection, iou_mask = _iou(rendered, pinhole == i), _iou(rendered, mask)
        offset = np.abs(np.argwhere(rendered).mean(axis=0) - np.argwhere(mask).mean(axis=0)).max()
        report[o.name] = (round(iou_projection, 4), round(iou_mask, 4), round(float(offset), 2))
        # The render is the photo's pinhole projection of the exported meshes, pixel for pixel.
        assert iou_projection >= 0.99, report
        # ... and the reconstruction's silhouette is the photo's: the input masks (IoU 0.95 or
        # more for every object), with the objects centred on them.
        assert iou_mask >= 0.95 and offset < 1.0, report
    print("IoU (render vs pinhole, render vs masks, centroid offset px):", report)


def _box_scene(cam: Camera, points: list[np.ndarray], size: float = 0.012) -> Scene:
    objects = []
    for k, p in enumerate(points):
        box = trimesh.creation.box((size, size, size))
        pose = np.eye(4)
        pose[:3, 3] = p
        m = 1000 * size**3
        objects.append(SceneObject(
            f"box_{k}", "box", k + 1, box, pose, pose, collision=(box,), collision_method="convex", mass=m,
            center_of_mass=np.zeros(3), inertia=np.eye(3) * m * size**2 / 6, color=(0.8, 0.3, 0.2, 1.0),
        ))
    return Scene(camera=cam, objects=tuple(objects))


def test_input_camera_keeps_an_off_centre_principal_point(tmp_path: Path) -> None:
    w, h = 320, 240
    wfc = synth.look_at(np.array([0.6, -0.4, 0.5]), np.array([0.0, 0.0, 0.05]))
    cam = Camera(w, h, fx=300.0, fy=280.0, cx=0.3 * w, cy=0.62 * h, world_from_camera=wfc)
    # Three points seen near the image's left edge, centre and right edge.
    camera_from_world = np.linalg.inv(wfc)
    targets = [(20, 40), (150, 150), (290, 200)]
    points = []
    for u, v in targets:
        ray = np.array([(u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy, 1.0]) * 0.6  # above the floor
        points.append(wfc[:3, :3] @ ray + wfc[:3, 3])
    scene = _box_scene(cam, points)
    save(scene, tmp_path, meshes=True)
    write_mjcf(scene, tmp_path)
    m = mujoco.MjModel.from_xml_path(str(tmp_path / MJCF_FILE))
    for scale in (1.0, 0.5):  # the photo's resolution, and the preview's smaller one
        rw, rh = int(w * scale), int(h * scale)
        ids = _segmentation(m, rw, rh)
        pinhole = _pinhole_ids([o.world_mesh for o in scene.objects], cam, rw, rh)
        for k, o in enumerate(scene.objects):
            rendered = ids == m.geom(f"{o.name}_visual").id
            assert rendered.any(), (o.name, scale)
            assert _iou(rendered, pinhole == k) >= 0.95, (o.name, scale)
            # The rendered centre of the box is where the pinhole model projects its centre.
            pc = camera_from_world[:3, :3] @ points[k] + camera_from_world[:3, 3]
            uv = (cam.K @ pc)[:2] / pc[2] * scale
            centre = np.argwhere(rendered).mean(axis=0)[::-1] + 0.5
            assert np.allclose(centre, uv, atol=0.35 * max(1.0, 1 / scale)), (o.name, scale, centre, uv)
            # ... and not where a centred principal point would put it.
            centred = (np.array([cam.fx, cam.fy]) * pc[:2] / pc[2] + [w / 2, h / 2]) * scale
            assert np.linalg.norm(centre - centred) > 10 * scale


# ---------------------------------------------------------------------------- visual mesh


def test_weld_merges_duplicates_but_keeps_uv_seams() -> None:
    box = trimesh.creation.box((0.1, 0.1, 0.1))
    soup = trimesh.Trimesh(box.vertices[box.faces].reshape(-1, 3), np.arange(36).reshape(12, 3), process=False)
    welded = weld(soup)
    assert len(welded.vertices) == 8 and len(welded.faces) == 12 and welded.is_watertight
    assert welded.volume == pytest.approx(1e-3)
    # Per-corner UVs (a soup atlas): every corner keeps its own UV, nothing merges.
    uv = np.random.default_rng(0).random((36, 2))
    textured = soup.copy()
    textured.visual = trimesh.visual.TextureVisuals(uv=uv)
    kept = weld(textured)
    assert len(kept.vertices) == 36 and np.allclose(kept.visual.uv, uv)
    # Same UV on coincident corners: those merge.
    shared = soup.copy()
    shared.visual = trimesh.visual.TextureVisuals(uv=np.zeros((36, 2)))
    assert len(weld(shared).vertices) == 8


def test_simplify_decimates_within_tolerance_and_stays_watertight() -> None:
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=0.05)  # 5120 faces
    out = simplify_visual_mesh(sphere)
    assert out.decimated and out.faces_before == 5120 and len(out.mesh.faces) < 5120 // 2
    assert out.mesh.is_watertight and out.mesh.is_volume
    assert 0 < out.max_deviation <= MAX_DEVIATION
    assert surface_deviation(sphere, out.mesh) <= MAX_DEVIATION
    # A tolerance no decimation meets: the welded mesh, the same surface.
    exact = simplify_visual_mesh(sphere, tolerance=1e-9)
    assert not exact.decimated and len(exact.mesh.faces) == 5120 and exact.max_deviation == 0.0


def test_the_example_bowl_holds_a_ball_dropped_into_it(exported_example: Path) -> None:
    """A container keeps its floor: a ball dropped into the exported bowl comes to rest on
    the bowl's floor, inside its rim, not on the table under a ring."""
    scene = load(exported_example)
    bowl = scene.object("bowl_0")
    spec = mujoco.MjSpec()
    spec.worldbody.add_geom(name="ground", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[3, 3, 0.1])
    t = bowl.world_from_object
    frame = spec.worldbody.add_frame(pos=t[:3, 3].tolist(), quat=mujoco_quat(t[:3, :3]))
    spec.attach(mujoco.MjSpec.from_file(str(exported_example / object_mjcf_path(bowl))), prefix="b/", frame=frame)
    lo, hi = bowl.world_mesh.bounds
    centre = bowl.world_mesh.centroid
    radius = 0.015
    ball = spec.worldbody.add_body(name="ball", pos=[centre[0], centre[1], hi[2] + 0.05])
    ball.add_freejoint()
    ball.add_geom(type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[radius, 0, 0], density=1000.0)
    m = spec.compile()
    data = mujoco.MjData(m)
    for _ in range(int(1.5 / m.opt.timestep)):
        mujoco.mj_step(m, data)
    assert _no_warnings(data) == [0] * len(data.warning)
    rest = data.body("ball").xpos
    rim = 0.5 * min(hi[0] - lo[0], hi[1] - lo[1])
    assert np.linalg.norm(rest[:2] - centre[:2]) < rim - radius, rest
    assert radius + 0.003 < rest[2] < hi[2], rest  # on the bowl's floor, above the table
    assert np.linalg.norm(data.body("ball").cvel[3:]) < 0.05  # still rolling a little, not falling
