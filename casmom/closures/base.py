r"""What a closure is: a rule turning $\mathbb{E}[\varphi(X)]$ into a function of tracked moments."""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import ClassVar, Literal

import casadi as ca

from ..algebra.polynomial import polynomial_degrees

__all__ = ["Closure", "ClosedExpectation", "Exactness", "MomentSymbols", "Realizability", "is_polynomial_model"]

Exactness = Literal["exact", "exact_if_gaussian", "approximate"]
"""How an expectation was closed.

``exact``: the integrand has degree <= 2 in ``x``, so ``E[phi]`` depends on the first
two moments only, whatever the distribution; ``exact_if_gaussian``: a polynomial whose
expectation was taken exactly under ``N(mu, Sigma)``; ``approximate``: anything else.
"""

_ORDER = {"exact": 0, "exact_if_gaussian": 1, "approximate": 2}


def worst(a: Exactness, b: Exactness) -> Exactness:
    """The weaker of two exactness levels."""
    return a if _ORDER[a] >= _ORDER[b] else b


def is_polynomial_model(sde) -> bool:
    """True when the drift ``f``, the diffusion ``D = g Q g^T``, every invariant and every
    derived quadrature integrand of ``sde`` are polynomials in the state: what a cumulant
    closure needs (its moment hierarchy is then a finite set of polynomial equations)."""
    x = sde.state
    exprs = [sde.drift, ca.vec(sde.diffusion_matrix), *sde.invariants.values()]
    exprs += [phi for item in sde.derived for phi in item.quadratures().values()]
    return all(d is not None for e in exprs for d in polynomial_degrees(ca.vec(ca.SX(e)), x))


@dataclass(frozen=True)
class Realizability:
    """A test that tracked moments are those of some distribution: ``matrix(m)`` (a CasADi
    Function of the packed moments ``m``) is symmetric and positive semi-definite for every
    realizable ``m``; ``label`` names it in messages (e.g. ``'moment matrix of the monomials
    of degree <= 2'``)."""

    label: str
    matrix: ca.Function


@dataclass(frozen=True)
class MomentSymbols:
    """The symbols a closure may use: the state `x`, the mean `mu` $(n, 1)$ and the covariance `Sigma` $(n, n)$."""

    x: ca.SX
    mu: ca.SX
    Sigma: ca.SX


@dataclass(frozen=True)
class ClosedExpectation:
    r"""A closed expectation, entry by entry.

    Attributes
    ----------
    value : casadi.SX
        `value[i]` approximates $\mathbb{E}[\operatorname{vec}(\varphi)_i]$ in the tracked moments.
    exactness : tuple of str
        `exactness[i]`: `'exact'` (degree $\le 2$: any law), `'exact_if_gaussian'` or `'approximate'`.
    degree : tuple of int or None
        The integrand's polynomial degree in $x$ (`None`: not a polynomial).
    rule : str
        The method.
    rules : tuple of str, optional
        The method of each entry, when the closure mixes an exact series with a cubature rule
        (e.g. `'isserlis'` or `'fifth (degree 5, 73 points)'`).
    """

    value: ca.SX
    exactness: tuple[Exactness, ...]
    degree: tuple[int | None, ...]
    rule: str
    rules: tuple[str, ...] = ()


class Closure(ABC):
    """Abstract closure.  Subclasses are small frozen dataclasses with a `name`."""

    name: str

    @abstractmethod
    def expectation(self, phi: ca.SX, sym: MomentSymbols, *, what: str) -> ClosedExpectation:
        r"""Approximate $\mathbb{E}[\operatorname{vec}(\varphi(X))]$ in terms of `sym.mu`, `sym.Sigma`.

        Parameters
        ----------
        phi : casadi.SX
            The integrand, in `sym.x` and any other symbols (parameters, time, the mean).
        sym : MomentSymbols
            The state, mean and covariance symbols.
        what : str
            Names the equation, for error messages.

        Returns
        -------
        ClosedExpectation
        """

    def describe(self) -> dict:
        return {"name": self.name}

    @property
    def spec(self) -> str:
        """The closure's name as a user would pass it (`'cumulant:4'`, `'gaussian'`): how
        messages name it."""
        d = self.describe()
        return str(d.get("spec", d.get("name", self.name)))

    #: How a system closed by this closure is propagated, a key of casmom.propagate's
    #: propagators: ``'moment_ode'`` (the default: the closed moment ODE in one CVODES solve
    #: over the grid) or another strategy (the Gaussian mixture's ``'mixture'``: many
    #: components, split and merged between solves).  Whatever needs a single CVODES solve
    #: (a sweep, the C export, a differentiable moment function) asks `one_solve`.
    propagator: ClassVar[str] = "moment_ode"

    #: Whether `closure='auto'` may certify this closure on its refinement alone (the estimate
    #: at most ``tol``).  False where calibration showed the refinement sharing the closure's
    #: error (the mixture: every budget 12.9-13.8 % off on Duffing where it estimates 2.3 %,
    #: benchmarks/calibrate_error.py): its sampled check is sized up (`SAMPLED_SOLE_SCALE`), and
    #: it is certified only when that check's upper confidence bound is at most ``tol``.
    certified_by_refinement: ClassVar[bool] = True

    @property
    def one_solve(self) -> bool:
        """Whether a solve under this closure is one CVODES integration of a fixed moment ODE
        (what a sweep, the C export and `casmom.moment_function` need)."""
        return self.propagator == "moment_ode"

    # -- extension points (defaults; a closure overrides what it can do better) -----------
    def explain_failure(self, system, t0: float, t1: float, m0, p, advance) -> str | None:
        """Why the moment ODE of `system` failed in `[t0, t1]` from the last good moments
        `m0` (`advance(t)` integrates from `t0` to `t`, or returns None where it
        fails), when the closure can tell (the Gaussian closure's sigma points leaving the
        model's domain); `None` leaves the diagnosis to the integrator's message."""
        return None

    def check_moments(self, t, mean, cov) -> str | None:
        """Whether propagated moments ``mean (nt, n)``, ``cov (nt, n, n)`` at ``t`` lie where
        the closure's assumed law exists (a log-normal or gamma law needs a positive mean):
        a message naming the first time they do not, or ``None``. Called by
        [`propagate`][casmom.propagate] on every solve (its first failure ends the solution there
        with ``status='not_realizable'``)."""
        return None

    def refinement(self, sde) -> Closure | str | None:
        """A closure expected to be closer to the truth than this one on ``sde`` (an object,
        or a registered name such as ``'linearized'``, resolved by ``resolve_closure``: a
        name keeps closure modules free of import cycles), solved alongside by
        [`propagate`][casmom.propagate] for its error estimate ``|refined - this|``
        (``Solution.error``); ``None`` (the default): no refinement known, no estimate.
        Overrides: ``cumulant:K -> cumulant:K+1`` (up to order 8); ``gaussian`` and
        ``linearized`` on a polynomial model -> ``cumulant:4``; on a non-polynomial one
        ``gaussian <-> linearized`` (a heuristic, see `estimator`)."""
        return None

    def estimator(self, sde) -> str:
        """How the error estimate against `refinement` should be read on ``sde``:
        ``'refinement'`` (a strictly better closure: ``|refined - this|`` estimates the error
        to first order) or ``'heuristic'`` (a different closure of similar order: the
        difference is a scale of the closure's error, not a bound).  Recorded in
        ``Solution.error.estimator``."""
        return "refinement"

    def realizability(self, system) -> Realizability | None:
        """A realizability test of the moments that ``system`` tracks under this closure,
        checked by [`propagate`][casmom.propagate] at every output time; its first failure gives
        ``status='not_realizable'``.  ``None`` (the default): the closure tracks only
        ``(mu, Sigma)`` and [`propagate`][casmom.propagate]'s covariance check is the whole test
        (its failure: ``'covariance_not_psd'``)."""
        return None
