"""Shared test setup: headless rendering, a private CoACD cache, seeded randomness."""

from __future__ import annotations

import os
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

import numpy as np  # noqa: E402
import open3d  # noqa: E402,F401  - must be imported before coacd (std::bad_cast otherwise)
import pytest  # noqa: E402

# One CoACD cache for the test runs of this checkout (repeated decompositions hit, across
# runs too), never the user's ~/.cache/cast-sim. A fresh clone starts cold.
os.environ.setdefault(
    "CAST_SIM_CACHE", str(Path(__file__).resolve().parents[1] / ".cache" / "cast-sim-tests")
)


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(0)


EXAMPLE = Path(__file__).resolve().parents[1] / "assets" / "example"


def example_args() -> list[str]:
    """CLI arguments of the bundled example: photo, depth, intrinsics, masks, labels."""
    return [
        str(EXAMPLE / "rgb.png"), "--depth", str(EXAMPLE / "depth.png"),
        "--intrinsics", str(EXAMPLE / "intrinsics.json"), "--masks", str(EXAMPLE / "masks.png"),
        "--labels", str(EXAMPLE / "labels.json"),
    ]


@pytest.fixture(scope="session")
def exported_example(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The bundled example exported once per session through the real CLI (read-only: copy
    it before changing it)."""
    from typer.testing import CliRunner

    from cast_sim.cli import app

    out = tmp_path_factory.mktemp("example") / "example"
    # An absolute --rerun path inside --out: the recording must survive the folder's rename.
    r = CliRunner().invoke(app, ["export", *example_args(), "--out", str(out), "--seconds", "1",
                                 "--rerun", str(out / "settle.rrd")])
    assert r.exit_code == 0, r.output
    return out
