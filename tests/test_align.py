"""Alignment of a generated mesh to a partial view recovers a known similarity transform."""

from __future__ import annotations

import numpy as np
import pytest
import synth
from scipy.spatial.transform import Rotation

from cast_sim.backends.align import AlignOptions, align_to_points, umeyama


def test_umeyama_exact(rng: np.random.Generator) -> None:
    src = rng.normal(size=(50, 3))
    r = Rotation.from_rotvec([0.3, -0.2, 0.9]).as_matrix()
    dst = 1.7 * src @ r.T + [0.1, 0.2, -0.3]
    s, r2, t = umeyama(src, dst)
    assert abs(s - 1.7) < 1e-9 and np.allclose(r2, r) and np.allclose(t, [0.1, 0.2, -0.3])


@pytest.mark.parametrize("upright", [True, False], ids=["upright", "free-7dof"])
def test_recovers_similarity_from_partial_view(upright: bool) -> None:
    canonical = synth.mug()  # the "generated" mesh, in its own frame and size
    canonical.apply_scale(1 / 0.09)  # generators output roughly unit-size shapes
    scale, yaw, t = 0.075, np.radians(130.0), np.array([0.03, -0.02, 0.0])
    truth = np.eye(4)
    truth[:3, :3] = scale * Rotation.from_euler("z", yaw).as_matrix()
    truth[:3, 3] = t - scale * np.array([0, 0, canonical.bounds[0, 2]])
    world = canonical.copy()
    world.apply_transform(truth)
    cam = synth.orbit_camera(35.0, 20.0, 0.45)
    r = synth.render([world], [(200, 50, 50)], cam, width=200, height=150)
    mask = r.masks == 1
    z = r.depth
    v, u = np.nonzero(mask & np.isfinite(z))
    K = r.K
    pc = np.stack([(u + 0.5 - K[0, 2]) / K[0, 0] * z[v, u], (v + 0.5 - K[1, 2]) / K[1, 1] * z[v, u], z[v, u]], 1)
    visible = pc @ cam[:3, :3].T + cam[:3, 3]
    assert len(visible) > 500

    al = align_to_points(canonical, visible, AlignOptions(yaw_hypotheses=8, upright=upright), camera=(K, cam), mask=mask)
    r_err = Rotation.from_matrix(al.rotation @ truth[:3, :3].T / scale).magnitude()
    assert np.degrees(r_err) < 2.0
    assert abs(al.scale / scale - 1) < 0.02
    assert np.linalg.norm(al.translation - truth[:3, 3]) < 0.005
    assert al.chamfer < 0.001 and al.silhouette_iou is not None and al.silhouette_iou > 0.9
