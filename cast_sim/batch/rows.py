"""The batch summary's row layout and the result of a run (no heavy imports).

:mod:`cast_sim.batch.run` fills the rows and :mod:`cast_sim.batch.summary` writes them; both
import the layout from here.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

STAGES = ("reconstruct", "correct", "export", "settle_loop", "validate")
"""The stages whose wall time a row records (``seconds_<stage>``)."""
ENGINES = ("mujoco", "pybullet")
"""The engines whose stable fraction a row records (``stable_<engine>``)."""
STATUSES = ("done", "skipped", "failed")
"""What can become of one input."""

Row = dict[str, Any]
BatchProgress = Callable[[Row, int, int], None]
"""Called in the driver after each input with (its row, inputs finished, inputs in total)."""


@dataclass(frozen=True)
class BatchResult:
    """What a batch run did."""

    rows: list[Row]
    """One dict per input, in input order: ``name, status, objects, stable_mujoco,
    stable_pybullet, seconds_<stage>..., seconds, error`` (see :func:`empty_row`)."""
    seconds: float
    """Wall time of the run."""
    scenes_per_minute: float
    """Scenes converted (status ``done``) per minute of wall time."""
    failures: int
    """Inputs that failed."""
    out_root: Path = field(default=Path("."))
    """The output root holding the scene folders and the summary."""

    def count(self, status: str) -> int:
        """Inputs with this status (``done``, ``skipped`` or ``failed``)."""
        return sum(1 for r in self.rows if r["status"] == status)


def empty_row(name: str) -> Row:
    """The row layout of the summary, with nothing filled in."""
    row: Row = {"name": name, "status": "failed", "objects": None}
    row.update({f"stable_{e}": None for e in ENGINES})
    row.update({f"seconds_{s}": None for s in STAGES})
    row.update({"seconds": None, "warnings": None, "error": ""})
    return row
