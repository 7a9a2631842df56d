"""Run the benchmark: generated scenes x tracks x methods, one table, ``results/latest.*``.

    python -m benchmarks.run [--quick] [--scenes N] [--tracks rgbd_masks rgbd noisy rgb]

Each (track, scene) runs in a fresh child process so that its peak RSS is its own.
A method that fails on a scene (a missing capability included) is a failure with its
error in the results, never a silent skip.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import platform
import resource
import subprocess
import tempfile
import time
import traceback
from pathlib import Path
from typing import Any

import cv2
import numpy as np

RESULTS = Path(__file__).resolve().parent / "results"
TRACKS = ("rgbd_masks", "rgbd", "noisy", "rgb")
METHODS = ("cast-sim", "naive", "simulation-only")
FIRST_SEED = 1000  # benchmark seeds are disjoint from the example's search (0, 1, ...)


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


def _run_cast_sim(folder: Path, out: Path, track: str) -> dict[str, Any]:
    from cast_sim.api import export_photo

    kwargs: dict[str, Any] = {"intrinsics": folder / "intrinsics.json", "labels": folder / "labels.json"}
    if track in ("rgbd_masks", "rgbd", "noisy"):
        kwargs["depth"] = folder / "depth.png"
    if track in ("rgbd_masks", "noisy"):
        kwargs["masks"] = folder / "masks.png"
    t0 = time.perf_counter()
    scene = export_photo(folder / "rgb.png", out, validate=False, **kwargs)
    return {"timings": {**scene.timings, "total": time.perf_counter() - t0}}


def _measure(gt: Any, out: Path) -> dict[str, Any]:
    from benchmarks.metrics import fidelity, physics

    return {"fidelity": fidelity(gt, out), "physics": physics(out)}


def run_one(track: str, seed: int, work: str) -> dict[str, Any]:
    """Generate scene ``seed``, run every method on ``track``, measure; in a child process."""
    import open3d  # noqa: F401  - before coacd, always

    from benchmarks import baselines
    from benchmarks.scenes import generate_scene

    t0 = time.perf_counter()
    gt = generate_scene(seed)
    gen_time = time.perf_counter() - t0
    folder = Path(work) / f"{track}_{seed}"
    info = _write_inputs(gt, folder / "inputs", track, seed)
    record: dict[str, Any] = {"track": track, "seed": seed, "objects": len(gt.objects),
                              "generation_s": round(gen_time, 3), "methods": {}}
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    try:
        res = _run_cast_sim(folder / "inputs", folder / "cast-sim", track)
        res["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
        res.update(_measure(gt, folder / "cast-sim"))
        record["methods"]["cast-sim"] = res
    except Exception as e:  # noqa: BLE001 - recorded as a failure of this method
        record["methods"]["cast-sim"] = {"error": f"{type(e).__name__}: {e}",
                                         "traceback": traceback.format_exc(limit=4)}
    record["rss_before_mb"] = rss0 / 1024.0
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
        record["methods"]["naive"] = {"timings": {"total": naive_time}, **_measure(gt, folder / "naive")}
        try:
            t = time.perf_counter()
            baselines.simulation_only(naive, folder / "naive", folder / "simulation-only")
            total = naive_time + time.perf_counter() - t
            record["methods"]["simulation-only"] = {"timings": {"total": total},
                                                    **_measure(gt, folder / "simulation-only")}
        except Exception as e:  # noqa: BLE001
            record["methods"]["simulation-only"] = {"error": f"{type(e).__name__}: {e}"}
    except Exception as e:  # noqa: BLE001
        for m in baselines.BASELINES:
            record["methods"][m] = {"error": f"{type(e).__name__}: {e}"}
    return record


def _mean(values: list[float | None]) -> float | None:
    v = [x for x in values if x is not None and np.isfinite(x)]
    return float(np.mean(v)) if v else None


def summarise(records: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """One row per (track, method): means over the scenes that ran, and the failures."""
    rows = []
    for track in dict.fromkeys(r["track"] for r in records):
        for method in METHODS:
            runs = [r["methods"].get(method, {"error": "not run"}) for r in records if r["track"] == track]
            ok = [x for x in runs if "error" not in x]
            errors = sorted({x["error"].splitlines()[0][:200] for x in runs if "error" in x})
            fid = [x["fidelity"] for x in ok]
            phy = [x["physics"] for x in ok]
            rows.append({
                "track": track, "method": method, "scenes": len(runs), "failed": len(runs) - len(ok),
                "scene_chamfer_mm": _mean([f["scene_chamfer"] * 1000 for f in fid]),
                "scene_fscore": _mean([f["scene_fscore"] for f in fid]),
                "object_fscore": _mean([f["object_fscore"] for f in fid]),
                "box_iou": _mean([f["box_iou"] for f in fid]),
                "found": _mean([f["found"] / f["objects"] for f in fid]),
                "penetration_mm": _mean([p.get("penetration", np.nan) * 1000 for p in phy]),
                "stable_mujoco": _mean([p.get("mujoco", {}).get("stable_fraction") for p in phy]),
                "stable_pybullet": _mean([p.get("pybullet", {}).get("stable_fraction") for p in phy]),
                "drift_mm": _mean([(p.get("mujoco", {}).get("mean_translation") or np.nan) * 1000 for p in phy]),
                "time_s": _mean([x["timings"]["total"] for x in ok]),
                "peak_rss_mb": _mean([x.get("peak_rss_mb") for x in ok]),
                "errors": errors,
            })
    return rows


COLUMNS = [("track", "track"), ("method", "method"), ("ok", "ok/scenes"), ("scene_chamfer_mm", "Chamfer mm"),
           ("scene_fscore", "F@1cm"), ("object_fscore", "obj F@1cm"), ("box_iou", "box IoU"),
           ("found", "found"), ("penetration_mm", "pen. mm"), ("stable_mujoco", "stable MJ"),
           ("stable_pybullet", "stable PB"), ("drift_mm", "drift mm"), ("time_s", "time s"),
           ("peak_rss_mb", "RSS MB")]


def _cell(row: dict[str, Any], key: str) -> str:
    if key == "ok":
        return f"{row['scenes'] - row['failed']}/{row['scenes']}"
    v = row[key]
    if v is None:
        return "-"
    if isinstance(v, str):
        return v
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
                               capture_output=True, text=True).stdout.strip()
        return sha.stdout.strip() + ("-dirty" if dirty else "")
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="cast-sim benchmark on generated ground-truth scenes")
    parser.add_argument("--quick", action="store_true", help="2-scene smoke run")
    parser.add_argument("--scenes", type=int, default=None, help="scenes per track (default 12, quick 2)")
    parser.add_argument("--tracks", nargs="+", default=list(TRACKS), choices=TRACKS)
    parser.add_argument("--out", type=Path, default=RESULTS, help="results folder")
    args = parser.parse_args(argv)
    os.environ.setdefault("MUJOCO_GL", "egl")
    os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])
    n = args.scenes or (2 if args.quick else 12)
    seeds = [FIRST_SEED + i for i in range(n)]
    t0 = time.perf_counter()
    records = []
    ctx = mp.get_context("spawn")
    with tempfile.TemporaryDirectory(prefix="cast-sim-bench-") as work:
        for track in args.tracks:
            for seed in seeds:
                with ctx.Pool(1, maxtasksperchild=1) as pool:
                    try:
                        rec = pool.apply(run_one, (track, seed, work))
                    except Exception as e:  # noqa: BLE001 - a crashed child is a failed scene
                        rec = {"track": track, "seed": seed,
                               "methods": {m: {"error": f"child crashed: {type(e).__name__}: {e}"} for m in METHODS}}
                records.append(rec)
                status = ", ".join(f"{m}: {'ok' if 'error' not in r else 'FAIL'}" for m, r in rec["methods"].items())
                print(f"[{time.perf_counter() - t0:6.1f} s] {track} seed {seed}: {status}", flush=True)
    rows = summarise(records)
    elapsed = time.perf_counter() - t0
    command = "make bench" + (" QUICK=1" if args.quick else "")
    result = {"command": command, "argv": argv if argv is not None else [], "scenes_per_track": n,
              "seeds": seeds, "tracks": args.tracks, "machine": _machine(), "commit": _commit(),
              "wall_s": round(elapsed, 1), "summary": rows, "records": records}
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "latest.json").write_text(json.dumps(result, indent=1, default=_json_default) + "\n")
    md = (f"Command: `{command}` ({n} scenes per track, {elapsed:.0f} s on {result['machine']['cores']} cores, "
          f"{result['machine']['cpu']}, commit {result['commit'][:12]})\n\n" + markdown(rows))
    (args.out / "latest.md").write_text(md)
    _print_table(rows)
    print(f"wrote {args.out / 'latest.json'} and latest.md in {elapsed:.0f} s")
    return 0


def _json_default(o: Any) -> Any:
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    return str(o)


def _print_table(rows: list[dict[str, Any]]) -> None:
    from rich.console import Console
    from rich.table import Table

    table = Table(title="cast-sim benchmark")
    for _, title in COLUMNS:
        table.add_column(title)
    for r in rows:
        table.add_row(*[_cell(r, k) for k, _ in COLUMNS])
    Console(width=220).print(table)
    for r in rows:
        for e in r["errors"]:
            Console().print(f"[red]{r['track']} / {r['method']}[/red]: {e}")


if __name__ == "__main__":
    raise SystemExit(main())
