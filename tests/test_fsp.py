"""The finite state projection against closed forms and against the SSA.

Provenance of the expected values:
* Birth-death (0 -> X at k, X -> 0 at g x) from X(0) = 0: the master equation's solution is
  Poisson with mean lambda(t) = k/g (1 - e^{-g t}) (every probability, every moment).
* A linear network (0 -> A, A -> B, B -> 0, A -> 0; all propensities affine): the mean and the
  covariance solve the linear ODEs mu' = b + M mu, Sigma' = M Sigma + Sigma M^T + S diag(a(mu)) S^T,
  written here by hand and solved with scipy.linalg.expm of the augmented linear system
  (no casmom code involved).
* The dimerization network of docs/reactions.md: an independent exact sample (the SSA), with
  z-score bounds.
* Munsky & Khammash's theorem: the truncated solution is entry-wise below the true one and
  their 1-norm distance is at most the lost mass.
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg
from scipy.stats import poisson

from casmom.checks import MemoryBudgetError
from casmom.reactions import Reaction, ReactionNetwork

DIMER = ReactionNetwork.from_text("2 A -> B, k1\nB -> 2 A, k2\n0 -> A, k3\nA -> 0, k4",
                                  params={"k1": 0.05, "k2": 0.2, "k3": 4.0, "k4": 0.1}, name="dimerization")


def _birth_death(k=10.0, g=1.0):
    return ReactionNetwork.from_text("0 -> X, k\nX -> 0, g", params={"k": k, "g": g}, name="birth-death")


@pytest.mark.parametrize("t", [np.linspace(0.0, 4.0, 9), np.array([0.0, 0.1, 0.5, 2.0, 4.0])])
def test_birth_death_is_poisson(t):
    """Evenly spaced outputs (one expm_multiply over the interval) and uneven ones (one call per
    interval) both reproduce the Poisson law; the automatic box stops once the lost mass is
    below tol, so the distribution's 1-norm error is below tol plus the expm_multiply error."""
    res = _birth_death().fsp(t, x0=[0], tol=1e-9)
    lam = 10.0 * (1 - np.exp(-t))
    assert res.lost_mass[-1] <= 1e-9 and res.meta["automatic_bounds"]
    assert np.all(np.diff(res.lost_mass) >= -1e-18)  # mass only leaves
    m = res.marginal("X")
    for k in range(len(t)):
        exact = poisson.pmf(np.arange(m.shape[1]), lam[k]) if lam[k] > 0 else np.eye(m.shape[1])[0]
        assert np.abs(m[k] - exact).sum() <= res.lost_mass[k] + 1e-12, k
    np.testing.assert_allclose(res.mean[:, 0], lam, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(res.cov[:, 0, 0], lam, rtol=1e-8, atol=1e-12)
    # any order, straight from the distribution: E[X^3] = lambda^3 + 3 lambda^2 + lambda
    np.testing.assert_allclose(res.raw_moment({"X": 3}), lam**3 + 3 * lam**2 + lam, rtol=1e-8, atol=1e-12)
    assert res.std.shape == (len(t), 1) and res.states == res.bounds[0] + 1


def test_a_small_box_is_a_lower_bound_and_its_lost_mass_bounds_the_error():
    """bounds=[12] for a Poisson(10) at t = 4: mass leaves; the theorem holds entry by entry and
    in the 1-norm, and the result says the box is too small."""
    t = np.linspace(0.0, 4.0, 5)
    with pytest.warns(UserWarning, match=r"lost mass reaches .* above tol = 1e-06: the box \[12\] is too small"):
        res = _birth_death().fsp(t, x0=[0], bounds=[12])
    lam = 10.0 * (1 - np.exp(-t[-1]))
    exact = poisson.pmf(np.arange(13), lam)
    p = res.probabilities[-1]
    assert np.all(p <= exact + 1e-14)
    assert 0.05 < res.lost_mass[-1] and np.abs(exact - p).sum() <= res.lost_mass[-1] + 1e-12
    # all of it left through X's upper face
    np.testing.assert_allclose(res.lost_through["X"], res.lost_mass, rtol=1e-12)
    assert "too small" in res.message and res.bounds == (12,)


def test_linear_network_moments_match_the_linear_moment_ode():
    k1, k2, k3, k4 = 6.0, 0.8, 0.5, 0.3
    net = ReactionNetwork.from_text("0 -> A, k1\nA -> B, k2\nB -> 0, k3\nA -> 0, k4",
                                    params={"k1": k1, "k2": k2, "k3": k3, "k4": k4})
    t = np.linspace(0.0, 6.0, 7)
    x0 = np.array([3.0, 1.0])
    res = net.fsp(t, x0=x0, tol=1e-10)
    # y = [1, mu_A, mu_B, vec(Sigma)]: y' = L y, every term linear in (1, mu, Sigma)
    S = np.array([[1, -1, 0, -1], [0, 1, -1, 0]], dtype=float)
    M = np.array([[-(k2 + k4), 0.0], [k2, -k3]])
    b = np.array([k1, 0.0])
    a_of_mu = np.array([[k1, 0, 0], [0, k2, 0], [0, 0, k3], [0, k4, 0]])  # a(mu) = a_of_mu @ [1, mu_A, mu_B]
    L = np.zeros((7, 7))
    L[1:3, 0], L[1:3, 1:3] = b, M
    for i in range(2):
        for j in range(2):
            row = 3 + 2 * i + j
            for k in range(2):
                L[row, 3 + 2 * k + j] += M[i, k]  # (M Sigma)_ij
                L[row, 3 + 2 * i + k] += M[j, k]  # (Sigma M^T)_ij
            L[row, 0:3] += (S[i] * S[j]) @ a_of_mu  # (S diag(a(mu)) S^T)_ij
    y0 = np.concatenate([[1.0], x0, np.zeros(4)])
    ys = np.array([scipy.linalg.expm(L * tk) @ y0 for tk in t])
    np.testing.assert_allclose(res.mean, ys[:, 1:3], rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(res.cov, ys[:, 3:].reshape(-1, 2, 2), rtol=1e-7, atol=1e-9)


def test_dimerization_agrees_with_the_ssa():
    t = np.array([0.0, 1.0, 3.0, 10.0])
    res = DIMER.fsp(t, x0=[5, 5])
    ssa = DIMER.ssa(t, x0=[5, 5], samples=4000, seed=17)
    z_mean = (ssa.mean[1:] - res.mean[1:]) / ssa.mean_se[1:]
    z_var = (np.diagonal(ssa.cov[1:], axis1=1, axis2=2) - np.diagonal(res.cov[1:], axis1=1, axis2=2)) / \
        np.diagonal(ssa.cov_se[1:], axis1=1, axis2=2)
    # 12 comparisons with an exact reference: P(max |z| > 4.5) < 1e-4
    assert np.abs(z_mean).max() < 4.5 and np.abs(z_var).max() < 4.5, (z_mean, z_var)
    assert res.lost_mass[-1] <= 1e-6 and len(res.meta["attempts"]) >= 1
    # the marginals are distributions on the box whose means are the FSP's means
    for i, name in enumerate(DIMER.species):
        m = res.marginal(name)
        np.testing.assert_allclose(m.sum(axis=1), 1 - res.lost_mass, rtol=1e-12)
        np.testing.assert_allclose(m @ np.arange(m.shape[1]) / m.sum(axis=1), res.mean[:, i], rtol=1e-12)


def test_fsp_refuses_bad_input_and_a_box_over_the_memory_budget():
    bd = _birth_death()
    t = [0.0, 1.0]
    with pytest.raises(ValueError, match=r"bounds must be 1 integers b_i >= x0_i .*got \[3\] for x0 = \[5\]"):
        bd.fsp(t, x0=[5], bounds=[3])
    with pytest.raises(ValueError, match=r"bounds must be 1 integers"):
        bd.fsp(t, x0=[5], bounds=[10.5])
    for tol in (0, -1e-6, 0.5, float("nan"), "1e-6"):
        with pytest.raises(ValueError, match=r"tol \(the lost mass allowed\) must be a number in \(0, 0.1\]"):
            bd.fsp(t, x0=[0], tol=tol)
    with pytest.raises(ValueError, match=r"x0 must be 1 non-negative integers"):
        bd.fsp(t, x0=[0.5])
    with pytest.raises(ValueError, match=r"parameter 'k' must be >= 0"):
        bd.fsp(t, x0=[0], params={"k": -1.0})
    with pytest.raises(MemoryBudgetError, match=r"fsp needs about .*generator of the 676 states of the box \[25, 25\]"):
        DIMER.fsp(t, x0=[5, 5], memory_limit=1e5)
    # the automatic box grows into the budget: the message gives the box it needed
    with pytest.raises(MemoryBudgetError, match=r"1,521 states of the box \[38, 38\].*needs a larger box than the "
                                                r"budget allows"):
        DIMER.fsp([0.0, 10.0], x0=[5, 5], memory_limit=3e5)
    # where the dense method would not fit, 'auto' integrates sparse; 'dense' itself is refused
    assert DIMER.fsp(t, x0=[5, 5], memory_limit=1e6).meta["attempts"][0]["method"] == "expm_multiply"
    with pytest.raises(MemoryBudgetError, match=r"dense generator .* or method='expm_multiply'"):
        DIMER.fsp(t, x0=[5, 5], method="dense", memory_limit=1e6)
    with pytest.raises(ValueError, match=r"method must be one of \['auto', 'dense', 'expm_multiply', 'bdf'\]"):
        DIMER.fsp(t, x0=[5, 5], method="krylov")
    with pytest.raises(MemoryBudgetError, match=r"1,002,001 states of the box \[1000, 1000\].*pass smaller bounds="):
        DIMER.fsp(t, x0=[5, 5], bounds=[1000, 1000], memory_limit=1e8)
    # a propensity that fires where the reaction would make a count negative, and one negative in the box
    sink = ReactionNetwork(["A"], [Reaction({}, {"A": 1}, 2.0),
                                   Reaction({"A": 1}, {}, None, propensity=lambda s, p: 1.0 + 0.1 * s["A"],
                                            name="leaky decay")])
    with pytest.raises(ValueError, match=r"reaction 'leaky decay' fires at the state \{'A': 0\} .* negative"):
        sink.fsp(t, x0=[0])
    signed = ReactionNetwork(["A"], [Reaction({}, {"A": 1}, None, propensity=lambda s, p: 10 - s["A"], name="fill"),
                                     Reaction({"A": 1}, {}, 1.0)])
    with pytest.raises(ValueError, match=r"reaction 'fill': its propensity is -1.0 at a state of the FSP box"):
        signed.fsp(t, x0=[0])
    assert signed.fsp(t, x0=[0], bounds=[10]).lost_mass[-1] == 0.0  # the box the propensity allows loses nothing


def test_the_three_integrators_agree():
    """dense expm, expm_multiply (both exact to rounding) and BDF (rtol 1e-10) on one box, on an
    even and an uneven grid."""
    for t in (np.linspace(0.0, 1.0, 3), np.array([0.0, 0.2, 1.0])):
        res = {m: DIMER.fsp(t, x0=[5, 5], bounds=[15, 15], tol=0.1, method=m)
               for m in ("dense", "expm_multiply", "bdf")}
        assert res["dense"].meta["method"] == "finite state projection (dense)"
        d = np.abs(res["dense"].probabilities - res["expm_multiply"].probabilities).sum(axis=1).max()
        b = np.abs(res["dense"].probabilities - res["bdf"].probabilities).sum(axis=1).max()
        assert d < 1e-12 and b < 1e-7, (d, b)
        np.testing.assert_allclose(res["dense"].lost_mass, res["expm_multiply"].lost_mass, rtol=1e-8, atol=1e-15)
