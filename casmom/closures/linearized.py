r"""Linearized closure: a second-order Taylor expansion of each integrand about the mean,

$$
\mathbb{E}[\varphi(X)] \approx \varphi(\mu) + \tfrac12\,\Sigma : \varphi_{xx}(\mu).
$$

This is the first two terms of the Gaussian series, and the lowest order that lets the
covariance feel the dynamics: for the covariance integrand $f(x)(x-\mu)^\top$ it gives
$A\Sigma$ with $A = f_x(\mu)$, the classical linear covariance equation
$\dot\Sigma = A\Sigma + \Sigma A^\top + D$. It needs no polynomial structure, and it is exact
for every integrand of degree $\le 2$, whatever the distribution: in particular for linear
drift with state-independent diffusion.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca

from ..algebra.polynomial import polynomial_degrees
from .base import ClosedExpectation, Closure, MomentSymbols
from .gaussian import gaussian_series

__all__ = ["LinearizedClosure"]


@dataclass(frozen=True)
class LinearizedClosure(Closure):
    r"""$\mathbb{E}[\varphi(X)] \approx \varphi(\mu) + \frac12\,\Sigma : \varphi_{xx}(\mu)$ for any smooth
    integrand (name `'linearized'`)."""

    name: str = "linearized"

    def expectation(self, phi: ca.SX, sym: MomentSymbols, *, what: str) -> ClosedExpectation:
        degs = polynomial_degrees(phi, sym.x)
        value = gaussian_series(phi, sym, 1)
        exactness = tuple("exact" if d is not None and d <= 2 else "approximate" for d in degs)
        return ClosedExpectation(value, exactness, tuple(degs), "taylor2")
