"""The one walker of CasADi's SX instruction list (casmom.algebra.sxgraph).

Provenance: the walker, run over floats, must reproduce CasADi's own evaluation of the same
Function (a second implementation), and its readers (polynomial degree, expansion, the numpy
lowering) must agree with hand-counted degrees / coefficients.
"""

import casadi as ca
import numpy as np
import pytest

from casmom.algebra.hierarchy import expand
from casmom.algebra.polynomial import polynomial_degrees
from casmom.algebra.sxgraph import evaluate, instructions, op_name, sx_function
from casmom.montecarlo.lower import lower

_FLOAT_OPS = {
    ca.OP_ADD: lambda a, b: a + b, ca.OP_SUB: lambda a, b: a - b, ca.OP_MUL: lambda a, b: a * b,
    ca.OP_DIV: lambda a, b: a / b, ca.OP_NEG: lambda a: -a, ca.OP_SQ: lambda a: a * a,
    ca.OP_TWICE: lambda a: 2 * a, ca.OP_SIN: np.sin, ca.OP_EXP: np.exp, ca.OP_SQRT: np.sqrt,
    ca.OP_CONSTPOW: lambda a, b: a**b, ca.OP_POW: lambda a, b: a**b, ca.OP_ASSIGN: lambda a: a,
}


def test_walker_over_floats_reproduces_casadi_evaluation():
    x = ca.SX.sym("x", 3)
    p = ca.SX.sym("p")
    first = ca.vertcat(ca.sin(x[0]) * x[1] + x[2] ** 3, ca.exp(p * x[0]) / (1 + x[1] ** 2))
    outs = [first, ca.sqrt(p) * x[2] - 2 * x[0]]
    fun = sx_function("f", [x, p], outs)
    xv, pv = np.array([0.3, -1.2, 0.7]), 2.5
    values = [list(xv), [pv]]
    res = evaluate(
        fun,
        on_input=lambda ins: values[ins.where[0]][ins.where[1]],
        on_const=lambda ins: ins.value,
        on_op=lambda ins, args: _FLOAT_OPS[ins.op](*args),
    )
    expected = [np.array(v).ravel() for v in fun(xv, pv)]
    for got, want in zip(res, expected, strict=True):
        np.testing.assert_allclose(got, want, rtol=1e-15)
    kinds = {ins.kind for ins in instructions(fun)}
    assert kinds == {"input", "const", "op", "output"}
    assert op_name(ca.OP_SIN) == "OP_SIN"


def test_readers_share_the_walker():
    x = ca.SX.sym("x", 2)
    c = ca.SX.sym("c")
    e = ca.vertcat(c * x[0] ** 2 * x[1], ca.sin(x[0]), x[1] / 2, ca.SX(0))
    # Degrees counted by hand: 3, not a polynomial, 1, 0 (a structural zero).
    assert polynomial_degrees(e, x) == [3, None, 1, 0]
    polys = expand(e, x)
    assert polys[1] is None and polys[3] == {}
    assert set(polys[0]) == {(2, 1)} and ca.is_equal(ca.simplify(polys[0][(2, 1)] - c), ca.SX(0))
    assert float(polys[2][(0, 1)]) == pytest.approx(0.5)
    # The numpy lowering (Monte Carlo) walks the same list: same values as CasADi.
    fn = lower("g", [x, c], [e])
    out = np.zeros(4)
    fn(out, [0.4, 1.5], [3.0])
    np.testing.assert_allclose(out, np.array(ca.Function("g", [x, c], [e])([0.4, 1.5], 3.0)).ravel(), rtol=1e-15)
