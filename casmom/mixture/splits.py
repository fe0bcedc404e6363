"""Moment-preserving splits of a Gaussian component along one direction.

A univariate split replaces ``N(0, 1)`` by ``sum_j a_j N(m_j, s^2)`` with

    sum_j a_j = 1,    sum_j a_j m_j = 0,    sum_j a_j (m_j^2 + s^2) = 1

so the mixture has the same mean and variance as ``N(0, 1)`` exactly.  The tables below
fix the spread ``s`` to the values of DeMars, Bishop & Jah (J. Guid. Control Dyn. 36(4),
2013, Table 1: s = 0.6715662887 for 3 pieces, 0.4422555386 for 5) and minimize the L2
distance ``||N(0,1) - sum_j a_j N(m_j, s^2)||_2`` over the remaining symmetric weights and
means *subject to* the variance condition (their published table matches the variance only
to 0.955 for 3 pieces; here the outermost mean is solved from the condition, so it holds to
rounding).  L2 distances: 1.58e-4 (3 pieces), 1.77e-4 (5 pieces).

Applied to ``N(mu, P)`` along a vector ``v`` with ``v^T P^-1 v = 1`` (e.g. ``v = sqrt(lam) u``
for an eigenpair ``(lam, u)`` of P, or ``v = L a`` for any factor ``P = L L^T`` and unit ``a``)::

    w_j = w a_j,    mu_j = mu + m_j v,    P_j = P - (1 - s^2) v v^T

Then ``sum_j a_j mu_j = mu`` and ``sum_j a_j (P_j + (mu_j - mu)(mu_j - mu)^T) = P - (1 - s^2)
v v^T + (1 - s^2) v v^T = P``: the component's mean and covariance are preserved exactly,
and ``P_j = L (I - (1 - s^2) a a^T) L^T`` stays positive semi-definite.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["UnivariateSplit", "SPLITS", "split_gaussian"]


@dataclass(frozen=True)
class UnivariateSplit:
    """``N(0,1) = sum_j weights[j] N(means[j], spread^2)`` in mean and variance (exactly)."""

    weights: np.ndarray
    means: np.ndarray
    spread: float

    @classmethod
    def symmetric(cls, outer_weights, inner_means, spread: float) -> UnivariateSplit:
        """From the weights of the off-centre pieces (outermost first), the means of all but
        the outermost (outermost first, positive), and the spread: the centre weight closes
        ``sum a = 1`` and the outermost mean closes ``sum a (m^2 + s^2) = 1``."""
        a = np.asarray(outer_weights, float)
        inner = np.asarray(inner_means, float)
        rest = (1.0 - spread**2) / 2.0 - float(np.sum(a[1:] * inner**2))
        m_out = np.sqrt(rest / a[0])
        half_m = np.concatenate([[m_out], inner])
        centre = 1.0 - 2.0 * a.sum()
        weights = np.concatenate([a, [centre], a[::-1]])
        means = np.concatenate([-half_m, [0.0], half_m[::-1]])
        return cls(weights, means, float(spread))

    @property
    def variance_left(self) -> float:
        """The split direction's variance in each piece, a fraction of the parent's: ``s^2``."""
        return self.spread**2


#: pieces -> split.  Weights and means: L2-optimal at the fixed spread under the exact
#: variance condition (the derivation is in the module docstring and docs/mixture.md).
SPLITS: dict[int, UnivariateSplit] = {
    3: UnivariateSplit.symmetric([0.212961915970], [], 0.6715662887),
    5: UnivariateSplit.symmetric([0.070546582270, 0.248012806175], [0.835992987688], 0.4422555386),
}


def split_gaussian(mean: np.ndarray, cov: np.ndarray, v: np.ndarray, pieces: int = 3):
    """Split ``N(mean, cov)`` along ``v`` (scaled so that ``v^T cov^-1 v = 1``; the caller
    passes ``sqrt(lam) u`` or ``L a``): returns ``(a (k,), means (k, n), covs (k, n, n))``
    with ``sum a_j = 1`` and the mixture's mean and covariance equal to ``mean``, ``cov``."""
    if pieces not in SPLITS:
        raise ValueError(f"split_gaussian: pieces must be one of {sorted(SPLITS)}, got {pieces!r}")
    s = SPLITS[pieces]
    mean = np.asarray(mean, float)
    cov = np.asarray(cov, float)
    v = np.asarray(v, float)
    means = mean[None, :] + s.means[:, None] * v[None, :]
    child = cov - (1.0 - s.spread**2) * np.outer(v, v)
    child = 0.5 * (child + child.T)
    covs = np.repeat(child[None], pieces, axis=0)
    return s.weights.copy(), means, covs
