r"""Closures for positive quantities (molecule numbers, concentrations): the moments of a
log-normal or a multivariate gamma law with the tracked mean and covariance.

Both close a polynomial integrand monomial by monomial,
$\mathbb{E}[\varphi] = \sum_\alpha p_\alpha\, \mathbb{E}[X^\alpha]$ (raw moments,
[`expand`][casmom.algebra.hierarchy.expand] about 0), with $\mathbb{E}[X^\alpha]$ the law's
moment in terms of $\mu$ and $\Sigma$.

**Log-normal**: $X = e^Y$, $Y \sim \mathcal{N}(m, S)$ with
$S_{ij} = \ln(1 + \Sigma_{ij}/(\mu_i \mu_j))$, $m_i = \ln\mu_i - S_{ii}/2$;

$$
\mathbb{E}[X^\alpha] = \prod_i \mu_i^{\alpha_i}
\prod_{i,j} \Big(1 + \frac{\Sigma_{ij}}{\mu_i \mu_j}\Big)^{\alpha_i \alpha_j / 2}
\prod_i \Big(1 + \frac{\Sigma_{ii}}{\mu_i^2}\Big)^{-\alpha_i / 2} .
$$

**Gamma** (Lakatos et al., J. Chem. Phys. 143, 094107 (2015), as in MomentClosure.jl's
`gamma_closure.jl`): $X_i = \beta_i \sum_k Y_{ik}$, $Y_{ik} = Y_{ki} \sim
\operatorname{Gamma}(a_{ik}, 1)$ independent, with $\beta_i = \Sigma_{ii}/\mu_i$,
$a_{ij} = \Sigma_{ij}\mu_i\mu_j/(\Sigma_{ii}\Sigma_{jj})$ ($i \ne j$),
$a_{ii} = \mu_i^2/\Sigma_{ii} - \sum_{k \ne i} a_{ik}$;

$$
\mathbb{E}[X^\alpha] = \prod_i \beta_i^{\alpha_i}
\sum_{k_{i1} + \dots + k_{in} = \alpha_i} \;\prod_i \frac{\alpha_i!}{\prod_j k_{ij}!}
\;\prod_a (a_{aa})^{(k_{aa})} \prod_{a<b} (a_{ab})^{(k_{ab} + k_{ba})},
$$

with $(a)^{(m)} = a(a+1)\cdots(a+m-1)$ the rising factorial: $\mathbb{E}[Y^m]$ of a
unit-scale gamma.

Both laws need $\mu > 0$ (and the log-normal $1 + \Sigma_{ij}/(\mu_i\mu_j) > 0$); where the
tracked moments leave that set, the closed right-hand side is NaN or meaningless, and
`check_moments` says so. Both reproduce $\mu$ and $\Sigma$ exactly, so integrands of
degree $\le 2$ are `exact`; higher ones are `approximate` (exact only if the law is the true
one). Non-polynomial integrands are refused: expand them first (`linearized:q`) or use
`gaussian`.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field
from math import factorial, prod

import casadi as ca
import numpy as np

from ..algebra.hierarchy import expand
from .base import ClosedExpectation, Closure, MomentSymbols

__all__ = ["LogNormalClosure", "GammaClosure"]


def _raw_closed(phi: ca.SX, sym: MomentSymbols, moment, name: str, what: str) -> ClosedExpectation:
    v = ca.densify(ca.vec(ca.SX(phi)))
    polys = expand(v, sym.x)
    bad = [i for i, p in enumerate(polys) if p is None]
    if bad:
        raise ValueError(
            f"closure {name!r} closes polynomial integrands only; the integrand of {what} (entry {bad[0]}) is not "
            f"a polynomial in the state. Use closure='gaussian' (sigma-point rules) or 'linearized:q' "
            f"(Taylor polynomial of order q), or give the model in polynomial form (e.g. diffusion_matrix=D)"
        )
    cache: dict = {}
    values, degs = [], []
    for p in polys:
        total = ca.SX(0)
        deg = 0
        for alpha, coef in p.items():
            if alpha not in cache:
                cache[alpha] = moment(alpha)
            total = total + coef * cache[alpha]
            deg = max(deg, sum(alpha))
        values.append(total)
        degs.append(deg)
    exactness = tuple("exact" if d <= 2 else "approximate" for d in degs)
    return ClosedExpectation(ca.vertcat(*values) if values else ca.SX(0, 1), exactness, tuple(degs), name)


def _positive_message(name: str, mean: np.ndarray, cov: np.ndarray, t: np.ndarray) -> str | None:
    bad = np.flatnonzero(~(np.asarray(mean) > 0).all(axis=1))
    if bad.size:
        k = int(bad[0])
        return (f"the {name} closure needs a positive mean, but E[x] = {np.asarray(mean)[k].round(6).tolist()} "
                f"at t = {t[k]:g}: its closed moments are meaningless from there on; use 'gaussian' or a "
                f"cumulant closure")
    return None


@dataclass(frozen=True)
class LogNormalClosure(Closure):
    r"""$\mathbb{E}[\varphi(X)]$ under the log-normal law with the tracked $\mu$, $\Sigma$
    (closure spec `"lognormal"`; formula in the module docstring)."""

    name: str = field(default="lognormal", init=False)

    def expectation(self, phi: ca.SX, sym: MomentSymbols, *, what: str) -> ClosedExpectation:
        mu, S = sym.mu, sym.Sigma
        n = mu.shape[0]
        r = [[1 + S[i, j] / (mu[i] * mu[j]) for j in range(n)] for i in range(n)]

        def moment(alpha):
            out = prod((mu[i] ** a for i, a in enumerate(alpha) if a), start=ca.SX(1))
            for i, j in itertools.product(range(n), repeat=2):
                e = alpha[i] * alpha[j] - (alpha[i] if i == j else 0)
                if e:
                    out = out * r[i][j] ** (e / 2)
            return out

        return _raw_closed(phi, sym, moment, self.name, what)

    def check_moments(self, t, mean, cov) -> str | None:
        msg = _positive_message(self.name, mean, cov, t)
        if msg is None:
            ratio = 1 + cov / np.einsum("ti,tj->tij", mean, mean)
            bad = np.flatnonzero((ratio <= 0).any(axis=(1, 2)))
            if bad.size:
                msg = (f"the lognormal closure needs 1 + Sigma_ij/(mu_i mu_j) > 0, violated at t = {t[int(bad[0])]:g} "
                       f"(a correlation too negative for a log-normal law); use 'gaussian' or 'gamma'")
        return msg


def _rising(a: ca.SX, m: int) -> ca.SX:
    return prod((a + j for j in range(m)), start=ca.SX(1))


@dataclass(frozen=True)
class GammaClosure(Closure):
    r"""$\mathbb{E}[\varphi(X)]$ under the multivariate gamma law of Lakatos et al. with the
    tracked $\mu$, $\Sigma$ (closure spec `"gamma"`; formula in the module docstring)."""

    name: str = field(default="gamma", init=False)

    def expectation(self, phi: ca.SX, sym: MomentSymbols, *, what: str) -> ClosedExpectation:
        mu, S = sym.mu, sym.Sigma
        n = mu.shape[0]
        A = [[None] * n for _ in range(n)]
        for i in range(n):
            for j in range(n):
                if i != j:
                    A[i][j] = S[i, j] * mu[i] * mu[j] / (S[i, i] * S[j, j])
        for i in range(n):
            A[i][i] = mu[i] ** 2 / S[i, i] - sum((A[i][k] for k in range(n) if k != i), ca.SX(0))
        beta = [S[i, i] / mu[i] for i in range(n)]

        def splits(total):
            for c in itertools.product(range(total + 1), repeat=n):
                if sum(c) == total:
                    yield c

        def moment(alpha):
            acc = ca.SX(0)
            for ks in itertools.product(*[list(splits(a)) for a in alpha]):
                coef = prod(factorial(alpha[i]) / prod(factorial(k) for k in ks[i]) for i in range(n))
                term = ca.SX(coef)
                for a in range(n):
                    term = term * _rising(A[a][a], ks[a][a])
                    for b in range(a + 1, n):
                        term = term * _rising(A[a][b], ks[a][b] + ks[b][a])
                acc = acc + term
            return acc * prod((beta[i] ** a for i, a in enumerate(alpha) if a), start=ca.SX(1))

        return _raw_closed(phi, sym, moment, self.name, what)

    def check_moments(self, t, mean, cov) -> str | None:
        return _positive_message(self.name, mean, cov, t)
