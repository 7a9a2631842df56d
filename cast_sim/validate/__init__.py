"""Settle an exported scene in MuJoCo, PyBullet (and Drake, an extra) and score each object's stability.

``validate(out_dir, options)`` runs the engines, writes ``report.json``, updates
``scene.json`` and optionally a Rerun recording; :func:`judge` is the one stability
judgement (the benchmark uses it too). ``view(scene_dir, web=False, port=9090)`` opens the
recording in the Rerun viewer, or with ``web`` serves it to a browser on 127.0.0.1.

Names load on first use (:mod:`cast_sim.lazy`): the options import no simulator.
"""

from cast_sim.lazy import lazy_names

_REPORT = "cast_sim.validate.report"
_RUN = "cast_sim.validate.run"
_HOME = {
    "DEFAULT_ENGINES": _REPORT,
    "ENGINES": _REPORT,
    "Contact": _REPORT,
    "EngineReport": _REPORT,
    "ObjectStability": _REPORT,
    "StabilityReport": _REPORT,
    "ValidateOptions": _REPORT,
    "judge": _REPORT,
    "render_table": _REPORT,
    "NoDisplayError": _RUN,
    "find_recording": _RUN,
    "validate": _RUN,
    "view": _RUN,
    "settle_drake": "cast_sim.validate.drake_settle",
    "settle_mujoco": "cast_sim.validate.mujoco_settle",
    "settle_pybullet": "cast_sim.validate.pybullet_settle",
}
"""Where each name is defined."""

__all__ = sorted(_HOME)

__getattr__, __dir__ = lazy_names(__name__, _HOME)
