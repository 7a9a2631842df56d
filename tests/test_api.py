"""The pipeline glue: the optimiser's import is started early, in the background."""

from __future__ import annotations

import importlib
import sys
from pathlib import Path

import pytest

from cast_sim.api import _preload


def test_preload_imports_in_the_background_and_leaves_failures_to_the_stage(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    (tmp_path / "cast_sim_preload_ok.py").write_text("VALUE = 42\n")
    (tmp_path / "cast_sim_preload_bad.py").write_text("raise ImportError('missing dependency')\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    assert _preload("numpy") is None  # already imported: nothing to do
    ok = _preload("cast_sim_preload_ok")
    assert ok is not None
    ok.join(timeout=10)
    assert sys.modules["cast_sim_preload_ok"].VALUE == 42
    bad = _preload("cast_sim_preload_bad")
    assert bad is not None
    bad.join(timeout=10)  # the thread swallowed the error ...
    with pytest.raises(ImportError, match="missing dependency"):  # ... the stage's import raises it
        importlib.import_module("cast_sim_preload_bad")
    for name in ("cast_sim_preload_ok", "cast_sim_preload_bad"):
        sys.modules.pop(name, None)
