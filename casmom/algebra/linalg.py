"""Symbolic linear algebra on CasADi SX: the Cholesky factor used by the sigma-point
rules (of the tracked covariance) and by the Monte Carlo (of a diffusion matrix given as ``D``)."""

from __future__ import annotations

import casadi as ca

__all__ = ["PIVOT_RTOL", "cholesky_sx"]

#: A Cholesky pivot with ``|d_j| <= PIVOT_RTOL |S_jj|`` is a direction of zero variance.
PIVOT_RTOL = 1e-10

def cholesky_sx(S: ca.SX, *, rtol: float = PIVOT_RTOL) -> ca.SX:
    """Lower-triangular ``L`` with ``S = L L^T``, as a CasADi ``SX`` expression.

    The Cholesky-Banachiewicz recurrence, column by column::

        d_j  = S_jj - sum_{k<j} L_jk^2                      (the pivot)
        L_jj = sqrt(d_j)                                    (0 if |d_j| <= rtol |S_jj|)
        L_ij = (S_ij - sum_{k<j} L_ik L_jk) / L_jj,  i > j  (0 where L_jj = 0)

    A zero pivot is a direction of zero variance (a semidefinite ``S``, e.g. a state
    known exactly at the initial time): its column is zero, which is the correct
    factor of a positive semi-definite matrix.  A negative pivot (``S`` not positive
    semi-definite) gives ``sqrt(d_j) = NaN`` on purpose, so that no number computed
    from an invalid factor is passed on; :func:`casmom.propagate` reports it with the
    time.  ``ca.chol`` exists for SX too, but divides by a zero pivot.
    Only the upper triangle of ``S`` is read (the packing of the moment state).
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
