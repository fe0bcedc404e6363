"""Exact moments of linear SDEs, independent of casmom: the provenance of expected values.

For ``dx = A x dt + B dB``, ``E[dB dB^T] = Q dt``, ``X0 ~ N(m0, S0)``, ``D = B Q B^T``:
``mean(t) = expm(A t) m0`` and ``cov(t) = expm(A t) (S0 - S_inf) expm(A t)^T + S_inf``,
where ``A S_inf + S_inf A^T + D = 0`` (continuous Lyapunov equation; A must be stable).
For an unstable A, Van Loan's block exponential (C. Van Loan, IEEE TAC 23(3), 1978) gives
the Gramian instead; it loses accuracy through exp(-A t) when A is strongly stable, which is
why the Lyapunov form is preferred.
"""

import numpy as np
import scipy.linalg as sl


def linear_moments(A, B, Q, m0, S0, t):
    A = np.asarray(A, float)
    n = A.shape[0]
    D = B @ Q @ B.T
    stable = np.max(np.linalg.eigvals(A).real) < 0
    S_inf = sl.solve_continuous_lyapunov(A, -D) if stable else None
    means, covs = [], []
    for tk in np.atleast_1d(t):
        Phi = sl.expm(A * tk)
        if stable:
            S = Phi @ (S0 - S_inf) @ Phi.T + S_inf
        else:
            E = sl.expm(np.block([[-A, D], [np.zeros((n, n)), A.T]]) * tk)
            S = Phi @ S0 @ Phi.T + E[n:, n:].T @ E[:n, n:]
        means.append(Phi @ m0)
        covs.append(0.5 * (S + S.T))
    return np.array(means), np.array(covs)
