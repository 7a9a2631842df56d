"""Packages whose names load on first use: ``import cast_sim.export`` stays cheap until a
name of it is used (the CLI builds every command's options, and a bad input fails, before
trimesh, MuJoCo or torch load).

    __getattr__, __dir__ = lazy_names(__name__, {"export": "cast_sim.export.stage", ...})
"""

from __future__ import annotations

import importlib
import sys
from collections.abc import Callable, Mapping
from typing import Any


def lazy_names(package: str, home: Mapping[str, str]) -> tuple[Callable[[str], Any], Callable[[], list[str]]]:
    """The module ``__getattr__`` and ``__dir__`` of ``package``: each name of ``home`` is
    imported from its module the first time it is read, then kept in the package; ``dir``
    lists those names and the package's ``__all__``."""

    def __getattr__(name: str) -> Any:
        if name in home:
            value = getattr(importlib.import_module(home[name]), name)
            setattr(sys.modules[package], name, value)
            return value
        raise AttributeError(f"module {package!r} has no attribute {name!r}")

    def __dir__() -> list[str]:
        return sorted(set(home) | set(getattr(sys.modules[package], "__all__", ())))

    return __getattr__, __dir__
