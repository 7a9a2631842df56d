"""Photo-only estimate on the benchmark's hard cases: shadows on a two-colour checker table,
a flared plate under a mug (the plate must come out a thin solid, not 1 mm), plausible
minimum heights."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
import trimesh

sys.path.insert(0, str(Path(__file__).parent))
import synth  # noqa: E402

from cast_sim.reconstruct.photo_only import PhotoOnlyOptions, estimate_from_photo  # noqa: E402
from cast_sim.reconstruct.photo_only.metrology import plausible_min_height  # noqa: E402

W, H = 480, 360


def _table_points(r: synth.Rendered) -> np.ndarray:
    u, v = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    d = r.depth
    pc = np.stack([(u - r.K[0, 2]) / r.K[0, 0] * d, (v - r.K[1, 2]) / r.K[1, 1] * d, d], -1)
    return pc @ r.world_from_camera[:3, :3].T + r.world_from_camera[:3, 3]


def _checker_with_shadow(r: synth.Rendered, centre: tuple[float, float], radius: float,
                         light_xy: tuple[float, float], cell: float = 0.05) -> tuple[np.ndarray, np.ndarray]:
    """Two-colour checker table; a cast shadow (disk swept along ``light_xy``) darkens it by half."""
    pw = _table_points(r)
    table = (r.masks == 0) & np.isfinite(r.depth)
    parity = (np.floor(pw[..., 0] / cell) + np.floor(pw[..., 1] / cell)).astype(int) % 2 == 0
    out = r.rgb.copy()
    out[table & parity] = (200, 120, 170)
    out[table & ~parity] = (150, 110, 210)
    c, d = np.asarray(centre), np.asarray(light_xy, float)
    p = pw[..., :2] - c
    s = np.clip((p @ d) / (d @ d), 0.0, 1.0)
    dist = np.linalg.norm(p - s[..., None] * d, axis=-1)
    shadow = table & (dist < radius)
    out[shadow] = (out[shadow] * 0.5).astype(np.uint8)
    return out, shadow


def _frustum(r_bottom: float, r_top: float, height: float, z0: float = 0.0) -> trimesh.Trimesh:
    theta = np.linspace(0, 2 * np.pi, 48, endpoint=False)
    ring = np.column_stack([np.cos(theta), np.sin(theta)])
    v = np.vstack([np.column_stack([ring * r_bottom, np.full(48, z0)]),
                   np.column_stack([ring * r_top, np.full(48, z0 + height)])])
    return trimesh.convex.convex_hull(v)


@pytest.fixture(scope="module")
def shadowed() -> tuple[synth.Rendered, np.ndarray, np.ndarray]:
    can = trimesh.creation.cylinder(radius=0.035, height=0.10, sections=48)
    can.apply_translation((0.0, 0.0, 0.05))
    cam = synth.orbit_camera(40, 180, 0.6)
    r = synth.render([can], [(230, 200, 40)], cam, W, H, 60)
    photo, shadow = _checker_with_shadow(r, (0.0, 0.0), 0.035, (0.0, 0.12))
    return r, photo, shadow


def test_shadow_on_checker_is_support_not_object(shadowed: tuple[synth.Rendered, np.ndarray, np.ndarray]) -> None:
    r, photo, shadow = shadowed
    est = estimate_from_photo(photo, known_intrinsics=(r.K[0, 0], r.K[1, 1], r.K[0, 2], r.K[1, 2]),
                              options=PhotoOnlyOptions(camera_height=float(r.world_from_camera[2, 3])))
    ids = [i for i in np.unique(est.masks) if i]
    assert len(ids) == 1, f"the shadow across both checker colours must not become an object: {ids}"
    m = est.masks == ids[0]
    assert (m & (r.masks == 1)).sum() / (m | (r.masks == 1)).sum() > 0.85
    # The shadow is support: it gets the table's depth, and the can its measured height.
    assert np.isfinite(est.depth[shadow & (est.masks == 0)]).mean() > 0.9
    obj = est.assumptions["objects"][0]
    assert obj["height_m"] == pytest.approx(0.10, rel=0.15)


@pytest.fixture(scope="module")
def mug_on_plate() -> synth.Rendered:
    # A plate as the benchmark builds it: a small foot under a wider rim (it overhangs).
    plate = trimesh.util.concatenate([_frustum(0.07, 0.07, 0.008), _frustum(0.075, 0.10, 0.014, 0.008)])
    plate = trimesh.convex.convex_hull(plate.vertices)
    mug = trimesh.creation.cylinder(radius=0.035, height=0.09, sections=48)
    mug.apply_translation((0.0, 0.0, 0.022 + 0.045))
    return synth.render([plate, mug], [(60, 80, 190), (230, 230, 225)], synth.orbit_camera(40, 180, 0.6),
                        W, H, 60, plane_color=(170, 150, 110))


def test_plate_under_mug_is_a_thin_solid(mug_on_plate: synth.Rendered) -> None:
    r = mug_on_plate
    opts = PhotoOnlyOptions(camera_height=float(r.world_from_camera[2, 3]))
    est = estimate_from_photo(r.rgb, known_intrinsics=(r.K[0, 0], r.K[1, 1], r.K[0, 2], r.K[1, 2]),
                              options=opts)
    by_id = {o["mask_id"]: o for o in est.assumptions["objects"]}
    assert len(by_id) == 2
    plate, mug = sorted(by_id.values(), key=lambda o: o["height_m"])
    assert mug["stands_on"] == plate["mask_id"]
    # 22 mm in truth: never the collapsed ~1 mm, at least the plausible floor for a 20 cm plate.
    assert 0.012 <= plate["height_m"] <= 0.04
    assert mug["height_m"] == pytest.approx(0.09, rel=0.3)


def test_plausible_min_height() -> None:
    square = np.array([[0.0, 0.0], [0.2, 0.0], [0.2, 0.1], [0.0, 0.1]])
    assert plausible_min_height(square, 0.008, 0.08) == pytest.approx(0.016)
    assert plausible_min_height(square * 0.1, 0.008, 0.08) == pytest.approx(0.008)
    assert plausible_min_height(square, 0.0, 0.0) == 0.0


def test_clamped_height_is_recorded() -> None:
    # A floor higher than the true height must be applied and said so, not silently.
    can = trimesh.creation.cylinder(radius=0.05, height=0.02, sections=48)
    can.apply_translation((0.0, 0.0, 0.01))
    r = synth.render([can], [(200, 40, 40)], synth.orbit_camera(40, 180, 0.5), W, H, 60)
    est = estimate_from_photo(r.rgb, known_intrinsics=(r.K[0, 0], r.K[1, 1], r.K[0, 2], r.K[1, 2]),
                              options=PhotoOnlyOptions(camera_height=float(r.world_from_camera[2, 3]),
                                                       min_height=0.05))
    obj = est.assumptions["objects"][0]
    assert obj["height_m"] == pytest.approx(0.05)
    assert obj["height_source"] == "plausible_minimum"
    assert any("plausible minimum" in w for w in est.warnings)


def test_deep_shadow_with_shifted_colour_is_support() -> None:
    # A deep shadow is lit by the ambient light only: darker and bluer than the table, so
    # the per-pixel shadow test misses it, and it must not become an object of its own.
    can = trimesh.creation.cylinder(radius=0.035, height=0.10, sections=48)
    can.apply_translation((0.0, 0.0, 0.05))
    r = synth.render([can], [(200, 60, 40)], synth.orbit_camera(40, 180, 0.6), W, H, 60,
                     plane_color=(60, 110, 170))
    pw = _table_points(r)
    table = (r.masks == 0) & np.isfinite(r.depth)
    p = pw[..., :2]
    s = np.clip(p[..., 1] / 0.12, 0.0, 1.0)
    dist = np.hypot(p[..., 0], p[..., 1] - s * 0.12)
    shadow = table & (dist < 0.035) & (p[..., 1] > 0)
    photo = r.rgb.copy()
    photo[shadow] = (np.array([60, 110, 170]) * 0.35 + np.array([0, 4, 12])).astype(np.uint8)
    est = estimate_from_photo(photo, known_intrinsics=(r.K[0, 0], r.K[1, 1], r.K[0, 2], r.K[1, 2]),
                              options=PhotoOnlyOptions(camera_height=float(r.world_from_camera[2, 3])))
    ids = [i for i in np.unique(est.masks) if i]
    assert len(ids) == 1, f"the shadow must not become an object: {ids}"
    assert ((est.masks == ids[0]) & (r.masks == 1)).sum() / ((est.masks == ids[0]) | (r.masks == 1)).sum() > 0.85
    assert est.assumptions["objects"][0]["height_m"] == pytest.approx(0.10, rel=0.15)
