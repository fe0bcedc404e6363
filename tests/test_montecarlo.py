"""Tests of casmom.montecarlo: exact references, weak orders, reproducibility, errors.

Provenance of every expected number is stated where it is used: closed forms
(scipy.linalg.expm / Van Loan for linear SDEs, hand-derived scalar integrals), the
exact moments of one scheme step computed by Gauss-Hermite quadrature (exact for the
polynomial dependence of a linear SDE's step on the normal draws), or an independent
numpy computation on the kept paths.
"""

from __future__ import annotations

import json
import warnings

import casadi as ca
import numpy as np
import pytest
from numpy.polynomial.hermite_e import hermegauss
from scipy.linalg import expm

import casmom
from casmom import SDE, Param
from casmom.models import MODELS, ornstein_uhlenbeck, rigid_body
from casmom.montecarlo import MonteCarloResult, automatic_steps, monte_carlo
from casmom.montecarlo.ckernel import compiler
from casmom.montecarlo.engines import CEngine, NumpyEngine, block_sequence
from casmom.montecarlo.lower import UnsupportedOperation, lower
from casmom.montecarlo.rng import Xoshiro256pp, reference_bits, reference_normals, xoshiro_words

needs_cc = pytest.mark.skipif(compiler() is None, reason="no C compiler: the C backend is not built")
BACKENDS = ["numpy", pytest.param("c", marks=needs_cc)]

# A non-symmetric, non-normal 2-D OU process with correlated noise: dx = A x dt + B dB.
A = np.array([[-1.0, 2.0], [-2.0, -1.5]])
B = np.array([[1.0, 0.0], [0.5, 0.3]])
Q = np.array([[1.0, 0.3], [0.3, 0.5]])
M0 = np.array([1.0, -0.5])
S0 = np.array([[0.2, 0.05], [0.05, 0.1]])


def ou():
    return ornstein_uhlenbeck(2, A, B, Q)


def ou_exact(t):
    """Exact OU mean and covariance: e^{At} m0 and e^{At} S0 e^{A^T t} + int_0^t e^{As} D e^{A^T s} ds,
    the integral by Van Loan's block exponential."""
    n, D = 2, B @ Q @ B.T
    Mb = np.zeros((2 * n, 2 * n))
    Mb[:n, :n], Mb[:n, n:], Mb[n:, n:] = -A, D, A.T
    E = expm(Mb * t)
    F = E[n:, n:].T
    eA = expm(A * t)
    return eA @ M0, eA @ S0 @ eA.T + F @ E[:n, n:]


# Linear SDE with two non-commuting multiplicative noises: dx = A2 x dt + B1 x dW1 + B2 x dW2.
A2 = np.array([[-0.5, 1.0], [-1.0, -0.3]])
B1 = np.array([[0.3, 0.1], [0.0, 0.2]])
B2 = np.array([[0.0, -0.25], [0.2, 0.1]])


def multiplicative():
    x = ca.SX.sym("x", 2)
    g = ca.horzcat(ca.mtimes(ca.DM(B1), x), ca.mtimes(ca.DM(B2), x))
    return SDE(state=x, drift=ca.mtimes(ca.DM(A2), x), diffusion=g, name="linear-multiplicative")


def multiplicative_exact(t, m0, P0):
    """E[x] = e^{A2 t} m0; E[x x^T] solves P' = A2 P + P A2^T + sum_j Bj P Bj^T, i.e.
    vec P(t) = expm((I (x) A2 + A2 (x) I + sum_j Bj (x) Bj) t) vec P0 (column-major vec)."""
    I = np.eye(2)
    G = np.kron(I, A2) + np.kron(A2, I) + np.kron(B1, B1) + np.kron(B2, B2)
    P = (expm(G * t) @ P0.ravel(order="F")).reshape(2, 2, order="F")
    return expm(A2 * t) @ m0, P


def scheme_moments(sde, scheme, h, nsteps, m0, P0):
    """Exact mean and second moment of ``nsteps`` steps of the compiled scheme.

    For a linear SDE one step is ``x' = c(xi) + M(xi) x`` with ``c``, ``M`` polynomials of
    degree <= 2 in the normal draws and constant in the two-point signs, so
    ``E[x'] = E[c + M m]`` and ``E[x' x'^T] = E[(c + M x)(c + M x)^T]`` are integrated
    exactly by 5-point Gauss-Hermite (exact to degree 9) times the two sign values.
    """
    kern = NumpyEngine(sde, scheme, sde.resolve_params(None), 2**20)
    n, m = sde.n, sde.m
    z, w = hermegauss(5)
    w = w / w.sum()
    axes = [z] * m + [np.array([-1.0, 1.0])] * (kern.draws - m)
    wts = [w] * m + [np.array([0.5, 0.5])] * (kern.draws - m)
    xi = np.stack([g.ravel() for g in np.meshgrid(*axes, indexing="ij")])
    wq = np.prod(np.stack([g.ravel() for g in np.meshgrid(*wts, indexing="ij")]), axis=0)
    nq = xi.shape[1]

    def step(x0):
        out = np.empty((n, nq))
        kern.step(out, (0.0,), (h,), np.repeat(np.asarray(x0, float)[:, None], nq, axis=1), xi)
        return out

    c = step(np.zeros(n))  # (n, nq)
    Mq = np.stack([step(np.eye(n)[i]) - c for i in range(n)], axis=1)  # (n, n, nq)
    mean, P = m0.copy(), P0.copy()
    for _ in range(nsteps):
        Mm = np.einsum("ijq,j->iq", Mq, mean)
        MPM = np.einsum("ijq,jk,lkq->ilq", Mq, P, Mq)
        cross = np.einsum("iq,jq->ijq", Mm, c)
        P = np.einsum("q,ijq->ij", wq, MPM + cross + cross.transpose(1, 0, 2) + np.einsum("iq,jq->ijq", c, c))
        mean = (c + Mm) @ wq
    return mean, P


# -- exact references ---------------------------------------------------------
@pytest.mark.parametrize("backend", BACKENDS)
def test_ou_heun_and_platen_match_closed_form(backend):
    t = np.linspace(0.0, 2.0, 5)
    for scheme in ("heun", "platen"):
        mc = monte_carlo(ou(), t, mean0=M0, cov0=S0, samples=20_000, seed=11, dt=0.01, scheme=scheme,
                         backend=backend)
        assert mc.status == "success" and mc.meta["scheme"] == scheme and mc.meta["backend"] == backend
        for k, tk in enumerate(t):
            mu, S = ou_exact(tk)  # closed form (expm / Van Loan)
            # weak-order-2 bias at dt = 0.01 is ~1e-4 relative, far below the ~1e-2 sampling error
            assert np.abs((mc.mean[k] - mu) / mc.mean_se[k]).max() < 4.5, (scheme, k)
            assert np.abs((mc.cov[k] - S) / mc.cov_se[k]).max() < 4.5, (scheme, k)


def test_ou_euler_maruyama_matches_its_discrete_moments():
    # EM on a linear SDE: m' = (I + hA) m, S' = (I + hA) S (I + hA)^T + h B Q B^T exactly
    # (written out here by hand, independent of the sampler).
    h, nsteps = 0.05, 20
    t = np.array([0.0, h * nsteps])
    mc = monte_carlo(ou(), t, mean0=M0, cov0=S0, samples=20_000, seed=5, dt=h, scheme="em")
    Mh = np.eye(2) + h * A
    m, S = M0.copy(), S0.copy()
    for _ in range(nsteps):
        m, S = Mh @ m, Mh @ S @ Mh.T + h * B @ Q @ B.T
    assert np.abs((mc.mean[-1] - m) / mc.mean_se[-1]).max() < 4.0
    assert np.abs((mc.cov[-1] - S) / mc.cov_se[-1]).max() < 4.0
    # ... and the EM bias at this step is resolved: the true moments are many SEs away
    _, S_true = ou_exact(t[-1])
    assert np.abs((mc.cov[-1] - S_true) / mc.cov_se[-1]).max() > 6.0


def test_rigid_body_energy_mean_is_exact():
    # E[K](t) = E[K](0) + t/2 sum(Q/J) (d/dt E[K] = E[L K] = 1/2 tr(J^-1 Q), K invariant),
    # E[K](0) = 1/2 sum J (mean0^2 + diag cov0) for the Gaussian initial state.
    case = MODELS["rigid-body"]
    J, Qn = np.array([10.0, 12.0, 14.0]), np.array([0.005, 0.002, 0.003])
    t = np.linspace(0.0, 100.0, 11)
    mc = monte_carlo(rigid_body(), t, mean0=case.mean0, cov0=case.cov0, samples=4096, seed=2, dt=0.1)
    EK = 0.5 * np.sum(J * (case.mean0**2 + np.diag(case.cov0))) + t * 0.5 * np.sum(Qn / J)
    z = (mc.invariants["K"].mean - EK) / mc.invariants["K"].mean_se
    assert np.abs(z).max() <= 4.0


def test_time_dependent_noise_covariance():
    # dx = -x dt + dB, E[dB^2] = (1 + t) dt: Var(T) = e^{-2T} v0 + (1+T)(1-e^{-2T})/2
    # - (1 - e^{-2T}(1+2T))/4 (the integral of e^{-2(T-s)} (1+s) ds done by hand).
    x, tt, q = ca.SX.sym("x"), ca.SX.sym("t"), ca.SX.sym("q")
    sde = SDE(state=x, drift=-x, diffusion=ca.SX(1), noise_cov=q * (1 + tt), time=tt,
              params=(Param("q", q, 1.0),))
    T, v0 = 1.5, 0.3
    mc = monte_carlo(sde, [0.0, T], mean0=[0.0], cov0=v0, samples=20_000, seed=9, dt=0.01)
    assert mc.meta["backend"] == "numpy"  # the C kernel takes a constant Q only
    e = np.exp(-2 * T)
    var = e * v0 + (1 + T) * (1 - e) / 2 - (1 - e * (1 + 2 * T)) / 4
    assert abs(mc.cov[-1, 0, 0] - var) / mc.cov_se[-1, 0, 0] < 4.0


# -- weak orders ------------------------------------------------------------
@pytest.mark.parametrize(
    "problem, scheme, order",
    [("ou", "em", 1), ("ou", "heun", 2), ("ou", "platen", 2), ("mult", "em", 1), ("mult", "platen", 2)],
)
def test_weak_order(problem, scheme, order):
    T = 1.0
    if problem == "ou":
        sde, m0, P0 = ou(), M0, S0 + np.outer(M0, M0)
        mu, S = ou_exact(T)
        P_true = S + np.outer(mu, mu)
    else:
        sde, m0 = multiplicative(), np.array([1.0, 0.5])
        P0 = np.outer(m0, m0) + 0.1 * np.eye(2)
        mu, P_true = multiplicative_exact(T, m0, P0)
    hs, errs = [], []
    for N in (8, 16, 32, 64):
        m_h, P_h = scheme_moments(sde, scheme, T / N, N, m0, P0)
        hs.append(T / N)
        errs.append(np.linalg.norm(P_h - P_true) + np.linalg.norm(m_h - mu))
    slope = np.polyfit(np.log(hs), np.log(errs), 1)[0]
    assert abs(slope - order) < 0.25, (slope, errs)


def test_platen_sampled_matches_exact_multiplicative_moments():
    # End to end (RNG, two-point variables, statistics) against the closed form above.
    m0 = np.array([1.0, 0.5])
    mc = monte_carlo(multiplicative(), [0.0, 1.0], mean0=m0, cov0=0.1, samples=20_000, seed=4, dt=0.05)
    assert mc.meta["scheme"] == "platen"
    mu, P = multiplicative_exact(1.0, m0, np.outer(m0, m0) + 0.1 * np.eye(2))
    assert np.abs((mc.mean[-1] - mu) / mc.mean_se[-1]).max() < 4.0
    assert np.abs((mc.cov[-1] - (P - np.outer(mu, mu))) / mc.cov_se[-1]).max() < 4.5


# -- reproducibility ----------------------------------------------------------
def _arrays(mc: MonteCarloResult):
    d = mc.to_dict()
    d["meta"].pop("chunk_size")
    return json.dumps(d)


@pytest.mark.parametrize("backend", BACKENDS)
def test_same_seed_same_numbers_for_any_chunking_and_workers(backend):
    case = MODELS["rigid-body"]
    t = np.linspace(0.0, 4.0, 5)
    kw = dict(mean0=case.mean0, cov0=case.cov0, samples=2500, seed=123, dt=0.1, backend=backend)
    ref = monte_carlo(rigid_body(), t, **kw)
    for extra in ({"chunk_size": 1}, {"chunk_size": 1500}, {"chunk_size": 10**6}, {"workers": 2, "chunk_size": 1024}):
        assert _arrays(monte_carlo(rigid_body(), t, **extra, **kw)) == _arrays(ref), extra
    other = monte_carlo(rigid_body(), t, **{**kw, "seed": 124})
    assert not np.array_equal(other.mean, ref.mean)


@pytest.mark.parametrize("backend", BACKENDS)
def test_kept_paths_do_not_change_the_numbers(backend):
    # keep_paths=True runs the kernel one output time at a time (mc_interval), False the whole
    # grid in one call (mc_run, AVX2 clone where available): the same numbers, bit for bit.
    case = MODELS["rigid-body"]
    t = np.linspace(0.0, 2.0, 5)
    kw = dict(mean0=case.mean0, cov0=case.cov0, samples=1500, seed=9, dt=0.1, backend=backend)
    a = monte_carlo(rigid_body(), t, **kw)
    b = monte_carlo(rigid_body(), t, keep_paths=True, **kw)
    for x, y in ((a.mean, b.mean), (a.cov, b.cov), (a.cov_se, b.cov_se), (a.invariants["K"].fourth, b.invariants["K"].fourth)):
        np.testing.assert_array_equal(x, y)


def test_block_streams_are_seedsequence_spawn_children():
    root = np.random.SeedSequence(42)
    children = np.random.SeedSequence(42).spawn(5)
    for b in range(5):
        assert np.array_equal(block_sequence(root, b).generate_state(4), children[b].generate_state(4))


@pytest.mark.parametrize("backend", BACKENDS)
def test_streaming_statistics_match_two_pass_on_kept_paths(backend):
    # Independent reference: plain numpy moments of the kept paths.
    case = MODELS["rigid-body"]
    t = np.linspace(0.0, 3.0, 4)
    mc = monte_carlo(rigid_body(), t, mean0=case.mean0, cov0=case.cov0, samples=3000, seed=8, dt=0.1,
                     keep_paths=True, chunk_size=1024, backend=backend)
    X = mc.paths
    assert X.shape == (4, 3000, 3) and np.isfinite(X).all()
    N = 3000
    J = np.array([10.0, 12.0, 14.0])
    for k in range(4):
        x = X[k]
        d = x - x.mean(0)
        np.testing.assert_allclose(mc.mean[k], x.mean(0), rtol=1e-12)
        np.testing.assert_allclose(mc.cov[k], np.cov(x.T), rtol=1e-10)
        prod = d[:, 0] * d[:, 2]
        np.testing.assert_allclose(mc.cov_se[k, 0, 2], prod.std(ddof=1) / np.sqrt(N), rtol=1e-10)
        s2, m4 = d[:, 1].var(ddof=1), np.mean(d[:, 1] ** 4)
        np.testing.assert_allclose(mc.cov_se[k, 1, 1], np.sqrt((m4 - (N - 3) / (N - 1) * s2**2) / N), rtol=1e-10)
        K = 0.5 * np.sum(J * x**2, axis=1)
        dK = K - K.mean()
        inv = mc.invariants["K"]
        np.testing.assert_allclose([inv.mean[k], inv.var[k], inv.third[k], inv.fourth[k]],
                                   [K.mean(), K.var(ddof=1), np.mean(dK**3), np.mean(dK**4)], rtol=1e-9)
        np.testing.assert_allclose(inv.second_moment[k], np.mean(K**2), rtol=1e-12)


def test_pairwise_merge_is_exact_and_stable_far_from_zero():
    # Chan/Pebay merge of unequal, shifted pieces vs one two-pass computation on the union
    # (independent: plain numpy on the concatenated data).  Data ~ 1e8 + N(0, 1): a naive
    # sum-of-powers formula would lose every digit of M2 and M4 here.
    from casmom.montecarlo import stats as st

    rng = np.random.default_rng(0)
    pairs = st.PairSet.build(2, 1)
    V = 1e8 + rng.standard_normal((3, 1, 3000)) * np.array([1.0, 2.0, 0.5])[:, None, None]
    V[1] += 0.3 * V[0]
    acc = st.Moments.zeros((), 3, pairs.I.size)
    for lo, hi in ((0, 7), (7, 1000), (1000, 1001), (1001, 3000)):
        c, m, M = st.block_moments(V[:, :, lo:hi], np.ones((1, hi - lo), bool), pairs)
        acc = st.merge(acc, st.Moments(c[0], m[0], M[:, 0]), pairs)
    x = V[:, 0, :]
    d = x - x.mean(axis=1, keepdims=True)
    np.testing.assert_allclose(acc.mean, x.mean(axis=1), rtol=1e-15)
    for k, (i, j) in enumerate(zip(pairs.I, pairs.J)):
        want = [np.sum(d[i] * d[j]), np.sum(d[i] ** 2 * d[j]), np.sum(d[i] * d[j] ** 2), np.sum(d[i] ** 2 * d[j] ** 2)]
        np.testing.assert_allclose(acc.M[:, k], want, rtol=1e-7, atol=1e-6 * abs(want[3]) ** 0.75)


def test_default_step_subdivides_fast_dynamics():
    # The documented default: dt <= 0.05 / rho, rho the spectral radius of df/dx at mean0;
    # here rho = 100 (A = -100 I), so each output interval of 1 takes ceil(1 / 5e-4) = 2000 steps,
    # and the user is told that the stiffness rule set the step.
    sde = ornstein_uhlenbeck(1, A=[[-100.0]])
    with pytest.warns(UserWarning, match=r"dt = 0.0005 \(2000 steps per output interval\) was set by the stiffness "
                                         r"rule dt <= 0.05 / rho \(rho = 100"):
        mc = monte_carlo(sde, [0.0, 1.0], mean0=[1.0], cov0=0.0, samples=16, seed=0)
    assert mc.meta["steps_per_output"] == 2000 and mc.meta["dt"] == pytest.approx(5e-4)
    assert mc.meta["dt_rule"].startswith("the stiffness rule")
    # slow dynamics: the output spacing itself (rho = 0.1 -> 0.5 > 0.25), no warning
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        slow = monte_carlo(ornstein_uhlenbeck(1, A=[[-0.1]]), [0.0, 0.25, 0.5], mean0=[1.0], cov0=0.0, samples=16,
                           seed=0)
    assert slow.meta["steps_per_output"] == 1 and slow.meta["dt_rule"] == "the output spacing"


def test_dt_in_metadata_is_as_given():
    sde, t = ornstein_uhlenbeck(1), np.linspace(0.0, 1.0, 21)  # spacing 0.05 +- 1 ulp
    given = monte_carlo(sde, t, mean0=[1.0], cov0=0.0, samples=4, seed=0, dt=0.05)
    assert repr(given.meta["dt"]) == "0.05" and given.meta["dt_rule"] == "given"
    auto = monte_carlo(sde, t, mean0=[1.0], cov0=0.0, samples=4, seed=0)  # the spacing, 15 digits
    assert repr(auto.meta["dt"]) == "0.05" and auto.meta["steps_per_output"] == 1


def _oscillator_exact(A, D, m0, S0, t):
    """Exact mean e^{At} m0 and covariance e^{At} S0 e^{A^T t} + int_0^t e^{As} D e^{A^T s} ds of a
    linear SDE (Van Loan's block exponential)."""
    n = A.shape[0]
    Mb = np.zeros((2 * n, 2 * n))
    Mb[:n, :n], Mb[:n, n:], Mb[n:, n:] = -A, D, A.T
    E = expm(Mb * t)
    eA = expm(A * t)
    return eA @ m0, eA @ S0 @ eA.T + E[n:, n:].T @ E[:n, n:]


def test_automatic_steps_are_the_default_and_scale_with_the_phase_target():
    """automatic_steps(...) is the step monte_carlo takes with dt=None; the oscillation rule's
    dt is proportional to phase^(1/p), so a 50-fold coarser target (what the error estimate's
    sample uses) gives sqrt(50) = 7.07 times the step for Heun (p = 2) on the undamped
    oscillator below (omega = 1, T = 40 pi: dt = 2.5e-3 by default, from the rule's formula)."""
    A, Q = np.array([[0.0, 1.0], [-1.0, 0.0]]), np.diag([0.0, 1e-4])
    sde = ornstein_uhlenbeck(2, A, np.eye(2), Q)
    t = np.linspace(0.0, 40 * np.pi, 41)
    steps, rule = automatic_steps(sde, t, [1.0, 0.0])
    mc = monte_carlo(sde, t, mean0=[1.0, 0.0], cov0=1e-4, samples=2, seed=1)
    assert rule == mc.meta["dt_rule"] and np.all(steps == mc.meta["steps_per_output"])
    coarse, _ = automatic_steps(sde, t, [1.0, 0.0], phase=0.05)
    dt, dt_coarse = np.pi / steps[0], np.pi / coarse[0]
    assert dt == pytest.approx((1e-3 / (40 * np.pi)) ** 0.5, rel=0.01)
    assert dt_coarse / dt == pytest.approx(50**0.5, rel=0.02)


def test_default_step_resolves_an_undamped_oscillation():
    # dx = v dt, dv = -x dt + 0.01 dW over 20 periods: eigenvalues +-i, omega = 1, T = 40 pi.
    # The oscillation rule gives dt <= (1e-3 / (omega T))^(1/2) / omega = 2.8e-3 for Heun (weak
    # order 2); the exact moments from the block exponential.  The old default (the stiffness
    # rule alone: dt = pi/64 = 0.049 here) drifts in phase by T dt^2 / 6 = 0.05 rad, which at
    # this noise level is dozens of standard errors: checked too, so this test can fail.
    A, Q = np.array([[0.0, 1.0], [-1.0, 0.0]]), np.diag([0.0, 1e-4])
    sde = ornstein_uhlenbeck(2, A, np.eye(2), Q)
    m0, S0 = np.array([1.0, 0.0]), 1e-4 * np.eye(2)
    t = np.linspace(0.0, 40 * np.pi, 41)
    kw = dict(mean0=m0, cov0=S0, samples=1024, seed=5)
    mc = monte_carlo(sde, t, **kw)
    assert mc.meta["scheme"] == "heun" and mc.meta["dt_rule"].startswith("the oscillation rule")
    assert mc.meta["dt"] == pytest.approx(40 * np.pi / 40 / mc.meta["steps_per_output"]) and mc.meta["dt"] < 2.9e-3

    def zmax(res):
        zs = []
        for k in range(1, t.size):
            mu, P = _oscillator_exact(A, Q, m0, S0, t[k])
            zs += list(np.abs((res.mean[k] - mu) / res.mean_se[k]))
            zs += list(np.abs((res.cov[k] - P) / res.cov_se[k]).ravel())
        return max(zs)

    assert zmax(mc) < 4.5
    assert zmax(monte_carlo(sde, t, dt=np.pi / 64, **kw)) > 10


def test_statistics_with_no_surviving_path_are_nan():
    # dx = x^2 dt from x0 = 1 escapes at t = 1 (x = 1 / (1 - t)): at t = 2 no path is left.
    x = ca.SX.sym("x")
    sde = SDE(state=x, drift=x**2, diffusion=ca.SX(1e-3), name="escape")
    with pytest.warns(RuntimeWarning, match="200 of 200 paths became non-finite"):
        mc = monte_carlo(sde, [0.0, 0.5, 2.0], mean0=[1.0], cov0=1e-4, samples=200, seed=0, dt=0.01)
    assert mc.count[-1] == 0 and mc.count[1] == 200
    assert np.isnan(mc.mean[-1]).all() and np.isnan(mc.cov[-1]).all() and np.isnan(mc.std[-1]).all()
    assert np.isnan(mc.mean_se[-1]).all() and np.isnan(mc.cov_se[-1]).all()
    assert np.isfinite(mc.mean[1]).all() and abs(mc.mean[1, 0] - 2.0) < 0.05  # 1 / (1 - 0.5)


def test_work_guard_fails_fast_with_the_numbers():
    from casmom.checks import MemoryBudgetError

    sde = ornstein_uhlenbeck(1)
    # 10^10 paths x 10 steps: refused before any work (it would run for hours)
    with pytest.raises(MemoryBudgetError, match=r"1e\+10 paths x 10 steps = 1e\+11 path-steps .* more than "
                                               r"max_path_steps = 1e\+11.*use fewer samples"):
        monte_carlo(sde, np.linspace(0.0, 1.0, 11), mean0=[1.0], cov0=0.0, samples=10**10 + 1, seed=0, dt=0.1)
    # the same run is allowed with a larger budget up to the memory check (a tiny memory_limit
    # stops it there, still before any work)
    with pytest.raises(MemoryBudgetError, match="memory_limit"):
        monte_carlo(sde, np.linspace(0.0, 1.0, 11), mean0=[1.0], cov0=0.0, samples=10**10, seed=0, dt=0.1,
                    max_path_steps=10**12, memory_limit=1000)
    # an automatic step implying 10^7 steps: A = -5e5 gives dt = 0.05 / 5e5 = 1e-7 over [0, 1]
    with pytest.raises(MemoryBudgetError, match=r"automatic step dt = 1e-07, set by the stiffness rule .* implies "
                                               r"1e\+07 steps .* pass dt="):
        monte_carlo(ornstein_uhlenbeck(1, A=[[-5e5]]), [0.0, 1.0], mean0=[1.0], cov0=0.0, samples=16, seed=0)
    with pytest.raises(ValueError, match=r"max_path_steps must be >= 1, got 0"):
        monte_carlo(sde, [0.0, 1.0], mean0=[1.0], cov0=0.0, samples=16, seed=0, dt=0.5, max_path_steps=0)


def test_standard_errors_are_calibrated():
    # Over R independent runs of N paths, the spread of each estimate should equal the
    # reported standard error.  With R = 150 the sample s.d. of the estimates has a
    # relative standard error of about 1/sqrt(2) ~ 6% (more for variance
    # estimates, whose own kurtosis enters), so [0.78, 1.28] is about a 3.5-sigma band.
    case = MODELS["rigid-body"]
    t = np.array([0.0, 20.0])
    R, N = 150, 256
    est, se = [], []
    for r in range(R):
        mc = monte_carlo(rigid_body(), t, mean0=case.mean0, cov0=case.cov0, samples=N, seed=1000 + r, dt=1.0)
        K = mc.invariants["K"]
        est.append([mc.mean[1, 0], mc.cov[1, 0, 0], mc.cov[1, 0, 1], K.mean[1], K.var[1]])
        se.append([mc.mean_se[1, 0], mc.cov_se[1, 0, 0], mc.cov_se[1, 0, 1], K.mean_se[1], K.var_se[1]])
    ratio = np.std(est, axis=0, ddof=1) / np.mean(se, axis=0)
    assert np.all((ratio > 0.78) & (ratio < 1.28)), ratio


# -- results and io -------------------------------------------------------------
def test_result_layout_and_roundtrip(tmp_path):
    mc = monte_carlo(ou(), [0.0, 0.5, 1.0], mean0=M0, cov0=S0, samples=300, seed=1, dt=0.05)
    d = mc.to_dict()
    sol_keys = set(casmom.Solution(mc.t, mc.mean, mc.cov, {}, mc.state_names).to_dict())
    assert sol_keys <= set(d) and {"mean_se", "cov_se"} <= set(d)
    assert d["meta"]["samples"] == 300 and d["meta"]["seed"] == 1 and d["meta"]["scheme"] == "heun"
    assert np.array(d["mean_se"]).shape == (3, 2) and np.array(d["cov_se"]).shape == (3, 2, 2)
    back = MonteCarloResult.from_json(mc.to_json(tmp_path / "mc.json") and tmp_path / "mc.json")
    np.testing.assert_array_equal(back.cov_se, mc.cov_se)
    mc.to_npz(tmp_path / "mc.npz")
    np.testing.assert_array_equal(np.load(tmp_path / "mc.npz")["mean_se"], mc.mean_se)
    rb = monte_carlo(rigid_body(), [0.0, 1.0], mean0=np.full(3, 0.02), cov0=2e-5, samples=64, seed=0)
    inv = rb.to_dict()["invariants"]["K"]
    assert {"mean", "var", "second_moment", "mean_se", "var_se", "third", "fourth"} <= set(inv)
    sol = rb.to_solution()
    np.testing.assert_array_equal(sol.invariants["K"].extra["var_se"], rb.invariants["K"].var_se)


@pytest.mark.parametrize("backend", BACKENDS)
def test_nonfinite_paths_are_counted_and_reported(backend):
    # dx = x^2 dt has the solution x0 / (1 - x0 t): paths with x0 > 1/T escape before T.
    x = ca.SX.sym("x")
    sde = SDE(state=x, drift=x**2, diffusion=ca.SX(0.0), name="escape")
    t = np.linspace(0.0, 2.0, 5)
    with pytest.warns(RuntimeWarning, match="paths became non-finite"):
        mc = monte_carlo(sde, t, mean0=[0.0], cov0=1.0, samples=2000, seed=3, dt=1e-3, keep_paths=True,
                         backend=backend)
    assert mc.status == "nonfinite_paths" and not mc.success
    finite = np.isfinite(mc.paths[..., 0])
    dead = int((~finite[-1]).sum())
    assert dead > 0 and f"{dead} of 2000 paths" in mc.message
    # count per time = paths still finite (a path never comes back from inf/nan)
    np.testing.assert_array_equal(mc.count, finite.sum(axis=1))
    np.testing.assert_allclose(mc.mean[-1, 0], mc.paths[-1, finite[-1], 0].mean(), rtol=1e-12)
    # at least the paths with x0 > 1/1.5 have escaped by t = 1.5 (exact solution above),
    # and no path with x0 < 1/2 can have (it stays below x0/(1 - 2 x0) < inf)
    x0 = mc.paths[0, :, 0]
    assert np.all(~finite[3][x0 > 1 / 1.5 + 0.05]) and np.all(finite[-1][x0 < 0.45])
    k = int(np.flatnonzero((~finite).any(axis=1))[0])
    assert f"and t = {t[k]:g}" in mc.message


# -- bad input ------------------------------------------------------------------
@pytest.mark.filterwarnings("ignore:monte_carlo:UserWarning")  # the automatic step of a stiff OU, warned of
def test_bad_inputs_raise_clear_errors():
    sde, t = ou(), [0.0, 0.1, 0.2]
    kw = dict(mean0=M0, cov0=S0, seed=0)
    with pytest.raises(ValueError, match=r"samples must be >= 2, got 0"):
        monte_carlo(sde, t, samples=0, **kw)
    with pytest.raises(ValueError, match=r"samples must be >= 2, got -5"):
        monte_carlo(sde, t, samples=-5, **kw)
    with pytest.raises(TypeError, match=r"samples must be an integer .* got 10.5"):
        monte_carlo(sde, t, samples=10.5, **kw)
    with pytest.raises(ValueError, match=r"dt=0.03 does not divide the output interval t\[1\] - t\[0\] = 0.1.*dt=None"):
        monte_carlo(sde, t, samples=10, dt=0.03, **kw)
    with pytest.raises(ValueError, match=r"dt must be a positive finite number.*got -0.1"):
        monte_carlo(sde, t, samples=10, dt=-0.1, **kw)
    with pytest.raises(MemoryError, match=r"needs about .* MiB .* memory_limit is .*smaller chunk_size"):
        monte_carlo(sde, t, samples=10, memory_limit=1000, **kw)
    with pytest.raises(MemoryError, match=r"kept paths \(3 x 100000000 x 2\)"):
        monte_carlo(sde, t, samples=10**8, keep_paths=True, memory_limit=2**30, **kw)
    with pytest.raises(ValueError, match=r"scheme must be 'auto' or one of \['em', 'heun', 'platen'\], got 'rk4'"):
        monte_carlo(sde, t, samples=10, scheme="rk4", **kw)
    with pytest.raises(ValueError, match=r"scheme 'heun' needs additive noise.*'platen'"):
        monte_carlo(multiplicative(), t, mean0=M0, cov0=S0, seed=0, samples=10, scheme="heun")
    with pytest.raises(TypeError, match=r"seed must be a non-negative integer .* got None"):
        monte_carlo(sde, t, mean0=M0, cov0=S0, samples=10, seed=None)
    with pytest.raises(ValueError, match=r"mean0 must have shape \(2,\).*got shape \(3,\)"):
        monte_carlo(sde, t, mean0=np.zeros(3), cov0=S0, samples=10, seed=0)
    with pytest.raises(ValueError, match=r"t must be strictly increasing; t\[1\] = 0.2 >= t\[2\] = 0.1"):
        monte_carlo(sde, [0.0, 0.2, 0.1], samples=10, **kw)
    with pytest.raises(ValueError, match=r"chunk_size must be >= 1, got 0"):
        monte_carlo(sde, t, samples=10, chunk_size=0, **kw)
    with pytest.raises(ValueError, match=r"unknown parameter\(s\) \['C'\]"):
        monte_carlo(sde, t, samples=10, params={"C": 1.0}, **kw)
    with pytest.raises(TypeError, match=r"monte_carlo needs a casmom.SDE, got str"):
        monte_carlo("rigid-body", t, samples=10, **kw)


def test_progress_bar_counts_paths_and_is_silent_when_off(capsys):
    # tqdm is a core dependency: progress=True draws a bar on stderr, counting paths.
    mc = monte_carlo(ou(), [0.0, 0.1], mean0=M0, cov0=S0, samples=10, seed=0, dt=0.02, progress=True)
    assert mc.success
    err = capsys.readouterr().err
    assert "monte_carlo" in err and "10/10" in err
    # the default 'auto' and False: nothing, since pytest's stderr is not a terminal
    for mode in ("auto", False):
        monte_carlo(ou(), [0.0, 0.1], mean0=M0, cov0=S0, samples=10, seed=0, dt=0.02, progress=mode)
        assert capsys.readouterr().err == ""
    calls = []
    monte_carlo(ou(), np.linspace(0, 1, 5), mean0=M0, cov0=S0, samples=3000, seed=0, chunk_size=1024, dt=0.025,
                progress=lambda done, total, elapsed, eta: calls.append((done, total)))
    # provenance: 3000 paths in blocks of 1024 (1024, 1024, 952), reported as each chunk finishes
    assert calls[-1] == (3000, 3000) and all(t == 3000 for _, t in calls)
    assert [d for d, _ in calls] == sorted(d for d, _ in calls)
    with pytest.raises(ValueError, match=r"progress must be 'auto', True, False or a callable"):
        monte_carlo(ou(), [0.0, 0.1], mean0=M0, cov0=S0, samples=10, seed=0, dt=0.02, progress="yes")


# -- the C kernel ---------------------------------------------------------------
def oscillator():
    """n = 2 states, m = 1 noise, multiplicative and time-dependent: dx = v dt,
    dv = (-x - 0.3 v + sin t) dt + 0.4 x (1 + 0.1 t) dW."""
    z, tt = ca.SX.sym("z", 2), ca.SX.sym("t")
    return SDE(state=z, drift=ca.vertcat(z[1], -z[0] - 0.3 * z[1] + ca.sin(tt)),
               diffusion=ca.vertcat(0, 0.4 * z[0] * (1 + 0.1 * tt)), time=tt, name="oscillator")


@needs_cc
@pytest.mark.parametrize("problem", ["ou", "mult", "rigid", "osc"])
def test_c_step_equals_numpy_step(problem):
    # Two implementations of the same SX step (C emitted and compiled vs numpy lowered)
    # evaluated at the same states and draws.
    sde = {"ou": ou, "mult": multiplicative, "rigid": rigid_body, "osc": oscillator}[problem]()
    rng = np.random.default_rng(1)
    for scheme in (["em", "platen"] + (["heun"] if problem not in ("mult", "osc") else [])):
        values = sde.resolve_params(None)
        npe, ce = NumpyEngine(sde, scheme, values, 2**20), CEngine(sde, scheme, values)
        X = rng.standard_normal((sde.n, 64)) * (0.05 if problem == "rigid" else 1.0)
        xi = rng.standard_normal((npe.draws, 64))
        out = np.empty_like(X)
        npe.step(out, (0.3,), (0.07,), X, xi)
        np.testing.assert_allclose(ce.kernel.step_eval(X, xi, 0.3, 0.07), out, rtol=1e-13, atol=1e-16)


def test_xoshiro_twin_reproduces_the_published_vector():
    # xoshiro256++ from the state (1, 2, 3, 4): the first outputs of the reference C
    # implementation (prng.di.unimi.it/xoshiro256plusplus.c), as published in the tests of
    # rust-random's rand_xoshiro.
    g = Xoshiro256pp([1, 2, 3, 4])
    assert [g.next() for _ in range(6)] == [41943041, 58720359, 3588806011781223, 3591011842654386,
                                            9228616714210784205, 9973669472204895162]


@needs_cc
def test_c_bits_and_normals_equal_the_pure_python_twins():
    ce = CEngine(rigid_body(), "em", rigid_body().resolve_params(None))
    seq = np.random.SeedSequence(77, spawn_key=(3,))
    words = xoshiro_words(seq)
    # the state is the SeedSequence child's own words (8 lanes, word-major, then the fallback)
    raw = seq.generate_state(36, np.uint64)
    assert np.array_equal(words[:32].reshape(4, 8), raw[:32].reshape(8, 4).T) and np.array_equal(words[32:], raw[32:])
    # Second implementation of the bits: the pure-Python xoshiro256++ lanes (checked above
    # against the published vector); 1003 is not a multiple of 8 (a batch's surplus is dropped).
    np.testing.assert_array_equal(ce.kernel.raw(words.copy(), 1003), reference_bits(words, 1003))
    # Second implementation of the normals: the pure-Python ziggurat on the same bits
    # (30,003 draws exercise the wedge test ~450 times and the tail ~8 times), for the
    # dispatched code path and every one this CPU has (portable, AVX2, AVX-512).
    ref = reference_normals(words, 30_003)
    np.testing.assert_array_equal(ce.kernel.normals(words.copy(), 30_003), ref)
    tried = 0
    for flavour in ce.kernel.FLAVOURS:
        got = ce.kernel.normals(words.copy(), 30_003, flavour=flavour)
        if got is not None:
            np.testing.assert_array_equal(got, ref, err_msg=flavour)
            tried += 1
    assert tried >= 1
    # a state advanced in place continues the stream: two requests of 8 k = one of 16 k
    st = words.copy()
    two = np.concatenate([ce.kernel.normals(st, 4000), ce.kernel.normals(st, 4000)])
    np.testing.assert_array_equal(two, ce.kernel.normals(words.copy(), 8000))


@needs_cc
@pytest.mark.parametrize("scheme", ["em", "heun", "platen"])
def test_c_kernel_gives_the_same_bits_with_and_without_avx2(scheme):
    # Two builds of the same kernel code: the AVX2 clone (dispatched where the CPU has it)
    # and the baseline x86-64 one; no FMA and no reassociation, so every number is equal.
    from casmom.montecarlo import stats as st

    case, sde = MODELS["rigid-body"], rigid_body()
    ce = CEngine(sde, scheme, sde.resolve_params(None))
    pairs = st.PairSet.build(3, 2)
    t, steps = np.linspace(0.0, 5.0, 11), np.full(10, 3)
    out = []
    for portable in (False, True):
        nb, L = 2, 1000
        states = np.concatenate([xoshiro_words(block_sequence(np.random.SeedSequence(5), b)) for b in range(nb)])
        X = np.empty((3, nb, L))
        ce.kernel.init(X, states, case.mean0, np.sqrt(case.cov0))
        alive = np.ones((nb, L), bool)
        count, mean, M = np.empty((11, nb)), np.empty((11, nb, 5)), np.empty((11, 4, nb, pairs.I.size))
        ce.kernel.run_grid(X, states, alive, pairs, t, steps, count, mean, M, portable=portable)
        out.append((X, states, count, mean, M))
    for a, b in zip(*out, strict=True):
        np.testing.assert_array_equal(a, b)


@needs_cc
def test_c_block_statistics_same_bits_on_every_code_path_and_match_numpy():
    # The kernel's block reduction in its SSE2 and AVX builds (8 interleaved lanes, fixed
    # order): bit for bit the same; and against an independent numpy two-pass on the same
    # values (a block length that is not a multiple of 8, some invalid paths, values far from 0).
    from casmom.montecarlo import stats as st

    ce = CEngine(rigid_body(), "em", rigid_body().resolve_params(None))
    rng = np.random.default_rng(4)
    d, nb, L = 5, 3, 1003
    V = 1e3 + rng.standard_normal((d, nb, L)) * np.arange(1.0, d + 1.0)[:, None, None]
    V[1] += 0.5 * V[0]
    valid = rng.random((nb, L)) > 0.1
    valid[2] = True
    pairs = st.PairSet.build(3, 2)
    got = {}
    for flavour in ("sse2", "avx"):
        c, m, M = np.empty(nb), np.empty((nb, d)), np.empty((4, nb, pairs.I.size))
        if ce.kernel.block_moments_into(V, valid, pairs, c, m, M, flavour=flavour):
            got[flavour] = (c, m, M)
    assert "sse2" in got
    if "avx" in got:
        for a, b in zip(got["sse2"], got["avx"], strict=True):
            np.testing.assert_array_equal(a, b)
    c, m, M = got["sse2"]
    c_np, m_np, M_np = st.block_moments(V, valid, pairs)
    np.testing.assert_array_equal(c, c_np)
    np.testing.assert_allclose(m, m_np, rtol=1e-14)
    np.testing.assert_allclose(M, M_np, rtol=1e-9)


@needs_cc
def test_c_normals_are_standard_normal():
    from scipy import stats

    ce = CEngine(rigid_body(), "em", rigid_body().resolve_params(None))
    N = 1_000_000
    z = ce.kernel.normals(xoshiro_words(np.random.SeedSequence(2024)), N)
    assert stats.kstest(z, "norm").pvalue > 1e-4
    # Moments of N(0,1): mean 0 (se 1/sqrt N), var 1 (se sqrt(2/N)), skew 0 (se sqrt(6/N)),
    # excess kurtosis 0 (se sqrt(24/N)); and the tail beyond the ziggurat's r = 3.6541528853610088,
    # probability 2 (1 - Phi(r)) (a binomial count).
    assert abs(z.mean()) * np.sqrt(N) < 4.5
    assert abs(z.var() - 1) / np.sqrt(2 / N) < 4.5
    assert abs(stats.skew(z)) / np.sqrt(6 / N) < 4.5
    assert abs(stats.kurtosis(z)) / np.sqrt(24 / N) < 4.5
    p = 2 * stats.norm.sf(3.6541528853610088)
    assert abs(np.sum(np.abs(z) > 3.6541528853610088) - N * p) / np.sqrt(N * p * (1 - p)) < 4.5


@needs_cc
def test_c_and_numpy_backends_agree_statistically():
    # Independent samples of the same law: the difference of the estimates over its
    # standard error sqrt(se_c^2 + se_np^2) is a z-score.
    case = MODELS["rigid-body"]
    t = np.linspace(0.0, 20.0, 5)
    kw = dict(mean0=case.mean0, cov0=case.cov0, samples=8192, seed=31, dt=0.2)
    a, b = (monte_carlo(rigid_body(), t, backend=bk, **kw) for bk in ("c", "numpy"))
    assert a.meta["backend"] == "c" and b.meta["backend"] == "numpy"
    pairs = [
        (a.mean, a.mean_se, b.mean, b.mean_se),
        (a.cov, a.cov_se, b.cov, b.cov_se),
        (a.invariants["H2"].var, a.invariants["H2"].var_se, b.invariants["H2"].var, b.invariants["H2"].var_se),
    ]
    for xa, sa, xb, sb in pairs:
        z = (xa - xb)[1:] / np.sqrt(sa**2 + sb**2)[1:]  # t > 0: both estimate the same moments
        assert np.abs(z).max() < 4.5


@pytest.mark.filterwarnings("ignore:monte_carlo:UserWarning")  # the automatic step of a stiff OU, warned of
def test_backend_choice_and_its_errors():
    x = ca.SX.sym("x")
    # erfinv has no C translation: 'auto' falls back to numpy, 'c' says why it cannot
    sde = SDE(state=x, drift=-x + 0.01 * ca.erfinv(0.5 * ca.tanh(x)), diffusion=ca.SX(1.0), name="erfinv")
    assert monte_carlo(sde, [0.0, 1.0], mean0=[0.0], cov0=0.0, samples=8, seed=0).meta["backend"] == "numpy"
    if compiler() is not None:
        with pytest.raises(ValueError, match=r"no translation of the CasADi operation OP_ERFINV.*backend='numpy'"):
            monte_carlo(sde, [0.0, 1.0], mean0=[0.0], cov0=0.0, samples=8, seed=0, backend="c")
    tt, q = ca.SX.sym("t"), ca.SX.sym("q")
    timed = SDE(state=x, drift=-x, diffusion=ca.SX(1.0), noise_cov=q * (1 + tt), time=tt, params=(Param("q", q, 1.0),))
    with pytest.raises(ValueError, match=r"backend='c' needs a noise covariance Q that does not depend on time"):
        monte_carlo(timed, [0.0, 1.0], mean0=[0.0], cov0=0.0, samples=8, seed=0, backend="c")
    with pytest.raises(ValueError, match=r"backend must be 'auto', 'c' or 'numpy', got 'gpu'"):
        monte_carlo(sde, [0.0, 1.0], mean0=[0.0], cov0=0.0, samples=8, seed=0, backend="gpu")


# -- the numpy lowering ---------------------------------------------------------
def test_lowering_matches_casadi_evaluation():
    # Second implementation: CasADi's own virtual machine evaluates the same expression.
    x, s = ca.SX.sym("x", 3), ca.SX.sym("s")
    e = ca.vertcat(
        ca.sin(x[0]) * ca.exp(-x[1] ** 2) + ca.atan2(x[2], x[0]) - ca.fabs(x[1]) ** 1.5,
        ca.if_else(x[0] > x[1], ca.log1p(x[2] ** 2), ca.tanh(x[2])) + ca.fmin(x[0], s) / (1 + x[1] ** 2),
        s * 2.0 + ca.sqrt(ca.fabs(x[2])) * ca.cosh(x[0] / 3),
        ca.SX(0),
    )
    fn = ca.Function("f", [x, s], [e])
    low = lower("f", [x, s], [e])
    rng = np.random.default_rng(0)
    X = rng.standard_normal((3, 50))
    out = np.empty((4, 50))
    low(out, X, (0.3,))
    ref = np.array(fn.map(50)(X, 0.3))
    np.testing.assert_allclose(out, ref, rtol=1e-13, atol=1e-15)
    # An SX call node (a Function kept opaque with never_inline) has no numpy lowering.
    y = ca.SX.sym("y")
    inner = ca.Function("inner", [y], [ca.sin(y)], {"never_inline": True})
    with pytest.raises(UnsupportedOperation, match="OP_CALL has no numpy lowering"):
        lower("g", [y], [inner(y)])
