"""The shared camera and mesh geometry: the forms the stages rely on, bit for bit."""

from __future__ import annotations

import numpy as np
import trimesh

from cast_sim.geometry import (
    PIXEL_CENTER,
    Raycaster,
    backproject,
    backproject_pixels,
    contact_polygon,
    intrinsics_matrix,
    pixel_rays,
)


def test_pixel_points_match_the_depth_map_backprojection() -> None:
    rng = np.random.default_rng(0)
    depth = rng.uniform(0.5, 2.0, (6, 8))
    fx, fy, cx, cy = 500.0, 510.0, 4.1, 2.9
    K = intrinsics_matrix(fx, fy, cx, cy)  # noqa: N806
    rows, cols = np.nonzero(np.ones_like(depth, bool))
    pts = backproject_pixels(rows, cols, depth[rows, cols], K)
    assert np.array_equal(pts, backproject(depth, fx, fy, cx, cy).reshape(-1, 3))
    rays = pixel_rays(cols + PIXEL_CENTER, rows + PIXEL_CENTER, K)
    assert np.array_equal(rays[:, 2], np.ones(len(rows)))
    assert np.allclose(rays * depth[rows, cols][:, None], pts, rtol=1e-15, atol=0)


def test_raycaster_hits_a_box_and_keeps_mesh_order() -> None:
    near = trimesh.creation.box((1.0, 1.0, 1.0))
    far = trimesh.creation.box((1.0, 1.0, 1.0)).apply_translation((0.0, 0.0, 5.0))
    rc = Raycaster([near, far])
    t = rc.first_hit(np.array([[0.0, 0.0, -2.0, 0.0, 0.0, 1.0], [3.0, 0.0, -2.0, 0.0, 0.0, 1.0]]))
    assert t.dtype == np.float32 and np.isclose(t[0], 1.5) and np.isinf(t[1])
    ans = rc.closest(np.array([[0.0, 0.0, 6.0]]))
    assert int(ans["geometry_ids"][0]) == 1
    assert rc.occupancy(np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 2.0]])).tolist() == [1.0, 0.0]
    assert np.isclose(rc.signed_distance(np.array([[0.0, 0.0, 0.0]]))[0], -0.5)
    assert np.isclose(rc.distance(np.array([[0.0, 0.0, 1.0]]))[0], 0.5)


def test_contact_polygon_margin() -> None:
    square = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [1.0, 1.0, 0.0], [0.0, 1.0, 0.0]])
    up = np.array([0.0, 0.0, 1.0])
    poly = contact_polygon(square, up)
    assert poly is not None
    assert np.isclose(poly.margin(np.array([0.5, 0.5, 3.0])), 0.5)
    assert poly.margin(np.array([2.0, 0.5, 0.0])) < 0.0
    assert contact_polygon(square[:2], up) is None
    assert contact_polygon(np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [2.0, 0.0, 0.0]]), up) is None


def test_ransac_plane_finds_the_plane_among_outliers_and_repeats_itself(monkeypatch) -> None:
    from cast_sim import geometry
    from cast_sim.geometry import ransac_plane

    rng = np.random.default_rng(3)
    plane = np.column_stack([rng.uniform(-1, 1, (800, 2)), rng.normal(0, 0.002, 800)])
    tilt = np.array([[1, 0, 0], [0, np.cos(0.3), -np.sin(0.3)], [0, np.sin(0.3), np.cos(0.3)]])
    outliers = rng.uniform(-1, 1, (400, 3))
    points = np.vstack([plane @ tilt.T, outliers])
    normal, inliers = ransac_plane(points, 0.01, 300, np.random.default_rng(0))
    assert abs(abs(normal @ (tilt @ [0, 0, 1])) - 1) < 1e-3
    assert inliers[:800].mean() > 0.99 and inliers[800:].mean() < 0.05
    again = ransac_plane(points, 0.01, 300, np.random.default_rng(0))
    assert np.array_equal(again[0], normal) and np.array_equal(again[1], inliers)
    monkeypatch.setattr(geometry, "RANSAC_BATCH_VALUES", 7 * len(points))  # 7 per batch
    batched = ransac_plane(points, 0.01, 300, np.random.default_rng(0))  # same draws, same plane
    assert np.array_equal(batched[0], normal) and np.array_equal(batched[1], inliers)


def test_ransac_plane_without_a_plane() -> None:
    from cast_sim.geometry import ransac_plane

    normal, inliers = ransac_plane(np.zeros((2, 3)), 0.01, 10, np.random.default_rng(0))
    assert normal is None and not inliers.any()
    line = np.column_stack([np.linspace(0, 1, 50), np.zeros(50), np.zeros(50)])
    normal, inliers = ransac_plane(line, 0.01, 20, np.random.default_rng(0))
    assert normal is None and inliers.shape == (50,) and not inliers.any()
