"""Options of a batch run (the per-scene options are passed through to ``export_photo``)."""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import asdict, dataclass, is_dataclass, replace
from typing import Any

from cast_sim import checks
from cast_sim.checks import OptionError


@dataclass(frozen=True)
class BatchOptions:
    """Options of a batch run (the per-scene options are passed through to ``export_photo``)."""

    jobs: int = 0
    """Scenes converted at once: local pool workers, or the CPUs of a ``local`` Ray instance
    (0 = cores // ``cpus_per_task``)."""
    ray: str | None = None
    """None: local process pool. ``"local"``: start a private Ray instance (shut down after);
    ``"auto"`` or an address (``ray://host:10001``, ``host:6379``): join a running cluster."""
    force: bool = False
    """Convert every input again, even those with a valid completion marker."""
    cpus_per_task: int = 1
    """CPUs one scene may use: declared to Ray as the task's ``num_cpus`` and used as the CoACD
    worker count of each scene (``export_options.jobs`` is replaced by it)."""
    max_retries: int = 2
    """Times a scene is retried when its worker process dies (not when the input is bad)."""
    depth_scale: float = 0.001
    """Metres per unit of PNG depth maps."""
    fov: float | None = None
    """Horizontal field of view (degrees) for inputs without an intrinsics file."""
    formats: tuple[str, ...] | None = None
    """Formats to write (None = all)."""
    correct: bool = True
    """Run the physics-aware pose correction."""
    validate: bool = True
    """Settle every scene in the simulators."""
    reconstruct_options: Any = None
    """``ReconstructOptions`` for every scene (None = defaults)."""
    correct_options: Any = None
    """``CorrectOptions`` for every scene (None = defaults)."""
    export_options: Any = None
    """``ExportOptions`` for every scene (None = defaults; ``jobs`` is set from ``cpus_per_task``)."""
    validate_options: Any = None
    """``ValidateOptions`` for every scene (None = defaults)."""
    max_pixels: int | None = None
    """Largest photo, depth map or mask accepted, pixels (None: the loader's default)."""
    overwrite: bool = False
    """Replace a scene folder under the root that cast-sim did not make (a protected folder,
    such as one holding an input, never)."""

    def __post_init__(self) -> None:
        from cast_sim.reconstruct.inputs import FOV_MAX_DEG, FOV_MIN_DEG

        owner = "BatchOptions"
        checks.integer(owner, "jobs", self.jobs, 0, note="0 = all cores")
        checks.integer(owner, "cpus_per_task", self.cpus_per_task, 1)
        checks.integer(owner, "max_retries", self.max_retries, 0)
        if self.ray is not None:
            checks.text(owner, "ray", self.ray, "'local', 'auto' or a cluster address", blank=False)
        for name in ("force", "correct", "validate", "overwrite"):
            checks.boolean(owner, name, getattr(self, name))
        checks.number(owner, "depth_scale", self.depth_scale, 0, lo_open=True, note="metres per unit")
        if self.fov is not None:
            checks.number(owner, "fov", self.fov, FOV_MIN_DEG, FOV_MAX_DEG, lo_open=True,
                          hi_open=True, note="degrees")
        if self.formats is not None and (not isinstance(self.formats, tuple) or not self.formats
                                         or not all(isinstance(f, str) for f in self.formats)):
            raise OptionError(owner, "formats", self.formats,
                              "None (all) or a non-empty tuple of format names")
        if self.max_pixels is not None:
            checks.integer(owner, "max_pixels", self.max_pixels, 1, note="pixels")

    def resolved_jobs(self) -> int:
        """Scenes at once: ``jobs``, or the cores divided by ``cpus_per_task``."""
        if self.jobs > 0:
            return self.jobs
        return max(1, (os.cpu_count() or 1) // self.cpus_per_task)

    def scene_export_options(self) -> Any:
        """The ``ExportOptions`` each scene runs with (CoACD limited to ``cpus_per_task``)."""
        from cast_sim.export import ExportOptions

        # Each scene runs beside others: CoACD's own pool must not claim every core.
        return replace(self.export_options or ExportOptions(), jobs=self.cpus_per_task)

    def options_hash(self) -> str:
        """SHA-256 of everything that changes a scene's output (not how the batch is run)."""
        export = asdict(self.scene_export_options())
        export.pop("jobs", None)
        key = {
            "depth_scale": self.depth_scale,
            "fov": self.fov,
            "formats": list(self.formats) if self.formats else None,
            "correct": self.correct,
            "validate": self.validate,
            "reconstruct": _plain(self.reconstruct_options),
            "correct_options": _plain(self.correct_options),
            "export": export,
            "validate_options": _plain(self.validate_options),
        }
        blob = json.dumps(key, sort_keys=True, default=str)
        return hashlib.sha256(blob.encode()).hexdigest()


def _plain(obj: Any) -> Any:
    return asdict(obj) if is_dataclass(obj) and not isinstance(obj, type) else obj
