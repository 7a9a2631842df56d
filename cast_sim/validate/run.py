"""The validation stage: settle an exported folder in each engine, write the reports.

Also ``cast-sim view``: open the folder's Rerun recording in a viewer window, or serve it
to a browser (``--web``, on 127.0.0.1 only) on a machine without a display.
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
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from cast_sim.diagnostics import Diagnostics
from cast_sim.errors import SceneFormatError, ValidationError
from cast_sim.progress import Progress
from cast_sim.scene import Scene, listed_files, load, save
from cast_sim.validate.drake_settle import settle_drake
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
"""The stability report written into the scene folder."""
RECORDING_FILE = "settle.rrd"
"""The recording ``cast-sim view`` opens first (else the newest ``*.rrd`` of the folder)."""
PREVIEW_FILE = "preview.png"
"""The preview image re-rendered with the MuJoCo-settled poses."""
WEB_HOST = "127.0.0.1"
"""``view --web`` listens on this address only: the viewer is never exposed to the network."""
WEB_PORT = 9090
"""The default HTTP port of ``view --web`` (its gRPC data port is the next one when free)."""
WEB_READY_SECONDS = 20.0
"""How long ``view --web`` waits for the web viewer to answer before giving up, s."""
WEB_STOP_SECONDS = 5.0
"""How long the served viewer gets to exit after SIGTERM before it is killed, s."""

_SETTLE = {"mujoco": settle_mujoco, "pybullet": settle_pybullet, "drake": settle_drake}


def _recording_paths(
    scene_dir: Path, rerun: Path, final_dir: Path | None
) -> tuple[Path, Path, str | None]:
    """Where to write the recording now, where it is once the folder is final, and its
    path relative to the scene folder (None when it lies outside).

    ``scene_dir`` becomes ``final_dir`` (None: it is final already). A bare file name, or
    a path inside the final folder, is written at the same place inside ``scene_dir``;
    anything else goes where it says, as a new file: cast-sim never replaces a file outside
    a folder it made.

    Raises:
        ValidationError: The path is the scene folder itself, or an existing file outside it.
    """
    rerun = Path(rerun).expanduser()
    final_scene = scene_dir if final_dir is None else Path(final_dir)
    if rerun.parent == Path(".") and not rerun.is_absolute():
        rel: Path | None = rerun
    else:
        try:
            rel = Path(os.path.abspath(rerun)).resolve().relative_to(
                Path(os.path.abspath(final_scene)).resolve()
            )
        except ValueError:
            rel = None
    if rel is None:
        if rerun.is_dir():
            raise ValidationError(f"{rerun}: is a folder; expected a .rrd file to write")
        if rerun.exists() or rerun.is_symlink():
            raise ValidationError(f"--rerun {rerun}: exists outside the scene folder; cast-sim "
                                  "writes a recording there only as a new file (remove it, or "
                                  "choose another path)")
        return rerun, rerun, None
    if rel == Path("."):
        raise ValidationError(f"--rerun {rerun}: is the scene folder; expected a .rrd file")
    return scene_dir / rel, final_scene / rel, rel.as_posix()


def check_recording_path(scene_dir: str | Path, rerun: str | Path) -> None:
    """Raise ValidationError now when ``rerun`` could not be written for the scene folder
    ``scene_dir`` (the folder as it will be once finished), as validation would later."""
    _recording_paths(Path(scene_dir), Path(rerun), None)


def validate(
    scene_dir: str | Path,
    options: ValidateOptions = DEFAULT_OPTIONS,
    progress: Progress | None = None,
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
    progress: Progress | None = None,
    *,
    make_preview: bool = False,
    final_dir: Path | None = None,
    settled: dict[str, EngineReport] | None = None,
) -> tuple[StabilityReport, Scene]:
    """:func:`validate` on a scene already in memory (the one exported to ``scene_dir``).

    The export pipeline uses it to skip re-reading the folder it has just written, and to
    render ``preview.png`` once, here, with the settled panel (``make_preview``).

    Writes ``report.json``, updates ``scene.json`` (``validation`` and
    ``timings["validate"]``), writes the Rerun recording when ``options.rerun`` is set,
    and re-renders ``preview.png`` (when the folder has one and ``options.preview``) with
    the MuJoCo-settled poses.

    The recording path is read against the *final* folder: a bare file name, or a path
    inside ``final_dir``, is written at the same place inside ``scene_dir`` (so it moves
    with the folder); any other path is written where it says (atomically). The path shown
    in the progress messages and stored in ``scene.json`` (``files["rerun"]``, relative,
    when inside the folder) is the final one.

    Args:
        scene_dir: A folder written by ``cast-sim export``.
        options: Engines, duration, tolerances, recording.
        progress: Called with a short message as each engine starts.
        make_preview: Render ``preview.png`` even when the folder has none yet.
        final_dir: The folder ``scene_dir`` becomes once it is renamed into place (a
            staging folder's target); None when ``scene_dir`` is final already.
        settled: Reports of runs already made on exactly this scene and these options
            (the settle loop's last check): those engines are not settled again, unless a
            recording is asked for (it needs the poses as they are stepped).

    Returns:
        The :class:`StabilityReport`.

    Raises:
        ValidationError: An unknown engine, a missing file, or an engine that cannot load
            the scene.
        SceneFormatError: ``scene.json`` cannot be read.
    """
    say = progress or (lambda _message: None)
    scene_dir = Path(scene_dir)
    _check_engines(options)
    start = time.perf_counter()
    engines = tuple(dict.fromkeys(options.engines))
    recording = None
    if options.rerun is not None:
        recording = _Recording.open(scene_dir, scene, engines, options, final_dir)
    reused = {} if recording is not None else {e: r for e, r in (settled or {}).items() if e in engines}
    ran = _settle_all(scene_dir, scene, tuple(e for e in engines if e not in reused), options,
                      recording, say)
    reports = {e: reused[e] if e in reused else ran[e] for e in engines}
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
    _write_report(scene_dir, doc)
    files = dict(scene.files)
    if recording is not None and recording.in_folder is not None:
        files["rerun"] = recording.in_folder  # a recording outside is not one of the folder's files
    if _preview_settled(scene_dir, replace(scene, validation=doc), reports, options,
                        make_preview, warnings):
        files["preview"] = PREVIEW_FILE
    scene = replace(scene, validation=doc, files=files, warnings=tuple(warnings)).with_timing(
        "validate", time.perf_counter() - start
    )
    save(scene, scene_dir, meshes=False)
    return result, scene


def _check_engines(options: ValidateOptions) -> None:
    """ValidationError for an unknown engine, no engine, or no simulated time."""
    bad = [e for e in options.engines if e not in ENGINES]
    if bad or not options.engines:
        raise ValidationError(
            f"engines {', '.join(options.engines) or '(none)'}: expected one or more of {', '.join(ENGINES)}"
        )
    if options.seconds <= 0:
        raise ValidationError(f"seconds must be > 0, got {options.seconds}")


@dataclass(frozen=True)
class _Recording:
    """The Rerun recording of one validation and where it goes (see :func:`_recording_paths`)."""

    recording: Any
    """The :class:`~cast_sim.validate.recording.SettleRecording` being written."""
    write_to: Path
    final_path: Path
    in_folder: str | None

    @classmethod
    def open(cls, scene_dir: Path, scene: Scene, engines: tuple[str, ...],
             options: ValidateOptions, final_dir: Path | None) -> _Recording:
        from cast_sim.validate.recording import SettleRecording

        write_to, final_path, in_folder = _recording_paths(scene_dir, options.rerun, final_dir)
        recording = SettleRecording(write_to, scene, engines, scene_dir=scene_dir,
                                    log_collision=options.rerun_collision)
        return cls(recording, write_to, final_path, in_folder)

    def callback(self, engine: str) -> PoseCallback:
        return lambda t, poses: self.recording.record(engine, t, poses)

    def close(self, finished: bool, say: Progress) -> None:
        """Close the file, even after an engine failed, so that what was recorded is readable."""
        if finished:
            self.recording.close()
            say(f"rerun recording: {self.final_path}")
            return
        try:
            self.recording.close()
        except ValidationError as e:  # the engine's error is the one to raise
            log.warning("%s", e)
        else:
            if self.write_to == self.final_path:  # not in a staging folder the failure discards
                say(f"rerun recording (partial, validation failed): {self.final_path}")


def _settle_all(
    scene_dir: Path, scene: Scene, engines: tuple[str, ...], options: ValidateOptions,
    recording: _Recording | None, say: Progress,
) -> dict[str, EngineReport]:
    """Settle the scene in each engine in turn (recorded when ``recording``), logging problems."""
    reports: dict[str, EngineReport] = {}
    finished = False
    try:
        for engine in engines:
            say(f"{engine}: settling {len(scene.objects)} object(s) for {options.seconds:g} s")
            on_poses = None if recording is None else recording.callback(engine)
            report = _SETTLE[engine](scene_dir, scene, options, on_poses=on_poses)
            _log_problems(engine, report, options)
            reports[engine] = report
        finished = True
    finally:
        if recording is not None:
            recording.close(finished, say)
    return reports


def _log_problems(engine: str, report: EngineReport, options: ValidateOptions) -> None:
    """Warn about each unstable object and about bodies that start inside each other."""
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


def _write_report(scene_dir: Path, doc: dict[str, Any]) -> None:
    """Write ``report.json`` atomically."""
    tmp = scene_dir / (REPORT_FILE + ".tmp")
    tmp.write_text(json.dumps(doc, indent=2) + "\n")
    os.replace(tmp, scene_dir / REPORT_FILE)


def _preview_settled(
    scene_dir: Path, scene: Scene, reports: dict[str, EngineReport], options: ValidateOptions,
    make_preview: bool, warnings: list[str],
) -> bool:
    """Re-render ``preview.png`` with the MuJoCo-settled panel when asked and possible; True
    when it was written. A preview that had to be made and could not adds to ``warnings``."""
    had_preview = (scene_dir / PREVIEW_FILE).is_file()
    if not (options.preview and "mujoco" in reports and (make_preview or had_preview)):
        return False
    if _refresh_preview(scene_dir, scene, reports["mujoco"]):
        return True
    if make_preview and not had_preview:
        message = "preview skipped: MuJoCo offscreen rendering unavailable"
        Diagnostics(log, warnings).warn(message)
    return False


def _refresh_preview(scene_dir: Path, scene: Scene, mujoco_report: EngineReport) -> bool:
    """Render ``preview.png`` with the settled panel; False (logged) when it could not be."""
    try:
        from cast_sim.export.preview import write_preview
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


def _listed_recording(scene_dir: Path) -> Path | None:
    """The recording ``scene.json`` lists (``files["rerun"]``) when it is a file in the folder."""
    try:
        listed = listed_files(scene_dir).get("files.rerun")
    except SceneFormatError:
        return None
    if listed is None:
        return None
    path = scene_dir / listed
    try:
        path.resolve().relative_to(scene_dir.resolve())
    except (ValueError, OSError):
        return None
    return path if path.is_file() else None


def find_recording(scene_dir: str | Path) -> Path:
    """The recording ``scene.json`` lists, else ``settle.rrd``, else the newest ``.rrd`` there.

    Raises:
        ValidationError: The folder holds no recording.
    """
    scene_dir = Path(scene_dir)
    listed = _listed_recording(scene_dir)
    if listed is not None:
        return listed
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


def view(scene_dir: str | Path, web: bool = False, port: int = WEB_PORT) -> None:
    """Open the scene folder's Rerun recording in the Rerun viewer.

    Without ``web``: a native viewer window, started as a separate process (returns at once).
    With ``web``: serves the viewer bundled with rerun-sdk (no internet needed) to a browser
    on ``http://127.0.0.1:<port>``, prints the address and serves until interrupted
    (Ctrl-C, SIGTERM once :func:`cast_sim.outdir.exit_on_termination` is installed); from
    another machine, forward both printed ports over ssh.

    Args:
        scene_dir: A scene folder holding a ``.rrd`` recording.
        web: Serve a web viewer instead of opening a window (headless machines).
        port: The web viewer's HTTP port (0: any free port); the recording is streamed on a
            second port, ``port + 1`` when free.

    Raises:
        ValidationError: No recording in the folder, no ``rerun`` executable, a port in use,
            or a web viewer that does not start.
        NoDisplayError: Not ``web`` and no display (neither ``DISPLAY`` nor
            ``WAYLAND_DISPLAY`` is set).
    """
    path = find_recording(scene_dir)
    if web:
        _serve_web(path, port)
        return
    if not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        raise NoDisplayError(
            f"no display here to open the Rerun viewer on {path}. Serve it to a browser from here "
            f"with `cast-sim view --web {Path(scene_dir)}` (or `rerun --serve-web {path}`) and "
            f"open the printed address (forward the ports over ssh), or copy the file to a machine "
            f"with a display and run `rerun {path.name}`"
        )
    exe = _require_rerun()
    log.info("opening %s in the Rerun viewer", path)
    subprocess.Popen([exe, str(path)], start_new_session=True)  # our own file, no shell


def _require_rerun() -> str:
    exe = _rerun_executable()
    if exe is None:
        raise ValidationError(
            "the `rerun` viewer executable is not installed; pip install rerun-sdk"
        )
    return exe


def _port_free(port: int) -> bool:
    """True when ``WEB_HOST:port`` can be listened on (as the viewer's server will)."""
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as Rust's listeners do
        try:
            s.bind((WEB_HOST, port))
        except OSError:
            return False
    return True


def _free_port() -> int:
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((WEB_HOST, 0))
        return int(s.getsockname()[1])


def _answers(url: str) -> bool:
    import urllib.error
    import urllib.request

    # No proxy: an http_proxy setting must not route a local address elsewhere.
    opener = urllib.request.build_opener(urllib.request.ProxyHandler({}))
    try:
        with opener.open(url, timeout=1.0) as response:
            return response.status == 200
    except (urllib.error.URLError, OSError, ValueError):
        return False


def _serve_web(path: Path, port: int) -> None:
    """Serve ``path`` to a browser on ``WEB_HOST:port`` until interrupted (see :func:`view`)."""
    from urllib.parse import quote

    if not 0 <= port <= 65535:
        raise ValidationError(f"--port {port}: expected a TCP port, 1 to 65535 (0: any free port)")
    if port == 0:
        port = _free_port()
    elif not _port_free(port):
        raise ValidationError(
            f"port {port} on {WEB_HOST} is in use (another viewer?); choose another with --port"
        )
    grpc = port + 1 if port < 65535 and _port_free(port + 1) else _free_port()
    exe = _rerun_binary() or _require_rerun()
    cmd = [exe, str(path), "--serve-web", "--bind", WEB_HOST,
           "--web-viewer-port", str(port), "--port", str(grpc)]
    # Rerun's own banner names `localhost`; the address printed below is the one to use.
    env = {**os.environ, "RUST_LOG": os.environ.get("RUST_LOG", "warn")}
    home = f"http://{WEB_HOST}:{port}/"
    url = f"{home}?url={quote(f'rerun+http://{WEB_HOST}:{grpc}/proxy', safe='')}"
    log.info("serving %s to a web viewer: %s", path, " ".join(cmd))
    # Its own process group, stopped as a whole: a wrapper script's child must not outlive it.
    server = subprocess.Popen(  # our own file, no shell
        cmd, env=env, stdin=subprocess.DEVNULL, start_new_session=True
    )
    restore = _exit_on_termination_while_serving()
    try:
        deadline = time.monotonic() + WEB_READY_SECONDS
        while not _answers(home):
            if server.poll() is not None:
                raise ValidationError(
                    f"the Rerun web viewer exited at once (status {server.returncode}); see its "
                    "messages above"
                )
            if time.monotonic() > deadline:
                raise ValidationError(
                    f"the Rerun web viewer did not answer on {home} within {WEB_READY_SECONDS:g} s"
                )
            time.sleep(0.2)
        print(
            f"Rerun web viewer for {path}:\n  {url}\n"
            f"(listening on {WEB_HOST} only; from another machine: "
            f"ssh -L {port}:{WEB_HOST}:{port} -L {grpc}:{WEB_HOST}:{grpc} <this host>, then open "
            "the same address there). Ctrl-C stops it.",
            flush=True,
        )
        server.wait()
    finally:
        _stop_group(server)
        restore()


def _exit_on_termination_while_serving() -> Callable[[], None]:
    """Make SIGTERM and SIGHUP (a closed ssh session) raise, so that the server is stopped.

    Only signals still at their default action (which kills Python without running any
    ``finally``) are changed, and only from the main thread; the returned function
    restores them. The CLI has installed such handlers already.
    """
    import signal
    import threading

    from cast_sim.outdir import Terminated

    if threading.current_thread() is not threading.main_thread():
        return lambda: None

    def handler(signum: int, _frame: object) -> None:
        raise Terminated(128 + signum)

    changed = {}
    for sig in (signal.SIGTERM, getattr(signal, "SIGHUP", None)):
        if sig is not None and signal.getsignal(sig) is signal.SIG_DFL:
            changed[sig] = signal.signal(sig, handler)

    def restore() -> None:
        for sig, previous in changed.items():
            signal.signal(sig, previous)

    return restore


def _stop_group(server: subprocess.Popen) -> None:
    """SIGTERM the server's process group, SIGKILL what is left after ``WEB_STOP_SECONDS``."""
    import signal

    group = server.pid  # the leader of the session it was started in
    deadline = time.monotonic() + WEB_STOP_SECONDS
    sig = signal.SIGTERM
    while True:
        try:
            os.killpg(group, sig)
        except ProcessLookupError:
            break  # the whole group is gone
        if server.poll() is None:
            try:
                server.wait(timeout=0.1)
            except subprocess.TimeoutExpired:
                pass
        else:
            time.sleep(0.1)
        if time.monotonic() > deadline:
            sig = signal.SIGKILL
        elif sig == signal.SIGTERM:
            sig = 0  # only check from now on, until the deadline
    server.wait()


def _rerun_binary() -> str | None:
    """The ``rerun`` binary itself, not the Python wrapper script that starts it."""
    import importlib.util

    spec = importlib.util.find_spec("rerun_cli")
    if spec is None or spec.origin is None:
        return None
    binary = Path(spec.origin).with_name("rerun.exe" if sys.platform == "win32" else "rerun")
    return str(binary) if binary.is_file() and os.access(binary, os.X_OK) else None
