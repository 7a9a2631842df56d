"""Running the pipeline over many inputs: a local process pool or Ray tasks, resumable.

Every scene is converted by :func:`cast_sim.api.export_photo` in a worker process, which also
writes the scene folder ``ROOT/NAME/`` and its completion marker ``ROOT/NAME/.cast-sim-done.json``.
With Ray on a cluster the output root must therefore be shared storage (NFS, a mounted bucket)
visible under the same path from every node, and so must the inputs; cast-sim must be installed
on every node.
"""

from __future__ import annotations

import contextlib
import json
import logging
import multiprocessing
import os
import signal
import time
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path
from typing import TYPE_CHECKING

from cast_sim.batch.inputs import BatchItem
from cast_sim.batch.options import BatchOptions
from cast_sim.batch.rows import (  # noqa: F401 - STAGES, STATUSES: importable from here too
    ENGINES,
    STAGES,
    STATUSES,
    BatchProgress,
    BatchResult,
    Row,
    empty_row,
)
from cast_sim.errors import CastSimError, InputError

if TYPE_CHECKING:
    from rich.console import Console

log = logging.getLogger(__name__)

MARKER = ".cast-sim-done.json"


def one_line(exc: BaseException) -> str:
    """An exception as one line: the message of a CastSimError, else ``Type: message``."""
    text = str(exc).strip().splitlines()
    msg = text[0] if text else ""
    if isinstance(exc, CastSimError):
        return msg or type(exc).__name__
    return f"{type(exc).__name__}: {msg}" if msg else type(exc).__name__


def convert_one(item: BatchItem, out_root: str | Path, options: BatchOptions) -> Row:
    """Convert one input into ``out_root/NAME/`` and write its completion marker.

    Runs in a worker (pool process or Ray task). Never raises for a bad input: the row's
    ``status`` is ``failed`` and ``error`` holds the one-line message.
    """
    import open3d  # noqa: F401 - first: see docs/conventions.md, Imports (open3d before coacd)

    from cast_sim.api import export_photo
    from cast_sim.outdir import Terminated, exit_on_termination

    in_worker = multiprocessing.parent_process() is not None
    if in_worker:
        # A worker the driver terminates removes its staging folder on the way out.
        with contextlib.suppress(ValueError):  # not the main thread of the worker
            exit_on_termination()

    t0 = time.perf_counter()
    row = empty_row(item.name)
    out_dir = Path(out_root) / item.name
    try:
        input_hash = item.input_hash()
        scene = export_photo(
            item.photo, out_dir, depth=item.depth, depth_scale=options.depth_scale,
            intrinsics=item.intrinsics, fov=options.fov, masks=item.masks, labels=item.labels,
            formats=options.formats, correct=options.correct, validate=options.validate,
            reconstruct_options=options.reconstruct_options,
            correct_options=options.correct_options,
            export_options=options.scene_export_options(),
            validate_options=options.validate_options,
            overwrite=options.overwrite, root=out_root, max_pixels=options.max_pixels,
        )
    except (Terminated, KeyboardInterrupt) as e:
        if not in_worker:
            raise
        # The staging folder is already gone (the claim cleaned up on the way here). The
        # executor would hand this process its next queued scene: end the process instead.
        os._exit(int(e.code or 1) if isinstance(e, Terminated) else 128 + signal.SIGINT)
    except Exception as e:  # a bad input or a bug in one scene must not stop the batch
        if isinstance(e, CastSimError):
            log.warning("%s: %s", item.name, e)
        else:
            log.exception("%s: unexpected error", item.name)
        row.update(error=one_line(e), seconds=round(time.perf_counter() - t0, 3))
        return row
    validation = scene.validation or {}
    row.update(status="done", objects=len(scene.objects), warnings=len(scene.warnings))
    for engine in ENGINES:
        frac = (validation.get(engine) or {}).get("stable_fraction")
        row[f"stable_{engine}"] = None if frac is None else float(frac)
    for stage, secs in scene.timings.items():
        row[f"seconds_{stage}"] = float(secs)
    row["seconds"] = round(time.perf_counter() - t0, 3)
    _write_marker(out_dir, input_hash, options.options_hash(), row)
    return row


def _write_marker(out_dir: Path, input_hash: str, options_hash: str, row: Row) -> None:
    marker = {
        "version": 1,
        "inputs_sha256": input_hash,
        "options_sha256": options_hash,
        "finished": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "row": row,
    }
    tmp = out_dir / (MARKER + ".tmp")
    tmp.write_text(json.dumps(marker, indent=2))
    os.replace(tmp, out_dir / MARKER)


def missing_files(out_dir: Path) -> list[str]:
    """Files ``out_dir/scene.json`` lists that are not in the folder (scene.json itself if it
    is missing or unreadable)."""
    from cast_sim.errors import SceneFormatError
    from cast_sim.scene import listed_files  # numpy and trimesh: only when resuming

    try:
        listed = listed_files(out_dir)
    except SceneFormatError:
        return ["scene.json"]
    return [p for p in listed.values() if not (out_dir / p).is_file()]


def finished_row(item: BatchItem, out_root: Path, options_hash: str) -> Row | None:
    """The stored row of a scene already converted from the same inputs and options, with
    every file its scene.json lists still present; else None."""
    out_dir = out_root / item.name
    path = out_dir / MARKER
    if not path.is_file():
        return None
    try:
        marker = json.loads(path.read_text())
        if marker.get("options_sha256") != options_hash:
            return None
        if marker.get("inputs_sha256") != item.input_hash():
            return None
        row = {**empty_row(item.name), **marker["row"]}
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        log.warning("%s: unreadable completion marker, converting again", path)
        return None
    gone = missing_files(out_dir)
    if gone:
        more = f" and {len(gone) - 3} more" if len(gone) > 3 else ""
        log.warning("%s: %s missing, converting again", out_dir, ", ".join(gone[:3]) + more)
        return None
    return row


def run_batch(
    items: Sequence[BatchItem],
    out_root: str | Path,
    options: BatchOptions | None = None,
    progress: BatchProgress | None = None,
) -> BatchResult:
    """Convert every input into ``out_root/NAME/``; write ``summary.csv`` and ``summary.json``.

    Scenes with a completion marker matching their inputs' bytes and the options are skipped
    (unless ``options.force``), so an interrupted batch resumes where it stopped. A failing input
    is recorded with its one-line error and the batch goes on.

    Args:
        items: The inputs (see :func:`cast_sim.batch.discover_inputs`).
        out_root: Output root; with Ray on a cluster it must be shared storage visible under
            the same path on every worker node.
        options: How to run and what to run per scene.
        progress: Called after each input (see :data:`BatchProgress`).

    Returns:
        The per-input rows and the totals.

    Raises:
        InputError: Two items share a name, or Ray is asked for but not installed.
    """
    from cast_sim.batch.summary import write_summary

    options = options or BatchOptions()
    out_root = Path(out_root).resolve()
    names = [it.name for it in items]
    dupes = sorted({n for n in names if names.count(n) > 1})
    if dupes:
        raise InputError(None, f"duplicate scene names in the batch: {', '.join(dupes)}")
    if out_root.exists() and not out_root.is_dir():
        raise InputError(out_root, "exists and is not a folder; expected the batch output root (--out)")
    if not options.overwrite:
        _refuse_foreign_summaries(out_root)
    try:
        out_root.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise InputError(out_root, f"cannot create the batch output root ({e.strerror})") from None
    t0 = time.perf_counter()
    rows: dict[str, Row] = {}
    total = len(items)

    def record(row: Row) -> None:
        rows[row["name"]] = row
        if progress is not None:
            progress(row, len(rows), total)

    todo: list[BatchItem] = []
    opt_hash = options.options_hash()
    for item in items:
        done = None if options.force else finished_row(item, out_root, opt_hash)
        if done is None:
            todo.append(item)
        else:
            record({**done, "status": "skipped", "error": ""})
    try:
        if todo:
            if options.ray is None:
                _run_pool(todo, out_root, options, record)
            else:
                _run_ray(todo, out_root, options, record)
    except BaseException:
        # Interrupted (Ctrl-C, SIGTERM): the summary lists what finished, then the run stops.
        write_summary(_result(names, rows, t0, out_root, interrupted=True), out_root, options)
        raise
    result = _result(names, rows, t0, out_root)
    write_summary(result, out_root, options)
    return result


def run_with_progress(
    input_path: str | Path,
    out_root: str | Path,
    options: BatchOptions | None = None,
    *,
    console: Console | None = None,
) -> BatchResult:
    """Discover the inputs, run the batch behind a progress bar, print the totals table.

    What ``cast-sim batch`` does; see :func:`cast_sim.batch.run_batch` for the behaviour.

    Raises:
        InputError: Bad input folder or manifest, or Ray asked for but not installed.
    """
    from rich.console import Console

    from cast_sim.batch.inputs import discover_inputs
    from cast_sim.batch.summary import RichBatchProgress, render_summary

    console = console or Console()
    items = discover_inputs(input_path)
    with RichBatchProgress(len(items), console=console) as bar:
        result = run_batch(items, out_root, options, progress=bar)
    console.print(render_summary(result))
    return result


def _result(names: list[str], rows: dict[str, Row], t0: float, out_root: Path, *,
            interrupted: bool = False) -> BatchResult:
    """The rows in input order; with ``interrupted``, inputs not finished are ``failed``
    with the error ``interrupted``."""
    seconds = time.perf_counter() - t0
    ordered = [rows.get(n) or {**empty_row(n), "error": "interrupted"} for n in names]
    if not interrupted:
        ordered = [rows[n] for n in names]
    converted = sum(1 for r in ordered if r["status"] == "done")
    return BatchResult(
        rows=ordered,
        seconds=round(seconds, 3),
        scenes_per_minute=round(60.0 * converted / seconds, 3) if seconds > 0 else 0.0,
        failures=sum(1 for r in ordered if r["status"] == "failed"),
        out_root=out_root,
    )


def _refuse_foreign_summaries(out_root: Path) -> None:
    """InputError when the root holds a ``summary.csv``/``summary.json`` cast-sim did not write."""
    from cast_sim.batch.summary import SUMMARY_CSV, SUMMARY_JSON

    header = ",".join(empty_row("").keys())
    for name in (SUMMARY_CSV, SUMMARY_JSON):
        path = out_root / name
        if not path.exists():
            continue
        try:
            with open(path, encoding="utf-8") as f:
                if name == SUMMARY_CSV:
                    ours = f.readline().rstrip("\r\n").startswith(header)
                else:
                    doc = json.loads(f.read(1 << 22))
                    ours = isinstance(doc, dict) and str(doc.get("generator", "")).startswith("cast-sim")
        except (OSError, ValueError):
            ours = False
        if not ours:
            raise InputError(path, "exists and was not written by cast-sim; refusing to replace it "
                                   "(choose another --out, or pass --overwrite)")


def _died(item: BatchItem, attempts: int) -> Row:
    row = empty_row(item.name)
    row["error"] = f"worker process died {attempts} time(s) converting this input"
    return row


def _run_pool(
    todo: list[BatchItem], out_root: Path, options: BatchOptions, record: Callable[[Row], None]
) -> None:
    # spawn: a fresh interpreter per worker (no inherited open3d/coacd/OpenGL state from the driver).
    ctx = multiprocessing.get_context("spawn")
    attempts = {it.name: 0 for it in todo}
    pending = list(todo)
    while pending:
        workers = min(options.resolved_jobs(), len(pending))
        broken: list[BatchItem] = []
        with ProcessPoolExecutor(max_workers=workers, mp_context=ctx) as pool:
            futures = {pool.submit(convert_one, it, out_root, options): it for it in pending}
            waiting = set(futures)
            try:
                while waiting:
                    finished, waiting = wait(waiting, return_when=FIRST_COMPLETED)
                    for fut in finished:
                        item = futures[fut]
                        try:
                            record(fut.result())
                        except BrokenProcessPool:
                            broken.append(item)
                        except Exception as e:  # noqa: BLE001  - e.g. an unpicklable result: keep going
                            row = empty_row(item.name)
                            row["error"] = one_line(e)
                            record(row)
            except BaseException:
                _stop_pool(pool)
                raise
        # A dead worker breaks the whole pool: retry everything that had not finished.
        pending = []
        for item in broken:
            attempts[item.name] += 1
            if attempts[item.name] > options.max_retries:
                record(_died(item, attempts[item.name]))
            else:
                log.warning("%s: worker process died, retrying", item.name)
                pending.append(item)


def _stop_pool(pool: ProcessPoolExecutor) -> None:
    """Drop the queued scenes and terminate the running ones (each removes its staging folder)."""
    # The executor has no public way to stop running work; its worker processes are the way.
    processes = list(getattr(pool, "_processes", {}).values())
    pool.shutdown(wait=False, cancel_futures=True)
    for proc in processes:
        with contextlib.suppress(OSError, ValueError):
            proc.terminate()
    for proc in processes:
        with contextlib.suppress(OSError, ValueError):
            proc.join(timeout=10)


def _run_ray(
    todo: list[BatchItem], out_root: Path, options: BatchOptions, record: Callable[[Row], None]
) -> None:
    try:
        import ray
    except ImportError:
        raise InputError(
            None, "Ray is not installed (pip install 'cast-sim[batch]'), or run without --ray"
        ) from None
    started = False
    if not ray.is_initialized():
        if options.ray == "local":
            ray.init(
                num_cpus=options.resolved_jobs() * options.cpus_per_task,
                include_dashboard=False, log_to_driver=False,
            )
        else:
            ray.init(address=options.ray, log_to_driver=False)
        started = True
    try:
        task = ray.remote(num_cpus=options.cpus_per_task, max_retries=options.max_retries)(
            convert_one
        )
        refs = {task.remote(it, str(out_root), options): it for it in todo}
        waiting = list(refs)
        while waiting:
            ready, waiting = ray.wait(waiting, num_returns=1)
            for ref in ready:
                item = refs[ref]
                try:
                    record(ray.get(ref))
                except ray.exceptions.RayError as e:  # the worker died more than max_retries
                    row = empty_row(item.name)
                    row["error"] = one_line(e)
                    record(row)
    finally:
        if started:  # for a cluster this only disconnects the driver
            ray.shutdown()
