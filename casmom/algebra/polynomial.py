r"""Polynomial degree of a CasADi SX expression in a chosen set of symbols.

The Gaussian closure takes exact expectations of polynomial integrands through
$\mathbb{E}[p(X)] = (e^{T} p)(\mu)$, a series that stops after $\lfloor \deg p / 2 \rfloor$
terms; the exactness report needs the same degree. We read it off the expression graph
(CasADi's instruction list) rather than by differentiating until the result vanishes, which
never terminates for a non-polynomial integrand.
"""

from __future__ import annotations

import casadi as ca

__all__ = ["polynomial_degree", "polynomial_degrees"]

_ADDITIVE = {ca.OP_ADD, ca.OP_SUB}
_SAME = {ca.OP_NEG, ca.OP_TWICE, ca.OP_ASSIGN}
_INPUT, _OUTPUT, _CONST = ca.OP_INPUT, ca.OP_OUTPUT, ca.OP_CONST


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
    need; a structurally zero entry has degree 0.
    """
    expr = ca.densify(ca.vec(ca.SX(expr)))
    others = [s for s in ca.symvar(expr) if not ca.depends_on(s, x)]
    fun = ca.Function("deg", [x, ca.vertcat(*others) if others else ca.SX(0, 1)], [expr])
    work: dict[int, int | None] = {}
    const: dict[int, float] = {}
    result: list[int | None] = [0] * expr.numel()
    for k in range(fun.n_instructions()):
        op = fun.instruction_id(k)
        ins = fun.instruction_input(k)
        outs = fun.instruction_output(k)
        if op == _INPUT:
            work[outs[0]] = 1 if ins[0] == 0 else 0
            const.pop(outs[0], None)
            continue
        if op == _OUTPUT:
            result[outs[1]] = work[ins[0]]
            continue
        o = outs[0]
        if op == _CONST:
            work[o] = 0
            const[o] = float(fun.instruction_constant(k))
            continue
        args = [work[i] for i in ins]
        cvals = [const.get(i) for i in ins]
        if all(a == 0 for a in args):
            d: int | None = 0
        elif any(a is None for a in args):
            d = None
        elif op in _ADDITIVE:
            d = max(args)
        elif op in _SAME:
            d = args[0]
        elif op == ca.OP_MUL:
            d = args[0] + args[1]
        elif op == ca.OP_SQ:
            d = 2 * args[0]
        elif op == ca.OP_DIV:
            d = args[0] if args[1] == 0 else None
        elif op in (ca.OP_POW, ca.OP_CONSTPOW):
            e = cvals[1]
            if args[1] == 0 and e is not None and e >= 0 and float(e).is_integer():
                d = args[0] * int(e)
            else:
                d = None
        else:
            d = None
        work[o] = d
        # A constant-folded result is only tracked for OP_CONST; anything computed
        # is treated as a general degree-0 value, which is conservative for POW.
        const.pop(o, None)
    return result

