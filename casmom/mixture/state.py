"""A Gaussian mixture ``sum_i w_i N(mu_i, P_i)`` (a user's initial state) and the laws that
give a mixture's moments from its components'.

Law of total expectation and of total covariance::

    E[X]   = sum_i w_i mu_i
    Cov X  = sum_i w_i (P_i + (mu_i - E X)(mu_i - E X)^T)

and, per scalar invariant ``U`` with component moments ``E_i[U]``, ``Var_i U``::

    E[U]   = sum_i w_i E_i[U]
    Var U  = sum_i w_i (Var_i U + (E_i[U] - E[U])^2)
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..checks import not_psd

__all__ = ["GaussianMixture", "total_mean_cov", "total_mean_var"]


@dataclass(frozen=True)
class GaussianMixture:
    """``X0 ~ sum_i weights[i] N(means[i], covs[i])``: pass as ``mean0`` (with ``cov0=None``)
    to :func:`casmom.propagate` with ``closure='mixture'`` for a non-Gaussian initial state.

    ``weights (k,)`` positive, summing to 1 (to 1e-12; they are renormalized);
    ``means (k, n)``; ``covs (k, n, n)`` symmetric positive semi-definite."""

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
        return cls(np.ones(1), np.asarray(mean, float)[None], np.asarray(cov, float)[None])

    @property
    def n(self) -> int:
        return self.means.shape[1]

    def moments(self) -> tuple[np.ndarray, np.ndarray]:
        """The mixture's mean (n,) and covariance (n, n)."""
        m, P = total_mean_cov(self.weights, self.means[None], self.covs[None])
        return m[0], P[0]


def total_mean_cov(w: np.ndarray, means: np.ndarray, covs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mixture mean ``(nt, n)`` and covariance ``(nt, n, n)`` from weights ``(k,)``, component
    means ``(nt, k, n)`` and covariances ``(nt, k, n, n)`` (law of total covariance)."""
    mean = np.einsum("k,tki->ti", w, means)
    dev = means - mean[:, None, :]
    cov = np.einsum("k,tkij->tij", w, covs) + np.einsum("k,tki,tkj->tij", w, dev, dev)
    return mean, 0.5 * (cov + np.swapaxes(cov, 1, 2))


def total_mean_var(w: np.ndarray, e: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``E[U] (nt,)``, ``Var U (nt,)`` from component ``E_i[U]``, ``Var_i U`` ``(nt, k)``."""
    mean = e @ w
    return mean, v @ w + ((e - mean[:, None]) ** 2) @ w
