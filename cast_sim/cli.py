"""The ``cast-sim`` command line: parses options, calls the stages, prints.

Every :class:`~cast_sim.errors.CastSimError` becomes one red line and exit code 2;
``--strict`` makes an unstable validation exit 1.
"""

from __future__ import annotations

import functools
import inspect
import json
import logging
import math
import os
import re
import sys
import time
from dataclasses import dataclass, fields, is_dataclass, replace
from pathlib import Path
from typing import Annotated, ClassVar, get_type_hints

import typer
from rich.console import Console
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    SpinnerColumn,
    TextColumn,
    TimeElapsedColumn,
)
from rich.table import Table
from typer.core import TyperCommand, TyperGroup

from cast_sim import __version__
from cast_sim.checks import OptionError
from cast_sim.display import safe
from cast_sim.errors import CastSimError, InputError
from cast_sim.outdir import Terminated, check_target, claim_output, exit_on_termination

os.environ.setdefault("MUJOCO_GL", "egl")

PIPE_WIDTH = 240
"""Console width when the output is not a terminal: tables keep full names instead of "con…"."""


def _console(stderr: bool) -> Console:
    stream = sys.stderr if stderr else sys.stdout
    width = None if stream.isatty() or os.environ.get("COLUMNS") else PIPE_WIDTH
    return Console(stderr=stderr, highlight=False, width=width)


console = _console(stderr=True)
out_console = _console(stderr=False)

FLAG = ""
"""The metavar of a flag: nothing (typer would show ``<bool>``)."""


class _FlagHelp:
    """A typer command or group whose own ``--help`` shows as the flag it is (typer would
    print ``<bool>``)."""

    def get_help_option(self, ctx):
        option = super().get_help_option(ctx)
        if option is not None:
            option.metavar = FLAG
        return option


class _Command(_FlagHelp, TyperCommand):
    pass


class _Group(_FlagHelp, TyperGroup):
    pass



app = typer.Typer(
    cls=_Group,
    add_completion=False,
    no_args_is_help=True,
    context_settings={"help_option_names": ["-h", "--help"]},
    help="Turn one photo of a real scene into a simulation-ready scene (MJCF, URDF, USD).",
    pretty_exceptions_enable=False,
)

FORMAT_CHOICES = ("mjcf", "urdf", "usd", "sdf", "all")


INT_OPTION_LIMIT = 2**31 - 1
"""Largest magnitude of an integer option: every count and seed fits a C int."""
def _check_numbers(kwargs: dict) -> None:
    """Every float option finite, every int option within a C int: else one InputError."""
    for key, value in kwargs.items():
        flag = "--" + key.replace("_", "-")
        if isinstance(value, float) and not math.isfinite(value):
            raise InputError(None, f"{flag} {value}: expected a finite number")
        if isinstance(value, int) and not isinstance(value, bool) and abs(value) > INT_OPTION_LIMIT:
            raise InputError(None, f"{flag} {value}: expected an integer of magnitude at most "
                                   f"{INT_OPTION_LIMIT}")


def _fail(message: str, code: int) -> typer.Exit:
    console.print(f"[red]error:[/red] {safe(message)}", soft_wrap=True)
    return typer.Exit(code)


def command(name: str | None = None):
    """Register ``fn`` as a command whose errors become one red line: exit 2 for a cast-sim
    error or an unusable file, 130 on Ctrl-C, 128 + N on SIGTERM/SIGHUP, 1 for an internal
    error (whose traceback ``CAST_SIM_DEBUG=1`` shows).

    A parameter typed with an option group (a frozen dataclass of ``Annotated`` option
    fields, e.g. :class:`LearnedArgs`) appears on the command line as the group's fields and
    reaches ``fn`` as one instance. ``fn`` itself is returned unchanged: other commands (``demo``)
    call it with groups they build.
    """

    def decorate(fn):
        flat, groups = _expand_groups(fn)

        @functools.wraps(fn)
        def wrapper(**kwargs):
            given = dict(kwargs)  # the flat flags, before the groups are built from them
            try:
                _check_numbers(kwargs)
                for param, group in groups.items():
                    kwargs[param] = group(**{f.name: kwargs.pop(f.name) for f in fields(group)})
                return fn(**kwargs)
            except OptionError as e:
                raise _fail(_option_message(e, given), 2) from None
            except CastSimError as e:
                raise _fail(str(e), 2) from None
            except KeyboardInterrupt:
                raise _fail("interrupted; nothing written", 130) from None
            except Terminated as e:
                raise _fail("terminated; nothing written", int(e.code or 1)) from None
            except OSError as e:
                where = f"{e.filename}: " if e.filename else ""
                raise _fail(f"{where}{e.strerror or e}", 2) from None
            except (typer.Exit, typer.Abort, SystemExit):
                raise
            except Exception as e:
                if os.environ.get("CAST_SIM_DEBUG"):
                    raise
                first = (str(e).strip().splitlines() or [""])[0]
                raise _fail(f"internal error ({type(e).__name__}: {first}); rerun with "
                            "CAST_SIM_DEBUG=1 for the traceback and please report it", 1) from None

        del wrapper.__wrapped__  # typer reads the flat signature below, not fn's
        wrapper.__signature__ = flat
        wrapper.__annotations__ = {p.name: p.annotation for p in flat.parameters.values()}
        app.command(name, cls=_Command)(wrapper)
        return fn

    return decorate


FLAG_OF_FIELD = {
    ("CoacdOptions", "threshold"): "--coacd-threshold",
    ("CoacdOptions", "tolerance_mm"): "--collision-tolerance",
    ("ValidateOptions", "rotation_tol_deg"): "--rotation-tol",
    ("BatchOptions", "formats"): "--format",
    ("CorrectOptions", "relations_file"): "--relations",
    ("SettleLoopOptions", "rounds"): "--settle-rounds",
    ("SettleLoopOptions", "budget_s"): "--settle-budget",
    ("SegmentModelOptions", "detector"): "--segment-model",
    ("SegmentModelOptions", "segmenter"): "--segment-masks",
    ("SegmentModelOptions", "box_threshold"): "--box-threshold",
    ("GeneratorOptions", "name"): "--generator",
    ("VlmOptions", "url"): "--vlm-url",
    ("VlmOptions", "model"): "--vlm-model",
    ("VlmOptions", "samples"): "--vlm-samples",
    ("VlmOptions", "timeout_s"): "--vlm-timeout",
}
"""The flag that sets an options field whose name differs from the flag's; every other field
set from the command line is set by the flag of its own name. The options classes check
every field the flags set (the CLI checks only what it parses: --format, --engine,
--object-size, weights references), so a bad value is said once, with the flag."""


def _option_message(error: OptionError, flags: dict) -> str:
    """An options class's rejection said with the flag the user typed, when one set it."""
    flag = FLAG_OF_FIELD.get((error.owner, error.field))
    if flag is None and error.field in flags:
        flag = "--" + error.field.replace("_", "-")
    if flag is None:
        return str(error)
    return f"{flag} {error.value}: expected {error.expected}"


def _expand_groups(fn) -> tuple[inspect.Signature, dict[str, type]]:
    """``fn``'s signature with each option-group parameter replaced by the group's fields
    (in the group's order, at the parameter's place), and the groups by parameter name."""
    hints = get_type_hints(fn, include_extras=True)
    params: list[inspect.Parameter] = []
    groups: dict[str, type] = {}
    for p in inspect.signature(fn).parameters.values():
        kind = hints[p.name]
        if not is_dataclass(kind):
            params.append(p.replace(annotation=kind, kind=inspect.Parameter.KEYWORD_ONLY))
            continue
        groups[p.name] = kind
        field_hints = get_type_hints(kind, include_extras=True)
        params += [inspect.Parameter(f.name, inspect.Parameter.KEYWORD_ONLY, default=f.default,
                                     annotation=field_hints[f.name]) for f in fields(kind)]
    names = [p.name for p in params]
    if len(set(names)) != len(names):
        raise TypeError(f"{fn.__name__}: two option groups declare the same parameter")
    return inspect.Signature(params), groups

ASSETS = Path(__file__).resolve().parent / "assets"
"""Package data: the bundled example ships inside the package (``assets/`` at the top of a
source checkout is a link to it), so ``cast-sim demo`` works from an installed wheel."""


class StageProgress:
    """Prints each step as it starts, with the time since the run began; on a terminal, a
    counted step (objects being decomposed) also shows a live bar with its elapsed time."""

    def __init__(self, quiet: bool = False) -> None:
        self.t0 = time.perf_counter()
        self.quiet = quiet
        self._bar: Progress | None = None
        self._task = None

    def __call__(self, message: str) -> None:
        if not self.quiet:
            console.print(f"[dim]{time.perf_counter() - self.t0:6.1f}s[/dim]  {safe(message)}")

    def count(self, step: str, done: int, total: int) -> None:
        """Show ``done`` of ``total`` items of ``step`` (a bar on a terminal, else nothing:
        the step's own lines already say what finished)."""
        if self.quiet or not console.is_terminal:
            return
        if self._bar is None:
            self._bar = Progress(SpinnerColumn(), TextColumn("{task.description}"), BarColumn(),
                                 MofNCompleteColumn(), TimeElapsedColumn(), console=console,
                                 transient=True)
            self._bar.start()
            self._task = self._bar.add_task(safe(step), total=total)
        self._bar.update(self._task, completed=done, total=total)
        if done >= total:
            self._bar.stop()
            self._bar = None


def _version(value: bool) -> None:
    if value:
        out_console.print(f"cast-sim {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    version: Annotated[
        bool, typer.Option("--version", callback=_version, is_eager=True, metavar=FLAG,
                           help="Print the version.")
    ] = False,
) -> None:
    """cast-sim: real-to-sim scenes from one photo."""


class _ConsoleHandler(logging.Handler):
    """One unwrapped line per record: ``warning: ...`` in yellow, ``error: ...`` in red."""

    STYLES: ClassVar[dict[str, str]] = {"WARNING": "yellow", "ERROR": "red", "CRITICAL": "red", "INFO": "dim", "DEBUG": "dim"}

    def emit(self, record: logging.LogRecord) -> None:
        style = self.STYLES.get(record.levelname, "")
        level = record.levelname.lower()
        console.print(f"[{style}]{level}:[/{style}] {safe(record.getMessage())}", soft_wrap=True,
                      markup=True, highlight=False)


def _setup_logging(verbose: int) -> None:
    level = logging.WARNING if verbose == 0 else logging.INFO if verbose == 1 else logging.DEBUG
    logging.basicConfig(level=level, handlers=[_ConsoleHandler()], force=True)


def _formats(value: str) -> tuple[str, ...]:
    parts = [p.strip().lower() for p in value.split(",") if p.strip()]
    bad = [p for p in parts if p not in FORMAT_CHOICES]
    if bad or not parts:
        raise InputError(None, f"--format {value!r}: expected one of {', '.join(FORMAT_CHOICES)}")
    if "all" in parts:
        return ("mjcf", "urdf", "usd", "sdf")
    return tuple(dict.fromkeys(parts))


def _engines(value: str) -> tuple[str, ...]:
    from cast_sim.validate.report import ENGINES

    parts = [p.strip().lower() for p in value.split(",") if p.strip()]
    bad = [p for p in parts if p not in ENGINES]
    if bad or not parts:
        raise InputError(None, f"--engine {value!r}: expected a comma list of {', '.join(ENGINES)}")
    return tuple(dict.fromkeys(parts))


def _object_sizes(values: list[str] | None) -> dict[str, float]:
    sizes: dict[str, float] = {}
    for item in values or []:
        name, sep, metres = item.partition("=")
        try:
            size = float(metres)
        except ValueError:
            size = -1.0
        if not sep or not name or size <= 0:
            raise InputError(None, f"--object-size {item!r}: expected NAME=METRES, e.g. mug=0.095")
        sizes[name.strip()] = size
    return sizes


def summary_json(scene, out: Path) -> dict:
    """What ``--json`` prints: the scene folder, per-object results, timings, warnings."""
    moved = scene.correction.get("objects", {}) if scene.correction else {}
    verdicts = {
        engine: {x["name"]: x for x in rep.get("objects", [])}
        for engine, rep in (scene.validation or {}).items() if isinstance(rep, dict)
    }
    return {
        "out": str(out),
        "objects": [
            {
                "name": o.name, "label": o.label, "completion": o.completion or None,
                "parts": len(o.collision), "mass_kg": o.mass,
                "moved_mm": moved.get(o.name, {}).get("moved_mm"),
                "stable": {e: v.get(o.name, {}).get("stable") for e, v in verdicts.items()},
            }
            for o in scene.objects
        ],
        "stable_fraction": {e: (scene.validation[e] or {}).get("stable_fraction") for e in verdicts},
        "timings_s": dict(scene.timings),
        "warnings": list(scene.warnings),
    }


def _report(scene, out: Path, as_json: bool) -> None:
    """The run's summary on stdout: the table, or with ``--json`` one JSON document."""
    if as_json:
        sys.stdout.write(json.dumps(summary_json(scene, out), indent=2) + "\n")
    else:
        _summary(scene, out)


def _summary(scene, out: Path) -> None:
    table = Table(title=f"cast-sim: {len(scene.objects)} objects -> {safe(out)}", title_justify="left")
    table.add_column("object")
    table.add_column("label")
    table.add_column("completion")
    table.add_column("parts", justify="right")
    table.add_column("mass kg", justify="right")
    table.add_column("moved mm", justify="right")
    engines = list(scene.validation.keys()) if scene.validation else []
    for e in engines:
        table.add_column(f"{e}", justify="center")
    moved = scene.correction.get("objects", {}) if scene.correction else {}
    for o in scene.objects:
        row = [
            safe(o.name), safe(o.label), safe(o.completion or "-"), str(len(o.collision) or "-"),
            f"{o.mass:.3f}" if o.mass else "-",
            f"{moved[o.name].get('moved_mm', 0.0):.1f}" if o.name in moved else "-",
        ]
        for e in engines:
            objs = {x["name"]: x for x in scene.validation[e].get("objects", [])}
            st = objs.get(o.name, {}).get("stable")
            row.append("[green]stable[/green]" if st else "[red]moves[/red]" if st is not None else "-")
        table.add_row(*row)
    out_console.print(table)
    if scene.timings:
        out_console.print(
            "time: " + ", ".join(f"{k} {v:.1f}s" for k, v in scene.timings.items())
            + f", total {sum(scene.timings.values()):.1f}s"
        )
    if scene.warnings:
        console.print(f"[yellow]{len(scene.warnings)} warning(s)[/yellow], kept in scene.json `warnings`")


def _print_depth_honesty(scene) -> None:
    est = scene.inputs.get("depth_estimate")
    if est:
        bits = ", ".join(f"{k}={v}" for k, v in est.items() if not isinstance(v, dict))
        console.print(f"[yellow]note:[/yellow] no depth given: depth was estimated from the photo ({safe(bits)})")


def _strict_exit(scene_validation: dict, strict: bool) -> None:
    if not strict:
        return
    unstable = [
        f"{o['name']} ({engine})"
        for engine, rep in scene_validation.items()
        for o in rep.get("objects", [])
        if not o.get("stable")
    ]
    if unstable or not scene_validation:
        console.print(
            "[red]strict: unstable objects: " + safe(", ".join(unstable) or "validation did not run") + "[/red]"
        )
        raise typer.Exit(1)


# Option groups shown as panels in ``--help``; every command that takes an option uses the one
# alias below, so its flag, help and panel are declared once.
INPUTS, CAMERA, RECONSTRUCTION, CORRECTION, EXPORT, VALIDATION, LEARNED, BATCH, OUTPUT = (
    "Inputs", "Camera and scale", "Reconstruction", "Correction", "Export", "Validation",
    "Learned backends", "Batch", "Output",
)


def _opt(*names: str, panel: str, help: str, flag: bool = False, **kw) -> typer.models.OptionInfo:
    if flag:
        kw["metavar"] = FLAG
    return typer.Option(*names, help=help, rich_help_panel=panel, **kw)


PhotoArg = Annotated[Path, typer.Argument(help="Photo (PNG or JPEG).")]
DepthOpt = Annotated[Path | None, _opt("--depth", panel=INPUTS, help="Depth map: 16-bit PNG, .npy/.npz metres, .exr.")]
DepthScaleOpt = Annotated[float, _opt("--depth-scale", panel=INPUTS, help="Metres per unit of a PNG depth map.")]
MasksOpt = Annotated[Path | None, _opt("--masks", panel=INPUTS, help="Label PNG, folder of binary PNGs, or .npz.")]
LabelsOpt = Annotated[Path | None, _opt("--labels", panel=INPUTS, help='JSON {"1": "mug", ...}.')]
MaxPixelsOpt = Annotated[int, _opt("--max-pixels", panel=INPUTS, help="Refuse photos, depth maps and masks larger than this many pixels (bounded memory).")]
IntrOpt = Annotated[Path | None, _opt("--intrinsics", panel=CAMERA, help="JSON {fx, fy, cx, cy[, width, height]}.")]
FovOpt = Annotated[float | None, _opt("--fov", panel=CAMERA, help="Horizontal field of view, degrees.")]
CamHeightOpt = Annotated[float | None, _opt("--camera-height", panel=CAMERA, help="Photo only: camera height above the support, m.")]
ObjSizeOpt = Annotated[list[str] | None, _opt("--object-size", panel=CAMERA, help="Photo only: NAME=METRES, a known object height.")]
SeedOpt = Annotated[int, _opt("--seed", panel=RECONSTRUCTION, help="Seed for every randomised step.")]
RelationsOpt = Annotated[Path | None, _opt("--relations", panel=CORRECTION, help="JSON list of {parent, child, kind} overriding the inferred relations.")]
NoCorrectOpt = Annotated[bool, _opt("--no-correct", panel=CORRECTION, flag=True, help="Skip the physics-aware pose correction.")]
FormatOpt = Annotated[str, _opt("--format", panel=EXPORT, help="mjcf, urdf, usd, sdf or all (comma list allowed).")]
JobsOpt = Annotated[int, _opt("--jobs", "-j", panel=EXPORT, help="CoACD worker processes (0 = all cores).")]
ThresholdOpt = Annotated[float, _opt("--coacd-threshold", panel=EXPORT, help="CoACD concavity threshold.")]
MaxHullsOpt = Annotated[int, _opt("--max-hulls", panel=EXPORT, help="At most this many convex parts per object.")]
ToleranceOpt = Annotated[float, _opt("--collision-tolerance", panel=EXPORT, help="How far (mm) a collision part may stand outside the visual mesh; round bodies get the fewest parts within it, and every object's fit is reported.")]
NoConstructOpt = Annotated[bool, _opt("--no-construct", panel=EXPORT, flag=True, help="Decompose every mesh with CoACD, also those whose parts a profile builds.")]
MaxHullVertsOpt = Annotated[int, _opt("--max-hull-vertices", panel=EXPORT, help="At most this many vertices per convex part (PhysX: 64).")]
DensityOpt = Annotated[float | None, _opt("--density", panel=EXPORT, help="Density for every object, kg/m^3 (default: by label, else 500).")]
FrictionOpt = Annotated[float, _opt("--friction", panel=EXPORT, help="Sliding friction coefficient.")]
NoValidateOpt = Annotated[bool, _opt("--no-validate", panel=VALIDATION, flag=True, help="Skip settling in the simulators.")]
EngineOpt = Annotated[str, _opt("--engine", panel=VALIDATION, help="Validation engines, a comma list of mujoco, pybullet, drake.")]
SecondsOpt = Annotated[float, _opt("--seconds", panel=VALIDATION, help="Settle time, s.")]
SettleRoundsOpt = Annotated[int, _opt("--settle-rounds", panel=VALIDATION, help="Settle loop: most checks in MuJoCo and PyBullet after the export, repairing what moves between them (0: no loop).")]
SettleBudgetOpt = Annotated[float, _opt("--settle-budget", panel=VALIDATION, help="Settle loop: CPU seconds after which no further round starts.")]
RerunOpt = Annotated[Path | None, _opt("--rerun", panel=VALIDATION, help="Write the settle runs as a Rerun .rrd (a bare name or a path inside --out goes into the scene folder).")]
NoRerunCollisionOpt = Annotated[bool, _opt("--no-rerun-collision", panel=VALIDATION, flag=True, help="Leave the convex collision parts out of the Rerun recording.")]
StrictOpt = Annotated[bool, _opt("--strict", panel=VALIDATION, flag=True, help="Exit 1 when any object is unstable.")]
DepthModelOpt = Annotated[str | None, _opt("--depth-model", panel=LEARNED, help="Learned depth weights (folder or Hugging Face id in the cache) used when no --depth is given.")]
SegModelOpt = Annotated[str | None, _opt("--segment-model", panel=LEARNED, help="Open-vocabulary detector weights (OWLv2, GroundingDINO, Florence-2) used when no --masks are given.")]
SegMasksOpt = Annotated[str, _opt("--segment-masks", panel=LEARNED, help="SAM / SAM2 weights that turn the detector's boxes into masks.")]
PromptOpt = Annotated[str | None, _opt("--prompt", panel=LEARNED, help='Objects to detect, comma separated: "mug, plate".')]
BoxThresholdOpt = Annotated[float, _opt("--box-threshold", panel=LEARNED, help="Minimum detector score.")]
VlmUrlOpt = Annotated[str | None, _opt("--vlm-url", panel=LEARNED, help="OpenAI-compatible API base URL (.../v1) for the VLM relation graph.")]
VlmModelOpt = Annotated[str | None, _opt("--vlm-model", panel=LEARNED, help="Model name sent to --vlm-url.")]
VlmSamplesOpt = Annotated[int, _opt("--vlm-samples", panel=LEARNED, help="VLM ensemble size (majority vote).")]
VlmTimeoutOpt = Annotated[float, _opt("--vlm-timeout", panel=LEARNED, help="Deadline of one VLM request, s.")]
VlmFilterOpt = Annotated[bool, _opt("--vlm-filter", panel=LEARNED, flag=True, help="Ask the VLM which segmented detections are real objects; drop the rest.")]
GeneratorOpt = Annotated[str | None, _opt("--generator", panel=LEARNED, help="Object generator plugin (triposr, trellis, sf3d, sam3d, or an entry point of cast_sim.generators) replacing shape completion.")]
OutOpt = Annotated[Path | None, _opt("--out", "-o", panel=OUTPUT, help="Output folder (default: <photo stem>_sim).")]
OverwriteOpt = Annotated[bool, _opt("--overwrite", panel=OUTPUT, flag=True, help="Replace an existing output folder cast-sim did not make (never the current or home directory, or one holding an input).")]
JsonOpt = Annotated[bool, _opt("--json", panel=OUTPUT, flag=True, help="Print a machine-readable JSON summary on stdout instead of the table.")]
VerboseOpt = Annotated[int, _opt("-v", "--verbose", panel=OUTPUT, flag=True, count=True, help="More log output (-vv debug).")]

DEFAULT_SEGMENTER = "facebook/sam-vit-base"
DEFAULT_MAX_PIXELS = 40_000_000
"""Largest photo, depth map or mask accepted, pixels (a 12 Mpx photo exports in under 4 GB)."""

_HF_ID = re.compile(r"[A-Za-z0-9][\w.-]*/[\w.-]+")


def _model_ref(value: str, option: str) -> str:
    """A weights folder (made absolute) or a Hugging Face id, else a one-line InputError."""
    path = Path(value).expanduser()
    if path.exists():
        return str(path.resolve())
    if _HF_ID.fullmatch(value) and not value.startswith("."):
        return value
    raise InputError(None, f"{option} {value!r}: expected an existing weights folder or a Hugging Face "
                           "model id (org/name, loaded from the cache)")


@dataclass(frozen=True)
class SceneInputs:
    """The files that come with the photo (export, reconstruct), as given."""

    depth: DepthOpt = None
    masks: MasksOpt = None
    labels: LabelsOpt = None
    intrinsics: IntrOpt = None


@dataclass(frozen=True)
class ImageArgs:
    """How the input images are read and the camera is known (export, reconstruct, batch)."""

    depth_scale: DepthScaleOpt = 0.001
    max_pixels: MaxPixelsOpt = DEFAULT_MAX_PIXELS
    fov: FovOpt = None


@dataclass(frozen=True)
class ReconstructArgs:
    """Photo-only scale and the seed of every randomised step (export, reconstruct, batch)."""

    camera_height: CamHeightOpt = None
    object_size: ObjSizeOpt = None
    seed: SeedOpt = 0


@dataclass(frozen=True)
class LearnedArgs:
    """The learned-backend options (export, reconstruct, batch), as given."""

    depth_model: DepthModelOpt = None
    segment_model: SegModelOpt = None
    segment_masks: SegMasksOpt = DEFAULT_SEGMENTER
    prompt: PromptOpt = None
    box_threshold: BoxThresholdOpt = 0.2
    vlm_url: VlmUrlOpt = None
    vlm_model: VlmModelOpt = None
    vlm_samples: VlmSamplesOpt = 5
    vlm_timeout: VlmTimeoutOpt = 30.0
    vlm_filter: VlmFilterOpt = False
    generator: GeneratorOpt = None

    def vlm(self, seed: int):
        """The VlmOptions, or None without --vlm-url."""
        if self.vlm_url is None:
            if self.vlm_model is not None or self.vlm_filter:
                raise InputError(None, "--vlm-model and --vlm-filter need --vlm-url")
            return None
        if not self.vlm_model:
            raise InputError(None, "--vlm-url needs --vlm-model (the model name the server serves)")
        from cast_sim.backends.vlm import VlmOptions  # checks every field, URL redacted

        return VlmOptions(url=self.vlm_url, model=self.vlm_model, samples=self.vlm_samples,
                          timeout_s=self.vlm_timeout, seed=seed)


@dataclass(frozen=True)
class ExportArgs:
    """Formats, collision shapes and physical properties (export, batch)."""

    format: FormatOpt = "all"
    coacd_threshold: ThresholdOpt = 0.05
    max_hulls: MaxHullsOpt = 64
    collision_tolerance: ToleranceOpt = 2.0
    max_hull_vertices: MaxHullVertsOpt = 64
    no_construct: NoConstructOpt = False
    density: DensityOpt = None
    friction: FrictionOpt = 0.8


@dataclass(frozen=True)
class SettleArgs:
    """Whether and how the scene is settled in the simulators (export, batch)."""

    no_validate: NoValidateOpt = False
    engine: EngineOpt = "mujoco,pybullet"
    seconds: SecondsOpt = 2.0
    settle_rounds: SettleRoundsOpt = 5
    settle_budget: SettleBudgetOpt = 10.0


@dataclass(frozen=True)
class OutputArgs:
    """Where the scene folder goes and what is printed (export, reconstruct)."""

    out: OutOpt = None
    overwrite: OverwriteOpt = False
    json_out: JsonOpt = False
    verbose: VerboseOpt = 0


def _reconstruct_options(recon: ReconstructArgs, learned: LearnedArgs = LearnedArgs()):
    from cast_sim.reconstruct import ReconstructOptions

    seed = recon.seed
    opts = ReconstructOptions()
    if learned.depth_model is not None:
        from cast_sim.backends.depth import DepthOptions

        opts = replace(opts, depth_model=_model_ref(learned.depth_model, "--depth-model"),
                       depth=DepthOptions(camera_height=recon.camera_height))
    if learned.segment_model is not None:
        from cast_sim.backends.segment import SegmentModelOptions

        prompt = tuple(p.strip() for p in (learned.prompt or "").split(",") if p.strip())
        opts = replace(opts, segment_model=SegmentModelOptions(
            detector=_model_ref(learned.segment_model, "--segment-model"),
            segmenter=_model_ref(learned.segment_masks, "--segment-masks"),
            prompt=prompt, box_threshold=learned.box_threshold))
    elif learned.prompt is not None:
        raise InputError(None, "--prompt needs --segment-model (the open-vocabulary detector)")
    if learned.generator is not None:
        from cast_sim.backends.generators import GeneratorOptions, check_generator

        check_generator(learned.generator)
        opts = replace(opts, generator=GeneratorOptions(name=learned.generator, seed=seed))
    if learned.vlm_filter:
        opts = replace(opts, vlm_filter=learned.vlm(seed))
    else:
        learned.vlm(seed)  # check the VLM options early
    opts = replace(
        opts,
        plane=replace(opts.plane, seed=seed),
        segment=replace(opts.segment, seed=seed),
        completion=replace(opts.completion, seed=seed),
    )
    sizes = _object_sizes(recon.object_size)
    camera_height = recon.camera_height
    if camera_height is not None or sizes:
        from cast_sim.reconstruct.photo_only import PhotoOnlyOptions

        po = PhotoOnlyOptions(object_sizes=sizes, seed=seed)
        if camera_height is not None:
            po = replace(po, camera_height=camera_height)
        opts = replace(opts, photo_only=po)
    return opts


@dataclass(frozen=True)
class _PipelineOptions:
    formats: tuple[str, ...]
    reconstruct: object
    correct: object
    export: object
    validate: object | None  # None: validation skipped


def _validate_options(settle: SettleArgs, formats: tuple[str, ...], format: str,
                      rerun: Path | None, rerun_collision: bool):
    """The ValidateOptions of the engines that can load the chosen formats (a note for each
    one that cannot), or None when validation is off or no engine can run."""
    from cast_sim.validate.report import ENGINE_FORMAT, ValidateOptions

    # Built (and so checked) even when validation is off: a bad flag is refused either way.
    options = ValidateOptions(engines=_engines(settle.engine), seconds=settle.seconds, rerun=rerun,
                              rerun_collision=rerun_collision)
    engines = options.engines
    if settle.no_validate:
        return None
    usable = tuple(e for e in engines if ENGINE_FORMAT[e] in formats)
    for e in engines:
        if e not in usable:
            console.print(f"[yellow]note:[/yellow] {e} check skipped: it loads the "
                          f"{ENGINE_FORMAT[e]} file, which --format {safe(format)} does not write "
                          f"(add {ENGINE_FORMAT[e]} to --format)")
    if not usable:
        console.print("[yellow]note:[/yellow] validation skipped: no chosen engine can load "
                      "the chosen formats")
        return None
    return replace(options, engines=usable)


def _pipeline_options(
    export: ExportArgs = ExportArgs(), settle: SettleArgs = SettleArgs(),
    recon: ReconstructArgs = ReconstructArgs(), learned: LearnedArgs = LearnedArgs(), *,
    jobs: int = 0, relations: Path | None = None, rerun: Path | None = None,
    rerun_collision: bool = True,
) -> _PipelineOptions:
    """Check the shared export options and build each stage's options from them."""
    from cast_sim.correct import CorrectOptions, SettleLoopOptions
    from cast_sim.export.options import CoacdOptions, ExportOptions

    formats = _formats(export.format)
    export_options = ExportOptions(
        coacd=CoacdOptions(threshold=export.coacd_threshold, max_hulls=export.max_hulls,
                           tolerance_mm=export.collision_tolerance,
                           max_hull_vertices=export.max_hull_vertices,
                           construct=not export.no_construct, seed=recon.seed),
        jobs=jobs, density=export.density, friction=export.friction,
    )
    validate = _validate_options(settle, formats, export.format, rerun, rerun_collision)
    if relations is not None and not relations.is_file():
        raise InputError(relations, "relations file not found")
    return _PipelineOptions(
        formats=formats,
        reconstruct=_reconstruct_options(recon, learned),
        correct=CorrectOptions(
            seed=recon.seed, relations_file=relations, vlm=learned.vlm(recon.seed),
            settle_loop=SettleLoopOptions(rounds=settle.settle_rounds, budget_s=settle.settle_budget,
                                          seconds=settle.seconds),
        ),
        export=export_options,
        validate=validate,
    )


def _default_out(photo: Path, output: OutputArgs) -> Path:
    return output.out or Path(f"{photo.stem}_sim")


@command()
def export(
    photo: PhotoArg,
    inputs: SceneInputs = SceneInputs(),
    image: ImageArgs = ImageArgs(),
    recon: ReconstructArgs = ReconstructArgs(),
    relations: RelationsOpt = None,
    no_correct: NoCorrectOpt = False,
    exporting: ExportArgs = ExportArgs(),
    jobs: JobsOpt = 0,
    settle: SettleArgs = SettleArgs(),
    rerun: RerunOpt = None,
    no_rerun_collision: NoRerunCollisionOpt = False,
    strict: StrictOpt = False,
    learned: LearnedArgs = LearnedArgs(),
    output: OutputArgs = OutputArgs(),
) -> None:
    """Photo (+ depth, + masks) -> scene folder with MJCF, URDF, USD, validated."""
    out = _default_out(photo, output)
    files = (photo, inputs.depth, inputs.intrinsics, inputs.masks, inputs.labels, relations)
    check_target(out, overwrite=output.overwrite, inputs=files)  # before the heavy imports
    _setup_logging(output.verbose)
    opts = _pipeline_options(exporting, settle, recon, learned, jobs=jobs, relations=relations,
                             rerun=rerun, rerun_collision=not no_rerun_collision)
    if opts.validate is not None and opts.validate.rerun is not None:
        from cast_sim.validate.run import check_recording_path

        check_recording_path(out, opts.validate.rerun)
    progress = StageProgress()
    with claim_output(out, overwrite=output.overwrite, inputs=files) as staging:
        _check_photo(photo)
        from cast_sim.api import build_scene_folder

        scene = _reconstruct(photo, inputs, image, opts.reconstruct, progress)
        scene = build_scene_folder(
            scene, staging.path, formats=opts.formats, correct=not no_correct,
            validate=opts.validate is not None, correct_options=opts.correct,
            export_options=opts.export, validate_options=opts.validate, progress=progress,
            final_dir=staging.target,
        )
    _report(scene, out, output.json_out)
    if not output.json_out:
        out_console.print(f"scene written to [bold]{safe(out)}[/bold] (open {safe(out / 'scene.xml')} in MuJoCo)")
    _strict_exit(scene.validation, strict)


def _check_photo(photo: Path) -> None:
    """The photo's first check (it exists, a photo file), after the options' and before the
    stages load: a wrong path fails in a fraction of a second."""
    from cast_sim.reconstruct.inputs import check_photo_file

    check_photo_file(photo)


def _reconstruct(photo: Path, inputs: SceneInputs, image: ImageArgs, options, progress):
    """The reconstruction of export and reconstruct, with the note on estimated depth."""
    from cast_sim.api import reconstruct_photo

    scene = reconstruct_photo(
        photo, depth=inputs.depth, depth_scale=image.depth_scale, intrinsics=inputs.intrinsics,
        fov=image.fov, masks=inputs.masks, labels=inputs.labels, options=options,
        progress=progress, max_pixels=image.max_pixels,
    )
    _print_depth_honesty(scene)
    return scene


@command("reconstruct")
def reconstruct_cmd(
    photo: PhotoArg,
    inputs: SceneInputs = SceneInputs(),
    image: ImageArgs = ImageArgs(),
    recon: ReconstructArgs = ReconstructArgs(),
    learned: LearnedArgs = LearnedArgs(),
    output: OutputArgs = OutputArgs(),
) -> None:
    """Stop after reconstruction: write scene.json and the meshes."""
    out = _default_out(photo, output)
    files = (photo, inputs.depth, inputs.intrinsics, inputs.masks, inputs.labels)
    check_target(out, overwrite=output.overwrite, inputs=files)  # before the heavy imports
    _setup_logging(output.verbose)
    options = _reconstruct_options(recon, learned)
    progress = StageProgress()
    with claim_output(out, overwrite=output.overwrite, inputs=files) as staging:
        _check_photo(photo)
        from cast_sim.scene import save

        scene = _reconstruct(photo, inputs, image, options, progress)
        save(scene, staging.path)
    _report(scene, out, output.json_out)


def _scene_dir(path: Path) -> Path:
    if not (path / "scene.json").is_file():
        raise InputError(path, "not a cast-sim scene folder (no scene.json)")
    return path


@command("correct")
def correct_cmd(
    scene_dir: Annotated[Path, typer.Argument(help="A scene folder written by cast-sim.")],
    relations: Annotated[Path | None, typer.Option("--relations", help="JSON list of {parent, child, kind}.")] = None,
    seed: SeedOpt = 0,
    settle_rounds: SettleRoundsOpt = 5,
    verbose: VerboseOpt = 0,
) -> None:
    """Re-run the pose correction on an existing scene folder (re-exports its formats, then
    the settle loop checks it in the simulators and repairs what moves)."""
    from cast_sim.correct import CorrectOptions, SettleLoopOptions, correct
    from cast_sim.correct.report import CorrectionReport
    from cast_sim.export import ExportOptions, add_preview, export
    from cast_sim.scene import load

    _setup_logging(verbose)
    loop = SettleLoopOptions(rounds=settle_rounds)  # checked before any work
    _scene_dir(scene_dir)
    if relations is not None and not relations.is_file():
        raise InputError(relations, "relations file not found")
    progress = StageProgress()
    scene = load(scene_dir)
    # Correct from the reconstructed (pre-correction) poses, not from the last result.
    scene = scene.with_objects(
        [replace(o, world_from_object=o.initial_world_from_object.copy()) for o in scene.objects]
    )
    scene = replace(scene, relations=tuple(r for r in scene.relations if r.source == "user"))
    scene = correct(scene, CorrectOptions(seed=seed, relations_file=relations),
                    progress=progress)
    formats = tuple(f for f, key in (("mjcf", "mjcf"), ("urdf", "urdf"), ("usd", "usd")) if key in scene.files) or None
    # The folder is rebuilt from a copy of itself, so replacing it loses nothing: it needs no
    # marker (folders from older versions), only the protected-folder rules.
    with claim_output(scene_dir, seed_from=scene_dir, overwrite=True,
                      inputs=(relations,)) as staging:
        formats = formats or ("mjcf", "urdf", "usd")
        # The preview is rendered last: the settle loop may move what it would show.
        result = export(replace(scene, validation={}), staging.path, formats=formats,
                        options=ExportOptions(preview=False))
        scene = result.scene
        if loop.rounds:
            from cast_sim.validate.repair import settle_loop

            scene, _ = settle_loop(staging.path, scene, formats, ExportOptions(), loop, progress=progress)
        result = add_preview(scene, staging.path, formats, progress=progress)
    _summary(result.scene, scene_dir)
    rows = Table(title="correction", title_justify="left")
    for col in ("parent", "child", "kind", "penetration before mm", "after mm", "gap before mm", "after mm"):
        rows.add_column(col)
    for r in CorrectionReport.from_json(result.scene.correction).relations:
        rows.add_row(safe(r.parent), safe(r.child), safe(r.kind),
                     *(f"{v:.2f}" for v in (r.penetration_mm_before, r.penetration_mm_after,
                                            r.gap_mm_before, r.gap_mm_after)))
    out_console.print(rows)


@command("validate")
def validate_cmd(
    scene_dir: Annotated[Path, typer.Argument(help="A scene folder written by cast-sim export.")],
    engine: EngineOpt = "mujoco,pybullet",
    seconds: SecondsOpt = 2.0,
    translation_tol: Annotated[float, typer.Option("--translation-tol", help="Stable when drift is under this, m.")] = 0.01,
    rotation_tol: Annotated[float, typer.Option("--rotation-tol", help="Stable when rotation is under this, deg.")] = 5.0,
    rerun: RerunOpt = None,
    no_rerun_collision: NoRerunCollisionOpt = False,
    strict: StrictOpt = False,
    verbose: VerboseOpt = 0,
) -> None:
    """Settle an exported scene in MuJoCo and PyBullet and score its stability."""
    from cast_sim.validate import ValidateOptions, render_table, validate

    _setup_logging(verbose)
    _scene_dir(scene_dir)
    options = ValidateOptions(engines=_engines(engine), seconds=seconds, translation_tol=translation_tol,
                              rotation_tol_deg=rotation_tol, rerun=rerun,
                              rerun_collision=not no_rerun_collision)
    report = validate(scene_dir, options, progress=StageProgress())
    out_console.print(render_table(report))
    _strict_exit(report.to_json().get("engines", report.to_json()), strict)


@command()
def view(
    scene_dir: Annotated[Path, typer.Argument(help="A scene folder with a .rrd recording.")],
    web: Annotated[bool, _opt("--web", panel=OUTPUT, flag=True, help="Serve the viewer to a browser on 127.0.0.1 (no display needed; forward the printed ports over ssh).")] = False,
    port: Annotated[int, _opt("--port", panel=OUTPUT, help="HTTP port of --web; the recording streams on the next free port.")] = 9090,
) -> None:
    """Open the scene's Rerun recording in the Rerun viewer, or with --web in a browser."""
    from cast_sim.validate import view as view_scene

    _scene_dir(scene_dir)
    view_scene(scene_dir, web=web, port=port)


@command()
def decompose(
    meshes: Annotated[list[Path], typer.Argument(help="Mesh files (OBJ with MTL and textures, STL, PLY, GLB...).")],
    jobs: JobsOpt = 0,
    coacd_threshold: ThresholdOpt = 0.05,
    max_hulls: Annotated[int, _opt("--max-hulls", panel=EXPORT, help="At most this many convex parts per mesh.")] = 64,
    collision_tolerance: ToleranceOpt = 2.0,
    max_hull_vertices: MaxHullVertsOpt = 64,
    no_construct: NoConstructOpt = False,
    seed: SeedOpt = 0,
    density: Annotated[float, _opt("--density", panel=EXPORT, help="Density of every body, kg/m^3.")] = 500.0,
    mass: Annotated[float | None, _opt("--mass", panel=EXPORT, help="Mass of every body, kg (overrides --density).")] = None,
    friction: FrictionOpt = 0.8,
    out: Annotated[Path, _opt("--out", "-o", panel=OUTPUT, help="Output folder: one DIR/<name>/ per mesh.")] = Path("decomposed"),
    overwrite: OverwriteOpt = False,
    verbose: VerboseOpt = 0,
) -> None:
    """Convex-decompose any meshes: DIR/<name>/ with collision_<k>.obj, an MJCF and a URDF each."""
    from cast_sim.export import CoacdOptions, ExportOptions
    from cast_sim.export.decompose import MassSpec, decompose_files

    _setup_logging(verbose)
    written = decompose_files(
        meshes, out,
        ExportOptions(coacd=CoacdOptions(threshold=coacd_threshold, max_hulls=max_hulls,
                                         tolerance_mm=collision_tolerance,
                                         max_hull_vertices=max_hull_vertices,
                                         construct=not no_construct, seed=seed),
                      jobs=jobs, friction=friction),
        progress=StageProgress(), overwrite=overwrite, masses=MassSpec(density=density, mass=mass),
    )
    for p in written:
        out_console.print(f"{safe(p)}  {safe(p.with_suffix('.urdf'))}")


@command("batch")
def batch_cmd(
    input: Annotated[Path, typer.Argument(help="A folder of photos (NAME.png + NAME_depth.png ...) or a .csv/.jsonl manifest.")],
    image: ImageArgs = ImageArgs(),
    recon: ReconstructArgs = ReconstructArgs(),
    no_correct: NoCorrectOpt = False,
    exporting: ExportArgs = ExportArgs(),
    settle: SettleArgs = SettleArgs(),
    learned: LearnedArgs = LearnedArgs(),
    jobs: Annotated[int, _opt("--jobs", "-j", panel=BATCH, help="Scenes converted at once (0 = all cores).")] = 0,
    ray: Annotated[str | None, _opt("--ray", panel=BATCH, help="Run on Ray: local, auto or a cluster ADDRESS.")] = None,
    cpus_per_task: Annotated[int, _opt("--cpus-per-task", panel=BATCH, help="CPUs per scene (CoACD workers).")] = 1,
    max_retries: Annotated[int, _opt("--max-retries", panel=BATCH, help="Retries of a scene whose worker died.")] = 2,
    out: Annotated[Path, _opt("--out", "-o", panel=OUTPUT, help="Output root: one scene folder per input.")] = Path("batch_out"),
    force: Annotated[bool, _opt("--force", panel=OUTPUT, flag=True, help="Redo scenes that are already finished.")] = False,
    overwrite: OverwriteOpt = False,
    verbose: VerboseOpt = 0,
) -> None:
    """Convert many inputs: a local process pool, or Ray; resumable, with a summary."""
    from cast_sim.batch import BatchOptions
    from cast_sim.batch.run import run_with_progress

    _setup_logging(verbose)
    opts = _pipeline_options(exporting, settle, recon, learned, jobs=jobs)
    options = BatchOptions(
        jobs=jobs, ray=ray, force=force, cpus_per_task=cpus_per_task, max_retries=max_retries,
        depth_scale=image.depth_scale, fov=image.fov, formats=opts.formats,
        correct=not no_correct, validate=opts.validate is not None,
        reconstruct_options=opts.reconstruct, correct_options=opts.correct,
        export_options=opts.export, validate_options=opts.validate, overwrite=overwrite,
        max_pixels=image.max_pixels,
    )
    result = run_with_progress(input, out, options, console=out_console)
    out_console.print(f"summary: {safe(out / 'summary.csv')}, {safe(out / 'summary.json')}")
    if result.failures:
        raise typer.Exit(1)


@command()
def demo(
    out: Annotated[Path, typer.Option("--out", "-o", help="Output folder.")] = Path("demo_out"),
    no_validate: NoValidateOpt = False,
) -> None:
    """Export the bundled example (an RGB-D tabletop with masks) and say where it went."""
    example = ASSETS / "example"
    if not (example / "rgb.png").is_file():
        raise InputError(example, "the bundled example is missing from the installed package (reinstall cast-sim)")
    export(
        example / "rgb.png",
        inputs=SceneInputs(depth=example / "depth.png", masks=example / "masks.png",
                           labels=example / "labels.json", intrinsics=example / "intrinsics.json"),
        settle=SettleArgs(no_validate=no_validate),
        rerun=Path("settle.rrd"),
        output=OutputArgs(out=out),
    )


def main() -> None:
    """Console entry point (``cast-sim``)."""
    exit_on_termination()
    app()


if __name__ == "__main__":
    main()
