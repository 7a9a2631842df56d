"""Photo-only metrology: footprints and heights fitted to the whole silhouette.

The contact curve alone gives a box's front edge but not how far back it reaches;
a shallow footprint made tall, thin solids that toppled in simulation. These tests
render objects with known geometry (true masks, camera and height) and check the
fitted footprint's depth as well as its width and height, and that no synthetic
depth point of an object lies below the surface it stands on.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
import trimesh

sys.path.insert(0, str(Path(__file__).parent))
import synth  # noqa: E402

from cast_sim.reconstruct.photo_only.metrology import camera_from_plane, synthesise_depth  # noqa: E402

W, H = 480, 360


def _box(extents: tuple[float, float, float], x: float, y: float, yaw: float, z0: float = 0.0) -> trimesh.Trimesh:
    m = trimesh.creation.box(extents)
    m.apply_transform(trimesh.transformations.rotation_matrix(yaw, (0, 0, 1)))
    m.apply_translation((x, y, z0 + extents[2] / 2))
    return m


def _cylinder(radius: float, height: float, x: float, y: float, z0: float = 0.0) -> trimesh.Trimesh:
    m = trimesh.creation.cylinder(radius=radius, height=height, sections=48)
    m.apply_translation((x, y, z0 + height / 2))
    return m


def _metrology(r: synth.Rendered):
    """Run the metrology with the true masks, camera pose and camera height."""
    up_cam = r.world_from_camera[:3, :3].T @ np.array([0.0, 0.0, 1.0])  # world z in the camera frame
    support = (r.masks == 0) & np.isfinite(r.depth)
    geo = synthesise_depth(r.masks, support, r.K, up_cam, float(r.world_from_camera[2, 3]))
    return geo, up_cam


def _edges(footprint: np.ndarray) -> list[float]:
    return sorted(float(np.linalg.norm(footprint[(k + 1) % 4] - footprint[k])) for k in range(4))[::2]


@pytest.mark.parametrize("elevation", [30.0, 50.0])
def test_box_and_cylinder_footprints_and_heights(elevation: float) -> None:
    # A deep box seen at an angle (its back is far from its front edge) and a squat cylinder.
    meshes = [_box((0.10, 0.16, 0.06), 0.0, -0.10, 0.4), _cylinder(0.045, 0.07, 0.02, 0.12)]
    r = synth.render(meshes, [(200, 60, 40), (40, 80, 200)], synth.orbit_camera(elevation, 180, 0.7), W, H, 60)
    geo, _ = _metrology(r)
    by_id = {o.mask_id: o for o in geo.objects}
    box, cyl = by_id[1], by_id[2]
    assert box.shape == "box"
    assert box.height == pytest.approx(0.06, rel=0.15)
    short, long = _edges(box.footprint)
    assert short == pytest.approx(0.10, rel=0.15)
    assert long == pytest.approx(0.16, rel=0.15)
    assert cyl.shape == "round"
    assert cyl.height == pytest.approx(0.07, rel=0.15)
    assert float(np.ptp(cyl.footprint, axis=0).max()) == pytest.approx(0.09, rel=0.15)


def test_tall_cylinder_is_not_thinner_than_it_is() -> None:
    # The failure that made bottles and mugs topple: depth extent a third of the width.
    r = synth.render([_cylinder(0.03, 0.15, 0.0, 0.0)], [(220, 220, 60)], synth.orbit_camera(40, 180, 0.6), W, H, 60)
    geo, _ = _metrology(r)
    (obj,) = geo.objects
    ext = np.ptp(obj.footprint, axis=0)
    assert ext.min() == pytest.approx(0.06, rel=0.15)
    assert obj.height == pytest.approx(0.15, rel=0.15)


def test_no_depth_below_the_support_it_stands_on() -> None:
    # A can on a book: every synthetic depth point of the can is at or above the book's top,
    # so the RGB-D completion puts it on the book and not through it onto the table.
    book = _box((0.20, 0.16, 0.025), 0.0, 0.0, 0.2)
    can = _cylinder(0.03, 0.10, 0.02, 0.01, z0=0.025)
    r = synth.render([book, can], [(40, 60, 200), (150, 150, 160)], synth.orbit_camera(40, 180, 0.7), W, H, 60)
    geo, up_cam = _metrology(r)
    by_id = {o.mask_id: o for o in geo.objects}
    assert by_id[2].supported_by == 1
    # It stands on the book's fitted top; the book, half hidden by the can, comes out a
    # little taller than it is (the fit may reach into the can's pixels).
    assert by_id[2].base_z == pytest.approx(by_id[1].height)
    assert by_id[1].height == pytest.approx(0.025, abs=0.012)
    plane_from_cam = np.linalg.inv(camera_from_plane(up_cam, float(r.world_from_camera[2, 3])))
    vs, us = np.nonzero((r.masks == 2) & np.isfinite(geo.depth))
    d = geo.depth[vs, us]
    cam = np.stack([(us + 0.5 - r.K[0, 2]) / r.K[0, 0] * d, (vs + 0.5 - r.K[1, 2]) / r.K[1, 1] * d, d], -1)
    z = cam @ plane_from_cam[:3, :3].T[:, 2] + plane_from_cam[2, 3]
    assert len(z) > 500
    assert z.min() >= by_id[2].base_z - 1e-4
