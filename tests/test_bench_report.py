"""Benchmark bookkeeping: job runner, summary rows, Markdown tables, README updater, hull hugging."""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

# dash ships a top-level ``benchmarks`` package into site-packages; ours must win.
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "scripts"))

import pytest
import trimesh
from update_readme_bench import END, START, MarkerError, replace_section, update

from benchmarks.decompose import decompose_markdown, outside_share
from benchmarks.run import markdown, render_markdown, run_jobs, summarise
from benchmarks.throughput import batch_entry, throughput_markdown
from cast_sim.batch import BatchResult


def _method(chamfer: float, t: float, stable: float, pen: float) -> dict:
    return {"timings": {"total": t}, "peak_rss_mb": 100.0 * t,
            "fidelity": {"scene_chamfer": chamfer, "scene_fscore": 0.5, "object_fscore": 0.4,
                         "box_iou": 0.3, "found": 3, "objects": 4},
            "physics": {"penetration": pen, "mujoco": {"stable_fraction": stable, "mean_translation": 0.002},
                        "pybullet": {"stable_fraction": stable}}}


def _records() -> list[dict]:
    return [
        {"track": "rgbd_masks", "seed": 1, "methods": {
            "cast-sim": _method(0.004, 10.0, 1.0, 0.001), "naive": _method(0.01, 1.0, 0.5, 0.0),
            "simulation-only": {"error": "ValueError: boom\nmore"}}},
        {"track": "rgbd_masks", "seed": 2, "methods": {
            "cast-sim": _method(0.002, 30.0, 0.5, 0.003), "naive": _method(0.02, 2.0, 0.5, 0.0),
            "simulation-only": _method(0.03, 3.0, 1.0, 0.0)}},
    ]


def test_summarise_means_medians_and_maxima() -> None:
    rows = {r["method"]: r for r in summarise(_records())}
    cs = rows["cast-sim"]
    assert cs["scenes"] == 2 and cs["failed"] == 0
    assert cs["scene_chamfer_mm"] == pytest.approx(3.0)
    assert cs["found"] == pytest.approx(0.75)
    assert cs["penetration_mm"] == pytest.approx(3.0)  # the worst scene
    assert cs["mean_penetration_mm"] == pytest.approx(2.0)
    assert cs["stable_mujoco"] == pytest.approx(0.75)
    assert cs["time_s"] == pytest.approx(20.0)  # median of 10 and 30
    assert cs["peak_rss_mb"] == pytest.approx(3000.0)
    so = rows["simulation-only"]
    assert so["failed"] == 1 and so["errors"] == ["ValueError: boom"]
    md = markdown(list(rows.values()))
    lines = md.splitlines()
    assert lines[0].startswith("| track | method | ok/scenes | Chamfer mm")
    assert "| rgbd_masks | simulation-only | 1/2 |" in md
    assert "- rgbd_masks / simulation-only: ValueError: boom" in md


def test_throughput_and_decompose_tables() -> None:
    rows = [{"name": "a", "status": "done", "error": ""}, {"name": "b", "status": "failed", "error": "bad depth"},
            {"name": "c", "status": "done", "error": ""}]
    entry = batch_entry(BatchResult(rows=rows, seconds=60.0, scenes_per_minute=2.0, failures=1), "local pool", "cold")
    assert entry["done"] == 2 and entry["failed"] == 1 and entry["skipped"] == 0
    assert entry["scenes_per_minute"] == 2.0 and entry["errors"] == ["bad depth"]
    resumed = batch_entry(BatchResult(rows=[{**r, "status": "skipped"} for r in rows[:1]], seconds=0.5,
                                      scenes_per_minute=0.0, failures=0), "local pool", "resumed")
    assert resumed["scenes_per_minute"] is None and resumed["skipped"] == 1
    ray = {"engine": "local Ray", "run": "cold", "error": "ray is not installed"}
    md = throughput_markdown({"scenes": 3, "jobs": 2, "rows": [entry, resumed, ray]})
    assert "| local pool | cold | 2/3 | 0 | 1 | 60.0 | 2.00 |" in md
    assert "| local pool | resumed | 0/1 | 1 | 0 | 0.50 | - |" in md
    assert "- local Ray: ray is not installed" in md
    dec = {"meshes": ["mug_0", "bowl_1"], "jobs": 2, "ratio": 0.25, "tools": {
        "cast-sim": {"seconds": 5.0, "hulls": 7, "fallbacks": 1, "outside_3mm": 0.012,
                     "per_mesh": [{"mesh": "mug_0", "hulls": 5, "fallback": False},
                                  {"mesh": "bowl_1", "hulls": 2, "fallback": True, "log": "bowl_1: CoACD timeout"}]},
        "obj2mjcf": {"error": "obj2mjcf is not installed"}}}
    md = decompose_markdown(dec)
    assert "ratio cast-sim / obj2mjcf = 0.25" in md
    assert "| cast-sim | 5.0 | 7 | 5 2 | 1 | 1.2 % |" in md and "- obj2mjcf: obj2mjcf is not installed" in md
    assert "- cast-sim bowl_1: bowl_1: CoACD timeout" in md


def test_render_markdown_and_readme_update(tmp_path: Path) -> None:
    result = {"command": "make bench QUICK=1", "scenes_per_track": 2, "jobs": 2, "wall_s": 100.0,
              "scenes_wall_s": 80.0, "machine": {"cores": 2, "cpu": "Test CPU"}, "commit": "abc123",
              "summary": summarise(_records()),
              "throughput": {"scenes": 1, "jobs": 2, "rows": [{"engine": "local Ray", "run": "cold", "error": "x"}]}}
    md = render_markdown(result)
    assert md.startswith("Command: `make bench QUICK=1` (2 scenes per track, 2 jobs; 100 s")
    assert "Test CPU" in md and "Batch throughput" in md
    results = tmp_path / "results"
    results.mkdir()
    (results / "latest.md").write_text(md)
    (results / "latest.json").write_text(json.dumps(result))
    readme = tmp_path / "README.md"
    readme.write_text(f"# cast-sim\n\n## Benchmark\n\n{START}\nold table\n{END}\n\n## Licence\n")
    assert update(readme, results)
    text = readme.read_text()
    inside = text.split(START)[1].split(END)[0]
    assert "old table" not in text
    assert "Produced by `make bench QUICK=1`" in inside
    assert md.rstrip() in inside  # verbatim
    assert text.startswith("# cast-sim\n\n## Benchmark\n\n") and text.endswith(f"{END}\n\n## Licence\n")
    assert not update(readme, results)  # idempotent
    with pytest.raises(MarkerError):
        replace_section("no markers here", "x")
    with pytest.raises(MarkerError):
        replace_section(f"{END}\n{START}\n", "x")


def test_run_jobs_records_results_and_dead_children(tmp_path: Path) -> None:
    # Builtins as job functions: picklable by reference, nothing to import in the child.
    jobs = [("ok", dict, ([("value", 7)],)), ("dies", os._exit, (3,))]
    seen = []
    out = run_jobs(jobs, 2, tmp_path, on_done=lambda key, rec: seen.append(key))
    assert out["ok"] == {"value": 7}
    assert out["dies"] == {"error": "child process died (exit code 3)"}
    assert sorted(seen) == ["dies", "ok"]


def test_outside_share_of_hulls() -> None:
    box = trimesh.creation.box((0.1, 0.1, 0.1))
    assert outside_share(box, [box.convex_hull]) == pytest.approx(0.0, abs=1e-3)
    # A hull 1 cm larger all round lies entirely more than 3 mm outside.
    assert outside_share(box, [trimesh.creation.box((0.12, 0.12, 0.12))]) == pytest.approx(1.0)
    # An L-shaped mesh covered by one box hull: only the filled-in notch sticks out.
    ell = trimesh.boolean.union([trimesh.creation.box((0.1, 0.1, 0.02)).apply_translation((0, 0, 0.01)),
                                 trimesh.creation.box((0.02, 0.1, 0.1)).apply_translation((-0.04, 0, 0.05))],
                                engine="manifold")
    share = outside_share(ell, [ell.convex_hull])
    assert 0.05 < share < 0.6


def test_the_settle_loop_and_protocol_tables() -> None:
    from benchmarks.run import loop_markdown, loop_rows, protocol_markdown, protocol_rows

    def record(before: float, after: float, repairs: list[dict], chamfer_before: float, chamfer: float) -> dict:
        cell = {"stable_fraction": after, "mean_displacement": 0.001, "max_displacement": 0.004}
        return {"track": "rgb", "methods": {"cast-sim": {
            "fidelity": {"scene_chamfer": chamfer},
            "settle_loop": {"status": "stable" if after == 1.0 else "budget", "checks": 2, "seconds": 0.5,
                            "stable_before": {"mujoco": before, "pybullet": before},
                            "stable_after": {"mujoco": after, "pybullet": after},
                            "repairs": repairs, "scene_chamfer_before": chamfer_before},
            "protocols": {e: {p: cell for p in ("ours", "phyrecon", "sceneeval")} for e in ("mujoco", "pybullet")},
        }}}

    rolled = {"object": "ball", "cause": "rolls", "repair": "widen_base", "visible_moved_mm": 0.0}
    popped = {"object": "box", "cause": "pops", "repair": "separate", "visible_moved_mm": 1.0}
    rows = loop_rows([record(0.5, 1.0, [rolled, popped], 0.004, 0.0041), record(1.0, 0.8, [], 0.003, 0.003)])
    (row,) = rows
    assert row["before_mujoco"] == pytest.approx(0.75) and row["after_mujoco"] == pytest.approx(0.9)
    assert row["chamfer_before_mm"] == pytest.approx(3.5) and row["chamfer_after_mm"] == pytest.approx(3.55)
    assert row["unresolved"] == 1 and row["repairs"] == "pops/separate 1, rolls/widen_base 1"
    assert row["visible_moved_mm"] == pytest.approx(0.5)
    md = loop_markdown(rows)
    assert "| rgb | 0.75 -> 0.9 |" in md and "1/2" in md
    prot = protocol_rows([record(0.5, 1.0, [], 0.004, 0.004)])
    assert [r["engine"] for r in prot] == ["mujoco", "pybullet"]
    assert prot[0]["phyrecon_stable"] == 1.0 and prot[0]["sceneeval_max_mm"] == pytest.approx(4.0)
    assert "PhyRecon" in protocol_markdown(prot)


def test_the_collision_table() -> None:
    from benchmarks.run import collision_markdown, collision_rows

    def record(step: float, one: float, objects: list[dict]) -> dict:
        return {"track": "rgbd", "methods": {"cast-sim": {
            "collision": {"objects": objects, "step_ms": step, "one_hull_step_ms": one}}}}

    def obj(method: str, parts: int, excess: float) -> dict:
        return {"name": "x", "method": method, "parts": parts, "worst_excess_mm": excess,
                "excess_share": 0.01, "coverage": 1.0, "tolerance_mm": 2.0}

    rows = collision_rows([
        record(0.2, 0.1, [obj("convex", 1, 1.0), obj("profile", 10, 1.5), obj("coacd", 30, 3.0)]),
        record(0.3, 0.1, [obj("profile", 20, 1.9)]),
    ])
    (row,) = rows
    assert row["concave_parts"] == 20 and row["max_parts"] == 30  # the convex hull is no concave object
    assert row["within"] == pytest.approx(0.75) and row["step_ratio"] == pytest.approx(2.5)
    assert row["methods"] == "coacd 1, convex 1, profile 2"
    assert "| rgbd | 4 |" in collision_markdown(rows)
