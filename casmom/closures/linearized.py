"""Linearized closure: a second-order Taylor expansion of each integrand about the mean.

    E[phi(X)] ~= phi(mu) + 1/2 Sigma : phi_xx(mu)

This is the first two terms of the Gaussian series, and the lowest order that lets
the covariance feel the dynamics: for the covariance integrand ``f(x)(x-mu)^T`` it
gives ``A Sigma`` with ``A = f_x(mu)``, the classical linear covariance equation
``dSigma/dt = A Sigma + Sigma A^T + D``.  It needs no polynomial structure, and it is
exact for every integrand of degree <= 2, whatever the distribution: in particular
for linear drift with state-independent diffusion.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca

from ..algebra.polynomial import polynomial_degrees
from .base import ClosedExpectation, Closure, MomentSymbols, is_polynomial_model
from .cumulant import CumulantClosure
from .gaussian import GaussianClosure, gaussian_series

__all__ = ["LinearizedClosure"]


@dataclass(frozen=True)
class LinearizedClosure(Closure):
    """``E[phi(X)] ~= phi(mu) + 1/2 Sigma : phi_xx(mu)`` for any smooth integrand."""

    name: str = "linearized"

    def expectation(self, phi: ca.SX, sym: MomentSymbols, *, what: str) -> ClosedExpectation:
        degs = polynomial_degrees(phi, sym.x)
        value = gaussian_series(phi, sym, 1)
        exactness = tuple("exact" if d is not None and d <= 2 else "approximate" for d in degs)
        return ClosedExpectation(value, exactness, tuple(degs), "taylor2")

    def refinement(self, sde) -> Closure:
        """``cumulant:4`` on a polynomial model; otherwise the Gaussian closure (the full
        Gaussian expectation of which this closure is the second-order truncation)."""
        return CumulantClosure(4) if is_polynomial_model(sde) else GaussianClosure()
