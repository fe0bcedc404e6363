r"""Linearized closure: a Taylor expansion of order $q$ (default 2) of each integrand about
the mean, integrated exactly under $N(\mu, \Sigma)$,

$$
\mathbb{E}[\varphi(X)] \approx \sum_{k \le q/2} \frac{(T^k \varphi)(\mu)}{k!},
\qquad T = \tfrac12\,\Sigma : \partial_{xx}.
$$

Odd Taylor terms have zero Gaussian mean, so $q = 2$ and $q = 3$ agree:
$\varphi(\mu) + \tfrac12\,\Sigma : \varphi_{xx}(\mu)$; `linearized:4` adds the fourth-order term.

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
from .base import ClosedExpectation, Closure, MomentSymbols, is_polynomial_model
from .cumulant import CumulantClosure
from .gaussian import GaussianClosure, gaussian_series

__all__ = ["LinearizedClosure"]


@dataclass(frozen=True)
class LinearizedClosure(Closure):
    r"""Taylor polynomial of order $q$ of each integrand about the mean, integrated exactly
    under $N(\mu, \Sigma)$; $q = 2$ (name `"linearized"`) gives
    $\varphi(\mu) + \frac12\,\Sigma : \varphi_{xx}(\mu)$.

    Parameters
    ----------
    name : str
        The closure's name in results.
    order : int
        $q$, the Taylor order (the peers' $q$), 1 to 12.

    Raises
    ------
    ValueError
        If `order` is not an integer in 1..12.

    Notes
    -----
    Exactness per integrand of polynomial degree $d$: `"exact"` for $d \le 2$ (any
    distribution); for $q \ge 4$, `"exact_if_gaussian"` for $d \le 2\lfloor q/2 \rfloor + 1$;
    otherwise `"approximate"`.
    """

    name: str = "linearized"
    order: int = 2

    def __post_init__(self) -> None:
        if isinstance(self.order, bool) or not isinstance(self.order, int) or not 1 <= self.order <= 12:
            raise ValueError(f"linearized closure: the Taylor order q must be an int in 1..12, got {self.order!r}")

    @classmethod
    def from_name(cls, arg: str | None) -> LinearizedClosure:
        """The closure of the spec `"linearized"` ($q = 2$, `arg` empty) or `"linearized:q"`
        (`arg` the text after the colon).

        Raises
        ------
        ValueError
            If `arg` is not an integer.
        """
        if not arg:
            return cls()
        try:
            q = int(arg.strip())
        except ValueError:
            raise ValueError(
                f"closure 'linearized:{arg}': write 'linearized:q' with the Taylor order q an integer 1..12"
            ) from None
        return cls(order=q)

    def expectation(self, phi: ca.SX, sym: MomentSymbols, *, what: str) -> ClosedExpectation:
        degs = polynomial_degrees(phi, sym.x)
        kmax = self.order // 2
        value = gaussian_series(phi, sym, kmax)

        def level(d):
            # q <= 3 uses only the first two moments (no distribution assumed): exact to degree 2.
            # q >= 4 uses Gaussian moments of order 4 and up: exact under a Gaussian to degree 2 kmax + 1.
            if d is not None and d <= 2:
                return "exact"
            return "exact_if_gaussian" if d is not None and kmax >= 2 and d <= 2 * kmax + 1 else "approximate"

        return ClosedExpectation(value, tuple(level(d) for d in degs), tuple(degs), f"taylor{self.order}")

    @property
    def spec(self) -> str:
        return "linearized" if self.order == 2 else f"linearized:{self.order}"

    def describe(self) -> dict:
        return {**super().describe(), "order": self.order}

    def refinement(self, sde) -> Closure:
        """`cumulant:4` on a polynomial model; otherwise the Gaussian closure (the full Gaussian
        expectation of which this closure is a truncation)."""
        return CumulantClosure(4) if is_polynomial_model(sde) else GaussianClosure()
