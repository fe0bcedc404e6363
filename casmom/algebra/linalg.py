"""Linear algebra for the moment systems: the symbolic Cholesky factor used by the
sigma-point rules (of the tracked covariance) and by the Monte Carlo (of a diffusion matrix
given as ``D``), and the one LDL^T pivot recursion behind every positive-definiteness test
(numpy stacks, CasADi MX trajectories, SX expressions)."""

from __future__ import annotations

import casadi as ca

__all__ = ["PIVOT_RTOL", "all_positive", "cholesky_sx", "ldl_pivots"]

#: A Cholesky pivot with ``|d_j| <= PIVOT_RTOL |S_jj|`` is a direction of zero variance.
PIVOT_RTOL = 1e-10

def cholesky_sx(S: ca.SX, *, rtol: float = PIVOT_RTOL) -> ca.SX:
    r"""Lower-triangular $L$ with $S = LL^\top$, as a CasADi `SX` expression.

    The Cholesky–Banachiewicz recurrence, column by column:

    $$
    \begin{aligned}
    d_j &= S_{jj} - \textstyle\sum_{k<j} L_{jk}^2 && \text{(the pivot)}\\
    L_{jj} &= \sqrt{d_j} && (0 \text{ if } |d_j| \le \mathrm{rtol}\,|S_{jj}|)\\
    L_{ij} &= \big(S_{ij} - \textstyle\sum_{k<j} L_{ik} L_{jk}\big) / L_{jj}, \quad i > j
      && (0 \text{ where } L_{jj} = 0)
    \end{aligned}
    $$

    A zero pivot is a direction of zero variance (a semidefinite $S$, e.g. a state known
    exactly at the initial time): its column is zero, which is the correct factor of a positive
    semi-definite matrix. A negative pivot ($S$ not positive semi-definite) gives
    $\sqrt{d_j} = \mathrm{NaN}$ on purpose, so that no number computed from an invalid factor is
    passed on; `casmom.propagate` reports it with the time. `ca.chol` exists for SX too, but
    divides by a zero pivot. Only the upper triangle of $S$ is read (the packing of the moment
    state).
    """
    S = ca.SX(S)
    n = S.shape[0]
    if S.shape != (n, n):
        raise ValueError(f"cholesky_sx needs a square matrix, got shape {S.shape}")
    L = ca.SX.zeros(n, n)
    for j in range(n):
        d = S[j, j]
        for k in range(j):
            d = d - L[j, k] ** 2
        ljj = ca.if_else(ca.fabs(d) <= rtol * ca.fabs(S[j, j]), 0, ca.sqrt(d))
        L[j, j] = ljj
        for i in range(j + 1, n):
            acc = S[j, i]  # upper triangle: S[j, i] == S[i, j]
            for k in range(j):
                acc = acc - L[i, k] * L[j, k]
            L[i, j] = ca.if_else(ljj > 0, acc / ljj, 0)
    return L


def ldl_pivots(a, N: int) -> list:
    r"""The pivots $d_j$ of $A = L D L^\top$ ($L$ unit lower triangular, no pivoting) of the
    symmetric $N \times N$ matrix whose lower entries are ``a[i][j]`` ($i \ge j$).

    $$
    d_j = a_{jj} - \sum_{k<j} L_{jk} u_{jk}, \qquad
    u_{ij} = a_{ij} - \sum_{k<j} L_{ik} u_{jk}, \qquad L_{ij} = u_{ij} / d_j \quad (i > j).
    $$

    $A$ is positive definite iff every $d_j > 0$ ($d_j = \det A_j / \det A_{j-1}$, Sylvester's
    criterion); a zero or NaN pivot makes the later ones NaN (or infinite), which fail
    ``> 0`` too, so no pivoting or guard is needed for the test.  No square roots: the same
    test as a Cholesky factorization in $N^3/6$ multiply-adds.  Works entrywise on anything
    with ``+ - * /``: numpy arrays (one matrix per element: a stack's ``a[:, i, j]``, or the
    rows of a packed trajectory), CasADi MX rows (one matrix per output time, each operation
    one C loop) or SX scalars.
    """
    u: dict = {}
    low: dict = {}
    d = []
    for j in range(N):
        dj = a[j][j]
        for k in range(j):
            dj = dj - low[j, k] * u[j, k]
        d.append(dj)
        for i in range(j + 1, N):
            uij = a[i][j]
            for k in range(j):
                uij = uij - low[i, k] * u[j, k]
            u[i, j] = uij
            low[i, j] = uij / dj
    return d


def all_positive(pivots, logic_and, start):
    """The elementwise AND of ``pivot > 0`` over ``pivots`` (`ldl_pivots`), from
    ``start`` (``1``/``True``): ``logic_and`` is ``numpy.logical_and`` or ``casadi.logic_and``."""
    ok = start
    for d in pivots:
        ok = logic_and(ok, d > 0)
    return ok
