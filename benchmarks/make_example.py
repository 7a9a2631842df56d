"""Write the bundled example ``assets/example/``: an RGB-D photo of a tabletop with masks.

The scene is the first benchmark scene (seeds counted up from 0) with six objects,
a mug standing on a plate and a second concave object (bowl or another mug), so it
exercises stacking and concavity. Run ``python -m benchmarks.make_example``; the
output is the same every time.
"""

from __future__ import annotations

import argparse
import shutil
from pathlib import Path

from benchmarks.scenes import GTScene, SceneOptions, generate_scene, write_scene

EXAMPLE_DIR = Path(__file__).resolve().parent.parent / "assets" / "example"


def _suits(scene: GTScene) -> bool:
    labels = {o.name: o.label for o in scene.objects}
    mug_on_plate = any(labels[r["parent"]] == "plate" and labels[r["child"]] == "mug"
                       for r in scene.relations if r["kind"] == "support")
    concave = sum(o.label in ("mug", "bowl") for o in scene.objects) >= 2
    distinct = len(set(labels.values())) >= 5
    return len(scene.objects) == 6 and mug_on_plate and concave and distinct


def find_example(max_seed: int = 500) -> GTScene:
    """The first scene (by seed) that suits the example."""
    # The bundled example predates touching clutter; this keeps it reproducible.
    opts = SceneOptions(min_objects=6, max_objects=6, touch_probability=0.0)
    for seed in range(max_seed):
        scene = generate_scene(seed, opts)
        if _suits(scene):
            return scene
    raise RuntimeError(f"no seed below {max_seed} gives six objects with a mug on a plate and a bowl")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=EXAMPLE_DIR, help="folder to write (replaced)")
    args = parser.parse_args()
    scene = find_example()
    if args.out.exists():
        shutil.rmtree(args.out)
    write_scene(scene, args.out, pieces=True)
    size = sum(f.stat().st_size for f in args.out.rglob("*") if f.is_file())
    names = ", ".join(o.name for o in scene.objects)
    print(f"wrote {args.out} (seed {scene.seed}, {names}; {size / 1e6:.2f} MB)")


if __name__ == "__main__":
    main()
