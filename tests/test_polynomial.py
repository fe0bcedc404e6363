"""Polynomial degree read off the expression graph, and the Hessian contraction of the
Gaussian series (closed forms by inspection)."""

import casadi as ca
import numpy as np

from casmom.algebra.hessian import hessian_contraction
from casmom.algebra.polynomial import polynomial_degree, polynomial_degrees

x = ca.SX.sym("x", 2)
p = ca.SX.sym("p")


def test_degrees_of_known_expressions():
    assert polynomial_degree(x[0] ** 3 * p, x) == 3
    assert polynomial_degree(ca.sin(p) * x[0] * x[1] / p, x) == 2  # parameters are constants
    assert polynomial_degree(ca.dot(x, x) ** 2, x) == 4
    assert polynomial_degree(np.pi * ca.SX.ones(2, 2), x) == 0
    assert polynomial_degree(ca.exp(x[0]), x) is None
    assert polynomial_degree(1 / x[0], x) is None
    assert polynomial_degree(ca.sqrt(x[0]), x) is None
    assert polynomial_degree(x[0] ** p, x) is None  # symbolic exponent: not a polynomial


def test_per_entry_degrees():
    e = ca.vertcat(x[0] ** 3 * p, ca.sin(x[0]), 0, p, x[0] * x[1] / p)
    assert polynomial_degrees(e, x) == [3, None, 0, 0, 2]


def test_degrees_through_extracted_parameter_parts():
    # x-free subexpressions are set aside before the walk: their degree is 0 whatever they are,
    # and a symbolic exponent stays non-polynomial (closed forms by inspection)
    q = ca.sin(p * p) + p**3
    e = ca.vertcat(q * x[0] ** 2, x[0] ** (p * p), q + x[1], ca.exp(q), x[0] ** 2.0 * ca.exp(q))
    assert polynomial_degrees(e, x) == [2, None, 1, 0, 2]


def test_hessian_contraction_closed_forms():
    # sum_kl S_kl d2 v / dx_k dx_l for v = x^T A x (= tr(S (A + A^T))) and for
    # v = p^2 x0^3 x1 + sin(p) (= p^2 (6 x0 x1 S00 + 6 x0^2 S01), S symmetric); x-free parts dropped
    A = np.array([[1.0, 2.0], [-3.0, 0.5]])
    s = ca.SX.sym("s", 3)
    S = ca.vertcat(ca.horzcat(s[0], s[1]), ca.horzcat(s[1], s[2]))
    v = ca.vertcat(ca.mtimes([x.T, ca.DM(A), x]), p**2 * x[0] ** 3 * x[1] + ca.sin(p))
    f = ca.Function("f", [x, p, s], [hessian_contraction(v, x, S)])
    xv, pv, sv = np.array([0.7, -1.3]), 1.9, np.array([0.4, 0.1, 0.9])
    Sv = np.array([[sv[0], sv[1]], [sv[1], sv[2]]])
    want = [np.trace(Sv @ (A + A.T)), pv**2 * (6 * xv[0] * xv[1] * Sv[0, 0] + 6 * xv[0] ** 2 * Sv[0, 1])]
    np.testing.assert_allclose(np.array(f(xv, pv, sv)).ravel(), want, rtol=1e-14)
