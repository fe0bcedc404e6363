"""Gaussian-mixture propagation (closure='mixture'): split library, exactness on linear SDEs,
adaptive splitting against Monte Carlo, serialization, option errors."""

import json
import warnings

import casadi as ca
import numpy as np
import pytest
from exact import linear_moments

import casmom
from casmom.closures import resolve_closure
from casmom.mixture import SPLITS, GaussianMixture, split_gaussian
from casmom.mixture.nonlinearity import EntropyProbe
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
    """sum a = 1, sum a m = 0, sum a (m^2 + s^2) = 1: the conditions that define the library."""
    s = SPLITS[pieces]
    assert s.weights.size == pieces and np.all(s.weights > 0)
    assert abs(s.weights.sum() - 1) < 1e-14
    assert abs(s.weights @ s.means) < 1e-14
    assert abs(s.weights @ (s.means**2 + s.spread**2) - 1) < 1e-13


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


# -- exactness on a linear SDE --------------------------------------------------------------
def test_linear_sde_mixture_is_exact_for_any_splits():
    """OU: every component's moments are exact, so the mixture's are the exact moments of its
    initial mean and covariance whatever the splits (threshold 1e-300 forces them).  Expected
    values: tests/exact.py (matrix exponential and Lyapunov equation)."""
    sde = ornstein_uhlenbeck(2, A=A_OU)
    t = np.linspace(0, 3, 16)
    m0, S0 = np.array([1.0, 0.5]), np.array([[0.5, 0.1], [0.1, 0.3]])
    sol = casmom.propagate(sde, t, mean0=m0, cov0=S0, closure=casmom.Mixture(threshold=1e-300, max_components=9))
    assert sol.components.count.max() > 3  # splits did happen
    mean, cov = linear_moments(A_OU, np.eye(2), np.eye(2), m0, S0, t)
    assert np.allclose(sol.mean, mean, atol=1e-7) and np.allclose(sol.cov, cov, atol=1e-7)


def test_merging_preserves_moments_on_linear_sde():
    """Merges are moment-preserving (law of total covariance), so on OU the mixture stays
    exact while components are split and merged again (merge=5: almost any pair merges)."""
    sde = ornstein_uhlenbeck(2, A=A_OU)
    t = np.linspace(0, 3, 16)
    m0, S0 = np.array([1.0, 0.5]), np.array([[0.5, 0.1], [0.1, 0.3]])
    sol = casmom.propagate(
        sde, t, mean0=m0, cov0=S0, closure=casmom.Mixture(threshold=1e-300, max_components=9, merge=5.0)
    )
    assert (sol.components.parent == -2).any()  # merges did happen
    mean, cov = linear_moments(A_OU, np.eye(2), np.eye(2), m0, S0, t)
    assert np.allclose(sol.mean, mean, atol=1e-7) and np.allclose(sol.cov, cov, atol=1e-7)


def test_user_mixture_initial_state_on_linear_sde():
    """A non-Gaussian initial state (two components): exact moments from the mixture's mean and
    covariance (law of total covariance), tests/exact.py; components keep their weights."""
    sde = ornstein_uhlenbeck(2, A=A_OU)
    t = np.linspace(0, 2, 11)
    init = GaussianMixture([0.3, 0.7], [[1.0, 0.0], [-0.5, 1.0]], [0.1 * np.eye(2), np.diag([0.2, 0.05])])
    sol = casmom.propagate(sde, t, mean0=init, cov0=None, closure="mixture")
    m0, S0 = init.moments()
    mean, cov = linear_moments(A_OU, np.eye(2), np.eye(2), m0, S0, t)
    assert np.allclose(sol.mean, mean, atol=1e-7) and np.allclose(sol.cov, cov, atol=1e-7)
    assert np.allclose(sol.components.weight[:2], [0.3, 0.7])
    # each component is the exact Gaussian from its own initial state
    cm, cc = linear_moments(A_OU, np.eye(2), np.eye(2), init.means[1], init.covs[1], t)
    assert np.allclose(sol.components.mean[1], cm, atol=1e-7)


def test_initial_split_preserves_moments_and_invariants():
    """Splitting N(mean0, cov0) at t0 changes neither the mean, the covariance nor E[U], Var U
    (the pieces' invariant moments are shifted to the parent's): compared with the Gaussian
    initial moments, exact for the rigid body's quadratic invariants."""
    sde = rigid_body()
    t = np.linspace(0, 0.2, 3)
    cov0 = np.diag([4e-4, 1e-4, 2e-4])
    g = casmom.propagate(sde, t, mean0=PAPER_CASE["mean0"], cov0=cov0)
    m = casmom.propagate(
        sde,
        t,
        mean0=PAPER_CASE["mean0"],
        cov0=cov0,
        closure=casmom.Mixture(threshold=1e-300, max_components=9, initial_splits=2),
    )
    assert m.components.count[0] == 9
    assert np.allclose(m.mean[0], g.mean[0], rtol=1e-12) and np.allclose(m.cov[0], g.cov[0], rtol=1e-10, atol=1e-18)
    for u in ("K", "H2"):
        assert np.isclose(m.invariants[u].mean[0], g.invariants[u].mean[0], rtol=1e-12)
        assert np.isclose(m.invariants[u].var[0], g.invariants[u].var[0], rtol=1e-9)


# -- adaptive splitting on a nonlinear case -----------------------------------------------------
# a closure this test expects to be inadequate: its warning is expected
@pytest.mark.filterwarnings("ignore:the estimated error of the:casmom.ClosureErrorWarning")
def test_duffing_mixture_splits_and_beats_gaussian_against_monte_carlo():
    """Hardening Duffing at large amplitude: the Gaussian closure's x1 variance is far from an
    independent Monte Carlo (6000 paths; > 6 standard errors), the mixture splits and lands
    within 4 standard errors (plus 2 % for the closure and the Monte Carlo step)."""
    sde = duffing()
    t = np.linspace(0, 4, 21)
    mean0, cov0 = [2.0, 0.0], 0.1 * np.eye(2)
    g = casmom.propagate(sde, t, mean0=mean0, cov0=cov0)
    m = casmom.propagate(sde, t, mean0=mean0, cov0=cov0, closure=casmom.Mixture(max_components=40, threshold=0.05))
    mc = casmom.monte_carlo(sde, t, mean0=mean0, cov0=cov0, samples=6000, seed=11, dt=0.01)
    assert m.meta["mixture"]["splits"] >= 1 and m.components.count[-1] > 1
    k = -1
    v_mc, se = np.diag(mc.cov[k]), np.diag(mc.cov_se[k])
    assert abs(g.cov[k][0, 0] - v_mc[0]) > 6 * se[0]
    assert np.all(np.abs(np.diag(m.cov[k]) - v_mc) < 4 * se + 0.02 * v_mc)
    assert np.all(np.abs(m.mean[k] - mc.mean[k]) < 4 * mc.mean_se[k] + 0.02 * np.sqrt(v_mc))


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
        sde, t, mean0=[2.0, 0.0], cov0=0.1 * np.eye(2), closure="mixture:max_components=7,threshold=0.01"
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
    # the mixture's moments are the law of total covariance over the live components
    k = -1
    alive = c.alive[:, k]
    w = c.weight[alive]
    mean = w @ c.mean[alive, k]
    assert np.allclose(sol.mean[k], mean)


# -- options and errors --------------------------------------------------------------------
def test_resolve_closure_by_name():
    m = resolve_closure("mixture:max_components=12,threshold=0.1,rule=sr3,split=5")
    assert isinstance(m, casmom.Mixture)
    assert (m.max_components, m.threshold, m.rule, m.split) == (12, 0.1, "sr3", 5)
    assert resolve_closure("mixture") == casmom.Mixture()


@pytest.mark.parametrize(
    "kwargs, words",
    [
        (dict(split=4), "split"),
        (dict(threshold=-1.0), "threshold"),
        (dict(max_components=0), "max_components"),
        (dict(rule="nosuchrule"), "rule"),
        (dict(test="kl"), "test"),
        (dict(direction="random"), "direction"),
        (dict(merge=0.0), "merge"),
    ],
)
def test_bad_options_name_the_argument(kwargs, words):
    with pytest.raises((ValueError, TypeError), match=words):
        casmom.Mixture(**kwargs)


def test_bad_spec_and_bad_initial_mixture():
    with pytest.raises(ValueError, match="max_components"):
        resolve_closure("mixture:max_components=x")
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
