"""The paper's rigid-body section (and its Appendices A and B) against casmom's symbolic derivation.

Every expected value here comes from an assembly written in this file from the paper's
formulas (Joshi & Subbarao, section "Analysis of Rigid Body Attitude Dynamics"), corrected
where the paper is wrong (each correction says which erratum of docs/errata.md it is), from
a closed form, or from an independent numpy Euler-Maruyama Monte Carlo with a z-score bound.

Notation: w (omega) the angular velocity, J = diag(J1, J2, J3), Q = diag(Q1, Q2, Q3) the
torque-noise intensities, c1 = (J2 - J3)/J1, c2 = (J3 - J1)/J2, c3 = (J1 - J2)/J3,
f(w) = -J^-1 (w x J w) = (c1 w2 w3, c2 w1 w3, c3 w1 w2), g = J^-1, D = J^-1 Q J^-1,
K = 1/2 w^T J w, H2 = |J w|^2.
"""

import casadi as ca
import numpy as np
import pytest

import casmom
from casmom.closures import GaussianClosure, MomentSymbols
from casmom.models import rigid_body
from casmom.models.rigid_body import PAPER_CASE
from casmom.moments import triu_indices

# The paper's Gaussian closure is inadequate for its own case by t = 100 s (its estimate 14 %):
# what this module tests, so the warning that says so is expected in every test.
pytestmark = pytest.mark.filterwarnings(
    "ignore:the estimated error of the 'gaussian' closure:casmom.ClosureErrorWarning")

TRI = triu_indices(3)  # casmom's packing of Sigma: (0,0),(0,1),(1,1),(0,2),(1,2),(2,2)
IK, IVK, IH, IVH = 9, 10, 11, 12  # K.mean, K.var, H2.mean, H2.var in the packed state


@pytest.fixture(scope="module")
def sde():
    return rigid_body()


@pytest.fixture(scope="module")
def gauss(sde):
    return casmom.MomentSystem(sde, "gaussian")


@pytest.fixture(scope="module")
def lin(sde):
    return casmom.MomentSystem(sde, "linearized")


# -- the paper's formulas, assembled by hand in numpy --------------------------------------


def cvec(J):
    """c = ((J2-J3)/J1, (J3-J1)/J2, (J1-J2)/J3), eqs. (rbd1)-(rbd3)."""
    J1, J2, J3 = J
    return np.array([(J2 - J3) / J1, (J3 - J1) / J2, (J1 - J2) / J3])


def drift(w, J):
    """f(w) = -J^-1 (w x J w), eq. (rbd); works on (..., 3) arrays of samples."""
    return -np.cross(w, w * J) / J


def A_paper(mu, J):
    """The paper's eq. (A): A = df/dw at mu (checked correct; see test_paper_A_is_the_jacobian)."""
    c1, c2, c3 = cvec(J)
    m1, m2, m3 = mu
    return np.array([[0, c1 * m3, c1 * m2], [c2 * m3, 0, c2 * m1], [c3 * m2, c3 * m1, 0]])


def sigma_paper(S, J):
    """sigma = [(J2-J3) S23, (J3-J1) S31, (J1-J2) S12] of eq. (rbmeanprop)."""
    J1, J2, J3 = J
    return np.array([(J2 - J3) * S[1, 2], (J3 - J1) * S[2, 0], (J1 - J2) * S[0, 1]])


def gaussian_EK(mu, S, J):
    """E[K] for w ~ N(mu, S): 1/2 (mu^T J mu + tr(J S))."""
    return 0.5 * (mu @ (J * mu) + np.sum(J * np.diag(S)))


def gaussian_EH2(mu, S, J):
    """E[H2] for w ~ N(mu, S): mu^T J^2 mu + tr(J^2 S)."""
    return mu @ (J**2 * mu) + np.sum(J**2 * np.diag(S))


def hand_rhs(mu, S, EK, VK, EH, VH, J, Q):
    """The 13-entry moment right-hand side from the paper's vector equations.

    mu'    = -J^-1 (mu x J mu) + J^-1 sigma                (rbmeanprop)
    Sigma' = A Sigma + Sigma A^T + J^-1 Q J^-1             (rbcovprop)
    E[K]'  = 1/2 tr(J^-1 Q)                                (rbenmean)
    Var K' = tr(Q (Sigma + mu mu^T))                       (rbencov)
    E[H2]' = tr(Q)                                         (derived here)
    VarH2' = 4 tr(J Q J (Sigma + mu mu^T))                 (derived here)

    Derivation for H2 = |J w|^2 (by hand): U_w = 2 J^2 w, U_ww = 2 J^2, so
    L H2 = 1/2 tr(2 J^2 J^-1 Q J^-1) = tr(Q) (the transport term vanishes, H2 being an
    invariant), and with (covinv): d/dt Var H2 = E[2 (H2 - E[H2]) tr(Q) + U_w^T D U_w]; the
    first term has expectation 0 for any distribution (L H2 is a constant), and
    U_w^T D U_w = 4 w^T J^2 J^-1 Q J^-1 J^2 w = 4 w^T J Q J w.  The same argument removes
    2 (K - E[K]) L K from Var K's rate (Appendix B).  casmom drops that term too when L U
    is free of the state (casmom/moments.py), so the rates hold at every point of moment
    space, not only where E[K] is the Gaussian value of (mu, Sigma).  E[K], E[H2], Var K and
    Var H2 themselves never enter any rate.
    """
    del EK, VK, EH, VH  # no rate depends on them (checked through the rhs sparsity below)
    Jm, Ji, Qm = np.diag(J), np.diag(1 / J), np.diag(Q)
    R = S + np.outer(mu, mu)
    dmu = -Ji @ np.cross(mu, Jm @ mu) + Ji @ sigma_paper(S, J)
    A = A_paper(mu, J)
    dS = A @ S + S @ A.T + Ji @ Qm @ Ji
    dEK = 0.5 * np.trace(Ji @ Qm)
    dVK = np.trace(Qm @ R)
    dEH = np.trace(Qm)
    dVH = 4 * np.trace(Jm @ Qm @ Jm @ R)
    return np.concatenate([dmu, [dS[i, j] for i, j in TRI], [dEK, dVK, dEH, dVH]])


def pack(mu, S, EK, VK, EH, VH):
    return np.concatenate([mu, [S[i, j] for i, j in TRI], [EK, VK, EH, VH]])


def random_point(rng, consistent=False):
    """Random (mu, Sigma PD, invariant moments, J > 0, Q > 0); ``consistent``: E[K], E[H2]
    equal to their Gaussian values from (mu, Sigma), as on a trajectory from a Gaussian start."""
    J = rng.uniform(1.0, 20.0, 3)
    Q = rng.uniform(0.05, 3.0, 3)
    mu = rng.normal(size=3)
    C = rng.normal(size=(3, 3))
    S = C @ C.T + 0.1 * np.eye(3)
    EK, EH = (gaussian_EK(mu, S, J), gaussian_EH2(mu, S, J)) if consistent else rng.uniform(0.1, 5.0, 2)
    VK, VH = rng.uniform(0.1, 5.0, 2)
    return mu, S, EK, VK, EH, VH, J, Q


def casmom_rhs(system, mu, S, EK, VK, EH, VH, J, Q, t=0.0):
    p = system.sde.flat_params(system.sde.resolve_params({"J": J, "Q": Q}))
    return np.array(system.rhs(t, pack(mu, S, EK, VK, EH, VH), p)).ravel()


def assert_blockwise_close(got, want, rtol):
    """Relative agreement per block (mean, cov, K, H2), measured against the block's size, so
    an entry that happens to be near zero by cancellation is judged on the block's scale."""
    for sl in (slice(0, 3), slice(3, 9), slice(9, 11), slice(11, 13)):
        scale = np.max(np.abs(want[sl]))
        np.testing.assert_allclose(got[sl], want[sl], rtol=0, atol=rtol * scale)


# -- 1. the Gaussian-closed system is the paper's (corrected) equations ----------------------


def test_paper_A_is_the_jacobian():
    """Eq. (A) against a central finite difference of f (error O(h^2) with f quadratic: exact
    up to rounding)."""
    rng = np.random.default_rng(11)
    J, mu = rng.uniform(1, 20, 3), rng.normal(size=3)
    h = 1e-6
    fd = np.column_stack([(drift(mu + h * e, J) - drift(mu - h * e, J)) / (2 * h) for e in np.eye(3)])
    np.testing.assert_allclose(A_paper(mu, J), fd, rtol=0, atol=1e-8 * np.abs(fd).max())


@pytest.mark.parametrize("seed", range(6))
def test_gaussian_rhs_equals_hand_assembly(gauss, seed):
    """casmom's 'gaussian' rhs at random moment-space points equals hand_rhs to 1e-12."""
    pt = random_point(np.random.default_rng(seed))
    assert_blockwise_close(casmom_rhs(gauss, *pt), hand_rhs(*pt), rtol=1e-12)


def test_invariant_moments_enter_no_rate(gauss):
    """As in hand_rhs: no rate depends on E[K], Var K, E[H2], Var H2 (the rhs Jacobian's
    columns for them are structurally zero), so the invariant moments are pure quadratures
    of (mu, Sigma)."""
    names = {"K.mean", "K.var", "H2.mean", "H2.var"}
    for e in gauss.equations:
        assert not names & set(e.depends_on), (e.name, e.depends_on)


def test_gaussian_E_of_invariants_track_the_tracked_means(gauss):
    """The closed (mu, Sigma) dynamics are consistent with the invariants' own equations: the
    Gaussian value E_N[K](mu, Sigma) = 1/2 tr(J (Sigma + mu mu^T)) changes at exactly
    d/dt E[K] = 1/2 tr(J^-1 Q), because the closure is a linear functional and
    E_c[K_w^T f] = E_c[0] = 0 (K is invariant); likewise for H2.  So E[K] from its own
    equation and E[K] recomputed from the propagated (mu, Sigma) never drift apart.
    Checked at random points from the rhs (chain rule by hand)."""
    for seed in range(3):
        mu, S, EK, VK, EH, VH, J, Q = random_point(np.random.default_rng(200 + seed))
        d = casmom_rhs(gauss, mu, S, EK, VK, EH, VH, J, Q)
        dmu = d[:3]
        dS = np.zeros((3, 3))
        for k, (i, j) in enumerate(TRI):
            dS[i, j] = dS[j, i] = d[3 + k]
        dR = dS + np.outer(dmu, mu) + np.outer(mu, dmu)
        np.testing.assert_allclose(0.5 * np.sum(J * np.diag(dR)), d[IK], rtol=1e-12)
        np.testing.assert_allclose(np.sum(J**2 * np.diag(dR)), d[IH], rtol=1e-12)


# -- 2. propagation: E[K] closed form, E[U^2] = Var U + E[U]^2 --------------------------------


@pytest.fixture(scope="module")
def paper_solution(gauss):
    t = np.arange(0.0, PAPER_CASE["t_final"] + 1e-9, PAPER_CASE["dt_out"])
    return casmom.propagate(gauss, t, mean0=PAPER_CASE["mean0"], cov0=PAPER_CASE["cov0"])


def test_EK_closed_form_every_output_time(paper_solution):
    """E[K](t) = E[K](0) + t/2 tr(J^-1 Q) (rbenmean; exact, no closure), with
    E[K](0) = 1/2 sum J_i (mu_i^2 + Sigma_ii) for the Gaussian initial state."""
    sol = paper_solution
    assert sol.success
    J, Q, mu0, S0 = PAPER_CASE["J"], PAPER_CASE["Q"], PAPER_CASE["mean0"], PAPER_CASE["cov0"]
    EK0 = 0.5 * np.sum(J * (mu0**2 + np.diag(S0)))
    exact = EK0 + sol.t * 0.5 * np.sum(Q / J)
    # CVODES (rtol 1e-10) integrates a constant rate: only its error control limits this.
    np.testing.assert_allclose(sol.invariants["K"].mean, exact, rtol=1e-9)
    # Same for E[H2](t) = E[H2](0) + t tr(Q).
    EH0 = np.sum(J**2 * (mu0**2 + np.diag(S0)))
    np.testing.assert_allclose(sol.invariants["H2"].mean, EH0 + sol.t * np.sum(Q), rtol=1e-9)


def test_second_moment_identity_and_its_rate(paper_solution, gauss):
    """E[U^2] = Var U + E[U]^2 at every time, for K and H2, through both the Solution and the
    system's own output map; and the rate of E[K^2] along the solution is the corrected
    R_K rate mu_K tr(J^-1 Q) + tr(Q (Sigma + mu mu^T)) (erratum E1), not the paper's
    mu_K tr(J Q) + ...  (central difference on the 0.1 s grid: error O(dt^2), relative ~1e-6)."""
    sol = paper_solution
    for name in ("K", "H2"):
        inv = sol.invariants[name]
        np.testing.assert_allclose(inv.second_moment, inv.var + inv.mean**2, rtol=1e-14)
    # The output map (independent code path: casadi Function of the packed state).
    k = 37
    K, H2 = sol.invariants["K"], sol.invariants["H2"]
    m = pack(sol.mean[k], sol.cov[k], K.mean[k], K.var[k], H2.mean[k], H2.var[k])
    out = gauss.outputs(m=m)
    assert float(out["K_second_moment"]) == pytest.approx(K.var[k] + K.mean[k] ** 2, rel=1e-14)
    assert float(out["H2_second_moment"]) == pytest.approx(H2.var[k] + H2.mean[k] ** 2, rel=1e-14)
    J, Q = PAPER_CASE["J"], PAPER_CASE["Q"]
    R2 = sol.invariants["K"].second_moment
    dt = sol.t[1] - sol.t[0]
    rate = (R2[2:] - R2[:-2]) / (2 * dt)
    muK = sol.invariants["K"].mean[1:-1]
    trQR = np.einsum("i,tii->t", Q, sol.cov[1:-1]) + np.einsum("i,ti->t", Q, sol.mean[1:-1] ** 2)
    ours = muK * np.sum(Q / J) + trQR
    paper = muK * np.sum(J * Q) + trQR
    np.testing.assert_allclose(rate, ours, rtol=1e-5)
    assert np.min(np.abs(paper - rate) / rate) > 10  # the paper's rate is off by > 10x here


# -- 3. Monte Carlo -----------------------------------------------------------------------


def euler_maruyama(J, Q, mu0, S0, dt, nsteps, npaths, seed, record_every, track_bias=True):
    """Plain vectorized Euler-Maruyama of J dw = -(w x J w) dt + dB, E[dB dB^T] = diag(Q) dt.
    Returns the recorded states (nrec, npaths, 3) and sum_n dt^2/2 mean(f^T J f) per record
    (the EM bias of E[K], see test_EK_against_monte_carlo)."""
    rng = np.random.default_rng(seed)
    w = rng.multivariate_normal(mu0, S0, size=npaths)
    rec, bias, acc = [w.copy()], [0.0], 0.0
    sq = np.sqrt(Q * dt) / J  # J^-1 dB, dB_i ~ N(0, Q_i dt) independent (Q diagonal)
    for n in range(1, nsteps + 1):
        f = drift(w, J)
        if track_bias:
            acc += 0.5 * dt**2 * np.mean(np.sum(J * f * f, axis=1))
        w = w + f * dt + sq * rng.standard_normal((npaths, 3))
        if n % record_every == 0:
            rec.append(w.copy())
            bias.append(acc)
    return np.array(rec), np.array(bias)


def test_EK_against_monte_carlo(gauss):
    """E[K] from casmom against 10^4 Euler-Maruyama paths, |z| <= 4 at t = 2.5, 5, 7.5, 10 s.

    EM's bias on E[K] is known exactly: with w' = w + f dt + J^-1 dB and w^T J f = 0,
    K(w') = K + w^T dB + dt f^T dB + 1/2 dB^T J^-1 dB + dt^2/2 f^T J f, so
    E[K_{n+1}] - E[K_n] = dt/2 tr(J^-1 Q) + dt^2/2 E[f_n^T J f_n]: EM gets the exact rate plus
    a positive O(dt) total bias sum_n dt^2/2 E[f^T J f].  We estimate it from the paths and
    require it below 1% of the standard error, so the z-score tests the rate alone."""
    J, Q, mu0, S0 = PAPER_CASE["J"], PAPER_CASE["Q"], PAPER_CASE["mean0"], PAPER_CASE["cov0"]
    dt, nsteps, every = 0.05, 200, 50
    W, bias = euler_maruyama(J, Q, mu0, S0, dt, nsteps, 10_000, seed=2024, record_every=every)
    t = np.arange(W.shape[0]) * dt * every
    sol = casmom.propagate(gauss, t, mean0=mu0, cov0=S0)
    K = 0.5 * np.sum(J * W**2, axis=2)  # (nrec, npaths)
    mc, se = K.mean(axis=1), K.std(axis=1, ddof=1) / np.sqrt(K.shape[1])
    z = (mc[1:] - sol.invariants["K"].mean[1:]) / se[1:]
    assert np.all(np.abs(z) <= 4), z
    assert np.all(bias[1:] < 0.01 * se[1:]), (bias, se)
    # The test can fail: E[K] grows by t/2 tr(J^-1 Q) = 4.4e-3 J over 10 s, ~60 standard errors.
    assert (sol.invariants["K"].mean[-1] - sol.invariants["K"].mean[0]) / se[-1] > 20


# -- 4. the linearized closure on the rigid body ---------------------------------------------


@pytest.mark.parametrize("seed", range(3))
def test_linearized_coincides_with_gaussian(gauss, lin, seed):
    """'linearized' (phi(mu) + 1/2 Sigma : phi_xx(mu)) equals 'gaussian' here: every integrand
    has degree <= 3 in w (f quadratic, f (w-mu)^T cubic, the invariant integrands <= 2), and
    the second-order Taylor expansion of a cubic about the mean misses only
    1/6 E[phi_xxx (w-mu)^3] = 0 for any distribution with vanishing third central moments,
    a Gaussian in particular.  So both equal hand_rhs."""
    pt = random_point(np.random.default_rng(300 + seed))
    a, b = casmom_rhs(lin, *pt), casmom_rhs(gauss, *pt)
    assert_blockwise_close(a, b, rtol=1e-13)
    assert_blockwise_close(a, hand_rhs(*pt), rtol=1e-12)


def test_linearized_labels_differ(gauss, lin):
    """Same numbers, different honesty labels: linearized calls the cubic covariance
    integrands 'approximate' (it assumes no distribution), gaussian 'exact_if_gaussian'."""
    el = {e.name: e for e in lin.equations}
    eg = {e.name: e for e in gauss.equations}
    for i, j in TRI:
        nm = f"cov[w{i + 1},w{j + 1}]"
        assert el[nm].rhs_closure == "approximate" and eg[nm].rhs_closure == "exact_if_gaussian"
    for nm in ("mean[w1]", "K.mean", "K.var", "H2.mean", "H2.var"):
        assert el[nm].rhs_closure == eg[nm].rhs_closure == "exact"
    assert el["K.mean"].value_exact and not el["K.var"].value_exact


# -- 5. errata (docs/errata.md), each: the paper's formula differs by the claimed amount ------


def test_erratum_E1_RK_rate_trace(gauss):
    """E1: the paper's R_K' = mu_K tr(J Q) + tr((Sigma + mu mu^T) Q) should read
    mu_K tr(J^-1 Q) + ...  From casmom: d/dt E[K^2] = d/dt Var K + 2 E[K] d/dt E[K]; the
    difference from the paper's is exactly mu_K (tr(J Q) - tr(J^-1 Q))."""
    for seed in range(3):
        mu, S, EK, VK, EH, VH, J, Q = random_point(np.random.default_rng(400 + seed), consistent=True)
        d = casmom_rhs(gauss, mu, S, EK, VK, EH, VH, J, Q)
        dRK = d[IVK] + 2 * EK * d[IK]
        trQR = np.sum(Q * (np.diag(S) + mu**2))
        ours = EK * np.sum(Q / J) + trQR
        paper = EK * np.sum(J * Q) + trQR
        np.testing.assert_allclose(dRK, ours, rtol=1e-12)
        np.testing.assert_allclose(paper - dRK, EK * (np.sum(J * Q) - np.sum(Q / J)), rtol=1e-10)
        assert abs(paper - dRK) > 0.1 * abs(dRK)


def test_erratum_E1_monte_carlo_dynkin():
    """E1, independent check: Dynkin's formula per path, E[K_t^2 - K_0^2 - int_0^t L(K^2) ds] = 0,
    from 10^4 EM paths with L(K^2) = K tr(J^-1 Q) + w^T Q w (ours) vs K tr(J Q) + w^T Q w (paper).
    EM's bias on this difference is O(dt) per unit time with coefficients
    (K f^T J f, w^T Q f, tr((J^-1 Q)^2)) of size ~1e-9 here: far below the standard error."""
    J, Q, mu0, S0 = PAPER_CASE["J"], PAPER_CASE["Q"], PAPER_CASE["mean0"], PAPER_CASE["cov0"]
    rng = np.random.default_rng(77)
    dt, nsteps, npaths = 0.02, 100, 10_000
    w = rng.multivariate_normal(mu0, S0, size=npaths)
    K0 = 0.5 * np.sum(J * w**2, axis=1)
    integ_ours = np.zeros(npaths)
    integ_paper = np.zeros(npaths)
    sq = np.sqrt(Q * dt) / J
    for _ in range(nsteps):
        K = 0.5 * np.sum(J * w**2, axis=1)
        wQw = np.sum(Q * w**2, axis=1)
        integ_ours += dt * (K * np.sum(Q / J) + wQw)  # left-point rule: exact for EM's martingale
        integ_paper += dt * (K * np.sum(J * Q) + wQw)
        w = w + drift(w, J) * dt + sq * rng.standard_normal((npaths, 3))
    Kt = 0.5 * np.sum(J * w**2, axis=1)
    for integ, ok in ((integ_ours, True), (integ_paper, False)):
        y = Kt**2 - K0**2 - integ
        z = y.mean() / (y.std(ddof=1) / np.sqrt(npaths))
        assert (abs(z) <= 4) == ok, z


def test_erratum_E2_Omega3_entry_13():
    """E2: Appendix A, Omega_3[1,3] = E[w1^2 w2] is printed mu1^2 mu2 + 2 mu1 S12 + mu3 S11; the
    Gaussian value (Isserlis) is mu1^2 mu2 + 2 mu1 S12 + mu2 S11.  Symbolic: casmom's Gaussian
    closure of w1^2 w2; independent: a 2*10^5-sample Gaussian Monte Carlo (|z| <= 4)."""
    w, mu_s, Sin = ca.SX.sym("w", 3), ca.SX.sym("mu", 3), ca.SX.sym("S", 3, 3)
    sym = MomentSymbols(w, mu_s, 0.5 * (Sin + Sin.T))
    val = GaussianClosure().expectation(w[0] ** 2 * w[1], sym, what="E[w1^2 w2]").value
    fun = ca.Function("e", [mu_s, Sin], [val])
    rng = np.random.default_rng(5)
    mu = np.array([0.7, -0.4, 1.3])  # mu3 - mu2 = 1.7: the paper's entry is off by 1.7 S11
    C = rng.normal(size=(3, 3))
    S = C @ C.T + 0.2 * np.eye(3)
    closed = float(fun(mu, S))
    isserlis = mu[0] ** 2 * mu[1] + 2 * mu[0] * S[0, 1] + mu[1] * S[0, 0]
    paper = mu[0] ** 2 * mu[1] + 2 * mu[0] * S[0, 1] + mu[2] * S[0, 0]
    np.testing.assert_allclose(closed, isserlis, rtol=1e-13)
    np.testing.assert_allclose(paper - closed, (mu[2] - mu[1]) * S[0, 0], rtol=1e-12)
    x = rng.multivariate_normal(mu, S, size=200_000)
    samp = x[:, 0] ** 2 * x[:, 1]
    se = samp.std(ddof=1) / np.sqrt(samp.size)
    assert abs(samp.mean() - closed) / se <= 4
    assert abs(samp.mean() - paper) / se > 10


def test_erratum_E2_consequence_on_covariance():
    """E2's consequence: Appendix A's route Sigma' = Omega_2 + Omega_2^T + D - mu mu'^T - mu' mu^T
    (eqs. Rdot2, covcorrder) reproduces (rbcovprop) with the corrected Omega_3 and misses it by
    c3 (mu3 - mu2) S11 in the (1,3) and (3,1) entries with the printed one."""
    rng = np.random.default_rng(6)
    J, Q = rng.uniform(1, 20, 3), rng.uniform(0.1, 2, 3)
    mu = rng.normal(size=3)
    C = rng.normal(size=(3, 3))
    S = C @ C.T + 0.1 * np.eye(3)
    c = cvec(J)
    m1, m2, m3 = mu

    def omega3(printed):
        Cc = m1 * m2 * m3 + m1 * S[1, 2] + m2 * S[0, 2] + m3 * S[0, 1]
        e13 = m1**2 * m2 + 2 * m1 * S[0, 1] + (m3 if printed else m2) * S[0, 0]
        return np.array([
            [Cc, m1**2 * m3 + 2 * m1 * S[0, 2] + m3 * S[0, 0], e13],
            [m2**2 * m3 + 2 * m2 * S[1, 2] + m3 * S[1, 1], Cc, m1 * m2**2 + 2 * m2 * S[0, 1] + m1 * S[1, 1]],
            [m2 * m3**2 + 2 * m3 * S[1, 2] + m2 * S[2, 2], m1 * m3**2 + 2 * m3 * S[0, 2] + m1 * S[2, 2], Cc],
        ])

    D = np.diag(Q / J**2)
    dmu = c * np.array([S[1, 2] + m2 * m3, S[0, 2] + m1 * m3, S[0, 1] + m1 * m2])
    A = A_paper(mu, J)
    target = A @ S + S @ A.T + D
    for printed in (False, True):
        O2 = omega3(printed) @ np.diag(c)
        dS = O2 + O2.T + D - np.outer(mu, dmu) - np.outer(dmu, mu)
        if not printed:
            np.testing.assert_allclose(dS, target, rtol=0, atol=1e-12 * np.abs(target).max())
        else:
            err = dS - target
            want = np.zeros((3, 3))
            want[0, 2] = want[2, 0] = c[2] * (m3 - m2) * S[0, 0]
            np.testing.assert_allclose(err, want, rtol=0, atol=1e-12 * np.abs(target).max())


def test_erratum_E3_omega_fT_entry_12():
    """E3: Appendix A's matrix -w (J^-1 (w x J w))^T = w f^T has entry (1,2) printed
    c2 w1^2 w2; it is w1 f2 = c2 w1^2 w3.  Symbolic (CasADi) vs numpy product vs printed."""
    w, Js = ca.SX.sym("w", 3), ca.SX.sym("J", 3)
    f = -ca.cross(w, Js * w) / Js
    fun = ca.Function("wf", [w, Js], [ca.mtimes(w, f.T)])
    rng = np.random.default_rng(8)
    wv, J = np.array([0.8, -0.5, 1.2]), rng.uniform(1, 20, 3)  # w2 != w3, so the typo shows
    M = np.array(fun(wv, J))
    c = cvec(J)
    np.testing.assert_allclose(M, np.outer(wv, drift(wv, J)), rtol=1e-14)
    np.testing.assert_allclose(M[0, 1], c[1] * wv[0] ** 2 * wv[2], rtol=1e-14)
    printed = c[1] * wv[0] ** 2 * wv[1]
    np.testing.assert_allclose(printed - M[0, 1], c[1] * wv[0] ** 2 * (wv[1] - wv[2]), rtol=1e-12)
    assert abs(printed - M[0, 1]) > 0.1 * abs(M[0, 1])


def test_erratum_E4_appendixA_mean_missing_Jinv(gauss):
    """E4: Appendix A writes mu' = E[-w x J w] (and Omega_1 := E[-w x J w] = -J^-1(mu x J mu)
    + J^-1 sigma); the rate is E[f] = J^-1 E[-w x J w].  The printed expression is J mu'."""
    mu, S, EK, VK, EH, VH, J, Q = random_point(np.random.default_rng(9))
    d = casmom_rhs(gauss, mu, S, EK, VK, EH, VH, J, Q)
    R = S + np.outer(mu, mu)
    # E[-w x J w] by hand: component i is -(J_k - J_j) E[w_j w_k] for (i, j, k) cyclic.
    J1, J2, J3 = J
    printed = np.array([(J2 - J3) * R[1, 2], (J3 - J1) * R[2, 0], (J1 - J2) * R[0, 1]])
    np.testing.assert_allclose(d[:3], printed / J, rtol=1e-12)
    np.testing.assert_allclose(printed, J * d[:3], rtol=1e-12)
    assert np.max(np.abs(printed - d[:3])) > 0.5 * np.max(np.abs(d[:3]))


def test_erratum_E5_Rdot_is_not_Sigmadot(gauss):
    """E5: eq. (Rdot) reads R' = Sigma' = ...; the right side is R' = d/dt E[w w^T], and
    Sigma' = R' - mu mu'^T - mu' mu^T.  casmom's Sigma' differs from R' (computed from casmom's
    mu' and Sigma') by exactly mu mu'^T + mu' mu^T; R' equals Omega_2 + Omega_2^T + D built
    from Gaussian third moments E[w_i w_a w_b] (Isserlis, by hand)."""
    mu, S, EK, VK, EH, VH, J, Q = random_point(np.random.default_rng(10))
    d = casmom_rhs(gauss, mu, S, EK, VK, EH, VH, J, Q)
    dmu = d[:3]
    dS = np.zeros((3, 3))
    for k, (i, j) in enumerate(TRI):
        dS[i, j] = dS[j, i] = d[3 + k]
    c = cvec(J)
    pair = {0: (1, 2), 1: (0, 2), 2: (0, 1)}  # f_j = c_j w_a w_b
    O2 = np.zeros((3, 3))
    for i in range(3):
        for j in range(3):
            a, b = pair[j]
            O2[i, j] = c[j] * (mu[i] * mu[a] * mu[b] + mu[i] * S[a, b] + mu[a] * S[i, b] + mu[b] * S[i, a])
    Rdot = O2 + O2.T + np.diag(Q / J**2)
    Rdot_casmom = dS + np.outer(mu, dmu) + np.outer(dmu, mu)
    np.testing.assert_allclose(Rdot_casmom, Rdot, rtol=0, atol=1e-12 * np.abs(Rdot).max())
    assert np.max(np.abs(Rdot - dS)) > 0.1 * np.max(np.abs(dS))


# -- 6. what the paper states loosely -------------------------------------------------------


def test_loose_L1_covariance_equation_needs_zero_third_central_moments():
    """L1: (rbcovprop) is the Gaussian closure.  The exact rate is
    E[f (w-mu)^T]_{ij} = (A Sigma)_{ij} + c_i E[(w-mu)_a (w-mu)_b (w-mu)_j] (f_i = c_i w_a w_b):
    for a skewed distribution the third-central-moment term is there.  Checked on an
    empirical (finite, exactly averaged) skewed distribution."""
    rng = np.random.default_rng(12)
    J = np.array([10.0, 12.0, 14.0])
    x = rng.exponential(size=(5000, 3)) @ np.array([[1.0, 0.3, 0.0], [0.0, 1.0, 0.5], [0.2, 0.0, 1.0]])
    mu = x.mean(axis=0)
    dx = x - mu
    S = dx.T @ dx / len(x)
    exact = (drift(x, J).T @ dx) / len(x)  # E[f (w-mu)^T] under the empirical law, exactly
    A = A_paper(mu, J)
    c = cvec(J)
    pair = {0: (1, 2), 1: (0, 2), 2: (0, 1)}
    third = np.array(
        [[c[i] * np.mean(dx[:, pair[i][0]] * dx[:, pair[i][1]] * dx[:, j]) for j in range(3)] for i in range(3)]
    )
    np.testing.assert_allclose(exact, A @ S + third, rtol=0, atol=1e-12 * np.abs(exact).max())
    assert np.max(np.abs(third)) > 0.1 * np.max(np.abs(A @ S))


def test_loose_L2_diagonal_sigma_does_not_stay_diagonal(gauss):
    """L2: 'if Sigma is diagonal' the mean obeys the torque-free equation -- but only at that
    instant: Sigma'_12 = c1 mu3 S22 + c2 mu3 S11 != 0 (from (rbcovprop) by hand)."""
    J, Q = PAPER_CASE["J"], PAPER_CASE["Q"]
    mu, S = np.array([0.02, 0.03, 0.05]), np.diag([2e-5, 3e-5, 4e-5])
    d = casmom_rhs(gauss, mu, S, 0.0, 0.0, 0.0, 0.0, J, Q)
    c = cvec(J)
    np.testing.assert_allclose(d[:3], drift(mu, J), rtol=1e-14)
    np.testing.assert_allclose(d[4], c[0] * mu[2] * S[1, 1] + c[1] * mu[2] * S[0, 0], rtol=1e-12)
    assert abs(d[4]) > 0


def test_loose_L3_exactness_flags(gauss):
    """L3: d/dt E[K] needs no closure; d/dt Var K = tr(Q E[w w^T]) is exact given the true second
    moments, but casmom feeds it the Gaussian-closed Sigma, so the propagated Var K is flagged
    not exact (the transitive flag of casmom/moments.py)."""
    eq = {e.name: e for e in gauss.equations}
    assert eq["K.mean"].value_exact and eq["K.mean"].depends_on == ()
    assert eq["K.var"].rhs_closure == "exact" and not eq["K.var"].value_exact
    assert {"cov[w1,w1]", "mean[w1]"} <= set(eq["K.var"].depends_on)
    assert not any(eq[f"cov[w{i + 1},w{j + 1}]"].value_exact for i, j in TRI)


def test_loose_L1_gaussian_covariance_departs_from_monte_carlo(gauss):
    """L1, with evidence: over the paper's 100 s the Gaussian-closed Sigma departs from a
    10^4-path Euler-Maruyama Monte Carlo (dt = 0.02 s) by many standard errors (measured: S22
    ~12 SE, S33 ~10 SE), while the closure-free E[K] still agrees (|z| <= 4).

    EM bias on Sigma is O(dt) with coefficient ~ |c| |w| ~ 0.2 * 0.07 rad/s = 0.014 /s here,
    a relative ~3e-4 at dt = 0.02 -- far below the 10-20 % discrepancy; halving dt to 0.01
    changes the Monte Carlo entries by < 1.5 standard errors (docs/errata.md, L1)."""
    J, Q, mu0, S0 = PAPER_CASE["J"], PAPER_CASE["Q"], PAPER_CASE["mean0"], PAPER_CASE["cov0"]
    dt, T, npaths = 0.02, 100.0, 10_000
    nsteps = int(round(T / dt))
    W, _ = euler_maruyama(J, Q, mu0, S0, dt, nsteps, npaths, seed=123, record_every=nsteps, track_bias=False)
    w = W[-1]
    sol = casmom.propagate(gauss, np.array([0.0, T]), mean0=mu0, cov0=S0)
    K = 0.5 * np.sum(J * w**2, axis=1)
    zK = (K.mean() - sol.invariants["K"].mean[-1]) / (K.std(ddof=1) / np.sqrt(npaths))
    assert abs(zK) <= 4, zK
    X = w - w.mean(axis=0)
    z = []
    for i, j in TRI:
        prod = X[:, i] * X[:, j]
        z.append((prod.mean() - sol.cov[-1, i, j]) / (prod.std(ddof=1) / np.sqrt(npaths)))
    # Threshold: the independent 10^6-path reference of docs/cumulant.md puts the closure's Var w2
    # error at t = 100 s at -16.6 % (113 of its standard errors); at 10^4 paths that is ~11 standard
    # errors, so |z| > 6 holds with a wide margin and fails if the closure were right.
    assert np.max(np.abs(z)) > 6, z
