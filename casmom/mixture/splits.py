r"""Moment-preserving splits of a Gaussian component along one direction.

A univariate split replaces $N(0, 1)$ by $\sum_j a_j\,N(m_j, s^2)$ with symmetric weights and
means and

$$
\sum_j a_j = 1, \qquad \sum_j a_j\,(m_j^2 + s^2) = 1, \qquad
\sum_j a_j\,(m_j^4 + 6 m_j^2 s^2 + 3 s^4) = 3,
$$

so the mixture has the moments of $N(0, 1)$ exactly through the fifth (the odd ones by
symmetry, the second and the fourth by the conditions). The spread $s$ is that of DeMars,
Bishop & Jah (J. Guid. Control Dyn. 36(4), 2013, Table 1: $s = 0.6715662887$ for 3 pieces,
$0.4422555386$ for 5); the outermost weight and mean are solved from the two conditions.

**Three pieces** (weights $a, 1 - 2a, a$, means $-m, 0, m$): the variance gives
$2 a m^2 = 1 - s^2$, and the fourth moment then $(1 - s^2)^2 / (2a) = 3 (1 - s^2)^2$: $a = 1/6$
whatever the spread, $m = \sqrt{3 (1 - s^2)}$ ($s \to 0$ is the 3-point Gauss-Hermite rule).
**Five pieces**: the inner weight and mean left free minimize the squared $L_2$ distance
$\|N(0,1) - \sum_j a_j N(m_j, s^2)\|_2^2$ (`benchmarks/split_library.py` derives both).

Why the fourth moment and not the $L_2$ distance alone: the $L_2$-closest 3-piece split under
the variance condition (weights 0.213, 0.574, 0.213; squared distance 1.6e-4 against 9.0e-4
here) has 73 % of the Gaussian's mass beyond 2.5 standard deviations and 44 % beyond 3
(here 95 % and 66 %), a fourth moment of 2.80 instead of 3, and a component split again and
again along one direction compounds the deficit. The mass that the noise carries over a
pendulum's separatrix is that tail: with the $L_2$ split the noisy pendulum's Var x1 was 8.2 %
low at t = 20, with this one 4.0 % (docs/mixture.md, issue 22).

Applied to $N(\mu, P)$ along a vector $v$ with $v^\top P^{-1} v = 1$ (e.g. $v = \sqrt{\lambda}\,u$
for an eigenpair $(\lambda, u)$ of $P$, or $v = L a$ for any factor $P = L L^\top$ and unit $a$):

$$
w_j = w\,a_j, \qquad \mu_j = \mu + m_j v, \qquad P_j = P - (1 - s^2)\,v v^\top .
$$

Then $\sum_j a_j \mu_j = \mu$ and
$\sum_j a_j \big(P_j + (\mu_j - \mu)(\mu_j - \mu)^\top\big) = P - (1 - s^2)\,v v^\top + (1 - s^2)\,v v^\top = P$:
the component's mean and covariance are preserved exactly, and
$P_j = L\,(I - (1 - s^2)\,a a^\top)\,L^\top$ stays positive semi-definite; along $v$ the
pieces' mixture also keeps the fourth moment of the component.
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
    def symmetric(cls, inner_weights, inner_means, spread: float) -> UnivariateSplit:
        r"""A symmetric split whose outermost pieces are solved from the variance and the
        fourth-moment conditions (module docstring).

        With $X = 2 a_1 m_1^2 = 1 - s^2 - 2\sum_{j>1} a_j m_j^2$ and
        $Y = 2 a_1 m_1^4 = 3 (1 - s^2)^2 - 2\sum_{j>1} a_j m_j^4$ (sums over one side's inner
        pieces): $m_1 = \sqrt{Y/X}$, $a_1 = X^2 / (2Y)$; the centre weight closes $\sum_j a_j = 1$.

        Parameters
        ----------
        inner_weights : array_like
            The weights of the off-centre pieces on one side other than the outermost,
            outermost first (empty for 3 pieces).
        inner_means : array_like
            Their positive means, in the same order.
        spread : float
            The spread $s$, $0 < s < 1$.

        Returns
        -------
        UnivariateSplit

        Raises
        ------
        ValueError
            If the conditions leave no split with positive weights whose outermost mean lies
            outside the inner ones.

        Examples
        --------
        >>> UnivariateSplit.symmetric([], [], 0.5).weights.round(6).tolist()
        [0.166667, 0.666667, 0.166667]
        """
        a = np.asarray(inner_weights, float)
        inner = np.asarray(inner_means, float)
        s2 = float(spread) ** 2
        X = 1.0 - s2 - 2.0 * float(np.sum(a * inner**2))
        Y = 3.0 * (1.0 - s2) ** 2 - 2.0 * float(np.sum(a * inner**4))
        solvable = 0.0 < s2 < 1.0 and X > 0.0 and Y > 0.0
        m_out, a_out = (np.sqrt(Y / X), X**2 / (2.0 * Y)) if solvable else (np.nan, np.nan)
        half_w = np.concatenate([[a_out], a])
        half_m = np.concatenate([[m_out], inner])
        centre = 1.0 - 2.0 * half_w.sum()
        # NaN (not solvable) fails every comparison below
        if not (centre >= 0.0 and np.all(half_w > 0.0) and np.all(m_out > inner)):
            raise ValueError(f"no four-moment split with spread {spread!r} and inner pieces {a.tolist()} at "
                             f"{inner.tolist()}: the weights would not be positive or the outermost mean not outermost")
        weights = np.concatenate([half_w, [centre], half_w[::-1]])
        means = np.concatenate([-half_m, [0.0], half_m[::-1]])
        return cls(weights, means, float(spread))

    @property
    def variance_left(self) -> float:
        """The split direction's variance in each piece, a fraction of the parent's: $s^2$."""
        return self.spread**2


#: pieces -> split: the first four moments of N(0, 1) at DeMars, Bishop & Jah's spreads; the
#: 5-piece inner weight and mean minimize the squared L2 distance (`benchmarks/split_library.py`,
#: `results/split_library.json`: 4.6e-4, an optimum flat to 1e-9 in the weight, kept to 8 decimals;
#: 9.0e-4 for 3 pieces, which have no free parameter).
SPLITS: dict[int, UnivariateSplit] = {
    3: UnivariateSplit.symmetric([], [], 0.6715662887),
    5: UnivariateSplit.symmetric([0.25342964], [0.88499292], 0.4422555386),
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
