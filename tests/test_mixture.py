"""Gaussian-mixture propagation (closure='mixture'): split library, exactness on linear SDEs,
adaptive splitting against Monte Carlo, serialization, option errors."""

import dataclasses
import json
import time
import warnings

import casadi as ca
import numpy as np
import pytest
import scipy.linalg as sl
from exact import linear_moments

import casmom
from casmom.checks import MemoryBudgetError
from casmom.closures import resolve_closure
from casmom.mixture import SPLITS, GaussianMixture, UnivariateSplit, split_gaussian
from casmom.mixture.merges import candidate_pairs, disjoint_cheapest, merged, runnalls_cost
from casmom.mixture.nonlinearity import EntropyProbe, LinearProbe, expm, spectral_radius
from casmom.models import ornstein_uhlenbeck, rigid_body
from casmom.models.rigid_body import PAPER_CASE
from casmom.solution import Solution

A_OU = np.array([[0.0, 1.0], [-1.0, -0.3]])


def duffing(eps=1.0, c=0.1, q=0.05):
    x = ca.SX.sym("x", 2)
    return casmom.SDE(
        state=x,
        drift=ca.vertcat(x[1], -x[0] - eps * x[0] ** 3 - c * x[1]),
        diffusion=ca.vertcat(0, 1),
        noise_cov=ca.DM(q),
        name="duffing",
    )


def vanderpol(mu=0.5, q=0.05):
    x = ca.SX.sym("x", 2)
    return casmom.SDE(
        state=x,
        drift=ca.vertcat(x[1], mu * (1 - x[0] ** 2) * x[1] - x[0]),
        diffusion=ca.vertcat(0, 1),
        noise_cov=ca.DM(q),
        name="vanderpol",
    )


# -- the split library -------------------------------------------------------------------------
@pytest.mark.parametrize("pieces", sorted(SPLITS))
def test_univariate_split_reproduces_standard_normal_moments(pieces):
    """sum a = 1, sum a m = 0, sum a (m^2 + s^2) = 1, sum a (m^4 + 6 m^2 s^2 + 3 s^4) = 3: the
    conditions that define the library (N(0, 1)'s moments through the fifth), checked also by
    quadrature of the pieces' density; the odd moments vanish by symmetry."""
    s = SPLITS[pieces]
    assert s.weights.size == pieces and np.all(s.weights > 0)
    assert np.allclose(s.weights, s.weights[::-1], rtol=0, atol=0) and np.allclose(s.means, -s.means[::-1])
    assert abs(s.weights.sum() - 1) < 1e-14
    assert abs(s.weights @ s.means) < 1e-14
    assert abs(s.weights @ (s.means**2 + s.spread**2) - 1) < 1e-13
    assert abs(s.weights @ (s.means**4 + 6 * s.means**2 * s.spread**2 + 3 * s.spread**4) - 3) < 1e-12
    x = np.linspace(-12, 12, 240001)
    dens = sum(a * np.exp(-0.5 * ((x - m) / s.spread) ** 2) / (s.spread * np.sqrt(2 * np.pi))
               for a, m in zip(s.weights, s.means, strict=True))
    moments = [np.trapezoid(x**k * dens, x) for k in range(6)]
    assert np.allclose(moments, [1, 0, 1, 0, 3, 0], rtol=0, atol=1e-9)


def test_three_piece_split_is_one_sixth_and_gauss_hermite_at_zero_spread():
    """The derivation of casmom.mixture.splits: three symmetric pieces with the variance and the
    fourth moment of N(0, 1) have outer weight 1/6 for every spread and means
    +-sqrt(3 (1 - s^2)); at s -> 0 that is the 3-point Gauss-Hermite rule (nodes +-sqrt 3,
    weights 1/6, 2/3, 1/6, exact for every polynomial of degree <= 5)."""
    for spread in (0.1, 0.5, SPLITS[3].spread, 0.9):
        s = UnivariateSplit.symmetric([], [], spread)
        assert np.allclose(s.weights, [1 / 6, 2 / 3, 1 / 6], rtol=0, atol=1e-15)
        assert np.isclose(s.means[-1], np.sqrt(3 * (1 - spread**2)), rtol=1e-14)
    gh_nodes, gh_weights = np.polynomial.hermite_e.hermegauss(3)
    tiny = UnivariateSplit.symmetric([], [], 1e-8)
    assert np.allclose(tiny.means, gh_nodes, atol=1e-8)
    assert np.allclose(tiny.weights, gh_weights / gh_weights.sum(), atol=1e-15)
    with pytest.raises(ValueError, match="no four-moment split"):
        UnivariateSplit.symmetric([], [], 1.0)
    with pytest.raises(ValueError, match="no four-moment split"):
        UnivariateSplit.symmetric([0.6], [0.9], 0.44)  # the inner pieces alone hold more than the variance


@pytest.mark.parametrize("pieces", sorted(SPLITS))
def test_split_preserves_mean_and_covariance(pieces):
    """Law of total covariance over the pieces gives back the parent exactly (to 1e-12), along
    an eigen-direction and along L a for a Cholesky factor and a random unit a."""
    rng = np.random.default_rng(7)
    C = rng.normal(size=(4, 4))
    P = C @ C.T + 0.1 * np.eye(4)
    m = rng.normal(size=4)
    lam, U = np.linalg.eigh(P)
    a = rng.normal(size=4)
    a /= np.linalg.norm(a)
    for v in (np.sqrt(lam[-1]) * U[:, -1], np.linalg.cholesky(P) @ a):
        w, means, covs = split_gaussian(m, P, v, pieces)
        mean = w @ means
        dev = means - mean
        cov = np.einsum("k,kij->ij", w, covs) + np.einsum("k,ki,kj->ij", w, dev, dev)
        assert np.allclose(mean, m, rtol=0, atol=1e-12)
        assert np.allclose(cov, P, rtol=0, atol=1e-12 * np.abs(P).max())
        assert np.all(np.linalg.eigvalsh(covs[0]) > 0)


# -- merges -----------------------------------------------------------------------------------
def test_merge_preserves_moments_and_runnalls_cost_is_its_kl_bound_in_one_dimension():
    """The merged Gaussian has the pair's mean and covariance (law of total covariance, to
    1e-12); Runnalls' cost is zero for identical components, positive otherwise, and bounds
    KL(mixture || merged Gaussian) -- checked by quadrature on a 1-D pair."""
    rng = np.random.default_rng(3)
    C = rng.normal(size=(2, 3, 3))
    P = C @ np.swapaxes(C, 1, 2) + 0.1 * np.eye(3)
    m = rng.normal(size=(2, 3))
    w = np.array([0.3, 0.5])
    wm, mm, Pm = merged(w[:1], m[:1], P[:1], w[1:], m[1:], P[1:])
    mean = (w[0] * m[0] + w[1] * m[1]) / w.sum()
    cov = sum(wk * (Pk + np.outer(mk - mean, mk - mean)) for wk, mk, Pk in zip(w, m, P, strict=True)) / w.sum()
    assert np.allclose(mm[0], mean, atol=1e-12) and np.allclose(Pm[0], cov, atol=1e-12)
    assert runnalls_cost(w[:1], m[:1], P[:1], w[:1], m[:1], P[:1])[0] == 0.0
    # 1-D: B/(wi+wj) >= KL(p || q) with p the normalized pair and q the merged Gaussian
    a, mu, var = np.array([0.4]), np.array([[-0.7]]), np.array([[[0.5]]])
    c, nu, vb = np.array([0.6]), np.array([[0.9]]), np.array([[[1.3]]])
    b = runnalls_cost(a, mu, var, c, nu, vb)[0]
    _, mq, vq = merged(a, mu, var, c, nu, vb)
    x = np.linspace(-12, 12, 200001)

    def g(x, m, v):
        return np.exp(-0.5 * (x - m) ** 2 / v) / np.sqrt(2 * np.pi * v)

    p = 0.4 * g(x, -0.7, 0.5) + 0.6 * g(x, 0.9, 1.3)
    kl = np.trapezoid(p * np.log(p / g(x, mq[0, 0], vq[0, 0, 0])), x)
    assert 0 < kl <= b


def test_sibling_cost_and_disjoint_cheapest_pairs():
    """Two neighbours of a 3-piece split cost b = 0.230 per unit weight (the number quoted in
    casmom.mixture.merges: room_cost = 0.2 never merges fresh siblings back): by hand, the
    pair (1/6 at -m, 2/3 at 0), m^2 = 3 (1 - s^2), merges to the variance s^2 + 0.2 * 0.8 * m^2
    and b = 1/2 log(1 + 0.16 m^2 / s^2) = 0.2301; the matching is the greedy cheapest-first one."""
    a, means, covs = split_gaussian(np.zeros(1), np.eye(1), np.ones(1), 3)
    b = runnalls_cost(a[:1], means[:1], covs[:1], a[1:2], means[1:2], covs[1:2])[0]
    s2 = SPLITS[3].spread ** 2
    assert np.isclose(b, 0.5 * np.log(1 + 0.16 * 3 * (1 - s2) / s2), rtol=1e-12)
    assert 0.2 < b < 0.231
    i, j = np.array([0, 0, 1, 2]), np.array([1, 2, 2, 3])
    # greedy: (2, 3) at 0.05 first, which blocks (0, 2) and (1, 2); then (0, 1) at 0.3
    pick = disjoint_cheapest(i, j, np.array([0.3, 0.1, 0.2, 0.05]), 10)
    assert pick.tolist() == [3, 0]
    assert disjoint_cheapest(i, j, np.array([0.3, 0.1, 0.2, 0.05]), 1).tolist() == [3]
    mean = np.array([[0.0, 0.0], [0.1, 0.0], [5.0, 5.0]])
    ci, cj = candidate_pairs(mean, np.tile(np.eye(2), (3, 1, 1)), neighbours=1)
    assert (0, 1) in set(zip(ci.tolist(), cj.tolist(), strict=True))


# -- the linear algebra of the probes ---------------------------------------------------------
def test_expm_spectral_radius_and_pulled_back_noise_against_scipy():
    """The batched exponential against scipy.linalg.expm; the spectral radius against
    eigvals; W = int_0^h e^{-As} D e^{-A^T s} ds against a quadrature of scipy's expm, and
    e^{Ah}(P + W)e^{A^T h} is the linear covariance at h (tests/exact.py)."""
    rng = np.random.default_rng(5)
    M = rng.normal(size=(20, 4, 4)) * rng.uniform(0.01, 20, size=(20, 1, 1))
    R = np.array([sl.expm(x) for x in M])
    assert np.max(np.abs(expm(M) - R) / np.abs(R).max(axis=(1, 2), keepdims=True)) < 1e-10
    A2 = rng.normal(size=(50, 2, 2))
    assert np.allclose(spectral_radius(A2), np.abs(np.linalg.eigvals(A2)).max(axis=1), rtol=1e-12)
    A = np.array([[0.0, 1.0], [-1.0, -0.3]])
    D = np.diag([0.0, 0.05])
    h = 0.8
    W = LinearProbe.noise(A[None], D[None], h)[0]
    s = np.linspace(0, h, 4001)
    vals = np.array([sl.expm(-A * x) @ D @ sl.expm(-A * x).T for x in s])
    assert np.allclose(W, np.trapezoid(vals, s, axis=0), atol=1e-9)
    P0 = np.array([[0.2, 0.05], [0.05, 0.1]])
    _, exact = linear_moments(A, np.eye(2), D, np.zeros(2), P0, [h])
    E = sl.expm(A * h)
    assert np.allclose(E @ (P0 + W) @ E.T, exact[0], atol=1e-12)


# -- exactness on a linear SDE --------------------------------------------------------------
def _forced(monkeypatch, **kw):
    """Mixture settings that split whatever the index (a threshold of 0) and merge freely: the
    machinery at values other than its defaults."""
    base = casmom.Mixture.settings

    def settings(self, n=None):
        return dataclasses.replace(base(self, n), threshold=0.0, own_share=0.0, **kw)

    monkeypatch.setattr(casmom.Mixture, "settings", settings)


def test_linear_sde_mixture_is_exact_for_any_splits_and_merges(monkeypatch):
    """OU: every component's moments are exact, so the mixture's are the exact moments of its
    initial mean and covariance whatever the splits and merges (forced: threshold 0, every pair
    below a merge cost of 10 merges).  Expected values: tests/exact.py (matrix exponential and
    Lyapunov equation)."""
    _forced(monkeypatch, merge_cost=10.0)
    sde = ornstein_uhlenbeck(2, A=A_OU)
    t = np.linspace(0, 3, 16)
    m0, S0 = np.array([1.0, 0.5]), np.array([[0.5, 0.1], [0.1, 0.3]])
    sol = casmom.propagate(sde, t, mean0=m0, cov0=S0, closure=casmom.Mixture(max_components=9))
    assert sol.components.count.max() > 3 and sol.meta["mixture"]["splits"] > 1  # splits did happen
    assert sol.meta["mixture"]["merges"] > 0 and (sol.components.parent == -2).any()  # and merges
    mean, cov = linear_moments(A_OU, np.eye(2), np.eye(2), m0, S0, t)
    assert np.allclose(sol.mean, mean, atol=1e-7) and np.allclose(sol.cov, cov, atol=1e-7)


def test_linear_sde_with_default_options_never_splits():
    """The curvature index of a linear flow is zero (to the probe's tolerance): one component,
    exact moments (tests/exact.py)."""
    sde = ornstein_uhlenbeck(2, A=A_OU)
    t = np.linspace(0, 3, 7)
    m0, S0 = np.array([1.0, 0.5]), np.array([[0.5, 0.1], [0.1, 0.3]])
    sol = casmom.propagate(sde, t, mean0=m0, cov0=S0, closure="mixture")
    assert sol.components.count.max() == 1 and sol.meta["mixture"]["largest_index"] < 1e-4
    mean, cov = linear_moments(A_OU, np.eye(2), np.eye(2), m0, S0, t)
    assert np.allclose(sol.mean, mean, atol=1e-8) and np.allclose(sol.cov, cov, atol=1e-8)


def test_lookahead_never_exceeds_the_run_where_the_rates_are_tiny():
    """A mean-motion shear, da = -eps a dt + 0.01 dB, dl = a^(-3/2) dt (the two-body problem in
    elements in miniature): the Jacobian [[-eps, 0], [-1.5 a^(-5/2), 0]] has eigenvalues -eps
    and 0, so beta / rho = 0.5 / eps = 500 time units; the look-ahead is capped at the run's
    span (1), where each test once integrated the flow for 500 units."""
    x = ca.SX.sym("x", 2)
    eps = 1e-3
    sde = casmom.SDE(x, ca.vertcat(-eps * x[0], x[0] ** -1.5), ca.vertcat(1, 0), noise_cov=ca.SX(1e-4),
                     name="mean-motion shear")
    sol = casmom.propagate(sde, np.linspace(0.0, 1.0, 5), mean0=[1.0, 0.0], cov0=np.diag([1e-3, 1e-4]),
                           closure="mixture", error_estimate=False)
    assert sol.success and 0 < sol.meta["mixture"]["longest_lookahead"] <= 1.0
    assert sol.meta["mixture"]["tests"] >= 1


def test_user_mixture_initial_state_on_linear_sde():
    """A non-Gaussian initial state (two components): exact moments from the mixture's mean and
    covariance (law of total covariance), tests/exact.py; components keep their weights."""
    sde = ornstein_uhlenbeck(2, A=A_OU)
    t = np.linspace(0, 2, 11)
    init = GaussianMixture([0.3, 0.7], [[1.0, 0.0], [-0.5, 1.0]], [0.1 * np.eye(2), np.diag([0.2, 0.05])])
    sol = casmom.propagate(sde, t, mean0=init, cov0=None, closure=casmom.Mixture(test="none"))
    m0, S0 = init.moments()
    mean, cov = linear_moments(A_OU, np.eye(2), np.eye(2), m0, S0, t)
    assert np.allclose(sol.mean, mean, atol=1e-7) and np.allclose(sol.cov, cov, atol=1e-7)
    assert np.allclose(sol.components.weight[:2], [0.3, 0.7])
    # each component is the exact Gaussian from its own initial state
    cm, cc = linear_moments(A_OU, np.eye(2), np.eye(2), init.means[1], init.covs[1], t)
    assert np.allclose(sol.components.mean[1], cm, atol=1e-7)


def test_initial_split_preserves_moments_and_invariants(monkeypatch):
    """Splitting N(mean0, cov0) at t0 changes neither the mean, the covariance nor E[U], Var U
    (the pieces' invariant moments are shifted to the parent's): compared with the Gaussian
    initial moments, exact for the rigid body's quadratic invariants."""
    _forced(monkeypatch, passes=2)
    sde = rigid_body()
    t = np.linspace(0, 0.2, 3)
    cov0 = np.diag([4e-4, 1e-4, 2e-4])
    g = casmom.propagate(sde, t, mean0=PAPER_CASE["mean0"], cov0=cov0)
    m = casmom.propagate(sde, t, mean0=PAPER_CASE["mean0"], cov0=cov0, closure=casmom.Mixture(max_components=9))
    assert m.components.count[0] == 1 and m.meta["mixture"]["splits"] >= 2  # recorded before the split
    assert np.allclose(m.mean[0], g.mean[0], rtol=1e-12) and np.allclose(m.cov[0], g.cov[0], rtol=1e-10, atol=1e-18)
    assert np.allclose(m.mean[1], g.mean[1], rtol=1e-6)  # the pieces' mixture at the next output
    for u in ("K", "H2"):
        assert np.isclose(m.invariants[u].mean[0], g.invariants[u].mean[0], rtol=1e-12)
        assert np.isclose(m.invariants[u].var[0], g.invariants[u].var[0], rtol=1e-9)
        # d/dt E[K] = tr(J^-1 Q)/2 and d/dt E[H2] = tr(Q) need no closure: the splits change nothing
        assert np.isclose(m.invariants[u].mean[-1], g.invariants[u].mean[-1], rtol=1e-8)


# -- adaptive splitting on a nonlinear case -----------------------------------------------------
# a closure this test expects to be inadequate: its warning is expected
@pytest.mark.filterwarnings("ignore:the estimated error of the:casmom.ClosureErrorWarning")
def test_duffing_mixture_beats_gaussian_against_monte_carlo():
    """Hardening Duffing at large amplitude: the Gaussian closure's x1 variance is far from an
    independent Monte Carlo (6000 paths; > 6 standard errors), the mixture (a budget of 32, its
    refinement's 64 being the error estimate) splits and lands within 4 standard errors (plus
    2 % for the closure and the Monte Carlo step)."""
    sde = duffing()
    t = np.linspace(0, 4, 21)
    mean0, cov0 = [2.0, 0.0], 0.1 * np.eye(2)
    g = casmom.propagate(sde, t, mean0=mean0, cov0=cov0)
    m = casmom.propagate(sde, t, mean0=mean0, cov0=cov0, closure=casmom.Mixture(max_components=32))
    mc = casmom.monte_carlo(sde, t, mean0=mean0, cov0=cov0, samples=6000, seed=11, dt=0.01)
    assert m.meta["mixture"]["splits"] >= 1 and m.components.count[-1] > 1
    k = -1
    v_mc, se = np.diag(mc.cov[k]), np.diag(mc.cov_se[k])
    assert abs(g.cov[k][0, 0] - v_mc[0]) > 6 * se[0]
    assert np.all(np.abs(np.diag(m.cov[k]) - v_mc) < 4 * se + 0.02 * v_mc)
    assert np.all(np.abs(m.mean[k] - mc.mean[k]) < 4 * mc.mean_se[k] + 0.02 * np.sqrt(v_mc))
    assert m.error is not None and m.error.refinement == "mixture:max_components=64"


def test_a_component_at_a_symmetry_point_of_the_flow_is_split():
    """Duffing from N(0, I): the drift is odd about the origin, so the flow's even bend at a
    component centred there is zero and an index of it alone never split (issue 22: one
    component, the Gaussian closure's answer). The index's odd part sees it: the mixture (a
    budget of 64) splits and lands within 4 standard errors of an independent Monte Carlo
    (8000 paths) plus 3 % (the closure and the Monte Carlo step) at every output time, where
    the Gaussian closure is more than 6 standard errors off."""
    sde = duffing()
    t = np.linspace(0, 3, 7)
    mean0, cov0 = [0.0, 0.0], np.eye(2)
    g = casmom.propagate(sde, t, mean0=mean0, cov0=cov0, error_estimate=False)
    m = casmom.propagate(sde, t, mean0=mean0, cov0=cov0, closure=casmom.Mixture(max_components=64),
                         error_estimate=False)
    mc = casmom.monte_carlo(sde, t, mean0=mean0, cov0=cov0, samples=8000, seed=5, dt=0.005)
    assert m.meta["mixture"]["splits"] >= 1 and m.components.count[-1] > 1
    v_mc, se = np.diagonal(mc.cov, axis1=1, axis2=2)[1:], np.diagonal(mc.cov_se, axis1=1, axis2=2)[1:]
    assert np.max(np.abs(np.diagonal(g.cov, axis1=1, axis2=2)[1:] - v_mc) / se) > 6
    assert np.all(np.abs(np.diagonal(m.cov, axis1=1, axis2=2)[1:] - v_mc) < 4 * se + 0.03 * v_mc)


def test_answer_does_not_depend_on_output_grid_mixture_runs():
    """Test times come from the model: output grids of 0.05, 0.1 and 1.0 give the same splits,
    merges and tests, and the same moments at the common times to the integration tolerance
    (default Cvodes, rtol 1e-10: agreement to 1e-7 relative; the integrator restarts at each
    output time, the only effect of the grid)."""
    sde = duffing()
    runs = {}
    for dt in (0.05, 0.1, 1.0):
        t = np.round(np.arange(0.0, 3.0 + dt / 2, dt), 12)
        sol = casmom.propagate(sde, t, mean0=[2.0, 0.0], cov0=0.1 * np.eye(2),
                               closure=casmom.Mixture(max_components=32), error_estimate=False)
        keep = [int(np.argmin(np.abs(t - x))) for x in (1.0, 2.0, 3.0)]
        mx = sol.meta["mixture"]
        runs[dt] = (sol.mean[keep], sol.cov[keep], (mx["splits"], mx["merges"], mx["tests"]))
    ref = runs[0.1]
    assert ref[2][0] > 0 and ref[2][2] > 3
    for dt in (0.05, 1.0):
        assert runs[dt][2] == ref[2]
        assert np.allclose(runs[dt][1], ref[1], rtol=1e-7, atol=1e-12)
        assert np.allclose(runs[dt][0], ref[0], rtol=1e-7, atol=1e-10)


def test_compiled_probes_and_components_give_the_virtual_machines_numbers(monkeypatch):
    """Where a C compiler is found the mixture compiles its probes and (below
    COMPONENTS_COMPILED_MAX_INSTRUCTIONS) its components' right-hand side; with none it runs
    them in CasADi's virtual machine. The same operations either way: the same tests, splits
    and merges, and moments equal to rounding (1e-12 relative; measured: identical digits on the
    benchmark's Duffing, benchmarks/mixture_speed.py)."""
    from casmom.codegen.compiler import CompilerNotFoundError, find_compiler
    from casmom.mixture import compiled as policy
    from casmom.mixture.compiled import COMPONENTS_COMPILED_MAX_INSTRUCTIONS, components_solver
    from casmom.moments import make_system

    try:
        find_compiler()
    except CompilerNotFoundError:
        pytest.skip("no C compiler here: the compiled half cannot run")
    t = np.linspace(0, 3, 7)
    kw = dict(mean0=[2.0, 0.0], cov0=0.1 * np.eye(2), closure=casmom.Mixture(max_components=16),
              error_estimate=False)
    compiled = casmom.propagate(duffing(), t, **kw)
    system = make_system(duffing(), casmom.Mixture(max_components=16))
    assert system.rhs.n_instructions() <= COMPONENTS_COMPILED_MAX_INSTRUCTIONS
    assert components_solver(system, casmom.Cvodes()).compiled  # it was compiled, not just allowed

    def none():
        raise CompilerNotFoundError("no compiler in this test")

    monkeypatch.setattr(policy, "find_compiler", none)
    assert not policy.worth_compiling(system.rhs, casmom.Cvodes(), 10**9)
    assert not components_solver(system, casmom.Cvodes()).compiled
    vm = casmom.propagate(duffing(), t, **kw)
    a, b = compiled.meta["mixture"], vm.meta["mixture"]
    assert a["splits"] > 0 and (a["splits"], a["merges"], a["tests"]) == (b["splits"], b["merges"], b["tests"])
    assert np.allclose(compiled.cov, vm.cov, rtol=1e-12, atol=0)
    assert np.allclose(compiled.mean, vm.mean, rtol=1e-12, atol=1e-15)


def test_two_mixture_solves_in_threads_give_the_serial_answer():
    """The probes' integrators are shared through the system's cache, each solve calls them
    through buffers of its own (LinearProbe's per thread): two solves of one model in two
    threads at once give exactly the serial answer."""
    from concurrent.futures import ThreadPoolExecutor

    sde = duffing()
    t = np.linspace(0, 2, 5)

    def solve(q0):
        return casmom.propagate(sde, t, mean0=[q0, 0.0], cov0=0.1 * np.eye(2),
                                closure=casmom.Mixture(max_components=16), error_estimate=False)

    serial = [solve(q0) for q0 in (2.0, 1.5)]
    with ThreadPoolExecutor(2) as pool:
        threaded = list(pool.map(solve, (2.0, 1.5)))
    for a, b in zip(serial, threaded, strict=True):
        assert a.meta["mixture"]["splits"] > 0
        assert np.array_equal(a.cov, b.cov) and np.array_equal(a.mean, b.mean)


def test_functions_above_the_size_bounds_follow_the_solver(monkeypatch):
    """A components' right-hand side above COMPONENTS_COMPILED_MAX_INSTRUCTIONS, a probe's
    function above PROBES_COMPILED_MAX_INSTRUCTIONS, is not compiled unless
    Cvodes(compiled=True) asks (the two-body problem's components, 36251 instructions, take
    minutes; its Jacobian chunk in equinoctial elements, 1489800, is a 34 MB C file): the bounds
    lowered below Duffing's sizes (73 and 1029 instructions) show the rule."""
    from casmom.mixture import compiled as policy
    from casmom.mixture import nonlinearity
    from casmom.moments import make_system

    system = make_system(duffing(), casmom.Mixture(max_components=16))
    monkeypatch.setattr(policy, "COMPONENTS_COMPILED_MAX_INSTRUCTIONS", 10)
    monkeypatch.setattr(policy, "PROBES_COMPILED_MAX_INSTRUCTIONS", 10)
    assert not policy.components_solver(system, casmom.Cvodes()).compiled
    asked = casmom.Cvodes(compiled=True)
    assert policy.components_solver(system, asked) is asked
    assert nonlinearity.LinearProbe(system, casmom.Cvodes()).chunk.is_a("SXFunction")  # not compiled
    assert not nonlinearity.FlowProbe(system, casmom.Cvodes()).solver.compiled


def test_refinement_is_twice_the_budget_and_gives_the_error_estimate():
    """Mixture.refinement doubles the one knob; propagate's refinement leg is |refined - mixture|,
    checked against a second, separate solve of the refinement (the default estimate also takes
    the sampled leg's bound, entrywise the larger: tested in test_error_estimate.py)."""
    assert casmom.Mixture().refinement(None) == casmom.Mixture(max_components=512)
    assert casmom.Mixture(max_components=5, rule="sr3").refinement(None) == casmom.Mixture(max_components=10,
                                                                                           rule="sr3")
    sde = duffing()
    t = np.linspace(0, 2, 5)
    kw = dict(mean0=[2.0, 0.0], cov0=0.1 * np.eye(2))
    sol = casmom.propagate(sde, t, closure=casmom.Mixture(max_components=8), error_threshold=10.0,
                           error_estimate="refinement", **kw)
    ref = casmom.propagate(sde, t, closure=casmom.Mixture(max_components=16), error_estimate=False, **kw)
    assert sol.error.estimator == "refinement" and sol.error.refinement == "mixture:max_components=16"
    assert np.allclose(sol.error.cov, np.abs(ref.cov - sol.cov), rtol=1e-6, atol=1e-12)
    assert sol.error.worst_relative_variance > 0


def test_budget_that_does_not_fit_is_refused_before_any_work():
    """A cap of 10^8 components: MemoryBudgetError (a ValueError) naming the budget and the
    fix, in well under a second (the check runs before the first integrator is built)."""
    t0 = time.perf_counter()
    with pytest.raises(MemoryBudgetError, match=r"max_components"):
        casmom.propagate(duffing(), np.linspace(0, 1, 11), mean0=[2.0, 0.0], cov0=0.1 * np.eye(2),
                         closure=casmom.Mixture(max_components=10**8))
    assert time.perf_counter() - t0 < 5.0  # not minutes: refused before any integration


def test_a_run_of_hours_says_so_early():
    """Duffing from N((2, 0), 10^6 I): the spread reaches |x1| ~ 3000, where the drift's rate is
    ~10^4, and the tests come some 10^-7 time units apart (a run of millions of tests). The
    mixture warns after its first 100 tests instead of running silently for hours (the warning
    made an error here, to stop the run)."""
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        with pytest.raises(RuntimeWarning, match="at this pace the run takes about .* tests, hours"):
            casmom.propagate(duffing(), np.linspace(0, 5, 3), mean0=[2.0, 0.0], cov0=1e6 * np.eye(2),
                             closure=casmom.Mixture(max_components=16), error_estimate=False)


def test_probe_failure_is_a_status_not_a_runtime_error():
    """A CVODES failure inside the mixture's own probes (here: 3 internal steps allowed, the
    flow probe runs first, at t0) returns status='integrator_failed' with raise_on_failure=False
    and raises IntegrationError otherwise, both naming the probe."""
    kw = dict(mean0=[2.0, 0.0], cov0=0.1 * np.eye(2), closure="mixture", solver=casmom.Cvodes(max_num_steps=3))
    with pytest.warns(RuntimeWarning, match="probe"):
        sol = casmom.propagate(duffing(), np.linspace(0, 1, 3), raise_on_failure=False, **kw)
    assert sol.status == "integrator_failed" and "probe" in sol.message and len(sol.t) == 1
    with pytest.raises(casmom.IntegrationError, match="probe"):
        casmom.propagate(duffing(), np.linspace(0, 1, 3), **kw)


def test_entropy_test_blind_to_constant_divergence_but_not_van_der_pol():
    """The documented limitation: tr(df/dx) = -c is constant for Duffing, so the closed and
    linearized entropy rates agree (Stein's lemma: closed rate = tr E[A] + 1/2 tr(P^-1 D));
    Van der Pol's tr A = mu (1 - x1^2) gives the mismatch mu * P11 exactly."""
    P = np.array([[0.3, 0.05], [0.05, 0.2]])
    for sde, expected in ((duffing(), 0.0), (vanderpol(mu=0.5), 0.5 * 0.3)):
        system = casmom.make_system(sde, "mixture")
        M = casmom.initial_moments(system, [1.5, 0.2], P)[:, None]
        nu = EntropyProbe(system).index(0.0, M, np.zeros(0), 1.0)
        assert abs(nu[0] - expected) < 1e-10


# -- results and serialization ----------------------------------------------------------------
def test_json_and_npz_round_trip(tmp_path):
    sde = duffing()
    t = np.linspace(0, 2, 6)
    sol = casmom.propagate(
        sde, t, mean0=[2.0, 0.0], cov0=0.1 * np.eye(2), closure="mixture:max_components=7"
    )
    c = sol.components
    assert c.mean.shape[:2] == (c.weight.size, t.size) and c.weight.size > 1
    assert np.isnan(c.mean[:, -1, 0]).any()  # split parents are gone at the end
    back = Solution.from_json(sol.to_json())
    assert np.array_equal(back.components.mean, c.mean, equal_nan=True)
    assert np.array_equal(back.components.cov, c.cov, equal_nan=True)
    assert np.array_equal(back.components.parent, c.parent) and np.allclose(back.components.split_times, c.split_times)
    assert np.allclose(back.cov, sol.cov)
    assert json.loads(sol.to_json())["meta"]["closure"]["name"] == "mixture"
    sol.to_npz(tmp_path / "s.npz")
    z = np.load(tmp_path / "s.npz")
    assert np.array_equal(z["components:mean"], c.mean, equal_nan=True)
    np.testing.assert_array_equal(back.components.count, c.count)
    np.testing.assert_array_equal(Solution.from_npz(tmp_path / "s.npz").components.count, c.count)
    bad = json.loads(sol.to_json())
    bad["components"]["live"][1] = -1
    with pytest.raises(ValueError, match="components.live"):
        Solution.from_json(json.dumps(bad))
    # the mixture's moments are the law of total covariance over the live components
    k = -1
    alive = c.alive[:, k]
    w = c.weight[alive]
    mean = w @ c.mean[alive, k]
    assert np.allclose(sol.mean[k], mean)


# -- options and errors --------------------------------------------------------------------
def test_resolve_closure_by_name():
    m = resolve_closure("mixture:rule=sr3")
    assert isinstance(m, casmom.Mixture) and m.rule == "sr3"
    assert resolve_closure("mixture") == casmom.Mixture()
    assert resolve_closure(casmom.Mixture(max_components=12).spec) == casmom.Mixture(max_components=12)


def test_settings_derive_from_the_budget():
    """One knob: the threshold falls as N^-1/2 (0.01 at the default 256); nothing else moves."""
    a, b = casmom.Mixture().settings(2), casmom.Mixture(max_components=1024).settings(2)
    assert a.max_components == 256 and np.isclose(a.threshold, 0.01)
    assert np.isclose(b.threshold, a.threshold / 2)
    same = {f.name for f in dataclasses.fields(a)} - {"max_components", "threshold"}
    assert all(getattr(a, f) == getattr(b, f) for f in same)


@pytest.mark.parametrize(
    "kwargs, words",
    [
        (dict(max_components=0), "max_components"),
        (dict(max_components=2.5), "max_components"),
        (dict(max_components=True), "max_components"),
        (dict(max_components=float("nan")), "max_components"),
        (dict(rule="nosuchrule"), "rule"),
        (dict(test="kl"), "test"),
    ],
)
def test_bad_options_name_the_argument(kwargs, words):
    with pytest.raises((ValueError, TypeError), match=words):
        casmom.Mixture(**kwargs)


def test_bad_spec_and_bad_initial_mixture():
    with pytest.raises(ValueError, match="max_components"):
        resolve_closure("mixture:max_components=0")
    with pytest.raises(ValueError, match="key=value"):
        resolve_closure("mixture:foo=1")
    with pytest.raises(ValueError, match="sum to 1"):
        GaussianMixture([0.5, 0.6], np.zeros((2, 2)), np.stack([np.eye(2)] * 2))
    with pytest.raises(ValueError, match="covs"):
        GaussianMixture([1.0], np.zeros((1, 2)), -np.eye(2)[None])
    init = GaussianMixture([1.0], np.zeros((1, 2)), np.eye(2)[None])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with pytest.raises(ValueError, match="closure='mixture'"):
            casmom.propagate(ornstein_uhlenbeck(2), [0, 1], mean0=init, cov0=None)
        with pytest.raises(ValueError, match="cov0=None"):
            casmom.propagate(ornstein_uhlenbeck(2), [0, 1], mean0=init, cov0=np.eye(2), closure="mixture")


# a closure this test expects to be inadequate: its warning is expected


@pytest.mark.filterwarnings("ignore:the estimated error of the:casmom.ClosureErrorWarning")
def test_plot_mixture_density(tmp_path):
    import matplotlib.pyplot as plt

    from casmom.plot import plot_mixture_density

    sde = duffing()
    t = np.linspace(0, 2, 5)
    sol = casmom.propagate(sde, t, mean0=[2.0, 0.0], cov0=0.1 * np.eye(2), closure="mixture:max_components=7")
    mc = casmom.monte_carlo(sde, t, mean0=[2.0, 0.0], cov0=0.1 * np.eye(2), samples=500, seed=1, keep_paths=True)
    fig, ax = plt.subplots()
    arts = plot_mixture_density(sol, 0, 1, 2.0, ax=ax, mc=mc)
    assert len(arts) == 3
    fig.savefig(tmp_path / "d.png")
    plt.close(fig)
    g = casmom.propagate(sde, t, mean0=[2.0, 0.0], cov0=0.1 * np.eye(2))
    with pytest.raises(ValueError, match="mixture solution"):
        plot_mixture_density(g, 0, 1, 2.0)


def test_sweep_refuses_a_mixture_instead_of_answering_gaussian():
    with pytest.raises(ValueError, match="needs a closure whose solve is one CVODES integration"):
        casmom.sweep(ornstein_uhlenbeck(2), t=[0, 1], mean0=[1, 1], cov0=0.1, closure="mixture")


def test_long_component_history_is_thinned_not_the_moments(monkeypatch):
    """Merges recycle the budget, so the components alive at some output time are far more than
    the cap and the dense history (k, nt, n, n) grows with both (the rigid body at 10x Q over
    1001 outputs: 2 GB). Beyond COMPONENT_HISTORY_BYTES the components are kept at every 2^j-th
    output time and the last; the mixture's moments do not change (they are summed at every
    output time from the live components), the meta says where they were kept, and the density
    plot uses the nearest kept time."""
    import casmom.mixture.history as mp

    sde = duffing()
    t = np.linspace(0, 2, 101)
    kw = dict(mean0=[2.0, 0.0], cov0=0.1 * np.eye(2), closure=casmom.Mixture(max_components=32),
              error_estimate=False)
    full = casmom.propagate(sde, t, **kw)
    monkeypatch.setattr(mp, "COMPONENT_HISTORY_BYTES", full.components.mean.nbytes // 4)
    thin = casmom.propagate(sde, t, **kw)
    assert np.array_equal(thin.cov, full.cov) and np.array_equal(thin.mean, full.mean)
    assert full.meta["mixture"]["components_kept_at"] == "every output time"
    assert "th output time and the last" in thin.meta["mixture"]["components_kept_at"]
    kept = thin.components.alive.any(axis=0)
    assert kept[-1] and kept[0] and not kept.all()
    a, b = thin.components, full.components
    assert np.allclose(np.sort(a.mean[a.alive[:, -1], -1, 0]), np.sort(b.mean[b.alive[:, -1], -1, 0]))
    assert a.mean.nbytes < b.mean.nbytes
    # the count is the true one at every output time, kept or not (it once read 0 where the
    # components' moments were dropped: the rigid body at 10x Q "had 0 components" at t = 25)
    np.testing.assert_array_equal(a.count, b.count)
    np.testing.assert_array_equal(b.count, b.alive.sum(axis=0))
    assert (a.count[~kept] > 0).all()
