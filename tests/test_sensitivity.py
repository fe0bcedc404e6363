"""Sensitivities of sweep outputs from CVODES: against closed forms, central finite
differences of single propagate calls, and CasADi's fixed-step 'rk' integrator; the
casadi/casadi#4383 case (three or more parameter directions at once) explicitly."""

import casadi as ca
import numpy as np
import pytest

from casmom import SDE, Cvodes, Param, propagate
from casmom.models import MODELS, rigid_body
from casmom.moments import make_system
from casmom.sweep import sweep

CASE = MODELS["rigid-body"]
J0 = np.array([10.0, 12.0, 14.0])
Q0 = np.array([0.005, 0.002, 0.003])
WRT = ["J[0]", "J[1]", "Q[0]", "Q[2]", "mean0[0]", "cov0[0,1]"]
T = 20.0


@pytest.fixture(scope="module")
def rb():
    return make_system(rigid_body(), "gaussian")


def _moments(system, J, Q, mean0, cov0, t):
    sol = propagate(system, t, mean0=mean0, cov0=cov0, params={"J": J, "Q": Q})
    return {"K_mean": sol.invariants["K"].mean, "K_var": sol.invariants["K"].var, "mean": sol.mean, "cov": sol.cov}


def _perturbed(name, h):
    J, Q, m0, c0 = J0.copy(), Q0.copy(), CASE.mean0.copy(), CASE.cov0.copy()
    base, idx = name.split("[")
    i = [int(v) for v in idx.rstrip("]").split(",")]
    if base == "J":
        J[i[0]] += h
    elif base == "Q":
        Q[i[0]] += h
    elif base == "mean0":
        m0[i[0]] += h
    else:  # cov0[i,j] is the value of both symmetric entries
        c0[i[0], i[1]] += h
        if i[0] != i[1]:
            c0[i[1], i[0]] += h
    return J, Q, m0, c0


# Central-difference steps: small against each quantity's scale, large against round-off
# (the FD truncation error is O(h^2); checked to sit near 1e-8 relative at these steps).
STEPS = {"J": 1e-3, "Q": 1e-6, "mean0": 1e-5, "cov0": 1e-7}


def _central_fd(system, name, t):
    h = STEPS[name.split("[")[0]]
    plus = _moments(system, *_perturbed(name, +h), t)
    minus = _moments(system, *_perturbed(name, -h), t)
    return {k: (plus[k] - minus[k]) / (2 * h) for k in plus}


def _close(actual, expected, rtol):
    """Relative agreement, with a floor of 1e-3 of the largest entry (entries that vanish,
    where central differences leave round-off of that order)."""
    actual, expected = np.asarray(actual), np.asarray(expected)
    scale = np.abs(expected) + 1e-3 * np.abs(expected).max()
    assert np.all(np.abs(actual - expected) <= rtol * scale), (actual, expected)


@pytest.mark.parametrize("mode", ["forward", "adjoint"])
def test_six_directions_at_once_match_central_differences(rb, mode):
    # Six parameter / initial-moment directions asked together (the >= 3 case of
    # casadi#4383); provenance: central differences of single propagate calls.
    res = sweep(
        rb,
        grid={"J[1]": [12.0]},
        t=T,
        mean0=CASE.mean0,
        cov0=CASE.cov0,
        outputs=["K.mean", "K.var", "mean", "cov"],
        sensitivities=WRT,
        sensitivity_mode=mode,
    )
    assert res.meta["sensitivity_mode"] == mode and res.wrt == tuple(WRT)
    fds = [_central_fd(rb, name, [0.0, T]) for name in WRT]
    for var in ("K_mean", "K_var", "mean", "cov"):
        _close(res.sensitivities[var][0], np.array([fd[var][-1] for fd in fds]), rtol=1e-6)


def test_kinetic_energy_mean_sensitivity_closed_form(rb):
    # d/dt E[K] = 1/2 sum_i Q_i / J_i exactly (no closure), and E[K](0) = 1/2 sum_i J_i (mu_i^2 + S_ii), so
    #   dE[K](T)/dQ_i = T / (2 J_i),   dE[K](T)/dJ_i = (mu_i^2 + S_ii) / 2 - T Q_i / (2 J_i^2).
    wrt = ["J[0]", "J[1]", "J[2]", "Q[0]", "Q[1]", "Q[2]"]
    m, s = CASE.mean0, np.diag(CASE.cov0)
    expected = np.concatenate([(m**2 + s) / 2 - T * Q0 / (2 * J0**2), T / (2 * J0)])
    for mode in ("forward", "adjoint"):
        res = sweep(
            rb,
            grid={"Q[1]": [0.002]},
            t=T,
            mean0=CASE.mean0,
            cov0=CASE.cov0,
            outputs=["K.mean"],
            sensitivities=wrt,
            sensitivity_mode=mode,
            solver=Cvodes(rtol=1e-12, atol=1e-16),
        )
        np.testing.assert_allclose(res.sensitivities["K_mean"][0], expected, rtol=1e-9)


def test_sensitivities_match_the_rk_integrator(rb):
    # Provenance: CasADi's fixed-step 'rk' integrator (RK4, 4000 steps over [0, T]) on the same moment
    # ODE, differentiated as a discrete scheme -- an implementation independent of CVODES.
    res = sweep(
        rb,
        grid={"J[1]": [12.0]},
        t=T,
        mean0=CASE.mean0,
        cov0=CASE.cov0,
        outputs=["K.var", "mean"],
        sensitivities=WRT,
        sensitivity_mode="forward",
    )
    n, n_p = 3, 6
    z = ca.MX.sym("z", n_p + n + n * n)
    p, mu0, c0 = z[:n_p], z[n_p : n_p + n], ca.reshape(z[n_p + n :], n, n)
    dae = rb.dae()
    rk = ca.integrator("rk", "rk", dae, 0.0, T, {"number_of_finite_elements": 4000})
    mT = rk(x0=rb.initial(mu0, c0, p), p=p)["xf"]
    y = ca.vertcat(mT[10], mT[:3])  # Var K, then the mean (the packed layout of MomentSystem)
    jac = ca.Function("d_rk", [z], [ca.jacobian(y, z)])
    z0 = np.concatenate([J0, Q0, CASE.mean0, CASE.cov0.ravel(order="F")])
    seeds = np.zeros((z0.size, len(WRT)))
    for k, off in enumerate([0, 1, 3, 5, 6]):
        seeds[off, k] = 1.0
    seeds[n_p + n + 0 + 3 * 1, 5] = seeds[n_p + n + 1 + 3 * 0, 5] = 1.0  # cov0[0,1] and cov0[1,0]
    ref = np.array(jac(z0)) @ seeds
    _close(res.sensitivities["K_var"][0], ref[0], rtol=1e-7)
    _close(res.sensitivities["mean"][0].T, ref[1:], rtol=1e-7)


def test_time_series_sensitivities_and_unswept_quantity(rb):
    # d Var K(t) / d Q[1] over the grid, with Q[1] not swept (only J[1] is); provenance: central differences.
    t = np.linspace(0.0, T, 5)
    res = sweep(
        rb,
        grid={"J[1]": [12.0]},
        t=t,
        mean0=CASE.mean0,
        cov0=CASE.cov0,
        outputs=["K.var@t", "cov@t"],
        sensitivities=["Q[1]", "J[1]", "cov0[0,0]"],
    )
    fds = [_central_fd(rb, name, t) for name in ["Q[1]", "J[1]", "cov0[0,0]"]]
    for var in ("K_var", "cov"):
        _close(res.sensitivities[var][0], np.array([fd[var] for fd in fds]), rtol=1e-6)
    assert res.sensitivities["K_var"].shape == (1, 3, 5) and res.sensitivities["cov"].shape == (1, 3, 5, 3, 3)


def test_failed_points_have_nan_sensitivities(rb):
    res = sweep(
        rb,
        grid={"J[1]": [12.0, -1.0], "Q[0]": [0.005, 300.0]},
        t=100.0,
        mean0=CASE.mean0,
        cov0=CASE.cov0,
        outputs=["K.var"],
        sensitivities=True,
        solver=Cvodes(max_num_steps=2000),
    )
    assert res.status.tolist() == [["success", "integrator_failed"], ["invalid_input", "invalid_input"]]
    assert np.isfinite(res.sensitivities["K_var"][0, 0]).all()
    assert np.isnan(res.sensitivities["K_var"][0, 1]).all() and np.isnan(res.sensitivities["K_var"][1]).all()
    # Provenance: the same good point in a sweep of its own.
    alone = sweep(
        rb,
        grid={"J[1]": [12.0], "Q[0]": [0.005]},
        t=100.0,
        mean0=CASE.mean0,
        cov0=CASE.cov0,
        outputs=["K.var"],
        sensitivities=True,
        solver=Cvodes(max_num_steps=2000),
    )
    np.testing.assert_array_equal(res.sensitivities["K_var"][0, 0], alone.sensitivities["K_var"][0, 0])


# -- casadi/casadi#4383 --------------------------------------------------------------------------
def _issue_sde():
    """The issue's reproduction as an SDE: dx = (a (1 - t) + (b + c) t) dt + s dB, so the
    mean solves the issue's ODE, x(t) = a (t - t^2/2) + (b + c) t^2 / 2 from x(0) = 0."""
    x, t = ca.SX.sym("x"), ca.SX.sym("t")
    a, b, c, s = (ca.SX.sym(v) for v in "abcs")
    return SDE(
        state=x,
        drift=a * (1 - t) + b * t + c * t,
        diffusion=s,
        time=t,
        params=(Param("a", a, 1.0), Param("b", b, 1.0), Param("c", c, 1.0), Param("s", s, 0.1)),
        name="issue-4383",
    )


@pytest.mark.parametrize("mode, outputs", [("forward", ["mean@t"]), ("adjoint", ["mean@t"]), ("auto", ["mean"])])
def test_issue_4383_three_parameter_directions_are_right(mode, outputs):
    # Closed form: dx(t)/da = t - t^2/2, dx(t)/db = dx(t)/dc = t^2/2  (t = 0, 0.5, 1 -> 0|0, 0.375|0.125, 0.5|0.5).
    system = make_system(_issue_sde(), "gaussian")
    t = np.array([0.0, 0.5, 1.0])
    res = sweep(
        system,
        grid={"s": [0.1]},
        t=t,
        mean0=[0.0],
        cov0=0.0,
        outputs=outputs,
        sensitivities=["a", "b", "c"],
        sensitivity_mode=mode,
        solver=Cvodes(rtol=1e-12, atol=1e-14),
    )
    d = res.sensitivities["mean"][0]  # (3 directions, [times,] 1 state)
    if mode == "auto":
        assert res.meta["sensitivity_mode"] == "adjoint"  # 3 directions > 1 scalar output
        np.testing.assert_allclose(d[:, 0], [0.5, 0.5, 0.5], rtol=1e-9)
    else:
        expected = np.array([t - t**2 / 2, t**2 / 2, t**2 / 2])
        np.testing.assert_allclose(d[:, :, 0], expected, rtol=1e-9, atol=1e-12)


def test_issue_4383_is_still_present_in_plain_casadi():
    # Evidence for the workaround documented in casmom.sweep.sensitivity: ca.jacobian of a CVODES
    # integrator with respect to 3 parameters (reverse mode, quadratures without error
    # control) is wrong on this CasADi; the exact value is 0.5 for each.  If this fails,
    # CasADi fixed casadi#4383: update docs/sweeps.md and the note in casmom/sensitivity.py.
    t, x = ca.SX.sym("t"), ca.SX.sym("x")
    p = ca.SX.sym("p", 3)
    F = ca.integrator(
        "F",
        "cvodes",
        {"t": t, "x": x, "p": p, "ode": p[0] * (1 - t) + p[1] * t + p[2] * t},
        0,
        1.0,
        {"abstol": 1e-12, "reltol": 1e-12},
    )
    P = ca.MX.sym("P", 3)
    raw = np.array(ca.Function("j", [P], [ca.jacobian(F(x0=0, p=P)["xf"], P)])([1, 1, 1])).ravel()
    assert np.max(np.abs(raw - 0.5)) > 1e-3, f"ca.jacobian now gives {raw}: casadi#4383 looks fixed in {ca.__version__}"
