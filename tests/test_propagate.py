"""propagate(): results, failures reported as data, invariance warnings, exactness report."""

import json
import warnings

import casadi as ca
import numpy as np
import pytest

import casmom
from casmom.closures import LinearizedClosure
from casmom.models import ornstein_uhlenbeck, rigid_body
from casmom.models.rigid_body import PAPER_CASE


@pytest.fixture(scope="module")
def rb():
    return casmom.MomentSystem(rigid_body())


def test_initial_invariant_moments_closed_form(rb):
    """For X ~ N(mu, S) and U = 1/2 x^T J x: E[U] = 1/2 (mu^T J mu + tr(J S)),
    Var U = 1/2 tr(J S J S) + mu^T J S J mu (Gaussian quadratic-form moments)."""
    rng = np.random.default_rng(3)
    J = np.array([3.0, 5.0, 7.0])
    mu = rng.normal(size=3)
    C = rng.normal(size=(3, 3))
    S = C @ C.T
    m0 = casmom.initial_moments(rb, mu, S, {"J": J})
    Jm = np.diag(J)
    k = 3 + 6  # layout: mean (3), upper triangle of Sigma (6), then K: E, Var
    np.testing.assert_allclose(m0[k], 0.5 * (mu @ Jm @ mu + np.trace(Jm @ S)), rtol=1e-13)
    np.testing.assert_allclose(m0[k + 1], 0.5 * np.trace(Jm @ S @ Jm @ S) + mu @ Jm @ S @ Jm @ mu, rtol=1e-12)


def test_rigid_body_exactness_report(rb):
    eq = {e.name: e for e in rb.equations}
    # d/dt E[K] = 1/2 tr(J^-1 Q): a constant integrand, no closure at all.
    assert eq["K.mean"].rhs_closure == "exact" and eq["K.mean"].degree == 0 and eq["K.mean"].value_exact
    assert eq["H2.mean"].value_exact
    # Var K's rate tr(Q E[w w^T]) is exact given the true second moments, but Sigma is not.
    assert eq["K.var"].rhs_closure == "exact" and not eq["K.var"].value_exact
    assert eq["cov[w1,w2]"].rhs_closure == "exact_if_gaussian" and eq["cov[w1,w2]"].degree == 3
    assert not rb.exact
    assert all(r.invariant for r in rb.invariance.values())


def test_integrator_reused_across_calls(rb):
    t = np.linspace(0, 1, 11)
    casmom.propagate(rb, t, mean0=PAPER_CASE["mean0"], cov0=PAPER_CASE["cov0"])
    n_cached = len(rb.cache.integrators)
    casmom.propagate(rb, t, mean0=PAPER_CASE["mean0"], cov0=PAPER_CASE["cov0"], params={"J": [1.0, 2.0, 3.0]})
    assert len(rb.cache.integrators) == n_cached


def test_finite_escape_reports_time_reached():
    """dx = x^2 dt + 0.1 dB from x ~ N(1, 0.01): the Gaussian-closed moment ODE is
    mu' = mu^2 + S, S' = 4 mu S + 0.01, which escapes to infinity at t* ~ 0.902 (computed here
    independently with scipy's DOP853 and a blow-up event), so CVODES must stop in the output
    interval that contains t*, having reached the output time just before it."""
    from scipy.integrate import solve_ivp

    def escape(t, y):
        return y[0] - 1e6

    escape.terminal = True
    ref = solve_ivp(lambda t, y: [y[0] ** 2 + y[1], 4 * y[0] * y[1] + 0.01], (0, 2), [1.0, 0.01],
                    method="DOP853", rtol=1e-12, atol=1e-12, events=escape)
    t_star = float(ref.t_events[0][0])
    assert 0.9 < t_star < 1.0  # so the failing interval of the 0.1-spaced grid is [0.9, 1]
    x = ca.SX.sym("x")
    sde = casmom.SDE(x, x**2, ca.SX(0.1))
    t = np.linspace(0, 2, 21)
    # fail fast: chasing the blow-up, CVODES' step shrinks without bound and runs out of steps
    solver = casmom.Cvodes(max_num_steps=5000)
    with pytest.raises(casmom.IntegrationError, match=r"CVODES failed between t = 0.9 and t = 1 .*likely cause") as ei:
        casmom.propagate(sde, t, mean0=[1.0], cov0=0.01, solver=solver)
    # blamed on the escape of the closed moment ODE, not on the tolerances; stopped by the growth
    # guard (a moment beyond 1e10 times its initial scale), not after CVODES ran out of steps
    assert "finite escape" in str(ei.value) and "growth guard" in str(ei.value)
    assert "max_num_steps" not in str(ei.value)
    assert "tolerances" not in str(ei.value).replace("not a tolerance problem", "")
    # the twin without the guard: the same diagnosis, found after max_num_steps
    with pytest.raises(casmom.IntegrationError, match=r"CVODES failed between t = 0.9 and t = 1 ") as off:
        casmom.propagate(sde, t, mean0=[1.0], cov0=0.01, solver=casmom.Cvodes(max_num_steps=5000, max_growth=0))
    assert "finite escape" in str(off.value) and "max_num_steps=5000" in str(off.value)
    part = ei.value.solution
    assert part.status == "integrator_failed"
    assert part.t[-1] == pytest.approx(0.9) and len(part.t) == 10
    with pytest.warns(RuntimeWarning, match="CVODES failed"):
        sol = casmom.propagate(sde, t, mean0=[1.0], cov0=0.01, solver=solver, raise_on_failure=False)
    assert not sol.success and sol.t[-1] == pytest.approx(0.9)


class _NegatedNoise(LinearizedClosure):
    """A deliberately wrong closure (noise enters the covariance with a minus sign), used to
    check that a covariance losing positive semi-definiteness is detected and reported."""

    def expectation(self, phi, sym, *, what):
        ce = super().expectation(phi, sym, what=what)
        if what == "d/dt cov":
            return type(ce)(-ce.value, ce.exactness, ce.degree, ce.rule)
        return ce


def test_covariance_losing_psd_is_reported():
    sde = ornstein_uhlenbeck(2)
    system = casmom.MomentSystem(sde, _NegatedNoise(name="negated"))
    with pytest.warns(casmom.CovarianceNotPSDWarning, match=r"lost positive semi-definiteness at t = 0\.\d+"):
        sol = casmom.propagate(system, np.linspace(0, 2, 21), mean0=[0, 0], cov0=0.05)
    assert sol.status == "covariance_not_psd"
    # The closure negates the whole covariance rate: S' = -(-2 S + 1) = 2 S - 1 from S0 = 0.05, so
    # S(t) = 0.5 - 0.45 e^{2t} (closed form) crosses zero at t = ln(10/9)/2 = 0.053; the first output
    # past it is t = 0.1, where S = 0.5 - 0.45 e^{0.2} = -0.0496.
    assert "t = 0.1 " in sol.message and "-0.0496" in sol.message


def test_non_invariant_warns_and_still_propagates():
    """U = x^2 on dx = -x dt + dB is not invariant; E[U] must still be right:
    E[x^2](t) = m0^2 e^{-2t} + S0 e^{-2t} + (1 - e^{-2t})/2 (closed form)."""
    x = ca.SX.sym("x")
    sde = casmom.SDE(x, -x, ca.SX(1.0), invariants={"U": x**2})
    with pytest.warns(casmom.NotInvariantWarning, match="'U' is not an invariant"):
        system = casmom.MomentSystem(sde)
    t = np.linspace(0, 2, 5)
    sol = casmom.propagate(system, t, mean0=[1.5], cov0=0.2)
    e = np.exp(-2 * t)
    np.testing.assert_allclose(sol.invariants["U"].mean, 1.5**2 * e + 0.2 * e + (1 - e) / 2, rtol=1e-9)
    # Var of x^2 for x ~ N(m, s): 2 s^2 + 4 m^2 s (Gaussian; exact here since X stays Gaussian).
    m, s = sol.mean[:, 0], sol.cov[:, 0, 0]
    np.testing.assert_allclose(sol.invariants["U"].var, 2 * s**2 + 4 * m**2 * s, rtol=1e-8)


def test_json_and_npz_round_trip(tmp_path, rb):
    sol = casmom.propagate(rb, np.linspace(0, 5, 6), mean0=PAPER_CASE["mean0"], cov0=PAPER_CASE["cov0"])
    text = sol.to_json(tmp_path / "s.json")
    d = json.loads(text)
    assert set(d) >= {"t", "mean", "cov", "invariants", "meta"}
    assert set(d["invariants"]["K"]) == {"mean", "var", "second_moment"}
    assert d["meta"]["closure"]["name"] == "gaussian" and "casadi" in d["meta"]["versions"]
    back = casmom.Solution.from_json(tmp_path / "s.json")
    np.testing.assert_array_equal(back.cov, sol.cov)
    np.testing.assert_array_equal(back.invariants["H2"].var, sol.invariants["H2"].var)
    sol.to_npz(tmp_path / "s.npz")
    z = np.load(tmp_path / "s.npz")
    np.testing.assert_array_equal(z["invariants:K:mean"], sol.invariants["K"].mean)
    assert json.loads(str(z["meta"]))["status"] == "success"


def test_var_k_follows_its_rate_from_the_state_moments(rb):
    """d/dt Var K = tr(Q E[w w^T]) = tr(Q (Sigma + mu mu^T)) exactly (L(K^2) - 2 K L K =
    K_x^T D K_x with K_x = J w, D = J^-1 Q J^-1): the propagated Var K must equal the
    trapezoidal integral of that rate over the propagated mu, Sigma (trapezoid error
    O(dt^2), here < 1e-5 relative)."""
    t = np.linspace(0, 100, 2001)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the paper's case raises no warning at all ...
        # ... but the error estimate's: the Gaussian closure's Var w2 is 16.6 % off at t = 100
        # (docs/cumulant.md, against 4e5 Monte Carlo paths), which it rightly flags
        sol = casmom.propagate(rb, t, mean0=PAPER_CASE["mean0"], cov0=PAPER_CASE["cov0"], error_estimate=False)
    assert sol.success
    second = sol.cov + np.einsum("ti,tj->tij", sol.mean, sol.mean)
    rate = np.einsum("ii,tii->t", np.diag(PAPER_CASE["Q"]), second)
    integral = np.concatenate([[0.0], np.cumsum(0.5 * (rate[1:] + rate[:-1]) * np.diff(t))])
    var_k = sol.invariants["K"].var
    np.testing.assert_allclose(var_k - var_k[0], integral, rtol=1e-5, atol=1e-12)
    # and the reported second moment is E[K^2] = Var K + E[K]^2 (plumbing of the output)
    np.testing.assert_allclose(sol.invariants["K"].second_moment, var_k + sol.invariants["K"].mean ** 2, rtol=1e-14)


# -- realizability guard of cumulant closures, failures blamed on their cause ----------------
def _duffing():
    """x'' = -x - x^3 - 0.1 x' + 0.3 xi from x0 = (2, 0), cov0 = 0.05 I (benchmarks/calibrate_error.py)."""
    x = ca.SX.sym("x", 2)
    return casmom.SDE(x, ca.vertcat(x[1], -x[0] - x[0] ** 3 - 0.1 * x[1]), ca.vertcat(0, 0.3), state_names=("x", "v"))


def _hand_moment_matrix(m, names):
    """E[b b^T] for b = (1, zx, zv, zx^2, zx zv, zv^2), written out by hand from the packed
    central moments (a second implementation of CumulantSystem.moment_matrix_function)."""
    c = dict(zip(names, m, strict=True))

    def e(i, j):  # E[zx^i zv^j]
        if i + j == 0:
            return 1.0
        if i + j == 1:
            return 0.0
        if i + j == 2:
            return {(2, 0): c["cov[x,x]"], (1, 1): c["cov[x,v]"], (0, 2): c["cov[v,v]"]}[i, j]
        parts = (f"x^{i}" if i > 1 else "x" if i else "", f"v^{j}" if j > 1 else "v" if j else "")
        label = "*".join(p for p in parts if p)
        return c[f"central[{label}]"]

    basis = [(0, 0), (1, 0), (0, 1), (2, 0), (1, 1), (0, 2)]
    return np.array([[e(a[0] + b[0], a[1] + b[1]) for b in basis] for a in basis])


def test_cumulant_closure_not_realizable(capfd):
    """cumulant:4 on the large-amplitude Duffing oscillator: the tracked moments stop being those
    of any distribution (the moment matrix of the degree-2 monomials gets a negative eigenvalue),
    and CVODES fails much later (t = 7.7, with a message that used to blame the tolerances).
    Independent check: the same moment ODE integrated with scipy's DOP853 and the moment matrix
    assembled by hand has a negative eigenvalue at the reported time and none at the last
    returned one."""
    from scipy.integrate import solve_ivp

    system = casmom.make_system(_duffing(), "cumulant:4")
    t = np.round(np.linspace(0, 10, 101), 10)
    match = r"'cumulant:4' closure stopped being realizable at t = 1.3.*not the integrator"
    with pytest.warns(RuntimeWarning, match=match):
        sol = casmom.propagate(system, t, mean0=[2.0, 0.0], cov0=0.05 * np.eye(2), raise_on_failure=False)
    assert sol.status == "not_realizable" and sol.t[-1] == pytest.approx(1.2)
    assert "tolerances (rtol" not in sol.message
    with pytest.raises(casmom.IntegrationError, match="not_realizable|stopped being realizable") as ei:
        casmom.propagate(system, t, mean0=[2.0, 0.0], cov0=0.05 * np.eye(2))
    assert ei.value.solution.status == "not_realizable"
    m0 = casmom.initial_moments(system, [2.0, 0.0], 0.05 * np.eye(2))
    p = system.sde.flat_params(system.sde.resolve_params(None))
    ref = solve_ivp(lambda s, m: np.array(system.rhs(s, m, p)).ravel(), (0, 1.3), m0, method="DOP853",
                    t_eval=[1.2, 1.3], rtol=1e-11, atol=1e-13)
    lam = [np.linalg.eigvalsh(_hand_moment_matrix(ref.y[:, k], system.names))[0] for k in range(2)]
    assert lam[0] > 0 > lam[1]
    np.testing.assert_allclose(np.array(system.moment_matrix_function()(ref.y[:, 1])),
                               _hand_moment_matrix(ref.y[:, 1], system.names), rtol=1e-14)
    # CasADi's own printout ("rhs failed: ... Inf detected", the function dump) stays off stderr
    assert "rhs failed" not in capfd.readouterr().err


def test_compiled_per_output_tests_agree_with_the_virtual_machine_ones():
    """Cvodes(compiled=True) runs the realizability and covariance tests of every output as
    compiled C (``_compiled_checks``): second implementation of the vectorized CasADi ones.
    On the Duffing case of test_cumulant_closure_not_realizable (cumulant:4) both stop at the
    same output with the same message; on the rigid body's cumulant:4 (realizable throughout)
    both pass every output with identical moments."""
    from casmom.codegen.compiler import CompilerNotFoundError, find_compiler

    try:
        find_compiler()
    except CompilerNotFoundError:
        pytest.skip("no C compiler on this machine")
    system = casmom.make_system(_duffing(), "cumulant:4")
    t = np.round(np.linspace(0, 10, 101), 10)
    kw = dict(mean0=[2.0, 0.0], cov0=0.05 * np.eye(2), raise_on_failure=False, error_estimate=False)
    out = {}
    for compiled in (False, True):
        with pytest.warns(RuntimeWarning, match="stopped being realizable at t = 1.3"):
            out[compiled] = casmom.propagate(system, t, solver=casmom.Cvodes(compiled=compiled, reuse_compiled=False), **kw)
    assert out[True].status == out[False].status == "not_realizable"
    np.testing.assert_array_equal(out[True].t, out[False].t)
    assert out[True].message == out[False].message
    rb4 = casmom.make_system(rigid_body(), "cumulant:4")
    t = np.linspace(0, 100, 201)
    kw = dict(mean0=PAPER_CASE["mean0"], cov0=PAPER_CASE["cov0"], error_estimate=False)
    a = casmom.propagate(rb4, t, solver=casmom.Cvodes(compiled=True), **kw)
    b = casmom.propagate(rb4, t, solver=casmom.Cvodes(compiled=False), **kw)
    assert a.success and b.success and len(a.t) == len(b.t) == 201
    np.testing.assert_allclose(a.cov, b.cov, rtol=1e-9, atol=1e-20)


def test_realizable_cumulant_solve_passes_the_guard():
    """dx = -x^3 dt + dB from N(0, 9): the cumulant:4 moments stay realizable, and settle at the
    closed hierarchy's fixed point (closed form): with odd moments 0, c2' = 1 - 2 c4,
    c4' = 6 c2 - 4 c6 and the neglect of the sixth cumulant c6 = 15 c2 c4 - 30 c2^3, so c4 = 1/2
    and 120 c2^3 = 24 c2: c2 = 1/sqrt(5)."""
    x = ca.SX.sym("x")
    sde = casmom.SDE(x, -x**3, ca.SX(1.0))
    sol = casmom.propagate(sde, np.linspace(0, 10, 101), mean0=[0.0], cov0=9.0, closure="cumulant:4")
    assert sol.success
    assert sol.cov[-1, 0, 0] == pytest.approx(1 / np.sqrt(5), rel=1e-6)


def test_cumulant_covariance_loss_is_not_realizable():
    """cumulant:3 on the same Duffing case: the covariance itself loses PSD (its only
    realizability test) -- reported as not_realizable naming the closure."""
    match = r"'cumulant:3' closure stopped being realizable.*covariance has a negative"
    with pytest.warns(RuntimeWarning, match=match):
        sol = casmom.propagate(_duffing(), np.linspace(0, 10, 101), mean0=[2.0, 0.0], cov0=0.05 * np.eye(2),
                               closure="cumulant:3", raise_on_failure=False, error_estimate=False)
    assert sol.status == "not_realizable"
    assert np.linalg.eigvalsh(sol.cov).min() >= -1e-12  # what is returned is up to the last good output


def test_concurrent_solves_on_one_system_agree(rb):
    """propagate from several threads at once on one system (one shared plan and buffer): every
    result equals the sequential one, and sys.stderr is restored."""
    import sys
    from concurrent.futures import ThreadPoolExecutor

    t = np.linspace(0, 10, 101)
    params = [{"J": [10.0, 12.0 + k, 14.0]} for k in range(8)]
    kw = dict(mean0=PAPER_CASE["mean0"], cov0=PAPER_CASE["cov0"], error_estimate=False)
    seq = [casmom.propagate(rb, t, params=p, **kw).cov for p in params]
    err = sys.stderr
    with ThreadPoolExecutor(4) as pool:
        par = list(pool.map(lambda p: casmom.propagate(rb, t, params=p, **kw).cov, params))
    assert sys.stderr is err
    for a, b in zip(seq, par, strict=True):
        np.testing.assert_array_equal(a, b)


def test_realizability_test_on_packed_rows_equals_the_eigenvalue_test():
    """Second implementation: the fast test (an elementwise LDL^T of the moment matrix selected
    from the packed rows) against the eigenvalues of the normalized matrices built by
    CumulantSystem.moment_matrix_function, on cumulant:4 moments of the rigid body perturbed at
    random (about half of them unrealizable), away from the boundary (|lambda_min| > 1e-6)."""
    from casmom import realizability as rz

    system = casmom.make_system(rigid_body(), "cumulant:4")
    t = np.linspace(0, 50, 51)
    sol = casmom.propagate(system, t, mean0=PAPER_CASE["mean0"], cov0=PAPER_CASE["cov0"], error_estimate=False)
    assert sol.success
    m = casmom.initial_moments(system, PAPER_CASE["mean0"], PAPER_CASE["cov0"])
    rng = np.random.default_rng(5)
    M = m[:, None] * (1 + 0.4 * rng.standard_normal((m.size, 400)))
    fun = system.moment_matrix_function()
    index = rz.selection_index(fun, system.size)
    assert index is not None
    R = np.moveaxis(np.array(fun.map(M.shape[1])(M)).reshape(10, 10, -1, order="F"), -1, 0)
    ok_eig, lam = rz.realizable_np(R, 1e-14, 1e-10)
    ok_rows = rz.realizable_rows(M, index, 1e-14, 1e-10)
    # the version the solve runs inside its CasADi call, vectorized over the columns
    Mx = ca.MX.sym("M", *M.shape)
    in_solve = rz.moment_matrix_passes(rz.moment_matrix_entries(Mx, index), 10, 1e-14, 1e-10, rz.CASADI)
    ok_mx = np.array(ca.Function("real", [Mx], [in_solve])(M)).ravel() == 1
    ok_mx &= np.isfinite(M).all(axis=0)  # the finiteness half, which the plan adds in numpy
    clear = np.abs(lam) > 1e-6
    assert 0.2 < ok_eig[clear].mean() < 0.8
    np.testing.assert_array_equal(ok_rows[clear], ok_eig[clear])
    np.testing.assert_array_equal(ok_mx, ok_rows)
    M[3, 7] = np.nan  # a NaN moment of the moment matrix fails its output time in both
    assert not rz.realizable_rows(M, index, 1e-14, 1e-10)[7]
    assert float(ca.Function("real", [Mx], [in_solve])(M)[7]) == 0


@pytest.mark.parametrize("n", [1, 2, 3, 5])
def test_the_in_solve_covariance_test_agrees_with_the_eigenvalues(n):
    """Second implementation: the covariance test the solve runs in its CasADi call
    (``covariance_passes`` on MX rows, an LDL^T of S + tau/2 I vectorized over the output times) and
    its numpy twin (``psd_fast``) against numpy's eigenvalues, on random covariance trajectories
    packed as a MomentSystem packs them (upper triangle after the mean): positive definite ones
    pass; one indefinite or NaN matrix among 50 fails (tau, of order 1e-13 here, does not rescue
    an eigenvalue of -0.1)."""
    from casmom import realizability as rz

    rng = np.random.default_rng(n)
    tri = [(i, j) for j in range(n) for i in range(j + 1)]
    idx = np.empty((n, n), dtype=np.intp)
    for k, (i, j) in enumerate(tri):
        idx[i, j] = idx[j, i] = n + k
    Mx = ca.MX.sym("M", n + len(tri), 50)
    in_solve = ca.mmin(rz.covariance_passes(rz.covariance_entries(Mx, idx), n, 1e-14, 1e-10, rz.CASADI))
    fmx = ca.Function("psd", [Mx], [in_solve])
    for case in ("pd", "indefinite", "nan"):
        A = rng.standard_normal((50, n, n))
        C = A @ A.transpose(0, 2, 1) + 0.1 * np.eye(n)
        if case == "indefinite":
            C[17] -= (np.linalg.eigvalsh(C[17])[-1] + 0.1) * np.eye(n)  # every eigenvalue now negative
        if case == "nan":
            C[31, 0, n - 1] = C[31, n - 1, 0] = np.nan
        M = np.zeros((n + len(tri), 50))
        for k, (i, j) in enumerate(tri):
            M[n + k] = C[:, i, j]
        with np.errstate(invalid="ignore"):
            want = case == "pd" and bool((np.linalg.eigvalsh(C)[:, 0] > 0).all())
        assert want == (case == "pd")
        assert (float(fmx(M)) == 1) == want
        assert rz.psd_fast(M, idx, 1e-14, 1e-10) == want


def test_large_systems_integrate_without_the_symbolic_jacobian_to_the_same_numbers():
    """The Jacobian-free integrator (an MX call with finite-difference derivatives, which
    casmom.solver.integrator builds where Cvodes.jacobian_free says so: above JACOBIAN_FREE_MIN_INSTRUCTIONS
    with Adams and functional iteration) integrates to the same numbers as the SX expressions, on the
    Ornstein-Uhlenbeck model n = 16 (26k instructions); and propagate's solution there
    matches the exact linear moments (mean e^{At} mu0, covariance by the Lyapunov ODE
    integrated at rtol 1e-12 by scipy) to 1e-7."""
    from scipy.integrate import solve_ivp

    from casmom.solver import integrator

    n = 16
    system = casmom.MomentSystem(ornstein_uhlenbeck(n), "gaussian")
    adams = casmom.Cvodes(rtol=1e-10, atol=1e-12)
    assert adams.jacobian_free(system.rhs) and not casmom.Cvodes(method="bdf").jacobian_free(system.rhs)
    assert not adams.jacobian_free(casmom.MomentSystem(rigid_body(), "gaussian").rhs)
    p = system.sde.flat_params(system.sde.resolve_params(None))
    m0 = casmom.initial_moments(system, np.ones(n), 0.1 * np.eye(n))
    a = ca.integrator("a", "cvodes", system.dae(), 0.0, [1.0, 2.0], adams.options())(x0=m0, p=p)["xf"]
    free = integrator("b", system.rhs, adams, [1.0, 2.0], t0=0.0)
    b = free(x0=m0, p=p)["xf"]
    np.testing.assert_array_equal(np.array(a), np.array(b))
    t = np.linspace(0.0, 2.0, 5)
    sol = casmom.propagate(system, t, mean0=np.ones(n), cov0=0.1 * np.eye(n), error_estimate=False,
                           solver=casmom.Cvodes(rtol=1e-10, atol=1e-12))
    x, pp = system.sde.state, system.sde.param_vector
    drift = ca.Function("drift", [x, pp], [ca.jacobian(system.sde.drift, x)])
    A = np.array(drift(np.zeros(n), p), dtype=float)
    G = ca.Function("G", [system.sde.state, system.sde.param_vector], [system.sde.diffusion_matrix])
    D = np.array(G(np.zeros(n), p), dtype=float)

    def lyap(_, y):
        S = y.reshape(n, n)
        return (A @ S + S @ A.T + D).ravel()

    ref = solve_ivp(lyap, (0.0, 2.0), (0.1 * np.eye(n)).ravel(), t_eval=t, rtol=1e-12, atol=1e-14, method="DOP853")
    for k in range(len(t)):
        np.testing.assert_allclose(sol.cov[k], ref.y[:, k].reshape(n, n), rtol=1e-7, atol=1e-9)
        np.testing.assert_allclose(sol.mean[k], expm_mean(A, t[k]), rtol=1e-7, atol=1e-12)


def expm_mean(A, t):
    from scipy.linalg import expm

    return expm(A * t) @ np.ones(A.shape[0])


@pytest.mark.parametrize("closure", ["lognormal", "gamma"])
def test_a_positive_closure_leaving_its_domain_is_not_realizable(closure):
    """dx = (-1 - x - 0.1 x^2) dt + 0.1 dB from N(1, 0.01): the mean reaches 0 near t = 0.7 (its
    noise-free flow from 1 does: dx/dt <= -1 while x > 0), where the log-normal and gamma laws stop
    existing. The solve ends with status 'not_realizable' at the first output outside the
    closure's domain (or, when CVODES stops inside the step where the boundary is crossed, there),
    with a message naming the closure and the positive mean -- never the tolerances -- and the
    solution up to there, every returned mean positive. The valid twin: the same closure from
    N(1, 0.01) on t = 0..0.5 succeeds."""
    x = ca.SX.sym("x")
    sde = casmom.SDE(x, -1 - x - 0.1 * x**2, ca.SX(0.1))
    t = np.linspace(0.0, 3.0, 31)
    with pytest.warns((casmom.NotRealizableWarning, RuntimeWarning)):
        sol = casmom.propagate(sde, t, mean0=[1.0], cov0=0.01, closure=closure, raise_on_failure=False)
    assert sol.status == "not_realizable"
    assert f"'{closure}' closure" in sol.message and "positive mean" in sol.message
    assert "may be too tight" not in sol.message  # the old diagnosis blamed the tolerances
    assert np.all(sol.mean > 0) and 0.5 <= sol.t[-1] < 0.75
    ok = casmom.propagate(sde, t[:6], mean0=[1.0], cov0=0.01, closure=closure, error_estimate=False)
    assert ok.success and np.all(ok.mean > 0)
    with pytest.raises(ValueError, match=f"outside the domain of the '{closure}' closure"):
        casmom.propagate(sde, t, mean0=[-1.0], cov0=0.01, closure=closure)


def test_the_growth_guard_stops_the_j2_linearized_escape():
    """The two-body problem with J2 (casmom.models.two_body_j2, its default case): the
    linearized closure's moment ODE escapes to infinity near t = 8.9 (its largest moment goes
    from about 4 to 1e17 in a fraction of a time unit; issue 27). The solve reports the finite
    escape with the time, stopped by the growth guard -- not after CVODES ran out of steps --
    and returns the moments up to the last output time before it."""
    from casmom.models import MODELS

    case = MODELS["two-body-j2"]
    t = np.linspace(0.0, case.t_final, int(round(case.t_final / case.dt_out)) + 1)
    with pytest.warns(casmom.NotInvariantWarning):
        system = casmom.make_system(case.factory(), "linearized")
    with pytest.raises(casmom.IntegrationError, match="finite escape") as ei:
        casmom.propagate(system, t, mean0=case.mean0, cov0=case.cov0, error_estimate=False)
    msg = str(ei.value)
    assert "growth guard" in msg and "max_num_steps" not in msg
    assert 8.0 <= ei.value.solution.t[-1] < 9.0


def test_buffered_call_gives_an_ordinary_calls_numbers_and_raises_as_it_does():
    """BufferedCall (the mixture's probes and components): dense and sparse outputs equal to an
    ordinary call's, outputs that do not alias between calls, a CVODES failure raised as
    RuntimeError (as the ordinary call raises it), a wrong argument count named."""
    from casmom.solver import BufferedCall

    x, p = ca.SX.sym("x", 2), ca.SX.sym("p")
    f = ca.Function("f", [x, p], [p * x, ca.jacobian(ca.vertcat(x[1], x[0] ** 2), x)])  # a sparse Jacobian
    call = BufferedCall(f, [0, 1], [0, 1])
    y, J = call(np.array([3.0, 1.0]), [2.0])
    assert np.array_equal(y, np.asarray(f(ca.DM([3.0, 1.0]), 2.0)[0]))
    assert np.array_equal(J, np.array([[0.0, 1.0], [6.0, 0.0]]))
    y2, _ = call(np.array([1.0, 1.0]), [1.0])
    assert y.ravel().tolist() == [6.0, 2.0] and y2.ravel().tolist() == [1.0, 1.0]
    with pytest.raises(TypeError, match="takes 2 inputs"):
        call(np.zeros(2))
    m = ca.SX.sym("m")
    cv = ca.integrator("decay", "cvodes", {"x": m, "p": p, "ode": -p * m}, 0.0, 1.0,
                       {"regularity_check": True, "disable_internal_warnings": True})
    step = BufferedCall(cv, ["x0", "p"], ["xf"])
    out = step([1.0], [1.0])[0][0, 0]
    assert out == float(cv(x0=1.0, p=1.0)["xf"]) and np.isclose(out, np.exp(-1.0), rtol=1e-4)
    with casmom.solver.captured_printout(), pytest.raises(RuntimeError):
        step([1.0], [float("nan")])
