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

from .base import ClosedExpectation, Closure, MomentSymbols
from .gaussian import GaussianClosure

__all__ = ["Mixture", "mixture_from_spec"]

_TESTS = ("curvature", "entropy", "none")
_DIRECTIONS = ("curvature", "eigen")


@dataclass(frozen=True)
class Mixture(Closure):
    r"""Options of the adaptive Gaussian-mixture propagation (`closure='mixture'`).

    Parameters
    ----------
    rule : str
        The cubature rule of each component's Gaussian closure (a name of
        [`parse_rule`][casmom.closures.sigma_points.parse_rule]: `'fifth'` (default), `'sr3'`,
        `'ut'`, `'gh3'`, ... or `'isserlis'` for polynomial models only). Smaller components
        make a low-degree rule more accurate: `'sr3'` is 6x cheaper than `'fifth'` for
        $n = 6$.
    max_components : int
        Cap on the number of components ($\ge 1$; 1 is the Gaussian closure).
    threshold : float
        A component is split when its nonlinearity measure $\nu$ exceeds this
        ([`casmom.mixture.nonlinearity`][casmom.mixture.nonlinearity]; $\nu$ is the curvature
        displacement of the component's mean over the test horizon in units of its linearly
        propagated standard deviation for `test='curvature'`, or the entropy-rate mismatch
        times the horizon for `test='entropy'`). Lower: more components, more accurate.
    split : int
        Pieces per split, 3 or 5 ([`casmom.mixture.splits`][casmom.mixture.splits]). 5 shrinks
        the split direction's variance more per split: to $s^2 = 0.196$ of the parent's,
        against 0.451 for 3.
    test : {'curvature', 'entropy', 'none'}
        `'curvature'` (flow curvature along the covariance's principal directions, Kulik &
        LeGrand 2024-style, default), `'entropy'` (DeMars, Bishop & Jah 2013: closure vs
        linearized entropy rate; blind to divergence-free and constant-divergence drifts,
        see docs/mixture.md) or `'none'` (no adaptive splitting: propagate the initial
        mixture as given).
    direction : {'curvature', 'eigen'}
        `'curvature'` (the principal direction of the covariance along which the flow bends
        most, default) or `'eigen'` (the largest eigenvector, DeMars 2013).
    horizon : float or None
        Look-ahead time of the curvature test (default `None`: the test interval).
    check_every : int
        Output intervals between tests (default 1); the moments of all components are
        integrated in one CVODES call per test interval.
    merge : float or None
        Merge two components when the symmetric Mahalanobis distance of their means and the
        relative difference of their covariances are both below this (a moment-preserving
        merge; default `None`: never merge).
    initial_splits : int
        Split the initial Gaussian $N(\mu_0, \Sigma_0)$ at $t_0$ while the test fails, up to
        this many passes (default 4).

    Raises
    ------
    ValueError
        On an unknown rule, test or direction, or an option out of its range (the message
        names the option and what it accepts).
    TypeError
        If `rule` is not a string.

    Notes
    -----
    Weights are constant during propagation: they change only at splits and merges, both
    of which preserve the mean and covariance exactly.

    Examples
    --------
    >>> Mixture(max_components=16, split=5).component.name
    'gaussian'
    """

    #: Its own propagator (`casmom.mixture.propagate_mixture`): components split between solves.
    propagator: ClassVar[str] = "mixture"

    name: str = "mixture"
    rule: str = "fifth"
    max_components: int = 64
    threshold: float = 0.05
    split: int = 3
    test: Literal["curvature", "entropy", "none"] = "curvature"
    direction: Literal["curvature", "eigen"] = "curvature"
    horizon: float | None = None
    check_every: int = 1
    merge: float | None = None
    initial_splits: int = 4

    def __post_init__(self) -> None:
        if not isinstance(self.rule, str):
            raise TypeError(f"Mixture(rule=...) must be a rule name such as 'fifth' or 'sr3', got {self.rule!r}")
        try:
            GaussianClosure.from_name(self.rule)
        except (ValueError, TypeError) as exc:
            raise ValueError(f"Mixture(rule={self.rule!r}): {exc}") from None
        for name, lo in (("max_components", 1), ("check_every", 1), ("initial_splits", 0)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < lo:
                raise ValueError(f"Mixture({name}=...) must be an int >= {lo}, got {v!r}")
        if isinstance(self.threshold, bool) or not isinstance(self.threshold, (int, float)) or not self.threshold > 0:
            raise ValueError(
                f"Mixture(threshold=...) must be a number > 0 (a smaller one splits more), got {self.threshold!r}"
            )
        if self.split not in (3, 5) or isinstance(self.split, bool):
            raise ValueError(f"Mixture(split=...) must be 3 or 5 (pieces per split), got {self.split!r}")
        if self.test not in _TESTS:
            raise ValueError(f"Mixture(test=...) must be one of {_TESTS}, got {self.test!r}")
        if self.direction not in _DIRECTIONS:
            raise ValueError(f"Mixture(direction=...) must be one of {_DIRECTIONS}, got {self.direction!r}")
        if self.horizon is not None and not (isinstance(self.horizon, (int, float)) and self.horizon > 0):
            raise ValueError(
                f"Mixture(horizon=...) must be a time > 0 or None (the test interval), got {self.horizon!r}"
            )
        if self.merge is not None and not (isinstance(self.merge, (int, float)) and self.merge > 0):
            raise ValueError(f"Mixture(merge=...) must be a number > 0 or None (never merge), got {self.merge!r}")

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
        (`rule=ut(alpha=1,beta=2)`); `none` is `None` only for the keys whose type admits
        it (`horizon`, `merge`), and the string `'none'` elsewhere (`test=none`).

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
    >>> mixture_from_spec("max_components=200,threshold=0.02,rule=sr3").max_components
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
