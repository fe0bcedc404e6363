r"""Moments inside optimization: the moment solution as a differentiable CasADi Function
([`moment_function`][casmom.design.function.moment_function]) and the chance constraints a
designer writes with its outputs ([`casmom.design.chance`][casmom.design.chance]).

A robust-design problem -- choose parameters that make a variance, an invariant's spread or
a probability bound small -- is then an ordinary `casadi.nlpsol` problem whose objective and
constraints are expressions of the moment function's outputs, with exact derivatives from
CVODES (`examples/robust_design.py`, docs/robust_design.md).
"""

from __future__ import annotations

from .chance import cantelli_lower as cantelli_lower
from .chance import cantelli_margin as cantelli_margin
from .chance import cantelli_upper as cantelli_upper
from .chance import energy_variance_bounds as energy_variance_bounds
from .chance import rate_bound as rate_bound
from .function import moment_function as moment_function
from .function import output_names as output_names
from .function import param_vector as param_vector

__all__ = [
    "moment_function", "param_vector", "output_names", "cantelli_upper", "cantelli_lower", "cantelli_margin",
    "rate_bound", "energy_variance_bounds",
]
