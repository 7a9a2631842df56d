"""The progress protocol of the stages: a callable taking one line, optionally able to count.

Every stage takes ``progress: Progress | None`` and calls it with a short line as each
step starts. A step that works through a known number of items (objects to decompose)
also calls :func:`report_count`, which a progress display that can draw a bar (the CLI's)
turns into one; plain callables ignore it.
"""

from __future__ import annotations

from collections.abc import Callable

Progress = Callable[[str], None]
"""Called with one line as each step starts."""


def _ignore(_message: str) -> None:
    pass


def or_silent(progress: Progress | None) -> Progress:
    """``progress``, or a callable that ignores every line when there is none."""
    return progress if progress is not None else _ignore


def report_count(progress: Progress | None, step: str, done: int, total: int) -> None:
    """Tell ``progress`` that ``done`` of ``total`` items of ``step`` are finished, if it can
    show that (it has a ``count(step, done, total)`` method); otherwise do nothing."""
    count = getattr(progress, "count", None)
    if callable(count):
        count(step, done, total)
