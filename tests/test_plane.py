"""Support plane RANSAC and the world frame, on ray-cast synthetic depth."""

from __future__ import annotations

import numpy as np
import pytest
import synth
import trimesh

from cast_sim.errors import ReconstructError
from cast_sim.geometry import backproject
from cast_sim.reconstruct.plane import (
    PlaneOptions,
    fit_support_plane,
    world_from_camera_for_plane,
)
from cast_sim.scene import is_rigid


def _boxes() -> list[trimesh.Trimesh]:
    out = []
    for x, y, h in [(0.0, 0.0, 0.10), (0.10, 0.12, 0.06), (-0.10, -0.09, 0.14)]:
        b = trimesh.creation.box((0.08, 0.06, h))
        b.apply_translation((x, y, h / 2))
        out.append(b)
    return out


def _wall(x: float = 0.3) -> trimesh.Trimesh:
    w = trimesh.creation.box((0.05, 3.0, 2.0))
    w.apply_translation((x, 0.0, 1.0))
    return w


def _rolled(world_from_camera: np.ndarray, roll_deg: float) -> np.ndarray:
    r = np.radians(roll_deg)
    rz = np.array([[np.cos(r), -np.sin(r), 0], [np.sin(r), np.cos(r), 0], [0, 0, 1]])
    out = world_from_camera.copy()
    out[:3, :3] = out[:3, :3] @ rz
    return out


def _scene(world_from_camera, noise, extra=(), **kw):
    meshes = _boxes() + list(extra)
    r = synth.render(
        meshes, [(200, 40, 40)] * len(meshes), world_from_camera, width=160, height=120, **kw
    )
    rng = np.random.default_rng(0)
    depth = r.depth * (1.0 + noise * rng.standard_normal(r.depth.shape))
    points = backproject(depth, r.K[0, 0], r.K[1, 1], r.K[0, 2], r.K[1, 2])
    objects = (r.masks > 0) & (r.masks <= 3)
    return r, points, objects


def _check(fit, world_from_camera, points, objects, excluded=True):
    n_true = world_from_camera[:3, :3].T @ np.array([0.0, 0.0, 1.0])
    d_true = -world_from_camera[2, 3]
    angle = np.degrees(np.arccos(np.clip(fit.normal_camera @ n_true, -1.0, 1.0)))
    assert angle < 1.0
    assert abs(fit.offset_camera - d_true) < 0.002
    assert fit.offset_camera < 0  # normal towards the camera side
    assert fit.inliers.shape == points.shape[:2]
    if excluded:
        assert not np.any(fit.inliers & objects)
    else:  # only the bottom rim of the objects can touch the plane
        assert np.mean(fit.inliers[objects]) < 0.2

    est = world_from_camera_for_plane(fit, points[objects])
    assert is_rigid(est)
    cam_height = est[2, 3]
    assert cam_height > 0 and abs(cam_height - world_from_camera[2, 3]) < 0.002
    # Up agrees with the truth; x is the view direction projected (horizontal, forward).
    up_cam = est[2, :3]
    assert np.degrees(np.arccos(np.clip(up_cam @ n_true, -1, 1))) < 1.0
    view_world = est[:3, 2]
    assert abs(view_world[1]) < 1e-9 and view_world[0] > 0
    # Origin: below the centroid of the object points.
    obj = points[objects]
    obj = obj[np.isfinite(obj).all(axis=1)]
    centre_world = est[:3, :3] @ obj.mean(axis=0) + est[:3, 3]
    np.testing.assert_allclose(centre_world[:2], 0.0, atol=1e-9)
    # Points on the true plane map to z = 0 within noise.
    plane_world = points[fit.inliers] @ est[:3, :3].T + est[:3, 3]
    assert abs(np.median(plane_world[:, 2])) < 0.002


@pytest.mark.parametrize(
    ("elevation", "roll", "noise"),
    [(25.0, 0.0, 0.001), (45.0, 12.0, 0.003), (70.0, -20.0, 0.002), (88.0, 5.0, 0.001)],
)
def test_tilted_planes_with_boxes(elevation, roll, noise):
    wfc = _rolled(synth.orbit_camera(elevation, 200.0, 0.9), roll)
    _, points, objects = _scene(wfc, noise, plane_size=3.0)
    _check(fit_support_plane(points, exclude=objects), wfc, points, objects)


def test_wall_bigger_than_the_table_is_not_the_support():
    wfc = synth.orbit_camera(15.0, 180.0, 0.9)
    r, points, objects = _scene(wfc, 0.002, extra=[_wall()], plane_size=3.0)
    wall_pixels = np.mean(r.masks == 4)
    table_pixels = np.mean((r.masks == 0) & np.isfinite(r.depth))
    assert wall_pixels > 0.3 and table_pixels > 0.3  # both planes are real candidates
    for exclude in (objects, None):
        fit = fit_support_plane(points, exclude=exclude)
        _check(fit, wfc, points, objects, excluded=exclude is not None)
        assert np.mean(fit.inliers[r.masks == 4]) < 0.05  # only where the wall meets the table


def test_table_preferred_over_the_floor_around_it():
    floor = trimesh.creation.box((6.0, 6.0, 0.02))
    floor.apply_translation((0.0, 0.0, -0.71))
    wfc = synth.orbit_camera(40.0, 180.0, 1.5)
    r, points, objects = _scene(wfc, 0.002, extra=[floor], plane_size=0.8)
    assert np.mean(r.masks == 4) > np.mean((r.masks == 0) & np.isfinite(r.depth))  # floor is larger
    for exclude in (objects, None):
        _check(
            fit_support_plane(points, exclude=exclude), wfc, points, objects, exclude is not None
        )


def test_noisy_depth_widens_the_inlier_band():
    wfc = synth.orbit_camera(40.0, 180.0, 0.9)
    _, points, objects = _scene(wfc, 0.01)
    fit = fit_support_plane(points, exclude=objects)
    assert fit.threshold > PlaneOptions().distance_threshold
    plane_pixels = np.isfinite(points).all(-1) & ~objects
    assert fit.inliers.sum() > 0.85 * plane_pixels.sum()
    _check(fit, wfc, points, objects)


def test_seeded_fit_is_deterministic():
    wfc = synth.orbit_camera(35.0, 180.0, 0.9)
    _, points, objects = _scene(wfc, 0.003)
    a = fit_support_plane(points, exclude=objects, options=PlaneOptions(seed=3, max_points=2000))
    b = fit_support_plane(points, exclude=objects, options=PlaneOptions(seed=3, max_points=2000))
    np.testing.assert_array_equal(a.normal_camera, b.normal_camera)
    np.testing.assert_array_equal(a.inliers, b.inliers)


def test_random_points_have_no_plane(rng):
    points = rng.uniform(-1.0, 1.0, size=(60, 80, 3))
    points[..., 2] += 2.0
    with pytest.raises(ReconstructError, match="no plane explains 15%"):
        fit_support_plane(points)


def test_too_few_points_is_an_error():
    points = np.full((10, 10, 3), np.nan)
    points[0, :3] = [[0, 0, 1], [0.1, 0, 1], [0, 0.1, 1]]
    with pytest.raises(ReconstructError, match="valid depth points"):
        fit_support_plane(points)


def test_backproject_round_trip(rng):
    h, w, fx, fy, cx, cy = 48, 64, 70.0, 72.0, 31.0, 25.0
    depth = rng.uniform(0.3, 3.0, size=(h, w)).astype(np.float32)
    depth[5, 7] = np.nan
    depth[6, 8] = 0.0
    p = backproject(depth, fx, fy, cx, cy)
    assert p.shape == (h, w, 3)
    assert np.isnan(p[5, 7]).all() and np.isnan(p[6, 8]).all()
    ok = np.isfinite(p).all(-1)
    u = fx * p[..., 0] / p[..., 2] + cx
    v = fy * p[..., 1] / p[..., 2] + cy
    jj, ii = np.meshgrid(np.arange(w), np.arange(h))
    np.testing.assert_allclose(u[ok], jj[ok] + 0.5, atol=1e-4)
    np.testing.assert_allclose(v[ok], ii[ok] + 0.5, atol=1e-4)
    np.testing.assert_allclose(p[..., 2][ok], depth[ok], rtol=1e-6)


def test_backproject_matches_the_renderer():
    wfc = synth.orbit_camera(50.0, 180.0, 0.8)
    r = synth.render([], [], wfc, width=80, height=60)
    p = backproject(r.depth, r.K[0, 0], r.K[1, 1], r.K[0, 2], r.K[1, 2])
    world = p @ wfc[:3, :3].T + wfc[:3, 3]
    ok = np.isfinite(world).all(-1)
    assert ok.mean() > 0.5
    np.testing.assert_allclose(world[ok][:, 2], 0.0, atol=1e-4)


def test_world_frame_without_object_points_uses_the_optical_axis():
    wfc = synth.orbit_camera(40.0, 180.0, 0.9, target=np.array([0.0, 0.0, 0.0]))
    _, points, objects = _scene(wfc, 0.0)
    fit = fit_support_plane(points, exclude=objects)
    est = world_from_camera_for_plane(fit, None)
    assert is_rigid(est)
    # The optical axis hits the plane at the look-at target: that is the origin.
    hit = (
        est[:3, :3] @ (fit.offset_camera / fit.normal_camera[2] * np.array([0, 0, 1.0]))
        + est[:3, 3]
    )
    np.testing.assert_allclose(hit, 0.0, atol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(est[:3, 3]), 0.9, atol=0.003)


def test_world_frame_looking_straight_down_and_at_the_horizon():
    down = _plane_fit(np.array([0.0, 0.0, -1.0]), -1.2)
    est = world_from_camera_for_plane(down, None)
    assert is_rigid(est)
    np.testing.assert_allclose(est[:3, 3], [0, 0, 1.2], atol=1e-12)
    np.testing.assert_allclose(est[:3, 1] @ [1, 0, 0], -1.0, atol=1e-12)  # image-down points back
    # Optical axis parallel to the plane (camera looks at the horizon): foot point origin.
    level = _plane_fit(np.array([0.0, -1.0, 0.0]), -0.5)
    est = world_from_camera_for_plane(level, None)
    assert is_rigid(est)
    np.testing.assert_allclose(est[:3, 3], [0, 0, 0.5], atol=1e-12)
    np.testing.assert_allclose(est[:3, 2], [1, 0, 0], atol=1e-12)


def _plane_fit(normal: np.ndarray, offset: float):
    from cast_sim.reconstruct.plane import PlaneFit

    return PlaneFit(
        normal_camera=normal, offset_camera=offset, inliers=np.zeros((2, 2), bool), rms=0.0
    )
