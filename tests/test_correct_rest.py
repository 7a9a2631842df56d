"""A mug on a rimmed plate whose convex collision parts are bumpy: corrected, then settled in MuJoCo."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import synth
import trimesh
from scipy.spatial.transform import Rotation

from cast_sim.correct import correct
from cast_sim.export import ExportOptions, export
from cast_sim.scene import Camera, Scene, SceneObject, load
from cast_sim.validate import ValidateOptions, settle_mujoco

FLOOR = 0.010


def _plate_parts(seed: int = 3) -> tuple[trimesh.Trimesh, tuple[trimesh.Trimesh, ...]]:
    """A rimmed plate (visual) and convex parts like a decomposition's: floor tiles whose tops
    are tilted by up to 1.2 mm, and rim segments."""
    rng = np.random.default_rng(seed)
    profile = np.array([[0.0, 0.0], [0.1, 0.0], [0.1, 0.022], [0.094, 0.022], [0.085, FLOOR], [0.0, FLOOR]])
    visual = trimesh.creation.revolve(profile, sections=48)
    parts = []
    edges = np.linspace(-0.06, 0.06, 5)
    for x0, x1 in zip(edges[:-1], edges[1:]):
        for y0, y1 in zip(edges[:-1], edges[1:]):
            corners = np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]])
            tops = FLOOR - 0.0006 + rng.uniform(0.0, 0.0012, 4)  # tilted tops, as a decomposition's hulls
            pts = np.vstack([np.c_[corners, np.zeros(4)], np.c_[corners, tops]])
            parts.append(trimesh.convex.convex_hull(pts))
    for a in np.linspace(0, 2 * np.pi, 12, endpoint=False):
        seg = trimesh.creation.box((0.03, 0.05, 0.022))
        seg.apply_transform(trimesh.transformations.rotation_matrix(a, (0, 0, 1)))
        seg.apply_translation((0.082 * np.cos(a), 0.082 * np.sin(a), 0.011))
        parts.append(seg)
    return visual, tuple(parts)


def _body(name: str, mesh: trimesh.Trimesh, parts: tuple[trimesh.Trimesh, ...], world_from_object: np.ndarray,
          mask_id: int) -> SceneObject:
    mesh.density = 800.0
    return SceneObject(
        name=name, label=name, mask_id=mask_id, mesh=mesh, world_from_object=world_from_object,
        initial_world_from_object=world_from_object, collision=parts, collision_method="coacd",
        mass=float(mesh.mass), density=800.0, friction=0.8, center_of_mass=np.asarray(mesh.center_mass),
        inertia=np.asarray(mesh.moment_inertia),
    )


def test_mug_rests_on_bumpy_plate_parts_and_stays_still(tmp_path: Path) -> None:
    visual, parts = _plate_parts()
    plate = _body("plate", visual, parts, np.eye(4), 1)
    mug_mesh = synth.mug()
    observed = np.eye(4)
    observed[:3, :3] = Rotation.from_euler("xyz", (0.4, -0.3, 25.0), degrees=True).as_matrix()
    observed[:3, 3] = (0.012, -0.008, FLOOR + 0.0008)  # as reconstructed: a hair off the floor, a little tilted
    mug = _body("mug", mug_mesh, (mug_mesh.convex_hull,), observed, 2)
    scene = Scene(camera=Camera(64, 48, 60.0, 60.0, 32.0, 24.0), objects=(plate, mug))
    out = correct(scene)

    stats = out.correction["objects"]["mug"]
    assert stats["com_inside_support"] is True and stats["com_margin_mm"] > 10.0
    assert stats["moved_mm"] < 3.0 and stats["rotated_deg"] < 3.0  # near the observation
    export(out, tmp_path, formats=("mjcf",), options=ExportOptions(preview=False))
    exported = load(tmp_path)
    report = settle_mujoco(tmp_path, exported, ValidateOptions(seconds=1.0))
    moved = {o.name: o for o in report.objects}
    print(f"\nmug: corrected by {stats['moved_mm']} mm / {stats['rotated_deg']} deg; MuJoCo drift "
          f"{moved['mug'].translation_drift * 1e3:.2f} mm / {moved['mug'].rotation_drift_deg:.2f} deg")
    assert moved["plate"].stable and moved["mug"].stable
    # Resting on the mean normal of the tilted tops instead rocks it by ~0.7 deg.
    assert moved["mug"].rotation_drift_deg < 0.3 and moved["mug"].translation_drift < 0.002
