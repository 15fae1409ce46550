"""The compiled extensions, where they were built, and the environment switch that turns them off.

The A* search, the Q-network's im2col kernels and the replay decoder are C extensions
(``pyproject.toml`` marks them optional: a machine whose compiler or CPU cannot build them
installs without them, with setuptools' warning at build time). Each has a pure Python or torch
path that gives the same results; ``CSWEEP_NO_EXT=1`` takes those paths even where the
extensions are built.
"""

from __future__ import annotations

import importlib
import os
from types import ModuleType

NO_EXT_VARIABLE = "CSWEEP_NO_EXT"


def extensions_disabled() -> bool:
    """Whether ``CSWEEP_NO_EXT=1`` asks for the pure paths."""
    return os.environ.get(NO_EXT_VARIABLE, "") == "1"


def compiled(name: str) -> ModuleType | None:
    """The compiled module ``name``, or None where it is not built or is turned off."""
    if extensions_disabled():
        return None
    try:
        return importlib.import_module(name)
    except ImportError:
        return None
