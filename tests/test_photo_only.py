"""Photo-only estimate on rendered photos with known geometry.

The renderer's table is one flat colour, which has no straight lines: the tests that
measure pitch draw tile grout lines on the table (using the true geometry), because
the estimator needs parallel lines on the support surface (table edges, tiles,
planks) to find its vanishing line. On the plain table it must fall back to the
default pitch and say so.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
import trimesh

sys.path.insert(0, str(Path(__file__).parent))
import synth  # noqa: E402

from cast_sim.reconstruct.photo_only import PhotoOnlyOptions, estimate_from_photo  # noqa: E402
from cast_sim.reconstruct.photo_only.intrinsics import (  # noqa: E402
    detect_segments,
    find_vanishing_points,
    normal_from_pitch_roll,
    pitch_roll_deg,
)

W, H = 640, 480


def _cylinder(radius: float, height: float, x: float, y: float, z0: float = 0.0) -> trimesh.Trimesh:
    m = trimesh.creation.cylinder(radius=radius, height=height, sections=48)
    m.apply_translation((x, y, z0 + height / 2))
    return m


def _box(extents: tuple[float, float, float], x: float, y: float, yaw: float) -> trimesh.Trimesh:
    m = trimesh.creation.box(extents)
    m.apply_transform(trimesh.transformations.rotation_matrix(yaw, (0, 0, 1)))
    m.apply_translation((x, y, extents[2] / 2))
    return m


def _tiles(r: synth.Rendered, spacing: float = 0.08, width: float = 0.004, angle: float = 0.5) -> np.ndarray:
    """Darken thin grout lines of a square tiling (rotated by ``angle``) on the table pixels."""
    u, v = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    d = r.depth
    pc = np.stack([(u - r.K[0, 2]) / r.K[0, 0] * d, (v - r.K[1, 2]) / r.K[1, 1] * d, d], -1)
    pw = pc @ r.world_from_camera[:3, :3].T + r.world_from_camera[:3, 3]
    c, s = np.cos(angle), np.sin(angle)
    a = (c * pw[..., 0] + s * pw[..., 1]) / spacing
    b = (-s * pw[..., 0] + c * pw[..., 1]) / spacing
    near = (np.abs(a - np.round(a)) * spacing < width / 2) | (np.abs(b - np.round(b)) * spacing < width / 2)
    line = near & (r.masks == 0) & np.isfinite(d)
    out = r.rgb.copy()
    out[line] = (out[line] * 0.6).astype(np.uint8)
    return out


def _true_pitch(world_from_camera: np.ndarray) -> float:
    return float(np.degrees(np.arcsin(-world_from_camera[2, 2])))


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / max((a | b).sum(), 1))


def _match(est_masks: np.ndarray, true_masks: np.ndarray, k: int) -> int:
    """The estimated mask id that best overlaps true object k (0 if none)."""
    t = true_masks == k
    ids = [i for i in np.unique(est_masks) if i]
    return int(max(ids, key=lambda i: _iou(est_masks == i, t))) if ids else 0


FOUR = dict(
    meshes=[_cylinder(0.04, 0.10, 0.02, -0.20), _box((0.08, 0.06, 0.12), 0.0, -0.05, 0.3),
            _cylinder(0.03, 0.06, 0.03, 0.08), _box((0.10, 0.08, 0.05), 0.0, 0.21, 0.7)],
    colors=[(200, 40, 40), (40, 60, 200), (40, 160, 60), (220, 200, 40)],
    heights=[0.10, 0.12, 0.06, 0.05],
)


@pytest.fixture(scope="module")
def four() -> tuple[synth.Rendered, np.ndarray]:
    cam = synth.orbit_camera(38, 180, 0.75)
    r = synth.render(FOUR["meshes"], FOUR["colors"], cam, W, H, 60)
    return r, _tiles(r)


@pytest.fixture(scope="module")
def nested() -> tuple[synth.Rendered, np.ndarray]:
    saucer = _cylinder(0.08, 0.015, 0, 0)
    cup = _cylinder(0.035, 0.08, 0, 0, z0=0.015)
    r = synth.render([saucer, cup], [(60, 80, 190), (230, 230, 225)], synth.orbit_camera(35, 180, 0.5), W, H, 60)
    return r, _tiles(r)


def test_pitch_roll_normal_round_trip() -> None:
    for pitch, roll in [(10.0, 0.0), (40.0, 5.0), (70.0, -12.0)]:
        p, r = pitch_roll_deg(normal_from_pitch_roll(pitch, roll))
        assert p == pytest.approx(pitch) and r == pytest.approx(roll)


def test_vanishing_points_give_focal_and_pitch(four: tuple[synth.Rendered, np.ndarray]) -> None:
    r, photo = four
    est = estimate_from_photo(photo)
    assert est.intrinsics_source == "vanishing_points"
    assert est.fx == pytest.approx(r.K[0, 0], rel=0.05)
    assert est.assumptions["pitch_roll_source"] == "vanishing_line"
    assert abs(est.pitch_deg - _true_pitch(r.world_from_camera)) < 3.0
    assert abs(est.roll_deg) < 3.0
    vps = find_vanishing_points(detect_segments(photo), np.random.default_rng(0))
    assert len(vps) >= 2


def test_four_objects_masks_heights_depth(four: tuple[synth.Rendered, np.ndarray]) -> None:
    r, photo = four
    est = estimate_from_photo(photo, known_intrinsics=(r.K[0, 0], r.K[1, 1], r.K[0, 2], r.K[1, 2]),
                              intrinsics_source="file",
                              options=PhotoOnlyOptions(camera_height=float(r.world_from_camera[2, 3])))
    assert est.intrinsics_source == "file"
    assert len([i for i in np.unique(est.masks) if i]) == 4
    by_id = {o["mask_id"]: o for o in est.assumptions["objects"]}
    for k, true_h in enumerate(FOUR["heights"], 1):
        mid = _match(est.masks, r.masks, k)
        assert _iou(est.masks == mid, r.masks == k) > 0.85
        assert by_id[mid]["height_m"] == pytest.approx(true_h, rel=0.15)
    # The synthetic depth is metric: the table within 2 %, objects' front surfaces within 10 %.
    table = (r.masks == 0) & np.isfinite(est.depth) & np.isfinite(r.depth)
    assert np.median(np.abs(est.depth[table] / r.depth[table] - 1)) < 0.02
    obj = (est.masks > 0) & (r.masks > 0)
    assert np.isfinite(est.depth[obj]).mean() > 0.95
    assert np.nanmedian(np.abs(est.depth[obj] / r.depth[obj] - 1)) < 0.10
    assert est.assumptions["depth"] == "estimated"
    assert est.assumptions["camera_height_source"] == "option"


def test_nested_cup_on_saucer(nested: tuple[synth.Rendered, np.ndarray]) -> None:
    r, photo = nested
    est = estimate_from_photo(photo, options=PhotoOnlyOptions(camera_height=float(r.world_from_camera[2, 3])))
    assert len([i for i in np.unique(est.masks) if i]) == 2
    saucer, cup = _match(est.masks, r.masks, 1), _match(est.masks, r.masks, 2)
    assert saucer != cup
    assert _iou(est.masks == saucer, r.masks == 1) > 0.6
    assert _iou(est.masks == cup, r.masks == 2) > 0.6
    by_id = {o["mask_id"]: o for o in est.assumptions["objects"]}
    assert by_id[cup]["stands_on"] == saucer
    assert by_id[saucer]["shape_prior"] == "round"
    # The cup's contact arc on the saucer is only partly recovered (see the report): its
    # height is checked loosely; the saucer, standing on the table, within 15 %.
    assert by_id[cup]["height_m"] == pytest.approx(0.08, rel=0.30)
    assert by_id[saucer]["height_m"] == pytest.approx(0.015, rel=0.15)
    assert abs(est.pitch_deg - _true_pitch(r.world_from_camera)) < 3.0


def test_object_size_fixes_the_scale(four: tuple[synth.Rendered, np.ndarray]) -> None:
    r, photo = four
    first = estimate_from_photo(photo)
    can = _match(first.masks, r.masks, 1)  # the red cylinder, 0.10 m tall
    est = estimate_from_photo(photo, options=PhotoOnlyOptions(object_sizes={str(can): 0.10}))
    assert est.assumptions["camera_height_source"] == f"object_size:{can}"
    assert est.camera_height == pytest.approx(float(r.world_from_camera[2, 3]), rel=0.15)
    assert first.assumptions["camera_height_source"] == "default"


def test_plain_table_falls_back_loudly(nested: tuple[synth.Rendered, np.ndarray]) -> None:
    r, _ = nested
    est = estimate_from_photo(r.rgb)  # no lines on the table, no known intrinsics
    assert est.intrinsics_source == "default"
    assert est.assumptions["pitch_roll_source"] == "default"
    assert est.pitch_deg == pytest.approx(PhotoOnlyOptions().default_pitch_deg)
    assert any("field of view" in w for w in est.warnings)
    assert any("vanishing line" in w for w in est.warnings)
    assert est.assumptions["camera_height_source"] == "default"
    # Still two objects: segmentation does not depend on the geometry.
    assert len([i for i in np.unique(est.masks) if i]) == 2


@pytest.mark.parametrize(("pitch", "roll"), [(40.0, 10.0), (55.0, -6.0)])
def test_round_outline_gives_pitch_and_roll(pitch: float, roll: float) -> None:
    import cv2

    from cast_sim.reconstruct.photo_only.intrinsics import normal_from_round_outline
    from cast_sim.reconstruct.photo_only.metrology import camera_from_plane

    w, h, f = 640, 480, 560.0
    K = np.array([[f, 0.0, w / 2], [0.0, f, h / 2], [0.0, 0.0, 1.0]])  # noqa: N806
    cam_from_plane = camera_from_plane(normal_from_pitch_roll(pitch, roll), 0.45)
    plane_from_cam = np.linalg.inv(cam_from_plane)
    origin, axis = plane_from_cam[:3, 3], plane_from_cam[:3, 2]
    centre = origin - origin[2] / axis[2] * axis  # where the optical axis meets the table
    a = np.linspace(0, 2 * np.pi, 200, endpoint=False)
    rim = np.column_stack([centre[0] + 0.08 * np.cos(a), centre[1] + 0.08 * np.sin(a), np.zeros_like(a)])
    cam = (cam_from_plane[:3, :3] @ rim.T).T + cam_from_plane[:3, 3]
    uv = (K @ cam.T).T
    poly = np.round(uv[:, :2] / uv[:, 2:]).astype(np.int32)
    masks = np.zeros((h, w), np.uint16)
    cv2.fillPoly(masks, [poly], 1)
    found = normal_from_round_outline(masks, K)
    assert found is not None and found[1] == 1
    p, r = pitch_roll_deg(found[0])
    assert p == pytest.approx(pitch, abs=3.0) and r == pytest.approx(roll, abs=3.0)


@pytest.mark.parametrize("on_top", [False, True])
def test_can_behind_a_book_stands_on_the_table(on_top: bool) -> None:
    """A can touching a book from behind shows its bottom edge only along the book's far top
    edge, as a can standing at that edge would; a footprint fitted there lies behind the book,
    where nothing could hold it, so the can stands on the table. On the book, it stands on it."""
    book = _box((0.10, 0.16, 0.04), 0.0, 0.0, 0.0)
    can = _cylinder(0.035, 0.10, 0.0, 0.0, z0=0.04) if on_top else _cylinder(0.035, 0.10, 0.0865, 0.0)
    r = synth.render([book, can], [(40, 60, 200), (220, 60, 40)], synth.orbit_camera(35, 180, 0.6), W, H, 60)
    est = estimate_from_photo(_tiles(r), options=PhotoOnlyOptions(camera_height=float(r.world_from_camera[2, 3])))
    book_id, can_id = _match(est.masks, r.masks, 1), _match(est.masks, r.masks, 2)
    assert book_id != can_id and _iou(est.masks == can_id, r.masks == 2) > 0.6
    by_id = {o["mask_id"]: o for o in est.assumptions["objects"]}
    assert by_id[can_id]["stands_on"] == (book_id if on_top else 0)
