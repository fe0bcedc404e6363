"""Parameter sweeps of the moment ODE over product grids and zipped lists, with sensitivities.

``driver`` is the entry point; ``spec`` parses what is swept and output, ``kernel`` runs one
chunk, ``backends`` maps chunks over threads, processes or Dask, ``store`` checkpoints them,
``result`` labels the arrays, ``sensitivity`` differentiates the outputs.
"""

from __future__ import annotations

from .backends import Backend as Backend
from .backends import DaskBackend as DaskBackend
from .backends import LocalBackend as LocalBackend
from .driver import estimate_bytes as estimate_bytes
from .driver import sweep as sweep
from .result import SweepResult as SweepResult
from .result import plot_heatmap as plot_heatmap
from .result import plot_line as plot_line
from .spec import parse_output as parse_output

__all__ = [
    'sweep', 'estimate_bytes', 'Backend', 'LocalBackend', 'DaskBackend', 'SweepResult', 'plot_heatmap', 'plot_line',
    'parse_output',
]
