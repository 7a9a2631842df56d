"""One collector of the warnings a stage logs and records (they end in scene.json).

A stage warns through :class:`Diagnostics`: the message goes to the stage's logger (so
the CLI prints it) and to the list of warnings the stage returns, in the order they were
given. A collector either owns its list or records into one its caller passes down (the
warnings of a stage's result, filled by its steps).
"""

from __future__ import annotations

import logging
from collections.abc import Iterable


class Diagnostics:
    """Warnings logged on ``logger`` and recorded, in order, into ``sink`` (a new list when None)."""

    def __init__(self, logger: logging.Logger, sink: list[str] | None = None) -> None:
        self._logger = logger
        self._messages = [] if sink is None else sink

    def warn(self, message: str) -> None:
        """Log ``message`` as a warning and record it."""
        self._logger.warning(message)
        self._messages.append(message)

    def record(self, message: str) -> None:
        """Record ``message`` without logging it (a warning its source has logged already)."""
        self._messages.append(message)

    def extend(self, messages: Iterable[str]) -> None:
        """Record ``messages`` (another collector's, or a step's) without logging them again."""
        self._messages.extend(messages)

    @property
    def messages(self) -> tuple[str, ...]:
        """The recorded messages, in order."""
        return tuple(self._messages)
