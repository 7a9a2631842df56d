"""Timing of the pipeline on the bundled example: export cold and warm, correct, validate.

    python -m benchmarks.timing [--runs 3] [--out benchmarks/results/timing.json]

Each run is a fresh ``cast-sim`` child process (imports included, as a user sees it):

- ``export cold``: ``cast-sim export`` with an empty CoACD cache (``CAST_SIM_CACHE``);
- ``export warm``: the same with the cache the cold runs filled;
- ``correct``: the correction stage's time inside those export runs;
- ``validate``: ``cast-sim validate OUT --seconds 2`` (MuJoCo and PyBullet) on an exported folder.

Stage times come from ``scene.json`` ``timings`` (what the pipeline measured around each
stage); ``wall_s`` is the whole child process and ``cpu_s`` its user + system CPU time
(with CoACD's workers), which is less sensitive to other load on the machine than wall
time. Medians over ``--runs`` runs are printed and written with every run and the load
average, so noisy numbers can be recognised as such.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "assets" / "example"
RESULTS = ROOT / "benchmarks" / "results" / "timing.json"

TARGETS_S = {"export_cold": 15.0, "export_warm": 3.0, "correct": 2.0, "validate": 3.0}
"""The speed targets of the issues (export: six objects, cold / warm CoACD cache; correction of
six objects; validation of six objects for 2 s in both engines)."""


def example_args() -> list[str]:
    """``cast-sim export`` arguments of the bundled example (as in README.md)."""
    return [
        str(EXAMPLE / "rgb.png"), "--depth", str(EXAMPLE / "depth.png"),
        "--intrinsics", str(EXAMPLE / "intrinsics.json"), "--masks", str(EXAMPLE / "masks.png"),
        "--labels", str(EXAMPLE / "labels.json"),
    ]


def _run(args: list[str], cache: Path) -> dict[str, float]:
    """One ``cast-sim`` child process: wall and CPU seconds (raises when it fails)."""
    env = {**os.environ, "CAST_SIM_CACHE": str(cache), "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    proc = subprocess.run(
        [sys.executable, "-m", "cast_sim.cli", *args], cwd=ROOT, env=env, capture_output=True, text=True,
        check=False,
    )
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if proc.returncode != 0:
        tail = "\n".join((proc.stderr or proc.stdout).strip().splitlines()[-5:])
        raise RuntimeError(f"cast-sim {args[0]} failed (exit {proc.returncode}):\n{tail}")
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return {"wall_s": round(wall, 3), "cpu_s": round(cpu, 3)}


def _timings(out: Path) -> dict[str, float]:
    doc = json.loads((out / "scene.json").read_text())
    return {k: round(float(v), 3) for k, v in doc.get("timings", {}).items()}


def _export(out: Path, cache: Path) -> dict[str, Any]:
    run = _run(["export", *example_args(), "--out", str(out)], cache)
    doc = json.loads((out / "scene.json").read_text())
    run["timings"] = _timings(out)
    run["objects"] = len(doc["objects"])
    run["collision"] = {o["name"]: o.get("collision_method") for o in doc["objects"]}
    run["warnings"] = doc.get("warnings", [])
    return run


def _median(runs: list[dict[str, Any]], key: str) -> float | None:
    values = [r["timings"][key] if key in r.get("timings", {}) else r.get(key) for r in runs]
    values = [v for v in values if v is not None]
    return round(statistics.median(values), 3) if values else None


def measure(runs: int = 3, work: Path | None = None, say=print) -> dict[str, Any]:
    """Run the timing benchmark; returns the document written to ``timing.json``."""
    with tempfile.TemporaryDirectory(prefix="cast-sim-timing-", dir=work) as tmp:
        tmp_path = Path(tmp)
        cold, warm, validate = [], [], []
        cache = tmp_path / "cache-0"
        for i in range(runs):
            cache = tmp_path / f"cache-{i}"  # a fresh, empty CoACD cache per cold run
            cold.append(_export(tmp_path / f"cold-{i}", cache))
            say(f"export cold {i + 1}/{runs}: {cold[-1]['timings'].get('export')} s export, "
                f"{cold[-1]['wall_s']} s wall")
        for i in range(runs):
            warm.append(_export(tmp_path / f"warm-{i}", cache))
            say(f"export warm {i + 1}/{runs}: {warm[-1]['timings'].get('export')} s export, "
                f"{warm[-1]['wall_s']} s wall")
        scene_dir = tmp_path / "warm-0"
        for i in range(runs):
            run = _run(["validate", str(scene_dir), "--seconds", "2"], cache)
            run["timings"] = _timings(scene_dir)
            validate.append(run)
            say(f"validate {i + 1}/{runs}: {run['timings'].get('validate')} s, {run['wall_s']} s wall")

    exports = cold + warm
    medians = {
        "export_cold": _median(cold, "export"),
        "export_warm": _median(warm, "export"),
        "correct": _median(exports, "correct"),
        "validate": _median(validate, "validate"),
        "reconstruct": _median(exports, "reconstruct"),
        "export_cold_process_wall": _median(cold, "wall_s"),
        "export_cold_process_cpu": _median(cold, "cpu_s"),
        "export_warm_process_wall": _median(warm, "wall_s"),
        "export_warm_process_cpu": _median(warm, "cpu_s"),
        "validate_process_wall": _median(validate, "wall_s"),
    }
    return {
        "scene": "assets/example (bundled, six objects)",
        "runs": runs,
        "cpu_count": os.cpu_count(),
        "load_average": [round(x, 2) for x in os.getloadavg()],
        "medians_s": medians,
        "targets_s": TARGETS_S,
        "meets_targets": {k: (medians[k] is not None and medians[k] < t) for k, t in TARGETS_S.items()},
        "export_cold": cold,
        "export_warm": warm,
        "validate": validate,
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=3, help="runs of each measurement (median reported)")
    parser.add_argument("--out", type=Path, default=RESULTS, help="where to write the JSON results")
    args = parser.parse_args(argv)
    if args.runs < 1:
        parser.error("--runs must be at least 1")
    result = measure(args.runs, say=lambda m: print(m, flush=True))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"\nmedians over {args.runs} run(s), load average {result['load_average']}:")
    for key, value in result["medians_s"].items():
        target = TARGETS_S.get(key)
        mark = "" if target is None else f"  (target < {target:g} s: {'ok' if value is not None and value < target else 'MISSED'})"
        print(f"  {key:26s} {value if value is not None else '-':>8} s{mark}")
    print(f"written to {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
