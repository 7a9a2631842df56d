"""The validation stage: settle an exported folder in each engine, write the reports.

Also ``cast-sim view``: open the folder's Rerun recording.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

from cast_sim.errors import ValidationError
from cast_sim.scene import Scene, load, save
from cast_sim.validate.motion import PoseCallback
from cast_sim.validate.mujoco_settle import settle_mujoco
from cast_sim.validate.pybullet_settle import settle_pybullet
from cast_sim.validate.report import (
    DEFAULT_OPTIONS,
    ENGINES,
    EngineReport,
    StabilityReport,
    ValidateOptions,
)

log = logging.getLogger(__name__)

REPORT_FILE = "report.json"
RECORDING_FILE = "settle.rrd"
PREVIEW_FILE = "preview.png"

_SETTLE = {"mujoco": settle_mujoco, "pybullet": settle_pybullet}


def _recording_path(scene_dir: Path, rerun: Path) -> Path:
    rerun = Path(rerun)
    # A bare file name belongs inside the scene folder; anything with a folder is taken as given.
    return scene_dir / rerun if rerun.parent == Path(".") and not rerun.is_absolute() else rerun


def validate(
    scene_dir: str | Path,
    options: ValidateOptions = DEFAULT_OPTIONS,
    progress: Callable[[str], None] | None = None,
) -> StabilityReport:
    """Settle an exported scene folder in each engine and score every object's stability.

    Loads ``scene.json`` and runs :func:`validate_scene` on it (see there for what is
    written).

    Raises:
        ValidationError: An unknown engine, a missing file, or an engine that cannot load
            the scene.
        SceneFormatError: ``scene.json`` cannot be read.
    """
    report, _ = validate_scene(scene_dir, load(Path(scene_dir)), options, progress)
    return report


def validate_scene(
    scene_dir: str | Path,
    scene: Scene,
    options: ValidateOptions = DEFAULT_OPTIONS,
    progress: Callable[[str], None] | None = None,
    *,
    make_preview: bool = False,
) -> tuple[StabilityReport, Scene]:
    """:func:`validate` on a scene already in memory (the one exported to ``scene_dir``).

    The export pipeline uses it to skip re-reading the folder it has just written, and to
    render ``preview.png`` once, here, with the settled panel (``make_preview``).

    Writes ``report.json``, updates ``scene.json`` (``validation`` and
    ``timings["validate"]``), writes the Rerun recording when ``options.rerun`` is set,
    and re-renders ``preview.png`` (when the folder has one and ``options.preview``) with
    the MuJoCo-settled poses.

    Args:
        scene_dir: A folder written by ``cast-sim export``.
        options: Engines, duration, tolerances, recording.
        progress: Called with a short message as each engine starts.

    Returns:
        The :class:`StabilityReport`.

    Raises:
        ValidationError: An unknown engine, a missing file, or an engine that cannot load
            the scene.
        SceneFormatError: ``scene.json`` cannot be read.
    """
    say = progress or (lambda _message: None)
    scene_dir = Path(scene_dir)
    bad = [e for e in options.engines if e not in ENGINES]
    if bad or not options.engines:
        raise ValidationError(
            f"engines {', '.join(options.engines) or '(none)'}: expected one or more of {', '.join(ENGINES)}"
        )
    if options.seconds <= 0:
        raise ValidationError(f"seconds must be > 0, got {options.seconds}")
    start = time.perf_counter()
    engines = tuple(dict.fromkeys(options.engines))

    recording = None
    if options.rerun is not None:
        from cast_sim.validate.recording import SettleRecording

        recording = SettleRecording(_recording_path(scene_dir, options.rerun), scene, engines)

    reports: dict[str, EngineReport] = {}
    try:
        for engine in engines:
            say(f"{engine}: settling {len(scene.objects)} object(s) for {options.seconds:g} s")
            on_poses: PoseCallback | None = None
            if recording is not None:
                on_poses = lambda t, poses, engine=engine: recording.record(engine, t, poses)
            report = _SETTLE[engine](scene_dir, scene, options, on_poses=on_poses)
            for name in report.unstable:
                o = next(x for x in report.objects if x.name == name)
                log.warning(
                    "%s: %s is unstable (moved %.1f mm, turned %.1f deg)",
                    engine,
                    name,
                    o.translation_drift * 1000,
                    o.rotation_drift_deg,
                )
            if report.max_penetration > options.translation_tol:
                log.warning(
                    "%s: bodies start %.1f mm inside each other",
                    engine,
                    report.max_penetration * 1000,
                )
            reports[engine] = report

    finally:
        # Close even when an engine fails, so that what was recorded is a readable file.
        if recording is not None:
            say(f"rerun recording: {recording.close()}")

    result = StabilityReport(
        engines=reports,
        tolerances={
            "translation": options.translation_tol,
            "rotation_deg": options.rotation_tol_deg,
        },
    )
    warnings = list(scene.warnings)
    for report in reports.values():
        warnings += [note for note in report.notes if note not in warnings]

    doc = result.to_json()
    tmp = scene_dir / (REPORT_FILE + ".tmp")
    tmp.write_text(json.dumps(doc, indent=2) + "\n")
    os.replace(tmp, scene_dir / REPORT_FILE)
    files = dict(scene.files)
    if recording is not None:
        try:
            files["rerun"] = str(recording.path.resolve().relative_to(scene_dir.resolve()))
        except ValueError:
            pass  # written outside the scene folder: not one of its files
    had_preview = (scene_dir / PREVIEW_FILE).is_file()
    if options.preview and "mujoco" in reports and (make_preview or had_preview):
        if _refresh_preview(scene_dir, scene, reports["mujoco"]):
            files["preview"] = PREVIEW_FILE
        elif make_preview and not had_preview:
            message = "preview skipped: MuJoCo offscreen rendering unavailable"
            log.warning(message)
            warnings.append(message)
    scene = replace(scene, validation=doc, files=files, warnings=tuple(warnings)).with_timing(
        "validate", time.perf_counter() - start
    )
    save(scene, scene_dir, meshes=False)
    return result, scene


def _refresh_preview(scene_dir: Path, scene: Scene, mujoco_report: EngineReport) -> bool:
    """Render ``preview.png`` with the settled panel; False (logged) when it could not be."""
    try:
        from cast_sim.export import write_preview
    except (ImportError, AttributeError) as e:
        log.info(
            "preview not refreshed with the settled poses: cast_sim.export.write_preview unavailable (%s)",
            e,
        )
        return False
    try:
        path = write_preview(
            scene_dir, scene, settled_world_from_object=mujoco_report.final_world_from_object
        )
    except Exception as e:  # noqa: BLE001 - a preview must never fail the validation
        log.warning("preview.png not refreshed with the settled poses: %s", e)
        return False
    return path is not None


def find_recording(scene_dir: str | Path) -> Path:
    """``settle.rrd`` in the scene folder, else the newest ``.rrd`` there.

    Raises:
        ValidationError: The folder holds no recording.
    """
    scene_dir = Path(scene_dir)
    default = scene_dir / RECORDING_FILE
    if default.is_file():
        return default
    found = sorted(scene_dir.glob("*.rrd"), key=lambda p: p.stat().st_mtime)
    if not found:
        raise ValidationError(
            f"{scene_dir}: no .rrd recording here; make one with "
            f"`cast-sim validate {scene_dir} --rerun {RECORDING_FILE}`"
        )
    return found[-1]


class NoDisplayError(ValidationError):
    """The Rerun viewer cannot open a window here; the message says how to view the file."""


def _rerun_executable() -> str | None:
    beside = Path(sys.executable).with_name("rerun")
    return str(beside) if beside.is_file() else shutil.which("rerun")


def view(scene_dir: str | Path) -> None:
    """Open the scene folder's Rerun recording in the Rerun viewer (a separate process).

    Raises:
        ValidationError: No recording in the folder, or no ``rerun`` executable.
        NoDisplayError: No display (neither ``DISPLAY`` nor ``WAYLAND_DISPLAY`` is set).
    """
    path = find_recording(scene_dir)
    if not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        raise NoDisplayError(
            f"no display here to open the Rerun viewer on {path}. Copy the file to a machine with a "
            f"display and run `rerun {path.name}`, or serve it to a browser from here with "
            f"`rerun --serve-web {path}` and open the printed address (forward the port over ssh)"
        )
    exe = _rerun_executable()
    if exe is None:
        raise ValidationError(
            "the `rerun` viewer executable is not installed; pip install rerun-sdk"
        )
    log.info("opening %s in the Rerun viewer", path)
    subprocess.Popen([exe, str(path)], start_new_session=True)  # our own file, no shell
