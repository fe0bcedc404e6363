"""A reaction network and the two processes it defines: the master equation (jumps) and
its Langevin approximation (a diffusion)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from math import prod
from types import MappingProxyType

import casadi as ca
import numpy as np

from ..sde import SDE, Param
from .fsp import FSP_TOL, fsp
from .ssa import ssa
from .text import formula, parse_reactions

__all__ = ["Reaction", "ReactionNetwork"]


@dataclass(frozen=True)
class Reaction:
    r"""One reaction $\sum_i \nu_i X_i \to \sum_i \nu'_i X_i$ at rate $k$.

    Parameters
    ----------
    reactants, products : mapping of str to int
        Species name $\to$ count $\nu_i$ (resp. $\nu'_i$), any non-negative integers (e.g.
        `{"A": 2}` for $2A$).
    rate : float or str or casadi.SX, optional
        $k \ge 0$: a number, a parameter name of the network, or a CasADi expression of the
        parameters. Required unless `propensity` is given.
    propensity : callable, optional
        Replaces mass action (e.g. a Hill function): a function `(species, params) -> SX` of
        two mappings (species name $\to$ its symbol, parameter name $\to$ its symbol),
        returning one scalar, non-negative at every state the network can reach.
    name : str
        A label for messages (default: the reaction's formula, e.g. `'2 A -> B'`).

    Raises
    ------
    ValueError
        If a count is not a non-negative integer, a numeric rate is negative or not finite,
        or neither (or both of) `rate` and `propensity` are given.
    TypeError
        If `rate` is not a number, a name or an expression, or `propensity` is not callable.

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
    rate: object = None
    propensity: object = None
    name: str = ""

    def __post_init__(self) -> None:
        for side in ("reactants", "products"):
            counts = getattr(self, side)
            if not isinstance(counts, Mapping):
                raise TypeError(
                    f"Reaction {side} must be a mapping species name -> count, e.g. {{'A': 2}}, got {counts!r}"
                )
            for sp, c in counts.items():
                if not isinstance(sp, str) or not sp:
                    raise TypeError(f"Reaction {side}: species names must be non-empty strings, got {sp!r}")
                if isinstance(c, bool) or not isinstance(c, (int, np.integer)) or c < 0:
                    raise ValueError(f"Reaction {self.name or ''} {side}[{sp!r}] must be a non-negative int, got {c!r}")
            object.__setattr__(self, side, MappingProxyType({sp: int(c) for sp, c in counts.items() if c}))
        if self.propensity is not None:
            if not callable(self.propensity):
                raise TypeError(
                    f"reaction {self.label!r}: propensity must be a function (species, params) -> SX, "
                    f"got {type(self.propensity).__name__}"
                )
            if self.rate is not None:
                raise ValueError(
                    f"reaction {self.label!r}: give a rate (mass action) or a propensity, not both "
                    f"(rate={self.rate!r} would be ignored); fold the rate into the propensity"
                )
            return
        rate = self.rate
        if rate is None:
            raise ValueError(
                f"reaction {self.label!r} has neither a rate nor a propensity; pass rate=<number, parameter "
                f"name or expression> for mass action, or propensity=<function>"
            )
        if isinstance(rate, bool) or not isinstance(rate, (int, float, np.integer, np.floating, str, ca.SX)):
            raise TypeError(
                f"reaction {self.label!r}: rate must be a number, a parameter name or a casadi.SX expression of "
                f"the parameters, got {rate!r} ({type(rate).__name__})"
            )
        if isinstance(rate, str) and not rate.isidentifier():
            raise ValueError(f"reaction {self.label!r}: rate {rate!r} is not a parameter name (an identifier)")
        if isinstance(rate, (int, float, np.integer, np.floating)) and not (np.isfinite(rate) and rate >= 0):
            raise ValueError(
                f"reaction {self.label!r}: rate {rate!r} must be a finite number >= 0 (a rate constant); "
                f"reverse the reaction instead of negating its rate"
            )

    @property
    def formula(self) -> str:
        """The reaction written out, e.g. `'2 A + B -> C'` (`0` for no species): the text form's
        grammar ([`casmom.reactions.text`][casmom.reactions.text])."""
        return formula(self.reactants, self.products)

    @property
    def label(self) -> str:
        """`name`, or the formula when the reaction has no name: how messages name it."""
        return self.name or self.formula


@dataclass(frozen=True, eq=False)
class ReactionNetwork:
    r"""Species, reactions, parameters and the system size.

    Parameters
    ----------
    species : sequence of str
        Unique species names; the state $x$ (`state`) holds their molecule numbers in this
        order.
    reactions : sequence of Reaction
        At least one; every species they name must be declared, and each must change some
        species count.
    params : sequence of Param
        The parameters rates and propensities refer to. A parameter used as a rate is kept
        as `nonnegative` (and `omega`'s as `positive`), so a negative value is refused
        wherever it is given ([`Param.validate`][casmom.sde.Param.validate]).
    omega : float or str or None
        The system size $\Omega > 0$: a number, a parameter name, or `None` for 1.
    name : str
        Used in the names of the processes (`"<name> (CME)"`, `"<name> (CLE)"`).

    Raises
    ------
    ValueError
        Duplicate or unknown species, no reactions, a reaction that changes nothing, a rate
        naming an undeclared parameter, `omega <= 0`, a propensity that is not a scalar, uses
        undeclared symbols, or is negative or not finite where that is known without a state
        (a constant propensity; a rate expression at the parameters' defaults).
    TypeError
        A reaction that is not a `Reaction`, a parameter that is not a `Param`.

    Notes
    -----
    `stoichiometry` is the $(n, R)$ integer matrix $S$ with $S_{:,r} = \nu'_r - \nu_r$, and
    `propensities()` the vector $a(x)$ of the $R$ reactions. Propensities that depend on the
    state are checked where they are evaluated: by [`ssa`][casmom.reactions.ssa.ssa] at the
    initial state and at every event, by [`fsp`][casmom.reactions.fsp.fsp] at every state of
    its box.
    """

    species: Sequence[str]
    reactions: Sequence[Reaction]
    params: Sequence[Param] = ()
    omega: object = None
    name: str = "network"
    state: ca.SX = field(init=False)
    _a: ca.SX = field(init=False, repr=False)

    def __post_init__(self) -> None:
        species = tuple(self.species)
        if not species or len(set(species)) != len(species) or not all(isinstance(s, str) and s for s in species):
            raise ValueError(f"ReactionNetwork species must be unique non-empty names, got {species}")
        reactions = tuple(self.reactions)
        if not reactions:
            raise ValueError("ReactionNetwork needs at least one reaction")
        for k, r in enumerate(reactions):
            if not isinstance(r, Reaction):
                raise TypeError(f"ReactionNetwork reactions[{k}] must be a Reaction, got {type(r).__name__}")
            unknown = (set(r.reactants) | set(r.products)) - set(species)
            if unknown:
                raise ValueError(f"reaction {r.label!r}: unknown species {sorted(unknown)}; declared {species}")
            if all(r.products.get(sp, 0) == r.reactants.get(sp, 0) for sp in species):
                raise ValueError(
                    f"reaction {r.label!r} changes no species count (its products equal its reactants); "
                    f"remove it, or fix its products"
                )
        params = tuple(self.params)
        for p in params:
            if not isinstance(p, Param):
                raise TypeError(f"ReactionNetwork params must be casmom.Param objects, got {type(p).__name__}")
        names = [p.name for p in params]
        if len(set(names)) != len(names):
            dup = sorted({nm for nm in names if names.count(nm) > 1})
            raise ValueError(f"ReactionNetwork params: duplicate names {dup}")
        set_ = object.__setattr__
        set_(self, "species", species)
        set_(self, "reactions", reactions)
        set_(self, "params", _flag_params(params, reactions, self.omega, self.name))
        set_(self, "state", ca.SX.sym("x", len(species)))
        set_(self, "_a", self._build_propensities())

    @classmethod
    def from_text(cls, text: str, *, params: Mapping[str, float] | None = None, omega: float | str | None = None,
                  species: Sequence[str] | None = None, name: str = "network") -> ReactionNetwork:
        r"""A network written one reaction per line, as in Catalyst.jl.

        Parameters
        ----------
        text : str
            One reaction per line, `reactants -> products, rate`, or a reversible pair
            `reactants <-> products, forward rate, backward rate`; a side is `0` (nothing) or
            terms `2 A + B`; a rate is a parameter name or a number; `#` starts a comment
            (grammar: [`casmom.reactions.text`][casmom.reactions.text]).
        params : mapping of str to float, optional
            The value of every parameter the lines (and `omega`) name, and no other.
        omega : float or str, optional
            The system size $\Omega$: a number or a name in `params` (default 1).
        species : sequence of str, optional
            The species in the state's order (default: the order they first appear);
            must be exactly the species the lines name.
        name : str
            The network's name.

        Returns
        -------
        ReactionNetwork
            Reactions named by formula and line (`'2 A -> B (line 1)'`), one `Param` per
            name in `params` (rates `nonnegative`, `omega` `positive`).

        Raises
        ------
        ValueError
            Naming the line of a reaction that cannot be read or has a bad rate; a parameter
            a line names that `params` does not give, or one it gives that no line uses.

        Examples
        --------
        >>> from casmom.reactions import ReactionNetwork
        >>> net = ReactionNetwork.from_text(
        ...     "2 A -> B, k1\nB -> 2 A, k2\n0 -> A, k3\nA -> 0, k4",
        ...     params={"k1": 0.05, "k2": 0.2, "k3": 4.0, "k4": 0.1}, name="dimerization")
        >>> net.species, net.stoichiometry.tolist()
        (('A', 'B'), [[-2, 2, 1, -1], [1, -1, 0, 0]])
        >>> ReactionNetwork.from_text("A <-> B, 1.0, 2.0").reactions[1].label
        'B -> A (line 1)'
        """
        parsed = parse_reactions(text)
        values = dict(params or {})
        used: dict[str, int] = {}
        for r in parsed:
            if isinstance(r.rate, str):
                used.setdefault(r.rate, r.line)
        if isinstance(omega, str):
            used.setdefault(omega, 0)
        missing = [(nm, ln) for nm, ln in used.items() if nm not in values]
        if missing:
            nm, ln = missing[0]
            where = f"line {ln} ({next(r.text for r in parsed if r.line == ln)!r})" if ln else "omega"
            raise ValueError(
                f"from_text {where} names the parameter {nm!r}, which params= does not give; pass "
                f"params={{{nm!r}: <value>, ...}} (given: {sorted(values)})"
            )
        extra = sorted(set(values) - set(used))
        if extra:
            raise ValueError(f"from_text: params= gives {extra}, which no line (nor omega) uses; remove them or "
                             f"use them as rates")
        seen = list(dict.fromkeys(sp for r in parsed for sp in (*r.reactants, *r.products)))
        if species is not None:
            if sorted(species) != sorted(seen) or len(set(species)) != len(tuple(species)):
                raise ValueError(f"from_text: species={list(species)} must be exactly the species the lines name, "
                                 f"{seen}, each once")
            seen = list(species)
        prms = [Param(nm, ca.SX.sym(nm), values[nm]) for nm in used]
        reactions = []
        for r in parsed:
            try:
                reactions.append(Reaction(r.reactants, r.products, r.rate, name=r.name))
            except ValueError as exc:
                raise ValueError(f"from_text line {r.line} ({r.text!r}): {exc}") from None
        try:
            return cls(seen, reactions, params=prms, omega=omega, name=name)
        except ValueError as exc:
            raise ValueError(f"from_text: {exc}") from None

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

    def _value(self, v, what: str) -> ca.SX:
        if isinstance(v, str):
            for p in self.params:
                if p.name == v:
                    return p.symbol
            declared = [p.name for p in self.params]
            raise ValueError(f"{self.name}: {what} names the unknown parameter {v!r}; declared {declared}")
        return ca.SX(v)

    def propensities(self) -> ca.SX:
        """$a(x)$, (R, 1): each reaction's propensity (mass action unless the reaction gives one)."""
        return self._a

    def _build_propensities(self) -> ca.SX:
        """$a(x)$ built once and checked (see the class docstring's Raises)."""
        x = self.state
        if self.omega is not None and not isinstance(self.omega, str):
            if isinstance(self.omega, bool) or not isinstance(self.omega, (int, float, np.integer, np.floating)):
                raise TypeError(
                    f"{self.name}: omega must be a number > 0, a parameter name or None, got {self.omega!r}"
                )
            if not (np.isfinite(self.omega) and self.omega > 0):
                raise ValueError(
                    f"{self.name}: the system size omega must be a finite number > 0 (a volume times Avogadro's "
                    f"number), got {self.omega!r}"
                )
        omega = ca.SX(1) if self.omega is None else self._value(self.omega, "omega")
        species = {sp: x[i] for i, sp in enumerate(self.species)}
        psyms = {p.name: p.symbol for p in self.params}
        allowed = {s.element_hash() for s in ca.symvar(ca.vertcat(x, *[ca.vec(p.symbol) for p in self.params]))}
        out = []
        for r in self.reactions:
            if r.propensity is not None:
                try:
                    a = ca.SX(r.propensity(species, psyms))
                except KeyError as exc:
                    raise ValueError(
                        f"reaction {r.label!r}: its propensity asked for {exc.args[0]!r}, which is neither a species "
                        f"{list(self.species)} nor a parameter {list(psyms)}"
                    ) from None
                except (TypeError, NotImplementedError) as exc:
                    raise TypeError(
                        f"reaction {r.label!r}: its propensity must return a casadi.SX scalar of the species and "
                        f"parameter symbols ({type(exc).__name__}: {exc})"
                    ) from None
                if a.numel() != 1:
                    raise ValueError(
                        f"reaction {r.label!r}: the propensity must be one scalar, got shape {a.shape}; return the "
                        f"rate of this reaction only (one Reaction per propensity)"
                    )
                what, checked = "propensity", a  # its value is known without a state only if constant in x
            else:
                order = sum(r.reactants.values())
                terms = [x[self.species.index(sp)] - j for sp, c in r.reactants.items() for j in range(c)]
                k = self._value(r.rate, f"the rate of reaction {r.label!r}")
                a = k * omega ** (1 - order) * prod(terms, start=ca.SX(1))
                what, checked = "rate", k
            free = [str(s) for s in ca.symvar(a) if s.element_hash() not in allowed]
            if free:
                raise ValueError(
                    f"reaction {r.label!r}: its {what} uses undeclared symbols {free}; declare each as a Param of "
                    f"the network"
                )
            if not ca.depends_on(checked, x):
                value = self._at_defaults(checked)
                if value is not None and not (np.isfinite(value) and value >= 0):
                    raise ValueError(
                        f"reaction {r.label!r}: its {what} is {value!r} at the parameters' defaults; a {what} must be "
                        f"a finite number >= 0 (check its sign and the formula's domain)"
                    )
            out.append(a)
        return ca.vertcat(*out)

    def _at_defaults(self, expr: ca.SX) -> float | None:
        """A scalar expression of the parameters at their defaults (`None` if one has none)."""
        if any(p.default is None for p in self.params):
            return None
        sym = ca.vertcat(*[ca.vec(p.symbol) for p in self.params]) if self.params else ca.SX(0, 1)
        vals = np.concatenate([p.flat(p.default) for p in self.params]) if self.params else np.zeros(0)
        return float(ca.Function("at_defaults", [sym], [expr])(vals))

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
        why = ("its 'clipped' counter counts the propensities below zero, a step function no closure can take "
               "the expectation of: propagate cle() without count_clipped=True (or cme()), and sample this one "
               "with casmom.monte_carlo") if count_clipped else ""
        return SDE(x, f, g, params=self.params, diffusion_matrix=D, state_names=names,
                   name=f"{self.name} (CLE)", invariants=dict(invariants or {}), sampling_only=why)

    def ssa(self, t, *, x0, samples: int, seed: int, params: Mapping[str, object] | None = None,
            max_events: int = 10**8, memory_limit: float | None = None):
        """Exact stochastic simulation (Gillespie's direct method): [`ssa`][casmom.reactions.ssa.ssa]
        of this network, with the same arguments."""
        return ssa(self, t, x0=x0, samples=samples, seed=seed, params=params, max_events=max_events,
                   memory_limit=memory_limit)


    def fsp(self, t, *, x0, bounds: Sequence[int] | None = None, params: Mapping[str, object] | None = None,
            tol: float = FSP_TOL, method: str = "auto", memory_limit: float | None = None):
        """The master equation solved on a box of molecule numbers (finite state projection):
        [`fsp`][casmom.reactions.fsp.fsp] of this network, with the same arguments."""
        return fsp(self, t, x0=x0, bounds=bounds, params=params, tol=tol, method=method, memory_limit=memory_limit)

def _flag_params(params: tuple, reactions: tuple, omega, name: str) -> tuple:
    """`params` with each rate parameter marked `nonnegative` and omega's `positive`, so that
    every later value (defaults, `params=` of a solve or a simulation) is checked by
    `Param.validate` with a message that names the reaction."""
    declared = {p.name for p in params}
    uses: dict[str, list[str]] = {}
    for r in reactions:
        if isinstance(r.rate, str):
            if r.rate not in declared:
                raise ValueError(
                    f"{name}: the rate of reaction {r.label!r} names the unknown parameter {r.rate!r}; "
                    f"declared {sorted(declared)}"
                )
            uses.setdefault(r.rate, []).append(r.label)
    if isinstance(omega, str) and omega not in declared:
        raise ValueError(f"{name}: omega names the unknown parameter {omega!r}; declared {sorted(declared)}")
    out = []
    for p in params:
        if p.name == omega:
            p = replace(p, positive=True, description=p.description or "the system size omega")
        elif p.name in uses:
            labels = ", ".join(repr(lab) for lab in uses[p.name])
            p = replace(p, nonnegative=True, description=p.description or f"the rate of reaction {labels}")
        out.append(p)
    return tuple(out)
