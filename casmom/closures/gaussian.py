r"""Gaussian closure: expectations under $X \sim N(\mu, \Sigma)$.

Polynomial integrands get the exact Gaussian expectation, the finite series

$$
\mathbb{E}[p(X)] = \big(e^{T} p\big)(\mu) = \sum_{k \le d/2} \frac{(T^k p)(\mu)}{k!},
\qquad T p = \frac12 \sum_{ij} \Sigma_{ij}\,\frac{\partial^2 p}{\partial x_i\,\partial x_j},
$$

exact term by term (Isserlis' theorem in operator form; $d = \deg p$). Every other integrand
(gravity $r/|r|^3$, drag $e^{-h}$, ...) is integrated by a sigma-point or cubature `rule`
(`casmom.closures.sigma_points`) at the points $\mu + L\xi_i$ of a symbolic Cholesky factor
$L$ of $\Sigma$. The split is entry by entry: in one equation vector the polynomial entries
stay exact and only the others use the rule; `ClosedExpectation` says which is which.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import casadi as ca
import numpy as np

from ..algebra.hessian import hessian_contraction
from ..algebra.polynomial import polynomial_degrees
from .base import ClosedExpectation, Closure, MomentSymbols, is_polynomial_model
from .cumulant import CumulantClosure
from .sigma_points import FifthDegree, Rule, parse_rule, relative_pivots, rule_expectation, sigma_points

__all__ = ["GaussianClosure", "gaussian_series", "DEFAULT_RULE", "ISSERLIS"]

#: The default rule for non-polynomial integrands.  Fifth degree with 2n^2 + 1 points:
#: on the two-body study it reproduces a Gauss-Hermite order-4 closure (4096 points) to
#: within the CVODES tolerance, where the third-degree rules (2n, 2n+1 points) do not
#: (measurements in docs/two_body.md); 73 points for n = 6 keep the build under a second.
DEFAULT_RULE: Rule = FifthDegree()

#: Label of an entry closed by the exact series.
ISSERLIS = "isserlis"


def _t_operator(vec: ca.SX, x: ca.SX, Sigma: ca.SX) -> ca.SX:
    """`T v = 1/2 sum_ij Sigma_ij d^2 v / dx_i dx_j` for a column `v` (work proportional to the
    Hessians' nonzeros: `casmom.algebra.hessian.hessian_contraction`)."""
    return 0.5 * hessian_contraction(vec, x, Sigma)


def gaussian_series(phi: ca.SX, sym: MomentSymbols, kmax: int) -> ca.SX:
    r"""The truncated Gaussian series $\sum_{k=0}^{k_{\max}} (T^k \operatorname{vec}\varphi)(\mu) / k!$.

    Exact for an integrand of degree $\le 2k_{\max} + 1$ (see the module docstring for $T$).
    """
    v = ca.densify(ca.vec(ca.SX(phi)))
    total = v
    term = v
    fact = 1.0
    for k in range(1, kmax + 1):
        term = _t_operator(term, sym.x, sym.Sigma)
        fact *= k
        total = total + term / fact
    return ca.substitute(total, sym.x, sym.mu)


def _exactness(degree: int | None, by_rule: bool, rule: Rule | None) -> str:
    """Exactness of one entry: a polynomial of degree <= 2 needs only the first two moments
    (`exact`); a polynomial integrated exactly under N(mu, Sigma) -- by the series, or by
    a rule of at least its degree -- is `exact_if_gaussian`; everything else `approximate`."""
    if degree is None or (by_rule and degree > rule.degree):
        return "approximate"
    return "exact" if degree <= 2 else "exact_if_gaussian"


@dataclass(frozen=True)
class GaussianClosure(Closure):
    r"""$\mathbb{E}[\varphi(X)]$ under $X \sim N(\mu, \Sigma)$.

    Polynomial integrands: the exact series (`gaussian_series`). Others: the cubature `rule`.

    Parameters
    ----------
    rule : Rule or None
        The sigma-point / cubature rule for non-polynomial integrands; default `DEFAULT_RULE`,
        the fifth-degree rule. With `rule=None` a non-polynomial integrand is an error instead.
    polynomials : {'exact', 'rule'}
        `'exact'` (default) keeps the exact series for polynomial integrands; `'rule'` sends
        them through the rule too (the classical sigma-point moment propagation, exact only up
        to the rule's degree).

    Examples
    --------
    `GaussianClosure(rule=UnscentedTransform(alpha=1, beta=2, kappa=0))`, or by name
    `'gaussian:ut'`, `'gaussian:sr3'`, `'gaussian:fifth'`, `'gaussian:gh3'`,
    `'gaussian:isserlis'` (no rule).
    """

    name: str = "gaussian"
    rule: Rule | None = DEFAULT_RULE
    polynomials: Literal["exact", "rule"] = "exact"

    def __post_init__(self) -> None:
        if self.polynomials not in ("exact", "rule"):
            raise ValueError(
                f"GaussianClosure(polynomials=...) must be 'exact' (the Isserlis series) or 'rule' "
                f"(the sigma-point rule for every integrand), got {self.polynomials!r}"
            )
        if self.polynomials == "rule" and self.rule is None:
            raise ValueError("GaussianClosure(polynomials='rule') needs a rule; pass rule=FifthDegree() or similar")
        if self.rule is not None and not isinstance(self.rule, Rule):
            raise TypeError(
                f"GaussianClosure(rule=...) must be a sigma-point rule such as casmom.closures.sigma_points."
                f"FifthDegree() or SphericalRadial3(), or None (polynomial integrands only); "
                f"got {self.rule!r} ({type(self.rule).__name__})"
            )

    @classmethod
    def from_name(cls, arg: str | None) -> GaussianClosure:
        """`'gaussian'` -> default rule; `'gaussian:<rule>'` -> that rule (see
        `parse_rule`); `'gaussian:isserlis'` -> no rule."""
        if arg is None or arg == "":
            return cls()
        if arg.strip().lower() in (ISSERLIS, "none", "exact"):
            return cls(rule=None)
        return cls(rule=parse_rule(arg))

    def expectation(self, phi: ca.SX, sym: MomentSymbols, *, what: str) -> ClosedExpectation:
        v = ca.densify(ca.vec(ca.SX(phi)))
        degs = polynomial_degrees(v, sym.x)
        by_series = self.polynomials == "exact"
        poly = [i for i, d in enumerate(degs) if d is not None and by_series]
        other = [i for i, d in enumerate(degs) if d is None or not by_series]
        n = sym.x.shape[0]
        if other and self.rule is None:
            raise ValueError(
                f"closure 'gaussian' with rule=None: the integrand of {what} (entry {other[0]}) is not a "
                f"polynomial in the state, so its Gaussian expectation has no exact series; pass a "
                f"sigma-point rule (closure='gaussian' uses {DEFAULT_RULE.label(n)}; or 'gaussian:sr3', "
                f"'gaussian:ut', 'gaussian:gh3'), or use closure='linearized'"
            )
        entries: list[ca.SX | None] = [None] * len(degs)
        if poly:
            dmax = max(degs[i] for i in poly)
            vals = gaussian_series(v[poly], sym, dmax // 2)
            for k, i in enumerate(poly):
                entries[i] = vals[k]
        if other:
            vals = rule_expectation(v[other], sym.x, sym.mu, sym.Sigma, self.rule)
            for k, i in enumerate(other):
                entries[i] = vals[k]
        value = ca.vertcat(*entries) if entries else ca.SX(0, 1)
        label = self.rule.label(n) if other else ""
        rules = tuple(label if i in other else ISSERLIS for i in range(len(degs)))
        exactness = tuple(_exactness(d, r != ISSERLIS, self.rule) for d, r in zip(degs, rules, strict=True))
        summary = "+".join(dict.fromkeys(rules)) or ISSERLIS
        return ClosedExpectation(value, exactness, tuple(degs), summary, rules)

    @property
    def spec(self) -> str:
        """`'gaussian'` (the default rule), `'gaussian:<rule>'` or `'gaussian:isserlis'` (no rule);
        `polynomials='rule'` has no name (the object is the only way to ask for it)."""
        if self.rule is None:
            return "gaussian:isserlis"
        suffix = "" if self.rule == DEFAULT_RULE else f":{self.rule.spec}"
        return f"gaussian{suffix}" + (" (polynomials='rule')" if self.polynomials == "rule" else "")

    def describe(self) -> dict:
        return {
            "name": self.name,
            "polynomial_integrands": "isserlis (exact Gaussian expectation)" if self.polynomials == "exact" else "rule",
            "rule": None if self.rule is None else self.rule.describe(),
        }

    # -- error estimate, called by casmom.propagate ------------------------------------
    def refinement(self, sde) -> Closure | str:
        """A polynomial model: ``cumulant:4`` (the Gaussian closure is ``cumulant:2``; the
        fourth-order neglect keeps the third and fourth cumulants the Gaussian one drops).
        Otherwise ``'linearized'``: the difference between the full Gaussian expectation and
        its second-order Taylor truncation is the size of the terms of order > 2 in the
        integrands, a scale of what a Gaussian closure of a strongly nonlinear model gets
        wrong -- a heuristic (`estimator`); ``propagate(..., error_estimate='mixture')``
        refines it with the adaptive Gaussian mixture instead, at many times the cost."""
        return CumulantClosure(4) if is_polynomial_model(sde) else "linearized"

    def estimator(self, sde) -> str:
        return "refinement" if is_polynomial_model(sde) else "heuristic"

    # -- failure diagnosis, called by casmom.propagate when CVODES stops -------------
    def explain_failure(self, system, t0: float, t1: float, m0: np.ndarray, p: np.ndarray, advance) -> str | None:
        """Why the moment ODE stopped between `t0` and `t1`, if the sigma points explain it.

        `advance(t)` integrates from `(t0, m0)` to `t` and returns the moments, or
        `None` if that fails.  Bisects for the last time the moments are finite, then
        checks there (1) the Cholesky pivots of the covariance (a pivot through zero:
        the covariance is not positive definite at the sigma points) and (2) the drift at
        the sigma points (a model singularity, e.g. `r = 0` in the two-body problem).
        Returns `None` when neither applies (the caller then gives its generic cause).
        """
        uses_rule = any(getattr(e, "rule", ISSERLIS) not in (ISSERLIS, "") for e in getattr(system, "equations", ()))
        if self.rule is None or not uses_rule:
            return None  # no sigma points in this system (e.g. a polynomial model)
        lo, mlo, hi = t0, np.asarray(m0, float), t1
        if advance is not None:
            for _ in range(40):
                if hi - lo <= 1e-12 * max(1.0, abs(t1)):
                    break
                mid = 0.5 * (lo + hi)
                m = advance(mid)
                if m is not None and np.all(np.isfinite(m)):
                    lo, mlo = mid, m
                else:
                    hi = mid
        mean, cov, _ = system.unpack(mlo)
        mean, cov = mean[0], cov[0]
        piv = relative_pivots(cov)
        j = int(np.nanargmin(piv))
        # Just before the failure point a pivot heading through zero is tiny; a healthy
        # covariance has relative pivots of order one.
        if piv[j] < 1e-6:
            return (
                f"covariance not positive definite at the sigma points at t = {lo:.9g} (the moment ODE "
                f"cannot be continued past it): the Cholesky pivot of state {system.state_names[j]!r} fell to "
                f"{piv[j]:.3g} of its variance, and the {self.rule.label(system.n)} rule needs a "
                f"factor L with Sigma = L L^T; the Gaussian closure has left its domain here "
                f"(try a positive-weight rule such as 'gaussian:sr3', tighter tolerances, or a "
                f"higher-order closure)"
            )
        sde = system.sde
        X, _ = sigma_points(ca.DM(mean), ca.DM(cov), self.rule)
        fun = ca.Function("f", [sde.time, sde.state, sde.param_vector], [sde.drift, ca.vec(sde.diffusion)])
        X = np.array(ca.evalf(X))
        for i in range(X.shape[1]):
            f, g = (np.array(v, float) for v in fun(lo, X[:, i], p))
            if not (np.all(np.isfinite(f)) and np.all(np.isfinite(g))):
                return (
                    f"the model is not finite at sigma point {i} of the {self.rule.label(system.n)} rule, "
                    f"x = {np.array2string(X[:, i], precision=4)}, at t = {lo:.6g}: a singularity of the drift "
                    f"or diffusion (for the two-body model: r = 0)"
                )
        return None
