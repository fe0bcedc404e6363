"""Cumulant-neglect closure of order K and the moment/cumulant hierarchy behind it.

Provenance of the expected numbers, test by test, is in the docstrings and comments: closed-form
moments of known distributions, the matrix-exponential solution of linear SDEs, hand-derived
moment equations of scalar polynomial SDEs, and an independent Monte Carlo (written here,
not casmom's) with z-score bounds.
"""

import math

import casadi as ca
import numpy as np
import pytest
from exact import linear_moments

import casmom
from casmom.algebra.hierarchy import (
    CumulantNeglect,
    cumulants_from_moments,
    expand,
    moment_by_partitions,
    moments_from_cumulants,
    multi_indices,
    multi_indices_upto,
    set_partitions,
    split_terms,
)
from casmom.closures import resolve_closure
from casmom.closures.cumulant import CumulantClosure
from casmom.models import MODELS, ornstein_uhlenbeck, rigid_body
from casmom.moments import CumulantSystem, make_system

RB = MODELS["rigid-body"]


# -- the hierarchy on known distributions ---------------------------------------------------
def test_multi_index_counts_and_bell_numbers():
    # binom(n + k - 1, k) monomials of degree k in n variables; Bell numbers 1, 1, 2, 5, 15, 52, 203.
    for n in (1, 2, 3, 6):
        for k in range(7):
            idx = multi_indices(n, k)
            assert len(idx) == math.comb(n + k - 1, k) == len(set(idx))
            assert all(sum(a) == k and len(a) == n for a in idx)
    assert [len(set_partitions(k)) for k in range(7)] == [1, 1, 2, 5, 15, 52, 203]


def test_normal_cumulants_vanish_above_two_and_moments_match_closed_form():
    """X ~ N(m, s^2): E[X^k] = sum_j C(k, 2j) m^(k-2j) s^(2j) (2j-1)!! (closed form);
    its cumulants are m, s^2, 0, 0, ..."""
    m, s2 = 0.7, 1.9
    raw = {
        (k,): sum(
            math.comb(k, 2 * j) * m ** (k - 2 * j) * s2**j * _double_factorial(2 * j - 1) for j in range(k // 2 + 1)
        )
        for k in range(1, 11)
    }
    for k in range(1, 11):
        kap = cumulants_from_moments(raw, (k,))
        expected = {1: m, 2: s2}.get(k, 0.0)
        assert abs(kap - expected) <= 1e-12 * raw[(k,)]
        assert moments_from_cumulants({(1,): m, (2,): s2}, (k,)) == pytest.approx(raw[(k,)], rel=1e-13)


def test_bivariate_gaussian_central_moments_isserlis():
    """Central moments of N(0, S) by Isserlis' theorem, by hand: E[z1^4] = 3 S11^2,
    E[z1^3 z2] = 3 S11 S12, E[z1^2 z2^2] = S11 S22 + 2 S12^2, E[z1^6] = 15 S11^3,
    E[z1^3 z2^3] = 9 S11 S22 S12 + 6 S12^3; odd orders vanish."""
    S11, S12, S22 = 2.0, -0.6, 0.9
    g = CumulantNeglect(2, 2, {(2, 0): S11, (1, 1): S12, (0, 2): S22})
    assert g.moment((4, 0)) == pytest.approx(3 * S11**2)
    assert g.moment((3, 1)) == pytest.approx(3 * S11 * S12)
    assert g.moment((2, 2)) == pytest.approx(S11 * S22 + 2 * S12**2)
    assert g.moment((6, 0)) == pytest.approx(15 * S11**3)
    assert g.moment((3, 3)) == pytest.approx(9 * S11 * S22 * S12 + 6 * S12**3)
    assert all(g.moment(a) == 0 for a in multi_indices(2, 5))
    # And back: the cumulants of order 3..6 of these moments are zero.
    moms = {a: g.moment(a) for a in multi_indices_upto(2, 6, 1)}
    for a in multi_indices_upto(2, 6, 3):
        assert abs(cumulants_from_moments(moms, a)) <= 1e-12


def test_exponential_and_poisson_cumulants():
    """Exp(rate l): kappa_k = (k-1)!/l^k, E[X^k] = k!/l^k.  Poisson(lam): kappa_k = lam,
    E[X^k] = sum_x x^k e^-lam lam^x / x! (summed directly, 120 terms)."""
    lrate, lam = 2.5, 1.7
    for k in range(1, 9):
        kap = {(j,): math.factorial(j - 1) / lrate**j for j in range(1, k + 1)}
        assert moments_from_cumulants(kap, (k,)) == pytest.approx(math.factorial(k) / lrate**k, rel=1e-13)
    pois = {(k,): _poisson_moment(lam, k) for k in range(1, 9)}
    for k in range(1, 9):
        assert cumulants_from_moments(pois, (k,)) == pytest.approx(lam, rel=1e-10)
        assert moments_from_cumulants({(j,): lam for j in range(1, 9)}, (k,)) == pytest.approx(pois[(k,)], rel=1e-12)


def test_independent_components_factorize_and_sums_add_cumulants():
    """X ~ Exp(l), Y ~ Poisson(lam) independent: mixed cumulants vanish, so E[X^a Y^b] =
    E[X^a] E[Y^b]; and X + Y has cumulants kappa_X + kappa_Y, so E[(X+Y)^k] is the binomial
    convolution of the two moment sequences."""
    lrate, lam = 2.5, 1.7
    kx = {j: math.factorial(j - 1) / lrate**j for j in range(1, 9)}
    joint = {(j, 0): kx[j] for j in kx} | {(0, j): lam for j in range(1, 9)}
    ex = {a: math.factorial(a) / lrate**a for a in range(9)}
    ey = {b: _poisson_moment(lam, b) if b else 1.0 for b in range(9)}
    for a, b in [(1, 1), (2, 3), (4, 2), (3, 5)]:
        assert moments_from_cumulants(joint, (a, b)) == pytest.approx(ex[a] * ey[b], rel=1e-12)
    moms = {(a, b): ex[a] * ey[b] for a in range(7) for b in range(7) if 0 < a + b <= 6}
    for a in [(1, 1), (2, 1), (3, 2), (1, 5)]:
        assert abs(cumulants_from_moments(moms, a)) <= 1e-10 * moms[a]
    for k in range(1, 8):
        conv = sum(math.comb(k, j) * ex[j] * ey[k - j] for j in range(k + 1))
        assert moments_from_cumulants({(j,): kx[j] + lam for j in range(1, 9)}, (k,)) == pytest.approx(conv, rel=1e-12)


def test_recursion_equals_set_partition_formula_and_neglect_drops_high_blocks():
    """The memoized recursion against the set-partition definition (Bell-number sums), with
    random cumulants of a 3-vector; with cumulants above K zeroed, the neglect agrees too."""
    rng = np.random.default_rng(3)
    kap = {a: rng.normal() for a in multi_indices_upto(3, 6, 1)}
    for alpha in [(1, 1, 1), (2, 1, 0), (3, 0, 2), (2, 2, 2), (1, 4, 1)]:
        ref = moment_by_partitions(lambda b: kap.get(b, 0.0), alpha)
        assert moments_from_cumulants(kap, alpha) == pytest.approx(ref, rel=1e-12, abs=1e-12)
    K = 3
    split_terms.cache_clear()  # the cache is global: count only this test's reuse
    tracked = {a: moments_from_cumulants(kap, a) for a in multi_indices_upto(3, K, 1)}
    hier = CumulantNeglect(3, K, tracked)
    for alpha in [(2, 1, 1), (1, 2, 2), (3, 3, 0)]:
        ref = moment_by_partitions(lambda b: kap[b] if sum(b) <= K else 0.0, alpha)
        assert hier.moment(alpha) == pytest.approx(ref, rel=1e-12)
    assert split_terms.cache_info().hits > 0  # the relations are memoized, and reused


def test_expand_polynomial_coefficients():
    """expand(p, x, c) reproduces p at random points (direct evaluation) and rejects non-polynomials."""
    x = ca.SX.sym("x", 2)
    c = ca.SX.sym("c", 2)
    p = ca.SX.sym("p")
    expr = ca.vertcat(ca.sin(p) * x[0] ** 3 - x[1] / p + (x[0] * x[1] - 1) ** 2, ca.SX(2.0))
    polys = expand(expr, x, c)
    rng = np.random.default_rng(0)
    for _ in range(5):
        xv, cv, pv = rng.normal(size=2), rng.normal(size=2), rng.uniform(0.5, 2)
        direct = np.sin(pv) * xv[0] ** 3 - xv[1] / pv + (xv[0] * xv[1] - 1) ** 2
        zv = xv - cv
        total = 0.0
        for beta, coef in polys[0].items():
            cf = float(ca.Function("f", [c, p], [coef])(cv, pv))
            total += cf * np.prod(zv ** np.array(beta))
        assert total == pytest.approx(direct, rel=1e-12)
    assert set(polys[1]) == {(0, 0)} and float(ca.DM(polys[1][(0, 0)])) == 2.0
    assert expand(ca.sin(x[0]) + x[1], x) == [None]
    assert expand(1 / x[0], x) == [None]


# -- closed moment systems -------------------------------------------------------------------
@pytest.fixture(scope="module")
def ou_systems():
    # One build per order, reused by every linear-SDE test.
    return {K: make_system(ornstein_uhlenbeck(2), CumulantClosure(K, higher_moments=True)) for K in range(2, 7)}


@pytest.mark.parametrize("K", [2, 3, 4, 5, 6])
def test_linear_sde_every_order_exact(ou_systems, K):
    """Mean and covariance against the matrix exponential / Van Loan solution (tests/exact.py),
    higher central moments against Isserlis (a linear SDE from a Gaussian stays Gaussian)."""
    system = ou_systems[K]
    assert isinstance(system, CumulantSystem)
    assert system.exact and all(e.value_exact for e in system.equations), system.exactness()
    rng = np.random.default_rng(10 + K)
    M = rng.normal(size=(2, 2))
    A = M - (np.max(np.linalg.eigvals(M).real) + 0.5) * np.eye(2)
    B = rng.normal(size=(2, 2))
    Q = np.diag(rng.uniform(0.2, 1.0, 2))
    m0 = rng.normal(size=2)
    S0 = np.array([[0.5, 0.1], [0.1, 0.3]])
    t = np.linspace(0.0, 2.0, 5)
    sol = casmom.propagate(
        system,
        t,
        mean0=m0,
        cov0=S0,
        params={"A": A, "B": B, "Q": Q},
        solver=casmom.Cvodes(rtol=1e-12, atol=1e-14),
        raise_on_failure=True,
    )
    mean, cov = linear_moments(A, B, Q, m0, S0, t)
    assert np.max(np.abs(sol.mean - mean)) <= 1e-8 * np.max(np.abs(mean))
    assert np.max(np.abs(sol.cov - cov)) <= 1e-8 * np.max(np.abs(cov))
    hm = sol.meta.get("higher_moments", {})
    assert len(hm) == sum(k + 1 for k in range(3, K + 1))
    if K >= 3:
        assert np.max(np.abs(hm["central[x1^3]"])) <= 1e-8 * np.max(cov[:, 0, 0]) ** 1.5
    if K >= 4:
        S11, S12, S22 = cov[:, 0, 0], cov[:, 0, 1], cov[:, 1, 1]
        np.testing.assert_allclose(hm["central[x1^4]"], 3 * S11**2, rtol=1e-8)
        np.testing.assert_allclose(hm["central[x1^2*x2^2]"], S11 * S22 + 2 * S12**2, rtol=1e-8)


def _gbm():
    x = ca.SX.sym("x")
    a = ca.SX.sym("a")
    b = ca.SX.sym("b")
    return casmom.SDE(x, a * x, b * x, params=(casmom.Param("a", a, -0.3), casmom.Param("b", b, 0.5)), name="gbm")


def test_geometric_brownian_motion_hierarchy_closes_exactly():
    """dx = a x dt + b x dB: L x^k = (k a + k(k-1) b^2/2) x^k (hand-derived), so
    E[x^k](t) = E[x^k](0) exp((k a + k(k-1) b^2/2) t); from X0 ~ N(m, s^2) the initial raw
    moments are the normal ones (closed form).  The tracked central moments, converted to raw
    moments by the binomial theorem, must match for every k <= K, and every equation is exact."""
    K = 4
    system = make_system(_gbm(), CumulantClosure(K, higher_moments=True))
    assert system.exact
    a, b, m, s2 = -0.3, 0.5, 1.2, 0.04
    t = np.linspace(0.0, 3.0, 7)
    sol = casmom.propagate(system, t, mean0=[m], cov0=s2, solver=casmom.Cvodes(rtol=1e-12, atol=1e-16))
    mu = sol.mean[:, 0]
    central = {0: np.ones_like(mu), 1: np.zeros_like(mu), 2: sol.cov[:, 0, 0]}
    central.update({k: np.asarray(sol.meta["higher_moments"][f"central[x0^{k}]"]) for k in range(3, K + 1)})
    for k in range(1, K + 1):
        raw = sum(math.comb(k, j) * mu ** (k - j) * central[j] for j in range(k + 1))
        raw0 = sum(
            math.comb(k, 2 * j) * m ** (k - 2 * j) * s2**j * _double_factorial(2 * j - 1) for j in range(k // 2 + 1)
        )
        expected = raw0 * np.exp((k * a + k * (k - 1) * b**2 / 2) * t)
        np.testing.assert_allclose(raw, expected, rtol=1e-9)


def test_cubic_drift_rhs_matches_hand_derived_closed_equations():
    """dx = -x^3 dt + s dB, K = 4, at a random moment state (mu, c2, c3, c4).  By hand: raw
    moments m_k from the central ones; d/dt m_k = -k m_{k+2} + s^2 k(k-1)/2 m_{k-2}; m_5, m_6
    from the cumulants with kappa_5 = kappa_6 = 0 (textbook moment-cumulant polynomials);
    d/dt c_k by the chain rule on c_k = sum_j C(k,j) m_j (-mu)^(k-j)."""
    x = ca.SX.sym("x")
    s = 0.8
    system = make_system(casmom.SDE(x, -(x**3), ca.SX(s), name="cubic"), "cumulant:4")
    mu, c2, c3, c4 = 0.4, 0.3, -0.05, 0.35
    k1, k2, k3, k4 = mu, c2, c3, c4 - 3 * c2**2
    m = {
        -1: 0.0,
        0: 1.0,
        1: mu,
        2: c2 + mu**2,
        3: c3 + 3 * mu * c2 + mu**3,
        4: c4 + 4 * mu * c3 + 6 * mu**2 * c2 + mu**4,
    }
    m[5] = 5 * k4 * k1 + 10 * k3 * k2 + 10 * k3 * k1**2 + 15 * k2**2 * k1 + 10 * k2 * k1**3 + k1**5
    m[6] = (
        15 * k4 * k2
        + 15 * k4 * k1**2
        + 10 * k3**2
        + 60 * k3 * k2 * k1
        + 20 * k3 * k1**3
        + 15 * k2**3
        + 45 * k2**2 * k1**2
        + 15 * k2 * k1**4
        + k1**6
    )
    assert m[4] == pytest.approx(
        k4 + 4 * k3 * k1 + 3 * k2**2 + 6 * k2 * k1**2 + k1**4
    )  # consistency of the hand formulas
    dm = {0: 0.0}
    dm.update({k: -k * m[k + 2] + s**2 * k * (k - 1) / 2 * m[k - 2] for k in range(1, 5)})

    def dc(k):
        return sum(
            math.comb(k, j) * (dm[j] * (-mu) ** (k - j) - m[j] * (k - j) * (-mu) ** (k - j - 1) * dm[1])
            for j in range(k + 1)
        )

    expected = [dm[1], dc(2), dc(3), dc(4)]
    got = np.array(system.rhs(0.0, [mu, c2, c3, c4], [])).ravel()
    np.testing.assert_allclose(got, expected, rtol=1e-12, atol=1e-14)
    eqs = {e.name: e for e in system.equations}
    assert eqs["mean[x0]"].rhs_closure == "exact" and eqs["central[x0^4]"].rhs_closure == "approximate"
    assert not system.exact


def test_order_two_reproduces_gaussian_closure_on_rigid_body():
    """K = 2 is the Gaussian closure: same moments to solver tolerance (the second
    implementation is casmom's Isserlis-series Gaussian closure), same exactness labels."""
    t = np.linspace(0.0, 40.0, 41)
    kw = dict(mean0=RB.mean0, cov0=RB.cov0)
    g = casmom.propagate(make_system(rigid_body(), "gaussian"), t, **kw)
    c = casmom.propagate(make_system(rigid_body(), "cumulant:2"), t, **kw)
    np.testing.assert_allclose(c.mean, g.mean, rtol=1e-8, atol=1e-8 * np.abs(g.mean).max())
    np.testing.assert_allclose(c.cov, g.cov, rtol=1e-8, atol=1e-8 * np.abs(g.cov).max())
    for name in ("K", "H2"):
        np.testing.assert_allclose(c.invariants[name].mean, g.invariants[name].mean, rtol=1e-8)
        np.testing.assert_allclose(c.invariants[name].var, g.invariants[name].var, rtol=1e-8)

    def labels(sol):  # closure status, degree and transitive exactness (the 'rule' names differ)
        return {k: (v["rhs_closure"], v["degree"], v["value_exact"]) for k, v in sol.meta["equations"].items()}

    assert labels(c) == labels(g)
    # CumulantClosure(2) also serves a plain MomentSystem (same packed state): same right-hand side.
    ms_c = casmom.MomentSystem(rigid_body(), CumulantClosure(2))
    ms_g = casmom.MomentSystem(rigid_body(), "gaussian")
    m = np.random.default_rng(1).normal(size=ms_g.size) * 0.01
    m[3:9] = [2e-4, 1e-5, 3e-4, -2e-5, 4e-6, 1e-4]  # a positive-definite covariance (triu)
    p = ms_g.sde.flat_params(ms_g.sde.resolve_params(None))
    np.testing.assert_allclose(np.array(ms_c.rhs(0.0, m, p)), np.array(ms_g.rhs(0.0, m, p)), rtol=1e-12, atol=1e-16)
    assert {"skewness", "kurtosis"} <= set(c.invariants["K"].extra)


def test_invariant_moments_tracked_and_closed_agree_and_mean_energy_is_exact():
    """K = 4 tracks the moments E[K^2] needs: Var K from the tracked central moments (hand
    expansion of K = 1/2 sum J_i w_i^2 about the mean) equals the Var K equation to solver
    tolerance; E[K](t) = E[K](0) + t/2 tr(J^-1 Q) exactly (closed form; E[K](0) Gaussian)."""
    J, Q = np.array([10.0, 12.0, 14.0]), np.array([0.005, 0.002, 0.003])
    system = make_system(rigid_body(), CumulantClosure(4, higher_moments=True))
    assert {e.name: e.value_exact for e in system.equations}["K.mean"]
    t = np.linspace(0.0, 60.0, 7)
    sol = casmom.propagate(system, t, mean0=RB.mean0, cov0=RB.cov0, solver=casmom.Cvodes(rtol=1e-11, atol=1e-16))
    mu0, S0 = RB.mean0, RB.cov0
    ek0 = 0.5 * np.sum(J * (mu0**2 + np.diag(S0)))
    np.testing.assert_allclose(sol.invariants["K"].mean, ek0 + 0.5 * t * np.sum(Q / J), rtol=1e-9)
    hm = sol.meta["higher_moments"]
    names = ("w1", "w2", "w3")
    mu, C = sol.mean, sol.cov

    def c3(i, j, k):  # E[z_i z_j z_k] from the tracked names
        return np.asarray(hm[_label([i, j, k], names)])

    def c4(i, j, k, m):
        return np.asarray(hm[_label([i, j, k, m], names)])

    var = np.zeros(len(t))
    for i in range(3):
        for j in range(3):
            cov_sq = (
                4 * mu[:, i] * mu[:, j] * C[:, i, j]
                + 2 * mu[:, i] * c3(i, j, j)
                + 2 * mu[:, j] * c3(i, i, j)
                + c4(i, i, j, j)
                - C[:, i, i] * C[:, j, j]
            )
            var += 0.25 * J[i] * J[j] * cov_sq
    np.testing.assert_allclose(sol.invariants["K"].var, var, rtol=1e-7)


def _label(idx, names):
    counts = [idx.count(i) for i in range(len(names))]
    return "central[" + "*".join(nm if c == 1 else f"{nm}^{c}" for nm, c in zip(names, counts, strict=True) if c) + "]"


def test_invariant_skewness_and_kurtosis_at_a_gaussian_state():
    """X ~ N(m, S), U = x^T A x: kappa_r(U) = 2^(r-1) (r-1)! (tr((AS)^r) + r m^T A (SA)^(r-1) m)
    (closed form for Gaussian quadratic forms); third central = kappa_3, fourth = kappa_4 +
    3 kappa_2^2.  K = 6 gets the third moment from tracked moments, the fourth by neglect,
    which is exact for a Gaussian state; K = 2 gets both by neglect."""
    J = np.array([10.0, 12.0, 14.0])
    A = np.diag(J / 2)
    m, S = np.array([0.02, -0.01, 0.03]), np.array([[3e-5, 1e-5, 0], [1e-5, 2e-5, 0], [0, 0, 4e-5]])

    def kappa(r):
        AS = A @ S
        return (
            2 ** (r - 1)
            * math.factorial(r - 1)
            * (np.trace(np.linalg.matrix_power(AS, r)) + r * m @ A @ np.linalg.matrix_power(S @ A, r - 1) @ m)
        )

    for K in (2, 6):
        system = make_system(rigid_body(), f"cumulant:{K}")
        M = np.array(system.initial(m, S, system.sde.flat_params(system.sde.resolve_params(None))))
        ex = system.extra_outputs(M)["K"]
        _, _, inv = system.unpack(M)
        assert inv["K"][1][0] == pytest.approx(kappa(2), rel=1e-12)
        assert ex["third_central"][0] == pytest.approx(kappa(3), rel=1e-10)
        assert ex["fourth_central"][0] == pytest.approx(kappa(4) + 3 * kappa(2) ** 2, rel=1e-10)
        assert ex["skewness"][0] == pytest.approx(kappa(3) / kappa(2) ** 1.5, rel=1e-10)
    prov = make_system(rigid_body(), "cumulant:6").describe()["invariant_outputs"]["K"]
    assert prov["third_central"] == "tracked moments" and prov["fourth_central"].startswith("cumulant neglect")


# -- the closure converges toward Monte Carlo -------------------------------------------------
def _rigid_body_mc(J, Q, m0, S0, t_end, dt, n_paths, seed):
    """Independent sampler (not casmom.montecarlo): Euler's equations with additive torque
    noise, the weak-order-2 Runge-Kutta scheme for additive noise (Kloeden & Platen 15.1):
    xbar = x + f(x) h + g dW;  x' = x + (f(x) + f(xbar)) h/2 + g dW."""
    rng = np.random.default_rng(seed)
    w = rng.multivariate_normal(m0, S0, size=n_paths)
    scale = np.sqrt(Q * dt) / J

    def f(w):
        Jw = w * J
        return -np.cross(w, Jw) / J

    for _ in range(int(round(t_end / dt))):
        dW = rng.standard_normal(w.shape) * scale
        fw = f(w)
        wbar = w + fw * dt + dW
        w = w + 0.5 * (fw + f(wbar)) * dt + dW
    return w


# a closure this test expects to be inadequate: its warning is expected


@pytest.mark.filterwarnings("ignore:the estimated error of the:casmom.ClosureErrorWarning")
def test_error_against_monte_carlo_falls_with_order():
    """Rigid body with 100x the paper's torque noise, 15 s: the state distribution has become
    visibly non-Gaussian.  Against 6x10^4 independent paths (dt = 0.05 s, weak order 2: bias
    ~ (|w| dt)^2 ~ 1e-4, far below the ~0.6% standard error of a variance), the Gaussian closure
    (K = 2) misses the variances by many standard errors, K = 3 by much less, and K = 4 is
    within a z-score bound of 4 on every variance, on E[K] and on Var K; K = 6 also gets the
    third and fourth central moments of K within 4 standard errors."""
    J, Q = np.array([10.0, 12.0, 14.0]), 100 * np.array([0.005, 0.002, 0.003])
    t_end, n = 15.0, 60_000
    w = _rigid_body_mc(J, Q, RB.mean0, RB.cov0, t_end, 0.05, n, seed=20240611)
    z = w - w.mean(axis=0)
    var_mc = (z**2).mean(axis=0) * n / (n - 1)
    var_se = np.sqrt(((z**2 - var_mc) ** 2).mean(axis=0) / n)
    kin = 0.5 * (w**2 * J).sum(axis=1)
    k_var, k_var_se = kin.var(ddof=1), np.sqrt(((kin - kin.mean()) ** 2 - kin.var()).var() / n)
    dk = kin - kin.mean()
    third_mc, fourth_mc = (dk**3).mean(), (dk**4).mean()
    # Standard errors of the sample central moments, to leading order in 1/N (delta method:
    # Var m3 ~ (m6 - m3^2 - 6 m4 m2 + 9 m2^3)/N, Var m4 ~ (m8 - m4^2 - 8 m5 m3 + 16 m3^2 m2)/N).
    m = {k: (dk**k).mean() for k in range(2, 9)}
    third_se = np.sqrt((m[6] - m[3] ** 2 - 6 * m[4] * m[2] + 9 * m[2] ** 3) / n)
    fourth_se = np.sqrt((m[8] - m[4] ** 2 - 8 * m[5] * m[3] + 16 * m[3] ** 2 * m[2]) / n)
    zs = {}
    for K in (2, 3, 4):
        sol = casmom.propagate(
            make_system(rigid_body(), f"cumulant:{K}"), [0.0, t_end], mean0=RB.mean0, cov0=RB.cov0, params={"Q": Q}
        )
        zvar = (np.diag(sol.cov[-1]) - var_mc) / var_se
        zk = (sol.invariants["K"].var[-1] - k_var) / k_var_se
        zmean = (sol.invariants["K"].mean[-1] - kin.mean()) / (kin.std() / np.sqrt(n))
        zs[K] = (np.max(np.abs(zvar)), abs(zk), abs(zmean))
    # Thresholds: empirical, from the convergence study of docs/cumulant.md (10^6-path reference):
    # with this larger noise the Gaussian variance error is many tens of reference standard errors,
    # and each order shrinks it; the test's own Monte Carlo resolves that.
    assert zs[2][0] > 10, zs  # Gaussian closure: the variance error is clearly resolved
    assert zs[3][0] < 0.5 * zs[2][0], zs  # and falls with the order
    assert zs[4][0] < 4 and zs[4][1] < 4 and zs[4][2] < 4, zs
    assert zs[2][2] < 4, zs  # E[K] is exact for every closure
    # K = 6 carries the third central moment of K (order 6 in w); the fourth comes by neglect.
    sol = casmom.propagate(
        make_system(rigid_body(), "cumulant:6"), [0.0, t_end], mean0=RB.mean0, cov0=RB.cov0, params={"Q": Q}
    )
    ex = sol.invariants["K"].extra
    assert abs(ex["third_central"][-1] - third_mc) < 4 * third_se, (ex["third_central"][-1], third_mc, third_se)
    assert abs(ex["fourth_central"][-1] - fourth_mc) < 4 * fourth_se, (ex["fourth_central"][-1], fourth_mc, fourth_se)


class _SecondMomentQuadrature:
    """A derived output (SDE.derived protocol): q(t) = int_0^t E[x^2] ds; no invariant series."""

    def __init__(self, x):
        self.x = x

    def quadratures(self):
        return {"q": self.x[0] ** 2}

    def extras(self, inputs):
        return {}


def test_derived_quadratures_are_integrated_alongside():
    """dx = -x dt + dB, x0 ~ N(m0, s0): E[x^2](t) = (m0^2 + s0) e^(-2t) + (1 - e^(-2t))/2, so
    int_0^t E[x^2] = (m0^2 + s0 - 1/2)(1 - e^(-2t))/2 + t/2 (closed form)."""
    x = ca.SX.sym("x")
    sde = casmom.SDE(x, -x, ca.SX(1.0), derived=(_SecondMomentQuadrature(x),), name="ou1")
    system = make_system(sde, "cumulant:3")
    assert system.names[-1] == "quad[q]" and system.quadrature_names == ("q",)
    m0, s0, t1 = 0.8, 0.3, 1.5
    F = ca.integrator(
        "f", "cvodes", {"x": system.dae()["x"], "ode": system.dae()["ode"]}, 0.0, t1, {"reltol": 1e-12, "abstol": 1e-14}
    )
    m_init = np.array(system.initial(m0, s0, np.zeros(0))).ravel()
    q = float(np.array(F(x0=m_init)["xf"]).ravel()[-1])
    assert q == pytest.approx((m0**2 + s0 - 0.5) * (1 - np.exp(-2 * t1)) / 2 + t1 / 2, rel=1e-9)


# -- errors and registration ----------------------------------------------------------------
def test_closure_names_and_bad_orders():
    assert resolve_closure("cumulant:5") == CumulantClosure(5)
    assert "cumulant" in casmom.closures.closure_names()
    with pytest.raises(ValueError, match=r"needs its order K: write 'cumulant:K' with K an integer >= 2"):
        resolve_closure("cumulant")
    with pytest.raises(ValueError, match=r"'four' is not an integer"):
        resolve_closure("cumulant:four")
    with pytest.raises(ValueError, match=r"must be >= 2, got 1"):
        resolve_closure("cumulant:1")
    with pytest.raises(TypeError, match=r"integer >= 2, got 2.5 \(float\)"):
        CumulantClosure(2.5)
    with pytest.raises(TypeError, match=r"got True \(bool\)"):
        CumulantClosure(True)
    with pytest.raises(ValueError, match=r"must be >= 2 \(2 is the Gaussian closure\), got 0"):
        CumulantClosure(0)
    with pytest.raises(
        ValueError, match=r"tracked moments must have multi-indices of length 2 and order 1..2; got \[\(3, 0\)\]"
    ):
        CumulantNeglect(2, 2, {(3, 0): 1.0})
    with pytest.raises(ValueError, match=r"needs n >= 1 and k >= 0, got n=0"):
        multi_indices(0, 2)
    assert CumulantClosure(3).describe() == {"name": "cumulant", "order": 3, "spec": "cumulant:3", "moments": "central"}


def test_non_polynomial_model_names_the_closures_that_fit():
    # a smooth non-polynomial drift or diffusion is Taylor-expanded about the mean (casmom.algebra.taylor,
    # tests/test_taylor.py) and labelled approximate; an operation with no Taylor series is refused
    x = ca.SX.sym("x")
    for sde, eq in ((casmom.SDE(x, -ca.sin(x), ca.SX(0.1), name="pendulum"), "mean[x0]"),
                    (casmom.SDE(x, -x, 0.1 * ca.exp(x), name="expnoise"), "cov[x0,x0]")):
        report = make_system(sde, "cumulant:3").exactness()
        assert report[eq]["rule"] == "taylor4 + cumulant neglect" and not report[eq]["value_exact"]
    kink = casmom.SDE(x, -ca.fabs(x), ca.SX(0.1), name="kink")
    with pytest.raises(
        ValueError,
        match=r"closure 'cumulant:3': the integrand of the drift f of 'kink' .*not smooth.*'gaussian'.*'linearized'",
    ):
        make_system(kink, "cumulant:3")
    with pytest.raises(ValueError, match=r"does not carry.*make_system\(sde, 'cumulant:4'\)"):
        casmom.MomentSystem(ornstein_uhlenbeck(1), "cumulant:4")


def _double_factorial(k):
    return 1 if k <= 0 else k * _double_factorial(k - 2)


def _poisson_moment(lam, k):
    # pmf by the recursion p(x) = p(x-1) lam / x, summed until the tail is below 1e-300.
    p, total = math.exp(-lam), 0.0
    for x in range(1, 120):
        p *= lam / x
        total += x**k * p
    return total


@pytest.mark.parametrize("order, t_final", [(3, 50.0), (6, 100.0)])
def test_solver_settings_keep_the_integration_error_a_small_fraction_of_the_closure_error(order, t_final):
    """The rule of CumulantClosure.solver_settings (compiled right-hand side, rtol from the
    closure's error): on the paper's rigid body (outputs every 0.1 s, the benchmark's grid at
    t_final = 100), the closure error of cumulant:K is estimated by its worst relative gap in a
    state variance to cumulant:K+1 (both at rtol 1e-12: a second, more accurate closure); the
    integration error of the fast solve, against the same system at rtol 1e-12, must stay at or
    below a tenth of it at every output time (the rule's promise).  K = 6 runs in CasADi's
    virtual machine (its C compilation takes ~20 s in the test's empty cache): compiled code
    computes the same arithmetic (no -ffast-math), so the tolerances decide the error alike."""
    pytest.importorskip("casmom.codegen.compiler").find_compiler()
    t = np.round(np.arange(0.0, t_final + 1e-9, 0.1), 10)
    kw = dict(mean0=RB.mean0, cov0=RB.cov0, error_estimate=False)
    tight = casmom.Cvodes(rtol=1e-12, atol=1e-20)
    system = make_system(rigid_body(), f"cumulant:{order}")

    def variances(s, solver):
        return np.diagonal(casmom.propagate(s, t, **kw, solver=solver).cov, axis1=1, axis2=2)

    v = variances(system, tight)
    v_next = variances(make_system(rigid_body(), f"cumulant:{order + 1}"), tight)
    closure_error = float(np.max(np.abs(v / v_next - 1)))
    g = casmom.propagate(make_system(rigid_body(), "gaussian"), t, **kw)
    settings = system.closure.solver_settings(closure_error, float(np.max(np.diagonal(g.cov, axis1=1, axis2=2))))
    assert settings["compiled"] and settings["method"] == "adams"
    fast = variances(system, casmom.Cvodes(**{**settings, "compiled": order < 6}))
    assert np.max(np.abs(fast / v - 1)) <= 0.1 * closure_error
    with pytest.raises(ValueError, match=r"closure_error=\.\.\.\) must be a finite number > 0, got 0"):
        system.closure.solver_settings(0, 1e-3)
