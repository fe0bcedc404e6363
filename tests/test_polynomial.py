"""Polynomial degree read off the expression graph (closed forms by inspection)."""

import casadi as ca
import numpy as np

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
