"""Optional learned backends (the ``cast-sim[learned]`` extra).

Nothing in the core package imports from here at module level; every backend
imports its heavy dependency (transformers, moge, a generator package) inside
the function that needs it and raises :class:`~cast_sim.errors.BackendError`
with an install hint when it is missing. The VLM relation graph needs only the
standard library and Pillow.
"""

from __future__ import annotations

import importlib
from types import ModuleType

from cast_sim.errors import BackendError

INSTALL_HINT = "pip install 'cast-sim[learned]'"


def require(module: str, what: str, hint: str = INSTALL_HINT) -> ModuleType:
    """Import ``module`` or raise a BackendError naming the backend and how to install it.

    Args:
        module: Importable module name (``transformers``, ``moge.model.v2``).
        what: The backend that needs it, for the message.
        hint: The install command to suggest.
    """
    try:
        return importlib.import_module(module)
    except ImportError as e:
        raise BackendError(f"{what} needs the Python package {module!r} ({e}); install it with: {hint}") from None
