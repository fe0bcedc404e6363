"""A reaction network and the two processes it defines: the master equation (jumps) and
its Langevin approximation (a diffusion)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from math import prod

import casadi as ca
import numpy as np

from ..sde import SDE, Param
from .ssa import ssa

__all__ = ["Reaction", "ReactionNetwork"]


@dataclass(frozen=True)
class Reaction:
    r"""One reaction $\sum_i \nu_i X_i \to \sum_i \nu'_i X_i$ at rate $k$.

    Parameters
    ----------
    reactants, products : mapping of str to int
        Species name $\to$ count $\nu_i$ (resp. $\nu'_i$), any non-negative integers (e.g.
        `{"A": 2}` for $2A$).
    rate : float or str or casadi.SX
        $k$: a number, a parameter name of the network, or a CasADi expression of the
        parameters.
    propensity : callable, optional
        Replaces mass action (e.g. a Hill function): a function `(species, params) -> SX` of
        two mappings (species name $\to$ its symbol, parameter name $\to$ its symbol).
    name : str
        A label for messages.

    Raises
    ------
    ValueError
        If a count is not a non-negative integer.

    Notes
    -----
    By default the propensity is mass action on molecule numbers with system size
    $\Omega$:

    $$
    a(x) = k\,\Omega^{1 - o} \prod_i x_i (x_i - 1) \cdots (x_i - \nu_i + 1),
    \qquad o = \sum_i \nu_i .
    $$
    """

    reactants: Mapping[str, int]
    products: Mapping[str, int]
    rate: object
    propensity: object = None
    name: str = ""

    def __post_init__(self) -> None:
        for side, counts in (("reactants", self.reactants), ("products", self.products)):
            for sp, c in dict(counts).items():
                if isinstance(c, bool) or not isinstance(c, (int, np.integer)) or c < 0:
                    raise ValueError(f"Reaction {self.name or ''} {side}[{sp!r}] must be a non-negative int, got {c!r}")


@dataclass(frozen=True, eq=False)
class ReactionNetwork:
    r"""Species, reactions, parameters and the system size.

    Parameters
    ----------
    species : sequence of str
        Unique species names; the state $x$ (`state`) holds their molecule numbers in this
        order.
    reactions : sequence of Reaction
        At least one; every species they name must be declared.
    params : sequence of Param
        The parameters rates and propensities refer to.
    omega : float or str or None
        The system size $\Omega$: a number, a parameter name, or `None` for 1.
    name : str
        Used in the names of the processes (`"<name> (CME)"`, `"<name> (CLE)"`).

    Raises
    ------
    ValueError
        Duplicate or unknown species, no reactions.

    Notes
    -----
    `stoichiometry` is the $(n, R)$ integer matrix $S$ with $S_{:,r} = \nu'_r - \nu_r$, and
    `propensities()` the vector $a(x)$ of the $R$ reactions.
    """

    species: Sequence[str]
    reactions: Sequence[Reaction]
    params: Sequence[Param] = ()
    omega: object = None
    name: str = "network"
    state: ca.SX = field(init=False)

    def __post_init__(self) -> None:
        species = tuple(self.species)
        if len(set(species)) != len(species) or not species:
            raise ValueError(f"ReactionNetwork species must be unique names, got {species}")
        if not self.reactions:
            raise ValueError("ReactionNetwork needs at least one reaction")
        for r in self.reactions:
            unknown = (set(r.reactants) | set(r.products)) - set(species)
            if unknown:
                raise ValueError(f"reaction {r.name or r}: unknown species {sorted(unknown)}; declared {species}")
        object.__setattr__(self, "species", species)
        object.__setattr__(self, "reactions", tuple(self.reactions))
        object.__setattr__(self, "params", tuple(self.params))
        object.__setattr__(self, "state", ca.SX.sym("x", len(species)))

    # -- structure -------------------------------------------------------------------------
    @property
    def n(self) -> int:
        return len(self.species)

    @property
    def stoichiometry(self) -> np.ndarray:
        """$S$, (n, R): the net change of each species in each reaction."""
        S = np.zeros((self.n, len(self.reactions)), dtype=int)
        for k, r in enumerate(self.reactions):
            for i, sp in enumerate(self.species):
                S[i, k] = int(r.products.get(sp, 0)) - int(r.reactants.get(sp, 0))
        return S

    def _value(self, v) -> ca.SX:
        if isinstance(v, str):
            for p in self.params:
                if p.name == v:
                    return p.symbol
            raise ValueError(f"{self.name}: unknown parameter {v!r}; declared {[p.name for p in self.params]}")
        return ca.SX(v)

    def propensities(self) -> ca.SX:
        """$a(x)$, (R, 1): each reaction's propensity (mass action unless the reaction gives one).

        Raises
        ------
        TypeError
            If a reaction's `propensity` is not callable.
        ValueError
            If a rate names an undeclared parameter.
        """
        x = self.state
        omega = ca.SX(1) if self.omega is None else self._value(self.omega)
        out = []
        for r in self.reactions:
            if r.propensity is not None:
                if not callable(r.propensity):
                    raise TypeError(
                        f"reaction {r.name or r}: propensity must be a function (species, params) -> SX, "
                        f"got {type(r.propensity).__name__}"
                    )
                species = {sp: x[i] for i, sp in enumerate(self.species)}
                params = {p.name: p.symbol for p in self.params}
                out.append(ca.SX(r.propensity(species, params)))
                continue
            order = sum(int(c) for c in r.reactants.values())
            terms = [x[self.species.index(sp)] - j for sp, c in r.reactants.items() for j in range(int(c))]
            out.append(self._value(r.rate) * omega ** (1 - order) * prod(terms, start=ca.SX(1)))
        return ca.vertcat(*out)

    # -- the two processes -----------------------------------------------------------------
    def cme(self, *, invariants: Mapping[str, ca.SX] | None = None) -> SDE:
        """The chemical master equation as a jump process.

        Its moment equations (through [`make_system`][casmom.moments.make_system]) are the
        master equation's, exact for polynomial propensities up to the closure of the moments
        above the tracked order.

        Parameters
        ----------
        invariants : mapping of str to casadi.SX, optional
            Passed to the [`SDE`][casmom.sde.SDE].

        Returns
        -------
        SDE
            With `jumps` $(S_{:,r}, a_r)$, states named after the species.
        """
        a = self.propensities()
        S = self.stoichiometry
        jumps = tuple((S[:, r], a[r]) for r in range(S.shape[1]))
        return SDE(self.state, None, params=self.params, jumps=jumps, state_names=self.species,
                   name=f"{self.name} (CME)", invariants=dict(invariants or {}))

    def cle(self, *, invariants: Mapping[str, ca.SX] | None = None, count_clipped: bool = False) -> SDE:
        r"""The chemical Langevin equation

        $$
        dx = S a(x)\,dt + S \operatorname{diag}\big(\sqrt{a(x)}\big)\,dB .
        $$

        Its `diffusion_matrix` is the polynomial $S \operatorname{diag}(a) S^\top$ (what every
        closure uses); its $g$ takes $\sqrt{\max(a, 0)}$, so the Monte Carlo can sample states
        where the approximation drives a propensity below zero (where the CLE itself is
        undefined: such paths are an artefact of the approximation, not of the network).

        Parameters
        ----------
        invariants : mapping of str to casadi.SX, optional
            Passed to the [`SDE`][casmom.sde.SDE].
        count_clipped : bool
            For the Monte Carlo: one more state, `clipped`, with
            $\dot c = \#\{r : a_r(x) < 0\}$ and no noise, so that `E[clipped](t)` of
            `casmom.monte_carlo` is the expected time (per path, summed over reactions) during
            which a propensity was negative and clipped to zero up to $t$: how far the paths
            left the region where the Langevin equation is defined. Not for the closures
            (the counter is not polynomial).

        Returns
        -------
        SDE
        """
        a = self.propensities()
        S = ca.DM(self.stoichiometry)
        g = ca.mtimes(S, ca.diag(ca.sqrt(ca.fmax(a, 0))))
        D = ca.mtimes([S, ca.diag(a), S.T])
        f = ca.mtimes(S, a)
        x, names = self.state, self.species
        if count_clipped:
            c = ca.SX.sym("clipped")
            x, names = ca.vertcat(x, c), (*names, "clipped")
            f = ca.vertcat(f, sum((ca.if_else(a[r] < 0, 1, 0) for r in range(a.numel())), ca.SX(0)))
            g = ca.vertcat(g, ca.SX.zeros(1, g.shape[1]))
            D = ca.diagcat(D, ca.SX(0))
        return SDE(x, f, g, params=self.params, diffusion_matrix=D, state_names=names,
                   name=f"{self.name} (CLE)", invariants=dict(invariants or {}))

    def ssa(self, t, *, x0, samples: int, seed: int, params: Mapping[str, object] | None = None,
            max_events: int = 10**8):
        """Exact stochastic simulation (Gillespie's direct method): [`ssa`][casmom.reactions.ssa.ssa]
        of this network, with the same arguments."""
        return ssa(self, t, x0=x0, samples=samples, seed=seed, params=params, max_events=max_events)
