"""One CoACD worker process: ``python _coacd_worker.py`` < pickled job > pickled result.

Run as a plain script (not ``-m``, not multiprocessing) so that the worker imports numpy
and coacd only: neither the cast_sim package nor the parent's ``__main__``, which may import
open3d (see docs/conventions.md, Imports: open3d before coacd). A crash or a hang
here costs one object, which the parent replaces with its convex hull.

stdin: pickle of ``(vertices, faces, params)``; stdout: pickle of ``("ok", [(v, f), ...])`` or
``("error", message)``.
"""

from __future__ import annotations

import ctypes
import os
import pickle
import signal
import sys
from typing import Any

import numpy as np


def decompose(vertices: np.ndarray, faces: np.ndarray, params: dict[str, Any]) -> list[tuple[np.ndarray, np.ndarray]]:
    """Run CoACD with the cast-sim parameters; returns the raw parts."""
    import coacd

    coacd.set_log_level("error")
    parts = coacd.run_coacd(
        coacd.Mesh(np.asarray(vertices, np.float64), np.asarray(faces, np.int32)),
        threshold=params["threshold"],
        max_convex_hull=params["max_hulls"],
        preprocess_mode=params["preprocess_mode"],
        preprocess_resolution=params["preprocess_resolution"],
        resolution=params["resolution"],
        mcts_nodes=params["mcts_nodes"],
        mcts_iterations=params["mcts_iterations"],
        mcts_max_depth=params["mcts_max_depth"],
        merge=bool(params.get("coacd_merge", True)),
        decimate=False,  # cast-sim caps the vertices itself (collision.capped_hull)
        max_ch_vertex=params["max_hull_vertices"],
        seed=params["seed"],
    )
    return [(np.asarray(v, np.float64), np.asarray(f, np.int64)) for v, f in parts]


_PR_SET_PDEATHSIG = 1  # linux/prctl.h


def _die_with_parent() -> None:
    """Die at once on Ctrl-C, and when the parent dies (Linux), instead of cutting on.

    CoACD runs in C++ for seconds: Python's SIGINT handler would only act once it returns.
    """
    signal.signal(signal.SIGINT, signal.SIG_DFL)
    if sys.platform.startswith("linux"):
        try:
            ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGKILL)
        except (OSError, AttributeError):
            return
        if os.getppid() == 1:  # the parent died before the request took effect
            os._exit(1)


def main() -> None:
    _die_with_parent()
    # CoACD's C++ logger writes to fd 1: keep fd 1 for it (sent to stderr) and the result apart.
    result_fd = os.dup(1)
    os.dup2(2, 1)
    vertices, faces, params = pickle.load(sys.stdin.buffer)
    try:
        result: tuple[str, Any] = ("ok", decompose(vertices, faces, params))
    except Exception as e:  # noqa: BLE001 - any failure is reported to the parent, which falls back
        result = ("error", f"{type(e).__name__}: {e}")
    with os.fdopen(result_fd, "wb") as out:
        pickle.dump(result, out, protocol=pickle.HIGHEST_PROTOCOL)


if __name__ == "__main__":
    main()
