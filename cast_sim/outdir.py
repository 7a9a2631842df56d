"""Writing an output folder atomically: build it beside the target, then rename.

A failed run leaves nothing half-written: the temporary folder is removed and
the previous contents of the target (if any) are untouched.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path


@contextlib.contextmanager
def atomic_dir(target: str | Path, *, seed_from: str | Path | None = None) -> Iterator[Path]:
    """Yield a temporary folder in ``target``'s parent; on success it replaces ``target``.

    Args:
        target: The folder to produce.
        seed_from: Copy this folder's contents into the temporary folder first
            (used when a stage re-runs on an existing scene folder).
    """
    target = Path(target).resolve()
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{target.name}.tmp-", dir=target.parent))
    try:
        if seed_from is not None:
            shutil.copytree(seed_from, tmp, dirs_exist_ok=True)
        yield tmp
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    old = None
    if target.exists():
        old = target.parent / f".{target.name}.old-{os.getpid()}"
        os.replace(target, old)
    os.replace(tmp, target)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)
