"""The batch summary: ``summary.csv`` / ``summary.json``, a rich progress bar and a totals table."""

from __future__ import annotations

import csv
import json
import os
from pathlib import Path
from types import TracebackType
from typing import TYPE_CHECKING, Self

from rich.console import Console
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)
from rich.table import Table

from cast_sim import __version__
from cast_sim.batch.rows import STATUSES, BatchResult, Row, empty_row
from cast_sim.display import safe as escape

if TYPE_CHECKING:
    from cast_sim.batch.options import BatchOptions

SUMMARY_CSV = "summary.csv"
SUMMARY_JSON = "summary.json"
FORMULA_PREFIXES = ("=", "+", "-", "@", "\t", "\r")
"""A text cell starting with one of these is read as a formula by spreadsheets: it is written
with a leading apostrophe (the OWASP rule for CSV injection)."""


def csv_cell(value: object) -> object:
    """A summary value as a CSV cell: None empty, formula-like text defused, numbers as they are."""
    if value is None:
        return ""
    if isinstance(value, str) and value.startswith(FORMULA_PREFIXES):
        return "'" + value
    return value


def totals(result: BatchResult) -> dict[str, float | int]:
    """The totals of a run: inputs per status, wall time, throughput."""
    out: dict[str, float | int] = {"inputs": len(result.rows)}
    out.update({s: result.count(s) for s in STATUSES})
    out.update(
        seconds=result.seconds, scenes_per_minute=result.scenes_per_minute,
        failures=result.failures,
    )
    return out


def _columns(rows: list[Row]) -> list[str]:
    cols = list(empty_row("").keys())
    for row in rows:  # stages an exporter may add beyond the usual four
        cols += [k for k in row if k not in cols]
    return cols


def write_summary(result: BatchResult, out_root: Path, options: BatchOptions | None = None) -> None:
    """Write ``out_root/summary.csv`` (one line per input) and ``summary.json`` (rows + totals)."""
    cols = _columns(result.rows)
    tmp_csv = out_root / (SUMMARY_CSV + ".tmp")
    with open(tmp_csv, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=cols)
        writer.writeheader()
        for row in result.rows:
            writer.writerow({c: csv_cell(row.get(c)) for c in cols})
    os.replace(tmp_csv, out_root / SUMMARY_CSV)
    doc = {
        "version": 1,
        "generator": f"cast-sim {__version__}",
        "engine": "local pool" if options is None or options.ray is None else f"ray ({options.ray})",
        "totals": totals(result),
        "rows": [{c: row.get(c) for c in cols} for row in result.rows],
    }
    tmp_json = out_root / (SUMMARY_JSON + ".tmp")
    tmp_json.write_text(json.dumps(doc, indent=2))
    os.replace(tmp_json, out_root / SUMMARY_JSON)


def _fmt(value: float | None, spec: str) -> str:
    return "-" if value is None else format(value, spec)


def render_summary(result: BatchResult, *, max_rows: int = 50) -> Table:
    """A rich table: one line per input (failures first when there are many) and the totals."""
    table = Table(title=f"batch: {len(result.rows)} inputs -> {escape(str(result.out_root))}")
    for col, justify in (
        ("scene", "left"), ("status", "left"), ("objects", "right"), ("mujoco", "right"),
        ("pybullet", "right"), ("seconds", "right"), ("error", "left"),
    ):
        table.add_column(col, justify=justify, overflow="fold")
    rows = sorted(result.rows, key=lambda r: r["status"] != "failed")
    style = {"done": "green", "skipped": "cyan", "failed": "red"}
    for row in rows[:max_rows]:
        table.add_row(
            escape(row["name"]), f"[{style[row['status']]}]{row['status']}[/]",
            "-" if row.get("objects") is None else str(row["objects"]),
            _fmt(row.get("stable_mujoco"), ".0%"), _fmt(row.get("stable_pybullet"), ".0%"),
            _fmt(row.get("seconds"), ".1f"), escape(row.get("error") or ""),
        )
    if len(rows) > max_rows:
        table.add_row(f"... {len(rows) - max_rows} more (see summary.csv)", "", "", "", "", "", "")
    t = totals(result)
    table.caption = (
        f"{t['done']} done, {t['skipped']} skipped, {t['failed']} failed in {t['seconds']:.1f} s: "
        f"{t['scenes_per_minute']:.2f} scenes per minute"
    )
    return table


class RichBatchProgress:
    """A rich progress bar over a batch; pass the instance as ``run_batch(progress=...)``.

    Usage::

        with RichBatchProgress(len(items)) as bar:
            result = run_batch(items, root, options, progress=bar)
    """

    def __init__(self, total: int, console: Console | None = None) -> None:
        self._progress = Progress(
            TextColumn("[bold]batch"), BarColumn(), MofNCompleteColumn(),
            TextColumn("{task.fields[last]}"), TimeElapsedColumn(), TimeRemainingColumn(),
            console=console, transient=False,
        )
        self._task = self._progress.add_task("batch", total=total, last="")
        self._failed = 0

    def __enter__(self) -> Self:
        self._progress.start()
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self._progress.stop()

    def __call__(self, row: Row, done: int, total: int) -> None:
        self._failed += row["status"] == "failed"
        last = escape(f"{row['name']}: {row['status']}") + (f" ({self._failed} failed)" if self._failed else "")
        self._progress.update(self._task, completed=done, total=total, last=last)
