r"""Gaussian-mixture closure: the options of an adaptive Gaussian-mixture propagation.

The density is carried as

$$
p(x, t) \approx \sum_i w_i\,N\big(x;\ \mu_i(t), \Sigma_i(t)\big),
\qquad \mathbb{E}[\varphi(X)] \approx \sum_i w_i\,\mathbb{E}_i[\varphi].
$$

Each component is propagated with the Gaussian-closure moment ODE (this object's
[`expectation`][casmom.closures.mixture.Mixture.expectation] *is* that closure, so
`make_system(sde, Mixture())` builds the one component system all components share);
[`casmom.propagate`][casmom.propagate.propagate] sees the `Mixture` and propagates the
components together, testing each one between output times and splitting the ones the
dynamics bend ([`casmom.mixture`][casmom.mixture]).
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import ClassVar, Literal, get_args, get_type_hints

import casadi as ca
import numpy as np

from .base import ClosedExpectation, Closure, MomentSymbols
from .gaussian import GaussianClosure

__all__ = ["Mixture", "MixtureSettings", "mixture_from_spec"]

_TESTS = ("curvature", "entropy", "none")

@dataclass(frozen=True)
class MixtureSettings:
    r"""Every decision of the mixture propagation, derived from the one knob
    `Mixture.max_components` ([`Mixture.settings`][casmom.closures.mixture.Mixture.settings]);
    recorded in `Solution.meta['mixture']['settings']`.

    Attributes
    ----------
    max_components : int
        The cap $N$ (the budget).
    threshold : float
        A component is split when its curvature index exceeds this: $0.16 / \sqrt{N}$ (0.01 for
        the default budget). Splitting along a direction scales a component's index by
        $s$ to $s^2$ and $N$ components tile a two-dimensional spread with pieces
        $\propto N^{-1/2}$ of its size, so a budget four times larger resolves indices twice
        smaller.
    lookahead : float
        The look-ahead $H = \beta/\rho$ in units of the fastest local time scale $1/\rho$ of the
        components' flow ($\rho$ the largest $|\lambda(\partial f/\partial x)|$ at their points):
        $\beta = 1/2$, half a radian of the fastest rotation. A longer look-ahead sees slow
        bends earlier (Van der Pol at low noise: 1.0 % at t = 5 with $\beta = 1$, 3.0 % with
        1/2) but lets the noise of the look-ahead block splits that a slow, noisy case needs
        (the rigid body at ten times the paper's noise: 3.7 % at t = 100 against 1.9 %, where
        issue 22 asks for 2 %). Measured with `Cvodes()` against the 10^5-path Monte Carlo of
        `benchmarks/mixture_accuracy.py`.
    tests_per_lookahead : int
        The test interval is at most $H/8$: under noise the components are re-meshed (merged
        where the noise blurred them, split where the flow bends them) more often than they
        are cleared for. Measured as above: on the pendulum at Q = 0.05, tests every $H/4$
        leave 7.6 % in Var x1 at t = 20, every $H/8$ 4.0 % (the rigid body at ten times the
        paper's noise: 1.3 % and 1.9 %, a difference its Monte Carlo does not resolve).
    growth : float
        ...and at most $0.1 / \bar r$, $\bar r$ the components' mean relative growth rate
        ($\|P^{-1/2}\dot P P^{-1/2}\|$): a test before the noise or the flow has grown a
        component by a tenth.
    pieces : int
        Pieces per split: 3 (`casmom.mixture.splits.SPLITS`).
    passes : int
        Split passes at the initial time (the children of a split are tested again): 4.
        Later tests split once; the next test comes soon.
    own_share : float
        A component is split only where its own covariance holds at least a quarter of the
        spread tested along the split direction (the rest is the noise of the look-ahead,
        which a split does not remove): 1/4.
    merge_cost : float
        Pairs whose Runnalls cost per unit weight is below this always merge: 0.01 (the
        mixture's Kullback-Leibler divergence from its merged self is at most the cost times
        the weight merged, and no Fokker-Planck evolution increases it).
    room_cost : float
        While splits wait for room, pairs below this cost may merge to pay for them: 0.2 (less
        than the 0.23 of two fresh siblings of a 3-piece split: what was just split is not
        merged back).
    neighbours : int
        Merge candidates per component (its nearest others): 8.
    """

    max_components: int
    threshold: float
    lookahead: float
    tests_per_lookahead: int
    growth: float
    pieces: int
    passes: int
    own_share: float
    merge_cost: float
    room_cost: float
    neighbours: int


@dataclass(frozen=True)
class Mixture(Closure):
    r"""Options of the adaptive Gaussian-mixture propagation (`closure='mixture'`).

    One accuracy knob, the component budget: every other decision of the propagation (the
    split threshold, the look-ahead and test times, merging) is derived from it and from the
    model ([`settings`][casmom.closures.mixture.Mixture.settings], docs/mixture.md).

    Parameters
    ----------
    max_components : int
        The component budget $N$ ($\ge 1$; 1 is the Gaussian closure): more components, a
        finer mixture where the flow bends it; the cost grows about linearly with $N$. Its
        refinement (the error estimate) is the same mixture with $2N$.
    rule : str
        The cubature rule of each component's Gaussian closure (a name of
        [`parse_rule`][casmom.closures.sigma_points.parse_rule]: `'fifth'` (default), `'sr3'`,
        `'ut'`, `'gh3'`, ... or `'isserlis'` for polynomial models only).
    test : {'curvature', 'entropy', 'none'}
        `'curvature'` (the flow's curvature over the look-ahead along the principal
        directions of the spread each component will have, default), `'entropy'` (DeMars,
        Bishop & Jah 2013: closure vs linearized entropy rate; blind to divergence-free and
        constant-divergence drifts, see docs/mixture.md) or `'none'` (no splitting or merging:
        propagate the initial mixture as given).

    Raises
    ------
    ValueError
        On an unknown rule or test, or a budget that is not an int $\ge 1$ (the message names
        the option and what it accepts). A budget that does not fit in memory is refused by
        [`casmom.propagate`][casmom.propagate.propagate] before any work (`MemoryBudgetError`).
    TypeError
        If `rule` is not a string.

    Notes
    -----
    Weights are constant during propagation: they change only at splits and merges, both
    of which preserve the mean and covariance exactly.

    Examples
    --------
    >>> Mixture(max_components=16).settings(2).max_components
    16
    >>> Mixture().refinement(None).max_components
    512
    """

    #: Its own propagator (`casmom.mixture.propagate_mixture`): components split between solves.
    propagator: ClassVar[str] = "mixture"
    #: Its refinement (twice the budget) shares its error on the noisy oscillators (Closure).
    certified_by_refinement: ClassVar[bool] = False

    name: str = "mixture"
    max_components: int = 256
    rule: str = "fifth"
    test: Literal["curvature", "entropy", "none"] = "curvature"

    def __post_init__(self) -> None:
        if not isinstance(self.rule, str):
            raise TypeError(f"Mixture(rule=...) must be a rule name such as 'fifth' or 'sr3', got {self.rule!r}")
        try:
            GaussianClosure.from_name(self.rule)
        except (ValueError, TypeError) as exc:
            raise ValueError(f"Mixture(rule={self.rule!r}): {exc}") from None
        v = self.max_components
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or not v >= 1:
            raise ValueError(
                f"Mixture(max_components=...) must be an int >= 1 (the component budget; 1 is the Gaussian "
                f"closure, the default 256), got {v!r}"
            )
        object.__setattr__(self, "max_components", int(v))
        if self.test not in _TESTS:
            raise ValueError(f"Mixture(test=...) must be one of {_TESTS}, got {self.test!r}")

    def settings(self, n: int | None = None) -> MixtureSettings:
        r"""The propagation's decisions, derived from the budget (the attributes of
        [`MixtureSettings`][casmom.closures.mixture.MixtureSettings] say how and why; `n`, the
        state dimension, is accepted for symmetry and changes nothing)."""
        N = self.max_components
        return MixtureSettings(
            max_components=N,
            threshold=0.16 / N**0.5,
            lookahead=0.5,
            tests_per_lookahead=8,
            growth=0.1,
            pieces=3,
            passes=4,
            own_share=0.25,
            merge_cost=0.01,
            room_cost=0.2,
            neighbours=8,
        )

    def refinement(self, sde) -> Mixture:
        """The same mixture with twice the budget: the error estimate |refined - this|, the
        standard check of an adaptive method (`casmom.estimate`)."""
        return Mixture(max_components=2 * self.max_components, rule=self.rule, test=self.test)

    @property
    def component(self) -> GaussianClosure:
        """The Gaussian closure each component is propagated with."""
        return GaussianClosure.from_name(self.rule)

    def expectation(self, phi: ca.SX, sym: MomentSymbols, *, what: str) -> ClosedExpectation:
        r"""The component closure's $\mathbb{E}_i[\varphi]$ under $N(\mu_i, \Sigma_i)$: what each
        component's moment ODE needs (the mixture's expectation is
        $\sum_i w_i\,\mathbb{E}_i[\varphi]$)."""
        return self.component.expectation(phi, sym, what=what)

    def explain_failure(self, system, t0, t1, m0, p, advance):
        return self.component.explain_failure(system, t0, t1, m0, p, advance)

    @property
    def spec(self) -> str:
        """`'mixture'` with the options that differ from the defaults (`'mixture:max_components=9'`)."""
        changed = [f"{f.name}={getattr(self, f.name)}" for f in fields(self)
                   if f.name != "name" and getattr(self, f.name) != f.default]
        return "mixture" + (":" + ",".join(changed) if changed else "")

    def describe(self) -> dict:
        out = {f.name: getattr(self, f.name) for f in fields(self)}
        out["component"] = self.component.describe()
        return out


def mixture_from_spec(arg: str | None) -> Mixture:
    """The `Mixture` of a closure spec string (the CLI's `--closure mixture:...`).

    Parameters
    ----------
    arg : str or None
        The part after `'mixture:'`: empty or `None` for `Mixture()`, else
        `'key=value,key=value'` pairs of `Mixture`'s fields. Pairs are split at the commas
        outside parentheses, so a rule with options stays whole
        (`rule=ut(alpha=1,beta=2)`); `test=none` is the string `'none'` (no splitting).

    Returns
    -------
    Mixture

    Raises
    ------
    ValueError
        On a pair without `=`, an unknown or repeated key, unbalanced parentheses, or a
        value of the wrong type.

    Examples
    --------
    >>> mixture_from_spec("max_components=200,rule=sr3").max_components
    200
    >>> mixture_from_spec("test=none,rule=ut(alpha=1,beta=2)").test
    'none'
    """
    if not arg:
        return Mixture()
    known = {f.name: f for f in fields(Mixture) if f.name != "name"}
    kw = {}
    for item in _top_level_items(arg):
        key, eq, value = (s.strip() for s in item.partition("="))
        if not eq or key not in known:
            raise ValueError(
                f"closure 'mixture:{arg}': expected 'key=value' pairs separated by commas with keys "
                f"{sorted(known)}, got {item!r}"
            )
        if key in kw:
            raise ValueError(f"closure 'mixture:{arg}': {key} is given twice; give each option once")
        kw[key] = _parse_value(key, value)
    return Mixture(**kw)


def _top_level_items(arg: str) -> list[str]:
    """`arg` split at the commas outside parentheses: `'rule=ut(alpha=1,beta=2),split=5'` is
    two items, not three."""
    items, depth, start = [], 0, 0
    for i, ch in enumerate(arg):
        depth += (ch == "(") - (ch == ")")
        if depth < 0:
            break
        if ch == "," and depth == 0:
            items.append(arg[start:i])
            start = i + 1
    if depth != 0:
        raise ValueError(f"closure 'mixture:{arg}': unbalanced parentheses; write e.g. rule=ut(alpha=1,beta=2)")
    return items + [arg[start:]]


def _parse_value(key: str, value: str):
    """The value of option `key` from its text, by the type `Mixture` declares for it:
    `none` is None only where the type admits None; ints and floats parsed as such; the
    rest (rule, test, direction) kept as text for `Mixture` to check."""
    hint = get_type_hints(Mixture)[key]
    kinds = set(get_args(hint)) or {hint}
    if value.lower() == "none" and type(None) in kinds:
        return None
    for kind, what in ((int, "an integer"), (float, "a number")):
        if kind in kinds:
            try:
                return kind(value)
            except ValueError:
                extra = " or none" if type(None) in kinds else ""
                raise ValueError(f"closure option {key}={value!r} must be {what}{extra}") from None
    return value
