r"""Moment-preserving splits of a Gaussian component along one direction.

A univariate split replaces $N(0, 1)$ by $\sum_j a_j\,N(m_j, s^2)$ with

$$
\sum_j a_j = 1, \qquad \sum_j a_j m_j = 0, \qquad \sum_j a_j\,(m_j^2 + s^2) = 1,
$$

so the mixture has the same mean and variance as $N(0, 1)$ exactly. The tables below
fix the spread $s$ to the values of DeMars, Bishop & Jah (J. Guid. Control Dyn. 36(4),
2013, Table 1: $s = 0.6715662887$ for 3 pieces, $0.4422555386$ for 5) and minimize the $L_2$
distance $\|N(0,1) - \sum_j a_j N(m_j, s^2)\|_2$ over the remaining symmetric weights and
means *subject to* the variance condition (their published table matches the variance only
to 0.955 for 3 pieces; here the outermost mean is solved from the condition, so it holds to
rounding). $L_2$ distances: 1.58e-4 (3 pieces), 1.77e-4 (5 pieces).

Applied to $N(\mu, P)$ along a vector $v$ with $v^\top P^{-1} v = 1$ (e.g. $v = \sqrt{\lambda}\,u$
for an eigenpair $(\lambda, u)$ of $P$, or $v = L a$ for any factor $P = L L^\top$ and unit $a$):

$$
w_j = w\,a_j, \qquad \mu_j = \mu + m_j v, \qquad P_j = P - (1 - s^2)\,v v^\top .
$$

Then $\sum_j a_j \mu_j = \mu$ and
$\sum_j a_j \big(P_j + (\mu_j - \mu)(\mu_j - \mu)^\top\big) = P - (1 - s^2)\,v v^\top + (1 - s^2)\,v v^\top = P$:
the component's mean and covariance are preserved exactly, and
$P_j = L\,(I - (1 - s^2)\,a a^\top)\,L^\top$ stays positive semi-definite.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["UnivariateSplit", "SPLITS", "split_gaussian"]


@dataclass(frozen=True)
class UnivariateSplit:
    r"""$N(0,1) = \sum_j a_j\,N(m_j, s^2)$ in mean and variance (exactly).

    Attributes
    ----------
    weights : numpy.ndarray
        The weights $a_j$, shape `(k,)`, summing to 1.
    means : numpy.ndarray
        The means $m_j$, shape `(k,)`, symmetric about 0.
    spread : float
        The common standard deviation $s$ of the pieces.
    """

    weights: np.ndarray
    means: np.ndarray
    spread: float

    @classmethod
    def symmetric(cls, outer_weights, inner_means, spread: float) -> UnivariateSplit:
        r"""A symmetric split, with the two conditions the free parameters leave solved exactly.

        Parameters
        ----------
        outer_weights : array_like
            The weights of the off-centre pieces on one side, outermost first.
        inner_means : array_like
            The positive means of all but the outermost piece on one side, outermost first.
        spread : float
            The spread $s$.

        Returns
        -------
        UnivariateSplit
            The centre weight closes $\sum_j a_j = 1$ and the outermost mean closes
            $\sum_j a_j\,(m_j^2 + s^2) = 1$.
        """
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
        """The split direction's variance in each piece, a fraction of the parent's: $s^2$."""
        return self.spread**2


#: pieces -> split.  Weights and means: $L_2$-optimal at the fixed spread under the exact
#: variance condition (the derivation is in the module docstring and docs/mixture.md).
SPLITS: dict[int, UnivariateSplit] = {
    3: UnivariateSplit.symmetric([0.212961915970], [], 0.6715662887),
    5: UnivariateSplit.symmetric([0.070546582270, 0.248012806175], [0.835992987688], 0.4422555386),
}


def split_gaussian(mean: np.ndarray, cov: np.ndarray, v: np.ndarray, pieces: int = 3):
    r"""Split $N(\mu, P)$ along $v$ into `pieces` Gaussians (module docstring); vectorised over
    leading dimensions (many components at once).

    Parameters
    ----------
    mean : numpy.ndarray
        The component's mean $\mu$, shape `(..., n)`.
    cov : numpy.ndarray
        Its covariance $P$, shape `(..., n, n)`.
    v : numpy.ndarray
        The split direction, shape `(..., n)`, scaled so that $v^\top P^{-1} v = 1$: the caller
        passes $\sqrt{\lambda}\,u$ for an eigenpair of $P$ or $L a$ for a factor $P = L L^\top$.
    pieces : int
        3 or 5 (a key of `SPLITS`).

    Returns
    -------
    a : numpy.ndarray
        The relative weights $a_j$, shape `(k,)`, $\sum_j a_j = 1$.
    means : numpy.ndarray
        $\mu_j = \mu + m_j v$, shape `(..., k, n)`.
    covs : numpy.ndarray
        $P_j = P - (1 - s^2)\,v v^\top$, shape `(..., k, n, n)`: the mixture's mean and
        covariance are `mean` and `cov`.

    Raises
    ------
    ValueError
        If `pieces` is not a key of `SPLITS`.

    Examples
    --------
    >>> import numpy as np
    >>> a, means, covs = split_gaussian(np.zeros(2), np.eye(2), np.array([1.0, 0.0]))
    >>> bool(np.isclose(a.sum(), 1.0)), means.shape, covs.shape
    (True, (3, 2), (3, 2, 2))
    """
    if pieces not in SPLITS:
        raise ValueError(f"split_gaussian: pieces must be one of {sorted(SPLITS)}, got {pieces!r}")
    s = SPLITS[pieces]
    mean = np.asarray(mean, float)
    cov = np.asarray(cov, float)
    v = np.asarray(v, float)
    means = mean[..., None, :] + s.means[:, None] * v[..., None, :]
    child = cov - (1.0 - s.spread**2) * v[..., :, None] * v[..., None, :]
    child = 0.5 * (child + np.swapaxes(child, -1, -2))
    covs = np.repeat(child[..., None, :, :], pieces, axis=-3)
    return s.weights.copy(), means, covs
