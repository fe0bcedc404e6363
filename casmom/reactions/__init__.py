r"""Reaction networks: species, reactions with stoichiometry, propensities, system size.

From one [`ReactionNetwork`][casmom.reactions.network.ReactionNetwork]: the moment equations
of the chemical master equation ([`cme`][casmom.reactions.network.ReactionNetwork.cme], an
`SDE` with `jumps`: exact for polynomial propensities, closed by any closure), the chemical
Langevin equation ([`cle`][casmom.reactions.network.ReactionNetwork.cle], an `SDE` for the
Monte Carlo and the closures), and an exact stochastic simulation
([`ssa`][casmom.reactions.ssa.ssa], Gillespie's direct method, vectorized over paths, seeded
like the Monte Carlo).

Examples
--------
A birth-death process $\varnothing \to A$ at rate $k$, $A \to \varnothing$ at rate $0.1$:

>>> import casadi as ca
>>> from casmom import Param
>>> from casmom.reactions import Reaction, ReactionNetwork
>>> k = Param("k", ca.SX.sym("k"), 1.0)
>>> net = ReactionNetwork(["A"], [Reaction({}, {"A": 1}, "k"), Reaction({"A": 1}, {}, 0.1)], params=(k,))
>>> net.stoichiometry.tolist()
[[1, -1]]
>>> net.cme().name
'network (CME)'
"""

from __future__ import annotations

from .fsp import FSPResult as FSPResult
from .fsp import fsp as fsp
from .network import Reaction as Reaction
from .network import ReactionNetwork as ReactionNetwork
from .ssa import ssa as ssa

__all__ = ["FSPResult", "Reaction", "ReactionNetwork", "fsp", "ssa"]
