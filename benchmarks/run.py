"""Run the benchmark: generated scenes x tracks x methods, one table, ``results/latest.*``.

    python -m benchmarks.run [--quick] [--split tuning|test|both] [--scenes N] [--tracks ...]
                             [--jobs N] [--no-throughput] [--no-decompose] [--no-memory]

The scenes come from two splits (:mod:`benchmarks.splits`): ``tuning``, the seed stream
and camera the method may be tuned on, and ``test``, another seed stream seen through
another camera; ``latest.md`` reports ``test`` first, then ``tuning``, then their
difference per metric. Each ground-truth scene is generated once per seed (the tracks
only differ in the inputs written from it). Each (track, scene) then runs in a fresh child process, so
that its peak RSS is its own, with ``--jobs`` of them at once (default: one per core)
and CoACD limited to one worker inside each, so the two levels do not oversubscribe
the cores. A method that fails on a scene (a missing capability included) is a
failure with its error in the results, never a silent skip. After the scenes, the
batch throughput (:mod:`benchmarks.throughput`) and ``cast-sim decompose`` against
obj2mjcf (:mod:`benchmarks.decompose`) run on the whole machine, then the peak RSS of a
12 Mpx RGB-D export (:mod:`benchmarks.memory`, ``memory.peak_rss_mb_12mpx``).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import multiprocessing as mp
import multiprocessing.connection
import os
import pickle
import platform
import resource
import subprocess
import sys
import tempfile
import time
import traceback
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from benchmarks.splits import REPORTED, SPLITS

RESULTS = Path(__file__).resolve().parent / "results"
TRACKS = ("rgbd_masks", "rgbd", "noisy", "rgb")
NO_CORRECTION = "cast-sim (no correction)"
"""Ablation: the same pipeline with the pose correction off (issue 4 compares the two)."""
METHODS = ("cast-sim", NO_CORRECTION, "naive", "simulation-only")
FIRST_SEED = SPLITS["tuning"].first_seed  # the throughput batch draws its seeds past it


def noisy_depth(depth: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, dict[str, float]]:
    """Depth as a monocular estimator gives it: scale error, offset, per-pixel noise, holes."""
    scale = float(1.0 + rng.normal(0.0, 0.03))
    offset = float(rng.uniform(-0.02, 0.02))
    noise = 0.003
    out = depth * scale + offset + rng.normal(0.0, noise, depth.shape)
    holes = rng.random(depth.shape) < 0.02
    out[holes] = np.nan
    return out.astype(np.float32), {"scale": scale, "offset": offset, "noise": noise, "holes": 0.02}


def _write_inputs(scene: Any, folder: Path, track: str, seed: int) -> dict[str, Any]:
    from benchmarks.scenes import write_scene

    write_scene(scene, folder)
    info: dict[str, Any] = {}
    if track == "noisy":
        depth, info = noisy_depth(scene.depth, np.random.default_rng(seed + 7))
        cv2.imwrite(str(folder / "depth.png"),
                    np.clip(np.round(np.nan_to_num(depth * 1000.0, nan=0.0)), 0, 65535).astype(np.uint16))
        info["depth"] = depth
    return info


def _run_cast_sim(folder: Path, out: Path, track: str, correct: bool = True) -> dict[str, Any]:
    from cast_sim.api import export_photo
    from cast_sim.export import ExportOptions

    kwargs: dict[str, Any] = {"intrinsics": folder / "intrinsics.json"}
    if track in ("rgbd_masks", "rgbd", "noisy"):
        kwargs["depth"] = folder / "depth.png"
    if track in ("rgbd_masks", "noisy"):
        # Labels name mask ids: they only come with the masks (cast-sim rejects them alone).
        kwargs["masks"] = folder / "masks.png"
        kwargs["labels"] = folder / "labels.json"
    # One CoACD worker: the harness already runs one scene per core. A cache of its own
    # per scene, so every run is measured cold whatever the user's cache holds.
    options = ExportOptions(jobs=1, cache_dir=out.parent / "coacd-cache")
    t0 = time.perf_counter()
    scene = export_photo(folder / "rgb.png", out, validate=False, correct=correct,
                         export_options=options, **kwargs)
    return {"timings": {**scene.timings, "total": time.perf_counter() - t0}}


def _measure(gt: Any, out: Path, protocols: bool = False) -> dict[str, Any]:
    """Fidelity and physics of one exported folder; with ``protocols`` (cast-sim's own
    export) also the field's stability protocols and the settle loop without -> with."""
    from benchmarks.metrics import collision_cost, fidelity, physics, poses_before_loop
    from benchmarks.metrics import protocols as field_protocols

    loop = json.loads((out / "scene.json").read_text()).get("correction", {}).get("settle_loop")
    measured = {"fidelity": fidelity(gt, out), "physics": physics(out)}
    if protocols:
        measured["protocols"] = field_protocols(out)
        measured["collision"] = collision_cost(out)
    if loop is not None:
        before = poses_before_loop(out)
        fid = fidelity(gt, out, poses=before) if before else measured["fidelity"]
        measured["settle_loop"] = {
            "status": loop["status"], "checks": loop["checks"], "seconds": loop["seconds"],
            "stable_before": loop["stable_before"], "stable_after": loop["stable_after"],
            "repairs": [{k: r[k] for k in ("object", "cause", "repair", "visible_moved_mm")}
                        for r in loop["repairs"]],
            "scene_chamfer_before": fid["scene_chamfer"],
        }
    return measured


def _peak_rss_mb() -> float:
    """Peak RSS of this process or of its largest finished child (CoACD workers), MB."""
    own = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    children = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    return max(own, children) / 1024.0


def gt_path(work: str | Path, seed: int) -> Path:
    """Where the generated ground-truth scene of ``seed`` is pickled for the track jobs."""
    return Path(work) / "gt" / f"{seed}.pkl"


def generate_one(seed: int, work: str, split: str = "tuning") -> dict[str, Any]:
    """Generate scene ``seed`` of ``split`` once and pickle it for every track; in a child process."""
    from benchmarks.scenes import generate_scene

    t0 = time.perf_counter()
    gt = generate_scene(seed, SPLITS[split].options)
    path = gt_path(work, seed)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    tmp.write_bytes(pickle.dumps(gt, protocol=pickle.HIGHEST_PROTOCOL))
    tmp.replace(path)
    return {"seed": seed, "objects": len(gt.objects), "generation_s": round(time.perf_counter() - t0, 3)}


def run_one(track: str, seed: int, work: str, split: str = "tuning") -> dict[str, Any]:
    """Run every method on ``track`` of the generated scene ``seed`` of ``split``, measure; in a child process."""
    import open3d  # noqa: F401  - before coacd, always

    from benchmarks import baselines

    path = gt_path(work, seed)
    if not path.is_file():  # run on its own (tests, one-off): generate here
        generate_one(seed, work, split)
    gt = pickle.loads(path.read_bytes())
    folder = Path(work) / f"{track}_{seed}"
    info = _write_inputs(gt, folder / "inputs", track, seed)
    record: dict[str, Any] = {"track": track, "seed": seed, "split": split, "objects": len(gt.objects),
                              "methods": {}}
    try:
        res = _run_cast_sim(folder / "inputs", folder / "cast-sim", track)
        res["peak_rss_mb"] = _peak_rss_mb()
        res.update(_measure(gt, folder / "cast-sim", protocols=True))
        record["methods"]["cast-sim"] = res
    except Exception as e:  # noqa: BLE001 - recorded as a failure of this method
        record["methods"]["cast-sim"] = {"error": f"{type(e).__name__}: {e}",
                                         "traceback": traceback.format_exc(limit=4)}
    try:
        # Same inputs and CoACD cache (the reconstruction is deterministic, so the convex
        # parts are cache hits): the difference is the correction alone.
        res = _run_cast_sim(folder / "inputs", folder / "no-correction", track, correct=False)
        res.update(_measure(gt, folder / "no-correction"))
        record["methods"][NO_CORRECTION] = res
    except Exception as e:  # noqa: BLE001
        record["methods"][NO_CORRECTION] = {"error": f"{type(e).__name__}: {e}"}
    if track not in ("rgbd_masks", "noisy"):
        for m in baselines.BASELINES:
            record["methods"][m] = {"error": f"the {m} baseline needs depth and masks; track {track} has "
                                             f"{'depth only' if track == 'rgbd' else 'the photo only'}"}
        return record
    depth = info.get("depth", gt.depth)
    labels = {str(o.mask_id): o.label for o in gt.objects}
    try:
        t = time.perf_counter()
        naive = baselines.naive_scene(gt.rgb, depth, gt.masks, gt.intrinsics, labels)
        naive = baselines.export_baseline(naive, folder / "naive")
        naive_time = time.perf_counter() - t
        record["methods"]["naive"] = {"timings": {"total": naive_time}, "peak_rss_mb": _peak_rss_mb(),
                                      **_measure(gt, folder / "naive")}
        try:
            t = time.perf_counter()
            baselines.simulation_only(naive, folder / "naive", folder / "simulation-only")
            total = naive_time + time.perf_counter() - t
            record["methods"]["simulation-only"] = {"timings": {"total": total}, "peak_rss_mb": _peak_rss_mb(),
                                                    **_measure(gt, folder / "simulation-only")}
        except Exception as e:  # noqa: BLE001
            record["methods"]["simulation-only"] = {"error": f"{type(e).__name__}: {e}"}
    except Exception as e:  # noqa: BLE001
        for m in baselines.BASELINES:
            record["methods"][m] = {"error": f"{type(e).__name__}: {e}"}
    return record


def _child(fn: Callable[..., dict[str, Any]], args: tuple[Any, ...], result: str) -> None:
    """Entry point of a job process: run ``fn`` and leave its record as JSON at ``result``."""
    try:
        rec = fn(*args)
    except Exception as e:  # noqa: BLE001 - the parent turns this into a failure record
        rec = {"error": f"{type(e).__name__}: {e}", "traceback": traceback.format_exc(limit=6)}
    tmp = Path(result + ".tmp")
    tmp.write_text(json.dumps(rec, default=_json_default))
    tmp.replace(result)


@contextlib.contextmanager
def _one_thread_env() -> Iterator[None]:
    """Environment of a job process: one core per job, math-library threads included."""
    keys = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")
    saved = {k: os.environ.get(k) for k in keys}
    os.environ.update({k: "1" for k in keys})
    try:
        yield
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def run_jobs(jobs: list[tuple[str, Callable[..., dict[str, Any]], tuple[Any, ...]]], workers: int,
             work: str | Path, on_done: Callable[[str, dict[str, Any]], None] | None = None,
             ) -> dict[str, dict[str, Any]]:
    """Run ``(key, fn, args)`` jobs, each in a fresh spawned process, ``workers`` at once.

    A job whose process dies (a native crash in CoACD or a simulator) yields
    ``{"error": ...}`` with its exit code; the others go on.

    Returns:
        ``{key: record}`` for every job.
    """
    ctx = mp.get_context("spawn")
    results_dir = Path(work) / "records"
    results_dir.mkdir(parents=True, exist_ok=True)
    pending = list(jobs)
    running: dict[str, tuple[Any, Path]] = {}
    out: dict[str, dict[str, Any]] = {}
    while pending or running:
        while pending and len(running) < max(1, workers):
            key, fn, args = pending.pop(0)
            path = results_dir / f"{key}.json"
            proc = ctx.Process(target=_child, args=(fn, args, str(path)), name=f"bench-{key}")
            with _one_thread_env():
                proc.start()
            running[key] = (proc, path)
        mp.connection.wait([p.sentinel for p, _ in running.values()])
        for key, (proc, path) in list(running.items()):
            if proc.is_alive():
                continue
            proc.join()
            del running[key]
            if path.is_file():
                rec = json.loads(path.read_text())
            else:
                rec = {"error": f"child process died (exit code {proc.exitcode})"}
            out[key] = rec
            if on_done is not None:
                on_done(key, rec)
    return out


def _finite(values: list[float | None]) -> list[float]:
    return [float(x) for x in values if x is not None and np.isfinite(x)]


def _mean(values: list[float | None]) -> float | None:
    v = _finite(values)
    return float(np.mean(v)) if v else None


def _median(values: list[float | None]) -> float | None:
    v = _finite(values)
    return float(np.median(v)) if v else None


def _max(values: list[float | None]) -> float | None:
    v = _finite(values)
    return float(np.max(v)) if v else None


def _total(values: list[float | None]) -> int | None:
    v = _finite(values)
    return int(sum(v)) if v else None


def _iou_over_naive(records: list[dict[str, Any]], method: str) -> float | None:
    """Mean box IoU of ``method`` minus the naive baseline's, over the scenes where both ran."""
    pairs = [(r["methods"][method]["fidelity"].get("box_iou"), r["methods"]["naive"]["fidelity"].get("box_iou"))
             for r in records if "fidelity" in r["methods"].get(method, {}) and "fidelity" in r["methods"].get("naive", {})]
    pairs = [(a, b) for a, b in pairs if a is not None and b is not None]
    if method == "naive" or not pairs:
        return None
    return float(np.mean([a for a, _ in pairs]) - np.mean([b for _, b in pairs]))


def summarise(records: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """One row per (track, method): means over the scenes that ran, and the failures.

    Fidelity and stability are means over scenes; ``penetration_mm`` is the largest
    penetration at t = 0 over the scenes (``mean_penetration_mm`` its mean), ``float_mm``
    the largest gap under an object at t = 0 (an object hovering), ``time_s``
    the median wall time of a scene and ``peak_rss_mb`` the largest peak RSS.
    ``worst_object_chamfer_mm`` is the largest object Chamfer over the scenes,
    ``objects_over_15mm`` and ``inverted_supports`` (:func:`benchmarks.metrics.inverted_supports`)
    totals over them, and ``box_iou_over_naive`` the box IoU minus the naive baseline's on
    the scenes where both ran.
    """
    rows = []
    for track in dict.fromkeys(r["track"] for r in records):
        on_track = [r for r in records if r["track"] == track]
        for method in METHODS:
            runs = [r["methods"].get(method, {"error": "not run"}) for r in on_track]
            ok = [x for x in runs if "error" not in x]
            errors = sorted({x["error"].splitlines()[0][:200] for x in runs if "error" in x})
            fid = [x["fidelity"] for x in ok]
            phy = [x["physics"] for x in ok]
            engine_errors = sorted({f"{k}: {p[k]}"[:200] for p in phy for k in ("mujoco_error", "pybullet_error")
                                    if p.get(k)})
            penetration = [p.get("penetration", np.nan) * 1000 for p in phy]
            floating = [p.get("float", np.nan) * 1000 for p in phy]
            rows.append({
                "track": track, "method": method, "scenes": len(runs), "failed": len(runs) - len(ok),
                "scene_chamfer_mm": _mean([f["scene_chamfer"] * 1000 for f in fid]),
                "scene_fscore": _mean([f["scene_fscore"] for f in fid]),
                "object_fscore": _mean([f["object_fscore"] for f in fid]),
                "box_iou": _mean([f["box_iou"] for f in fid]),
                "box_iou_over_naive": _iou_over_naive(on_track, method),
                "worst_object_chamfer_mm": _max([(f.get("worst_object_chamfer") or np.nan) * 1000 for f in fid]),
                "objects_over_15mm": _total([f.get("objects_over_chamfer") for f in fid]),
                "inverted_supports": _total([f.get("inverted_supports") for f in fid]),
                "found": _mean([f["found"] / f["objects"] for f in fid]),
                "penetration_mm": _max(penetration),
                "mean_penetration_mm": _mean(penetration),
                "float_mm": _max(floating),
                "stable_mujoco": _mean([p.get("mujoco", {}).get("stable_fraction") for p in phy]),
                "stable_pybullet": _mean([p.get("pybullet", {}).get("stable_fraction") for p in phy]),
                "drift_mm": _mean([(p.get("mujoco", {}).get("mean_translation") or np.nan) * 1000 for p in phy]),
                "time_s": _median([x["timings"]["total"] for x in ok]),
                "mean_time_s": _mean([x["timings"]["total"] for x in ok]),
                "peak_rss_mb": _max([x.get("peak_rss_mb") for x in ok]),
                "errors": errors + [f"(in the metrics) {e}" for e in engine_errors],
            })
    return rows


COLUMNS = [("track", "track"), ("method", "method"), ("ok", "ok/scenes"), ("scene_chamfer_mm", "Chamfer mm"),
           ("scene_fscore", "F@1cm"), ("object_fscore", "obj F@1cm"), ("box_iou", "box IoU"),
           ("box_iou_over_naive", "IoU - naive"), ("worst_object_chamfer_mm", "worst obj mm"),
           ("objects_over_15mm", "obj > 15 mm"), ("inverted_supports", "inverted"), ("found", "found"), ("penetration_mm", "max pen. t=0 mm"), ("float_mm", "max float t=0 mm"),
           ("stable_mujoco", "stable MuJoCo"),
           ("stable_pybullet", "stable PyBullet"), ("drift_mm", "drift mm"), ("time_s", "median s"),
           ("peak_rss_mb", "peak RSS MB")]


def _cell(row: dict[str, Any], key: str) -> str:
    if key == "ok":
        return f"{row['scenes'] - row['failed']}/{row['scenes']}"
    v = row[key]
    if v is None:
        return "-"
    if isinstance(v, str):
        return v
    if isinstance(v, int):
        return str(v)
    if key == "box_iou_over_naive":
        return f"{v:+.3f}"
    return f"{v:.0f}" if key == "peak_rss_mb" else f"{v:.3g}" if abs(v) < 100 else f"{v:.0f}"


def markdown(rows: list[dict[str, Any]]) -> str:
    head = "| " + " | ".join(t for _, t in COLUMNS) + " |"
    sep = "|" + "|".join("---" for _ in COLUMNS) + "|"
    body = ["| " + " | ".join(_cell(r, k) for k, _ in COLUMNS) + " |" for r in rows]
    errors = [f"- {r['track']} / {r['method']}: {e}" for r in rows for e in r["errors"]]
    return "\n".join([head, sep, *body, *(["", "Failures:", *errors] if errors else [])]) + "\n"


def _machine() -> dict[str, Any]:
    cpu = platform.processor()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {"cores": os.cpu_count(), "cpu": cpu, "python": platform.python_version(), "platform": platform.platform()}


def _commit() -> str:
    try:
        root = Path(__file__).resolve().parent.parent
        sha = subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True, check=True)
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=root,
                               capture_output=True, text=True, check=False).stdout.strip()
        return sha.stdout.strip() + ("-dirty" if dirty else "")
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def _scene_records(tracks: list[str], seeds: list[int], jobs: int, work: str, t0: float,
                   split: str = "tuning") -> list[dict[str, Any]]:
    """Generate each seed of ``split`` once, then run every (track, seed) job; one record per job."""
    gens = run_jobs([(f"gen_{s}", generate_one, (s, work, split)) for s in seeds], jobs, work)
    generated = {s: gens[f"gen_{s}"] for s in seeds}
    print(f"[{time.perf_counter() - t0:6.1f} s] generated {len(seeds)} {split} scenes", flush=True)

    def done(key: str, rec: dict[str, Any]) -> None:
        status = ", ".join(f"{m}: {'ok' if 'error' not in r else 'FAIL'}" for m, r in rec.get("methods", {}).items())
        print(f"[{time.perf_counter() - t0:6.1f} s] {key}: {status or rec.get('error', '?')}", flush=True)

    todo = [(f"{t}_{s}", run_one, (t, s, work, split)) for s in seeds for t in tracks
            if "error" not in generated[s]]
    out = run_jobs(todo, jobs, work, on_done=done)
    records = []
    for track in tracks:
        for seed in seeds:
            gen = generated[seed]
            rec = out.get(f"{track}_{seed}") or {"error": f"scene generation failed: {gen.get('error')}"}
            if "methods" not in rec:  # the job (or the generation) died: every method failed
                rec = {"track": track, "seed": seed, "split": split,
                       "methods": {m: {"error": rec.get("error", "no record")} for m in METHODS}}
            rec["generation_s"] = gen.get("generation_s")
            records.append(rec)
    return records


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="cast-sim benchmark on generated ground-truth scenes")
    parser.add_argument("--quick", action="store_true", help="2-scene smoke run (fewer throughput scenes and meshes)")
    parser.add_argument("--split", choices=("tuning", "test", "both"), default="both",
                        help="which split's scenes to run (default both; the report leads with test)")
    parser.add_argument("--scenes", type=int, default=None, help="scenes per track and split (default 12, quick 2)")
    parser.add_argument("--tracks", nargs="+", default=list(TRACKS), choices=TRACKS)
    parser.add_argument("--jobs", type=int, default=os.cpu_count() or 1,
                        help="(track, scene) jobs at once (default: one per core)")
    parser.add_argument("--no-throughput", action="store_true", help="skip the batch throughput section")
    parser.add_argument("--throughput-scenes", type=int, default=None,
                        help="scenes of the throughput batch (default 4, quick 2)")
    parser.add_argument("--no-decompose", action="store_true", help="skip cast-sim decompose vs obj2mjcf")
    parser.add_argument("--decompose-meshes", type=int, default=None,
                        help="concave meshes of the decompose comparison (default 6, quick 3)")
    parser.add_argument("--no-memory", action="store_true", help="skip the 12 Mpx export's peak RSS")
    parser.add_argument("--out", type=Path, default=RESULTS, help="results folder")
    args = parser.parse_args(argv)
    os.environ.setdefault("MUJOCO_GL", "egl")
    os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])
    n = args.scenes or (2 if args.quick else 12)
    names = ["test", "tuning"] if args.split == "both" else [args.split]
    t0 = time.perf_counter()
    sections: dict[str, Any] = {}
    splits: dict[str, Any] = {}
    with tempfile.TemporaryDirectory(prefix="cast-sim-bench-") as work:
        for name in names:
            split = SPLITS[name]
            records = _scene_records(args.tracks, split.seeds(n), args.jobs, work, t0, name)
            splits[name] = {"first_seed": split.first_seed, "seeds": split.seeds(n), "camera": split.camera(),
                            "describe": split.describe(), "summary": summarise(records),
                            "classes": class_rows(records), "loop": loop_rows(records),
                            "protocols": protocol_rows(records), "collision": collision_rows(records),
                            "records": records}
        scenes_s = time.perf_counter() - t0
        if not args.no_throughput:
            from benchmarks.throughput import throughput

            n_tp = args.throughput_scenes or (2 if args.quick else 4)
            sections["throughput"] = throughput(
                [FIRST_SEED + 500 + i for i in range(n_tp)], Path(work) / "throughput", jobs=args.jobs)
            print(f"[{time.perf_counter() - t0:6.1f} s] throughput done", flush=True)
        if not args.no_decompose:
            from benchmarks.decompose import compare_decompose

            n_dec = args.decompose_meshes or (3 if args.quick else 6)
            sections["decompose"] = compare_decompose(Path(work) / "decompose", n_dec, jobs=args.jobs,
                                                      reference=not args.quick)
            print(f"[{time.perf_counter() - t0:6.1f} s] decompose vs obj2mjcf done", flush=True)
        if not args.no_memory:
            from benchmarks.memory import peak_rss_12mpx

            sections["memory"] = peak_rss_12mpx(Path(work), say=lambda m: print(m, flush=True))
            print(f"[{time.perf_counter() - t0:6.1f} s] 12 Mpx peak RSS done", flush=True)
    reported = REPORTED if REPORTED in splits else names[0]
    rows = splits[reported]["summary"]
    elapsed = time.perf_counter() - t0
    command = "make bench" + (" QUICK=1" if args.quick else "") + (f" SPLIT={args.split}" if args.split != "both" else "")
    result = {"command": command, "argv": argv if argv is not None else sys.argv[1:], "scenes_per_track": n,
              "tracks": args.tracks, "jobs": args.jobs, "machine": _machine(),
              "commit": _commit(), "wall_s": round(elapsed, 1), "scenes_wall_s": round(scenes_s, 1),
              "reported_split": reported, "summary": rows, "splits": splits, **sections}
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "latest.json").write_text(json.dumps(result, indent=1, default=_json_default) + "\n")
    (args.out / "latest.md").write_text(render_markdown(result))
    for name in sorted(splits, key=lambda k: k != reported):
        _print_table(splits[name]["summary"], f"cast-sim benchmark, {name} split")
    _print_sections(sections)
    print(f"wrote {args.out / 'latest.json'} and latest.md in {elapsed:.0f} s")
    return 0


def render_markdown(result: dict[str, Any]) -> str:
    """``latest.md``: the run line, the tracks x methods table, then throughput and decompose."""
    m = result["machine"]
    head = (f"Command: `{result['command']}` ({result['scenes_per_track']} scenes per track, "
            f"{result['jobs']} jobs; {result['wall_s']:.0f} s in total, scenes {result['scenes_wall_s']:.0f} s; "
            f"{m['cores']} cores, {m['cpu']}; commit {result['commit'][:12]})\n\n")
    if "splits" in result:
        parts = [head + splits_markdown(result)]
    else:
        parts = [head + markdown(result["summary"])]
    if "throughput" in result:
        from benchmarks.throughput import throughput_markdown

        parts.append(throughput_markdown(result["throughput"]))
    if "decompose" in result:
        from benchmarks.decompose import decompose_markdown

        parts.append(decompose_markdown(result["decompose"]))
    if "memory" in result:
        from benchmarks.memory import memory_markdown

        parts.append(memory_markdown(result["memory"]))
    return "\n".join(parts)


def _split_title(name: str, split: dict[str, Any]) -> str:
    seeds = split["seeds"]
    span = f"seeds {seeds[0]}-{seeds[-1]}" if len(seeds) > 1 else f"seed {seeds[0]}"
    role = "the figures to quote" if name == REPORTED else "the split the method may be tuned on"
    return f"**{name.capitalize()} split** ({span}; camera {split['describe']}): {role}.\n\n"


DIFF_KEYS = [("scene_chamfer_mm", "Chamfer mm"), ("scene_fscore", "F@1cm"), ("box_iou", "box IoU"),
             ("box_iou_over_naive", "IoU - naive"), ("worst_object_chamfer_mm", "worst obj mm"),
             ("objects_over_15mm", "obj > 15 mm"), ("inverted_supports", "inverted"), ("found", "found"),
             ("penetration_mm", "max pen. t=0 mm"), ("stable_mujoco", "stable MuJoCo"),
             ("stable_pybullet", "stable PyBullet")]
"""The metrics compared between the splits."""


def relative_difference(tuning: float | None, test: float | None) -> float | None:
    """``(test - tuning) / |tuning|``; None when either is missing or tuning is 0."""
    if tuning is None or test is None or tuning == 0:
        return None
    return (test - tuning) / abs(tuning)


def _diff_cell(tuning: dict[str, Any], test: dict[str, Any], key: str) -> str:
    a, b = _cell(tuning, key), _cell(test, key)
    rel = relative_difference(tuning.get(key), test.get(key))
    return f"{a} -> {b}" + (f" ({100 * rel:+.0f} %)" if rel is not None and key != "box_iou_over_naive" else "")


def diff_markdown(tuning_rows: list[dict[str, Any]], test_rows: list[dict[str, Any]], method: str = "cast-sim") -> str:
    """Tuning -> test per track for ``method``, with the relative difference per metric."""
    by_track = {r["track"]: r for r in tuning_rows if r["method"] == method}
    rows = [(by_track[r["track"]], r) for r in test_rows if r["method"] == method and r["track"] in by_track]
    head = "| track | " + " | ".join(t for _, t in DIFF_KEYS) + " |"
    sep = "|" + "|".join("---" for _ in range(len(DIFF_KEYS) + 1)) + "|"
    body = ["| " + " | ".join([test["track"], *(_diff_cell(tun, test, k) for k, _ in DIFF_KEYS)]) + " |"
            for tun, test in rows]
    return "\n".join([head, sep, *body]) + "\n"


def class_rows(records: list[dict[str, Any]], method: str = "cast-sim") -> list[dict[str, Any]]:
    """Per (track, failure class) of the ground-truth objects: how ``method`` reconstructed them.

    Objects outside the hard units count as ``other``; Chamfer and box IoU are over the
    objects that were matched, ``found`` over all of them.
    """
    from benchmarks.shapes import FAILURE_CLASSES

    rows = []
    for track in dict.fromkeys(r["track"] for r in records):
        objects = [o for r in records if r["track"] == track
                   for o in r["methods"].get(method, {}).get("fidelity", {}).get("per_object", [])]
        for cls in (*FAILURE_CLASSES, ""):
            mine = [o for o in objects if o.get("failure_class", "") == cls]
            if not mine:
                continue
            matched = [o for o in mine if "chamfer" in o]
            rows.append({"track": track, "class": cls or "other", "objects": len(mine),
                         "found": sum(o["found"] for o in mine) / len(mine),
                         "chamfer_mm": _mean([1000 * o["chamfer"] for o in matched]),
                         "worst_mm": _max([1000 * o["chamfer"] for o in matched]),
                         "box_iou": _mean([o["box_iou"] for o in matched])})
    return rows


def class_markdown(rows: list[dict[str, Any]]) -> str:
    head = "| track | hard case | objects | found | object Chamfer mm | worst mm | box IoU |\n|---|---|---|---|---|---|---|"
    body = [f"| {r['track']} | {r['class']} | {r['objects']} | " + " | ".join(
        _cell(r, k) for k in ("found", "chamfer_mm", "worst_mm", "box_iou")) + " |" for r in rows]
    return "\n".join([head, *body]) + "\n"


def loop_rows(records: list[dict[str, Any]], method: str = "cast-sim") -> list[dict[str, Any]]:
    """Per track: stability (cast-sim's judge, from the loop's own checks) and scene Chamfer
    without and with the settle loop, the repairs by cause and the loop's time."""
    from collections import Counter

    rows = []
    for track in dict.fromkeys(r["track"] for r in records):
        runs = [r["methods"].get(method, {}) for r in records if r["track"] == track]
        loops = [x["settle_loop"] for x in runs if "settle_loop" in x]
        if not loops:
            continue
        fid = [x["fidelity"] for x in runs if "settle_loop" in x]
        causes = Counter(f"{r['cause']}/{r['repair']}" for lp in loops for r in lp["repairs"])
        rows.append({
            "track": track, "scenes": len(loops),
            "before_mujoco": _mean([lp["stable_before"].get("mujoco") for lp in loops]),
            "before_pybullet": _mean([lp["stable_before"].get("pybullet") for lp in loops]),
            "after_mujoco": _mean([lp["stable_after"].get("mujoco") for lp in loops]),
            "after_pybullet": _mean([lp["stable_after"].get("pybullet") for lp in loops]),
            "chamfer_before_mm": _mean([1000 * lp["scene_chamfer_before"] for lp in loops]),
            "chamfer_after_mm": _mean([1000 * f["scene_chamfer"] for f in fid]),
            "visible_moved_mm": _mean([r["visible_moved_mm"] for lp in loops for r in lp["repairs"]]),
            "loop_s": _median([lp["seconds"] for lp in loops]),
            "unresolved": sum(lp["status"] != "stable" for lp in loops),
            "repairs": ", ".join(f"{k} {v}" for k, v in sorted(causes.items())) or "none",
        })
    return rows


def loop_markdown(rows: list[dict[str, Any]]) -> str:
    head = ("| track | stable MuJoCo before -> after | stable PyBullet before -> after | Chamfer mm "
            "before -> after | visible moved mm (mean per repair) | loop s (median) | scenes still moving "
            "| repairs (cause/repair count) |\n|---|---|---|---|---|---|---|---|")
    body = [f"| {r['track']} | {_cell(r, 'before_mujoco')} -> {_cell(r, 'after_mujoco')} | "
            f"{_cell(r, 'before_pybullet')} -> {_cell(r, 'after_pybullet')} | "
            f"{_cell(r, 'chamfer_before_mm')} -> {_cell(r, 'chamfer_after_mm')} | {_cell(r, 'visible_moved_mm')} | "
            f"{_cell(r, 'loop_s')} | {r['unresolved']}/{r['scenes']} | {r['repairs']} |" for r in rows]
    return "\n".join([head, *body]) + "\n"


def collision_rows(records: list[dict[str, Any]], method: str = "cast-sim") -> list[dict[str, Any]]:
    """Per track: collision parts per concave object (every method but the single convex
    hull), how closely the parts follow the visual meshes, and MuJoCo's cost per step of the
    exported scenes against the same scenes with one hull per object (medians over scenes)."""
    from collections import Counter

    rows = []
    for track in dict.fromkeys(r["track"] for r in records):
        runs = [r["methods"].get(method, {}).get("collision") for r in records if r["track"] == track]
        runs = [c for c in runs if c]
        if not runs:
            continue
        objects = [o for c in runs for o in c["objects"]]
        concave = [o for o in objects if o["method"] != "convex"]
        fitted = [o for o in objects if o.get("worst_excess_mm") is not None]
        rows.append({
            "track": track, "scenes": len(runs), "objects": len(objects),
            "methods": ", ".join(f"{k} {v}" for k, v in sorted(Counter(o["method"] for o in objects).items())),
            "concave_parts": _median([o["parts"] for o in concave]),
            "max_parts": _max([o["parts"] for o in objects]),
            "worst_excess_mm": _median([o["worst_excess_mm"] for o in fitted]),
            "within": _mean([float(o["worst_excess_mm"] <= o["tolerance_mm"]) for o in fitted]),
            "excess_share": _mean([o["excess_share"] for o in fitted]),
            "coverage": _mean([o["coverage"] for o in fitted]),
            "step_ms": _median([c["step_ms"] for c in runs]),
            "one_hull_step_ms": _median([c["one_hull_step_ms"] for c in runs]),
            "step_ratio": _median([c["step_ms"] / c["one_hull_step_ms"] for c in runs]),
        })
    return rows


def collision_markdown(rows: list[dict[str, Any]]) -> str:
    head = ("| track | objects | methods | parts per concave object (median) | most parts | worst excess mm "
            "(median) | objects within tolerance | area beyond tolerance | coverage | MuJoCo ms/step | "
            "one hull per object ms/step | ratio (median) |\n|" + "---|" * 12)
    body = [f"| {r['track']} | {r['objects']} | {r['methods']} | {_cell(r, 'concave_parts')} | {_cell(r, 'max_parts')} | "
            f"{_cell(r, 'worst_excess_mm')} | {_cell(r, 'within')} | {_cell(r, 'excess_share')} | {_cell(r, 'coverage')} | "
            f"{_cell(r, 'step_ms')} | {_cell(r, 'one_hull_step_ms')} | {_cell(r, 'step_ratio')} |" for r in rows]
    return "\n".join([head, *body]) + "\n"


def protocol_rows(records: list[dict[str, Any]], method: str = "cast-sim") -> list[dict[str, Any]]:
    """Per track and engine: stable fraction and displacements under each of the field's
    protocols (benchmarks.metrics.PROTOCOLS), over the perturbed starts."""
    from benchmarks.metrics import PROTOCOLS

    rows = []
    for track in dict.fromkeys(r["track"] for r in records):
        runs = [r["methods"].get(method, {}).get("protocols") for r in records if r["track"] == track]
        runs = [p for p in runs if p]
        for engine in ("mujoco", "pybullet"):
            row: dict[str, Any] = {"track": track, "engine": engine}
            for protocol in PROTOCOLS:
                cells = [p[engine][protocol] for p in runs if isinstance(p.get(engine), dict)]
                row[f"{protocol}_stable"] = _mean([c["stable_fraction"] for c in cells])
                row[f"{protocol}_mean_mm"] = _mean([1000 * c["mean_displacement"] for c in cells])
                row[f"{protocol}_max_mm"] = _max([1000 * c["max_displacement"] for c in cells])
            rows.append(row)
    return rows


def protocol_markdown(rows: list[dict[str, Any]]) -> str:
    from benchmarks.metrics import PROTOCOLS

    head = ("| track | engine | " + " | ".join(f"{p}: stable, mean / max mm" for p in PROTOCOLS) + " |\n|"
            + "---|" * (2 + len(PROTOCOLS)))
    body = [f"| {r['track']} | {r['engine']} | " + " | ".join(
        f"{_cell(r, p + '_stable')}, {_cell(r, p + '_mean_mm')} / {_cell(r, p + '_max_mm')}" for p in PROTOCOLS)
        + " |" for r in rows]
    legend = "; ".join(f"{k}: {v}" for k, v in PROTOCOLS.items())
    return "\n".join([head, *body, "", f"Protocols ({legend}), each over 3 starts perturbed by up to 1 mm "
                       "and 1 deg; displacement of the object frame."]) + "\n"


def splits_markdown(result: dict[str, Any]) -> str:
    """The reported split's table, the other split's below it, then tuning -> test for cast-sim."""
    from benchmarks.metrics import STEP_COUNT, STEP_REPEATS

    splits = result["splits"]
    order = sorted(splits, key=lambda name: name != result.get("reported_split", REPORTED))
    parts = [_split_title(name, splits[name]) + markdown(splits[name]["summary"]) for name in order]
    reported = splits[order[0]]
    if reported.get("classes"):
        parts.append(f"cast-sim by hard case ({order[0]} split):\n\n" + class_markdown(reported["classes"]))
    for name in order:
        if splits[name].get("loop"):
            parts.append(f"The settle loop, cast-sim ({name} split): without -> with\n\n"
                         + loop_markdown(splits[name]["loop"]))
        if splits[name].get("protocols"):
            parts.append(f"Stability by the field's protocols, cast-sim ({name} split):\n\n"
                         + protocol_markdown(splits[name]["protocols"]))
        if splits[name].get("collision"):
            parts.append(f"Collision parts and their cost in MuJoCo, cast-sim ({name} split; "
                         f"{STEP_COUNT} steps from the exported start, median of {STEP_REPEATS}):\n\n"
                         + collision_markdown(splits[name]["collision"]))
    if "tuning" in splits and "test" in splits:
        parts.append("Tuning -> test, cast-sim (relative difference; more than 15 % apart means the method "
                     "is fitted to the tuning scenes):\n\n"
                     + diff_markdown(splits["tuning"]["summary"], splits["test"]["summary"]))
    return "\n".join(parts)


def _json_default(o: Any) -> Any:
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    return str(o)


def _print_table(rows: list[dict[str, Any]], heading: str = "cast-sim benchmark") -> None:
    from rich.console import Console
    from rich.table import Table

    table = Table(title=heading)
    for _, title in COLUMNS:
        table.add_column(title)
    for r in rows:
        table.add_row(*[_cell(r, k) for k, _ in COLUMNS])
    Console(width=220).print(table)
    for r in rows:
        for e in r["errors"]:
            Console().print(f"[red]{r['track']} / {r['method']}[/red]: {e}")


def _print_sections(sections: dict[str, Any]) -> None:
    from rich.console import Console
    from rich.table import Table

    console = Console(width=220)
    tp = sections.get("throughput")
    if tp:
        table = Table(title=f"batch throughput ({tp['scenes']} scenes, {tp['jobs']} at once)")
        for title in ("engine", "run", "done/scenes", "failed", "seconds", "scenes/min"):
            table.add_column(title)
        for r in tp["rows"]:
            if "seconds" not in r:
                table.add_row(r["engine"], r["run"], "-", "-", "-", f"[red]{r.get('error')}[/red]")
                continue
            spm = "-" if r["scenes_per_minute"] is None else f"{r['scenes_per_minute']:.2f}"
            table.add_row(r["engine"], r["run"], f"{r['done']}/{r['scenes']}", str(r["failed"]),
                          f"{r['seconds']:.1f}", spm)
        console.print(table)
    mem = sections.get("memory")
    if mem:
        console.print(f"12 Mpx export peak RSS: {mem['peak_rss_mb_12mpx']:.0f} MB "
                      f"(target < {mem['target_mb']:.0f} MB{'' if mem['exit_code'] == 0 else ', FAILED: ' + mem.get('error', '')})")
    dec = sections.get("decompose")
    if dec:
        ratio = dec.get("ratio")
        table = Table(title=f"decompose vs obj2mjcf ({len(dec['meshes'])} meshes"
                            + (f", ratio {ratio:.2f})" if ratio is not None else ")"))
        for title in ("tool", "seconds", "hulls", "> 3 mm outside"):
            table.add_column(title)
        for name, t in dec["tools"].items():
            if "error" in t:
                table.add_row(name, "-", "-", f"[red]{t['error']}[/red]")
                continue
            share = "-" if t["outside_3mm"] is None else f"{100 * t['outside_3mm']:.1f} %"
            table.add_row(name, f"{t['seconds']:.1f}", str(t["hulls"]), share)
        console.print(table)


if __name__ == "__main__":
    raise SystemExit(main())
