"""Sigma-point and cubature rules inside the Gaussian closure.

Provenance of the expected numbers: the moments of N(0, I) in closed form
(E[Z^a] = prod_i (a_i - 1)!! for even a_i, else 0); the exact Gaussian expectation
of a polynomial under N(mu, Sigma) from the Isserlis series (casmom's
``gaussian_series``, itself checked against closed forms in the core tests) and,
independently, the affine change of variables mu + L z applied to the closed-form
N(0, I) moments; numpy's Cholesky; the Lyapunov/expm solution of a linear SDE
(tests/exact.py); and an independent scipy integration of a hand-written 2x2
sigma-point ODE for the time at which its covariance loses definiteness.
"""

from __future__ import annotations

import itertools
import math
import re

import casadi as ca
import numpy as np
import pytest
from exact import linear_moments
from scipy.integrate import solve_ivp

import casmom
from casmom.closures import GaussianClosure, MomentSymbols, resolve_closure
from casmom.closures.gaussian import DEFAULT_RULE, gaussian_series
from casmom.closures.sigma_points import (
    FifthDegree,
    GaussHermite,
    SphericalRadial3,
    UnscentedTransform,
    cholesky_sx,
    parse_rule,
    rule_expectation,
)
from casmom.models import ornstein_uhlenbeck, rigid_body

RULES = [
    UnscentedTransform(),
    UnscentedTransform(alpha=1.0, beta=2.0, kappa=1.0),
    SphericalRadial3(),
    FifthDegree(),
    GaussHermite(2),
    GaussHermite(3),
]


def _dfact(k: int) -> int:
    return 1 if k <= 0 else k * _dfact(k - 2)


def _std_normal_moment(a) -> float:
    """E[prod Z_i^a_i], Z ~ N(0, I): prod (a_i - 1)!! (closed form)."""
    return float(np.prod([0 if ai % 2 else _dfact(ai - 1) for ai in a]))


def _exponents(n: int, dmax: int):
    return [a for a in itertools.product(range(dmax + 1), repeat=n) if sum(a) <= dmax]


def _random_gaussian(n: int, seed: int):
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(n, n))
    return rng.normal(size=n), A @ A.T / n + 0.3 * np.eye(n)


def _closed(phi, n, mu, S, rule):
    """The rule's E[phi] through the symbolic path (cholesky_sx + map), evaluated numerically."""
    x = ca.SX.sym("x", n)
    m = ca.SX.sym("m", n)
    Sig = ca.SX.sym("S", n, n)
    val = rule_expectation(phi(x), x, m, Sig, rule)
    return np.array(ca.Function("e", [m, Sig], [val])(mu, S)).ravel()


def _isserlis(phi, n, mu, S):
    x = ca.SX.sym("x", n)
    m = ca.SX.sym("m", n)
    Sig = ca.SX.sym("S", n, n)
    return np.array(ca.Function("e", [m, Sig], [gaussian_series(phi(x), MomentSymbols(x, m, Sig), 4)])(mu, S)).ravel()


@pytest.mark.parametrize("rule", RULES, ids=repr)
def test_nodes_integrate_standard_normal_monomials_up_to_degree(rule):
    n = 3
    xi, w = rule.nodes(n)
    assert xi.shape == (rule.num_points(n), n)
    for a in _exponents(n, rule.degree):
        got = w @ np.prod(xi ** np.array(a), axis=1)
        assert got == pytest.approx(_std_normal_moment(a), abs=1e-12), a


@pytest.mark.parametrize(
    ("rule", "a"),
    [
        # One monomial of degree d+1 each rule gets wrong: its degree is tight.
        (UnscentedTransform(), (2, 2, 0)),  # rule: 0, exact: 1
        (SphericalRadial3(), (2, 2, 0)),
        (FifthDegree(), (6, 0, 0)),  # rule: 9, exact: 15
        (GaussHermite(2), (4, 0, 0)),  # rule: 1, exact: 3
        (GaussHermite(3), (6, 0, 0)),  # rule: 9, exact: 15
    ],
    ids=repr,
)
def test_degree_is_tight(rule, a):
    xi, w = rule.nodes(3)
    got = w @ np.prod(xi ** np.array(a), axis=1)
    assert abs(got - _std_normal_moment(a)) > 0.5


@pytest.mark.parametrize("rule", RULES, ids=repr)
def test_symbolic_rule_reproduces_mean_covariance_and_polynomials(rule):
    n = 3
    mu, S = _random_gaussian(n, 1)
    # Mean and covariance of the Gaussian itself: closed form (the parameters).
    mean = _closed(lambda x: x, n, mu, S, rule)
    np.testing.assert_allclose(mean, mu, rtol=0, atol=1e-12)
    cov = _closed(lambda x: ca.vec(ca.mtimes(x - mu, (x - mu).T)), n, mu, S, rule).reshape(n, n)
    np.testing.assert_allclose(cov, S, rtol=0, atol=1e-12)
    # Every monomial of degree <= d: against the exact (Isserlis) expectation.
    def monomials(x):
        terms = [np.prod([x[i] ** ai for i, ai in enumerate(a)]) for a in _exponents(n, rule.degree)]
        return ca.vertcat(*[ca.times(1, m) for m in terms])
    got = _closed(monomials, n, mu, S, rule)
    want = _isserlis(monomials, n, mu, S)
    np.testing.assert_allclose(got, want, rtol=1e-11, atol=1e-11)


def test_fifth_degree_rule_in_six_dimensions_against_closed_form():
    # n = 6 is the two-body dimension, where the axis weight (4 - n)/18 is negative.
    n = 6
    rule = FifthDegree()
    xi, w = rule.nodes(n)
    assert xi.shape[0] == 2 * n * n + 1 == 73
    assert w[1] == pytest.approx(-1 / 9)
    for a in _exponents(n, 5):
        assert w @ np.prod(xi ** np.array(a), axis=1) == pytest.approx(_std_normal_moment(a), abs=1e-12), a


def test_fifth_degree_in_one_dimension_is_three_point_gauss_hermite():
    # Closed form: 3-point Gauss-Hermite nodes 0, +-sqrt(3), weights 2/3, 1/6, 1/6.
    xi, w = FifthDegree().nodes(1)
    order = np.argsort(xi[:, 0])
    np.testing.assert_allclose(xi[order, 0], [-math.sqrt(3), 0, math.sqrt(3)], atol=1e-15)
    np.testing.assert_allclose(w[order], [1 / 6, 2 / 3, 1 / 6], atol=1e-15)


def test_non_polynomial_integrand_converges_with_gauss_hermite_order():
    # E[exp(a x)] for x ~ N(m, s^2) is exp(a m + a^2 s^2 / 2) (closed form); GH of order p
    # has error falling faster than any power: order 10 is within 1e-12 relative.
    m, s, a = 0.3, 0.5, 1.7
    want = math.exp(a * m + a * a * s * s / 2)
    errs = [abs(_closed(lambda x: ca.exp(a * x), 1, np.array([m]), np.array([[s * s]]), GaussHermite(p))[0] - want)
            for p in (2, 4, 10)]
    assert errs[0] > errs[1] > errs[2]
    assert errs[2] < 1e-12 * want


def test_unscented_transform_beta_is_the_covariance_centre_weight():
    # y = x^2, x ~ N(m, s^2): Var y = 4 m^2 s^2 + 2 s^4 (closed form).  UT(alpha=1, kappa=0)
    # in 1-D puts W0 = 0 and gives 4 m^2 s^2 + beta s^4: exact exactly for beta = 2.
    m, s = 0.7, 0.4
    exact_var = 4 * m * m * s * s + 2 * s**4
    for beta, want in ((2.0, exact_var), (0.0, exact_var - 2 * s**4)):
        ybar, cov = UnscentedTransform(alpha=1.0, beta=beta, kappa=0.0).transform(lambda x: x**2, [m], [[s * s]])
        assert ybar[0] == pytest.approx(m * m + s * s, rel=1e-14)
        assert cov[0, 0] == pytest.approx(want, rel=1e-12)


def test_unscented_transform_weights():
    # lambda = alpha^2 (n + kappa) - n; W0 = lambda / (n + lambda); Wi = 1 / (2 (n + lambda)).
    ut = UnscentedTransform(alpha=0.5, beta=2.0, kappa=1.0)
    n = 3
    lam = 0.25 * (n + 1.0) - n
    xi, w = ut.nodes(n)
    assert w[0] == pytest.approx(lam / (n + lam))
    np.testing.assert_allclose(w[1:], 1 / (2 * (n + lam)))
    np.testing.assert_allclose(np.abs(xi[1:]).max(axis=1), math.sqrt(n + lam))
    assert ut.covariance_weights(n)[0] == pytest.approx(lam / (n + lam) + 1 - 0.25 + 2.0)


# -- Cholesky ---------------------------------------------------------------------------


def _chol(S):
    Ss = ca.SX.sym("S", *S.shape)
    return np.array(ca.Function("L", [Ss], [cholesky_sx(Ss)])(S))


def test_symbolic_cholesky_matches_numpy_and_handles_semidefinite():
    _, S = _random_gaussian(5, 3)
    np.testing.assert_allclose(_chol(S), np.linalg.cholesky(S), rtol=1e-13, atol=1e-14)
    # Rank 2 in R^4 with zero-variance directions: a valid factor with zero columns, no NaN.
    B = np.array([[1.0, 0.0], [0.0, 0.0], [0.5, 2.0], [0.0, 0.0]])
    S = B @ B.T
    L = _chol(S)
    assert np.all(np.isfinite(L))
    np.testing.assert_allclose(L @ L.T, S, atol=1e-14)
    np.testing.assert_array_equal(_chol(np.zeros((3, 3))), np.zeros((3, 3)))


def test_symbolic_cholesky_marks_indefinite_with_nan():
    S = np.array([[1.0, 2.0], [2.0, 1.0]])  # eigenvalues 3 and -1
    assert np.isnan(_chol(S)[1, 1])


# -- inside the closure ----------------------------------------------------------------


def _sym(n):
    return MomentSymbols(ca.SX.sym("x", n), ca.SX.sym("m", n), ca.SX.sym("S", n, n))


def test_closure_mixes_exact_series_and_rule_entry_by_entry():
    sym = _sym(2)
    x = sym.x
    phi = ca.vertcat(x[0] ** 3 * x[1], ca.sin(x[1]), x[0])
    c = GaussianClosure(rule=SphericalRadial3()).expectation(phi, sym, what="test")
    assert c.exactness == ("exact_if_gaussian", "approximate", "exact")
    assert c.degree == (4, None, 1)
    assert c.rules == ("isserlis", "sr3 (degree 3, 4 points)", "isserlis")
    assert c.rule == "isserlis+sr3 (degree 3, 4 points)"
    # Numbers: x0^3 x1 and x0 exactly (Isserlis, independent of the rule); sin via the rule:
    # E[sin X1] = sin(m1) exp(-S11/2) (closed form), within the rule's error for small S.
    mu, S = np.array([0.4, 0.2]), np.array([[0.02, 0.005], [0.005, 0.01]])
    f = ca.Function("e", [sym.mu, sym.Sigma], [c.value])
    got = np.array(f(mu, S)).ravel()
    want0 = _isserlis(lambda y: y[0] ** 3 * y[1], 2, mu, S)[0]
    assert got[0] == pytest.approx(want0, rel=1e-13)
    assert got[2] == pytest.approx(mu[0], rel=1e-15)
    assert got[1] == pytest.approx(math.sin(0.2) * math.exp(-0.005), rel=1e-5)


def test_polynomials_through_the_rule_are_labelled_by_the_rules_degree():
    sym = _sym(2)
    x = sym.x
    phi = ca.vertcat(x[0] ** 2, x[0] ** 3 * x[1], x[1] ** 6)
    c = GaussianClosure(rule=FifthDegree(), polynomials="rule").expectation(phi, sym, what="test")
    assert c.exactness == ("exact", "exact_if_gaussian", "approximate")
    assert set(c.rules) == {"fifth (degree 5, 9 points)"}


def test_default_rule_and_names():
    assert GaussianClosure().rule == DEFAULT_RULE
    assert resolve_closure("gaussian:sr3") == GaussianClosure(rule=SphericalRadial3())
    assert resolve_closure("gaussian:gh4") == GaussianClosure(rule=GaussHermite(4))
    assert resolve_closure("gaussian:ut(alpha=0.5,kappa=1)") == GaussianClosure(
        rule=UnscentedTransform(alpha=0.5, kappa=1.0)
    )
    assert resolve_closure("gaussian:isserlis").rule is None
    assert parse_rule("cubature") == SphericalRadial3()


@pytest.mark.parametrize(
    "rule",
    [SphericalRadial3(), UnscentedTransform(kappa=1.0), FifthDegree(), GaussHermite(2)],
    ids=repr,
)
def test_linear_sde_through_a_rule_is_exact(rule):
    # Every integrand sent through the rule (polynomials='rule'); a linear SDE's are of
    # degree <= 2, so any rule of degree >= 2 is exact.  Reference: expm / Van Loan.
    sde = ornstein_uhlenbeck(3)
    A = np.array([[-1.0, 0.5, 0.0], [-0.5, -0.7, 0.2], [0.0, -0.3, -0.4]])
    B = np.array([[1.0, 0.0, 0.0], [0.2, 0.5, 0.0], [0.0, 0.0, 0.8]])
    Q = np.diag([0.3, 0.2, 0.1])
    m0, S0 = np.array([1.0, -0.5, 0.3]), np.diag([0.1, 0.2, 0.05])
    t = np.linspace(0, 3, 7)
    system = casmom.MomentSystem(sde, GaussianClosure(rule=rule, polynomials="rule"))
    assert system.exact
    assert {e.rule for e in system.equations} == {rule.label(3)}
    sol = casmom.propagate(system, t, mean0=m0, cov0=S0, params={"A": A, "B": B, "Q": Q})
    mean, cov = linear_moments(A, B, Q, m0, S0, t)
    np.testing.assert_allclose(sol.mean, mean, rtol=1e-7, atol=1e-9)
    np.testing.assert_allclose(sol.cov, cov, rtol=1e-7, atol=1e-9)


# a closure this test expects to be inadequate: its warning is expected


@pytest.mark.filterwarnings("ignore:the estimated error of the:casmom.ClosureErrorWarning")
def test_degree_one_rule_is_not_exact_for_a_linear_sde():
    # Gauss-Hermite order 1 (the mean point only) gives E[f (x - mu)^T] = 0: the covariance
    # equation loses A Sigma, and the report says so.
    sde = ornstein_uhlenbeck(2)
    system = casmom.MomentSystem(sde, GaussianClosure(rule=GaussHermite(1), polynomials="rule"))
    assert not system.exact
    sol = casmom.propagate(system, np.linspace(0, 1, 3), mean0=np.ones(2), cov0=0.1 * np.eye(2))
    _, cov = linear_moments(-np.eye(2), np.eye(2), np.eye(2), np.ones(2), 0.1 * np.eye(2), [1.0])
    assert abs(sol.cov[-1, 0, 0] - cov[0, 0, 0]) > 0.05


# -- bad input --------------------------------------------------------------------------


def test_rule_not_defined_for_the_dimension():
    with pytest.raises(ValueError, match=r"kappa=-3.*not defined for n = 2.*n \+ kappa > 0.*kappa > -2"):
        UnscentedTransform(kappa=-3.0).nodes(2)
    with pytest.raises(ValueError, match=r"7\^6 = 117649 points.*max_points=20000.*FifthDegree"):
        GaussHermite(7).nodes(6)
    with pytest.raises(ValueError, match=r"alpha=\.\.\.\) must be > 0.*got 0"):
        UnscentedTransform(alpha=0.0)
    with pytest.raises(ValueError, match=r"order=\.\.\.\) must be a positive integer, got 0"):
        GaussHermite(0)
    # Through a model: the closure reports it when the system is built.
    sde = rigid_body()
    with pytest.raises(ValueError, match="not defined for n = 3"):
        casmom.MomentSystem(sde, GaussianClosure(rule=UnscentedTransform(kappa=-5.0), polynomials="rule"))


def test_bad_rule_names_and_types():
    with pytest.raises(ValueError, match=r"unknown sigma-point rule 'gh-3'.*'sr3'.*'gh<p>'"):
        resolve_closure("gaussian:gh-3")
    with pytest.raises(ValueError, match=r"unknown option\(s\) \['gamma'\] for UnscentedTransform.*'kappa'"):
        parse_rule("ut(gamma=1)")
    with pytest.raises(ValueError, match=r"key=value"):
        parse_rule("ut(alpha)")
    with pytest.raises(TypeError, match=r"rule=\.\.\.\) must be a sigma-point rule.*got 'sr3' \(str\)"):
        GaussianClosure(rule="sr3")
    with pytest.raises(ValueError, match=r"polynomials=\.\.\.\) must be 'exact'.*got 'all'"):
        GaussianClosure(polynomials="all")


def test_rule_none_keeps_the_polynomial_only_error():
    sym = _sym(1)
    with pytest.raises(ValueError, match=r"rule=None.*d/dt mean.*not a polynomial.*'gaussian:sr3'"):
        GaussianClosure(rule=None).expectation(ca.sin(sym.x), sym, what="d/dt mean")


def _crossing_sde():
    """dx1 = dB, dx2 = -EPS sin(x2) dt + s(x1) dB with s = exp(-x1^2): D = [[1, s], [s, s^2]]
    is rank one pointwise, but a rule with a negative centre weight makes E_c[D] indefinite.
    (The weak drift makes the integrands depend on x2, i.e. on the second Cholesky column.)"""
    x = ca.SX.sym("x", 2)
    s = ca.exp(-x[0] ** 2)
    drift = ca.vertcat(0, -EPS * ca.sin(x[1]))
    return casmom.SDE(state=x, drift=drift, diffusion=ca.vertcat(1, s), name="crossing")


EPS = 0.01


def _crossing_reference(S0, c, w0, wi):
    """Independent reference: the same 2x2 moment ODE assembled by hand in numpy (UT nodes
    0, +-sqrt(c) L e_i, weights w0, wi; mean stays 0), integrated by scipy until the
    Cholesky pivot of Sigma_22 reaches zero."""
    def Ed(S):
        # 2x2 Cholesky by hand; the pivot is clipped at 0 so that trial stages past the
        # crossing stay finite (the event below locates the crossing itself).
        l11 = math.sqrt(S[0, 0])
        l21 = S[0, 1] / l11
        L = np.array([[l11, 0.0], [l21, math.sqrt(max(S[1, 1] - l21 * l21, 0.0))]])
        pts = [np.zeros(2)] + [sg * math.sqrt(c) * L[:, i] for i in range(2) for sg in (1, -1)]
        w = np.array([w0] + [wi] * 4)
        s = np.array([math.exp(-p[0] ** 2) for p in pts])
        f2 = np.array([-EPS * math.sin(p[1]) for p in pts])  # the mean stays 0 by symmetry
        x1 = np.array([p[0] for p in pts])
        x2 = np.array([p[1] for p in pts])
        return np.array([[1.0, w @ s + w @ (f2 * x1)], [0.0, w @ s**2 + 2 * w @ (f2 * x2)]])

    def rhs(_, y):
        S = np.array([[y[0], y[1]], [y[1], y[2]]])
        d = Ed(S)
        return [d[0, 0], d[0, 1], d[1, 1]]

    def pivot(_, y):
        return y[2] - y[1] ** 2 / y[0]

    pivot.terminal = True
    sol = solve_ivp(rhs, (0, 5), [S0[0, 0], S0[0, 1], S0[1, 1]], events=pivot, rtol=1e-11, atol=1e-13)
    return float(sol.t_events[0][0])


def test_covariance_not_positive_definite_at_the_sigma_points_is_reported_with_the_time():
    ut = UnscentedTransform(alpha=1.0, beta=2.0, kappa=-1.5)  # n + kappa = 0.5, W0 = -3, Wi = 1
    S0 = np.array([[1.0, 0.0], [0.0, 0.1]])
    t_cross = _crossing_reference(S0, 0.5, -3.0, 1.0)
    assert 0.05 < t_cross < 1.0
    system = casmom.MomentSystem(_crossing_sde(), GaussianClosure(rule=ut))
    with pytest.raises(casmom.IntegrationError) as err:
        casmom.propagate(system, np.linspace(0, 1.0, 5), mean0=np.zeros(2), cov0=S0)
    msg = str(err.value)
    assert "covariance not positive definite at the sigma points" in msg
    t_rep = float(re.search(r"sigma points at t = ([0-9.e+-]+)", msg).group(1))
    assert t_rep == pytest.approx(t_cross, rel=1e-3)
    assert err.value.solution.t[-1] <= t_rep


def test_failure_diagnosis_stays_out_of_systems_without_sigma_points():
    # The rigid body's integrands are all polynomials: no sigma points are drawn, so a
    # failure there must not be blamed on them (the diagnosis even sees an indefinite Sigma).
    system = casmom.MomentSystem(rigid_body(), "gaussian")
    assert {e.rule for e in system.equations} == {"isserlis"}
    m = casmom.initial_moments(system, [0.02, 0.02, 0.02], 2e-5)
    m[3] = -1.0  # Sigma_11 < 0
    assert GaussianClosure().explain_failure(system, 0.0, 1.0, m, np.zeros(6), advance=None) is None
