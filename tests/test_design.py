"""casmom.design: the moment solution as a differentiable CasADi Function, and the chance
bounds built on it.  Expected numbers come from closed forms (E[K] of the rigid body, the
casadi#4383 reproduction, Cantelli's extremal two-point law), the exact linear solution
(tests/exact.py), central finite differences of single propagate calls, and propagate itself
(the same moments through the other entry point)."""

import casadi as ca
import numpy as np
import pytest
from exact import linear_moments

import casmom
from casmom import SDE, Cvodes, Param, moment_function, propagate
from casmom.bounds import RateBound
from casmom.design import (
    cantelli_lower,
    cantelli_margin,
    cantelli_upper,
    energy_variance_bounds,
    output_names,
    param_vector,
    rate_bound,
)
from casmom.models import ornstein_uhlenbeck, rigid_body
from casmom.models.rigid_body import PAPER_CASE
from casmom.moments import make_system

J0, Q0 = PAPER_CASE["J"], PAPER_CASE["Q"]
MEAN0, COV0 = PAPER_CASE["mean0"], PAPER_CASE["cov0"]
P0 = np.concatenate([J0, Q0])


@pytest.fixture(scope="module")
def rb():
    return make_system(rigid_body(), "gaussian")


def _dm(x):
    return np.array(x, dtype=float)


# -- the values -------------------------------------------------------------------------------
def test_outputs_equal_propagate(rb):
    # Second entry point: propagate integrates the same right-hand side with the same solver.
    t = np.linspace(0.0, 100.0, 11)
    F = moment_function(rb, t)
    assert F.name_in() == ["mean0", "cov0", "p"]
    assert F.name_out() == ["mean", "cov", "K_mean", "K_var", "H2_mean", "H2_var"]
    out = dict(zip(F.name_out(), F(MEAN0, COV0, P0), strict=True))
    sol = propagate(rb, t, mean0=MEAN0, cov0=COV0, error_estimate=False)
    np.testing.assert_allclose(_dm(out["mean"]).T, sol.mean, rtol=1e-10, atol=1e-18)
    np.testing.assert_allclose(_dm(out["cov"]).T.reshape(-1, 3, 3), sol.cov, rtol=1e-10, atol=1e-18)
    for u in ("K", "H2"):
        np.testing.assert_allclose(_dm(out[f"{u}_mean"]).ravel(), sol.invariants[u].mean, rtol=1e-10)
        np.testing.assert_allclose(_dm(out[f"{u}_var"]).ravel(), sol.invariants[u].var, rtol=1e-10)


def test_linear_sde_moments_and_matrix_parameter_order_are_exact():
    # Exact linear solution (tests/exact.py); p stacks A, B, Q each column-major, so p[2] is A[0,1].
    A = np.array([[-1.0, 0.4], [-0.3, -0.5]])
    sde = ornstein_uhlenbeck(2, A=A)
    t = np.array([0.0, 0.5, 2.0])
    m0, S0 = np.array([1.0, -0.5]), np.array([[0.2, 0.05], [0.05, 0.1]])
    F = moment_function(sde, t, outputs=["mean", "cov"], solver=Cvodes(rtol=1e-12, atol=1e-16))
    p = param_vector(sde)
    assert p[2] == A[0, 1] and p[1] == A[1, 0]
    mean, cov = F(m0, S0, p)
    ref_m, ref_c = linear_moments(A, np.eye(2), np.eye(2), m0, S0, t)
    np.testing.assert_allclose(_dm(mean).T, ref_m, rtol=1e-9, atol=1e-13)
    np.testing.assert_allclose(_dm(cov).T.reshape(-1, 2, 2), ref_c, rtol=1e-9, atol=1e-13)
    # d cov(2) / d A[0,1]: central differences (h = 1e-5) of the exact solution.
    P = ca.MX.sym("p", p.size)
    dcov = ca.Function("d", [P], [ca.jacobian(F(m0, S0, P)[1][:, -1], P)])(p)[:, 2]
    h = 1e-5
    Ap, Am = A.copy(), A.copy()
    Ap[0, 1] += h
    Am[0, 1] -= h
    fd = (linear_moments(Ap, np.eye(2), np.eye(2), m0, S0, [2.0])[1][0]
          - linear_moments(Am, np.eye(2), np.eye(2), m0, S0, [2.0])[1][0]) / (2 * h)
    np.testing.assert_allclose(_dm(dcov).reshape(2, 2), fd, rtol=1e-7, atol=1e-11)


# -- the derivatives ----------------------------------------------------------------------------
def test_kinetic_energy_mean_gradient_closed_form_reverse_equals_forward(rb):
    # d/dt E[K] = 1/2 sum_i Q_i / J_i exactly, E[K](0) = 1/2 sum_i J_i (mu_i^2 + S_ii), so at T:
    #   dE[K]/dJ_i = (mu_i^2 + S_ii)/2 - T Q_i / (2 J_i^2),  dE[K]/dQ_i = T / (2 J_i).
    # One output, six inputs: ca.jacobian takes reverse mode (CVODES' adjoint), the case of casadi#4383.
    T = 100.0
    F = moment_function(rb, [0.0, T], outputs=["K_mean"], solver=Cvodes(rtol=1e-12, atol=1e-16))
    P = ca.MX.sym("p", 6)
    y = F(MEAN0, COV0, P)[-1]
    expected = np.concatenate([(MEAN0**2 + np.diag(COV0)) / 2 - T * Q0 / (2 * J0**2), T / (2 * J0)])
    reverse = _dm(ca.Function("r", [P], [ca.jacobian(y, P)])(P0)).ravel()
    adjoint = _dm(ca.Function("a", [P], [ca.jtimes(y, P, ca.DM.ones(1, 1), True)])(P0)).ravel()
    forward = _dm(ca.Function("f", [P], [ca.jtimes(y, P, ca.DM.eye(6))])(P0)).ravel()
    np.testing.assert_allclose(reverse, expected, rtol=1e-9)
    np.testing.assert_allclose(adjoint, expected, rtol=1e-9)
    np.testing.assert_allclose(forward, expected, rtol=1e-9)


def _issue_sde():
    """casadi#4383's reproduction as an SDE (as in test_sensitivity): the mean solves
    dx/dt = a (1 - t) + (b + c) t, x(0) = 0, so x(1) = (a + b + c) / 2."""
    x, t = ca.SX.sym("x"), ca.SX.sym("t")
    a, b, c = (ca.SX.sym(v) for v in "abc")
    return SDE(state=x, drift=a * (1 - t) + (b + c) * t, diffusion=ca.SX(0.1), time=t,
               params=(Param("a", a, 1.0), Param("b", b, 1.0), Param("c", c, 1.0)), name="issue-4383")


def test_issue_4383_reverse_mode_and_hessian_are_right():
    # Closed form: dx(1)/d(a,b,c) = (1/2, 1/2, 1/2); d^2 x(1)^2 / dp^2 = 2 (1/2)(1/2) = 1/2 everywhere.
    # Plain CasADi gives [0.768, 0.232, 0.232] here (test_sensitivity.py keeps that evidence).
    F = moment_function(_issue_sde(), [0.0, 1.0], outputs=["mean"], solver=Cvodes(rtol=1e-12, atol=1e-14))
    P = ca.MX.sym("p", 3)
    x1 = F(0.0, 0.0, P)[-1]
    jac = _dm(ca.Function("j", [P], [ca.jacobian(x1, P)])([1, 1, 1])).ravel()
    np.testing.assert_allclose(jac, [0.5, 0.5, 0.5], rtol=1e-9)
    hess = _dm(ca.Function("h", [P], [ca.hessian(x1**2, P)[0]])([1, 1, 1]))
    np.testing.assert_allclose(hess, np.full((3, 3), 0.5), rtol=1e-8)


# Central-difference steps of test_sensitivity.py (truncation error near 1e-8 relative there).
STEPS = np.array([1e-3] * 3 + [1e-6] * 3)


def _propagate_outputs(system, p, T, solver):
    sol = propagate(system, [0.0, T], mean0=MEAN0, cov0=COV0, params={"J": p[:3], "Q": p[3:]}, solver=solver,
                    error_estimate=False)
    return np.array([sol.invariants["K"].var[-1], np.diag(sol.cov[-1]) @ [1.0, 2.0, 3.0]])


def central_differences(system, T, solver, steps=STEPS):
    """d(Var K(T), sum_i i Var w_i(T)) / dp by central differences of propagate, step h and h/2
    combined by Richardson extrapolation ((4 D(h/2) - D(h)) / 3: truncation O(h^4)); dVar K/dJ_2 is
    1e-3 of the other entries, and the plain O(h^2) difference is off by 3e-6 relative there."""
    fd = np.empty((2, len(P0)))
    for i, h in enumerate(steps):
        d = []
        for step in (h, h / 2):
            e = np.zeros(len(P0))
            e[i] = step
            d.append((_propagate_outputs(system, P0 + e, T, solver) - _propagate_outputs(system, P0 - e, T, solver))
                     / (2 * step))
        fd[:, i] = (4 * d[1] - d[0]) / 3
    return fd


def test_gradient_of_var_K_matches_central_differences_of_propagate(rb):
    # Provenance: central differences of single propagate calls, every parameter of the paper's case;
    # reverse mode (2 outputs, 6 inputs: ca.jacobian takes the adjoint).
    T, tight = 100.0, Cvodes(rtol=1e-12, atol=1e-18)
    F = moment_function(rb, [0.0, T], outputs=["K_var", "cov"], solver=tight)
    P = ca.MX.sym("p", 6)
    var_K, cov = F(MEAN0, COV0, P)
    weighted = ca.dot(ca.DM([1.0, 2.0, 3.0]), cov[[0, 4, 8], -1])  # a weighted sum of state variances
    g = _dm(ca.Function("g", [P], [ca.jacobian(ca.vertcat(var_K[-1], weighted), P)])(P0))
    fd = central_differences(rb, T, tight)
    np.testing.assert_allclose(g, fd, rtol=1e-7)


def test_hessian_is_symmetric_and_matches_differences_of_the_gradient(rb):
    # Provenance: central differences (h = 1e-3) of the first derivatives, themselves checked against
    # propagate above; the Hessian comes from forward-over-adjoint sensitivities.
    F = moment_function(rb, [0.0, 50.0], outputs=["K_var"])
    J = ca.MX.sym("J", 3)
    y = F(MEAN0, COV0, param_vector(rb, {"J": J}))[-1]
    H = _dm(ca.Function("H", [J], [ca.hessian(y, J)[0]])(J0))
    g = ca.Function("g", [J], [ca.gradient(y, J)])
    h = 1e-3
    fd = np.column_stack([(_dm(g(J0 + h * e)) - _dm(g(J0 - h * e))).ravel() / (2 * h) for e in np.eye(3)])
    np.testing.assert_allclose(H, H.T, rtol=1e-8, atol=1e-14)
    np.testing.assert_allclose(H, fd, rtol=1e-5, atol=1e-6 * np.abs(H).max())


def test_composes_with_sx_and_inside_nlpsol(rb):
    # As an SX expression: the same number as the numeric call.
    F = moment_function(rb, [0.0, 100.0], outputs=["K_var"])
    J = ca.SX.sym("J", 3)
    f = ca.Function("f", [J], [F(MEAN0, COV0, param_vector(rb, {"J": J}))[-1]])
    assert float(f(J0)) == pytest.approx(float(F(MEAN0, COV0, P0)[-1]), rel=1e-12)
    # Inside IPOPT: with J fixed by its bounds the only feasible point is returned, and its objective.
    Jm = ca.MX.sym("J", 3)
    nlp = {"x": Jm, "f": 1e3 * F(MEAN0, COV0, param_vector(rb, {"J": Jm}))[-1]}
    solver = ca.nlpsol("s", "ipopt", nlp, {"ipopt.print_level": 0, "print_time": False,
                                           "ipopt.hessian_approximation": "limited-memory"})
    res = solver(x0=J0, lbx=J0, ubx=J0)
    assert float(res["f"]) == pytest.approx(1e3 * float(F(MEAN0, COV0, P0)[-1]), rel=1e-10)


# -- bad input ------------------------------------------------------------------------------------
def test_mixture_closure_is_refused_with_what_to_use():
    with pytest.raises(ValueError, match=r"moment_function needs a closure whose solve is one CVODES.*propagate"):
        moment_function(rigid_body(), [0.0, 1.0], closure="mixture")


def test_bad_arguments_name_the_value_and_the_fix(rb):
    with pytest.raises(ValueError, match=r"unknown moment_function output 'K\.var' \(write 'K_var'\)"):
        moment_function(rb, [0.0, 1.0], outputs=["K.var"])
    with pytest.raises(ValueError, match="outputs is empty"):
        moment_function(rb, [0.0, 1.0], outputs=[])
    with pytest.raises(ValueError, match=r"strictly increasing; t\[0\] = 1.0 >= t\[1\] = 0.0"):
        moment_function(rb, [1.0, 0.0])
    with pytest.raises(TypeError, match=r"solver must be casmom.Cvodes"):
        moment_function(rb, [0.0, 1.0], solver={"rtol": 1e-6})
    with pytest.raises(ValueError, match=r"parameter 'J': expected an expression of shape \(3, 1\), got \(2, 1\)"):
        param_vector(rb, {"J": ca.MX.sym("J", 2)})
    with pytest.raises(ValueError, match=r"unknown parameter\(s\) \['j'\]"):
        param_vector(rb, {"j": ca.MX.sym("J", 3)})
    with pytest.raises(ValueError, match=r"parameter 'J' must be > 0"):
        param_vector(rb, {"J": [1.0, -1.0, 1.0], "Q": ca.MX.sym("Q", 3)})
    with pytest.raises(TypeError, match="mix SX and MX"):
        param_vector(rb, {"J": ca.MX.sym("J", 3), "Q": ca.SX.sym("Q", 3)})
    # The Function itself: CasADi's own shape check names the input and the expected shape.
    F = moment_function(rb, [0.0, 1.0], outputs=["K_var"])
    with pytest.raises(RuntimeError, match=r"Input 0 \(mean0\) has mismatching shape. Got 2-by-1"):
        F([0.02, 0.02], COV0, P0)


def test_output_names_cover_quadratures_and_second_moments():
    sde = _brownian_with_rate_bound()
    assert output_names(make_system(sde)) == ("mean", "cov", "U_mean", "U_var", "U_second_moment", "U_bound")


# -- the compiled path ----------------------------------------------------------------------------
def test_compiled_moment_function_equals_the_virtual_machine_to_second_order(rb):
    # Second implementation: the same function in CasADi's virtual machine; the compiled library
    # performs the same operations (first derivatives from its compiled Jacobian, second ones
    # from the symbolic Jacobian of the Jacobian).
    pytest.importorskip("casmom.codegen.compiler").find_compiler()
    t = [0.0, 50.0, 100.0]
    system = make_system(rigid_body(), "gaussian")  # a fresh cache: nothing compiled yet
    vm = moment_function(system, t, outputs=["K_var", "cov"], solver=Cvodes(reuse_compiled=False))
    cc = moment_function(system, t, outputs=["K_var", "cov"], solver=Cvodes(compiled=True))
    assert None in system.cache.compiled  # the library propagate and the sweep use
    J = ca.MX.sym("J", 3)
    p = param_vector(system, {"J": J})
    ys = [F(MEAN0, COV0, p)[0][-1] for F in (vm, cc)]
    for what in ("value", "reverse", "forward", "hessian"):
        got = []
        for y in ys:
            expr = {"value": y, "reverse": ca.jacobian(y, J), "forward": ca.jtimes(y, J, ca.DM.eye(3)),
                    "hessian": ca.hessian(y, J)[0]}[what]
            got.append(_dm(ca.Function("e", [J], [expr])(J0)))
        # both solves are error-controlled at rtol 1e-10; a different rounding moves the adaptive
        # steps, so entries agree to about that on the scale of the largest (dVar K/dJ_2 is 1e-3 of it)
        np.testing.assert_allclose(got[1], got[0], rtol=1e-9, atol=1e-9 * np.abs(got[0]).max(), err_msg=what)


def test_compiled_when_it_pays_rule(rb, monkeypatch):
    # The decision alone (casmom.solver): no compilation ever; compiled only where this process
    # holds the library (the key None of compiled_rhs) and the rhs is above the threshold.
    import importlib

    solver_module = importlib.import_module("casmom.solver")
    decide = solver_module.compiled_when_it_pays
    held = {None: object()}
    n = rb.rhs.n_instructions()
    monkeypatch.setattr(solver_module, "REUSE_COMPILED_MIN_INSTRUCTIONS", n)
    assert decide(rb.rhs, Cvodes(), held).compiled is True
    assert decide(rb.rhs, Cvodes(), {}).compiled is False
    assert decide(rb.rhs, Cvodes(reuse_compiled=False), held).compiled is False
    assert decide(rb.rhs, Cvodes(compiled=True), {}).compiled is True
    monkeypatch.setattr(solver_module, "REUSE_COMPILED_MIN_INSTRUCTIONS", n + 1)
    assert decide(rb.rhs, Cvodes(), held).compiled is False
    with pytest.raises(TypeError, match=r"Cvodes\(reuse_compiled=...\) must be True or False, got 'yes'"):
        Cvodes(reuse_compiled="yes")


def test_propagate_reuses_the_compiled_rhs_a_moment_function_compiled(monkeypatch):
    # After a compiled moment function, propagate's default Cvodes() integrates with the held
    # library (the solver its integrator gets says compiled), with the numbers of the VM.
    pytest.importorskip("casmom.codegen.compiler").find_compiler()
    import importlib

    monkeypatch.setattr(importlib.import_module("casmom.solver"), "REUSE_COMPILED_MIN_INSTRUCTIONS", 0)
    propagate_module = importlib.import_module("casmom.propagate")
    seen = []

    def spy(name, rhs, solver, *args, **kwargs):
        seen.append(solver.compiled)
        return casmom.solver.integrator(name, rhs, solver, *args, **kwargs)

    monkeypatch.setattr(propagate_module, "integrator", spy)
    system = make_system(rigid_body(), "gaussian")
    t = np.linspace(0.0, 100.0, 11)
    kw = dict(mean0=MEAN0, cov0=COV0, error_estimate=False)
    vm = propagate(system, t, solver=Cvodes(reuse_compiled=False), **kw)
    moment_function(system, t, solver=Cvodes(compiled=True))
    sol = propagate(system, t, **kw)
    # a solve plan is built once per (grid, solver): another key, the same settings
    forced_vm = propagate(system, t, solver=Cvodes(reuse_compiled=False, max_num_steps=100_001), **kw)
    assert seen == [False, True, False]
    np.testing.assert_allclose(sol.cov, vm.cov, rtol=1e-12, atol=1e-22)
    np.testing.assert_array_equal(forced_vm.cov, vm.cov)


# -- chance bounds ------------------------------------------------------------------------------
def test_cantelli_is_attained_by_its_two_point_law():
    # U = mu + lam w.p. s2/(s2 + lam^2), mu - s2/lam otherwise: mean mu, variance s2, and
    # P(U >= mu + lam) equals Cantelli's bound exactly (the inequality is sharp).
    mu, s2, lam = 1.5, 0.3, 0.8
    w = s2 / (s2 + lam**2)
    values, probs = np.array([mu + lam, mu - s2 / lam]), np.array([w, 1 - w])
    assert probs @ values == pytest.approx(mu) and probs @ (values - mu) ** 2 == pytest.approx(s2)
    assert float(cantelli_upper(mu, s2, mu + lam)) == pytest.approx(w, rel=1e-14)
    assert float(cantelli_lower(-mu, s2, -mu - lam)) == pytest.approx(w, rel=1e-14)  # the mirror law
    assert float(cantelli_upper(mu, s2, mu - 0.1)) == 1.0 and float(cantelli_lower(mu, s2, mu + 0.1)) == 1.0
    m, v, u = ca.SX.sym("m"), ca.SX.sym("v"), ca.SX.sym("u")
    assert float(ca.Function("c", [m, v, u], [cantelli_upper(m, v, u)])(mu, s2, mu + lam)) == pytest.approx(w)


def test_cantelli_margin_is_nonpositive_exactly_where_the_bound_is_below_alpha():
    rng = np.random.default_rng(3)
    mean, var, u = rng.normal(size=2000), rng.uniform(0.01, 2, 2000), rng.normal(size=2000)
    for alpha in (0.01, 0.2, 0.5):
        g = cantelli_margin(mean, var, u, alpha)
        bound = cantelli_upper(mean, var, u)
        keep = np.abs(bound - alpha) > 1e-9  # away from the boundary, where rounding decides
        np.testing.assert_array_equal((g <= 0)[keep], (bound <= alpha)[keep])
    with pytest.raises(ValueError, match=r"alpha=...\) must be a probability in \(0, 1\), e.g. 0.05, got 1.5"):
        cantelli_margin(0.0, 1.0, 1.0, 1.5)


def test_energy_variance_bounds_are_exact_for_an_isotropic_body_and_hold_on_the_paper_case():
    # J = j I, Q = q I: the drift vanishes (w x J w = 0), the Gaussian closure is exact, and both
    # bounds equal Var K; on the paper's case propagate's Var K lies between them.
    t = np.linspace(0.0, 100.0, 11)
    for J, Q in ((np.full(3, 12.0), np.full(3, 0.003)), (J0, Q0)):
        sol = propagate(rigid_body(J=J, Q=Q), t, mean0=MEAN0, cov0=COV0, error_estimate=False)
        K = sol.invariants["K"]
        lo, hi = energy_variance_bounds(K.mean, K.var, t, J, Q)
        if J[0] == J[1]:
            np.testing.assert_allclose(lo, K.var, rtol=1e-9)
            np.testing.assert_allclose(hi, K.var, rtol=1e-9)
        else:
            assert np.all(lo <= K.var) and np.all(K.var <= hi) and hi[-1] > 1.5 * lo[-1]
        # the CasADi form, with the inertias as a design variable: the same numbers
        Js = ca.SX.sym("J", 3)
        f = ca.Function("b", [Js], list(energy_variance_bounds(ca.DM(K.mean).T, ca.DM(K.var).T, t, Js, Q)))
        np.testing.assert_allclose(_dm(f(J)[1]).ravel(), hi, rtol=1e-12)


def _brownian_with_rate_bound():
    """dx = dB in the plane, E[dB dB^T] = diag(q): U = |x|^2 (L U = tr Q), L(U^2) = 2 U tr Q +
    4 x^T Q x, so (2 tr Q + 4 q_min) U <= L(U^2) <= (2 tr Q + 4 q_max) U: a RateBound on E[U^2]."""
    x, q = ca.SX.sym("x", 2), ca.SX.sym("q", 2)
    u = ca.dot(x, x)

    def coefficients(sde, params):
        qv = params["q"]
        return 2 * qv.sum() + 4 * qv.min(), 2 * qv.sum() + 4 * qv.max()

    return SDE(state=x, drift=ca.SX.zeros(2), diffusion=ca.SX.eye(2), noise_cov=ca.diag(q),
               params=(Param("q", q, [0.1, 0.4]),), invariants={"U": u},
               derived=(RateBound("U", "second_moment", u, coefficients, "U_bound"),), name="brownian-plane")


def test_rate_bound_of_the_quadrature_output_equals_propagates_bound_series():
    # Second implementation: RateBound.extras (numpy, through propagate) against the moment
    # function's quadrature output through rate_bound; the true E[U^2] (exact here: a linear SDE)
    # lies between the two.
    sde = _brownian_with_rate_bound()
    t = np.linspace(0.0, 5.0, 6)
    mean0, cov0 = np.array([1.0, 0.5]), 0.2 * np.eye(2)
    sol = propagate(sde, t, mean0=mean0, cov0=cov0, error_estimate=False)
    F = moment_function(sde, t, outputs=["U_second_moment", "U_bound"])
    second, integral = (_dm(v).ravel() for v in F(mean0, cov0, param_vector(sde)))
    lo_c, hi_c = 2 * 0.5 + 4 * 0.1, 2 * 0.5 + 4 * 0.4
    extra = sol.invariants["U"].extra
    np.testing.assert_allclose(rate_bound(second[0], integral, hi_c), extra["second_moment_upper"], rtol=1e-10)
    np.testing.assert_allclose(rate_bound(second[0], integral, lo_c), extra["second_moment_lower"], rtol=1e-10)
    assert np.all(extra["second_moment_lower"] <= second + 1e-12)
    assert np.all(second <= extra["second_moment_upper"] + 1e-12)


def test_moment_function_is_exported():
    assert casmom.moment_function is moment_function
