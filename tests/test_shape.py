"""Single-view shape completion on ray-cast RGB-D views of known meshes."""

from __future__ import annotations

import time

import numpy as np
import pytest
import trimesh
from scipy import ndimage
from scipy.spatial import cKDTree
from synth import Rendered, mug, orbit_camera, render

from cast_sim.errors import InputError, ReconstructError
from cast_sim.reconstruct.shape import (
    Completion,
    CompletionOptions,
    _fit_ellipsoid,
    complete_object,
)
from cast_sim.reconstruct.voxels import project

TARGET = np.array([0.0, 0.0, 0.04])


def _box(size: tuple[float, float, float], at: tuple[float, float] = (0.0, 0.0), z0: float = 0.0) -> trimesh.Trimesh:
    m = trimesh.creation.box(size)
    m.apply_translation((at[0], at[1], z0 + size[2] / 2))
    return m


def _cylinder() -> trimesh.Trimesh:
    m = trimesh.creation.cylinder(radius=0.035, height=0.1, sections=64)
    m.apply_translation((0, 0, 0.05))
    return m


def _view(meshes: list[trimesh.Trimesh], azimuth: float = 30.0, elevation: float = 40.0) -> Rendered:
    cam = orbit_camera(elevation, azimuth, 0.6, TARGET)
    return render(meshes, [(200, 60, 50)] * len(meshes), cam, width=320, height=240)


def _complete(r: Rendered, mask_id: int = 1, **kw: object) -> tuple[Completion, float]:
    t0 = time.perf_counter()
    c = complete_object(mask_id, r.masks, r.depth, r.K, r.world_from_camera, CompletionOptions(**kw))
    return c, time.perf_counter() - t0


def _chamfer(a: trimesh.Trimesh, b: trimesh.Trimesh, n: int = 20000) -> float:
    """Symmetric mean surface distance (metres): the mean of both one-sided means."""
    pa, _ = trimesh.sample.sample_surface(a, n, seed=0)
    pb, _ = trimesh.sample.sample_surface(b, n, seed=1)
    return 0.5 * (cKDTree(pb).query(pa)[0].mean() + cKDTree(pa).query(pb)[0].mean())


def _check(name: str, truth: trimesh.Trimesh, r: Rendered, mask_id: int = 1) -> Completion:
    c, seconds = _complete(r, mask_id)
    m = c.mesh_world
    vol_err = (m.volume - truth.volume) / truth.volume
    chamfer = _chamfer(m, truth)
    print(f"\n{name}: method={c.method} score={c.score:.3f} points={c.visible_points} faces={len(m.faces)} "
          f"volume error={vol_err * 100:+.1f}% chamfer={chamfer * 1000:.2f} mm time={seconds:.2f} s")
    assert m.is_watertight and m.is_volume
    assert len(m.faces) <= 4000
    assert abs(vol_err) < 0.15
    assert chamfer < 0.003
    assert 0.0 <= c.score <= 1.0
    assert c.method == "carve" or c.method.startswith("carve+")
    assert c.visible_points == int(((r.masks == mask_id) & np.isfinite(r.depth)).sum())
    return c


def test_box_completion() -> None:
    box = _box((0.08, 0.06, 0.05))
    c = _check("box", box, _view([box]))
    lo, hi = c.mesh_world.bounds
    assert lo[2] == pytest.approx(0.0, abs=1e-6)  # sits on the support, not below it
    np.testing.assert_allclose(hi - lo, box.extents, atol=0.004)


def test_cylinder_completion() -> None:
    cyl = _cylinder()
    c = _check("cylinder", cyl, _view([cyl]))
    assert c.mesh_world.bounds[0, 2] == pytest.approx(0.0, abs=1e-6)


def test_mug_stays_concave() -> None:
    true_mug = mug()
    c = _check("mug", true_mug, _view([true_mug]))
    m = c.mesh_world
    # The centre of the cavity (above the 8 mm base) is open, and so is the handle's hole.
    assert not m.contains([[0.0, 0.0, 0.05], [0.0, 0.0, 0.08]]).any()
    assert m.contains([[0.0, 0.0, 0.003]]).all()  # the hidden base is filled
    assert m.volume < 0.5 * m.convex_hull.volume


def test_completion_respects_free_space() -> None:
    """No surface of the completion lies in front of what the camera saw."""
    true_mug = mug()
    r = _view([true_mug])
    c, _ = _complete(r)
    pts, _ = trimesh.sample.sample_surface(c.mesh_world, 5000, seed=0)
    rows, cols, z, valid = project(pts, r.K, r.world_from_camera, r.depth.shape[1], r.depth.shape[0])
    # Nearest observed depth within a pixel: silhouettes are only known to a pixel.
    nearest = ndimage.minimum_filter(np.nan_to_num(r.depth, nan=np.inf), size=3)[rows, cols]
    ok = valid & np.isfinite(nearest)
    in_front = z[ok] < nearest[ok] - 0.004  # two voxels: discretisation and smoothing
    print(f"\nsurface in observed free space: {in_front.mean() * 100:.2f}%")
    assert in_front.mean() < 0.002


def test_stacked_box_stops_at_lower_top() -> None:
    lower = _box((0.2, 0.16, 0.03))
    upper = _box((0.06, 0.05, 0.05), at=(0.01, 0.0), z0=0.03)
    r = _view([lower, upper])
    c = _check("stacked upper box", upper, r, mask_id=2)
    assert c.mesh_world.bounds[0, 2] == pytest.approx(0.03, abs=0.001)
    c_lower, _ = _complete(r, mask_id=1)
    assert c_lower.mesh_world.bounds[1, 2] == pytest.approx(0.03, abs=0.003)


def test_mug_on_plate_stops_at_plate_top() -> None:
    """The support below the mug is the plate's top, estimated from the plate seen around it."""
    plate = trimesh.creation.cylinder(radius=0.1, height=0.012, sections=64)
    plate.apply_translation((0, 0, 0.006))
    on_plate = mug()
    on_plate.apply_translation((0, 0, 0.012))
    c = _check("mug on plate", on_plate, _view([plate, on_plate]), mask_id=2)
    assert c.mesh_world.bounds[0, 2] == pytest.approx(0.012, abs=0.001)


@pytest.mark.parametrize("height", [0.0375, 0.041, 0.0435])
def test_book_top_hidden_by_a_can_stays_at_the_seen_height(height: float) -> None:
    """The parts of a book's top hidden by the can on it come from the prior, on a voxel grid
    (3.75 mm here); they must still end at the height the visible top shows (what the can
    rests on), wherever that height falls between voxel centres: half a voxel high was 1.2 mm."""
    book = _box((0.18, 0.12, height))
    can = _cylinder()
    can.apply_translation((0.02, 0.0, height))
    c, _ = _complete(_view([book, can], elevation=35.0), mask_id=1)
    assert c.method == "carve+box"
    assert c.mesh_world.vertices[:, 2].max() == pytest.approx(height, abs=5e-4)


def test_low_object_in_front_is_not_a_support() -> None:
    """A book hiding the mug's foot is in front of it, not under it: the mug still reaches z = 0."""
    book = _box((0.08, 0.2, 0.04), at=(0.1, 0.0))
    true_mug = mug()
    c = _check("mug behind a book", true_mug, _view([book, true_mug], azimuth=0.0), mask_id=2)
    assert c.mesh_world.bounds[0, 2] == pytest.approx(0.0, abs=1e-5)


@pytest.mark.parametrize("yaw_deg", [25.0, 40.0])
def test_a_yawed_box_is_not_completed_too_large(yaw_deg: float) -> None:
    """The box prior's rectangle spans the footprint's voxel centres and the iso-surface puts
    its faces on the voxel faces; it used to be widened by half a voxel as well, which on a
    box turned across the grid put the hidden sides 0.3-0.4 mm too far out on average (and
    benchmark boxes 0.5-1.4 mm, sinking into their neighbours)."""
    box = _box((0.1, 0.04, 0.12))
    box.apply_transform(trimesh.transformations.rotation_matrix(np.radians(yaw_deg), (0, 0, 1)))
    c, _ = _complete(_view([box]))
    assert c.method == "carve+box"
    points, _ = trimesh.sample.sample_surface(c.mesh_world, 20000, seed=0)
    outside = -trimesh.proximity.signed_distance(box, points)  # trimesh: positive inside
    assert abs(outside.mean()) < 3e-4, outside.mean()
    assert _chamfer(c.mesh_world, box) < 0.0009


def test_box_prior_fills_occluded_part() -> None:
    """Half of a box hidden behind a wall: the box prior completes what carving cannot."""
    box = _box((0.08, 0.06, 0.05))
    wall = _box((0.03, 0.12, 0.09), at=(0.08, 0.085))
    r = _view([box, wall], azimuth=10.0)
    with_priors, _ = _complete(r)
    carve_only, _ = _complete(r, priors=())
    err = abs(with_priors.mesh_world.volume - box.volume) / box.volume
    err_carve = abs(carve_only.mesh_world.volume - box.volume) / box.volume
    print(f"\noccluded box: {with_priors.method} volume error {err * 100:.1f}% (carve only {err_carve * 100:.1f}%)")
    assert carve_only.method == "carve"
    assert with_priors.method != "carve"
    assert err < 0.5 * err_carve


@pytest.mark.parametrize("size", [(0.012, 0.012, 0.05), (0.08, 0.06, 0.05)], ids=["column", "box"])
def test_completed_base_is_flat_and_stands(size: tuple[float, float, float]) -> None:
    import mujoco

    box = _box(size)
    m = _complete(_view([box]))[0].mesh_world
    hull = m.convex_hull
    down = hull.face_normals[:, 2] < -np.cos(np.radians(0.1))
    # The base the object rests on is one flat face at the support covering most of the true base.
    assert np.allclose(hull.triangles[down][..., 2], 0.0, atol=1e-9)
    assert hull.area_faces[down].sum() > 0.6 * size[0] * size[1]
    # And it stands: a one-second drop-free settle on a plane neither tips nor slides it.
    xml = f"""<mujoco><option timestep="0.002"/><asset>
      <mesh name="m" vertex="{' '.join(map(str, m.vertices.ravel()))}" face="{' '.join(map(str, m.faces.ravel()))}"/>
      </asset><worldbody><geom type="plane" size="1 1 .1"/>
      <body name="o"><freejoint/><geom type="mesh" mesh="m" density="500"/></body></worldbody></mujoco>"""
    model = mujoco.MjModel.from_xml_string(xml)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    x0 = data.xpos[1].copy()
    mujoco.mj_step(model, data, nstep=500)
    tilt = np.degrees(np.arccos(np.clip(data.xmat[1][8], -1.0, 1.0)))
    assert tilt < 1.0 and np.linalg.norm(data.xpos[1] - x0) < 0.001


def test_fixed_voxel_size_and_face_budget() -> None:
    cyl = _cylinder()
    c, _ = _complete(_view([cyl]), voxel_size=0.004, max_faces=800)
    assert c.mesh_world.is_watertight
    assert len(c.mesh_world.faces) <= 800
    assert abs(c.mesh_world.volume - cyl.volume) / cyl.volume < 0.2


def test_bad_inputs_raise() -> None:
    box = _box((0.08, 0.06, 0.05))
    r = _view([box])
    with pytest.raises(InputError, match="rotational"):
        _complete(r, priors=("sphere",))
    with pytest.raises(InputError, match="voxel_size"):
        _complete(r, voxel_size=0.0001)
    with pytest.raises(ReconstructError, match="pixels with depth"):
        _complete(r, mask_id=7)


def _rimmed_plate(radius: float = 0.1, floor: float = 0.01, rim: float = 0.022) -> trimesh.Trimesh:
    """A solid plate: a flat floor ``floor`` high inside a rim rising to ``rim`` at the edge."""
    profile = np.array([[0.0, 0.0], [radius, 0.0], [radius, rim], [radius - 0.006, rim],
                        [radius - 0.015, floor], [0.0, floor]])
    return trimesh.creation.revolve(profile, sections=64)


def test_plate_is_filled_under_the_mug_resting_on_it() -> None:
    """The plate's floor hidden under a mug standing on it is completed, flat and below the mug."""
    plate = _rimmed_plate()
    assert plate.is_watertight and plate.volume > 0
    on_plate = mug()
    on_plate.apply_translation((0.01, -0.01, 0.01))
    r = _view([plate, on_plate])
    c, _ = _complete(r, mask_id=1)
    m = c.mesh_world
    # Under the mug (radius 4 cm): solid floor half-way up, nothing above the mug's bottom.
    ang = np.linspace(0, 2 * np.pi, 12, endpoint=False)
    xy = np.concatenate([[[0.01, -0.01]], np.c_[0.01 + 0.03 * np.cos(ang), -0.01 + 0.03 * np.sin(ang)]])
    assert m.contains(np.c_[xy, np.full(len(xy), 0.005)]).all()
    assert not m.contains(np.c_[xy, np.full(len(xy), 0.0125)]).any()
    print(f"\nplate under a mug: method={c.method} volume {m.volume / plate.volume * 100:.0f}% of the truth")
    c_mug = _check("mug on a rimmed plate", on_plate, r, mask_id=2)
    assert c_mug.mesh_world.bounds[0, 2] == pytest.approx(0.01, abs=0.0015)


def test_object_resting_on_a_plate_is_not_its_support() -> None:
    """A plate whose foot hides under its flared rim still reaches down to the table.

    Its lowest visible point is then a centimetre up, as high as the bottom of the mug
    standing in its middle; the mug is seen all around the plate's centre but lies
    inside the plate's footprint, so it must not be taken for what the plate rests on
    (the plate would float 1 cm up with the mug on it).
    """
    profile = np.array([[0.0, 0.0], [0.06, 0.0], [0.06, 0.006], [0.1, 0.012], [0.1, 0.022],
                        [0.094, 0.022], [0.085, 0.01], [0.0, 0.01]])
    plate = trimesh.creation.revolve(profile, sections=64)
    assert plate.is_watertight and plate.volume > 0
    on_plate = mug()
    on_plate.apply_translation((0.0, 0.0, 0.01))
    r = _view([plate, on_plate], elevation=35.0)
    rows, cols = np.nonzero((r.masks == 1) & np.isfinite(r.depth))
    z = r.depth[rows, cols]
    cam = np.stack([(cols + 0.5 - r.K[0, 2]) / r.K[0, 0] * z, (rows + 0.5 - r.K[1, 2]) / r.K[1, 1] * z, z], 1)
    lowest_seen = float(np.percentile(cam @ r.world_from_camera[2, :3] + r.world_from_camera[2, 3], 0.5))
    assert lowest_seen > 0.005  # the case under test: the plate's foot is out of sight
    c, _ = _complete(r, mask_id=1)
    m = c.mesh_world
    print(f"\nplate with a hidden foot: method={c.method} bottom {m.bounds[0, 2] * 1000:.1f} mm, "
          f"lowest seen {lowest_seen * 1000:.1f} mm")
    assert m.bounds[0, 2] < 0.002
    assert m.contains([[0.0, 0.08, 0.004], [0.03, 0.0, 0.004]]).any()


def _bowl(r_foot: float = 0.03, r_top: float = 0.075, h: float = 0.055, floor: float = 0.008,
          wall: float = 0.006) -> trimesh.Trimesh:
    """A solid bowl: a flat inner floor ``floor`` high, walls flaring from ``r_foot`` to ``r_top``."""
    inner_foot = r_foot - wall + (r_top - r_foot) * floor / h
    profile = np.array([[0.0, 0.0], [r_foot, 0.0], [r_top, h], [r_top - wall, h], [inner_foot, floor], [0.0, floor]])
    return trimesh.creation.revolve(profile, sections=64)


@pytest.mark.parametrize("offset", [0.008, 0.015])
def test_bowl_floor_hidden_under_a_fruit_stays_flat(offset: float) -> None:
    """A fruit off the centre of a narrow bowl: close around it the bowl's floor gives way to
    its wall, and filling the hidden floor to the median height around the fruit raised it
    4 and 10 mm (a bump the fruit rocked on in simulation)."""
    bowl = _bowl()
    fruit = trimesh.creation.icosphere(subdivisions=3, radius=0.03)
    fruit.apply_translation((offset, 0.0, 0.038))
    c, _ = _complete(_view([bowl, fruit], azimuth=30.0, elevation=45.0), mask_id=1)
    hits, _, _ = c.mesh_world.ray.intersects_location(np.array([[offset, 0.0, 0.3]]), np.array([[0.0, 0.0, -1.0]]))
    assert len(hits) and hits[:, 2].max() < 0.008 + 0.0015


@pytest.mark.parametrize("seed", [0, 2])
def test_noisy_box_top_under_a_box_stays_below_it(seed: int) -> None:
    """With 3 mm depth noise a box's top height (a high percentile of its points) comes out
    about 5 mm high, and the box prior filled the hidden top under the box standing on it up
    to there, 5 mm into it. It stops at the upper box's bottom."""
    lower = _box((0.12, 0.1, 0.05))
    upper = _box((0.06, 0.05, 0.04), at=(0.01, 0.0), z0=0.05)
    r = _view([lower, upper], azimuth=30.0 + 40.0 * seed, elevation=45.0)
    depth = r.depth + np.random.default_rng(seed).normal(0.0, 0.003, r.depth.shape).astype(np.float32)
    c = complete_object(1, r.masks, depth, r.K, r.world_from_camera)
    hits, _, _ = c.mesh_world.ray.intersects_location(np.array([[0.01, 0.0, 0.3]]), np.array([[0.0, 0.0, -1.0]]))
    assert len(hits) and abs(hits[:, 2].max() - 0.05) < 0.0015


def _fruit(radii: tuple[float, float, float], at: tuple[float, float, float]) -> trimesh.Trimesh:
    """An ellipsoid (a fruit) with its lowest point at ``at``."""
    m = trimesh.creation.icosphere(subdivisions=3, radius=1.0)
    m.apply_scale(radii)
    m.apply_translation((at[0], at[1], at[2] + radii[2]))
    return m


def test_fit_ellipsoid_recovers_one_from_its_upper_half_and_rejects_a_box() -> None:
    rng = np.random.default_rng(0)
    d = rng.normal(size=(3000, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    d = d[d[:, 2] > -0.2]  # what a camera above sees: the upper half and a little below
    yaw = np.radians(25.0)
    r = np.array([[np.cos(yaw), -np.sin(yaw), 0.0], [np.sin(yaw), np.cos(yaw), 0.0], [0.0, 0.0, 1.0]])
    centre = np.array([0.1, -0.05, 0.03])
    points = (d * (0.03, 0.026, 0.025)) @ r.T + centre
    fit = _fit_ellipsoid(points, 0.002)
    assert fit is not None
    c, m = fit
    np.testing.assert_allclose(c, centre, atol=2e-4)
    np.testing.assert_allclose(np.sort(1.0 / np.sqrt(np.linalg.eigvalsh(m))), [0.025, 0.026, 0.03], atol=2e-4)
    box = trimesh.creation.box((0.06, 0.05, 0.04)).sample(3000)
    assert _fit_ellipsoid(box[box[:, 2] > -0.01], 0.002) is None


@pytest.mark.parametrize("on", ["table", "bowl", "narrow bowl"])
def test_fruit_is_completed_round_underneath(on: str) -> None:
    """A fruit's hidden lower half is round, not a column filled down to the support: in a
    bowl that column's rim sank into the bowl's wall, and the correction lifted the fruit
    3-5 mm out of it. In a bowl whose floor the fruit covers, what shows around it is the
    wall (read as a support 15-18 mm up); the fruit still reaches down to the floor."""
    floor = 0.0 if on == "table" else 0.008
    fruit = _fruit((0.028, 0.026, 0.024) if on != "narrow bowl" else (0.0295, 0.0285, 0.028), (0.0, 0.0, floor))
    bowl = {"table": None, "bowl": _bowl(r_foot=0.04, r_top=0.08), "narrow bowl": _bowl(r_foot=0.03, r_top=0.072, h=0.057)}[on]
    scene = [fruit] if bowl is None else [bowl, fruit]
    r = _view(scene, azimuth=30.0, elevation=45.0)
    c, _ = _complete(r, mask_id=len(scene))
    m = c.mesh_world
    print(f"\nfruit on a {on}: {c.method}, chamfer {_chamfer(m, fruit) * 1000:.2f} mm, bottom {m.bounds[0, 2] * 1000:.1f} mm")
    assert c.method == "carve+ellipsoid"
    assert _chamfer(m, fruit) < 0.0012
    assert abs(m.bounds[0, 2] - floor) < 0.001
    # 4 mm above the support and 24 mm out the fruit's surface is 17 mm from its axis.
    ring = [[0.022 * np.cos(a), 0.022 * np.sin(a), floor + 0.004] for a in np.linspace(0, 2 * np.pi, 12, endpoint=False)]
    assert not m.contains(ring).any()


@pytest.mark.parametrize("make", ["box", "cylinder", "mug"])
def test_objects_that_are_not_round_are_not_ellipsoids(make: str) -> None:
    mesh = {"box": lambda: _box((0.08, 0.06, 0.05)), "cylinder": _cylinder, "mug": mug}[make]()
    c, _ = _complete(_view([mesh]))
    assert c.method != "carve+ellipsoid"


@pytest.mark.parametrize("elevation", [25.0, 35.0])
def test_carving_fills_the_shadow_of_a_ball_resting_near_a_plates_rim(elevation: float) -> None:
    """The ball hides the plate's floor behind it as well as under it; near the rim that
    hidden floor opens onto the outside of the footprint (a notch no cavity rule closes),
    and the plate was left with no floor there, under half the ball."""
    plate = _rimmed_plate()
    away = -np.array([np.cos(np.radians(30.0)), np.sin(np.radians(30.0))])
    ball = _fruit((0.025, 0.025, 0.025), (0.045 * away[0], 0.045 * away[1], 0.01))
    c, _ = _complete(_view([plate, ball], azimuth=30.0, elevation=elevation), mask_id=1, priors=())
    assert c.method == "carve"
    for t in np.linspace(0.0, 0.08, 17):
        hits, _, _ = c.mesh_world.ray.intersects_location(np.array([[*(t * away), 0.3]]), np.array([[0.0, 0.0, -1.0]]))
        assert len(hits) and abs(hits[:, 2].max() - 0.01) < 0.0015, t


@pytest.mark.parametrize("azimuth", [30.0, 120.0])
def test_bowl_floor_seen_past_its_near_rim_stays_flat(azimuth: float) -> None:
    """Seen low, a bowl's near rim hides the near part of its floor. That hidden part ran on
    at a wall's thickness above the support (11 mm for an 8 mm floor), and the carved voxels
    the rotational prior left out, kept just under the iso-level, pulled the surface up to
    them; a fruit resting there was lifted 3 mm."""
    c, _ = _complete(_view([_bowl(r_foot=0.04, r_top=0.08)], azimuth=azimuth, elevation=30.0), mask_id=1)
    xy = [(x, y) for x in np.linspace(-0.03, 0.03, 7) for y in np.linspace(-0.03, 0.03, 7) if np.hypot(x, y) <= 0.03]
    tops = []
    for x, y in xy:
        hits, _, _ = c.mesh_world.ray.intersects_location(np.array([[x, y, 0.3]]), np.array([[0.0, 0.0, -1.0]]))
        tops.append(hits[:, 2].max() if len(hits) else np.nan)
    print(f"\nbowl floor seen from azimuth {azimuth}: {c.method}, {np.nanmin(tops) * 1000:.1f}-{np.nanmax(tops) * 1000:.1f} mm")
    assert np.all(np.abs(np.array(tops) - 0.008) < 0.002)


def test_smoothing_keeps_the_carved_volume() -> None:
    """Taubin smoothing removes voxel steps without shrinking: a shrinking smoother pulled
    every completed surface about 1 % inside the silhouette it was carved to."""
    import logging

    from skimage import measure

    from cast_sim.diagnostics import Diagnostics
    from cast_sim.reconstruct.shape import _finish

    voxel, radius = 0.003, 0.03
    axis = np.arange(-0.045, 0.045 + 1e-9, voxel)
    x, y, z = np.meshgrid(axis, axis, axis, indexing="ij")
    occupancy = (np.sqrt(x**2 + y**2 + z**2) < radius).astype(float)
    verts, faces, _, _ = measure.marching_cubes(occupancy, 0.5, spacing=(voxel,) * 3)
    carved = trimesh.Trimesh(verts, faces[:, ::-1])
    assert carved.is_volume
    smoothed = _finish(carved, support=-1.0, voxel=voxel, max_faces=10**6,
                       diag=Diagnostics(logging.getLogger("test")))
    assert smoothed.volume == pytest.approx(carved.volume, rel=0.005)
    assert not np.array_equal(smoothed.vertices, carved.vertices)  # it did smooth


def _silhouette_iou(mesh: trimesh.Trimesh, r: Rendered, mask_id: int = 1) -> float:
    """IoU of the mesh's silhouette through the view's camera with the object's mask."""
    h, w = r.masks.shape
    own = render([mesh], [(0, 0, 0)], r.world_from_camera, width=w, height=h, plane=False).masks == 1
    seen = r.masks == mask_id
    return float((own & seen).sum() / (own | seen).sum())


def _radius_at(mesh: trimesh.Trimesh, z: float) -> float:
    """Median distance from the vertical axis through the origin of the mesh's cross-section
    at height ``z`` (NaN where the mesh does not reach)."""
    section = mesh.section(plane_origin=[0.0, 0.0, z], plane_normal=[0.0, 0.0, 1.0])
    if section is None:
        return float("nan")
    return float(np.median(np.linalg.norm(section.vertices[:, :2], axis=1)))


@pytest.mark.parametrize("elevation", [35.0, 45.0, 60.0])
def test_cone_radius_follows_its_silhouette(elevation: float) -> None:
    """The rotational prior follows the seen profile at every height, and the completed
    cone's silhouette covers its mask. A cone's footprint is only its seen front: the circle
    of its outline sat 2-4 mm towards the camera and 4-5 mm too small, the far side came out
    up to 4 mm thin, and at 35 degrees the mirror prior beat it."""
    cone = trimesh.creation.cone(radius=0.04, height=0.1, sections=96)
    r = _view([cone], elevation=elevation)
    c, _ = _complete(r)
    assert c.method == "carve+rotational"
    for z in (0.005, 0.03, 0.06, 0.085):
        truth = 0.04 * (1.0 - z / 0.1)
        assert _radius_at(c.mesh_world, z) == pytest.approx(truth, abs=0.0015), z
    assert _silhouette_iou(c.mesh_world, r) >= 0.95


def test_flaring_bowl_has_no_skirt_under_its_near_wall() -> None:
    """Under a bowl's near wall the camera sees the table: the space just above it is free
    too, right down to the support, so the completed base is the foot, not a thin disc out to
    the rim (which the depth margin alone left there)."""
    bowl = _bowl()
    r = _view([bowl], elevation=40.0)
    c, _ = _complete(r)
    assert _radius_at(c.mesh_world, 0.0005) < 0.03 + 0.003
    assert _silhouette_iou(c.mesh_world, r) >= 0.95


def test_free_space_reaches_down_to_a_seen_support() -> None:
    """Pixels that see the support judge free space by height: every sample above the
    support on their rays is in front of what they see, however close to it."""
    from cast_sim.reconstruct.voxels import Grid, free_space

    r = _view([], elevation=40.0)
    grid = Grid(origin=np.array([-0.02, -0.02, 0.0]), voxel=0.002, shape=(20, 20, 5))
    by_depth = free_space(grid, r.depth, r.K, r.world_from_camera, margin=0.001)
    by_height = free_space(grid, r.depth, r.K, r.world_from_camera, margin=0.001,
                           floor=np.isfinite(r.depth))
    assert by_depth[:, :, 0].max() < 1.0  # the margin keeps a band above the table
    np.testing.assert_array_equal(by_height, 1.0)
    np.testing.assert_array_equal(by_height[:, :, 2:], by_depth[:, :, 2:])


@pytest.mark.parametrize("azimuth", [20.0, 60.0])
def test_box_hidden_under_a_box_of_its_size_is_completed_under_it(azimuth: float) -> None:
    """A box under a box of about its footprint shows only as a band below it: it is
    completed under the upper box, up to its bottom, and the upper box rests on it (with no
    ring of the lower one seen around it, the upper came down to the table and the lower
    was a sliver in front)."""
    lower = _box((0.12, 0.10, 0.05))
    upper = _box((0.12, 0.105, 0.06), z0=0.05)
    r = _view([lower, upper], azimuth=azimuth, elevation=40.0)
    assert (r.masks == 1).sum() < 0.5 * (r.masks == 2).sum()  # mostly hidden
    c_upper, _ = _complete(r, mask_id=2)
    c_lower, _ = _complete(r, mask_id=1)
    assert c_upper.mesh_world.bounds[0, 2] == pytest.approx(0.05, abs=0.003)
    lo, hi = c_lower.mesh_world.bounds
    assert hi[2] == pytest.approx(0.05, abs=0.003) and lo[2] == pytest.approx(0.0, abs=1e-6)
    np.testing.assert_allclose(hi[:2] - lo[:2], (0.12, 0.10), atol=0.008)
    assert _chamfer(c_lower.mesh_world, lower) < 0.004
