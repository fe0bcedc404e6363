r"""A Gaussian mixture $\sum_i w_i\,N(\mu_i, P_i)$ (a user's initial state) and the laws that
give a mixture's moments from its components'.

Laws of total expectation and of total covariance:

$$
\mathbb{E}[X] = \sum_i w_i \mu_i, \qquad
\operatorname{Cov} X = \sum_i w_i \big(P_i + (\mu_i - \mathbb{E}X)(\mu_i - \mathbb{E}X)^\top\big),
$$

and, per scalar invariant $U$ with component moments $\mathbb{E}_i[U]$, $\operatorname{Var}_i U$,

$$
\mathbb{E}[U] = \sum_i w_i\,\mathbb{E}_i[U], \qquad
\operatorname{Var} U = \sum_i w_i \big(\operatorname{Var}_i U + (\mathbb{E}_i[U] - \mathbb{E}[U])^2\big).
$$
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..realizability import not_psd

__all__ = ["GaussianMixture", "total_mean_cov", "total_mean_var", "leverage", "inverse_form"]


@dataclass(frozen=True)
class GaussianMixture:
    r"""An initial state $X_0 \sim \sum_i w_i\,N(\mu_i, P_i)$.

    Pass it as `mean0` (with `cov0=None`) to [`propagate`][casmom.propagate.propagate] with
    `closure='mixture'` for a non-Gaussian initial state.

    Parameters
    ----------
    weights : array_like
        The weights $w_i$, shape `(k,)`: positive, summing to 1 (to 1e-12; they are
        renormalized).
    means : array_like
        The means $\mu_i$, shape `(k, n)`.
    covs : array_like
        The covariances $P_i$, shape `(k, n, n)`, symmetric positive semi-definite.

    Raises
    ------
    ValueError
        On a shape mismatch, a weight that is not finite and positive, weights that do not
        sum to 1, non-finite means, or a covariance that is not positive semi-definite.

    Examples
    --------
    >>> import numpy as np
    >>> X0 = GaussianMixture([0.5, 0.5], [[-1.0], [1.0]], [[[1.0]], [[1.0]]])
    >>> mean, cov = X0.moments()
    >>> mean, cov
    (array([0.]), array([[2.]]))
    """

    weights: np.ndarray
    means: np.ndarray
    covs: np.ndarray

    def __post_init__(self) -> None:
        w = np.atleast_1d(np.asarray(self.weights, float))
        mu = np.asarray(self.means, float)
        P = np.asarray(self.covs, float)
        if w.ndim != 1 or w.size < 1:
            raise ValueError(f"GaussianMixture(weights=...) must be a 1-D array of k >= 1 weights, got shape {w.shape}")
        k = w.size
        if mu.ndim != 2 or mu.shape[0] != k:
            raise ValueError(f"GaussianMixture(means=...) must have shape ({k}, n) for {k} weights, got {mu.shape}")
        n = mu.shape[1]
        if P.shape != (k, n, n):
            raise ValueError(f"GaussianMixture(covs=...) must have shape ({k}, {n}, {n}), got {P.shape}")
        if not (np.all(np.isfinite(w)) and np.all(w > 0)):
            raise ValueError(f"GaussianMixture(weights=...) must be finite and > 0, got {w}")
        if abs(w.sum() - 1.0) > 1e-12 * k:
            raise ValueError(f"GaussianMixture(weights=...) must sum to 1, got sum {w.sum()!r}; divide by the sum")
        if not np.all(np.isfinite(mu)):
            raise ValueError(f"GaussianMixture(means=...) has NaN or inf entries: {mu}")
        bad = not_psd(P)
        if bad:
            raise ValueError(
                f"GaussianMixture(covs=...): covariance {bad[0]} is not a finite symmetric positive semi-definite "
                f"matrix: {P[bad[0]]}"
            )
        object.__setattr__(self, "weights", w / w.sum())
        object.__setattr__(self, "means", mu)
        object.__setattr__(self, "covs", 0.5 * (P + np.swapaxes(P, 1, 2)))

    @classmethod
    def gaussian(cls, mean, cov) -> GaussianMixture:
        r"""The one-component mixture $N(\mu, P)$ of `mean` `(n,)` and `cov` `(n, n)`."""
        return cls(np.ones(1), np.asarray(mean, float)[None], np.asarray(cov, float)[None])

    @property
    def n(self) -> int:
        """The state dimension $n$."""
        return self.means.shape[1]

    def moments(self) -> tuple[np.ndarray, np.ndarray]:
        """The mixture's mean, shape `(n,)`, and covariance, shape `(n, n)` (module docstring)."""
        m, P = total_mean_cov(self.weights, self.means[None], self.covs[None])
        return m[0], P[0]


def total_mean_cov(w: np.ndarray, means: np.ndarray, covs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    r"""The mixture's mean and covariance at each time, by the law of total covariance.

    Parameters
    ----------
    w : numpy.ndarray
        Weights $w_i$, shape `(k,)`.
    means : numpy.ndarray
        Component means $\mu_i$, shape `(nt, k, n)`.
    covs : numpy.ndarray
        Component covariances $P_i$, shape `(nt, k, n, n)`.

    Returns
    -------
    mean : numpy.ndarray
        $\mathbb{E}[X] = \sum_i w_i \mu_i$, shape `(nt, n)`.
    cov : numpy.ndarray
        $\operatorname{Cov} X$, shape `(nt, n, n)`, symmetrized.
    """
    mean = np.einsum("k,tki->ti", w, means)
    dev = means - mean[:, None, :]
    cov = np.einsum("k,tkij->tij", w, covs) + np.einsum("k,tki,tkj->tij", w, dev, dev)
    return mean, 0.5 * (cov + np.swapaxes(cov, 1, 2))


def total_mean_var(w: np.ndarray, e: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    r"""A scalar's mean and variance under the mixture, by the law of total variance.

    Parameters
    ----------
    w : numpy.ndarray
        Weights $w_i$, shape `(k,)`.
    e, v : numpy.ndarray
        Component moments $\mathbb{E}_i[U]$ and $\operatorname{Var}_i U$, shape `(nt, k)`.

    Returns
    -------
    mean, var : numpy.ndarray
        $\mathbb{E}[U]$ and $\operatorname{Var} U$, shape `(nt,)`.
    """
    mean = e @ w
    return mean, v @ w + ((e - mean[:, None]) ** 2) @ w


def leverage(mean, cov, w, means, covs):
    r"""$L_k = \frac1n\big(\operatorname{tr}(\Sigma^{-1} P_k) + d_k^\top \Sigma^{-1} d_k\big)$,
    $d_k = \mu_k - \mathbb{E}X$, of Gaussians `means`, `covs` in the mixture `(w, mean,
    cov)` of covariance $\Sigma$: a component's share of the mixture's second moments per
    unit weight ($\sum_i w_i L_i = 1$ over the mixture's own components)."""
    n = mean.shape[1]
    m, S = total_mean_cov(w, mean[None], cov[None])
    lam, U = np.linalg.eigh(S[0])
    lam = np.maximum(lam, lam.max() * 1e-12 + 1e-300)
    Si = (U / lam) @ U.T
    def lev(mu, P):
        d = mu - m[0]
        return (np.einsum("ij,kji->k", Si, P) + np.einsum("ki,ij,kj->k", d, Si, d)) / n
    return lev(means, covs)


def inverse_form(P: np.ndarray, u: np.ndarray) -> np.ndarray:
    r"""$u_k^\top P_k^+ u_k$ for stacks `P (k, n, n)`, `u (k, n)` (the pseudo-inverse on the range of P)."""
    lam, U = np.linalg.eigh(P)
    big = lam > lam.max(axis=1, keepdims=True) * 1e-12 + 1e-300
    inv = np.where(big, 1.0 / np.where(big, lam, 1.0), 0.0)
    c = np.einsum("kji,kj->ki", U, u)
    return np.einsum("ki,ki->k", c * inv, c)
