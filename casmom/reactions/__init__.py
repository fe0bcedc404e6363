"""Reaction networks: species, reactions with stoichiometry, propensities, system size.

From one :class:`ReactionNetwork`: the moment equations of the chemical master equation
(:meth:`~ReactionNetwork.cme`, an ``SDE`` with ``jumps``: exact for polynomial
propensities, closed by any closure), the chemical Langevin equation
(:meth:`~ReactionNetwork.cle`, an ``SDE`` for the Monte Carlo and the closures), and an
exact stochastic simulation (:meth:`~ReactionNetwork.ssa`, Gillespie's direct method,
vectorized over paths, seeded like the Monte Carlo).
"""

from __future__ import annotations

from .network import Reaction as Reaction
from .network import ReactionNetwork as ReactionNetwork
from .ssa import ssa as ssa

__all__ = ["Reaction", "ReactionNetwork", "ssa"]
