"""Relation graph: inference from geometry, user overrides, merging, bad files."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import synth
import trimesh
from test_correct import box, obj, pose, scene

from cast_sim.correct import (
    CorrectOptions,
    correct,
    fold_directions,
    infer_relations,
    load_relations,
    merge_relations,
)
from cast_sim.errors import InputError
from cast_sim.scene import PLANE, Relation


def _kinds(rels: tuple[Relation, ...]) -> dict[tuple[str, str], tuple[str, str]]:
    return {(r.parent, r.child): (r.kind, r.detail) for r in rels}


def test_stack_plane_and_edge_contact() -> None:
    s = scene(
        obj("base", box((0.1, 0.1, 0.04)), pose((0, 0, 0))),
        obj("top", box((0.04, 0.04, 0.04)), pose((0, 0, 0.041))),  # 1 mm above base
        obj("side", box((0.04, 0.04, 0.04)), pose((0.0705, 0, 0))),  # touches base's +x face
    )
    k = _kinds(infer_relations(s))
    assert k[("base", "top")] == ("support", "stack")
    assert k[(PLANE, "base")] == ("support", "stack")
    assert k[(PLANE, "side")] == ("support", "stack")
    assert k[("base", "side")] == ("contact", "edge")
    assert (PLANE, "top") not in k
    assert all(r.source == "geometry" for r in infer_relations(s))


@pytest.mark.parametrize(("gap", "related"), [(0.0015, True), (0.004, False), (0.008, False)])
def test_side_by_side_objects_touch_only_when_close(gap: float, related: bool) -> None:
    """Two boxes standing side by side are in edge contact only within touch_tol: a gap the
    view shows is real, and a contact would pull them together."""
    s = scene(
        obj("a", box((0.05, 0.05, 0.05)), pose((0, 0, 0))),
        obj("b", box((0.04, 0.04, 0.06)), pose((0.045 + gap, 0, 0))),
    )
    k = _kinds(infer_relations(s))
    assert (("a", "b") in k) is related
    if related:
        assert k[("a", "b")] == ("contact", "edge")
    assert k[(PLANE, "a")] == k[(PLANE, "b")] == ("support", "stack")


@pytest.mark.parametrize(("cup_base", "sunk"), [(0.003, 0.0025), (0.008, 0.005)])
def test_cup_sunk_into_a_rimmed_plate_rests_on_it(cup_base: float, sunk: float) -> None:
    """A cup sunk into the plate's floor (as a reconstruction can leave it) rests on the plate.

    Sunk deep (5 of its 8 mm base), the plate's points inside the cup are nearer the cup's
    bottom and the cup's inside the plate nearer the plate's bottom, so both sides' normals
    say "the other holds me"; the lower object is the parent. The correction then lifts the
    cup onto the floor rather than pushing it through to the table."""
    profile = np.array([[0.0, 0.0], [0.06, 0.0], [0.06, 0.02], [0.054, 0.02], [0.046, 0.008], [0.0, 0.008]])
    plate = trimesh.creation.revolve(profile, sections=64)
    outer = trimesh.creation.cylinder(radius=0.04, height=0.09, sections=48)
    inner = trimesh.creation.cylinder(radius=0.034, height=0.09, sections=48)
    inner.apply_translation((0, 0, cup_base))
    cup = outer.difference(inner, engine="manifold")
    cup.apply_translation((0, 0, 0.045))
    s = scene(obj("a_cup", cup, pose((0.0, 0.0, 0.008 - sunk))), obj("b_plate", plate, pose((0, 0, 0))))
    k = _kinds(infer_relations(s))
    assert k[("b_plate", "a_cup")] == ("support", "stack")
    assert (PLANE, "a_cup") not in k
    out = correct(s)
    m = out.object("a_cup").world_from_object
    assert abs(m[2, 3] - 0.008) < 1.5e-3 and np.allclose(m[:2, 3], 0.0, atol=2e-3)


def test_contained_spoon_in_mug() -> None:
    spoon = trimesh.creation.box((0.01, 0.01, 0.07))
    spoon.apply_translation((0, 0, 0.035))
    s = scene(obj("mug", synth.mug(), pose((0, 0, 0))),
              obj("spoon", spoon, pose((0.0, 0.0, 0.008), (12, 0, 0))))
    k = _kinds(infer_relations(s))
    assert k[("mug", "spoon")] == ("support", "contained")
    assert k[(PLANE, "mug")] == ("support", "stack")


def test_leaning_board() -> None:
    board = box((0.01, 0.06, 0.12))
    wall = box((0.05, 0.1, 0.15))
    # Board tilted 20 deg about y, its top resting on the wall's -x face.
    t = pose((-0.025 - 0.0465, 0, 0), (0, 20, 0))
    s = scene(obj("wall", wall, pose((0, 0, 0))), obj("board", board, t))
    k = _kinds(infer_relations(s))
    assert k[("wall", "board")] == ("support", "lean")
    assert k[(PLANE, "board")] == ("support", "stack")


def test_both_directions_fold_into_contact() -> None:
    rels = fold_directions([Relation("a", "b"), Relation("b", "a")])
    assert rels == (Relation("a", "b", "contact", "edge"),)


def test_merge_overrides_geometry_and_reports() -> None:
    geo = (Relation("a", "b"), Relation(PLANE, "a"))
    user = (Relation("b", "a", "support", "stack", "user"),)
    merged, overrides = merge_relations(geo, user)
    assert set(merged) == {Relation(PLANE, "a"), user[0]}
    assert len(overrides) == 1 and overrides[0].relation == user[0] and overrides[0].replaced == geo[0]
    msg = overrides[0].message
    assert msg == "user relation b -> a (support/stack) overrides geometric a -> b (support/stack)"
    same, none = merge_relations(geo, (Relation("a", "b", source="vlm"),))
    assert none == [] and Relation("a", "b", source="vlm") in same


def test_user_file_overrides_geometry(tmp_path: Path) -> None:
    a = obj("a", box((0.05, 0.05, 0.05)), pose((0, 0, 0)))
    b = obj("b", box((0.05, 0.05, 0.05)), pose((0.046, 0, 0)))
    f = tmp_path / "rel.json"
    # The user says b is held by a from the side: a stays put, only b moves away.
    f.write_text(json.dumps([{"parent": "a", "child": "b", "kind": "lean"}]))
    loaded = load_relations(f, scene(a, b))
    assert loaded == (Relation("a", "b", "support", "lean", "user"),)
    out = correct(scene(a, b), CorrectOptions(relations_file=f))
    k = _kinds(out.relations)
    assert k[("a", "b")] == ("support", "lean")
    assert [r.source for r in out.relations if r.child == "b" and r.parent == "a"] == ["user"]
    assert out.correction["messages"] and "overrides" in out.correction["messages"][0]
    assert np.allclose(out.object("a").world_from_object, a.world_from_object, atol=1e-6)
    moved = out.object("b").world_from_object[0, 3] - 0.046
    assert 0.003 < moved < 0.006


@pytest.mark.parametrize(
    ("content", "match"),
    [
        ("not json", "not valid JSON"),
        ('{"parent": "a"}', "expected a JSON list"),
        ('[{"parent": "a", "child": "zz", "kind": "stack"}]', "unknown child 'zz'.*objects are: a, b"),
        ('[{"parent": "a", "child": "b", "kind": "glued"}]', "unknown kind 'glued'.*stack"),
        ('[{"parent": "a", "child": "b"}]', "expected \\{parent, child, kind"),
        ('[{"parent": "a", "child": "support_plane", "kind": "stack"}]', "cannot be a child"),
    ],
)
def test_bad_relation_files_raise_input_error(tmp_path: Path, content: str, match: str) -> None:
    f = tmp_path / "rel.json"
    f.write_text(content)
    s = scene(obj("a", box((0.05, 0.05, 0.05)), pose((0, 0, 0))), obj("b", box((0.05, 0.05, 0.05)), pose((1, 0, 0))))
    with pytest.raises(InputError, match=match) as e:
        load_relations(f, s)
    assert str(f) in str(e.value)


def test_missing_relation_file(tmp_path: Path) -> None:
    s = scene(obj("a", box((0.05, 0.05, 0.05)), pose((0, 0, 0))))
    with pytest.raises(InputError, match="not found"):
        load_relations(tmp_path / "nope.json", s)


@pytest.mark.parametrize(
    ("content", "match"),
    [
        ('[{"parent": "a", "child": "b", "kind": NaN}]', "NaN is not a finite number"),
        ('[{"parent": 1e400, "child": "b", "kind": "stack"}]', "too large"),
        ("[" * 200 + "]" * 200, "nested deeper than 64"),
        ('[{"parent": ["a"], "child": "b", "kind": "stack"}]', "unknown parent '\\[\"a\"\\]'"),
        ('[{"parent": "a", "child": "b", "kind": "x\\u001b[2J"}]', "unknown kind 'x\\\\x1b\\[2J'"),
        ("", "not valid JSON"),
    ],
)
def test_relation_files_are_strict_json(tmp_path: Path, content: str, match: str) -> None:
    f = tmp_path / "rel.json"
    f.write_text(content)
    s = scene(obj("a", box((0.05, 0.05, 0.05)), pose((0, 0, 0))), obj("b", box((0.05, 0.05, 0.05)), pose((1, 0, 0))))
    with pytest.raises(InputError, match=match) as e:
        load_relations(f, s)
    assert str(e.value).startswith(str(f)) and "\n" not in str(e.value)


def test_relation_file_that_is_a_folder_or_binary(tmp_path: Path) -> None:
    s = scene(obj("a", box((0.05, 0.05, 0.05)), pose((0, 0, 0))))
    with pytest.raises(InputError, match="got a folder"):
        load_relations(tmp_path, s)
    (tmp_path / "bin.json").write_bytes(b"\xff\xfe\x00garbage")
    with pytest.raises(InputError, match="not UTF-8"):
        load_relations(tmp_path / "bin.json", s)


def test_relation_options_hold_only_what_the_inference_reads() -> None:
    """No field of RelationOptions is ignored by correct(): the surface sampling is the
    caller's (CorrectOptions for the correction, arguments of infer_relations), and two
    samplings of the same scene infer the same relations."""
    import dataclasses

    from cast_sim.correct import RelationOptions

    assert not {f.name for f in dataclasses.fields(RelationOptions)} & {"samples_per_object", "seed"}
    s = scene(
        obj("base", box((0.1, 0.1, 0.04)), pose((0, 0, 0))),
        obj("top", box((0.04, 0.04, 0.04)), pose((0, 0, 0.041))),
    )
    assert _kinds(infer_relations(s, samples_per_object=300, seed=5)) == _kinds(infer_relations(s))
