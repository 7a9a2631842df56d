"""cast-sim: one photo of a real scene to a simulation-ready robotics scene.

The top-level API is small; each name loads its module on first use, so ``import cast_sim``
stays cheap (no torch, open3d or simulator):

- :func:`export_photo`: photo (+ depth, + masks) to an exported, validated scene folder.
- :func:`reconstruct_photo`: photo to a reconstructed :class:`Scene` (nothing written).
- :func:`export_scene`: a :class:`Scene` to a scene folder (correct, export, validate).
- :func:`load` / :func:`save`: a scene folder to a :class:`Scene` and back.
- :func:`load_pybullet`: every object of an exported scene into a PyBullet client.
- The options of the stages: :class:`ReconstructOptions`, :class:`CorrectOptions`,
  :class:`ExportOptions` (with :class:`CoacdOptions`), :class:`ValidateOptions`,
  :class:`BatchOptions`; and :class:`CastSimError`, the root of every error cast-sim raises
  on purpose.

The stages themselves are in their packages (:func:`cast_sim.correct.correct`,
:func:`cast_sim.export.export`, :func:`cast_sim.validate.validate`); ``docs/architecture.md``
shows how they fit together.
"""

from __future__ import annotations

from cast_sim.lazy import lazy_names

__version__ = "0.1.0"

_HOME = {
    "export_photo": "cast_sim.api",
    "export_scene": "cast_sim.api",
    "reconstruct_photo": "cast_sim.api",
    "Scene": "cast_sim.scene",
    "SceneObject": "cast_sim.scene",
    "load": "cast_sim.scene",
    "save": "cast_sim.scene",
    "load_pybullet": "cast_sim.loaders",
    "ReconstructOptions": "cast_sim.reconstruct.options",
    "CorrectOptions": "cast_sim.correct.options",
    "ExportOptions": "cast_sim.export.options",
    "CoacdOptions": "cast_sim.export.options",
    "ValidateOptions": "cast_sim.validate.report",
    "BatchOptions": "cast_sim.batch.options",
    "CastSimError": "cast_sim.errors",
}
"""Where each top-level name is defined."""

__all__ = [
    "BatchOptions",
    "CastSimError",
    "CoacdOptions",
    "CorrectOptions",
    "ExportOptions",
    "ReconstructOptions",
    "Scene",
    "SceneObject",
    "ValidateOptions",
    "__version__",
    "export_photo",
    "export_scene",
    "load",
    "load_pybullet",
    "reconstruct_photo",
    "save",
]


__getattr__, __dir__ = lazy_names(__name__, _HOME)
