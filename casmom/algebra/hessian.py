r"""The contraction of a vector's Hessian with a matrix, $\sum_{kl} S_{kl}\,\partial_k \partial_l v$:
the operator ``T`` of the Gaussian series ([`gaussian_series`][casmom.closures.gaussian.gaussian_series])."""

from __future__ import annotations

import casadi as ca

__all__ = ["hessian_contraction"]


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
