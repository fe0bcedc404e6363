"""Exact moments of linear SDEs, independent of casmom: the provenance of expected values.

For ``dx = A x dt + B dB``, ``E[dB dB^T] = Q dt``, ``X0 ~ N(m0, S0)``:
``mean(t) = expm(A t) m0`` and ``cov(t) = expm(A t) S0 expm(A t)^T + W(t)`` with the
controllability Gramian ``W(t) = int_0^t expm(A s) B Q B^T expm(A s)^T ds`` from Van
Loan's block matrix exponential (C. Van Loan, IEEE TAC 23(3), 1978).
"""

import numpy as np
import scipy.linalg as sl


def linear_moments(A, B, Q, m0, S0, t):
    A = np.asarray(A, float)
    n = A.shape[0]
    D = B @ Q @ B.T
    means, covs = [], []
    for tk in np.atleast_1d(t):
        Phi = sl.expm(A * tk)
        E = sl.expm(np.block([[-A, D], [np.zeros((n, n)), A.T]]) * tk)
        W = E[n:, n:].T @ E[:n, n:]
        means.append(Phi @ m0)
        covs.append(Phi @ S0 @ Phi.T + 0.5 * (W + W.T))
    return np.array(means), np.array(covs)
