r"""Polynomials of non-polynomial expressions: the Taylor expansion about a centre, to a total order.

`taylor_expand(expr, x, centre, q)` writes each entry of an expression as a polynomial in
$z = x - c$: the *polynomial part* of the expression exactly (as
[`expand`][casmom.algebra.hierarchy.expand] would), and the part that passes through a
non-polynomial operation (a Hill function's division, an exponential, a square root) as its
Taylor series truncated at total degree $q$,

$$
\varphi(x) \approx \sum_{|\beta| \le q} \frac{\partial^\beta \varphi(c)}{\beta!}\, z^\beta
\qquad \text{(for the non-polynomial part).}
$$

This is the expansion of MomentClosure.jl's central moment equations
(`generate_central_moment_eqs(rn, m, q)`, after Ale, Kirk & Stumpf, J. Chem. Phys. 138,
174101 (2013)): the equation of a central moment $M_i$ keeps the terms
$\binom{i}{j} S_r^{i-j} \frac{1}{k!} D^k a_r(\mu)\, M_{j+k}$ with $|j| + |k| \le q$, i.e. the
generator's integrand $a_r(x)\big((z + s_r)^i - z^i\big)$ expanded to total degree $q$.
Unlike MomentClosure.jl, a polynomial (mass-action) part is never truncated, so a network
whose propensities are all polynomials gets exactly the equations of `expand`.

How: the expression graph is evaluated instruction by instruction (the walker of
`casmom.algebra.sxgraph`) on pairs $(E, T)$, $E$ the exact
polynomial part and $T$ the truncated series (absent until a non-polynomial operation is met):
sums add both parts, a product is $(E_1 E_2,\ [E_1 T_2 + T_1 E_2 + T_1 T_2]_q)$; a smooth
operation $f$ of an operand $u = u_0 + \delta u$ ($u_0$ its constant term) becomes
$\big(0, [\sum_{k \le q} f^{(k)}(u_0)\,\delta u^k / k!]_q\big)$ (and the bivariate series for an
operation of two non-constant operands), with the derivatives $f^{(k)}$ taken by CasADi on one
scalar symbol. An operation that is not smooth (`fabs`, `fmin`, `if_else`, comparisons, ...)
on a state-dependent operand has no Taylor series: such an entry is `None`.
"""

from __future__ import annotations

from math import factorial, pi, sqrt

import casadi as ca

from .hierarchy import MultiIndex, Poly, _apply, order, poly_add, sx_add, sx_mul, unit
from .sxgraph import Instruction, evaluate, sx_function

__all__ = ["SMOOTH_OPS", "Expansion", "taylor_expand"]

#: Operations with a Taylor series at every point of their domain (the others -- fabs, fmin,
#: fmax, if_else, floor, sign, comparisons, logic -- are refused on state-dependent operands).
SMOOTH_OPS = frozenset(
    getattr(ca, f"OP_{name}")
    for name in ("EXP", "LOG", "SQRT", "SIN", "COS", "TAN", "ASIN", "ACOS", "ATAN", "SINH", "COSH", "TANH",
                 "ASINH", "ACOSH", "ATANH", "ERF", "ERFINV", "INV", "LOG1P", "EXPM1", "SQ", "NEG", "TWICE",
                 "DIV", "POW", "CONSTPOW", "ATAN2", "HYPOT", "MUL", "ADD", "SUB", "ASSIGN")
)

Expansion = tuple[Poly, bool]
"""One entry: its polynomial in $z$ (`{beta: coefficient}`) and whether a truncated Taylor
series entered it (`False`: the entry is a polynomial, expanded exactly)."""


def taylor_expand(expr: ca.SX, x: ca.SX, centre: ca.SX, q: int) -> list[Expansion | None]:
    r"""Each entry of `vec(expr)` as a polynomial in $z = x - \text{centre}$: exact where it is a
    polynomial, its non-polynomial part Taylor-expanded to total degree `q` (module docstring).

    Parameters
    ----------
    expr : casadi.SX
        Any shape; symbols other than `x` are coefficients (parameters, time, the centre).
    x : casadi.SX (n, 1)
        The state.
    centre : casadi.SX (n, 1)
        The expansion point (the tracked mean).
    q : int
        The total degree at which the series is truncated, >= 1.

    Returns
    -------
    list of (Poly, bool) or None
        Per entry: the polynomial `{beta: coefficient}` and whether it is a truncated series;
        `None` where the entry applies a non-smooth operation to the state.

    Raises
    ------
    ValueError
        If `q` is not an integer >= 1.
    """
    if isinstance(q, bool) or not isinstance(q, int) or q < 1:
        raise ValueError(f"taylor_expand: the order q must be an integer >= 1, got {q!r}")
    expr = ca.SX(expr)
    n = x.shape[0]
    centre = ca.SX(centre)
    others = [s for s in ca.symvar(expr) if not ca.depends_on(s, x)]
    fun = sx_function("taylor", [x, ca.vertcat(*others) if others else ca.SX(0, 1)], [expr])
    zero = (0,) * n

    def on_input(ins: Instruction):
        i_in, nz = ins.where
        if i_in != 0:
            return ({zero: others[nz]}, None)
        p = {unit(n, nz): ca.SX(1)}
        if not centre[nz].is_zero():
            p[zero] = centre[nz]
        return (p, None)

    out = evaluate(
        fun,
        on_input=on_input,
        on_const=lambda ins: ({zero: ca.SX(ins.value)} if ins.value != 0 else {}, None),
        on_op=lambda ins, args: _op(ins.op, args, zero, q),
        missing=({}, None),
    )[0]
    return [None if v is None else (poly_add(v[0], v[1]) if v[1] is not None else dict(v[0]), v[1] is not None)
            for v in out]


def _op(op: int, args: list, zero: MultiIndex, q: int):
    if any(a is None for a in args):
        return None
    if all(a[1] is None for a in args):
        exact = _apply(op, [a[0] for a in args], zero)  # a polynomial operation: no truncation
        if exact is not None:
            return (exact, None)
    if op not in SMOOTH_OPS:
        return None
    E = [a[0] for a in args]
    T = [a[1] for a in args]
    if op in (ca.OP_ADD, ca.OP_SUB):
        sign = 1.0 if op == ca.OP_ADD else -1.0
        return (poly_add(E[0], E[1], sign), _add_series(T[0], T[1], sign))
    if op in (ca.OP_NEG, ca.OP_TWICE, ca.OP_ASSIGN):
        c = {ca.OP_NEG: -1.0, ca.OP_TWICE: 2.0, ca.OP_ASSIGN: 1.0}[op]
        return ({k: sx_mul(c, v) for k, v in E[0].items()}, None if T[0] is None else
                {k: sx_mul(c, v) for k, v in T[0].items()})
    if op in (ca.OP_MUL, ca.OP_SQ):
        (e1, t1), (e2, t2) = (args[0], args[1]) if op == ca.OP_MUL else (args[0], args[0])
        exact = _mul(e1, e2, None)
        series = _add_series(_add_series(_mul(e1, t2, q), _mul(t1, e2, q)), _mul(t1, t2, q))
        return (exact, series)
    # a smooth non-polynomial operation: the Taylor series of f about the operands' constant terms
    series = [_truncate(poly_add(e, t) if t is not None else e, q) for e, t in args]
    if len(series) == 1 or _is_constant(series[1], zero):
        return ({}, _unary_series(op, series, zero, q))
    if _is_constant(series[0], zero):
        return ({}, _unary_series(op, series, zero, q, position=1))
    if op == ca.OP_DIV:  # a / b = a * (1 / b)
        return ({}, _mul(series[0], _unary_series(ca.OP_INV, series[1:], zero, q), q))
    if op in (ca.OP_POW, ca.OP_CONSTPOW):  # a ** b = exp(b log a)
        log_a = _unary_series(ca.OP_LOG, series[:1], zero, q)
        return ({}, _unary_series(ca.OP_EXP, [_mul(series[1], log_a, q)], zero, q))
    return ({}, _binary_series(op, series, zero, q))


def _is_constant(p: Poly, zero: MultiIndex) -> bool:
    return all(k == zero for k in p)


def _truncate(p: Poly, q: int) -> Poly:
    return {k: v for k, v in p.items() if order(k) <= q}


def _add_series(a: Poly | None, b: Poly | None, sign: float = 1.0) -> Poly | None:
    if a is None and b is None:
        return None
    if b is None:
        return a
    if a is None:
        return b if sign == 1.0 else {k: sx_mul(sign, v) for k, v in b.items()}
    return poly_add(a, b, sign)


def _mul(a: Poly | None, b: Poly | None, q: int | None) -> Poly | None:
    """`a * b`, truncated at total degree `q` (`None`: not truncated); `None` if either is absent."""
    if a is None or b is None:
        return None
    out: Poly = {}
    for ka, va in a.items():
        for kb, vb in b.items():
            k = tuple(i + j for i, j in zip(ka, kb, strict=True))
            if q is not None and order(k) > q:
                continue
            v = sx_mul(va, vb)
            out[k] = sx_add(out[k], v) if k in out else v
    return out


def _split(p: Poly, zero: MultiIndex) -> tuple[ca.SX, Poly]:
    """The constant term and the rest (no constant term)."""
    return p.get(zero, ca.SX(0)), {k: v for k, v in p.items() if k != zero}


def _powers(d: Poly, zero: MultiIndex, q: int) -> list[Poly]:
    """`d^0 .. d^q` truncated at degree `q` (`d` has no constant term, so `d^k` starts at degree k)."""
    out = [{zero: ca.SX(1)}]
    for _ in range(q):
        out.append(_mul(out[-1], d, q))
    return out


def _unary_series(op: int, series: list[Poly], zero: MultiIndex, q: int, position: int = 0) -> Poly:
    r"""$f(u_0 + \delta u) = \sum_{k \le q} c_k\, \delta u^k$, truncated, for the operand at
    `position` (the other, if any, constant in $x$), with $c_k = f^{(k)}(u_0)/k!$ from
    `_coefficients`."""
    args = [_split(p, zero)[0] for p in series]
    u0, du = _split(series[position], zero)
    if len(args) == 1:
        coefs = _coefficients(op, u0, q)
    elif op == ca.OP_DIV and position == 1:  # c / u
        coefs = [sx_mul(args[0], c) for c in _coefficients(ca.OP_INV, u0, q)]
    elif op in (ca.OP_POW, ca.OP_CONSTPOW) and position == 0:  # u ** c
        coefs = _power_coefficients(u0, args[1], q)
    elif op in (ca.OP_POW, ca.OP_CONSTPOW):  # c ** u = exp(u log c)
        base = ca.power(args[0], u0)
        coefs = [base * ca.power(ca.log(args[0]), k) / factorial(k) for k in range(q + 1)]
    else:
        return _jacobian_series(op, series, zero, q, position)
    if coefs is None:
        return _jacobian_series(op, series, zero, q, position)
    out: Poly = {}
    for c, pw in zip(coefs, _powers(du, zero, q), strict=True):
        for beta, v in pw.items():
            term = sx_mul(c, v)
            out[beta] = sx_add(out[beta], term) if beta in out else term
    return out


# -- univariate Taylor coefficients ------------------------------------------------------------
# c_k = f^(k)(u0) / k!, the coefficients of f(u0 + t) in t, by the recurrences of Taylor-mode
# differentiation on truncated series in t (Griewank & Walther, "Evaluating Derivatives",
# ch. 13): a k-th derivative of the expression graph by repeated casadi.jacobian grows ~3x per
# order (20/s: 56k instructions at k = 10), these stay O(k^2).
def _t_mul(a: list, b: list, q: int) -> list:
    return [sum((sx_mul(a[j], b[k - j]) for j in range(k + 1)), ca.SX(0)) for k in range(q + 1)]


def _t_inv(b: list, q: int) -> list:
    w = [1 / b[0]]
    for k in range(1, q + 1):
        w.append(-sum((sx_mul(b[j], w[k - j]) for j in range(1, k + 1)), ca.SX(0)) * w[0])
    return w


def _t_pow(b: list, r, q: int) -> list:
    """`b ** r` for a constant `r` (b[0] != 0): v_k = sum_j ((r + 1) j - k) b_j v_{k-j} / (k b_0)."""
    v = [ca.power(b[0], r)]
    for k in range(1, q + 1):
        v.append(sum((sx_mul((r + 1) * j - k, sx_mul(b[j], v[k - j])) for j in range(1, k + 1)), ca.SX(0))
                 / (k * b[0]))
    return v


def _t_exp(a: list, q: int) -> list:
    v = [ca.exp(a[0])]
    for k in range(1, q + 1):
        v.append(sum((sx_mul(j, sx_mul(a[j], v[k - j])) for j in range(1, k + 1)), ca.SX(0)) / k)
    return v


def _t_integral(c0, derivative: list, q: int) -> list:
    """The series of `f` from `f(u0) = c0` and the series of `f'(u0 + t)` (to order q - 1)."""
    return [c0] + [derivative[k - 1] / k for k in range(1, q + 1)]


def _coefficients(op: int, u0: ca.SX, q: int) -> list | None:
    """`[c_0, ..., c_q]` of `f(u0 + t)` for the unary operation `op` (None: not known here)."""
    t = [u0, ca.SX(1)] + [ca.SX(0)] * (q - 1)  # the series of u0 + t
    f0 = ca.SX.unary(op, u0)
    if op == ca.OP_EXP:
        return _t_exp(t, q)
    if op == ca.OP_EXPM1:
        return [f0] + _t_exp(t, q)[1:]
    if op == ca.OP_INV:
        return _t_inv(t, q)
    if op == ca.OP_SQRT:
        return _t_pow(t, 0.5, q)
    if op in (ca.OP_LOG, ca.OP_LOG1P):
        base = t if op == ca.OP_LOG else [1 + u0] + t[1:]
        return _t_integral(f0, _t_inv(base, q), q)
    if op in (ca.OP_SIN, ca.OP_COS):
        sin, cos = ca.sin(u0), ca.cos(u0)
        cyc = [sin, cos, -sin, -cos] if op == ca.OP_SIN else [cos, -sin, -cos, sin]
        return [cyc[k % 4] / factorial(k) for k in range(q + 1)]
    if op in (ca.OP_SINH, ca.OP_COSH):
        e, m = ca.exp(u0), ca.exp(-u0)
        sign = -1 if op == ca.OP_SINH else 1
        return [(e + sign * (-1) ** k * m) / (2 * factorial(k)) for k in range(q + 1)]
    if op in (ca.OP_TAN, ca.OP_TANH):  # f' = 1 +- f^2
        sign = 1 if op == ca.OP_TAN else -1
        c = [f0]
        for k in range(1, q + 1):
            sq = sum((sx_mul(c[j], c[k - 1 - j]) for j in range(k)), ca.SX(0))
            c.append(((1 if k == 1 else 0) + sign * sq) / k)
        return c
    square = _t_mul(t, t, q)  # (u0 + t)^2
    if op == ca.OP_ATAN:  # 1 / (1 + u^2)
        return _t_integral(f0, _t_inv([1 + square[0]] + square[1:], q), q)
    if op == ca.OP_ATANH:  # 1 / (1 - u^2)
        return _t_integral(f0, _t_inv([1 - square[0]] + [-v for v in square[1:]], q), q)
    if op in (ca.OP_ASIN, ca.OP_ACOS):  # +-(1 - u^2)^(-1/2)
        d = _t_pow([1 - square[0]] + [-v for v in square[1:]], -0.5, q)
        return _t_integral(f0, d if op == ca.OP_ASIN else [-v for v in d], q)
    if op == ca.OP_ASINH:  # (1 + u^2)^(-1/2)
        return _t_integral(f0, _t_pow([1 + square[0]] + square[1:], -0.5, q), q)
    if op == ca.OP_ACOSH:  # (u^2 - 1)^(-1/2)
        return _t_integral(f0, _t_pow([square[0] - 1] + square[1:], -0.5, q), q)
    if op == ca.OP_ERF:  # 2/sqrt(pi) exp(-u^2)
        g = _t_exp([-v for v in square], q)
        return _t_integral(f0, [2 / sqrt(pi) * v for v in g], q)
    return None


def _power_coefficients(u0: ca.SX, r: ca.SX, q: int) -> list:
    """`(u0 + t) ** r`, `r` constant in x (generalized binomial: c_k = binom(r, k) u0^(r - k))."""
    out, c = [], ca.SX(1)
    for k in range(q + 1):
        out.append(sx_mul(c, ca.power(u0, r - k)))
        c = c * (r - k) / (k + 1)
    return out


def _jacobian_series(op: int, series: list[Poly], zero: MultiIndex, q: int, position: int) -> Poly:
    """The series by repeated `casadi.jacobian` (operations without a recurrence above: erfinv,
    atan2 or hypot of one state-dependent operand)."""
    s = ca.SX.sym("s")
    args = [_split(p, zero)[0] for p in series]
    u0, du = _split(series[position], zero)
    call = [s if i == position else a for i, a in enumerate(args)]
    g = ca.SX.unary(op, call[0]) if len(call) == 1 else ca.SX.binary(op, call[0], call[1])
    out: Poly = {}
    for k, pw in enumerate(_powers(du, zero, q)):
        coef = ca.substitute(g, s, u0) / factorial(k)
        for beta, v in pw.items():
            term = sx_mul(coef, v)
            out[beta] = sx_add(out[beta], term) if beta in out else term
        g = ca.jacobian(g, s)
    return out


def _binary_series(op: int, series: list[Poly], zero: MultiIndex, q: int) -> Poly:
    r"""$f(u_0 + \delta u, v_0 + \delta v) = \sum_{i + j \le q} \partial_u^i \partial_v^j f(u_0, v_0)\,
    \delta u^i \delta v^j / (i!\,j!)$, truncated."""
    s, r = ca.SX.sym("s"), ca.SX.sym("r")
    (u0, du), (v0, dv) = _split(series[0], zero), _split(series[1], zero)
    pu, pv = _powers(du, zero, q), _powers(dv, zero, q)
    f = ca.SX.binary(op, s, r)
    out: Poly = {}
    gi = f
    for i in range(q + 1):
        gij = gi
        for j in range(q + 1 - i):
            coef = ca.substitute(ca.substitute(gij, s, u0), r, v0) / (factorial(i) * factorial(j))
            for beta, v in _mul(pu[i], pv[j], q).items():
                term = sx_mul(coef, v)
                out[beta] = sx_add(out[beta], term) if beta in out else term
            gij = ca.jacobian(gij, r)
        gi = ca.jacobian(gi, s)
    return out
