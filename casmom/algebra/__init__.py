"""Symbolic algebra under the closures: polynomial degrees of SX expressions, multi-indices,
moments <-> cumulants, polynomials in a multi-index basis, and the one walker of CasADi's SX
instruction list they (and the Monte Carlo code generators) read graphs with (`.sxgraph`).
"""

from __future__ import annotations

from .polynomial import polynomial_degree as polynomial_degree
from .polynomial import polynomial_degrees as polynomial_degrees

__all__ = ['polynomial_degree', 'polynomial_degrees']
