"""Batch throughput: the same small generated scenes through the local pool and local Ray.

    python -m benchmarks.throughput [--scenes 4] [--jobs N]

The scenes are written as a batch folder (``NAME_rgb.png``, ``NAME_depth.png``,
``NAME_masks.png``, ``NAME_intrinsics.json``, ``NAME_labels.json``) and converted
with :func:`cast_sim.batch.run_batch` with its defaults (validation included), once
through the local process pool, once more on the same output root (the resumed run:
every scene has its completion marker), and once through a private local Ray
instance (its start-up is part of its time). Each engine gets a cold CoACD cache of
its own, so neither profits from the other's decompositions.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import tempfile
from pathlib import Path
from typing import Any

from benchmarks.scenes import SceneOptions, generate_scene, write_scene

SMALL = SceneOptions(min_objects=3, max_objects=4)
"""The throughput scenes: 3 or 4 objects at the benchmark's usual resolution."""

_SIBLINGS = {"rgb.png": "rgb.png", "depth.png": "depth.png", "masks.png": "masks.png",
             "intrinsics.json": "intrinsics.json", "labels.json": "labels.json"}


def write_batch_folder(seeds: list[int], folder: Path, options: SceneOptions = SMALL) -> Path:
    """Generate ``seeds`` and write them as one batch folder of ``scene_<seed>_*`` files."""
    folder.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="cast-sim-tp-") as tmp:
        for seed in seeds:
            src = write_scene(generate_scene(seed, options), Path(tmp) / str(seed))
            for name, suffix in _SIBLINGS.items():
                shutil.copyfile(src / name, folder / f"scene_{seed}_{suffix}")
    return folder


def batch_entry(result: Any, engine: str, run: str) -> dict[str, Any]:
    """One row of the throughput table from a :class:`cast_sim.batch.BatchResult`."""
    done = result.count("done")
    return {
        "engine": engine, "run": run, "scenes": len(result.rows), "done": done,
        "skipped": result.count("skipped"), "failed": result.failures,
        "seconds": float(result.seconds),
        "scenes_per_minute": float(result.scenes_per_minute) if done else None,
        "errors": sorted({r["error"] for r in result.rows if r.get("error")}),
    }


def throughput(seeds: list[int], work: Path, jobs: int | None = None) -> dict[str, Any]:
    """Convert the scenes of ``seeds`` with the local pool (then resumed) and with local Ray.

    Args:
        seeds: Scene seeds (their scenes are generated with :data:`SMALL`).
        work: Scratch folder (inputs, output roots, caches).
        jobs: Scenes at once in both engines (None = one per core).

    Returns:
        ``{"scenes", "jobs", "rows": [...]}``; a row per (engine, run) as :func:`batch_entry`,
        or ``{"engine", "run", "error"}`` when that engine could not run at all.
    """
    from cast_sim.batch import BatchOptions, discover_inputs, run_batch
    from cast_sim.export import ExportOptions

    jobs = jobs or os.cpu_count() or 1
    folder = write_batch_folder(seeds, work / "inputs")
    items = discover_inputs(folder)
    rows: list[dict[str, Any]] = []

    def opts(name: str, **kw: Any) -> BatchOptions:
        return BatchOptions(jobs=jobs, export_options=ExportOptions(cache_dir=work / f"cache-{name}"), **kw)

    pool = opts("pool")
    rows.append(batch_entry(run_batch(items, work / "out-pool", pool), "local pool", "cold"))
    rows.append(batch_entry(run_batch(items, work / "out-pool", pool), "local pool", "resumed"))
    try:
        import ray  # noqa: F401
    except ImportError:
        rows.append({"engine": "local Ray", "run": "cold", "error": "ray is not installed (pip install ray)"})
    else:
        try:
            rows.append(batch_entry(run_batch(items, work / "out-ray", opts("ray", ray="local")), "local Ray", "cold"))
        except Exception as e:  # noqa: BLE001 - a Ray start-up failure is a result of the benchmark
            rows.append({"engine": "local Ray", "run": "cold", "error": f"{type(e).__name__}: {e}"})
    return {"scenes": len(items), "jobs": jobs, "scene_options": {"min_objects": SMALL.min_objects,
                                                                 "max_objects": SMALL.max_objects},
            "rows": rows}


def _seconds(s: float) -> str:
    return f"{s:.2f}" if s < 10 else f"{s:.1f}"


def throughput_markdown(section: dict[str, Any]) -> str:
    """The throughput table in Markdown."""
    title = (f"Batch throughput ({section['scenes']} small scenes, {section['jobs']} at once, "
             "`cast_sim.batch.run_batch` defaults with validation):")
    lines = [title, "",
             "| engine | run | done/scenes | skipped | failed | seconds | scenes/min |", "|---|---|---|---|---|---|---|"]
    errors = []
    for r in section["rows"]:
        if "error" in r and "seconds" not in r:
            lines.append(f"| {r['engine']} | {r['run']} | - | - | - | - | - |")
            errors.append(f"- {r['engine']}: {r['error']}")
            continue
        spm = "-" if r["scenes_per_minute"] is None else f"{r['scenes_per_minute']:.2f}"
        lines.append(f"| {r['engine']} | {r['run']} | {r['done']}/{r['scenes']} | {r['skipped']} | "
                     f"{r['failed']} | {_seconds(r['seconds'])} | {spm} |")
        errors += [f"- {r['engine']} ({r['run']}): {e}" for e in r["errors"]]
    return "\n".join(lines + (["", "Failures:", *errors] if errors else [])) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="batch throughput: local pool vs local Ray")
    parser.add_argument("--scenes", type=int, default=4)
    parser.add_argument("--jobs", type=int, default=None)
    args = parser.parse_args(argv)
    os.environ.setdefault("MUJOCO_GL", "egl")
    with tempfile.TemporaryDirectory(prefix="cast-sim-throughput-") as work:
        section = throughput([1500 + i for i in range(args.scenes)], Path(work), args.jobs)
    print(throughput_markdown(section))
    print(json.dumps(section, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
