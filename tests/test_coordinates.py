"""casmom.transform: the SDE of y = phi(x) by Ito's lemma, and the back-map of its moments.

Provenance of every expected number:
- linear change of coordinates of an Ornstein-Uhlenbeck process: the exact moments of the
  linear SDE (tests/exact.py: expm and the Lyapunov equation) and casmom.propagate in x;
- log-coordinates of geometric Brownian motion: Ito's lemma by hand, dy = (a - s^2/2) dt + s dB,
  and the exact log-normal moments E X = x0 e^{a t}, Var X = x0^2 e^{2 a t} (e^{s^2 t} - 1);
- the equinoctial elements: the round trip phi^-1(phi(x)) = x, a finite-difference second
  implementation of Ito's lemma, and the closed forms h = mu p, E = -mu (1 - f^2 - g^2)/(2p);
- the mixture back-map: log-normal mixture moments in closed form.
"""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest
from exact import linear_moments

import casmom
from casmom.closures.sigma_points import FifthDegree, GaussHermite
from casmom.models import ornstein_uhlenbeck, two_body
from casmom.models.two_body import DEFAULT_CASE, equinoctial
from casmom.transform import BackMap, Coordinates, propagate, transform

A = np.array([[-1.0, 0.5], [-0.3, -0.8]])
QOU = np.diag([0.2, 0.1])
M = np.array([[2.0, 1.0], [0.5, 1.0]])
C = np.array([1.0, -2.0])


def linear_coordinates(name="linear", forward_matrix=M) -> Coordinates:
    x = ca.SX.sym("x", 2)
    y = ca.SX.sym("y", 2)
    return Coordinates(name, x, ca.mtimes(ca.DM(forward_matrix), x) + ca.DM(C), y,
                       ca.mtimes(ca.DM(np.linalg.inv(M)), y - ca.DM(C)), ("y1", "y2"))


def gbm():
    x = ca.SX.sym("x")
    a, s = ca.SX.sym("a"), ca.SX.sym("s")
    params = (casmom.Param("a", a, 0.3), casmom.Param("s", s, 0.4))
    return casmom.SDE(state=x, drift=a * x, diffusion=s * x, params=params, name="gbm")


def log_coordinates() -> Coordinates:
    x, y = ca.SX.sym("x"), ca.SX.sym("y")
    return Coordinates("log", x, ca.log(x), y, ca.exp(y), ("logx",))


# -- a linear change of coordinates is exact -------------------------------------------
def test_linear_change_of_coordinates_of_ou_gives_the_exact_moments():
    sde = ornstein_uhlenbeck(2, A=A, Q=QOU)
    t = np.linspace(0.0, 2.0, 5)
    mean0, cov0 = np.array([1.0, -0.5]), np.array([[0.3, 0.1], [0.1, 0.2]])
    tr = transform(sde, linear_coordinates())
    sol = propagate(tr, t, mean0=mean0, cov0=cov0, back_rule=GaussHermite(2))
    direct = casmom.propagate(sde, t, mean0=mean0, cov0=cov0)
    em, ec = linear_moments(A, np.eye(2), QOU, mean0, cov0, t)
    assert sol.success and sol.state_names == ("x1", "x2")
    np.testing.assert_allclose(sol.mean, em, rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(sol.cov, ec, rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(sol.mean, direct.mean, rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(sol.cov, direct.cov, rtol=1e-8, atol=1e-10)
    # the moments of y are those of the linear image of x
    ym = sol.meta["coordinates"]["mean"]
    np.testing.assert_allclose(ym, em @ M.T + C, rtol=1e-8, atol=1e-10)
    assert sol.meta["coordinates"]["name"] == "linear"
    assert sol.meta["coordinates"]["back_rule"]["rule"] == "gh"


def test_transformed_linear_sde_has_drift_m_a_m_inverse_and_diffusion_m_b():
    sde = ornstein_uhlenbeck(2, A=A, Q=QOU)
    tr = transform(sde, linear_coordinates())
    f = ca.Function("f", [tr.sde.state, tr.sde.param_vector], [tr.sde.drift, tr.sde.diffusion])
    p = sde.flat_params(sde.resolve_params())
    y = np.array([0.7, -1.3])
    drift, g = (np.array(v) for v in f(y, p))
    np.testing.assert_allclose(drift.ravel(), M @ A @ np.linalg.solve(M, y - C), rtol=1e-12, atol=1e-13)
    np.testing.assert_allclose(g, M, rtol=1e-13)


# -- geometric Brownian motion in log coordinates ----------------------------------------
def test_log_coordinates_of_gbm_give_itos_drift():
    sde = gbm()
    tr = transform(sde, log_coordinates())
    f = ca.Function("f", [tr.sde.state, tr.sde.param_vector], [tr.sde.drift, tr.sde.diffusion])
    a, s = 0.3, 0.4
    for y in (-2.0, 0.0, 1.5):
        drift, g = (float(v) for v in f(y, [a, s]))
        assert drift == pytest.approx(a - s**2 / 2, rel=1e-13)
        assert g == pytest.approx(s, rel=1e-13)


def test_log_coordinates_of_gbm_map_back_to_lognormal_moments():
    sde = gbm()
    a, s, x0 = 0.3, 0.4, 2.0
    t = np.linspace(0.0, 2.0, 9)
    sol = propagate(transform(sde, log_coordinates()), t, mean0=[x0], cov0=0.0, back_rule=GaussHermite(20))
    mean = x0 * np.exp(a * t)
    var = x0**2 * np.exp(2 * a * t) * (np.exp(s**2 * t) - 1)
    np.testing.assert_allclose(sol.mean[:, 0], mean, rtol=1e-9)
    np.testing.assert_allclose(sol.cov[:, 0, 0], var, rtol=1e-8, atol=1e-14)
    # the moments of y = log x: N(log x0 + (a - s^2/2) t, s^2 t), exactly
    np.testing.assert_allclose(sol.meta["coordinates"]["mean"][:, 0], np.log(x0) + (a - s**2 / 2) * t, rtol=1e-9)
    np.testing.assert_allclose(sol.meta["coordinates"]["cov"][:, 0, 0], s**2 * t, rtol=1e-8, atol=1e-14)


def test_mixture_back_map_is_componentwise_with_total_covariance():
    """A log-normal mixture: E[e^Y] = sum w exp(m + v/2), E[e^2Y] = sum w exp(2m + 2v)."""
    sde = gbm()
    bm = BackMap(sde, log_coordinates(), GaussHermite(20))
    w = np.array([0.2, 0.5, 0.3])
    m = np.array([[0.0, 0.4, -0.3]]).T[None, :, :].reshape(1, 3, 1)
    v = np.array([0.04, 0.09, 0.01]).reshape(1, 3, 1, 1)
    mean, cov, _ = bm.mixture(w, m, v)
    e1 = np.sum(w * np.exp(m.ravel() + v.ravel() / 2))
    e2 = np.sum(w * np.exp(2 * m.ravel() + 2 * v.ravel()))
    assert mean[0, 0] == pytest.approx(e1, rel=1e-12)
    assert cov[0, 0, 0] == pytest.approx(e2 - e1**2, rel=1e-10)
    # one component: the same as moments()
    m1, c1, _ = bm.moments(m[:, 1], v[:, 1])
    mm, cm, _ = bm.mixture([1.0], m[:, 1:2], v[:, 1:2])
    np.testing.assert_allclose(mm, m1, rtol=1e-14)
    np.testing.assert_allclose(cm, c1, rtol=1e-14)
    # one output time without a time axis: the same numbers
    m0, c0, _ = bm.mixture(w, m[0], v[0])
    assert m0.shape == (1,) and c0.shape == (1, 1)
    np.testing.assert_allclose(m0, mean[0], rtol=1e-14)
    np.testing.assert_allclose(c0, cov[0], rtol=1e-14)
    with pytest.raises(ValueError, match="weights"):
        bm.mixture([0.5, 0.2, 0.2], m, v)


# -- the equinoctial elements of the two-body problem --------------------------------------
STATES = [
    DEFAULT_CASE["mean0"],
    np.array([1.0, 0.0, 0.0, 0.0, 1.0, 0.0]),  # circular, equatorial: e = 0, i = 0
    np.array([0.3, -1.2, 0.4, 0.7, 0.1, -0.35]),  # eccentric, inclined, L in (-pi, pi]
    np.array([-2.0, 0.5, -0.1, -0.1, -0.6, 0.05]),
]


@pytest.fixture(scope="module", params=["true", "mean"])
def mee(request):
    return transform(two_body(Q=[1e-2, 2e-2, 3e-2]), equinoctial(request.param))


@pytest.mark.parametrize("x", STATES)
def test_equinoctial_round_trip(mee, x):
    y = mee.phi(x)
    np.testing.assert_allclose(mee.phi_inv(y), x, rtol=0, atol=1e-12)
    np.testing.assert_allclose(mee.phi(mee.phi_inv(y)), y, rtol=0, atol=1e-12)
    # with another gravitational parameter
    np.testing.assert_allclose(mee.phi_inv(mee.phi(x, {"mu": 3.5}), {"mu": 3.5}), x, rtol=0, atol=1e-12)


def test_equinoctial_elements_of_a_circular_equatorial_orbit(mee):
    # r = 1, v = 1 (mu = 1): p = 1, f = g = h = k = 0, L = lambda = 0
    np.testing.assert_allclose(mee.phi(STATES[1]), [1, 0, 0, 0, 0, 0], atol=1e-15)


def test_mean_longitude_inverse_converges_up_to_e_one_half():
    """The unrolled Newton steps (KEPLER_NEWTON_STEPS) solve Kepler's equation to round-off for
    e = 0.5 at every longitude: phi(phi^-1(y)) = y."""
    tr = transform(two_body(), equinoctial("mean"))
    for lam in np.linspace(-np.pi, 3 * np.pi, 17):
        y = np.array([1.3, 0.3, 0.4, 0.05, -0.1, lam])
        back = tr.phi(tr.phi_inv(y))
        back[5] = lam + np.mod(back[5] - lam + np.pi, 2 * np.pi) - np.pi
        np.testing.assert_allclose(back, y, rtol=0, atol=1e-12)


def test_mean_longitude_solves_keplers_equation():
    """lambda = M + omega + Omega: for the default orbit (perigee at t = 0, omega + Omega = 0,
    e = 0.25, a = 4/3) the mean anomaly after time t is n t, n = a^(-3/2); the eccentric
    anomaly E solves E - e sin E = M, the true anomaly nu = 2 atan(sqrt((1+e)/(1-e)) tan(E/2)),
    and L = nu.  Check phi(x(L)) gives lambda = M for several L (independent of the Newton steps)."""
    tr_true = transform(two_body(), equinoctial("true"))
    tr_mean = transform(two_body(), equinoctial("mean"))
    y0 = tr_true.phi(DEFAULT_CASE["mean0"])
    e = 0.25
    for nu in (0.3, 1.5, 2.9, -2.0):
        E = 2 * np.arctan(np.sqrt((1 - e) / (1 + e)) * np.tan(nu / 2))
        M = E - e * np.sin(E)
        x = tr_true.phi_inv(np.r_[y0[:5], nu])
        lam = tr_mean.phi(x)[5]
        assert lam == pytest.approx(M, abs=1e-13)
        np.testing.assert_allclose(tr_mean.phi_inv(np.r_[y0[:5], M]), x, atol=1e-13)


@pytest.mark.parametrize("x", STATES)
def test_equinoctial_sde_matches_finite_difference_ito(mee, x):
    """drift_y = phi_x f + 1/2 sum_a d^2/de^2 phi(x + e c_a) with D = sum_a c_a c_a^T, by central
    differences of the numeric phi (a second implementation), and g_y = phi_x g."""
    sde = mee.original
    Q = np.diag([1e-2, 2e-2, 3e-2])
    xs = sde.state
    fx = ca.Function("f", [xs, sde.param_vector], [sde.drift])
    p = sde.flat_params(sde.resolve_params())
    f = np.asarray(fx(x, p)).ravel()
    y = mee.phi(x)

    def phi(z):
        out = mee.phi(z)
        out[5] = y[5] + np.mod(out[5] - y[5] + np.pi, 2 * np.pi) - np.pi
        return out

    e1, e2 = 1e-6, 1e-3
    transport = (phi(x + e1 * f) - phi(x - e1 * f)) / (2 * e1)
    ito = np.zeros(6)
    G = np.zeros((6, 3))
    for a in range(3):
        c = np.zeros(6)
        c[3 + a] = 1.0
        ito += 0.5 * Q[a, a] * (phi(x + e2 * c) - 2 * y + phi(x - e2 * c)) / e2**2
        G[:, a] = (phi(x + e1 * c) - phi(x - e1 * c)) / (2 * e1)
    fy = ca.Function("fy", [mee.sde.state, mee.sde.param_vector], [mee.sde.drift, mee.sde.diffusion])
    drift, g = (np.asarray(v) for v in fy(y, p))
    np.testing.assert_allclose(drift.ravel(), transport + ito, rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(g, G, rtol=1e-6, atol=1e-8)


@pytest.mark.parametrize("x", STATES)
def test_equinoctial_declared_forms_equal_the_generic_ones(mee, x):
    """h = mu p, E = -mu (1 - f^2 - g^2) / (2 p), and the Kepler transport (0, ..., dL/dt or n)
    against (phi_x f)(phi^-1(y)) and U(phi^-1(y)) -- checked by Transformed.check at x."""
    y = mee.check(x)
    r, v = x[:3], x[3:]
    assert y[0] == pytest.approx(np.sum(np.cross(r, v) ** 2), rel=1e-12)  # mu = 1
    assert -(1 - y[1] ** 2 - y[2] ** 2) / (2 * y[0]) == pytest.approx(v @ v / 2 - 1 / np.linalg.norm(r), rel=1e-12)


# -- bad input -----------------------------------------------------------------------------
def test_not_inverse_coordinates_are_rejected_at_the_initial_mean():
    sde = ornstein_uhlenbeck(2, A=A, Q=QOU)
    tr = transform(sde, linear_coordinates("wrong", forward_matrix=M + 0.1))
    with pytest.raises(ValueError, match="not inverses at x0"):
        propagate(tr, [0.0, 1.0], mean0=[1.0, 0.0], cov0=0.1)


def test_bad_coordinates_and_arguments():
    x, y = ca.SX.sym("x", 2), ca.SX.sym("y", 2)
    z = ca.SX.sym("z")
    with pytest.raises(ValueError, match="undeclared symbols"):
        Coordinates("c", x, x * z, y, y, ("a", "b"))
    with pytest.raises(ValueError, match="2 names for 2|names"):
        Coordinates("c", x, x, y, y, ("a",))
    sde = ornstein_uhlenbeck(2)
    c = Coordinates("c", x, x * z, y, y / z, ("a", "b"), params={"zeta": z})
    with pytest.raises(ValueError, match="parameter 'zeta'"):
        transform(sde, c)
    with pytest.raises(ValueError, match="has 3 states"):
        transform(ornstein_uhlenbeck(3), linear_coordinates())
    with pytest.raises(TypeError, match="back_rule"):
        propagate(transform(sde, linear_coordinates()), [0, 1], mean0=[0, 0], cov0=0.1, back_rule="gh4")
    with pytest.raises(TypeError, match="Transformed"):
        propagate(sde, [0, 1], mean0=[0, 0], cov0=0.1)


def test_equinoctial_declares_a_closure_and_a_bad_closure_name_is_rejected():
    assert equinoctial().closure == "gaussian:sr3"
    with pytest.raises(ValueError, match="'true'.*'mean'"):
        equinoctial("eccentric")
    x, y = ca.SX.sym("x"), ca.SX.sym("y")
    with pytest.raises(ValueError, match="unknown closure"):
        Coordinates("log", x, ca.log(x), y, ca.exp(y), ("logx",), closure="gausian")


def test_integrator_failure_returns_the_partial_solution_in_x():
    """dx = x^2 dt blows up at t = 1/x0 = 1: CVODES stops between t = 0.5 and 2, and the error
    holds the moments up to t = 0.5 mapped back to x (x = y / 2 exactly)."""
    x, y = ca.SX.sym("x"), ca.SX.sym("y")
    sde = casmom.SDE(state=x, drift=x**2, diffusion=ca.SX(0.01), name="blow-up")
    tr = transform(sde, Coordinates("double", x, 2 * x, y, y / 2, ("y",)))
    with pytest.raises(casmom.IntegrationError) as err:
        propagate(tr, [0.0, 0.5, 2.0], mean0=[1.0], cov0=1e-4)
    sol = err.value.solution
    assert sol.state_names == ("x0",) and sol.t.tolist() == [0.0, 0.5]
    np.testing.assert_allclose(sol.mean[:, 0], sol.meta["coordinates"]["mean"][:, 0] / 2, rtol=1e-12)
    assert "t = 0.5" in str(err.value)


def test_fifth_degree_back_rule_reports_its_negative_weight():
    bm = BackMap(two_body(), equinoctial(), FifthDegree())
    assert bm.describe()["negative_weights"] is True
    assert BackMap(two_body(), equinoctial()).describe()["negative_weights"] is False


def test_mixture_in_coordinates_maps_back_by_the_mixture_back_map(monkeypatch):
    # casmom.transform.propagate(closure=Mixture) combines its batched per-component back-map
    # by the laws of total expectation and covariance; the second implementation is
    # BackMap.mixture on the same components in y (meta['coordinates']['components']).
    # Splits are forced (a threshold of 0, no own-share condition); a short arc, because a test
    # on the elements' right-hand side takes seconds in the virtual machine (docs/mixture.md).
    import dataclasses

    base = casmom.Mixture.settings
    monkeypatch.setattr(casmom.Mixture, "settings",
                        lambda self, n=None: dataclasses.replace(base(self, n), threshold=0.0, own_share=0.0))
    case_t = np.linspace(0.0, 0.02, 3)
    tr = transform(two_body(), equinoctial("mean"))
    mix = casmom.Mixture(rule="sr3", max_components=5)
    sol = propagate(tr, case_t, mean0=DEFAULT_CASE["mean0"], cov0=DEFAULT_CASE["cov0"], closure=mix,
                    error_estimate=False)
    assert sol.success and sol.components is not None and sol.components.count[-1] > 1
    comp = sol.meta["coordinates"]["components"]
    bm = tr.backmap()
    w_all, my, Sy = (np.asarray(comp[k], float) for k in ("weight", "mean", "cov"))
    for k in range(len(case_t)):
        alive = np.isfinite(my[:, k, 0])
        w = w_all[alive] / w_all[alive].sum()
        m, S, inv = bm.mixture(w, my[alive, k], Sy[alive, k])
        np.testing.assert_allclose(sol.mean[k], m, rtol=1e-10, atol=1e-14)
        np.testing.assert_allclose(sol.cov[k], S, rtol=1e-8, atol=1e-16)
        np.testing.assert_allclose(sol.invariants["h"].var[k], inv["h"][1], rtol=1e-8, atol=1e-16)
        assert np.all(np.isfinite(sol.components.mean[alive, k]))
    # invariants=True: the moments the mixture propagates in y (its laws of total E[U], Var U over the
    # components' tracked moments), with the back-mapped ones above in extra -- the same path as a
    # single closure's
    with pytest.warns(casmom.NotInvariantWarning):
        own = propagate(tr, case_t, mean0=DEFAULT_CASE["mean0"], cov0=DEFAULT_CASE["cov0"], closure=mix,
                        invariants=True, error_estimate=False)
    np.testing.assert_allclose(own.invariants["E"].extra["backmap_var"], sol.invariants["E"].var, rtol=1e-8)
    assert own.invariants["E"].var[-1] != sol.invariants["E"].var[-1]  # propagated, not back-mapped
