"""The Taylor expansion of non-polynomial integrands (casmom.algebra.taylor) and the closures
that use it on a non-polynomial propensity.

Provenance: every coefficient is checked against a second implementation, the derivative of
the expression by repeated casadi.jacobian divided by beta!, at a random point; the
closure's equations against MomentClosure.jl's documented central moment expansion
(docs/src/theory/moment_expansion_CME.md of augustinas1/MomentClosure.jl), transcribed below.
"""

from __future__ import annotations

import math

import casadi as ca
import numpy as np
import pytest

import casmom
from casmom import Param
from casmom.algebra.hierarchy import expand
from casmom.algebra.taylor import taylor_expand
from casmom.closures import CumulantClosure, GammaClosure, LogNormalClosure
from casmom.reactions import Reaction, ReactionNetwork

X = ca.SX.sym("x", 2)
MU = ca.SX.sym("mu", 2)
POINT = np.array([0.4, 0.3])
SMOOTH = {
    "exp": ca.exp(X[0] * X[1]), "log": ca.log(1 + X[0] + X[1] ** 2), "sqrt": ca.sqrt(2 + X[0]),
    "sin": ca.sin(X[0] - X[1]), "cos": ca.cos(2 * X[0]), "tan": ca.tan(X[0]), "tanh": ca.tanh(X[0] + X[1]),
    "atan": ca.atan(2 * X[0]), "atanh": ca.atanh(X[0]), "asin": ca.asin(X[0]), "acos": ca.acos(X[1]),
    "asinh": ca.asinh(X[0]), "acosh": ca.acosh(2 + X[0]), "erf": ca.erf(X[0]), "sinh": ca.sinh(X[0]),
    "cosh": ca.cosh(X[1]), "expm1": ca.expm1(X[0]), "log1p": ca.log1p(X[0]), "pow": (1 + X[0]) ** X[1],
    "constpow": (1 + X[0]) ** 1.7, "base pow": 2 ** X[0], "div": X[0] / (1 + X[1]), "inv": 1 / (2 + X[0]),
    "erfinv": ca.erfinv(X[0] / 2), "atan2": ca.atan2(X[0], 2.0), "hypot": ca.hypot(X[0], X[1]),
    "hill times a polynomial": 3.0 / (1 + (X[0] / 0.7) ** 2) * X[1] ** 2 + X[0] ** 3,
}


def _derivative_over_factorial(e, beta):
    d = e
    for i, b in enumerate(beta):
        for _ in range(b):
            d = ca.jacobian(d, X[i])
    return float(ca.Function("d", [X], [d])(POINT)) / math.prod(math.factorial(b) for b in beta)


@pytest.mark.parametrize("name", list(SMOOTH))
def test_taylor_coefficients_are_the_derivatives(name):
    q = 5
    (poly, series), = taylor_expand(SMOOTH[name], X, MU, q)
    assert series
    for b0 in range(q + 1):
        for b1 in range(q + 1 - b0):
            got = float(ca.Function("c", [MU], [poly.get((b0, b1), ca.SX(0))])(POINT))
            assert got == pytest.approx(_derivative_over_factorial(SMOOTH[name], (b0, b1)), rel=1e-10, abs=1e-12)


def test_polynomial_parts_stay_exact_and_the_series_stays_small():
    # x0^3 x1^4 has degree 7 > q = 4: kept whole (expand's polynomial), the Hill part truncated at 4
    e = X[0] ** 3 * X[1] ** 4 + 1 / (1 + X[0] ** 2)
    (poly, series), = taylor_expand(e, X, MU, 4)
    exact = expand(X[0] ** 3 * X[1] ** 4, X, MU)[0]
    assert series and max(sum(b) for b in poly) == 7
    for beta in exact:
        if sum(beta) > 4:
            assert float(ca.Function("c", [MU], [poly[beta] - exact[beta]])(POINT)) == 0.0
    # a polynomial is not a series
    (poly, series), = taylor_expand(X[0] * X[1] - 2, X, MU, 3)
    assert not series
    # the coefficients grow ~ q^2, not like repeated derivatives of the graph (3x per order)
    (poly, _), = taylor_expand(20 / (1 + (X[0] / 10) ** 2), X, MU, 12)
    assert ca.Function("c", [MU], [ca.vertcat(*poly.values())]).n_instructions() < 1000
    # no series for a non-smooth operation of the state
    assert taylor_expand(ca.vertcat(ca.fabs(X[0]), ca.fmax(X[0], 1), ca.if_else(X[0] > 0, 1, 2)), X, MU, 3) == \
        [None, None, None]
    with pytest.raises(ValueError, match=r"order q must be an integer >= 1, got 0"):
        taylor_expand(X[0], X, MU, 0)


def _autorepressor(a=20.0, kd=2.0, g=1.0):
    """P is made at a / (1 + (P / Kd)^2) (negative autoregulation, a Hill function) and decays at g P."""
    prm = [Param("a", ca.SX.sym("a"), a), Param("Kd", ca.SX.sym("Kd"), kd), Param("g", ca.SX.sym("g"), g)]
    return ReactionNetwork(
        ["P"], [Reaction({}, {"P": 1}, None, propensity=lambda s, p: p["a"] / (1 + (s["P"] / p["Kd"]) ** 2),
                         name="repressed birth"), Reaction({"P": 1}, {}, "g")],
        params=prm, name="autorepressor")


def test_cumulant_closure_of_a_hill_propensity_is_momentclosures_expansion():
    """MomentClosure.jl (moment_expansion_CME.md): with D^k a_r the k-th derivative at the mean,
    d mu/dt = sum_r S_r sum_{k <= q} D^k a_r / k! M_k and
    d M_i/dt = sum_r sum_{j <= i-1} binom(i, j) S_r^(i-j) sum_{k <= q - j} D^k a_r / k! M_{j+k} - i mu' M_{i-1};
    then its "normal" closure: cumulants of orders m+1..q set to zero. One species, m = 4, q = 6,
    at arbitrary moments: casmom's cumulant:4 right-hand side must be that, to rounding."""
    a, kd, g = 20.0, 2.0, 1.0
    system = casmom.make_system(_autorepressor(a, kd, g).cme(), "cumulant:4")
    mu, M = 3.7, {2: 1.9, 3: 0.8, 4: 11.0}
    m = np.array([mu, M[2], M[3], M[4]])
    r = np.array(system.rhs(0.0, m, [a, kd, g])).ravel()
    q = 6
    # cumulants 5, 6 zero: M5 = 10 M2 M3 (kappa2 kappa3), M6 = 15 M2^3 + 10 M3^2 + 15 M2 (M4 - 3 M2^2)
    k4 = M[4] - 3 * M[2] ** 2
    M[5] = 10 * M[2] * M[3]
    M[6] = 15 * M[2] ** 3 + 10 * M[3] ** 2 + 15 * M[2] * k4
    M[0], M[1] = 1.0, 0.0
    s = ca.SX.sym("s")
    hill = a / (1 + (s / kd) ** 2)
    d = [hill]
    for _ in range(q):
        d.append(ca.jacobian(d[-1], s))
    Da = [[float(ca.Function("d", [s], [dk])(mu)) for dk in d], [g * mu, g] + [0.0] * (q - 1)]  # birth, death
    S = [1, -1]
    dmu = sum(S[r_] * sum(Da[r_][k] / math.factorial(k) * M[k] for k in range(q + 1)) for r_ in range(2))
    assert r[0] == pytest.approx(dmu, rel=1e-12)
    for i in (2, 3, 4):
        want = 0.0
        for r_ in range(2):
            for j in range(i):
                want += math.comb(i, j) * S[r_] ** (i - j) * sum(
                    Da[r_][k] / math.factorial(k) * M[j + k] for k in range(q - j + 1))
        want -= i * dmu * M[i - 1]
        assert r[i - 1] == pytest.approx(want, rel=1e-11), i
    # and it says so: every equation is Taylor-expanded, so none is exact
    report = system.exactness()
    assert all(v["rhs_closure"] == "approximate" and not v["value_exact"] for v in report.values())
    assert {v["rule"] for v in report.values()} == {"taylor6 + cumulant neglect"}


def test_positive_closures_of_a_hill_propensity_use_the_same_expansion():
    """lognormal/gamma with q = 4: d mu/dt = sum_k D^k a / k! E_law[(X - mu)^k] - g mu, the central
    moments of the law from its raw ones (1 species: E[X^k] = mu^k (1 + s/mu^2)^(k(k-1)/2) for the
    log-normal, prod_{l<k} (mu + l s/mu) for the gamma)."""
    a, kd, g = 20.0, 2.0, 1.0
    mu, var = 3.7, 1.9
    s = ca.SX.sym("s")
    d = [a / (1 + (s / kd) ** 2)]
    for _ in range(4):
        d.append(ca.jacobian(d[-1], s))
    Da = [float(ca.Function("d", [s], [dk])(mu)) for dk in d]
    raw = {"lognormal": lambda k: mu**k * (1 + var / mu**2) ** (k * (k - 1) / 2),
           "gamma": lambda k: math.prod(mu + j * var / mu for j in range(k))}
    for name, closure in (("lognormal", LogNormalClosure()), ("gamma", GammaClosure())):
        system = casmom.make_system(_autorepressor(a, kd, g).cme(), closure)
        r = np.array(system.rhs(0.0, [mu, var], [a, kd, g])).ravel()
        central = [sum(math.comb(k, j) * (-mu) ** (k - j) * raw[name](j) for j in range(k + 1)) for k in range(5)]
        want = sum(Da[k] / math.factorial(k) * central[k] for k in range(5)) - g * mu
        assert r[0] == pytest.approx(want, rel=1e-11), name
        assert system.exactness()["mean[P]"]["rule"] == f"taylor4 + {name}"


def test_taylor_orders_are_checked_and_refine():
    with pytest.raises(ValueError, match=r"Taylor order q must be an integer from the closure's order 4 to 24.*got 3"):
        CumulantClosure(4, taylor_order=3)
    with pytest.raises(ValueError, match=r"GammaClosure\(taylor_order=...\).*got 1"):
        GammaClosure(taylor_order=1)
    with pytest.raises(ValueError, match=r"got 2.5"):
        LogNormalClosure(taylor_order=2.5)
    assert [CumulantClosure(k).taylor for k in (2, 3, 4, 5, 6)] == [4, 4, 6, 6, 8]
    assert CumulantClosure(3).refinement(None) == CumulantClosure(4)
    assert CumulantClosure(3, taylor_order=5).refinement(None).taylor_order == 7
    assert CumulantClosure(4, taylor_order=8).describe()["taylor_order"] == 8
    # a non-smooth propensity has no expansion: the message names the closure and the operation
    clip = ReactionNetwork(["A"], [Reaction({}, {"A": 1}, None, propensity=lambda s, p: ca.fmax(5 - s["A"], 0)),
                                   Reaction({"A": 1}, {}, 1.0)])
    with pytest.raises(ValueError, match=r"closure 'cumulant:3': .* not smooth \(fabs, fmin/fmax, if_else"):
        casmom.make_system(clip.cme(), "cumulant:3")
    with pytest.raises(ValueError, match=r"closure 'gamma': .* not smooth"):
        casmom.make_system(clip.cme(), "gamma")
