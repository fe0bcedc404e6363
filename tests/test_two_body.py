"""The two-body model, its invariants' moment equations, the paper's h bounds, bad input.

Provenance: generator identities checked at random points against the hand
derivation (L h = tr(Q)|r|^2 - r^T Q r; L E = tr(Q)/2; L(h^2) = 2 h L h + 4 w^T Q w,
w = |r|^2 v - (r.v) r), which docs/two_body.md derives; the bound constants from
their closed forms; E[E](t) = E[E](0) + tr(Q) t / 2 (exact: L E is constant); a
Monte Carlo of the SDE (casmom.montecarlo, weak order 2) with a z-score bound.
"""

from __future__ import annotations

import json

import casadi as ca
import numpy as np
import pytest

import casmom
from casmom.bounds import h_rate_coefficients
from casmom.closures import GaussianClosure
from casmom.closures.gaussian import DEFAULT_RULE
from casmom.generator import diffusion_part, generator
from casmom.models import MODELS, two_body
from casmom.models.two_body import DEFAULT_CASE

Q_DIAG = np.array([1e-5, 2e-5, 4e-5])

# E is not a polynomial, so its initial moments come from the closure's rule (a warning says so).
pytestmark = pytest.mark.filterwarnings("ignore:invariant 'E' is not a polynomial")


@pytest.fixture(scope="module")
def system():
    return casmom.MomentSystem(two_body(), "gaussian")


@pytest.fixture(scope="module")
def solution(system):
    t = np.linspace(0.0, 4.0, 41)
    return casmom.propagate(system, t, mean0=DEFAULT_CASE["mean0"], cov0=DEFAULT_CASE["cov0"])


def _at_random_points(expr_fn, sde, k=20, seed=0, Q=Q_DIAG):
    rng = np.random.default_rng(seed)
    x = sde.state
    f = ca.Function("f", [x, sde.param_vector], [expr_fn(x)])
    p = sde.flat_params(sde.resolve_params({"Q": Q}))
    return [(xi, float(f(xi, p))) for xi in rng.normal(size=(k, 6))]


def test_model_layout_and_registration():
    sde = two_body()
    assert sde.n == 6 and sde.state_names == ("rx", "ry", "rz", "vx", "vy", "vz")
    assert set(sde.invariants) == {"h", "E"}
    assert sde.param("Q").shape == (3,)
    full = two_body(Q=np.diag(Q_DIAG))
    assert full.param("Q").shape == (3, 3)
    case = MODELS["two-body"]
    # The default case as issue #3 specifies it (casmom run two-body with no options).
    np.testing.assert_array_equal(case.mean0, [1, 0, 0, 0, 1.1, 0.2])
    np.testing.assert_array_equal(case.cov0, 1e-6 * np.eye(6))
    assert (case.t_final, case.dt_out, case.closure) == (10.0, 0.05, "gaussian")
    for name in ("h", "E"):
        assert casmom.check_invariance(sde, name, sde.invariants[name]).invariant


def test_generator_of_h_and_of_E_match_the_hand_derivation():
    sde = two_body()
    Q = np.diag(Q_DIAG)
    lh = _at_random_points(lambda x: generator(sde.invariants["h"], sde), sde)
    for x, val in lh:
        r = x[:3]
        assert val == pytest.approx(np.trace(Q) * r @ r - r @ Q @ r, rel=1e-12)
    # L E = tr(Q)/2 exactly: the Ito term alone is free of x (E_vv = I), the transport term
    # vanishes (E is invariant), so the closure has nothing to approximate.
    d = diffusion_part(sde.invariants["E"], sde)
    assert not ca.depends_on(d, sde.state)
    for _, val in _at_random_points(lambda x: d, sde):
        assert val == pytest.approx(0.5 * Q_DIAG.sum(), rel=1e-14)


@pytest.mark.parametrize("Q", [np.diag(Q_DIAG), 3e-5 * np.eye(3)], ids=["diag", "pI"])
def test_generator_of_h_squared_and_the_8p_identity(Q):
    sde = two_body(Q=Q)
    h = sde.invariants["h"]
    vals = _at_random_points(lambda x: diffusion_part(h**2, sde), sde, Q=Q)
    lo_c, hi_c = h_rate_coefficients(Q)["second_moment"]
    for x, val in vals:
        r, v = x[:3], x[3:]
        hh = np.sum(np.cross(r, v) ** 2)
        w = (r @ r) * v - (r @ v) * r
        hand = 2 * hh * (np.trace(Q) * r @ r - r @ Q @ r) + 4 * w @ Q @ w
        assert val == pytest.approx(hand, rel=1e-11)
        assert lo_c * hh * (r @ r) <= val * (1 + 1e-12) and val <= hi_c * hh * (r @ r) * (1 + 1e-12)
        if np.allclose(Q, Q[0, 0] * np.eye(3)):
            # Q = pI: L(h^2) = 8 p h |r|^2 (the paper's summary has 24 p).
            assert val == pytest.approx(8 * Q[0, 0] * hh * (r @ r), rel=1e-11)


def test_bound_constants_closed_form():
    # tr Q = 7e-5, lambda_min = 1e-5, lambda_max = 4e-5.
    c = h_rate_coefficients(np.diag(Q_DIAG))
    assert c["mean"] == pytest.approx((3e-5, 6e-5), rel=1e-12)
    assert c["second_moment"] == pytest.approx((2 * 5e-5, 2 * 14e-5), rel=1e-12)
    assert h_rate_coefficients(2e-5 * np.eye(3))["second_moment"] == pytest.approx((16e-5, 16e-5))


def test_exactness_report(system):
    eq = {e.name: e for e in system.equations}
    assert (eq["E.mean"].rhs_closure, eq["E.mean"].degree) == ("exact", 0)
    # Its right-hand side is exact (L E = tr(Q)/2), but E = |v|^2/2 - mu/|r| is not a polynomial:
    # its initial E[E], Var E come from the cubature rule, so the propagated value is not exact.
    assert not eq["E.mean"].value_exact and eq["E.mean"].initial.startswith("gaussian closure")
    assert (eq["h.mean"].rhs_closure, eq["h.mean"].degree, eq["h.mean"].rule) == ("exact", 2, "isserlis")
    assert not eq["h.mean"].value_exact  # it needs E[r r^T], which the closure approximates
    assert eq["h.var"].rhs_closure == "exact_if_gaussian" and eq["h.var"].degree == 6
    assert eq["E.var"].rhs_closure == "exact" and eq["E.var"].degree == 2  # E[v^T Q v]
    assert eq["mean[rx]"].rhs_closure == "exact"
    assert eq["mean[vx]"].rhs_closure == "approximate" and eq["mean[vx]"].rule == DEFAULT_RULE.label(6)
    assert system.exactness()["cov[rx,vy]"]["rule"] == "fifth (degree 5, 73 points)"
    assert system.closure.describe()["rule"] == {"rule": "fifth", "degree": 5}


def test_energy_mean_grows_at_exactly_half_the_trace_of_Q(system, solution):
    # d/dt E[E] = tr(Q)/2 at every time (closed form), whatever the closure does elsewhere.
    t = solution.t
    e = solution.invariants["E"].mean
    np.testing.assert_allclose(e - e[0], 0.5 * Q_DIAG.sum() * t, rtol=0, atol=1e-13)
    m0 = casmom.initial_moments(system, DEFAULT_CASE["mean0"], DEFAULT_CASE["cov0"])
    p = system.sde.flat_params(system.sde.resolve_params())
    rate = np.array(system.rhs(0.0, m0, p)).ravel()[system.names.index("E.mean")]
    assert rate == pytest.approx(0.5 * Q_DIAG.sum(), rel=1e-15)


def test_bounds_hold_against_the_closures_own_rates_and_values(solution):
    x = solution.invariants["h"].extra
    for k in ("mean", "second_moment"):
        assert np.all(x[f"{k}_lower_rate"] <= x[f"{k}_rate"] * (1 + 1e-9))
        assert np.all(x[f"{k}_rate"] <= x[f"{k}_upper_rate"] * (1 + 1e-9))
        own = getattr(solution.invariants["h"], k)
        np.testing.assert_array_less(x[f"{k}_lower"] - 1e-12, own)
        np.testing.assert_array_less(own, x[f"{k}_upper"] + 1e-12)
        assert x[f"{k}_lower"][0] == own[0] == x[f"{k}_upper"][0]
    # The rates are the integrands of the bounds: their trapezoid integral reproduces the
    # integrated bound (an independent quadrature of the same series).
    rate = x["mean_lower_rate"]
    lo = x["mean_lower"][0] + np.concatenate([[0], np.cumsum(np.diff(solution.t) * 0.5 * (rate[1:] + rate[:-1]))])
    np.testing.assert_allclose(x["mean_lower"], lo, rtol=1e-6)
    # The mean-rate bound is strict here (the eigenvalues of Q differ).
    assert np.all(x["mean_upper_rate"] - x["mean_lower_rate"] > 0.4 * x["mean_rate"])
    d = json.loads(solution.to_json())["invariants"]["h"]
    for key in ("mean_lower", "mean_upper", "second_moment_lower", "second_moment_upper", "mean_rate"):
        assert len(d[key]) == len(solution.t)


def test_bounds_collapse_to_the_closures_rate_for_isotropic_noise():
    # Q = p I: both sides of the E[h^2] bound are 8 p E[h|r|^2], which must equal the
    # closure's own d/dt E[h^2] (both are exact Gaussian expectations of the same polynomial).
    p = 3e-5
    sol = casmom.propagate(two_body(Q=p * np.eye(3)), np.linspace(0, 1, 6), mean0=DEFAULT_CASE["mean0"],
                           cov0=DEFAULT_CASE["cov0"], closure="gaussian:sr3")
    x = sol.invariants["h"].extra
    np.testing.assert_allclose(x["second_moment_lower_rate"], x["second_moment_rate"], rtol=1e-9)
    np.testing.assert_allclose(x["second_moment_upper_rate"], x["second_moment_rate"], rtol=1e-9)
    np.testing.assert_allclose(x["mean_lower_rate"], x["mean_upper_rate"], rtol=1e-12)  # (3p - p) E|r|^2


def test_mean_of_h_against_monte_carlo():
    # Independent reference: 4000 seeded paths of the SDE (weak order 2, dt = 0.01); the
    # closure's E[h] must agree to |z| <= 4 (its rate is exact given the second moments,
    # which the Gaussian closure gets right over this short horizon).
    from casmom.montecarlo import monte_carlo

    sde = two_body()
    t = np.linspace(0.0, 2.0, 5)
    mc = monte_carlo(sde, t, mean0=DEFAULT_CASE["mean0"], cov0=DEFAULT_CASE["cov0"], samples=4000, seed=7, dt=0.01)
    sol = casmom.propagate(sde, t, mean0=DEFAULT_CASE["mean0"], cov0=DEFAULT_CASE["cov0"], closure="gaussian:sr3")
    for name in ("h", "E"):
        z = (sol.invariants[name].mean - mc.invariants[name].mean) / mc.invariants[name].mean_se
        assert np.max(np.abs(z)) <= 4.0, (name, z)


def test_monte_carlo_confirms_8p_not_24p_for_isotropic_noise():
    # Q = p I: d/dt E[h^2] = 8 p E[h|r|^2] (derived; the paper's summary says 24 p).  Monte
    # Carlo of h^2 and h|r|^2 (4000 paths): the increment of E[h^2] over [0, 1] against
    # c p int E[h|r|^2] dt (trapezoid) for c = 8 (|z| <= 4) and c = 24 (|z| > 5).
    import dataclasses

    from casmom.montecarlo import monte_carlo

    p = 1e-3
    sde = two_body(Q=p * np.eye(3))
    h, r = sde.invariants["h"], sde.state[:3]
    mc_sde = dataclasses.replace(sde, invariants={"h2": h**2, "hr2": h * ca.dot(r, r)}, derived=())
    t = np.linspace(0.0, 1.0, 21)
    mc = monte_carlo(mc_sde, t, mean0=DEFAULT_CASE["mean0"], cov0=DEFAULT_CASE["cov0"], samples=4000, seed=3, dt=0.005)
    h2, hr2 = mc.invariants["h2"], mc.invariants["hr2"]
    integral = np.sum(0.5 * np.diff(t) * (hr2.mean[1:] + hr2.mean[:-1]))
    rise, se = h2.mean[-1] - h2.mean[0], np.hypot(h2.mean_se[-1], h2.mean_se[0])
    assert abs(rise - 8 * p * integral) <= 4 * se
    assert abs(rise - 24 * p * integral) > 5 * se


# -- bad input ----------------------------------------------------------------------------


def test_bad_parameters():
    with pytest.raises(ValueError, match=r"Q must be 3 noise intensities.*3x3 symmetric.*got shape \(2,\)"):
        two_body(Q=[1.0, 2.0])
    with pytest.raises(ValueError, match=r"parameter 'mu' must be > 0.*gravitational parameter.*-1"):
        two_body(mu=-1.0)
    with pytest.raises(ValueError, match=r"parameter 'Q' must be >= 0.*-1\.e-05"):
        two_body(Q=[1e-5, -1e-5, 1e-5])
    sde = two_body(Q=np.diag(Q_DIAG))
    bad = np.diag(Q_DIAG)
    bad[0, 1] = 1e-5
    with pytest.raises(ValueError, match=r"noise covariance Q.*not symmetric"):
        casmom.propagate(sde, [0, 1], mean0=DEFAULT_CASE["mean0"], cov0=1e-6, params={"Q": bad})


@pytest.mark.parametrize("closure", ["gaussian", "linearized"])
def test_model_at_r_zero_is_a_clear_error(closure):
    # The fifth-degree rule has a node at the mean, the linearized closure evaluates there:
    # either way the drift divides by |r|^3 = 0.
    mean0 = np.array([0.0, 0.0, 0.0, 0.0, 1.0, 0.0])
    with pytest.raises(ValueError, match=r"are NaN or inf for mean0 = \[0\.0, 0\.0, 0\.0.*singular.*\|r\| = 0"):
        casmom.propagate(two_body(), [0.0, 1.0], mean0=mean0, cov0=1e-6, closure=closure)


def test_failure_explanation_names_a_singular_sigma_point(system):
    # The failure path's diagnosis at a state whose mean sits at r = 0 with a healthy
    # covariance: the node at the mean (index 0 of the fifth-degree rule) is reported.
    m = casmom.initial_moments(system, [1.0, 0, 0, 0, 1.1, 0.2], 1e-6)
    m[:3] = 0.0
    p = system.sde.flat_params(system.sde.resolve_params())
    msg = GaussianClosure().explain_failure(system, 2.0, 2.0, m, p, advance=None)
    assert "not finite at sigma point 0" in msg and "t = 2" in msg and "r = 0" in msg
