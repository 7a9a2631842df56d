"""The warnings collector: each message is logged once on the stage's logger and recorded in order."""

from __future__ import annotations

import logging

import pytest

from cast_sim.diagnostics import Diagnostics


def test_warn_logs_and_records_in_order(caplog: pytest.LogCaptureFixture) -> None:
    log = logging.getLogger("cast_sim.test_diagnostics")
    diag = Diagnostics(log)
    with caplog.at_level(logging.WARNING, logger=log.name):
        diag.warn("first")
        diag.warn("100% of it, %s kept")  # no %-formatting of the message itself
    assert diag.messages == ("first", "100% of it, %s kept")
    assert [(r.name, r.levelno, r.getMessage()) for r in caplog.records] == [
        (log.name, logging.WARNING, "first"), (log.name, logging.WARNING, "100% of it, %s kept")]


def test_record_and_extend_do_not_log_again(caplog: pytest.LogCaptureFixture) -> None:
    log = logging.getLogger("cast_sim.test_diagnostics")
    diag = Diagnostics(log)
    with caplog.at_level(logging.WARNING, logger=log.name):
        diag.record("a")
        diag.extend(["b", "c"])
        diag.warn("d")
    assert diag.messages == ("a", "b", "c", "d")
    assert [r.getMessage() for r in caplog.records] == ["d"]


def test_a_given_sink_receives_the_messages() -> None:
    sink = ["earlier"]
    diag = Diagnostics(logging.getLogger("cast_sim.test_diagnostics"), sink)
    diag.warn("later")
    assert sink == ["earlier", "later"]
    assert diag.messages == ("earlier", "later")
    assert isinstance(diag.messages, tuple)
