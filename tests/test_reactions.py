"""Reaction networks and diffusions given as D(x): the peers' moment equations re-derived,
the master equation against exact solutions, and the SSA against both.

Provenance of the expected values:
* CIR, Schloegl and the two-species network: the analytic moment equations written in
  MomentClosure.jl's own test file ``test/moment_equations_SDE_tests.jl``
  (augustinas1/MomentClosure.jl), transcribed below and evaluated at random moments.
* Birth-death: the master equation's solution from X(0) = 0 is Poisson with mean
  lambda(t) = k/g (1 - exp(-g t)), so every central moment of order 2 and 3 equals lambda;
  the Langevin approximation's third central moment solves c3' = -3 g c3 + 3 g c2 (derived
  in the test's docstring) with c2 = lambda.
"""

from __future__ import annotations

import itertools
import math

import casadi as ca
import numpy as np
import pytest

import casmom
from casmom import SDE, Param
from casmom.reactions import Reaction, ReactionNetwork

RNG = np.random.default_rng(20261215)


def _rates(system, values: dict, params: dict) -> dict:
    """d/dt of every packed moment of ``system`` at the moments ``values`` (name -> number)."""
    m = np.array([values[nm] for nm in system.names])
    p = system.sde.flat_params(system.sde.resolve_params(params))
    r = np.array(system.rhs(0.0, m, p)).ravel()
    return dict(zip(system.names, r, strict=True))


def test_cir_diffusion_matrix_keeps_the_closed_hierarchy_exact():
    # dx = kappa (theta - x) dt + sigma sqrt(x) dB: D = sigma^2 x is polynomial though g is not.
    x = ca.SX.sym("x")
    kap, th, sig = ca.SX.sym("kappa"), ca.SX.sym("theta"), ca.SX.sym("sigma")
    prm = [Param("kappa", kap, 0.7), Param("theta", th, 2.0), Param("sigma", sig, 0.4)]
    sde = SDE(x, kap * (th - x), None, params=prm, diffusion_matrix=sig**2 * x, name="cir")
    system = casmom.make_system(sde, "gaussian")
    assert system.exact  # mean and variance equations close by themselves (MomentClosure.jl: "naturally closed")
    mu, M2 = 1.3, 0.21
    r = _rates(system, {"mean[x0]": mu, "cov[x0,x0]": M2}, {})
    # MomentClosure.jl test/moment_equations_SDE_tests.jl: d mu = kappa (theta - mu), d M2 = sigma^2 mu - 2 kappa M2
    assert r["mean[x0]"] == pytest.approx(0.7 * (2.0 - mu), rel=1e-12)
    assert r["cov[x0,x0]"] == pytest.approx(0.4**2 * mu - 2 * 0.7 * M2, rel=1e-12)
    # the same model written with g = sigma sqrt(x) is not polynomial: the Gaussian closure must fall back
    assert not casmom.make_system(SDE(x, kap * (th - x), sig * ca.sqrt(x), params=prm), "gaussian").exact
    # the Monte Carlo samples a D-only model through a Cholesky factor of D, and says so
    assert sde.diffusion_source == "cholesky(D)"
    t = np.linspace(0.0, 2.0, 5)
    mc = casmom.monte_carlo(sde, t, mean0=[1.3], cov0=0.01, samples=4000, seed=2)
    assert mc.meta["diffusion"] == "cholesky(D)"
    # CIR's first two moments are exact under the Gaussian closure (closed hierarchy): the sample agrees
    sol = casmom.propagate(sde, t, mean0=[1.3], cov0=0.01, error_estimate=False)
    z = (mc.cov[1:, 0, 0] - sol.cov[1:, 0, 0]) / mc.cov_se[1:, 0, 0]
    assert np.all(np.abs(z) < 4.5), z  # 4 comparisons of an exact moment: P(max |z| > 4.5) < 3e-5


def _schloegl():
    k1, k2 = ca.SX.sym("k1"), ca.SX.sym("k2")
    return ReactionNetwork(
        ["X"],
        [Reaction({"X": 2}, {"X": 3}, 1.0), Reaction({"X": 3}, {"X": 2}, 1.0),
         Reaction({}, {"X": 1}, "k1"), Reaction({"X": 1}, {}, "k2")],
        params=[Param("k1", k1, 1.7), Param("k2", k2, 0.6)], name="schloegl",
    )


def test_schloegl_langevin_central_moment_equations_match_momentclosure():
    system = casmom.make_system(_schloegl().cle(), "cumulant:4")
    mu, M2, M3, M4 = 2.3, 0.8, 0.35, 2.1
    k1, k2 = 1.7, 0.6
    r = _rates(system, {"mean[X]": mu, "cov[X,X]": M2, "central[X^3]": M3, "central[X^4]": M4}, {})
    # transcribed from MomentClosure.jl test/moment_equations_SDE_tests.jl (langevin = true)
    e1 = k1 + 4 * mu**2 + 4 * M2 - mu**3 - M3 - 3 * mu - k2 * mu - 3 * M2 * mu
    e2 = (k1 + 9 * M3 + k2 * mu + mu**3 + 19 * M2 * mu + mu - 2 * mu**2 - 2 * M4 - 8 * M2 - 2 * k2 * M2
          - 6 * mu**2 * M2 - 6 * M3 * mu)
    assert r["mean[X]"] == pytest.approx(e1, rel=1e-12)
    assert r["cov[X,X]"] == pytest.approx(e2, rel=1e-12)


def _two_species():
    c = [ca.SX.sym(f"c{i}") for i in range(1, 5)]
    return ReactionNetwork(
        ["X", "Y"],
        [Reaction({"X": 2, "Y": 1}, {"X": 3}, "c1"), Reaction({"X": 1}, {"Y": 1}, "c2"),
         Reaction({}, {"X": 1}, "c3"), Reaction({"X": 1}, {}, "c4")],
        params=[Param(f"c{i}", ci, v) for i, (ci, v) in enumerate(zip(c, [0.3, 1.1, 2.0, 0.7], strict=True), 1)],
        name="two-species",
    )


def _raw_from_central(mu, central, i, j):
    """E[x^i y^j] from the mean and the central moments E[zx^a zy^b] (binomial expansion)."""
    tot = 0.0
    for a in range(i + 1):
        for b in range(j + 1):
            c = 1.0 if a + b == 0 else central.get((a, b), 0.0)
            tot += math.comb(i, a) * math.comb(j, b) * mu[0] ** (i - a) * mu[1] ** (j - b) * c
    return tot


def test_two_species_langevin_raw_moment_equations_match_momentclosure():
    system = casmom.make_system(_two_species().cle(), "cumulant:4")
    c1, c2, c3, c4 = 0.3, 1.1, 2.0, 0.7
    mu = (3.1, 1.7)
    central = {(2, 0): 0.9, (1, 1): 0.2, (0, 2): 0.6}
    for a, b in itertools.product(range(5), repeat=2):
        if 3 <= a + b <= 4:
            central[(a, b)] = float(RNG.uniform(-0.3, 0.6)) if a + b == 3 else float(RNG.uniform(0.5, 2.0))
    label = {(1, 0): "X", (0, 1): "Y"}

    def name(a, b):
        parts = [f"X^{a}" if a > 1 else ("X" if a == 1 else ""), f"Y^{b}" if b > 1 else ("Y" if b == 1 else "")]
        return "central[" + "*".join(p for p in parts if p) + "]"

    values = {"mean[X]": mu[0], "mean[Y]": mu[1], "cov[X,X]": central[(2, 0)], "cov[X,Y]": central[(1, 1)],
              "cov[Y,Y]": central[(0, 2)]}
    values.update({name(a, b): v for (a, b), v in central.items() if a + b >= 3})
    r = _rates(system, values, {})
    raw = {(i, j): _raw_from_central(mu, central, i, j) for i in range(7) for j in range(7) if i + j <= 4}

    def peer(i, j):  # rhs(i, j) of MomentClosure.jl test/moment_equations_SDE_tests.jl
        m = lambda a, b: raw.get((a, b), 0.0) if a >= 0 and b >= 0 else 0.0  # noqa: E731
        out = 0.0
        if i >= 1:
            out += i * (c1 * (m(i + 1, j + 1) - m(i, j + 1)) - (c2 + c4) * m(i, j) + c3 * m(i - 1, j))
        if j >= 1:
            out += j * (-c1 * (m(i + 2, j) - m(i + 1, j)) + c2 * m(i + 1, j - 1))
        half = 0.0
        if i >= 2:
            half += i * (i - 1) * (c1 * (m(i, j + 1) - m(i - 1, j + 1)) + (c2 + c4) * m(i - 1, j) + c3 * m(i - 2, j))
        if i >= 1 and j >= 1:
            half += 2 * i * j * (-c1 * (m(i + 1, j) - m(i, j)) - c2 * m(i, j - 1))
        if j >= 2:
            half += j * (j - 1) * (c1 * (m(i + 2, j - 1) - m(i + 1, j - 1)) + c2 * m(i + 1, j - 2))
        return out + 0.5 * half

    dmu = (r["mean[X]"], r["mean[Y]"])
    assert dmu[0] == pytest.approx(peer(1, 0), rel=1e-11)
    assert dmu[1] == pytest.approx(peer(0, 1), rel=1e-11)
    # raw second moments: d/dt E[x_a x_b] = d/dt Sigma_ab + d/dt (mu_a mu_b)
    assert r["cov[X,X]"] + 2 * mu[0] * dmu[0] == pytest.approx(peer(2, 0), rel=1e-11)
    assert r["cov[X,Y]"] + mu[0] * dmu[1] + mu[1] * dmu[0] == pytest.approx(peer(1, 1), rel=1e-11)
    assert r["cov[Y,Y]"] + 2 * mu[1] * dmu[1] == pytest.approx(peer(0, 2), rel=1e-11)
    assert label  # (names above follow casmom's monomial labels)


def _birth_death(k=10.0, g=1.0):
    ks, gs = ca.SX.sym("k"), ca.SX.sym("g")
    return ReactionNetwork(["X"], [Reaction({}, {"X": 1}, "k"), Reaction({"X": 1}, {}, "g")],
                           params=[Param("k", ks, k), Param("g", gs, g)], name="birth-death")


def test_birth_death_master_equation_is_poisson_and_differs_from_langevin_at_third_order():
    """Master equation: c3' = k - g mu - 3 g c3 + 3 g c2 (jump generator on z^3), solved by the
    Poisson law c2 = c3 = lambda. Langevin: L z^3 = 3 z^2 f + 3 z D with f = k - g x,
    D = k + g x gives c3' = -3 g c3 + 3 g c2; with c2 = lambda = 10 (1 - e^-t) (g = 1) and
    c3(0) = 0: c3 = 10 (1 - 3/2 e^-t + 1/2 e^-3t)."""
    net = _birth_death()
    t = np.linspace(0.0, 4.0, 9)
    lam = 10.0 * (1 - np.exp(-t))
    closure = casmom.closures.CumulantClosure(3, higher_moments=True)
    cme = casmom.propagate(net.cme(), t, mean0=[0.0], cov0=0.0, closure=closure,
                           solver=casmom.Cvodes(rtol=1e-10, atol=1e-12))
    cle = casmom.propagate(net.cle(), t, mean0=[0.0], cov0=0.0, closure=closure,
                           solver=casmom.Cvodes(rtol=1e-10, atol=1e-12))
    for sol in (cme, cle):  # first two moments agree for both processes
        np.testing.assert_allclose(sol.mean[:, 0], lam, rtol=1e-7, atol=1e-9)
        np.testing.assert_allclose(sol.cov[:, 0, 0], lam, rtol=1e-7, atol=1e-9)
    np.testing.assert_allclose(cme.meta["higher_moments"]["central[X^3]"], lam, rtol=1e-7, atol=1e-9)
    np.testing.assert_allclose(cle.meta["higher_moments"]["central[X^3]"],
                               10 * (1 - 1.5 * np.exp(-t) + 0.5 * np.exp(-3 * t)), rtol=1e-7, atol=1e-9)


def test_ssa_samples_the_master_equation():
    net = _birth_death()
    t = np.linspace(0.0, 3.0, 7)
    mc = net.ssa(t, x0=[0], samples=4000, seed=3)
    lam = 10.0 * (1 - np.exp(-t))
    z = (mc.mean[1:, 0] - lam[1:]) / mc.mean_se[1:, 0]
    assert np.all(np.abs(z) < 4.5), z  # 6 comparisons: P(max |z| > 4.5) < 4e-5
    zv = (mc.cov[1:, 0, 0] - lam[1:]) / mc.cov_se[1:, 0, 0]
    assert np.all(np.abs(zv) < 4.5), zv
    # seeded: the same seed gives the same paths; another seed does not
    again = net.ssa(t, x0=[0], samples=4000, seed=3)
    np.testing.assert_array_equal(again.paths, mc.paths)
    assert not np.array_equal(net.ssa(t, x0=[0], samples=4000, seed=4).paths, mc.paths)


def test_cle_monte_carlo_and_validate_run_on_a_network():
    net = _birth_death()
    t = np.linspace(0.0, 2.0, 5)
    sol = casmom.propagate(net.cle(), t, mean0=[5.0], cov0=0.5)
    mc = casmom.monte_carlo(net.cle(), t, mean0=[5.0], cov0=0.5, samples=2000, seed=1)
    assert mc.count[-1] == 2000  # sqrt(max(a, 0)) keeps every path finite
    assert casmom.validate(sol, mc).passed


def test_bad_networks_and_jump_models_are_refused():
    x = ca.SX.sym("x", 2)
    with pytest.raises(ValueError, match="unknown species"):
        ReactionNetwork(["A"], [Reaction({"B": 1}, {}, 1.0)])
    with pytest.raises(ValueError, match="non-negative int"):
        Reaction({"A": -1}, {}, 1.0)
    with pytest.raises(ValueError, match="stoichiometry must be 2 integers"):
        SDE(x, None, jumps=[([0.5, 0], x[0])])
    with pytest.raises(ValueError, match="follow from the jumps"):
        SDE(x, x, jumps=[([1, 0], x[0])])
    with pytest.raises(ValueError, match="differs from g Q g"):
        SDE(x, -x, ca.SX.eye(2), diffusion_matrix=2 * ca.SX.eye(2))
    with pytest.raises(ValueError, match="x0 must be 1 non-negative integers"):
        _birth_death().ssa([0.0, 1.0], x0=[0.5], samples=10, seed=0)


# -- closures for positive quantities: MomentClosure.jl's closure_tests.jl, evaluated --------------
def _expect(closure, phi, x, mu, S):
    from casmom.closures import MomentSymbols

    mus, Ss = ca.SX.sym("mu", 2), ca.SX.sym("S", 2, 2)
    Ssym = 0.5 * (Ss + Ss.T)
    ce = closure.expectation(phi, MomentSymbols(x, mus, Ssym), what="test")
    return float(ca.Function("e", [mus, Ss], [ce.value])(mu, S))


MU = np.array([2.3, 1.4])
SIG = np.array([[0.9, 0.25], [0.25, 0.6]])


def test_lognormal_closure_matches_momentclosure():
    x = ca.SX.sym("x", 2)
    mx, my = MU
    M11, M02 = SIG[0, 1], SIG[1, 1]
    ln = casmom.closures.LogNormalClosure()
    # central M[1,2] (closure_tests.jl, central equations, "log-normal")
    want = (mx * my**2 * (1 + M02 / my**2) * (1 + M11 / (my * mx)) ** 2 - M02 * mx - mx * my**2 - 2 * M11 * my)
    got = _expect(ln, (x[0] - mx) * (x[1] - my) ** 2, x, MU, SIG)
    assert got == pytest.approx(want, rel=1e-12)
    # raw mu[1,3] = mu01^-6 mu02^3 mu10^-2 mu11^3 (raw equations, "log-normal")
    r02, r11 = M02 + my**2, M11 + mx * my
    assert _expect(ln, x[0] * x[1] ** 3, x, MU, SIG) == pytest.approx(my**-6 * r02**3 * mx**-2 * r11**3, rel=1e-12)
    # and the law is a true log-normal: a sample of exp(N(m, S)) has these moments (z-bound)
    S_log = np.log(1 + SIG / np.outer(MU, MU))
    m_log = np.log(MU) - 0.5 * np.diag(S_log)
    smp = np.exp(np.random.default_rng(5).multivariate_normal(m_log, S_log, 400_000))
    val = smp[:, 0] * smp[:, 1] ** 3
    assert abs(val.mean() - _expect(ln, x[0] * x[1] ** 3, x, MU, SIG)) < 5 * val.std() / np.sqrt(val.size)


def test_gamma_closure_matches_momentclosure():
    x = ca.SX.sym("x", 2)
    mx, my = MU
    M20, M11, M02 = SIG[0, 0], SIG[0, 1], SIG[1, 1]
    gm = casmom.closures.GammaClosure()
    # central M[2,1] = 2 M11 M20 / mu10 (closure_tests.jl, central equations, "gamma")
    got = _expect(gm, (x[0] - mx) ** 2 * (x[1] - my), x, MU, SIG)
    assert got == pytest.approx(2 * M11 * M20 / mx, rel=1e-12)
    # raw mu[0,3] = mu01^3 + 3 mu01 (mu02 - mu01^2) + 2 mu01^-1 (mu02 - mu01^2)^2 (raw equations, "gamma")
    r02 = M02 + my**2
    want = my**3 + 3 * my * (r02 - my**2) + 2 / my * (r02 - my**2) ** 2
    assert _expect(gm, x[1] ** 3, x, MU, SIG) == pytest.approx(want, rel=1e-12)
    # both laws keep the tracked moments: degree <= 2 is exact
    for cl in (gm, casmom.closures.LogNormalClosure()):
        assert _expect(cl, x[0] * x[1], x, MU, SIG) == pytest.approx(M11 + mx * my, rel=1e-12)


def test_positive_closures_expand_non_polynomials_and_flag_a_negative_mean():
    x = ca.SX.sym("x")
    # a smooth drift is Taylor-expanded (tests/test_taylor.py); a kink has no expansion
    assert casmom.make_system(SDE(x, -ca.sin(x), ca.SX(0.1)), "lognormal").exactness()["mean[x0]"]["rule"] == \
        "taylor4 + lognormal"
    with pytest.raises(ValueError, match="not smooth"):
        casmom.make_system(SDE(x, -ca.fabs(x), ca.SX(0.1)), "lognormal")
    msg = casmom.closures.GammaClosure().check_moments(np.array([0.0, 1.0]), np.array([[0.0], [1.0]]),
                                                       np.ones((2, 1, 1)))
    assert "positive mean" in msg and "t = 0" in msg  # a zero mean with a positive variance: no law
    msg = casmom.closures.GammaClosure().check_moments(np.array([0.0, 1.0]), np.array([[0.0], [-0.5]]),
                                                       np.array([[[0.0]], [[1.0]]]))
    assert "positive mean" in msg and "t = 1" in msg  # a zero count with zero variance is the point mass


def test_linearized_taylor_order():
    # E[x^4] under N(mu, s): mu^4 + 6 mu^2 s + 3 s^2 (Isserlis); order 2 keeps mu^4 + 6 mu^2 s, order 4 all of it
    x = ca.SX.sym("x")
    from casmom.closures import MomentSymbols

    mu, S = ca.SX.sym("mu"), ca.SX.sym("S")
    f2 = casmom.closures.resolve_closure("linearized").expectation(x**4, MomentSymbols(x, mu, S), what="t")
    f4 = casmom.closures.resolve_closure("linearized:4").expectation(x**4, MomentSymbols(x, mu, S), what="t")
    ev = lambda ce: float(ca.Function("e", [mu, S], [ce.value])(1.5, 0.3))  # noqa: E731
    assert ev(f2) == pytest.approx(1.5**4 + 6 * 1.5**2 * 0.3, rel=1e-13)
    assert ev(f4) == pytest.approx(1.5**4 + 6 * 1.5**2 * 0.3 + 3 * 0.3**2, rel=1e-13)
    assert f4.exactness == ("exact_if_gaussian",)
    with pytest.raises(ValueError, match="Taylor order q"):
        casmom.closures.resolve_closure("linearized:0")


# -- MEANS: central moment equations of the master equation to third order ---------------------
def _means_check(species, stoich, props, params, lhs, expected, point):
    """casmom's cumulant:3 system of the master equation against MEANS' expected right-hand sides
    (tests/peer_means_mea.py) at the moments ``point`` (MEANS symbols -> values)."""
    from peer_means_mea import __doc__ as _  # noqa: F401  (the provenance lives there)

    x = ca.SX.sym("y", len(species))
    c = [ca.SX.sym(f"c_{i}") for i in range(len(params))]
    a = [p(x, c) for p in props]
    sde = SDE(x, None, params=[Param(f"c_{i}", ci, v) for i, (ci, v) in enumerate(zip(c, params, strict=True))],
              jumps=[(np.asarray(stoich)[:, r], a[r]) for r in range(len(a))], state_names=species)
    system = casmom.make_system(sde, "cumulant:3")

    def casmom_name(sym):
        if sym in species:
            return f"mean[{sym}]"
        e = [int(v) for v in sym.split("_")[1:]]
        if len(species) == 1:
            e = [e[0]]
        if sum(e) == 2:
            idx = [i for i, k in enumerate(e) for _ in range(k)]
            return f"cov[{species[idx[0]]},{species[idx[1]]}]"
        parts = [species[i] + (f"^{k}" if k > 1 else "") for i, k in enumerate(e) if k]
        return "central[" + "*".join(parts) + "]"

    values = {casmom_name(s): v for s, v in point.items()}
    r = _rates(system, values, {})
    ns = {f"c_{i}": v for i, v in enumerate(params)} | point
    return {s: (r[casmom_name(s)], eval(expr, {}, ns)) for s, expr in zip(lhs, expected, strict=True)}  # noqa: S307


def test_means_dimer_and_michaelis_menten_third_order():
    from peer_means_mea import DIMER, DIMER_LHS, MM, MM_LHS

    dimer = dict(species=["y_0"], stoich=[[-2, 2]], params=[0.8, 1.3, 40.0],
                 props=[lambda x, c: c[0] * x[0] * (x[0] - 1), lambda x, c: c[1] * (0.5 * (c[2] - x[0]))])
    full = {"y_0": 12.5, "M_2": 3.1, "M_3": 0.7}
    got = _means_check(**dimer, lhs=DIMER_LHS, expected=DIMER, point=full)
    for s in ("y_0", "M_2"):  # no moment above order 3 enters these: exact comparison at any moments
        assert got[s][0] == pytest.approx(got[s][1], rel=1e-12), s
    # MEANS sets central moments above 3 to zero, casmom's cumulant:3 sets cumulants above 3 to zero;
    # the two agree where the second-order moments vanish (then every fourth central moment is 0 in both)
    got = _means_check(**dimer, lhs=DIMER_LHS, expected=DIMER, point={"y_0": 12.5, "M_2": 0.0, "M_3": 0.7})
    assert got["M_3"][0] == pytest.approx(got["M_3"][1], rel=1e-12)

    mm = dict(species=["y_0", "y_1"], stoich=[[-1, 1, 0], [0, 0, 1]], params=[0.01, 0.2, 0.05],
              props=[lambda x, c: c[0] * x[0] * (120 - 301 + x[0] + x[1]),
                     lambda x, c: c[1] * (301 - (x[0] + x[1])), lambda x, c: c[2] * (301 - (x[0] + x[1]))])
    point = {"y_0": 80.0, "y_1": 60.0, "M_0_2": 9.0, "M_1_1": -2.0, "M_2_0": 11.0,
             "M_0_3": 1.5, "M_1_2": -0.4, "M_2_1": 0.9, "M_3_0": 2.2}
    got = _means_check(**mm, lhs=MM_LHS, expected=MM, point=point)
    for s in MM_LHS[:5]:
        assert got[s][0] == pytest.approx(got[s][1], rel=1e-11), s
    point0 = point | {"M_0_2": 0.0, "M_1_1": 0.0, "M_2_0": 0.0}
    got = _means_check(**mm, lhs=MM_LHS, expected=MM, point=point0)
    for s in MM_LHS[5:]:
        assert got[s][0] == pytest.approx(got[s][1], rel=1e-10, abs=1e-9), s


# -- MomentClosure.jl: the Brusselator's master equation and the P53 oscillator ----------------
def _brusselator(omega=1.0):
    c = {f"c{i}": ca.SX.sym(f"c{i}") for i in range(1, 5)}
    om = ca.SX.sym("Omega")
    return ReactionNetwork(
        ["X", "Y"],
        [Reaction({"X": 2, "Y": 1}, {"X": 3}, "c1"), Reaction({"X": 1}, {"Y": 1}, "c2"),
         Reaction({}, {"X": 1}, "c3"), Reaction({"X": 1}, {}, "c4")],
        params=[Param(k, v, d) for (k, v), d in zip(c.items(), [0.9, 2.0, 1.0, 1.0], strict=True)]
        + [Param("Omega", om, omega)],
        omega="Omega", name="brusselator",
    )


def test_brusselator_master_equation_matches_momentclosure():
    # test/moment_equations_tests.jl: a = [c1 X Y (X-1)/Omega^2, c2 X, c3 Omega, c4 X], S = [1 -1 1 -1; -1 1 0 0]
    net = _brusselator(omega=3.0)
    system = casmom.make_system(net.cme(), "cumulant:4")
    c1, c2, c3, c4, Om = 0.9, 2.0, 1.0, 1.0, 3.0
    mu = (4.2, 2.9)
    central = {(2, 0): 1.3, (1, 1): -0.4, (0, 2): 0.8, (3, 0): 0.3, (2, 1): -0.2, (1, 2): 0.15, (0, 3): 0.1,
               (4, 0): 5.5, (3, 1): -1.1, (2, 2): 1.6, (1, 3): -0.5, (0, 4): 2.2}

    def name(a, b):
        parts = [f"X^{a}" if a > 1 else ("X" if a == 1 else ""), f"Y^{b}" if b > 1 else ("Y" if b == 1 else "")]
        return "central[" + "*".join(p for p in parts if p) + "]"

    values = {"mean[X]": mu[0], "mean[Y]": mu[1], "cov[X,X]": central[(2, 0)], "cov[X,Y]": central[(1, 1)],
              "cov[Y,Y]": central[(0, 2)]} | {name(a, b): v for (a, b), v in central.items() if a + b >= 3}
    r = _rates(system, values, {})
    M = central
    # central d mu_Y / dt (eqs[2] of generate_central_moment_eqs(rn, 2, 4))
    want = (c2 * mu[0] + c1 * M[(1, 1)] / Om**2 + c1 * mu[1] * mu[0] / Om**2 - c1 * M[(2, 1)] / Om**2
            - 2 * c1 * M[(1, 1)] * mu[0] / Om**2 - c1 * M[(2, 0)] * mu[1] / Om**2 - c1 * mu[1] * mu[0] ** 2 / Om**2)
    assert r["mean[Y]"] == pytest.approx(want, rel=1e-12)
    # raw d E[XY] / dt (eqs[4] of generate_raw_moment_eqs(rn, 2))
    m = lambda i, j: _raw_from_central(mu, central, i, j)  # noqa: E731
    want = (c2 * m(2, 0) + c1 * m(1, 1) / Om**2 - c1 * m(3, 1) / Om**2 - c2 * (m(1, 0) + m(1, 1)) + c3 * m(0, 1) * Om
            - c4 * m(1, 1) - c1 * m(1, 2) / Om**2 + c1 * m(2, 2) / Om**2)
    got = r["cov[X,Y]"] + mu[0] * r["mean[Y]"] + mu[1] * r["mean[X]"]
    assert got == pytest.approx(want, rel=1e-11)


# a closure this test expects to be inadequate: its warning is expected


@pytest.mark.filterwarnings("ignore:the estimated error of the:casmom.ClosureErrorWarning")
def test_p53_means_match_momentclosure():
    """test/moment_ODE_tests.jl: central moment equations of order 2 with the non-polynomial
    propensity expanded to order 3, normal closure, Tsit5 at 1e-10; E[x] at t = 10..50 to 1e-6.
    casmom's linearized closure is that expansion (Taylor order 3 of each integrand, Gaussian
    expectation: the odd third-order terms vanish)."""
    k = {f"k{i}": v for i, v in enumerate([90, 0.002, 1.7, 1.1, 0.93, 0.96, 0.01], 1)}
    net = ReactionNetwork(
        ["x", "y", "y0"],
        [Reaction({}, {"x": 1}, "k1"), Reaction({"x": 1}, {}, "k2"),
         Reaction({"x": 1}, {}, None, propensity=lambda s, p: p["k3"] * s["x"] * s["y"] / (s["x"] + p["k7"])),
         Reaction({}, {"y0": 1}, None, propensity=lambda s, p: p["k4"] * s["x"]),
         Reaction({"y0": 1}, {"y": 1}, "k5"), Reaction({"y": 1}, {}, "k6")],
        params=[Param(n, ca.SX.sym(n), v) for n, v in k.items()], name="p53",
    )
    t = np.array([0.0, 10, 20, 30, 40, 50])
    sol = casmom.propagate(net.cme(), t, mean0=[70, 60, 30], cov0=0.0, closure="linearized:3",
                           solver=casmom.Cvodes(rtol=1e-11, atol=1e-11))
    res = [35.156249675, 60.255177096, 29.237221341, 65.59590462, 24.900095364]
    np.testing.assert_allclose(sol.mean[1:, 0], res, atol=1e-6)


def test_raw_moments_from_central_ones():
    # birth-death from 0: Poisson(lambda); raw moments E[X^2] = lambda + lambda^2,
    # E[X^3] = lambda^3 + 3 lambda^2 + lambda
    net = _birth_death()
    t = np.linspace(0.0, 2.0, 5)
    lam = 10.0 * (1 - np.exp(-t))
    sol = casmom.propagate(net.cme(), t, mean0=[0.0], cov0=0.0,
                           closure=casmom.closures.CumulantClosure(3, higher_moments=True),
                           solver=casmom.Cvodes(rtol=1e-10, atol=1e-12))
    np.testing.assert_allclose(sol.raw_moment((2,)), lam + lam**2, rtol=1e-7, atol=1e-8)
    np.testing.assert_allclose(sol.raw_moment({"X": 3}), lam**3 + 3 * lam**2 + lam, rtol=1e-7, atol=1e-8)
    gauss = casmom.propagate(net.cme(), t, mean0=[0.0], cov0=0.0)
    with pytest.raises(ValueError, match="CumulantClosure"):
        gauss.raw_moment((3,))


def test_cumulant_system_from_a_non_gaussian_initial_state():
    """Birth-death from X(0) ~ Poisson(5): the law stays Poisson with mean
    lambda(t) = 10 + (5 - 10) e^-t (k = 10, g = 1), so mean, variance and third central moment
    all equal lambda(t); a Gaussian start (third moment 0) does not have that third moment."""
    net = _birth_death()
    t = np.linspace(0.0, 3.0, 7)
    lam = 10.0 + (5.0 - 10.0) * np.exp(-t)
    base = casmom.make_system(net.cme(), casmom.closures.CumulantClosure(4, higher_moments=True))
    solver = casmom.Cvodes(rtol=1e-10, atol=1e-12)
    for system in (base.with_initial_moments(cumulants={"X^3": 5.0, "X^4": 5.0}),
                   base.with_initial_moments(central={(3,): 5.0, "central[X^4]": 5.0 + 3 * 25.0})):
        sol = casmom.propagate(system, t, mean0=[5.0], cov0=5.0, solver=solver, error_estimate=False)
        np.testing.assert_allclose(sol.mean[:, 0], lam, rtol=1e-7)
        np.testing.assert_allclose(sol.cov[:, 0, 0], lam, rtol=1e-7)
        np.testing.assert_allclose(sol.meta["higher_moments"]["central[X^3]"], lam, rtol=1e-7)
        assert "initial_higher_moments" in system.describe()
    gauss = casmom.propagate(base, t, mean0=[5.0], cov0=5.0, solver=solver, error_estimate=False)
    assert gauss.meta["higher_moments"]["central[X^3]"][0] == 0.0
    with pytest.raises(ValueError, match="not a tracked moment"):
        base.with_initial_moments(central={"X^7": 1.0})
    with pytest.raises(ValueError, match="one of the two"):
        base.with_initial_moments()


@pytest.mark.parametrize("closure", ["linearized", "linearized:4", "gaussian", "cumulant:3", "cumulant:4",
                                     "lognormal", "gamma"])
def test_every_closure_is_exact_on_a_linear_network(closure):
    """Birth-death from X(0) ~ Poisson(5) (mean = variance = 5): the master equation's mean and
    variance solve linear ODEs whose right-hand sides need no moment above order 2, so every
    closure must give the exact lambda(t) = 10 + (5 - 10) e^-t for both (the error column of the
    exactly known network in docs/reactions.md)."""
    net = _birth_death()
    t = np.linspace(0.0, 3.0, 7)
    lam = 10.0 + (5.0 - 10.0) * np.exp(-t)
    sol = casmom.propagate(net.cme(), t, mean0=[5.0], cov0=5.0, closure=closure,
                           solver=casmom.Cvodes(rtol=1e-10, atol=1e-12), error_estimate=False)
    np.testing.assert_allclose(sol.mean[:, 0], lam, rtol=1e-7)
    np.testing.assert_allclose(sol.cov[:, 0, 0], lam, rtol=1e-7)


def test_cle_counts_clipped_propensities():
    """Birth-death with k = 0 from X(0) = -1 (a start outside the network's states): the death
    propensity g x is negative for all t (x(t) = -e^-t, no noise: D = g x is clipped to 0), so
    the clipped-time counter is exactly t on every path; from X(0) = 50 no propensity is ever
    negative over t <= 2 (the noise is ~sqrt(50) per unit time), so the counter stays 0."""
    net = _birth_death(k=0.0, g=1.0)
    sde = net.cle(count_clipped=True)
    assert sde.state_names == ("X", "clipped")
    t = np.linspace(0.0, 2.0, 5)
    mc = casmom.monte_carlo(sde, t, mean0=[-1.0, 0.0], cov0=0.0, samples=200, seed=0, dt=0.01)
    np.testing.assert_allclose(mc.mean[:, 1], t, atol=1e-9)
    np.testing.assert_allclose(mc.mean[:, 0], -np.exp(-t), rtol=1e-3)  # the scheme (auto: heun) at dt = 0.01
    safe = casmom.monte_carlo(_birth_death().cle(count_clipped=True), t, mean0=[50.0, 0.0], cov0=[1.0, 0.0],
                              samples=500, seed=1, dt=0.05)
    assert np.all(safe.mean[:, 1] == 0.0)


# -- positive closures from a deterministic start and from zero counts -------------------------
def _dimerization():
    return ReactionNetwork.from_text("2 A -> B, k1\nB -> 2 A, k2\n0 -> A, k3\nA -> 0, k4",
                                     params={"k1": 0.05, "k2": 0.2, "k3": 4.0, "k4": 0.1}, name="dimerization")


@pytest.mark.parametrize("closure", ["gamma", "lognormal"])
def test_positive_closures_take_the_point_mass_limit_at_zero_variance(closure):
    """At Sigma = 0 both laws are the point mass at mu: E[X^alpha] = mu^alpha, also where a mean
    is 0 (a zero count); near it the closed moments tend to that value (continuity)."""
    x = ca.SX.sym("x", 2)
    cl = casmom.closures.resolve_closure(closure)
    for mu in ([2.3, 1.4], [0.0, 1.4], [0.0, 0.0]):
        for alpha in ((3, 0), (2, 1), (1, 3), (2, 2)):
            phi = x[0] ** alpha[0] * x[1] ** alpha[1]
            assert _expect(cl, phi, x, np.array(mu), np.zeros((2, 2))) == pytest.approx(
                mu[0] ** alpha[0] * mu[1] ** alpha[1], rel=1e-14, abs=1e-300), (mu, alpha)
    mu = np.array([2.3, 1.4])
    for eps in (1e-4, 1e-7):
        got = _expect(cl, x[0] ** 2 * x[1], x, mu, eps * SIG)
        assert got == pytest.approx(mu[0] ** 2 * mu[1], rel=20 * eps)


def test_gamma_starts_from_a_deterministic_state_and_from_zero_counts():
    """The solve from cov0 = 0 is the limit of the solves from cov0 -> 0 (the closed right-hand
    side is continuous there); from zero counts, the limit of starts at a small Poisson-like
    state (mean = variance = eps)."""
    net = _dimerization()
    t = np.linspace(0.0, 10.0, 6)
    solver = casmom.Cvodes(rtol=1e-10, atol=1e-12)
    for mean0, near in (([5.0, 5.0], lambda e: ([5.0, 5.0], e * np.eye(2))),
                        ([0.0, 0.0], lambda e: ([e, e], e * np.eye(2)))):
        sol = casmom.propagate(net.cme(), t, mean0=mean0, cov0=0.0, closure="gamma", solver=solver,
                               error_estimate=False)
        assert sol.success and np.all(np.isfinite(sol.cov))
        m, c = near(1e-7)
        close = casmom.propagate(net.cme(), t, mean0=m, cov0=c, closure="gamma", solver=solver, error_estimate=False)
        np.testing.assert_allclose(close.cov[1:], sol.cov[1:], rtol=1e-4)
        np.testing.assert_allclose(close.mean[1:], sol.mean[1:], rtol=1e-5)


def test_lognormal_from_zero_counts_names_its_domain():
    net = _dimerization()
    t = np.linspace(0.0, 10.0, 6)
    # a positive deterministic start is its point mass: it runs
    assert casmom.propagate(net.cme(), t, mean0=[5.0, 5.0], cov0=0.0, closure="lognormal",
                            error_estimate=False).success
    with pytest.raises(casmom.IntegrationError, match=r"the lognormal closure cannot follow \['A', 'B'\] from "
                                                      r"t = 0: a log-normal law with mean mu -> 0"):
        casmom.propagate(net.cme(), t, mean0=[0.0, 0.0], cov0=0.0, closure="lognormal", error_estimate=False)
