"""Every closure is exact on a linear SDE: moments against the matrix-exponential solution."""

import numpy as np
import pytest
from exact import linear_moments
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import casmom
from casmom.models import ornstein_uhlenbeck

CLOSURES = ["gaussian", "linearized"]


@st.composite
def linear_problem(draw):
    n = draw(st.integers(1, 4))
    seed = draw(st.integers(0, 2**32 - 1))
    rng = np.random.default_rng(seed)
    # Stable drift: shift a random matrix so its spectrum lies in Re < -0.2.
    M = rng.normal(size=(n, n))
    A = M - (np.max(np.linalg.eigvals(M).real) + rng.uniform(0.2, 1.5)) * np.eye(n)
    B = rng.normal(size=(n, n))
    L = rng.normal(size=(n, n))
    Q = L @ L.T / n + 0.05 * np.eye(n)
    m0 = rng.normal(size=n)
    C = rng.normal(size=(n, n))
    S0 = C @ C.T / n + 0.1 * np.eye(n)
    return n, A, B, Q, m0, S0


@pytest.fixture(scope="module")
def systems():
    # Building a system is symbolic work: build once per (n, closure) and reuse, as users should.
    return {(n, c): casmom.MomentSystem(ornstein_uhlenbeck(n), c) for n in range(1, 5) for c in CLOSURES}


@pytest.mark.parametrize("closure", CLOSURES)
@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(problem=linear_problem())
def test_random_stable_linear_sde_is_exact(systems, closure, problem):
    n, A, B, Q, m0, S0 = problem
    system = systems[(n, closure)]
    assert system.exact, system.exactness()
    t = np.linspace(0.0, 2.0, 9)
    sol = casmom.propagate(system, t, mean0=m0, cov0=S0, params={"A": A, "B": B, "Q": Q})
    mean, cov = linear_moments(A, B, Q, m0, S0, t)
    scale_m = np.max(np.abs(mean))
    scale_c = np.max(np.abs(cov))
    assert np.max(np.abs(sol.mean - mean)) <= 1e-8 * scale_m
    assert np.max(np.abs(sol.cov - cov)) <= 1e-8 * scale_c
    # Returned covariance is exactly symmetric (carried as an upper triangle).
    assert np.array_equal(sol.cov, np.swapaxes(sol.cov, 1, 2))


def test_time_dependent_drift_uses_time():
    """dx = -a(t) x dt + s dB with a(t) = 1 + sin t: mean = m0 exp(-(t + 1 - cos t)),
    var = exp(-2 I(t)) (S0 + s^2 int_0^t exp(2 I(u)) du), I(t) = t + 1 - cos t (closed form;
    the integral by scipy quad)."""
    import casadi as ca
    from scipy.integrate import quad

    x = ca.SX.sym("x")
    t = ca.SX.sym("t")
    s = 0.7
    sde = casmom.SDE(x, -(1 + ca.sin(t)) * x, ca.SX(s), time=t)
    tg = np.linspace(0, 3, 7)
    sol = casmom.propagate(sde, tg, mean0=[2.0], cov0=0.3)

    def integral_a(u):
        return u + 1 - np.cos(u)

    mean = 2.0 * np.exp(-integral_a(tg))
    var = np.array([np.exp(-2 * integral_a(tk)) * (0.3 + s**2 * quad(lambda u: np.exp(2 * integral_a(u)), 0, tk)[0]) for tk in tg])
    np.testing.assert_allclose(sol.mean[:, 0], mean, rtol=1e-8)
    np.testing.assert_allclose(sol.cov[:, 0, 0], var, rtol=1e-8)
