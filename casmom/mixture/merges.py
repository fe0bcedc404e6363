r"""Moment-preserving merges of Gaussian components, ranked by Runnalls' cost.

Two components $(w_i, \mu_i, P_i)$, $(w_j, \mu_j, P_j)$ merge into the one Gaussian with
their mixture's weight, mean and covariance (the law of total covariance):

$$
w_{ij} = w_i + w_j, \qquad \mu_{ij} = \frac{w_i \mu_i + w_j \mu_j}{w_{ij}}, \qquad
P_{ij} = \frac{w_i P_i + w_j P_j}{w_{ij}} + \frac{w_i w_j}{w_{ij}^2}(\mu_i - \mu_j)(\mu_i - \mu_j)^\top .
$$

Runnalls (IEEE Trans. Aerosp. Electron. Syst. 43(3), 2007) bounds the Kullback-Leibler
divergence of the mixture before from the one after the merge by

$$
B_{ij} = \tfrac12\big[w_{ij} \log\det P_{ij} - w_i \log\det P_i - w_j \log\det P_j\big] \ge 0 .
$$

Here the cost per unit of merged weight, $b_{ij} = B_{ij} / w_{ij}$, ranks the pairs: it does
not depend on how finely the rest of the mixture is split, so one threshold serves every
component count. Two siblings of a 3-piece split have $b = 0.23$; the noise drives it to 0
as it grows both covariances over their mean separation, which is what makes a region's
components redundant.
"""

from __future__ import annotations

import numpy as np

__all__ = ["merged", "runnalls_cost", "candidate_pairs", "disjoint_cheapest"]


def merged(wi, mi, Pi, wj, mj, Pj):
    r"""The merged weight, mean and covariance of pairs (module docstring), vectorised.

    Parameters
    ----------
    wi, wj : numpy.ndarray
        Weights, shape `(K,)`.
    mi, mj : numpy.ndarray
        Means, shape `(K, n)`.
    Pi, Pj : numpy.ndarray
        Covariances, shape `(K, n, n)`.

    Returns
    -------
    w : numpy.ndarray
        $w_{ij}$, `(K,)`.
    m : numpy.ndarray
        $\mu_{ij}$, `(K, n)`.
    P : numpy.ndarray
        $P_{ij}$, `(K, n, n)`, symmetrized.

    Examples
    --------
    >>> import numpy as np
    >>> w, m, P = merged(np.array([0.5]), np.array([[-1.0]]), np.array([[[1.0]]]),
    ...                  np.array([0.5]), np.array([[1.0]]), np.array([[[1.0]]]))
    >>> float(w[0]), float(m[0, 0]), float(P[0, 0, 0])
    (1.0, 0.0, 2.0)
    """
    w = wi + wj
    a, b = (wi / w)[:, None], (wj / w)[:, None]
    m = a * mi + b * mj
    d = mi - mj
    P = a[:, :, None] * Pi + b[:, :, None] * Pj + (a * b)[:, :, None] * d[:, :, None] * d[:, None, :]
    return w, m, 0.5 * (P + np.swapaxes(P, 1, 2))


def runnalls_cost(wi, mi, Pi, wj, mj, Pj, logdet_i=None, logdet_j=None) -> np.ndarray:
    r"""The cost per unit merged weight $b_{ij} = B_{ij} / (w_i + w_j)$ of each pair, `(K,)`.

    Parameters
    ----------
    wi, mi, Pi, wj, mj, Pj : numpy.ndarray
        The pairs, shapes as in [`merged`][casmom.mixture.merges.merged].
    logdet_i, logdet_j : numpy.ndarray, optional
        $\log\det P_i$, $\log\det P_j$ when already known, `(K,)`.

    Returns
    -------
    numpy.ndarray
        $b_{ij} \ge 0$; `inf` where a covariance is singular.

    Examples
    --------
    >>> import numpy as np
    >>> one = np.array([[[1.0]]])
    >>> b = runnalls_cost(np.array([0.5]), np.array([[0.0]]), one, np.array([0.5]), np.array([[0.0]]), one)
    >>> float(b[0])
    0.0
    """
    w, _, P = merged(wi, mi, Pi, wj, mj, Pj)
    li = np.linalg.slogdet(Pi)[1] if logdet_i is None else logdet_i
    lj = np.linalg.slogdet(Pj)[1] if logdet_j is None else logdet_j
    sign, lij = np.linalg.slogdet(P)
    with np.errstate(invalid="ignore"):
        b = 0.5 * (lij - (wi * li + wj * lj) / w)
    return np.where((sign > 0) & np.isfinite(b), np.maximum(b, 0.0), np.inf)


def candidate_pairs(mean: np.ndarray, cov: np.ndarray, neighbours: int) -> tuple[np.ndarray, np.ndarray]:
    r"""Index pairs `(i, j)`, `i < j`, of each component and its `neighbours` nearest others (and
    any tied with the last of them) in the metric of the mixture's mean component covariance
    $\bar P^{-1}$ (one $N \times N$ distance table, no Python loop): the pairs whose merge can
    be cheap.

    Parameters
    ----------
    mean : numpy.ndarray
        Component means, `(N, n)`.
    cov : numpy.ndarray
        Component covariances, `(N, n, n)`.
    neighbours : int
        Nearest neighbours per component.

    Returns
    -------
    i, j : numpy.ndarray
        The unique pairs, `(K,)` each.
    """
    N, n = mean.shape
    if N < 2:
        return np.zeros(0, int), np.zeros(0, int)
    Pbar = cov.mean(axis=0) + 1e-300 * np.eye(n)
    lam, U = np.linalg.eigh(Pbar)
    lam = np.maximum(lam, lam.max() * 1e-12 + 1e-300)
    z = (mean @ U) / np.sqrt(lam)
    sq = np.einsum("ki,ki->k", z, z)
    d2 = sq[:, None] + sq[None, :] - 2.0 * (z @ z.T)
    np.fill_diagonal(d2, np.inf)
    k = min(neighbours, N - 1)
    # each row's k-th smallest distance, then every other within it: the k nearest (and any
    # tied with the k-th); a partition of the values costs a third of an argpartition's
    kth = np.partition(d2, k - 1, axis=1)[:, k - 1 : k]
    near = d2 <= kth
    near |= near.T  # a pair once, as (i, j) with i < j, in row-major order
    i, j = np.nonzero(np.triu(near, 1))
    return i, j


def disjoint_cheapest(i: np.ndarray, j: np.ndarray, cost: np.ndarray, limit: int) -> np.ndarray:
    """Positions of at most `limit` pairs, no component in two of them, cheap ones first.

    A locally dominant matching, in rounds of whole-array operations: a pair is taken when it
    is the cheapest remaining pair of both its components; pairs touching a taken component
    drop out; repeat. Each round takes at least the cheapest remaining pair, and the result is
    the greedy (cheapest-first) matching's. The taken pairs are returned by increasing
    cost, the first `limit` of them.

    Parameters
    ----------
    i, j : numpy.ndarray
        The pairs, `(K,)` each.
    cost : numpy.ndarray
        Their costs, `(K,)` (`inf`: never chosen).
    limit : int
        Most pairs chosen.

    Returns
    -------
    numpy.ndarray
        Positions into `i, j, cost`, in increasing cost.

    Examples
    --------
    >>> import numpy as np
    >>> disjoint_cheapest(np.array([0, 0, 1]), np.array([1, 2, 2]), np.array([0.1, 0.2, 0.05]), 5).tolist()
    [2]
    """
    order = np.argsort(cost, kind="stable")
    order = order[np.isfinite(cost[order])]
    if order.size == 0 or limit <= 0:
        return np.zeros(0, int)
    rank = np.empty(order.size, int)
    rank[:] = np.arange(order.size)  # unique ranks: ties broken by position
    ii, jj = i[order], j[order]
    nodes = int(max(ii.max(), jj.max())) + 1
    live = np.ones(order.size, bool)
    taken = []
    while live.any():
        best = np.full(nodes, order.size)
        r = rank[live]
        np.minimum.at(best, ii[live], r)
        np.minimum.at(best, jj[live], r)
        win = live & (best[ii] == rank) & (best[jj] == rank)
        taken.append(np.flatnonzero(win))
        used = np.zeros(nodes, bool)
        used[ii[win]] = used[jj[win]] = True
        live &= ~(used[ii] | used[jj])
    picked = np.sort(np.concatenate(taken))[:limit]
    return order[picked]
