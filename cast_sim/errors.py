"""The one exception hierarchy of cast-sim.

Every error a user can cause derives from :class:`CastSimError`. The CLI turns
any of them into one red line and exit code 2. Messages say what was expected
and, where there is a closed set, list the valid options.
"""

from __future__ import annotations

from pathlib import Path


class CastSimError(Exception):
    """Root of every error cast-sim raises on purpose."""


class InputError(CastSimError):
    """A user input (photo, depth, intrinsics, masks, labels, options) is invalid.

    Args:
        path: The offending file, or None when the problem is an option.
        problem: What is wrong, phrased so that ``f"{path}: {problem}"`` reads well.
    """

    def __init__(self, path: str | Path | None, problem: str) -> None:
        self.path = None if path is None else Path(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}" if self.path is not None else problem)


class SceneFormatError(CastSimError):
    """A scene folder or ``scene.json`` cannot be read (missing, wrong version, malformed)."""


class ReconstructError(CastSimError):
    """Reconstruction failed (no support plane, no objects, degenerate geometry)."""


class CorrectError(CastSimError):
    """Pose correction failed or was given an invalid relation graph."""


class ExportError(CastSimError):
    """Writing a simulator format failed."""


class ValidationError(CastSimError):
    """The validator could not run (missing files, engine failure)."""


class BackendError(CastSimError):
    """An optional learned backend is missing, misconfigured or failed."""
