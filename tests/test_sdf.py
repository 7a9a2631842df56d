"""Signed distances with gradients: values against trimesh, gradients against finite differences."""

from __future__ import annotations

import numpy as np
import torch
import trimesh

from cast_sim.correct.sdf import MeshSDF


def _box(center: tuple[float, float, float] = (0, 0, 0)) -> trimesh.Trimesh:
    b = trimesh.creation.box((0.1, 0.08, 0.06))
    b.apply_translation(center)
    return b


def test_values_match_trimesh_signed_distance(rng: np.random.Generator) -> None:
    mesh = trimesh.creation.icosphere(subdivisions=2, radius=0.05)
    pts = rng.uniform(-0.08, 0.08, (300, 3))
    d, g = MeshSDF([mesh]).query(pts)
    expected = -trimesh.proximity.signed_distance(mesh, pts)  # trimesh: positive inside
    assert np.allclose(d, expected, atol=1e-6)
    assert np.allclose(np.linalg.norm(g, axis=1), 1.0, atol=1e-6)


def test_convex_union_is_min_over_parts(rng: np.random.Generator) -> None:
    a, b = _box(), _box((0.06, 0.0, 0.0))
    union = MeshSDF([a, b], convex=True)
    pts = rng.uniform(-0.1, 0.15, (400, 3))
    d, _ = union.query(pts)
    d_parts = np.minimum(MeshSDF([a]).query(pts)[0], MeshSDF([b]).query(pts)[0])
    assert np.allclose(d, d_parts, atol=1e-6)
    inside = d < 0
    assert inside.any() and (~inside).any()


def test_gradcheck_on_smooth_region() -> None:
    sdf = MeshSDF([trimesh.creation.icosphere(subdivisions=4, radius=0.05)])
    # Points away from the centre (the medial axis) and in float64, as torch asks.
    pts = torch.tensor([[0.07, 0.01, 0.0], [0.0, 0.02, -0.03], [0.01, -0.06, 0.02]],
                       dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(sdf.distance, (pts,), eps=1e-4, atol=2e-3)


def test_gradient_matches_finite_differences_for_convex_parts(rng: np.random.Generator) -> None:
    sdf = MeshSDF([_box(), _box((0.06, 0.0, 0.0))], convex=True)
    # Inside the first box near its -x face, outside above the top, outside beside +x.
    pts = np.array([[-0.045, 0.0, 0.005], [0.02, 0.01, 0.045], [0.13, -0.01, 0.0]])
    p = torch.tensor(pts, requires_grad=True)
    sdf.distance(p).sum().backward()
    eps = 1e-5
    fd = np.zeros_like(pts)
    for k in range(3):
        step = np.zeros(3)
        step[k] = eps
        fd[:, k] = (sdf.query(pts + step)[0] - sdf.query(pts - step)[0]) / (2 * eps)
    assert np.allclose(p.grad.numpy(), fd, atol=1e-2)
    assert np.allclose(p.grad.numpy()[0], (-1, 0, 0), atol=1e-6)


def test_surface_points_use_face_normal() -> None:
    sdf = MeshSDF([_box()])
    d, g = sdf.query(np.array([[0.0, 0.0, 0.03]]))
    assert abs(d[0]) < 1e-6 and np.allclose(g[0], (0, 0, 1))


def test_inside_many_convex_parts_is_the_deepest_parts_face(rng: np.random.Generator) -> None:
    """Inside a union of many convex parts (CoACD's 45 of a bowl) the distance is the largest
    face-plane value of the part the point is deepest in, and the gradient that face's normal:
    checked against every face of every part."""
    from pathlib import Path

    data = np.load(Path(__file__).parent / "data" / "bowl_coacd_parts.npz")
    chunks = np.split(data["part_vertices"].astype(float), np.cumsum(data["part_sizes"])[:-1])
    parts = [trimesh.convex.convex_hull(v) for v in chunks]
    sdf = MeshSDF(parts, convex=True)
    lo, hi = np.min([p.bounds[0] for p in parts], axis=0), np.max([p.bounds[1] for p in parts], axis=0)
    pts = rng.uniform(lo, hi, (3000, 3))
    d, g = sdf.query(pts)
    deepest = np.full(len(pts), np.inf)
    normal = np.zeros((len(pts), 3))
    for p in parts:
        values = pts @ p.face_normals.T - np.einsum("ij,ij->i", p.face_normals, p.triangles[:, 0])
        m = values.max(axis=1)
        better = m < deepest
        deepest[better] = m[better]
        normal[better] = p.face_normals[np.argmax(values[better], axis=1)]
    inside = deepest < 0
    assert inside.sum() > 100
    assert np.allclose(d[inside], deepest[inside], atol=1e-9)
    assert np.allclose(g[inside], normal[inside], atol=1e-9)
    assert np.all(d[~inside] >= -1e-9)
