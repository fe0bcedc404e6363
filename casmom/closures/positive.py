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
one). A non-polynomial integrand (a Hill propensity) is first replaced by its Taylor expansion
about the mean to total degree `taylor_order` (default 4; the polynomial part kept exact:
[`taylor_expand`][casmom.algebra.taylor.taylor_expand]), as MomentClosure.jl's
`generate_central_moment_eqs(rn, 2, q)` before its `"log-normal"` or `"gamma"` closure;
those equations are `approximate` (rule `'taylor<q> + lognormal'`).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field
from math import factorial, prod

import casadi as ca
import numpy as np

from ..algebra.hierarchy import expand
from .base import ClosedExpectation, Closure, MomentSymbols
from .cumulant import check_taylor_order, default_taylor_order, polynomials_of

__all__ = ["LogNormalClosure", "GammaClosure"]


def _raw_closed(phi: ca.SX, sym: MomentSymbols, moment, name: str, what: str, q: int) -> ClosedExpectation:
    """`E[phi]` monomial by monomial from the law's raw moments `moment(alpha)`; a
    non-polynomial entry through its Taylor polynomial of order `q` about the mean."""
    v = ca.densify(ca.vec(ca.SX(phi)))
    polys: list = expand(v, sym.x)
    taylored = [i for i, p in enumerate(polys) if p is None]
    if taylored:
        series = polynomials_of(v[taylored], sym.x, sym.mu, q, what=what, closure=name)
        for i, (p, _) in zip(taylored, series, strict=True):
            # the series is in z = x - mu; the law's moments are raw: re-expand about 0
            z = sym.x - sym.mu
            expr = sum((c * prod((z[k] ** b for k, b in enumerate(beta) if b), start=ca.SX(1))
                        for beta, c in p.items()), ca.SX(0))
            polys[i] = expand(expr, sym.x)[0]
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
    exactness = tuple("approximate" if i in taylored else ("exact" if d <= 2 else "approximate")
                      for i, d in enumerate(degs))
    rules = tuple(f"taylor{q} + {name}" if i in taylored else name for i in range(len(degs)))
    return ClosedExpectation(ca.vertcat(*values) if values else ca.SX(0, 1), exactness,
                             tuple(None if i in taylored else d for i, d in enumerate(degs)),
                             "+".join(dict.fromkeys(rules)) or name, rules)


def _positive_message(name: str, mean: np.ndarray, cov: np.ndarray, t: np.ndarray) -> str | None:
    """Where the law of a positive closure does not exist: a species with a negative mean, or a
    zero mean and a positive variance (a zero mean with zero variance is the point mass at 0,
    the limit the closures take: a start from zero counts)."""
    mean = np.asarray(mean)
    var = np.diagonal(np.asarray(cov), axis1=1, axis2=2)
    inside = (mean > 0) | ((mean == 0) & (var <= 0))
    bad = np.flatnonzero(~inside.all(axis=1))
    if bad.size:
        k = int(bad[0])
        return (f"the {name} closure needs a positive mean (or a deterministic zero count), but E[x] = "
                f"{mean[k].round(6).tolist()} with variances {var[k].round(6).tolist()} at t = {t[k]:g}: its "
                f"law does not exist there; use 'gaussian' or a cumulant closure")
    return None


@dataclass(frozen=True)
class LogNormalClosure(Closure):
    r"""$\mathbb{E}[\varphi(X)]$ under the log-normal law with the tracked $\mu$, $\Sigma$
    (closure spec `"lognormal"`; formula in the module docstring).

    Parameters
    ----------
    taylor_order : int, optional
        $q \ge 2$, the order of the Taylor expansion of non-polynomial integrands (default 4).
    """

    taylor_order: int | None = None
    name: str = field(default="lognormal", init=False)

    def __post_init__(self) -> None:
        check_taylor_order(self.taylor_order, 2, "LogNormalClosure(taylor_order=...)")

    def expectation(self, phi: ca.SX, sym: MomentSymbols, *, what: str) -> ClosedExpectation:
        mu, S = sym.mu, sym.Sigma
        n = mu.shape[0]
        # Sigma_ij / (mu_i mu_j) is 0 where either variance is 0 (then Sigma_ij = 0 too): the
        # limit of the law as the variance goes to 0, a point mass, even at mu_i = 0
        r = [[1 + _unless_deterministic(S[i, i] * S[j, j], S[i, j] / (mu[i] * mu[j])) for j in range(n)]
             for i in range(n)]

        def moment(alpha):
            out = prod((mu[i] ** a for i, a in enumerate(alpha) if a), start=ca.SX(1))
            for i, j in itertools.product(range(n), repeat=2):
                e = alpha[i] * alpha[j] - (alpha[i] if i == j else 0)
                if e:
                    out = out * r[i][j] ** (e / 2)
            return out

        return _raw_closed(phi, sym, moment, self.name, what, _taylor(self))

    def explain_failure(self, system, t0: float, t1: float, m0, p, advance) -> str | None:
        r"""A log-normal law whose mean is small against its spread has moments
        $\mathbb{E}[X^k] = \mu^k (1 + \sigma^2/\mu^2)^{k(k-1)/2}$ that grow without bound as
        $\mu \to 0$ at $\sigma^2 \sim \mu$ (any birth from a zero count): named when a species
        starts from a zero count or has a coefficient of variation above 3 at `t0`."""
        mean, cov, _ = system.unpack(np.asarray(m0, dtype=float))
        var = np.diagonal(cov[0])
        with np.errstate(divide="ignore", invalid="ignore"):
            cv2 = np.where(mean[0] > 0, var / mean[0] ** 2, np.inf)
        small = [i for i in range(system.n) if mean[0][i] <= 0 or cv2[i] > 9]
        if not small:
            return None
        names = [system.state_names[i] for i in small]
        return (f"the lognormal closure cannot follow {names} from t = {t0:g}: a log-normal law with mean mu -> 0 "
                f"and variance ~ mu (a birth from a zero count) has E[X^3] -> 1 instead of the point mass's 0 and "
                f"moments of order 4 (and mixed ones) that grow without bound, so its moment equations blow up; its "
                f"domain is a mean large against the spread "
                f"(coefficient of variation well below 3). Start from positive counts, or use 'gamma' (whose limit "
                f"at a zero count is the point mass) or a cumulant closure")

    def check_moments(self, t, mean, cov) -> str | None:
        msg = _positive_message(self.name, mean, cov, t)
        if msg is None:
            with np.errstate(invalid="ignore", divide="ignore"):  # 0/0 of a deterministic zero count: not < -1
                ratio = 1 + cov / np.einsum("ti,tj->tij", mean, mean)
            bad = np.flatnonzero((ratio <= 0).any(axis=(1, 2)))
            if bad.size:
                msg = (f"the lognormal closure needs 1 + Sigma_ij/(mu_i mu_j) > 0, violated at t = {t[int(bad[0])]:g} "
                       f"(a correlation too negative for a log-normal law); use 'gaussian' or 'gamma'")
        return msg


def _unless_deterministic(variance: ca.SX, value: ca.SX) -> ca.SX:
    """`value` where `variance > 0`, else 0 (CasADi's if_else does not let the other branch's
    0/0 through, nor into its derivatives)."""
    return ca.if_else(variance > 0, value, 0)


@dataclass(frozen=True)
class GammaClosure(Closure):
    r"""$\mathbb{E}[\varphi(X)]$ under the multivariate gamma law of Lakatos et al. with the
    tracked $\mu$, $\Sigma$ (closure spec `"gamma"`; formula in the module docstring).

    Parameters
    ----------
    taylor_order : int, optional
        $q \ge 2$, the order of the Taylor expansion of non-polynomial integrands (default 4).
    """

    taylor_order: int | None = None
    name: str = field(default="gamma", init=False)

    def __post_init__(self) -> None:
        check_taylor_order(self.taylor_order, 2, "GammaClosure(taylor_order=...)")

    def expectation(self, phi: ca.SX, sym: MomentSymbols, *, what: str) -> ClosedExpectation:
        mu, S = sym.mu, sym.Sigma
        n = mu.shape[0]
        # The law's parameters folded with its scales so that every factor stays finite as the
        # variances go to 0 (a deterministic start): beta_i = Sigma_ii / mu_i,
        # w_ab = beta_a A_ab = Sigma_ab mu_b / Sigma_bb, u_a = beta_a A_aa = mu_a - sum_b w_ab; each
        # is 0 (w) or mu_a (u) where the variance it divides by is 0 -- the point mass's limit.
        beta = [_unless_deterministic(S[i, i], S[i, i] / mu[i]) for i in range(n)]
        w = [[None if a == b else _unless_deterministic(S[b, b], S[a, b] * mu[b] / S[b, b]) for b in range(n)]
             for a in range(n)]
        u = [mu[a] - sum((w[a][b] for b in range(n) if b != a), ca.SX(0)) for a in range(n)]

        def splits(total):
            for c in itertools.product(range(total + 1), repeat=n):
                if sum(c) == total:
                    yield c

        def moment(alpha):
            # prod_i beta_i^alpha_i (a_aa)^(k_aa) (a_ab)^(k_ab + k_ba) with each rising-factorial
            # factor paired with one beta: beta_a (a_aa + l) = u_a + l beta_a, and of
            # (a_ab)^(m) the first k_ab factors with beta_a, the other k_ba with beta_b
            acc = ca.SX(0)
            for ks in itertools.product(*[list(splits(a)) for a in alpha]):
                coef = prod(factorial(alpha[i]) / prod(factorial(k) for k in ks[i]) for i in range(n))
                term = ca.SX(coef)
                for a in range(n):
                    term = term * prod((u[a] + m * beta[a] for m in range(ks[a][a])), start=ca.SX(1))
                    for b in range(a + 1, n):
                        kab, kba = ks[a][b], ks[b][a]
                        term = term * prod((w[a][b] + m * beta[a] for m in range(kab)), start=ca.SX(1))
                        term = term * prod((w[b][a] + m * beta[b] for m in range(kab, kab + kba)), start=ca.SX(1))
                acc = acc + term
            return acc

        return _raw_closed(phi, sym, moment, self.name, what, _taylor(self))

    def check_moments(self, t, mean, cov) -> str | None:
        return _positive_message(self.name, mean, cov, t)


def _taylor(closure) -> int:
    return default_taylor_order(2) if closure.taylor_order is None else closure.taylor_order
