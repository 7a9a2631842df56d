"""``preview.png``: photo | reconstruction from the ``input`` camera | settled scene.

Rendered offscreen with MuJoCo from the written ``scene.xml``: EGL in this process, else
OSMesa in a child process (MuJoCo picks its GL backend once, at import); when neither
works the preview is skipped with a warning.
"""

from __future__ import annotations

import logging
import os
import pickle
import subprocess
import sys
from collections.abc import Sequence
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")  # headless default; only effective before mujoco loads

import numpy as np  # noqa: E402

from cast_sim.export.mjcf import MJCF_FILE, quat_wxyz  # noqa: E402
from cast_sim.scene import Scene  # noqa: E402

log = logging.getLogger(__name__)

PREVIEW_FILE = "preview.png"
_PANEL_WIDTH = 480


def render_views(xml_path: Path, qpos_sets: Sequence[np.ndarray], width: int, height: int) -> list[np.ndarray]:
    """Render the model at each qpos from the ``input`` camera (raises when GL is unavailable)."""
    import mujoco

    model = mujoco.MjModel.from_xml_path(str(xml_path))
    model.vis.global_.offwidth = max(model.vis.global_.offwidth, width)
    model.vis.global_.offheight = max(model.vis.global_.offheight, height)
    data = mujoco.MjData(model)
    images = []
    with mujoco.Renderer(model, height, width) as renderer:
        for qpos in qpos_sets:
            data.qpos[:] = qpos
            mujoco.mj_forward(model, data)
            renderer.update_scene(data, camera="input")
            images.append(renderer.render().copy())
    return images


def _render_in_child(xml_path: Path, qpos_sets: Sequence[np.ndarray], width: int, height: int) -> list[np.ndarray]:
    env = {**os.environ, "MUJOCO_GL": "osmesa", "PYOPENGL_PLATFORM": "osmesa"}
    code = (
        "import pickle, sys; from cast_sim.export.preview import render_views; "
        "a = pickle.load(sys.stdin.buffer); sys.stdout.buffer.write(pickle.dumps(render_views(*a)))"
    )
    job = pickle.dumps((xml_path, list(qpos_sets), width, height))
    proc = subprocess.run([sys.executable, "-c", code], input=job, capture_output=True, env=env, timeout=120)
    if proc.returncode != 0:
        raise RuntimeError(proc.stderr.decode(errors="replace").strip().splitlines()[-1:] or "osmesa failed")
    return pickle.loads(proc.stdout)


def _qpos(scene: Scene, poses: dict[str, np.ndarray]) -> np.ndarray:
    q: list[float] = []
    for o in scene.objects:
        t = np.asarray(poses.get(o.name, o.world_from_object), float)
        q += [*t[:3, 3].tolist(), *quat_wxyz(t[:3, :3])]
    return np.asarray(q)


def write_preview(
    out_dir: Path, scene: Scene, settled_world_from_object: dict[str, np.ndarray] | None = None
) -> Path | None:
    """Write ``out_dir/preview.png`` side by side: photo, reconstruction, settled (when given).

    Args:
        out_dir: An exported scene folder (with ``scene.xml``).
        scene: The exported scene (object order = the MJCF's joint order).
        settled_world_from_object: Object name -> pose after settling; adds a third panel.

    Returns:
        The preview's path, or None (with a logged warning) when it could not be rendered.
    """
    from PIL import Image

    out_dir = Path(out_dir)
    xml = out_dir / MJCF_FILE
    if not xml.is_file():
        log.warning("preview skipped: %s is missing (export the mjcf format)", xml)
        return None
    cam = scene.camera
    width = min(_PANEL_WIDTH, cam.width)
    height = max(1, int(round(cam.height * width / cam.width)))  # same aspect keeps fovy exact
    qpos_sets = [_qpos(scene, {})]
    if settled_world_from_object is not None:
        qpos_sets.append(_qpos(scene, settled_world_from_object))
    try:
        renders = render_views(xml, qpos_sets, width, height)
    except Exception as egl_error:  # noqa: BLE001 - no GL here: try OSMesa in a clean process
        try:
            renders = _render_in_child(xml, qpos_sets, width, height)
        except Exception as osmesa_error:  # noqa: BLE001
            log.warning(
                "preview skipped: MuJoCo offscreen rendering failed with EGL (%s) and OSMesa (%s)",
                egl_error, osmesa_error,
            )
            return None
    panels = []
    if scene.photo is not None:
        photo = Image.fromarray(np.asarray(scene.photo, np.uint8)[..., :3]).resize((width, height))
        panels.append(np.asarray(photo))
    panels += renders
    gap = np.full((height, 4, 3), 255, np.uint8)
    row = [panels[0]]
    for p in panels[1:]:
        row += [gap, p]
    path = out_dir / PREVIEW_FILE
    Image.fromarray(np.hstack(row)).save(path)
    return path
