r"""Bounds on an invariant's moments from time integrals of closed expectations.

The general mechanism (`RateBound`): when a pointwise inequality

$$
c_{\mathrm{lo}}\,\varphi(x) \le L(U^k)(x) \le c_{\mathrm{hi}}\,\varphi(x)
\qquad (\text{constants } c_{\mathrm{lo}}, c_{\mathrm{hi}})
$$

holds, taking expectations under any probability law gives the rate bounds
$c_{\mathrm{lo}}\,\mathbb{E}[\varphi] \le \frac{d}{dt}\mathbb{E}[U^k] \le c_{\mathrm{hi}}\,\mathbb{E}[\varphi]$
and, integrating,

$$
\mathbb{E}[U^k](t_0) + c_{\mathrm{lo}} \int_{t_0}^t \mathbb{E}[\varphi]\,ds \;\le\; \mathbb{E}[U^k](t)
\;\le\; \mathbb{E}[U^k](t_0) + c_{\mathrm{hi}} \int_{t_0}^t \mathbb{E}[\varphi]\,ds .
$$

$\mathbb{E}[\varphi]$ is closed like every other moment and integrated alongside the moment
ODE (a quadrature state of `casmom.MomentSystem`); the series appear in
`Solution.invariants[U].extra` as `<moment>_lower`, `<moment>_upper`, `<moment>_lower_rate`,
`<moment>_upper_rate` next to the closure's own `<moment>_rate` (`<moment>` is `mean` or
`second_moment`).

The paper's case (`angular_momentum_bounds`): the two-body problem with noise in the
velocity only ($g = [0;\ I_3]$, noise covariance $Q$), $h = |r \times v|^2$,
$w := |r|^2 v - (r \cdot v)\,r$ (the paper's bold $\mathbf{v}$), $\lambda_{\min}$,
$\lambda_{\max}$ the extreme eigenvalues of $Q$:

$$
\begin{aligned}
Lh &= \operatorname{tr}(Q)\,|r|^2 - r^\top Q r,\\
L(h^2) &= 2h\,Lh + h_v^\top Q h_v = 2h\big(\operatorname{tr}(Q)|r|^2 - r^\top Q r\big) + 4\,w^\top Q w,\\
(\operatorname{tr}Q - \lambda_{\max})\,|r|^2 &\le Lh \le (\operatorname{tr}Q - \lambda_{\min})\,|r|^2,\\
2(\operatorname{tr}Q + 2\lambda_{\min} - \lambda_{\max})\,h|r|^2 &\le L(h^2)
  \le 2(\operatorname{tr}Q + 2\lambda_{\max} - \lambda_{\min})\,h|r|^2
\end{aligned}
$$

($|w|^2 = h|r|^2$); for $Q = pI$ both sides of the last line are $8p\,h|r|^2$ (the paper's
summary states $24p$: see docs/two_body.md for the derivation and the numerical evidence).
Both inequalities are sharp pointwise.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Literal

import casadi as ca
import numpy as np

__all__ = [
    "DerivedOutput",
    "RateBound",
    "h_rate_coefficients",
    "angular_momentum_bounds",
    "noise_cov_eigen_bounds",
]


class DerivedOutput(ABC):
    r"""Something computed alongside the moments (`SDE.derived`): expectations $\mathbb{E}[\varphi]$
    to integrate, and how to turn them into series of an invariant."""

    @abstractmethod
    def quadratures(self) -> Mapping[str, ca.SX]:
        """Name -> scalar integrand `phi(x, p)` (no time dependence)."""

    @abstractmethod
    def extras(self, inputs) -> dict[str, dict[str, np.ndarray]]:
        """Invariant name -> {series name -> (nt,)} from a `casmom.moments.DerivedInputs`."""


@dataclass(frozen=True, eq=False)
class RateBound(DerivedOutput):
    r"""The rate bound on $\frac{d}{dt}\mathbb{E}[U^k]$ and its time integral (module docstring):
    $c_{\mathrm{lo}}\,\mathbb{E}[\varphi] \le \frac{d}{dt}\mathbb{E}[U^k] \le c_{\mathrm{hi}}\,\mathbb{E}[\varphi]$.

    `coefficients(sde, params) -> (c_lo, c_hi)` from validated parameter values; they must not
    depend on time. `name` names the quadrature of $\varphi$ (unique per SDE). The bound holds
    for the closure's values whenever the closure's expectation of $\varphi$ and of $L(U^k)$ is
    a positive functional: true for the Gaussian closure of polynomial integrands (an exact
    Gaussian expectation), as here.
    """

    invariant: str
    moment: Literal["mean", "second_moment"]
    integrand: ca.SX
    coefficients: Callable[..., tuple[float, float]]
    name: str

    def __post_init__(self) -> None:
        if self.moment not in ("mean", "second_moment"):
            raise ValueError(f"RateBound(moment=...) must be 'mean' or 'second_moment', got {self.moment!r}")
        if not callable(self.coefficients):
            raise TypeError(
                f"RateBound(coefficients=...) must be callable (sde, params) -> (lo, hi), got {self.coefficients!r}"
            )

    def quadratures(self) -> dict[str, ca.SX]:
        return {self.name: self.integrand}

    def extras(self, inputs) -> dict[str, dict[str, np.ndarray]]:
        lo, hi = (float(c) for c in self.coefficients(inputs.sde, inputs.params))
        rate = inputs.rates[self.name]
        integral = inputs.integrals[self.name]
        own = inputs.invariants[self.invariant]
        start = own[self.moment][0]
        k = self.moment
        out = {
            f"{k}_lower": start + lo * integral,
            f"{k}_upper": start + hi * integral,
            f"{k}_lower_rate": lo * rate,
            f"{k}_upper_rate": hi * rate,
        }
        if f"{k}_rate" in own:
            out[f"{k}_rate"] = own[f"{k}_rate"]
        return {self.invariant: out}

    def __repr__(self) -> str:
        return f"RateBound({self.invariant!r}, {self.moment!r}, quadrature {self.name!r})"


def noise_cov_eigen_bounds(Q) -> tuple[float, float, float]:
    r"""$(\operatorname{tr} Q, \lambda_{\min}, \lambda_{\max})$ of a symmetric noise covariance $Q$ (numpy)."""
    Q = np.asarray(Q, dtype=float)
    if Q.ndim != 2 or Q.shape[0] != Q.shape[1] or not np.all(np.isfinite(Q)):
        raise ValueError(f"noise covariance Q must be a finite square matrix, got {Q!r}")
    if np.max(np.abs(Q - Q.T)) > 1e-12 * max(np.max(np.abs(Q)), 1e-300):
        raise ValueError(f"noise covariance Q must be symmetric for its eigenvalue bounds, got {Q.tolist()}")
    lam = np.linalg.eigvalsh(0.5 * (Q + Q.T))
    return float(np.trace(Q)), float(lam[0]), float(lam[-1])


def h_rate_coefficients(Q) -> dict[str, tuple[float, float]]:
    r"""The constants of the two-body bounds for $h = |r \times v|^2$ (module docstring).

    Returns
    -------
    dict
        `'mean'`: $(\operatorname{tr}Q - \lambda_{\max},\ \operatorname{tr}Q - \lambda_{\min})$, the
        factors of $\mathbb{E}|r|^2$; `'second_moment'`:
        $\big(2(\operatorname{tr}Q + 2\lambda_{\min} - \lambda_{\max}),
        2(\operatorname{tr}Q + 2\lambda_{\max} - \lambda_{\min})\big)$,
        the factors of $\mathbb{E}[h|r|^2]$.
    """
    tr, lmin, lmax = noise_cov_eigen_bounds(Q)
    return {
        "mean": (tr - lmax, tr - lmin),
        "second_moment": (2.0 * (tr + 2.0 * lmin - lmax), 2.0 * (tr + 2.0 * lmax - lmin)),
    }


def _h_coefficients(moment: str):
    def coefficients(sde, params):
        if ca.depends_on(sde.noise_cov, sde.time):
            raise ValueError("the angular-momentum bounds need a time-independent noise covariance Q")
        return h_rate_coefficients(sde.noise_cov_at(params))[moment]

    coefficients.__qualname__ = f"h_rate_coefficients[{moment!r}]"
    return coefficients


def angular_momentum_bounds(r: ca.SX, v: ca.SX, invariant: str = "h") -> tuple[RateBound, RateBound]:
    r"""The two `RateBound` objects of the paper's two-body study.

    For an SDE with position $r$ and velocity $v$ (3-vectors of its state), noise entering $v$
    only with covariance $Q$, and the invariant `invariant` $= h = |r \times v|^2$:

    $$
    \begin{aligned}
    (\operatorname{tr}Q - \lambda_{\max})\,\mathbb{E}|r|^2 &\le \tfrac{d}{dt}\mathbb{E}[h]
      \le (\operatorname{tr}Q - \lambda_{\min})\,\mathbb{E}|r|^2,\\
    2(\operatorname{tr}Q + 2\lambda_{\min} - \lambda_{\max})\,\mathbb{E}[h|r|^2] &\le \tfrac{d}{dt}\mathbb{E}[h^2]
      \le 2(\operatorname{tr}Q + 2\lambda_{\max} - \lambda_{\min})\,\mathbb{E}[h|r|^2].
    \end{aligned}
    $$
    """
    r = ca.SX(r)
    v = ca.SX(v)
    if r.shape != (3, 1) or v.shape != (3, 1):
        raise ValueError(f"angular_momentum_bounds needs 3-vectors r and v, got shapes {r.shape} and {v.shape}")
    r2 = ca.dot(r, r)
    h = ca.sumsqr(ca.cross(r, v))
    return (
        RateBound(invariant, "mean", r2, _h_coefficients("mean"), f"{invariant}_bound_r2"),
        RateBound(invariant, "second_moment", h * r2, _h_coefficients("second_moment"), f"{invariant}_bound_hr2"),
    )
