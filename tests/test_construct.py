"""Collision parts built from a body's profile: within the tolerance, few, and not CoACD's."""

from __future__ import annotations

import json
from pathlib import Path

import mujoco
import numpy as np
import pytest
import synth
import trimesh

from cast_sim.checks import OptionError
from cast_sim.export import CoacdOptions, ExportOptions, collision, decompose_meshes, export
from cast_sim.export.construct import CHORD_SHARE, profile_parts, read_profile
from cast_sim.export.refine import SurfaceQuery, part_fit
from cast_sim.scene import Camera, Scene, SceneObject, load


def _bowl(scale: tuple[float, float, float] = (1.0, 1.0, 1.0)) -> trimesh.Trimesh:
    """A bowl 14 cm across and 5 cm deep with a curved wall and a flat 8 mm floor."""
    t = np.linspace(0.0, 1.0, 12)
    outer = np.column_stack([0.045 + 0.025 * t**0.8, 0.05 * t])
    inner = np.column_stack([0.040 + 0.024 * t[::-1] ** 0.8, 0.008 + 0.042 * t[::-1]])
    bowl = trimesh.creation.revolve(np.vstack([[0.0, 0.0], outer, inner, [0.0, 0.008]]), sections=96)
    bowl.apply_scale(scale)
    return bowl


def _tube() -> trimesh.Trimesh:
    tube = trimesh.creation.annulus(r_min=0.03, r_max=0.035, height=0.06, sections=96)
    tube.apply_translation((0.0, 0.0, 0.03))
    return tube


def _no_coacd(monkeypatch: pytest.MonkeyPatch) -> None:
    def refuse(*_args, **_kwargs):
        raise AssertionError("CoACD ran on a body with a profile")

    monkeypatch.setattr(collision, "_run_one", refuse)


@pytest.mark.parametrize("tolerance_mm", [1.0, 2.0, 4.0])
def test_a_bowl_is_built_within_the_tolerance(tolerance_mm: float, monkeypatch: pytest.MonkeyPatch) -> None:
    """No part stands more than the tolerance outside the bowl, the parts cover it, each
    keeps the vertex cap, and CoACD never runs."""
    _no_coacd(monkeypatch)
    options = CoacdOptions(tolerance_mm=tolerance_mm)
    (d,) = decompose_meshes([_bowl()], options, use_cache=False)
    assert d.method == "profile"
    assert d.fit.worst_excess <= options.tolerance * 1.01
    assert d.fit.coverage >= 0.98
    assert all(len(p.vertices) <= options.max_hull_vertices and p.is_convex for p in d.parts)
    assert 2 <= len(d.parts) <= options.max_hulls
    # The fit is measured, not copied: the parts' own hull samples agree with it.
    surface = SurfaceQuery(_bowl())
    for part in d.parts:
        assert surface.distance(part.sample(300)).max() <= options.tolerance * 1.05


def test_a_looser_tolerance_takes_fewer_parts() -> None:
    counts = [len(decompose_meshes([_bowl()], CoacdOptions(tolerance_mm=t), use_cache=False)[0].parts)
              for t in (1.0, 2.0, 4.0)]
    assert counts[0] > counts[1] > counts[2]


def test_a_tube_is_cut_into_as_many_sectors_as_its_centred_chord_needs() -> None:
    """A vertical wall of inner radius r takes about the fewest K sectors with
    r tan^2(pi / 2K) <= CHORD_SHARE tolerance: each chord is centred on the bore, so the parts
    stand out of it and leave it uncovered by as much, each within the tolerance (and take
    fewer sectors than a chord through the bore, r (1 - cos(pi / K)) <= tolerance)."""
    tolerance = 1e-3
    points = profile_parts(_tube(), tolerance, 64, 64)
    assert points is not None
    need = int(np.ceil(np.pi / (2.0 * np.arctan(np.sqrt(CHORD_SHARE * tolerance / 0.03)))))
    through_the_bore = int(np.ceil(np.pi / np.arccos(1.0 - tolerance / 0.03)))
    assert need <= len(points) <= need + 1 < through_the_bore
    hulls = [trimesh.convex.convex_hull(p) for p in points]
    surface = SurfaceQuery(_tube())
    fit = part_fit(hulls, surface, tolerance)
    assert fit.worst_excess <= CHORD_SHARE * tolerance * 1.05 and fit.coverage >= 0.99
    # The bore at a sector's end is uncovered by half the sagitta, no more.
    assert part_fit(hulls, surface, CHORD_SHARE * tolerance * 1.05).coverage == 1.0


def test_the_profile_of_a_bowl_has_its_floor_and_its_opening() -> None:
    profile = read_profile(_bowl(), 2e-3)
    assert profile is not None
    assert np.allclose(profile.center, 0.0, atol=5e-4)
    floor = profile.z < 0.008 - 1e-3
    assert (profile.r_in[floor] == 0.0).all()  # the axis runs through the floor
    assert (profile.r_in[profile.z > 0.012] > 0.03).all()  # and through the opening above it
    assert profile.z[0] == pytest.approx(0.0) and profile.z[-1] == pytest.approx(0.05)


def test_a_bowl_out_of_round_is_followed(monkeypatch: pytest.MonkeyPatch) -> None:
    """Each angle keeps its own radii: a bowl 10 % wider one way than the other is built too."""
    _no_coacd(monkeypatch)
    options = CoacdOptions(tolerance_mm=2.0)
    (d,) = decompose_meshes([_bowl((1.1, 0.95, 1.0))], options, use_cache=False)
    assert d.method == "profile"
    # Out of round, the chords between angles stand off a little more in places.
    assert d.fit.excess_share <= collision.BUILT_EXCESS_SHARE and d.fit.coverage >= 0.98
    assert d.fit.worst_excess <= 1.5 * options.tolerance


def test_a_mug_is_built_with_its_handle_and_the_hole_in_it(monkeypatch: pytest.MonkeyPatch) -> None:
    """The handle is off the body's profile: the surface the body's parts leave uncovered gets
    parts of its own, halved until they keep to the tolerance, so the hole stays open."""
    _no_coacd(monkeypatch)
    options = CoacdOptions(tolerance_mm=2.0)
    (d,) = decompose_meshes([synth.mug()], options, use_cache=False)
    assert d.method == "profile"
    assert d.fit.coverage >= 0.98 and d.fit.excess_share <= collision.BUILT_EXCESS_SHARE
    # synth.mug: radius 4 cm; the handle's ring of radius 2.5 cm (tube 6 mm) is centred 1.2 cm
    # outside the wall at mid-height: its hole is between 4.0 and 7.1 cm out.
    hole = np.array([[0.055, 0.0, 0.045], [0.06, 0.0, 0.05]])
    assert not any(trimesh.convex.is_convex(p) and p.contains(hole).any() for p in d.parts)
    handle = [p for p in d.parts if p.bounds[1][0] > 0.06]
    assert len(handle) >= 3  # the arc is cut, not one hull across its hole


def test_construct_off_runs_coacd() -> None:
    (d,) = decompose_meshes([_tube()], CoacdOptions(construct=False, threshold=0.1, resolution=500,
                                                    mcts_iterations=30, mcts_nodes=8, mcts_max_depth=2),
                            use_cache=False)
    assert d.method == "coacd"


@pytest.mark.parametrize("value", [0.0, -1.0, float("nan"), 51.0, True])
def test_tolerance_is_checked(value: float) -> None:
    with pytest.raises(OptionError, match="tolerance_mm"):
        CoacdOptions(tolerance_mm=value)


def test_a_ball_dropped_into_the_built_bowl_stays_in_it(tmp_path: Path) -> None:
    """The built parts keep the bowl's floor and its opening: a ball dropped into it in MuJoCo
    comes to rest on the floor, inside the rim; scene.json reports the bowl's fit."""
    bowl = _bowl()
    cam = Camera(64, 48, 50.0, 50.0, 32.0, 24.0, synth.orbit_camera(40, 180, 0.6))
    scene = Scene(camera=cam, objects=(SceneObject("bowl_0", "bowl", 1, bowl, np.eye(4), np.eye(4)),))
    out = tmp_path / "s"
    export(scene, out, formats=("mjcf",), options=ExportOptions(cache=False, preview=False, texture_size=0))
    doc = json.loads((out / "scene.json").read_text())
    (obj,) = doc["objects"]
    assert obj["collision_method"] == "profile"
    fit = obj["collision_fit"]
    assert fit["tolerance_mm"] == 2.0 and fit["worst_excess_mm"] <= 2.02 and fit["coverage"] >= 0.98
    assert load(out).objects[0].collision_fit == fit

    spec = mujoco.MjSpec.from_file(str(out / "scene.xml"))
    ball = spec.worldbody.add_body(name="ball", pos=[0.0, 0.0, 0.08])
    ball.add_freejoint()
    ball.add_geom(type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[0.015, 0, 0], density=800)
    model = spec.compile()
    data = mujoco.MjData(model)
    for _ in range(int(1.5 / model.opt.timestep)):
        mujoco.mj_step(model, data)
    x, y, z = data.body("ball").xpos
    assert np.hypot(x, y) < 0.04  # inside the rim
    assert 0.008 + 0.015 - 2.5e-3 < z < 0.008 + 0.015 + 2.5e-3  # on the floor, within the tolerance


def test_a_built_base_stands_on_three_parts() -> None:
    """MuJoCo and Drake touch two convex parts at one point: the floor is three wedges, so
    what a bowl stands on (or holds) meets it at three points, spread round the axis."""
    (d,) = decompose_meshes([_bowl()], CoacdOptions(tolerance_mm=2.0), use_cache=False)
    base = [p for p in d.parts if p.bounds[0][2] < 1e-6]
    assert len(base) == 3
    centres = np.array([p.centroid[:2] for p in base])
    angles = np.sort(np.degrees(np.arctan2(centres[:, 1], centres[:, 0])) % 360)
    assert np.allclose(np.diff(np.r_[angles, angles[0] + 360]), 120, atol=15)


def test_only_completions_of_revolution_are_built_in_a_scene() -> None:
    """The completion knows the shape: a box or a free-form completion stays CoACD's (and a
    mesh with no completion on record is tried, its built parts measured)."""
    from cast_sim.export.collision import builds_from_profile

    def obj(completion: str) -> SceneObject:
        return SceneObject("x", "object", 1, _tube(), np.eye(4), np.eye(4), completion=completion)

    assert builds_from_profile(obj("carve+rotational")) and builds_from_profile(obj(""))
    assert not builds_from_profile(obj("carve+box")) and not builds_from_profile(obj("carve"))
    calls = []
    real = collision._without_coacd

    def spy(batch, i):
        calls.append(batch.built[i])
        return real(batch, i)

    with pytest.MonkeyPatch.context() as m:
        m.setattr(collision, "_without_coacd", spy)
        decompose_meshes([_tube(), _tube()], CoacdOptions(tolerance_mm=2.0, threshold=0.1, resolution=500,
                                                          mcts_iterations=30, mcts_nodes=8, mcts_max_depth=2),
                         use_cache=False, profiles=[True, False])
    assert calls == [True, False]


def _slit_tube() -> trimesh.Trimesh:
    """The tube with a 3 mm slit round its wall at mid-height, bridged by three thin posts
    (a completion's seen and unseen halves that barely join): watertight, one body."""
    tube = _tube()
    slit = trimesh.creation.annulus(r_min=0.025, r_max=0.04, height=0.003, sections=96)
    slit.apply_translation((0.0, 0.0, 0.03))
    cut = tube.difference(slit, engine="manifold")
    posts = []
    for a in np.radians([0.0, 120.0, 240.0]):
        post = trimesh.creation.box((0.005, 0.004, 0.004))
        post.apply_translation((0.0325 * np.cos(a), 0.0325 * np.sin(a), 0.03))
        posts.append(post)
    return cut.union(trimesh.util.concatenate(posts), engine="manifold")


def test_a_slit_in_a_wall_is_bridged_by_the_profile() -> None:
    """Most rays at the slit's height pass through the wall: the profile still runs from the
    base to the top (the slit bridged from the heights beside it), not over one half."""
    tube = _slit_tube()
    assert tube.is_watertight and tube.body_count == 1
    profile = read_profile(tube, 1e-3)
    assert profile is not None
    assert profile.z[0] == pytest.approx(0.0) and profile.z[-1] == pytest.approx(0.06)
    assert np.allclose(profile.r_in, 0.03, atol=5e-4) and np.allclose(profile.r_out, 0.035, atol=5e-4)
    points = profile_parts(tube, 1e-3, 64, 64, SurfaceQuery(tube))
    assert points is not None
    assert min(p[:, 2].min() for p in points) < 1e-4 and max(p[:, 2].max() for p in points) > 0.06 - 1e-4


def test_a_sliver_that_a_cut_leaves_along_another_piece_is_dropped() -> None:
    """A wall whose bore narrows by a step deeper than the tolerance is cut across the step;
    a sliver a cut leaves along a piece (within half the tolerance of it) is no ring of its
    own, and the pieces kept still reach every point of the section to the tolerance."""
    from shapely.geometry import Polygon, box

    from cast_sim.export.construct import _redundant, profile_pieces

    wall = Polygon([(0.0307, 0.010), (0.0379, 0.010), (0.0379, 0.108), (0.0328, 0.108), (0.0328, 0.047),
                    (0.0307, 0.047)])
    tolerance = 2e-3
    pieces = profile_pieces(wall, tolerance)
    assert pieces is not None and len(pieces) == 2
    assert all(not _redundant(p, [q for q in pieces if q is not p], tolerance) for p in pieces)
    assert wall.difference(pieces[0].union(pieces[1]).buffer(tolerance / 2)).area == 0.0
    sliver, upper = box(0.0328, 0.05, 0.0329, 0.1), box(0.0329, 0.047, 0.0379, 0.108)
    assert _redundant(sliver, [upper], tolerance) and not _redundant(upper, [sliver], tolerance)


def test_a_box_with_a_shallow_dent_is_its_hull_and_a_tray_is_not(monkeypatch: pytest.MonkeyPatch) -> None:
    """One part where the hull keeps within the tolerance of the mesh (a 1 mm dent in a
    book's cover), whatever the volume ratio says; a tray's 2 cm pocket is no such dent."""
    _no_coacd(monkeypatch)

    def pocketed(depth: float) -> trimesh.Trimesh:
        box = trimesh.creation.box((0.06, 0.04, 0.03))
        box.apply_translation((0.0, 0.0, 0.015))
        pocket = trimesh.creation.box((0.056, 0.036, 2 * depth))
        pocket.apply_translation((0.0, 0.0, 0.03))
        return box.difference(pocket, engine="manifold")

    options = CoacdOptions(tolerance_mm=2.0, convex_volume_ratio=0.99)
    dent = pocketed(0.001)
    assert dent.volume / dent.convex_hull.volume < options.convex_volume_ratio
    (d,) = decompose_meshes([dent], options, use_cache=False, profiles=[False])
    assert d.method == "convex" and len(d.parts) == 1 and d.fit.worst_excess <= 1.1e-3
    with pytest.raises(AssertionError, match="CoACD ran"):
        decompose_meshes([pocketed(0.02)], options, use_cache=False, profiles=[False])
