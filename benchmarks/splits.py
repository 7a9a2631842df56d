"""The benchmark's two splits: where the method is tuned, and where it is reported.

The ``tuning`` split is the seed stream and camera distribution the benchmark always had;
the ``test`` split draws its scenes from a disjoint seed stream and through a different
camera (larger image, wider field of view, other elevations and distances, an off-centre
principal point). A method tuned on ``tuning`` that holds on ``test`` generalises; the
README reports ``test`` and the tuning/test difference per metric.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from benchmarks.scenes import SceneOptions

# ------------------------------------------------------------------------- tuned constants

TUNING_FIRST_SEED = 1000
"""First seed of the tuning stream (disjoint from the example's search, 0, 1, ...)."""
TEST_FIRST_SEED = 7_000_000
"""First seed of the test stream: far past any tuning or throughput seed the harness draws."""
HARD_PROBABILITY = 0.4
"""Chance that a placement unit of a split's scene is a hard case (``shapes.HARD_UNITS``): with
3 to 7 objects, most scenes hold one or two, and every failure class shows in a dozen scenes."""
TUNING_OPTIONS = SceneOptions(hard_probability=HARD_PROBABILITY)
"""The tuning scenes: the generator's own camera."""
TEST_OPTIONS = SceneOptions(hard_probability=HARD_PROBABILITY, width=720, height=540, fovy_deg=55.0,
                            elevation_deg=(30.0, 70.0), distance_scale=(0.95, 1.25), principal_offset=0.03)
"""The test scenes: the same units seen through a camera whose every knob differs from the tuning one."""


@dataclass(frozen=True)
class Split:
    """A stream of benchmark scenes."""

    name: str
    """``tuning`` or ``test``."""
    first_seed: int
    """Scene ``i`` of the split is generated from ``first_seed + i``."""
    options: SceneOptions
    """How its scenes are generated (the camera distribution above all)."""

    def seeds(self, count: int) -> list[int]:
        """The first ``count`` seeds of the split."""
        return [self.first_seed + i for i in range(count)]

    def camera(self) -> dict[str, Any]:
        """The camera distribution, as ``latest.json`` records it."""
        o = self.options
        return {"width": o.width, "height": o.height, "fovy_deg": o.fovy_deg,
                "elevation_deg": list(o.elevation_deg), "distance_scale": list(o.distance_scale),
                "principal_offset": o.principal_offset}

    def describe(self) -> str:
        """One line for the Markdown report."""
        c = self.camera()
        text = (f"{c['width']}x{c['height']}, fovy {c['fovy_deg']:g} deg, elevation "
                f"{c['elevation_deg'][0]:g}-{c['elevation_deg'][1]:g} deg, distance x{c['distance_scale'][0]:g}-"
                f"{c['distance_scale'][1]:g}")
        if c["principal_offset"]:
            text += f", principal point within {100 * c['principal_offset']:g} % of the centre"
        return text


SPLITS: dict[str, Split] = {
    "tuning": Split("tuning", TUNING_FIRST_SEED, TUNING_OPTIONS),
    "test": Split("test", TEST_FIRST_SEED, TEST_OPTIONS),
}
"""The splits, by name; ``test`` is the one the README reports."""

REPORTED = "test"
"""The split whose table the README shows first."""
