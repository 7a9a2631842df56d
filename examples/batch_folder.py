"""Convert a folder of photos with the local process pool and print the summary.

    python examples/batch_folder.py                 # builds a tiny folder from assets/example
    python examples/batch_folder.py frames/ --out scenes/ --jobs 2

A folder holds ``NAME.png`` (or ``NAME_rgb.png``) with optional ``NAME_depth.png``,
``NAME_masks.png``, ``NAME_intrinsics.json``, ``NAME_labels.json``. Run it twice: the second run
skips every finished scene. Pass ``--ray local`` to use Ray instead of the process pool.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from PIL import Image
from rich.console import Console

from cast_sim.batch import (
    BatchOptions,
    RichBatchProgress,
    discover_inputs,
    render_summary,
    run_batch,
)

EXAMPLE = Path(__file__).resolve().parents[1] / "assets" / "example"


def tiny_folder(folder: Path) -> Path:
    """Three half-size single-object views of the bundled example scene, one input each."""
    folder.mkdir(parents=True, exist_ok=True)
    k = json.loads((EXAMPLE / "intrinsics.json").read_text())
    labels = json.loads((EXAMPLE / "labels.json").read_text())
    rgb = Image.open(EXAMPLE / "rgb.png").convert("RGB")
    rgb = rgb.resize((rgb.width // 2, rgb.height // 2), Image.BILINEAR)
    depth = np.array(Image.open(EXAMPLE / "depth.png"))[::2, ::2]
    masks = np.array(Image.open(EXAMPLE / "masks.png"))[::2, ::2]
    for mask_id in (1, 2, 6):
        name = f"{labels[str(mask_id)]}_{mask_id}"
        rgb.save(folder / f"{name}_rgb.png")
        Image.fromarray(depth).save(folder / f"{name}_depth.png")
        Image.fromarray(np.where(masks == mask_id, masks, 0).astype(masks.dtype)).save(
            folder / f"{name}_masks.png"
        )
        half = {key: k[key] / 2 for key in ("fx", "fy", "cx", "cy")}
        (folder / f"{name}_intrinsics.json").write_text(
            json.dumps({**half, "width": rgb.width, "height": rgb.height})
        )
        (folder / f"{name}_labels.json").write_text(json.dumps({str(mask_id): labels[str(mask_id)]}))
    return folder


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("input", nargs="?", type=Path, help="Folder or .csv/.jsonl manifest.")
    parser.add_argument("--out", type=Path, default=Path("batch_out"), help="Output root.")
    parser.add_argument("--jobs", type=int, default=0, help="Scenes at once (0 = cores).")
    parser.add_argument("--ray", default=None, help="local, auto or a cluster address.")
    parser.add_argument("--force", action="store_true", help="Redo finished scenes.")
    args = parser.parse_args()

    source = args.input or tiny_folder(args.out / "_inputs")
    items = discover_inputs(source)
    options = BatchOptions(jobs=args.jobs, ray=args.ray, force=args.force)
    console = Console()
    with RichBatchProgress(len(items), console=console) as bar:
        result = run_batch(items, args.out, options, progress=bar)
    console.print(render_summary(result))
    console.print(f"summary: {args.out / 'summary.csv'}, {args.out / 'summary.json'}")


if __name__ == "__main__":  # required: the pool's 'spawn' workers re-import this file
    main()
