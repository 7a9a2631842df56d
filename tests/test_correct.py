"""Pose correction: interpenetration, hovering, sinking, tilt, stacks, stillness, determinism."""

from __future__ import annotations

import numpy as np
import pytest
import synth
import trimesh
from scipy.spatial.transform import Rotation

from cast_sim.correct import CorrectOptions, correct, support_levels
from cast_sim.correct.relations import pair_distances, world_points
from cast_sim.correct.sdf import object_shape
from cast_sim.errors import CorrectError
from cast_sim.scene import PLANE, Camera, Relation, Scene, SceneObject


def box(ext: tuple[float, float, float]) -> trimesh.Trimesh:
    """A box with its bottom centre at the origin (the object-frame convention)."""
    b = trimesh.creation.box(ext)
    b.apply_translation((0, 0, ext[2] / 2))
    return b


def pose(xyz: tuple[float, float, float], rpy_deg: tuple[float, float, float] = (0, 0, 0)) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3] = Rotation.from_euler("xyz", rpy_deg, degrees=True).as_matrix()
    m[:3, 3] = xyz
    return m


def obj(name: str, mesh: trimesh.Trimesh, world_from_object: np.ndarray, **kw) -> SceneObject:
    return SceneObject(name=name, label=name, mask_id=1, mesh=mesh, world_from_object=world_from_object,
                       initial_world_from_object=world_from_object, **kw)


def scene(*objects: SceneObject, relations: tuple[Relation, ...] = ()) -> Scene:
    return Scene(camera=Camera(64, 48, 50.0, 50.0, 32.0, 24.0), objects=objects, relations=relations)


def lowest(o: SceneObject) -> float:
    return float(o.world_mesh.vertices[:, 2].min())


def pair_gap(a: SceneObject, b: SceneObject) -> tuple[float, float]:
    """(penetration, gap) in metres between two objects, measured on dense fresh samples."""
    sa, sb = object_shape(a, 2000, seed=7), object_shape(b, 2000, seed=8)
    d1, _ = pair_distances(sa, a.world_from_object, world_points(sb, b.world_from_object))
    d2, _ = pair_distances(sb, b.world_from_object, world_points(sa, a.world_from_object))
    m = min(d1.min(), d2.min())
    return max(0.0, -m), max(0.0, m)


def tilt_deg(o: SceneObject) -> float:
    return float(np.degrees(np.arccos(np.clip(o.world_from_object[2, 2], -1, 1))))


def test_interpenetrating_boxes_come_apart_and_touch() -> None:
    a = obj("a", box((0.05, 0.05, 0.05)), pose((0.0, 0.0, 0.0)))
    b = obj("b", box((0.05, 0.05, 0.05)), pose((0.046, 0.0, 0.0)))  # 4 mm overlap in x
    out = correct(scene(a, b))
    kinds = {(r.parent, r.child): (r.kind, r.detail) for r in out.relations}
    assert kinds[("a", "b")] == ("contact", "edge")
    pen, gap = pair_gap(out.object("a"), out.object("b"))
    assert pen < 1e-3 and gap < 2e-3
    for o in out.objects:
        assert abs(lowest(o)) < 1e-3 and tilt_deg(o) < 0.5
    # Both move, symmetrically, mostly along x.
    da = out.object("a").world_from_object[:3, 3]
    db = out.object("b").world_from_object[:3, 3] - np.array([0.046, 0, 0])
    assert da[0] < 0 < db[0]
    assert abs(da[1]) < 1e-3 and abs(db[1]) < 1e-3
    report = {r["relation"]: r for r in out.correction["relations"]}
    assert report["a<->b"]["penetration_mm_before"] == pytest.approx(4.0, abs=0.3)
    assert report["a<->b"]["penetration_mm_after"] < 1.0


@pytest.mark.parametrize("z", [0.005, -0.004])
def test_box_hovering_or_sunk_lands_on_the_plane(z: float) -> None:
    out = correct(scene(obj("a", box((0.04, 0.06, 0.03)), pose((0.01, 0.02, z), (0, 0, 25)))))
    a = out.object("a")
    assert abs(lowest(a)) < 5e-4
    assert np.allclose(a.world_from_object[:2, 3], (0.01, 0.02), atol=1e-3)
    assert np.allclose(a.initial_world_from_object, pose((0.01, 0.02, z), (0, 0, 25)))
    rel = out.correction["relations"][0]
    assert rel["relation"] == f"{PLANE}->a"
    assert max(rel["gap_mm_before"], rel["penetration_mm_before"]) == pytest.approx(abs(z) * 1e3, abs=0.1)
    assert rel["gap_mm_after"] < 2.0 and rel["penetration_mm_after"] < 1.0
    assert out.correction["objects"]["a"]["moved_mm"] == pytest.approx(abs(z) * 1e3, abs=0.5)
    assert out.timings["correct"] > 0


def test_slightly_tilted_box_ends_flush() -> None:
    t = pose((0.0, 0.0, 0.0015), (3.0, 0.0, 0.0))
    out = correct(scene(obj("a", box((0.05, 0.05, 0.05)), t)))
    a = out.object("a")
    assert tilt_deg(a) < 0.2
    z = a.world_mesh.vertices[:, 2]
    bottom = z[z < 0.01]
    assert np.ptp(bottom) < 5e-4 and abs(bottom.min()) < 5e-4  # a contact patch, not an edge
    stats = out.correction["objects"]["a"]
    assert stats["com_inside_support"] is True and stats["facet_tilt_deg"] < 0.2


def test_box_within_the_flush_tolerance_keeps_its_observed_tilt() -> None:
    """0.3 deg is below what a capped hull's base resolves: turning it would only cost fidelity."""
    t = pose((0.0, 0.0, 0.0), (0.3, 0.0, 0.0))
    out = correct(scene(obj("a", box((0.05, 0.05, 0.05)), t)))
    a = out.object("a")
    assert tilt_deg(a) == pytest.approx(0.3, abs=0.02)
    assert "aligned_deg" not in out.correction["objects"]["a"]
    assert abs(lowest(a)) < 1e-4  # still touching the plane


def test_mug_yawed_on_plate_stays_put() -> None:
    plate = trimesh.creation.cylinder(radius=0.1, height=0.01, sections=48)
    plate.apply_translation((0, 0, 0.005))
    t_mug = pose((0.01, 0.02, 0.0085), (0, 0, 40))  # 1.5 mm into the plate
    out = correct(scene(obj("plate", plate, pose((0, 0, 0))), obj("mug", synth.mug(), t_mug)))
    rels = {(r.parent, r.child): r.detail for r in out.relations}
    assert rels == {("plate", "mug"): "stack", (PLANE, "plate"): "stack"}
    mug = out.object("mug").world_from_object
    yaw = Rotation.from_matrix(mug[:3, :3]).as_euler("xyz", degrees=True)[2]
    assert yaw == pytest.approx(40.0, abs=1.0)
    assert np.allclose(mug[:2, 3], t_mug[:2, 3], atol=2e-3)
    pen, gap = pair_gap(out.object("plate"), out.object("mug"))
    assert pen < 1e-3 and gap < 2e-3


def test_stack_of_three_is_solved_bottom_up() -> None:
    a = obj("a", box((0.08, 0.08, 0.03)), pose((0, 0, 0.002)))
    b = obj("b", box((0.06, 0.06, 0.03)), pose((0.002, 0, 0.029)))  # sunk 3 mm into a
    c = obj("c", box((0.04, 0.04, 0.03)), pose((0, 0.003, 0.063)))  # 4 mm above b
    out = correct(scene(c, b, a))
    rels = {(r.parent, r.child) for r in out.relations}
    assert rels == {(PLANE, "a"), ("a", "b"), ("b", "c")}
    assert support_levels(out.names, out.relations) == {"a": 0, "b": 1, "c": 2}
    assert [lv["objects"] for lv in out.correction["levels"]] == [["a"], ["b"], ["c"]]
    oa, ob, oc = out.object("a"), out.object("b"), out.object("c")
    assert abs(lowest(oa)) < 5e-4
    for lower, upper in ((oa, ob), (ob, oc)):
        pen, gap = pair_gap(lower, upper)
        assert pen < 1e-3 and gap < 2e-3
    assert np.allclose(oc.world_from_object[:2, 3], (0, 0.003), atol=1e-3)


def mujoco_penetration(*objects: SceneObject) -> float:
    """Deepest penetration (m) between the objects' convex meshes, as MuJoCo sees it at t = 0."""
    import mujoco

    spec = mujoco.MjSpec()
    for o in objects:
        mesh = spec.add_mesh(name=o.name)
        mesh.uservert = o.mesh.vertices.astype(np.float32).ravel().tolist()
        mesh.userface = o.mesh.faces.astype(np.int32).ravel().tolist()
        quat = np.zeros(4)
        mujoco.mju_mat2Quat(quat, o.world_from_object[:3, :3].ravel())
        body = spec.worldbody.add_body(name=o.name, pos=o.world_from_object[:3, 3].tolist(), quat=quat.tolist())
        body.add_freejoint()
        body.add_geom(type=mujoco.mjtGeom.mjGEOM_MESH, meshname=o.name)
    model = spec.compile()
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    return max([0.0, *(-c.dist for c in data.contact[: data.ncon])])


def test_boxes_seen_apart_stay_where_they_are() -> None:
    """4 mm apart is what the view shows: no contact relation pulls them together."""
    a = obj("a", box((0.05, 0.05, 0.05)), pose((0.0, 0.0, 0.0)))
    b = obj("b", box((0.04, 0.04, 0.06)), pose((0.049, 0.0, 0.0)))
    out = correct(scene(a, b))
    assert {(r.parent, r.child) for r in out.relations} == {(PLANE, "a"), (PLANE, "b")}
    for o, before in ((out.object("a"), a), (out.object("b"), b)):
        assert np.allclose(o.world_from_object, before.world_from_object, atol=1e-5)
    assert pair_gap(out.object("a"), out.object("b"))[1] == pytest.approx(0.004, abs=2e-4)


@pytest.mark.parametrize("stated", [False, True], ids=["inferred", "stated by the user"])
def test_edge_contact_gap_is_closed_only_when_stated(stated: bool) -> None:
    """1.5 mm apart: an edge contact either way, but only a stated one is pulled shut."""
    a = obj("a", box((0.05, 0.05, 0.05)), pose((0.0, 0.0, 0.0)))
    b = obj("b", box((0.04, 0.04, 0.06)), pose((0.0465, 0.0, 0.0)))
    stated_rel = (Relation("a", "b", "contact", "edge", source="user"),) if stated else ()
    out = correct(scene(a, b, relations=stated_rel))
    rel = next(r for r in out.relations if {r.parent, r.child} == {"a", "b"})
    assert (rel.kind, rel.source) == ("contact", "user" if stated else "geometry")
    pen, gap = pair_gap(out.object("a"), out.object("b"))
    if stated:
        assert pen < 3e-4 and gap < 3e-4
    else:
        assert gap == pytest.approx(0.0015, abs=2e-4)
        for o, before in ((out.object("a"), a), (out.object("b"), b)):
            assert np.allclose(o.world_from_object, before.world_from_object, atol=1e-5)


def test_corner_through_side_is_pushed_apart() -> None:
    """A box turned 45 degrees with its upright edge 1 mm into a book's side, both on the table.

    No vertex of either is inside the other by more than a hair (the edge's lower end lies on
    the book's bottom plane, its upper end above the book), and random surface samples rarely
    fall in the thin overlap; the edge points do, and the separation clears what MuJoCo sees.
    """
    book = obj("book", box((0.15, 0.1, 0.03)), pose((0.0, 0.0, 0.0)))
    x = 0.075 + 0.025 * np.sqrt(2.0) - 0.001
    cube = obj("cube", box((0.05, 0.05, 0.05)), pose((x, 0.0, 0.0), (0, 0, 45)))
    assert mujoco_penetration(book, cube) == pytest.approx(0.001, abs=1e-4)
    for a, b in ((book, cube), (cube, book)):  # no vertex is deeper than a hair
        d, _ = pair_distances(object_shape(b, 10), b.world_from_object, a.world_mesh.vertices)
        assert d.min() > -1e-4
    out = correct(scene(book, cube))
    kinds = {(r.parent, r.child): (r.kind, r.detail) for r in out.relations}
    assert kinds[("book", "cube")] == ("contact", "edge")
    assert mujoco_penetration(out.object("book"), out.object("cube")) < 1e-4
    report = {r["relation"]: r for r in out.correction["relations"]}
    assert report["book<->cube"]["penetration_mm_before"] == pytest.approx(1.0, abs=0.1)
    assert report["book<->cube"]["penetration_mm_after"] < 0.1
    # Pushed apart across the table, each half way, and still standing on it.
    moved = out.object("cube").world_from_object[:3, 3] - cube.world_from_object[:3, 3]
    assert moved[0] > 0 and abs(moved[2]) < 1e-4 and np.linalg.norm(moved) < 2e-3
    for o in out.objects:
        assert abs(lowest(o)) < 1e-4


def test_unrelated_object_does_not_move() -> None:
    far = obj("far", box((0.03, 0.03, 0.03)), pose((0.5, 0.0, 0.2), (10, 0, 0)))
    near = obj("near", box((0.03, 0.03, 0.03)), pose((0.0, 0.0, 0.003)))
    out = correct(scene(far, near))
    assert np.array_equal(out.object("far").world_from_object, far.world_from_object)
    assert all("far" not in (r.parent, r.child) for r in out.relations)
    assert any("far" in w and "unsupported" in w for w in out.warnings)
    assert abs(lowest(out.object("near"))) < 5e-4


def test_collision_parts_are_what_is_corrected() -> None:
    # Visual mesh sits on the plane, but its collision part sticks out 3 mm below.
    part = trimesh.creation.box((0.04, 0.04, 0.043))
    part.apply_translation((0, 0, 0.0185))
    o = obj("a", box((0.04, 0.04, 0.04)), pose((0, 0, 0)), collision=(part,))
    out = correct(scene(o))
    assert out.correction["objects"]["a"]["geometry"] == "collision"
    assert out.object("a").world_from_object[2, 3] == pytest.approx(0.003, abs=3e-4)


def test_seed_determinism() -> None:
    a = obj("a", box((0.05, 0.05, 0.05)), pose((0.0, 0.0, 0.002), (2, 1, 0)))
    b = obj("b", box((0.05, 0.05, 0.05)), pose((0.047, 0.004, -0.001), (0, 0, 5)))
    s = scene(a, b)
    r1, r2 = correct(s, CorrectOptions(seed=3)), correct(s, CorrectOptions(seed=3))
    for o1, o2 in zip(r1.objects, r2.objects):
        assert np.array_equal(o1.world_from_object, o2.world_from_object)
    assert r1.correction["relations"] == r2.correction["relations"]


def test_support_cycle_is_an_error() -> None:
    rels = (Relation("a", "b"), Relation("b", "a", detail="lean"))
    with pytest.raises(CorrectError, match="cycle"):
        support_levels(["a", "b"], rels)


def test_snap_comes_down_on_whatever_is_under_it_first() -> None:
    """Snapped down onto its support, an object stops on a lower neighbour it meets on the way
    (rgb seed 1001: a photo-only guess 3 cm high came down through a book beside its support)."""
    from cast_sim.correct.optimize import _Body, _snap

    top = obj("top", box((0.04, 0.04, 0.04)), pose((0.0, 0.0, 0.03)))
    low = obj("low", box((0.06, 0.06, 0.01)), pose((0.04, 0.0, 0.0)))  # under half of top
    shapes = {o.name: object_shape(o, 300) for o in (top, low)}
    up = np.array([0.0, 0.0, 1.0])
    for obstacles, floor in (((), 0.0), (("low",), 0.01)):
        bodies = {o.name: _Body(shapes[o.name], o.world_from_object.copy(), o.world_from_object.copy())
                  for o in (top, low)}
        _snap(bodies["top"], [PLANE], bodies, up, 0.0, list(obstacles))
        assert bodies["top"].pose0[2, 3] == pytest.approx(floor, abs=1e-4)
        assert np.allclose(bodies["top"].pose0[:2, 3], 0.0)


def test_a_box_wedged_between_two_walls_is_reported_once() -> None:
    """Resting on a narrow base and 2 mm into two walls standing on the table either side, a
    box cannot be pushed clear (the walls were corrected before it and stay): one warning."""
    base = obj("base", box((0.04, 0.04, 0.02)), pose((0.0, 0.0, 0.0)))
    mid = obj("mid", box((0.05, 0.04, 0.03)), pose((0.0, 0.0, 0.02)))
    left = obj("left", box((0.02, 0.06, 0.1)), pose((-0.033, 0.0, 0.0)))
    right = obj("right", box((0.02, 0.06, 0.1)), pose((0.033, 0.0, 0.0)))
    out = correct(scene(base, mid, left, right))
    stuck = [w for w in out.warnings if "still interpenetrate" in w]
    assert len(stuck) == 1 and "mid" in stuck[0]
    assert out.object("mid").world_from_object[2, 3] == pytest.approx(0.02, abs=1e-3)  # still on its base


def _leaning_book(tilt_deg: float, into_wall: float) -> tuple[SceneObject, SceneObject]:
    """A 100 mm box and a book leaning on its +x face at ``tilt_deg`` from upright, its inner face
    ``into_wall`` metres into the box (negative: a gap). The book stands on its long edge."""
    wall = obj("wall", box((0.06, 0.1, 0.1)), pose((0.0, 0.0, 0.0)))
    length, width, thick = 0.15, 0.13, 0.03
    t = np.radians(tilt_deg)
    c, s = np.cos(t), np.sin(t)
    m = np.eye(4)
    m[:3, :3] = np.column_stack([[0.0, 1.0, 0.0], [-s, 0.0, c], [c, 0.0, s]])  # length along y, width tilted up
    v = box((length, width, thick)).vertices @ m[:3, :3].T
    # Its inner face meets the wall's top edge (it stands taller than the box).
    m[:3, 3] = [0.03 - into_wall + 0.1 * s / c - v[:, 0].min() - s * width, 0.0, -v[:, 2].min()]
    assert width * c > 0.1
    return wall, obj("book", box((length, width, thick)), m)


def test_book_leaning_on_a_box_is_pushed_out_and_keeps_leaning() -> None:
    """A leaning book is held by the floor and the box together: the stand-alone stability
    terms (resting facet flush, centre of mass over the floor contact) would stand it up on
    its edge, and left it 0.9 mm into the box and 0.5 mm above the table. 6 mm into the box,
    it is pushed out of it, still leaning and on the table."""
    wall, book = _leaning_book(32.0, 0.006)
    out = correct(scene(wall, book))
    rel = {(r.parent, r.child): r.detail for r in out.relations}
    assert rel[("wall", "book")] == "lean" and (PLANE, "book") in rel
    moved = out.object("book")
    assert abs(np.degrees(np.arccos(moved.world_from_object[2, 1])) - 32.0) < 1.0  # width axis from upright
    assert np.linalg.norm(moved.world_from_object[:3, 3] - book.world_from_object[:3, 3]) < 0.008
    pen, gap = pair_gap(out.object("wall"), moved)
    assert pen < 3e-4 and gap < 1e-3
    assert abs(lowest(moved)) < 2e-4
    assert mujoco_penetration(out.object("wall"), moved) < 1e-3


def _bowl() -> trimesh.Trimesh:
    """A bowl with a flat inner floor 8 mm up, 30 mm across, walls flaring out to 75 mm."""
    profile = np.array([[0.0, 0.0], [0.04, 0.0], [0.075, 0.05], [0.069, 0.05], [0.034, 0.008], [0.0, 0.008]])
    return trimesh.creation.revolve(profile, sections=48)


def test_fruit_in_a_bowl_comes_to_rest_on_a_facet() -> None:
    """Contained on a flat floor counts as a flat support: a round (faceted) fruit observed
    balancing on a vertex is turned onto a facet with its centre of mass over it."""
    fruit = trimesh.creation.icosphere(subdivisions=1, radius=0.025)
    fruit.apply_translation(-fruit.vertices.min(0) * (0, 0, 1))
    fruit_pose = pose((0.004, -0.003, 0.0085), (7.0, 4.0, 0.0))
    out = correct(scene(obj("bowl", _bowl(), pose((0, 0, 0))), obj("fruit", fruit, fruit_pose)))
    rels = {(r.parent, r.child): r.detail for r in out.relations}
    assert rels[("bowl", "fruit")] == "contained"
    stats = out.correction["objects"]["fruit"]
    assert stats["com_inside_support"] is True and stats["facet_tilt_deg"] < 0.5
    f = out.object("fruit")
    com = np.append(fruit.center_mass, 1.0)
    assert np.allclose((f.world_from_object @ com)[:2], (fruit_pose @ com)[:2], atol=2e-3)
    pen, gap = pair_gap(out.object("bowl"), f)
    assert pen < 1e-3 and gap < 1e-3


def test_what_is_left_of_a_lean_is_pushed_out_not_lifted() -> None:
    """Benchmark scene 1001: the optimiser left a leaning book 0.4 mm into a box it leans on, and
    the snap along the normal, measuring that contact too, lifted the book 1.6 mm off the table.
    What a book leans on holds it from the side. With the optimiser stopped after one step,
    the book 2 mm into the box is pushed out sideways and stays on the table (it was lifted
    1.5 mm)."""
    wall, book = _leaning_book(32.0, 0.002)
    out = correct(scene(wall, book), CorrectOptions(iterations=1))
    assert {(r.parent, r.child): r.detail for r in out.relations}[("wall", "book")] == "lean"
    moved = out.object("book")
    assert abs(lowest(moved)) < 2e-4
    pen, _ = pair_gap(out.object("wall"), moved)
    assert pen < 3e-4
    assert out.correction["objects"]["book"]["separated_mm"] > 1.5


def _stacked(dz: float, **kw: object) -> Scene:
    """A 60 x 60 x 40 mm box on a 100 x 100 x 50 mm one, ``dz`` above its top (< 0: into it);
    collision parts as export makes them (each box is its own hull)."""
    lower, upper = box((0.1, 0.1, 0.05)), box((0.06, 0.06, 0.04))
    return scene(obj("lower", lower, pose((0, 0, 0)), collision=(lower.copy(),)),
                 obj("upper", upper, pose((0.01, 0.0, 0.05 + dz), (0, 0, 20)), collision=(upper.copy(),)))


@pytest.mark.parametrize("dz", [-0.0004, 0.0006])
def test_a_stacked_box_keeps_its_pose_and_its_hidden_base_meets_the_top(dz: float) -> None:
    """Sunk 0.4 mm into the box under it, or 0.6 mm above it: what the photo shows of the upper
    box (its top and sides) stays where it was; its underside, which no view from above sees,
    is cut or extended to rest on the lower box's top, in its visual mesh and collision part."""
    before = _stacked(dz)
    out = correct(before)
    upper, seen = out.object("upper"), before.object("upper")
    assert np.allclose(upper.world_from_object, seen.world_from_object, atol=2e-5)
    stats = out.correction["objects"]["upper"]
    assert stats["conformed_mm"] == pytest.approx(-dz * 1e3, abs=0.02)
    for mesh in (upper.mesh, upper.collision[0]):
        z = mesh.copy().apply_transform(upper.world_from_object).vertices[:, 2]
        assert z.min() == pytest.approx(0.05, abs=3e-5)
        assert z.max() == pytest.approx(0.09 + dz, abs=1e-9)  # the top is untouched
    assert upper.mesh.is_watertight and upper.mesh.is_volume
    assert mujoco_penetration(out.object("lower"), upper) < 5e-5
    rel = next(r for r in out.correction["relations"] if r["child"] == "upper")
    assert max(rel["penetration_mm_before"], rel["gap_mm_before"]) == pytest.approx(abs(dz) * 1e3, abs=0.05)
    assert rel["penetration_mm_after"] < 0.03 and rel["gap_mm_after"] < 0.03


def test_without_conforming_the_stacked_box_is_moved() -> None:
    out = correct(_stacked(-0.0004), CorrectOptions(conform_max=0.0))
    upper = out.object("upper")
    assert "conformed_mm" not in out.correction["objects"]["upper"]
    assert upper.world_from_object[2, 3] == pytest.approx(0.05, abs=3e-5)
    assert np.allclose(upper.mesh.vertices, box((0.06, 0.06, 0.04)).vertices)


def test_a_rounded_underside_standing_off_is_moved_down_not_given_a_foot() -> None:
    ball = trimesh.creation.icosphere(subdivisions=3, radius=0.03)
    ball.apply_translation((0, 0, 0.03))
    out = correct(scene(obj("fruit", ball, pose((0, 0, 0.0006)))))
    fruit = out.object("fruit")
    assert "conformed_mm" not in out.correction["objects"]["fruit"]
    assert np.allclose(fruit.mesh.vertices, ball.vertices)
    assert abs(lowest(fruit)) < 5e-5


def test_a_move_beyond_conform_max_is_a_move() -> None:
    """3 mm is no disagreement of hidden surfaces: the box is lifted, its shape kept."""
    before = _stacked(-0.003)
    out = correct(before)
    upper = out.object("upper")
    assert "conformed_mm" not in out.correction["objects"]["upper"]
    assert upper.world_from_object[2, 3] == pytest.approx(0.05, abs=3e-5)


def test_a_post_under_a_flaring_rim_is_pushed_out_sideways() -> None:
    """rgb 1004: an object stood 9.5 mm into the flaring wall above it. The way out is mostly
    along the normal, but only its points were inside the other object, none of the other's in
    it, so the snap (which lifts the upper one by its own points inside the lower one) saw
    nothing to do, and the pair stayed that deep. Such a pair is pushed apart across instead."""
    profile = np.array([[0.0, 0.0], [0.02, 0.0], [0.02, 0.03], [0.06, 0.04], [0.06, 0.05], [0.0, 0.05]])
    flared = trimesh.creation.revolve(profile, sections=12)  # its samples miss the post's tip
    post = box((0.008, 0.008, 0.038))
    at = 0.047 * np.array([np.cos(np.radians(15.0)), np.sin(np.radians(15.0)), 0.0])
    # As in that scene both stand on the table and touch at an edge (stated: from the geometry
    # alone the flare would rather rest on the post).
    stated = (Relation(PLANE, "flared", "support", "stack", source="user"),
              Relation(PLANE, "post", "support", "stack", source="user"),
              Relation("flared", "post", "contact", "edge", source="user"))
    before = scene(obj("flared", flared, pose((0, 0, 0))), obj("post", post, pose(tuple(at))), relations=stated)
    pen, _ = pair_gap(*before.objects)
    assert pen > 0.0015
    out = correct(before)
    pen, _ = pair_gap(*out.objects)
    assert pen < 2e-4
    for o in out.objects:
        assert abs(lowest(o)) < 1e-4  # both still on the table


def test_progress_is_the_stage_protocol() -> None:
    """The correction tells progress one line per step, like every stage, and counts the
    support levels for a display that can draw a bar."""

    class Recorder:
        def __init__(self) -> None:
            self.lines: list[str] = []
            self.counts: list[tuple[str, int, int]] = []

        def __call__(self, line: str) -> None:
            self.lines.append(line)

        def count(self, step: str, done: int, total: int) -> None:
            self.counts.append((step, done, total))

    a = obj("a", box((0.1, 0.1, 0.05)), pose((0, 0, 0.025)))
    b = obj("b", box((0.06, 0.06, 0.04)), pose((0, 0, 0.072)))
    rec = Recorder()
    correct(scene(a, b), CorrectOptions(iterations=20), progress=rec)
    assert rec.lines and all(isinstance(line, str) for line in rec.lines)
    assert rec.lines[-1] == "correction done"
    assert rec.counts and rec.counts[-1][1] == rec.counts[-1][2]
    assert [c[1] for c in rec.counts] == list(range(1, rec.counts[-1][2] + 1))
    correct(scene(a, b), CorrectOptions(iterations=20), progress=rec.lines.append)  # a plain callable
