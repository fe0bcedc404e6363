"""Gaussian closure: expectations under ``X ~ N(mu, Sigma)``.

For a polynomial ``p`` of degree ``d`` the Gaussian expectation is the finite series

    E[p(X)] = (exp(1/2 Sigma : grad grad) p)(mu) = sum_{k <= d/2} (T^k p)(mu) / k!,
    T p := 1/2 sum_{ij} Sigma_ij d^2 p / dx_i dx_j,

exact term by term (Isserlis' theorem in operator form).  Non-polynomial integrands
are not supported by this closure yet (sigma-point rules come with the two-body work).
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca

from ..polynomial import polynomial_degrees
from .base import ClosedExpectation, Closure, MomentSymbols

__all__ = ["GaussianClosure", "gaussian_series"]


def _t_operator(vec: ca.SX, x: ca.SX, Sigma: ca.SX) -> ca.SX:
    """``T v = 1/2 sum_ij Sigma_ij d^2 v / dx_i dx_j`` for a column ``v`` (one Jacobian pass)."""
    js = ca.mtimes(ca.jacobian(vec, x), Sigma)
    acc = ca.SX.zeros(vec.shape[0], 1)
    for k in range(x.shape[0]):
        acc += ca.jacobian(js[:, k], x[k])
    return 0.5 * acc


def gaussian_series(phi: ca.SX, sym: MomentSymbols, kmax: int) -> ca.SX:
    """``sum_{k=0}^{kmax} (T^k vec(phi))(mu) / k!`` -- exact for degree <= 2*kmax+1."""
    v = ca.densify(ca.vec(ca.SX(phi)))
    total = v
    term = v
    fact = 1.0
    for k in range(1, kmax + 1):
        term = _t_operator(term, sym.x, sym.Sigma)
        fact *= k
        total = total + term / fact
    return ca.substitute(total, sym.x, sym.mu)


@dataclass(frozen=True)
class GaussianClosure(Closure):
    """``E[phi(X)]`` under ``X ~ N(mu, Sigma)``, exact for every polynomial integrand."""

    name: str = "gaussian"

    def expectation(self, phi: ca.SX, sym: MomentSymbols, *, what: str) -> ClosedExpectation:
        degs = polynomial_degrees(phi, sym.x)
        bad = [i for i, d in enumerate(degs) if d is None]
        if bad:
            raise ValueError(
                f"closure 'gaussian': the integrand of {what} (entry {bad[0]}) is not a polynomial "
                f"in the state, and sigma-point rules for non-polynomial integrands are not "
                f"available yet; use closure='linearized' (second-order Taylor about the mean)"
            )
        dmax = max(degs, default=0)
        value = gaussian_series(phi, sym, dmax // 2)
        exactness = tuple("exact" if d <= 2 else "exact_if_gaussian" for d in degs)
        return ClosedExpectation(value, exactness, tuple(degs), "isserlis")
