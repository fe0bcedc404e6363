"""The package version and the versions recorded in every result's metadata."""

from __future__ import annotations

import casadi as ca
import numpy as np

__all__ = ["__version__", "versions"]

__version__ = "0.1.0"


def versions() -> dict[str, str]:
    """What a result was computed with.

    Returns
    -------
    dict of str to str
        `{"casmom": ..., "casadi": ..., "numpy": ...}`, the versions of the three packages.
    """
    return {"casmom": __version__, "casadi": ca.__version__, "numpy": np.__version__}
