"""Adaptive Gaussian-mixture propagation (`closure='mixture'`, options
[`Mixture`][casmom.closures.mixture.Mixture]).

- [`casmom.mixture.splits`][casmom.mixture.splits]: the moment-preserving split library;
- [`casmom.mixture.nonlinearity`][casmom.mixture.nonlinearity]: the per-component tests, the
  time scales and the noise over a look-ahead;
- [`casmom.mixture.merges`][casmom.mixture.merges]: moment-preserving merges ranked by
  Runnalls' cost;
- [`casmom.mixture.state`][casmom.mixture.state]: a user's mixture and the laws of total
  (co)variance;
- [`casmom.mixture.propagate`][casmom.mixture.propagate]: the batched propagation that
  [`casmom.propagate`][casmom.propagate.propagate] calls (the mixture closure's propagator).
- [`casmom.mixture.history`][casmom.mixture.history]: the component history turned into the
  result (the mixture's moments, the components kept within a memory bound).
"""

from __future__ import annotations

from ..closures.mixture import Mixture as Mixture
from .splits import SPLITS as SPLITS
from .splits import UnivariateSplit as UnivariateSplit
from .splits import split_gaussian as split_gaussian
from .state import GaussianMixture as GaussianMixture

__all__ = [
    "Mixture", "GaussianMixture", "SPLITS", "UnivariateSplit", "split_gaussian",
]
