"""Symbolic linear algebra on CasADi SX: the Cholesky factor used by the sigma-point
rules (of the tracked covariance) and by the Monte Carlo (of a diffusion matrix given as ``D``),
and the contraction of a vector's Hessian with a matrix (the operator ``T`` of the Gaussian series)."""

from __future__ import annotations

import casadi as ca

__all__ = ["PIVOT_RTOL", "cholesky_sx", "hessian_contraction"]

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


def hessian_contraction(v: ca.SX, x: ca.SX, S: ca.SX) -> ca.SX:
    r"""$\sum_{k,l} S_{kl}\,\partial^2 v_r / \partial x_k \partial x_l$ for each entry $v_r$ of the
    column `v` (a dense column of the same length; `S` is treated as constant in `x`).

    Work proportional to what the result needs, in three steps:

    1. the subexpressions of `v` free of `x` (a symbolic diffusion matrix $D = B Q B^\top$,
       $2n^3$ instructions for the Ornstein-Uhlenbeck model) are replaced by placeholder
       symbols (`casadi.extract_parametric`), so that no derivative pass sweeps them: each
       forward pass of CasADi's AD visits every instruction of the graph, and there are $n$;
    2. two sparse Jacobian passes give the Hessian tensor $H_{r,l,k} = \partial_k \partial_l v_r$
       as the sparse $(R n) \times n$ Jacobian of $\operatorname{vec}(\partial v / \partial x)$;
    3. reshaped to $R \times n^2$, $H$ contracts with $\operatorname{vec}(S)$ in one sparse
       product (the nonzeros of $H$), and the placeholders are substituted back.

    (Contracting first, $(\partial v / \partial x)\,S$, then differentiating column $k$ by
    $x_k$ builds $R n \cdot n$ products, nearly all differentiated to zero: $n^4$ work for
    the $n^2/2$ covariance equations of a dense linear drift, whose Hessians have $O(n)$
    nonzeros each.)
    """
    v = ca.vec(ca.SX(v))
    R, n = v.shape[0], x.shape[0]
    S = ca.SX(S)
    if S.shape != (n, n):
        raise ValueError(f"hessian_contraction: S must be {n} x {n} (the length of x), got shape {S.shape}")
    own = {x[i].element_hash() for i in range(n)}
    others = [s for s in ca.symvar(v) if s.element_hash() not in own]
    holders, parts = [], []
    if others:
        v, holders, parts = ca.extract_parametric(v, ca.vertcat(*others))
    H = ca.jacobian(ca.vec(ca.jacobian(v, x)), x)  # (R n) x n, entry (r + R l, k) = d_k d_l v_r
    out = ca.densify(ca.mtimes(ca.reshape(H, R, n * n), ca.vec(S)))
    return ca.substitute([out], holders, parts)[0] if holders else out
