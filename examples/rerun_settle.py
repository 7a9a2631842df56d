"""Validate an exported scene in both engines and record the settle runs to Rerun.

    python examples/rerun_settle.py SCENE_DIR [settle.rrd]

Open the recording with `cast-sim view SCENE_DIR` (or `rerun SCENE_DIR/settle.rrd`).
"""

from __future__ import annotations

import sys
from pathlib import Path

from rich.console import Console

from cast_sim.validate import ValidateOptions, render_table, validate


def main(scene_dir: Path, rrd: Path) -> int:
    report = validate(scene_dir, ValidateOptions(seconds=1.0, rerun=rrd))
    Console().print(render_table(report))
    path = rrd if rrd.is_absolute() or rrd.parent != Path(".") else scene_dir / rrd
    print(f"recording: {path} ({path.stat().st_size} bytes)")
    print("all objects stable" if report.all_stable else "some objects moved: see the table")
    return 0


if __name__ == "__main__":
    if len(sys.argv) < 2:
        sys.exit("usage: python examples/rerun_settle.py SCENE_DIR [settle.rrd]")
    sys.exit(main(Path(sys.argv[1]), Path(sys.argv[2]) if len(sys.argv) > 2 else Path("settle.rrd")))
