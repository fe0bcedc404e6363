"""Invariance holds for the parameters in use, or the ``U_x^T f`` term stays (issue 13, item 1).

The model: a damped oscillator ``dx1 = x2 dt``, ``dx2 = (-w^2 x1 - c x2) dt + s dB`` with the
energy ``E = (x2^2 + w^2 x1^2)/2``, invariant of the noise-free system only at ``c = 0`` (the
default).  It is a linear SDE, so its exact moments come from ``tests/exact.py``
(``scipy.linalg.expm`` and the Lyapunov equation, independent of casmom); for Gaussian ``X``
with mean ``m`` and covariance ``S``, ``E[x^T A x] = tr(A S) + m^T A m`` and
``Var(x^T A x) = 2 tr(A S A S) + 4 m^T A S A m`` (closed forms), with ``A = diag(w^2, 1)/2``.
"""

import warnings

import casadi as ca
import numpy as np
import pytest
from exact import linear_moments

import casmom
from casmom.moments.invariants import check_invariance

W, S_NOISE = 1.3, 0.4
MEAN0, COV0 = np.array([1.0, -0.5]), np.diag([0.05, 0.02])


def damped_oscillator(damping: bool = True) -> casmom.SDE:
    x = ca.SX.sym("x", 2)
    w, s = ca.SX.sym("w"), ca.SX.sym("s")
    params = [casmom.Param("w", w, W), casmom.Param("s", s, S_NOISE, nonnegative=True)]
    drift2 = -(w**2) * x[0]
    if damping:
        c = ca.SX.sym("c")
        params.append(casmom.Param("c", c, 0.0, nonnegative=True))
        drift2 = drift2 - c * x[1]
    energy = (x[1] ** 2 + w**2 * x[0] ** 2) / 2
    return casmom.SDE(
        x, ca.vertcat(x[1], drift2), ca.vertcat(0, s), params=params, invariants={"E": energy},
        state_names=("x1", "x2"), name="damped-oscillator",
    )


def exact_energy(c: float, t):
    """E[E](t), Var E(t) of the linear SDE at damping ``c`` (see the module docstring)."""
    A = np.array([[0.0, 1.0], [-(W**2), -c]])
    means, covs = linear_moments(A, np.array([[0.0], [S_NOISE]]), np.eye(1), MEAN0, COV0, t)
    M = np.diag([W**2, 1.0]) / 2
    mean = np.array([np.trace(M @ S) + m @ M @ m for m, S in zip(means, covs, strict=True)])
    var = np.array([2 * np.trace(M @ S @ M @ S) + 4 * m @ M @ S @ M @ m for m, S in zip(means, covs, strict=True)])
    return mean, var


def test_identity_only_at_the_default_is_not_an_invariant():
    # U_x^T f = -c x2^2: zero at the default c = 0, not for c > 0.
    sde = damped_oscillator()
    with pytest.warns(casmom.NotInvariantWarning, match="'E' is not an invariant .* for every state and parameter"):
        rep = check_invariance(sde, "E", sde.invariants["E"])
    assert not rep.invariant and rep.basis.startswith("identity test failed")
    # Without the damping the term cancels structurally (w^2 x1 x2 - x2 w^2 x1): a proof.
    sde0 = damped_oscillator(damping=False)
    rep0 = check_invariance(sde0, "E", sde0.invariants["E"])
    assert rep0.invariant and rep0.basis.startswith("symbolic")


@pytest.fixture(scope="module")
def system():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", casmom.NotInvariantWarning)
        return casmom.MomentSystem(damped_oscillator())


@pytest.mark.parametrize("c", [0.3, 0.0])
def test_propagate_at_a_damping_off_the_default_matches_the_exact_moments(system, c):
    t = np.linspace(0.0, 20.0, 11)
    sol = casmom.propagate(
        system, t, mean0=MEAN0, cov0=COV0, params={"c": c}, solver=casmom.Cvodes(rtol=1e-10, atol=1e-12)
    )
    mean, var = exact_energy(c, t)
    np.testing.assert_allclose(sol.invariants["E"].mean, mean, rtol=1e-7)
    np.testing.assert_allclose(sol.invariants["E"].var, var, rtol=1e-6)
    eq = sol.meta["equations"]
    # E[E] needs only E[x x^T] (L E = -c x2^2 + s^2/2, degree 2): exact, and reported so.
    assert eq["E.mean"]["rhs_closure"] == "exact" and eq["E.mean"]["value_exact"]
    assert eq["E.mean"]["degree"] == 2
    # Var E's integrand has degree 4: exact only if X is Gaussian, which is not claimed.
    assert eq["E.var"]["rhs_closure"] == "exact_if_gaussian" and not eq["E.var"]["value_exact"]
    assert sol.meta["invariance"]["E"]["invariant"] is False


def test_sweep_over_the_damping_is_right_at_every_point(system):
    cs = np.array([0.0, 0.1, 0.3, 1.0])
    res = casmom.sweep(
        system, grid={"c": cs}, outputs=["E.mean", "E.var"], t=20.0, mean0=MEAN0, cov0=COV0,
        solver=casmom.Cvodes(rtol=1e-10, atol=1e-12),
    )
    assert res.success.all()
    for k, c in enumerate(cs):
        mean, var = exact_energy(c, [20.0])
        assert res["E_mean"][k] == pytest.approx(mean[0], rel=1e-7)
        assert res["E_var"][k] == pytest.approx(var[0], rel=1e-6)
