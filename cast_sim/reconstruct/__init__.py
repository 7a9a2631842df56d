"""Reconstruction: photo (+ depth, + masks) -> a Scene of watertight meshes with poses.

The stage is ``reconstruct(inputs, options) -> Scene``. With a depth map it fits
the support plane, fixes the world frame (z up, plane at z = 0), segments what
stands on the plane when no masks are given, and completes each object's shape.
Without depth, the photo-only estimator produces intrinsics, masks and a
synthetic depth map first, and the same RGB-D path runs on them.

Names load on first use (:mod:`cast_sim.lazy`): the options (:mod:`cast_sim.reconstruct.options`)
import nothing heavy.
"""

from cast_sim.lazy import lazy_names

_STAGE = "cast_sim.reconstruct.stage"
_HOME = {
    "Inputs": "cast_sim.reconstruct.inputs",
    "load_inputs": "cast_sim.reconstruct.inputs",
    "ReconstructOptions": "cast_sim.reconstruct.options",
    "ObjectDraft": _STAGE,
    "Observation": _STAGE,
    "WorldFrame": _STAGE,
    "reconstruct": _STAGE,
}
"""Where each name is defined."""

__all__ = sorted(_HOME)

__getattr__, __dir__ = lazy_names(__name__, _HOME)
