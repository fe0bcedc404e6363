r"""Polynomial degree of a CasADi SX expression in a chosen set of symbols.

The Gaussian closure takes exact expectations of polynomial integrands through
$\mathbb{E}[p(X)] = (e^{T} p)(\mu)$, a series that stops after $\lfloor \deg p / 2 \rfloor$
terms; the exactness report needs the same degree. We read it off the expression graph
(CasADi's instruction list) rather than by differentiating until the result vanishes, which
never terminates for a non-polynomial integrand.
"""

from __future__ import annotations

import casadi as ca

from .sxgraph import Instruction, evaluate, sx_function

__all__ = ["polynomial_degree", "polynomial_degrees"]

_ADDITIVE = {ca.OP_ADD, ca.OP_SUB}
_SAME = {ca.OP_NEG, ca.OP_TWICE, ca.OP_ASSIGN}


def polynomial_degree(expr: ca.SX, x: ca.SX) -> int | None:
    """Total degree of `expr` (any shape) as a polynomial in the symbols `x`.

    Every other symbol counts as a constant.  Returns `None` when some entry is
    not a polynomial in `x` (`sin(x)`, `1/x`, `x**0.5`, ...).
    """
    degs = polynomial_degrees(expr, x)
    if any(d is None for d in degs):
        return None
    return max(degs, default=0)


def polynomial_degrees(expr: ca.SX, x: ca.SX) -> list[int | None]:
    """Degree in `x` of each entry of `ca.vec(expr)` (`None`: not a polynomial).

    Structural: `x - x` has degree 1, an upper bound, which is all the closures
    need; a structurally zero entry has degree 0. Each slot of the instruction list
    (`casmom.algebra.sxgraph`) carries `(degree, constant value or None)`; the
    constant is known only for literal constants, which is what an integer power needs.

    The subexpressions free of `x` have degree 0 whatever they compute, so they are replaced
    by placeholder symbols first (`casadi.extract_parametric`) and the walk, in Python, visits
    only the part of the graph that involves `x` (for the Ornstein-Uhlenbeck covariance
    integrands, the $2n^3$ instructions of a symbolic $B Q B^\top$ are skipped).
    """
    expr = ca.SX(expr)
    others = [s for s in ca.symvar(expr) if not ca.depends_on(s, x)]
    if others:
        expr, holders, _ = ca.extract_parametric(expr, ca.vertcat(*others))
        others += holders
    fun = sx_function("deg", [x, ca.vertcat(*others) if others else ca.SX(0, 1)], [expr])
    out = evaluate(
        fun,
        on_input=lambda ins: (1 if ins.where[0] == 0 else 0, None),
        on_const=lambda ins: (0, ins.value),
        on_op=_degree_of,
        missing=(0, None),
    )[0]
    return [d for d, _ in out]


def _degree_of(ins: Instruction, operands: list) -> tuple[int | None, None]:
    op = ins.op
    args = [a for a, _ in operands]
    if all(a == 0 for a in args):
        return 0, None
    if any(a is None for a in args):
        return None, None
    if op in _ADDITIVE:
        return max(args), None
    if op in _SAME:
        return args[0], None
    if op == ca.OP_MUL:
        return args[0] + args[1], None
    if op == ca.OP_SQ:
        return 2 * args[0], None
    if op == ca.OP_DIV:
        return (args[0] if args[1] == 0 else None), None
    if op in (ca.OP_POW, ca.OP_CONSTPOW):
        e = operands[1][1]
        if args[1] == 0 and e is not None and e >= 0 and float(e).is_integer():
            return args[0] * int(e), None
    return None, None
