"""Adaptive Gaussian-mixture propagation (``closure='mixture'``, options :class:`casmom.Mixture`).

:mod:`~casmom.mixture.splits` the moment-preserving split library,
:mod:`~casmom.mixture.nonlinearity` the per-component tests,
:mod:`~casmom.mixture.state` a user's mixture and the laws of total (co)variance,
:mod:`~casmom.mixture.propagate` the batched propagation that :func:`casmom.propagate` calls.
"""

from __future__ import annotations

from ..closures.mixture import Mixture as Mixture
from .propagate import propagate_mixture as propagate_mixture
from .propagate import wants_mixture as wants_mixture
from .splits import SPLITS as SPLITS
from .splits import UnivariateSplit as UnivariateSplit
from .splits import split_gaussian as split_gaussian
from .state import GaussianMixture as GaussianMixture

__all__ = [
    "Mixture", "GaussianMixture", "SPLITS", "UnivariateSplit", "split_gaussian", "propagate_mixture", "wants_mixture",
]
