"""A contract over every registered closure (`casmom.closures.closure_names()`), in the style of
SciPy's test over its METHODS: adding a closure is safe by construction.

Every registered name must appear in `VARIANTS` (a new closure without an entry fails here), and
every variant must: read back from its own spec (`resolve_closure(c.spec) == c`); be exact where
it claims to be on random stable linear SDEs (every equation whose `value_exact` is True against
the matrix-exponential solution of tests/exact.py, a closed form independent of casmom); have a
refinement that resolves to a closure; and survive JSON (`Solution.to_json` -> `from_json` keeps
the moments bitwise and the closure's description).
"""

import json

import casadi as ca
import numpy as np
import pytest
from exact import linear_moments
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import casmom
from casmom.closures import closure_names, resolve_closure

#: Variants of each registered closure that the contract covers.
VARIANTS = {
    "cumulant": ["cumulant:2", "cumulant:3", "cumulant:4"],
    "gamma": ["gamma"],
    "gaussian": ["gaussian", "gaussian:sr3", "gaussian:ut", "gaussian:isserlis"],
    "linearized": ["linearized", "linearized:4"],
    "lognormal": ["lognormal"],
    "mixture": ["mixture", "mixture:max_components=5,test=entropy"],
}
SPECS = [s for name in sorted(VARIANTS) for s in VARIANTS[name]]

#: Closures whose law lives on x > 0: their linear SDE is shifted far into the positive orthant.
POSITIVE = {"lognormal", "gamma"}


def test_every_registered_closure_is_covered():
    assert sorted(VARIANTS) == closure_names()


@pytest.mark.parametrize("spec", SPECS)
def test_spec_reads_back(spec):
    c = resolve_closure(spec)
    assert resolve_closure(c.spec) == c
    assert json.loads(json.dumps(casmom.solution.jsonable(c.describe()))) is not None


def _shifted_ou(n):
    """dx = A (x - c) dt + B dB with parameters A, B, Q, c: linear, so every closure is exact."""
    x = ca.SX.sym("x", n)
    A, B, Q, c = (casmom.Param(k, ca.SX.sym(k, *s)) for k, s in
                  (("A", (n, n)), ("B", (n, n)), ("Q", (n, n)), ("c", (n, 1))))
    return casmom.SDE(x, ca.mtimes(A.symbol, x - c.symbol), B.symbol, noise_cov=Q.symbol, params=[A, B, Q, c],
                      name=f"shifted OU n={n}")


@st.composite
def linear_problem(draw):
    n = draw(st.integers(1, 3))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    M = rng.normal(size=(n, n))
    A = M - (np.max(np.linalg.eigvals(M).real) + rng.uniform(0.2, 1.5)) * np.eye(n)
    B = rng.normal(size=(n, n))
    L = rng.normal(size=(n, n))
    Q = L @ L.T / n + 0.05 * np.eye(n)
    C = rng.normal(size=(n, n))
    return n, A, B, Q, rng.normal(size=n), C @ C.T / n + 0.1 * np.eye(n)


_SYSTEMS = {}


def _system(n, spec):
    if (n, spec) not in _SYSTEMS:
        _SYSTEMS[n, spec] = casmom.make_system(_shifted_ou(n), spec)
    return _SYSTEMS[n, spec]


@pytest.mark.parametrize("spec", SPECS)
@settings(max_examples=4, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(problem=linear_problem())
def test_exact_where_it_claims_on_random_linear_sdes(spec, problem):
    n, A, B, Q, z0, S0 = problem
    c = np.full(n, 50.0) if resolve_closure(spec).name in POSITIVE else np.zeros(n)
    system = _system(n, spec)
    claims = {e.name for e in system.equations if e.value_exact}
    assert system.exact, f"{spec} does not claim exactness on a linear SDE: {system.exactness()}"
    t = np.linspace(0.0, 2.0, 9)
    sol = casmom.propagate(system, t, mean0=c + z0, cov0=S0, params={"A": A, "B": B, "Q": Q, "c": c})
    assert sol.success, sol.message
    mean, cov = linear_moments(A, B, Q, z0, S0, t)  # of z = x - c
    names = system.state_names
    for i in range(n):
        if f"mean[{names[i]}]" in claims:
            np.testing.assert_allclose(sol.mean[:, i] - c[i], mean[:, i], atol=1e-8 * (1 + np.abs(mean).max()))
        for j in range(i, n):
            if f"cov[{names[i]},{names[j]}]" in claims:
                np.testing.assert_allclose(sol.cov[:, i, j], cov[:, i, j], atol=1e-8 * np.abs(cov).max())


@pytest.mark.parametrize("spec", SPECS)
def test_refinement_resolves(spec):
    from casmom.models import rigid_body

    c = resolve_closure(spec)
    for sde in (_shifted_ou(2), rigid_body()):
        ref = c.refinement(sde)
        if ref is not None:
            assert isinstance(resolve_closure(ref), casmom.Closure)


@pytest.mark.parametrize("spec", SPECS)
def test_solution_survives_json(spec, tmp_path):
    n = 2
    rng = np.random.default_rng(4)
    A = -np.eye(n) + 0.3 * rng.normal(size=(n, n))
    c = np.full(n, 50.0) if resolve_closure(spec).name in POSITIVE else np.zeros(n)
    sol = casmom.propagate(_system(n, spec), np.linspace(0, 1, 5), mean0=c + 0.1, cov0=0.2 * np.eye(n),
                           params={"A": A, "B": np.eye(n), "Q": np.eye(n), "c": c})
    path = tmp_path / "s.json"
    sol.to_json(path)
    back = casmom.Solution.from_json(path)
    np.testing.assert_array_equal(back.mean, sol.mean)
    np.testing.assert_array_equal(back.cov, sol.cov)
    assert back.meta["closure"] == json.loads(json.dumps(casmom.solution.jsonable(sol.meta["closure"])))
    assert (back.components is None) == (sol.components is None)
