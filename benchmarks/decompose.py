"""``cast-sim decompose`` against obj2mjcf (CoACD enabled, its defaults) on the same concave meshes.

    python -m benchmarks.decompose [--meshes 6] [--jobs N]

The meshes are the benchmark's own concave shapes (mugs, bowls, L-brackets: the
watertight unions of their convex pieces), written as OBJ files. In one run, each tool
decomposes all of them: :func:`cast_sim.export.decompose_files` in this process with a
cold cache of its own and ``jobs`` workers; obj2mjcf as its command line
(``--decompose --save-mjcf``, every CoACD argument at its default), which handles the
files one after the other. For each tool: wall time, hulls per mesh, and the share of
hull surface lying more than 3 mm outside the mesh (surface points sampled by area on
the hulls, signed distance to the original mesh with Open3D's raycasting scene).
obj2mjcf is a benchmark-only dependency: without it the section says so and carries on.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import trimesh

from benchmarks import shapes

CONCAVE = ("mug", "bowl", "bracket")
"""Builders of the compared meshes, cycled over."""
OUTSIDE_TOL = 0.003
"""Hull surface farther than this outside the mesh counts as not hugging it, metres."""
OBJ2MJCF_TIMEOUT_S = 1800.0
"""obj2mjcf's run is abandoned (and reported) after this long."""


def concave_meshes(count: int, folder: Path, seed: int = 0) -> list[Path]:
    """Write ``count`` seeded concave benchmark meshes as ``folder/<label>_<k>.obj``."""
    rng = np.random.default_rng(seed)
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for k in range(count):
        label = CONCAVE[k % len(CONCAVE)]
        path = folder / f"{label}_{k}.obj"
        shapes.SINGLES[label](rng).union().export(path, file_type="obj", include_normals=False)
        paths.append(path)
    return paths


def outside_share(mesh: trimesh.Trimesh, hulls: list[trimesh.Trimesh], tol: float = OUTSIDE_TOL,
                  samples: int = 20000, seed: int = 0) -> float:
    """Share of the hulls' surface (by area) lying more than ``tol`` outside ``mesh``."""
    import open3d as o3d

    areas = np.array([h.area for h in hulls])
    counts = np.maximum(1, np.round(samples * areas / areas.sum()).astype(int))
    points = np.concatenate([trimesh.sample.sample_surface(h, int(c), seed=seed + i)[0]
                             for i, (h, c) in enumerate(zip(hulls, counts, strict=True))])
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(o3d.geometry.TriangleMesh(
        o3d.utility.Vector3dVector(mesh.vertices), o3d.utility.Vector3iVector(mesh.faces))))
    signed = scene.compute_signed_distance(o3d.core.Tensor(points.astype(np.float32))).numpy()
    # Weighted by area: each hull's points stand for its area share.
    weights = np.repeat(areas / counts, counts)
    return float(weights[signed > tol].sum() / weights.sum())


def _load_parts(files: list[Path]) -> list[trimesh.Trimesh]:
    return [trimesh.load(f, force="mesh") for f in sorted(files)]


def _quality(mesh_paths: list[Path], parts_of: dict[str, list[Path]]) -> list[dict[str, Any]]:
    rows = []
    for p in mesh_paths:
        mesh = trimesh.load(p, force="mesh")
        parts = _load_parts(parts_of.get(p.stem, []))
        rows.append({"mesh": p.stem, "hulls": len(parts),
                     "outside_3mm": outside_share(mesh, parts) if parts else None})
    return rows


def _obj2mjcf() -> str | None:
    exe = Path(sys.executable).with_name("obj2mjcf")
    return str(exe) if exe.is_file() else shutil.which("obj2mjcf")


def _obj2mjcf_version() -> str | None:
    try:
        from importlib.metadata import version

        return version("obj2mjcf")
    except Exception:  # noqa: BLE001 - PackageNotFoundError and broken metadata alike
        return None


def compare_decompose(work: Path, count: int = 6, jobs: int | None = None,
                      reference: bool = True) -> dict[str, Any]:
    """Time and measure both tools on ``count`` concave meshes (see the module docstring).

    ``reference=False`` runs cast-sim only (the quick smoke run: obj2mjcf alone takes about
    two minutes on three meshes here); its entry then says why it is missing.

    Returns:
        ``{"meshes", "jobs", "tools": {name: {"seconds", "hulls", "outside_3mm", "per_mesh"}},
        "ratio"}`` (``ratio`` = cast-sim seconds / obj2mjcf seconds); when obj2mjcf is not
        installed, its entry is ``{"error": ...}`` and there is no ratio.
    """
    import open3d  # noqa: F401  - before coacd, always

    from cast_sim.export import ExportOptions, decompose_files

    jobs = jobs or os.cpu_count() or 1
    meshes = concave_meshes(count, work / "meshes")
    tools: dict[str, dict[str, Any]] = {}

    out = work / "cast-sim"
    lines: list[str] = []
    t0 = time.perf_counter()
    decompose_files(meshes, out, ExportOptions(jobs=jobs, cache_dir=work / "coacd-cache"), progress=lines.append)
    seconds = time.perf_counter() - t0
    per_mesh = _quality(meshes, {p.stem: list((out / p.stem).glob("collision_*.obj")) for p in meshes})
    for row in per_mesh:
        said = [ln for ln in lines if ln.startswith(f"{row['mesh']}:")]
        row["log"] = said[0] if said else ""
        # A finished mesh reports its part count; anything else is the hull fallback's warning.
        row["fallback"] = not (said and "part(s)" in said[0])
    tools["cast-sim"] = {"seconds": seconds, "command": f"decompose_files(jobs={jobs}, cold cache)",
                         **_totals(per_mesh), "per_mesh": per_mesh}

    exe = _obj2mjcf()
    if not reference:
        tools["obj2mjcf"] = {"error": "not run in the quick smoke run (about 2 minutes on these meshes); "
                                      "`make bench` compares"}
    elif exe is None:
        tools["obj2mjcf"] = {"error": "obj2mjcf is not installed (pip install obj2mjcf into .venv); "
                                      "its column is skipped"}
    else:
        folder = work / "obj2mjcf"
        folder.mkdir(parents=True, exist_ok=True)
        for p in meshes:
            shutil.copyfile(p, folder / p.name)
        cmd = [exe, "--obj-dir", str(folder), "--decompose", "--save-mjcf", "--overwrite"]
        t0 = time.perf_counter()
        try:
            proc = subprocess.run(cmd, capture_output=True, text=True, check=False, timeout=OBJ2MJCF_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            proc = None
        seconds = time.perf_counter() - t0
        if proc is None:
            tools["obj2mjcf"] = {"error": f"obj2mjcf did not finish in {OBJ2MJCF_TIMEOUT_S:.0f} s"}
        elif proc.returncode != 0:
            tail = (proc.stderr or proc.stdout).strip().splitlines()[-1:] or ["no output"]
            tools["obj2mjcf"] = {"error": f"obj2mjcf exited with {proc.returncode}: {tail[0][:300]}"}
        else:
            per_mesh = _quality(meshes, {p.stem: list((folder / p.stem).glob(f"{p.stem}_collision_*.obj"))
                                         for p in meshes})
            tools["obj2mjcf"] = {"seconds": seconds, "version": _obj2mjcf_version(),
                                 "command": "obj2mjcf --obj-dir DIR --decompose --save-mjcf --overwrite",
                                 **_totals(per_mesh), "per_mesh": per_mesh}
    result: dict[str, Any] = {"meshes": [p.stem for p in meshes], "jobs": jobs, "tools": tools}
    if "seconds" in tools.get("obj2mjcf", {}) and tools["obj2mjcf"]["seconds"] > 0:
        result["ratio"] = tools["cast-sim"]["seconds"] / tools["obj2mjcf"]["seconds"]
    return result


def _totals(per_mesh: list[dict[str, Any]]) -> dict[str, Any]:
    shares = [r["outside_3mm"] for r in per_mesh if r["outside_3mm"] is not None]
    return {"hulls": int(sum(r["hulls"] for r in per_mesh)),
            "fallbacks": sum(1 for r in per_mesh if r.get("fallback")),
            "outside_3mm": float(np.mean(shares)) if shares else None}


def decompose_markdown(section: dict[str, Any]) -> str:
    """The decompose comparison table in Markdown."""
    n = len(section["meshes"])
    ratio = section.get("ratio")
    lines = [f"`cast_sim.export.decompose_files` vs obj2mjcf ({n} concave meshes: {', '.join(section['meshes'])}; "
             f"cast-sim with {section['jobs']} workers, cold cache"
             + (f"; time ratio cast-sim / obj2mjcf = {ratio:.2f}" if ratio is not None else "") + "):", "",
             "| tool | seconds | hulls | hulls per mesh | hull fallbacks | hull surface > 3 mm outside |",
             "|---|---|---|---|---|---|"]
    notes = []
    for name, t in section["tools"].items():
        if "error" in t:
            lines.append(f"| {name} | - | - | - | - | - |")
            notes.append(f"- {name}: {t['error']}")
            continue
        label = f"{name} {t['version']}" if t.get("version") else name
        per = " ".join(str(r["hulls"]) for r in t["per_mesh"])
        share = "-" if t["outside_3mm"] is None else f"{100 * t['outside_3mm']:.1f} %"
        fallbacks = str(t["fallbacks"]) if "fallbacks" in t else "-"
        lines.append(f"| {label} | {t['seconds']:.1f} | {t['hulls']} | {per} | {fallbacks} | {share} |")
        notes += [f"- {name} {r['mesh']}: {r['log']}" for r in t["per_mesh"] if r.get("fallback")]
    return "\n".join(lines + (["", *notes] if notes else [])) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="cast-sim decompose vs obj2mjcf")
    parser.add_argument("--meshes", type=int, default=6)
    parser.add_argument("--jobs", type=int, default=None)
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="cast-sim-decompose-") as work:
        section = compare_decompose(Path(work), args.meshes, args.jobs)
    print(decompose_markdown(section))
    print(json.dumps({k: v for k, v in section.items()}, indent=1, default=str))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
