"""The Ito generator L y = y_x^T f + 1/2 tr(y_xx g Q g^T), and the paper's two-body formulas.

Provenance of the expected values:
- closed forms of L y written by hand for small SDEs (scalar, vector and matrix y,
  state-dependent diffusion, non-identity and non-diagonal Q, time-dependent terms);
- an independent numpy implementation of L (``numeric_generator``): the transport term
  by a complex-step derivative along f, the Ito term from the exact one-step law
  E[phi(x + g xi)], xi ~ N(0, tau Q), by tensor Gauss-Hermite quadrature (exact for a
  polynomial phi), differentiated in tau by solving for its polynomial coefficients;
- for the two-body section of the paper (errata E6, E7 and the checks of its correct
  formulas, docs/errata.md): evaluations at integer points, where every operation on a
  polynomial with small integer coefficients is exact in floating point, so an identity
  of degree d that holds at N random integer points from a range of size s is the zero
  polynomial except with probability <= (d/s)^N (Schwartz-Zippel).
"""

import itertools

import casadi as ca
import numpy as np
import pytest

import casmom
from casmom.generator import diffusion_part, drift_part, generator

# -- an independent numeric generator --------------------------------------------------------


def numeric_generator(phi, x, f, g, Q, noise_degree):
    """(L phi)(x) without CasADi.

    transport: d/ds phi(x + s f)|_0 = Im phi(x + i h f) / h (complex step; phi analytic, h tiny).
    Ito term: E(tau) = E[phi(x + g sqrt(tau) C z)], z ~ N(0, I), C C^T = Q, is a polynomial in
    tau of degree d = noise_degree // 2 for phi polynomial of that degree in the noise
    direction, E(0) = phi(x), and dE/dtau(0) = 1/2 tr(phi_xx g Q g^T).  Gauss-Hermite with 5
    nodes per dimension is exact for degree <= 9; we evaluate E at tau_k = k tau0 (k = 1..d)
    and solve the Vandermonde system for the coefficients.
    """
    x = np.asarray(x, float)
    h = 1e-30
    transport = np.imag(phi(x + 1j * h * np.asarray(f, float))) / h
    g = np.asarray(g, float)
    w_ = np.linalg.eigh(np.asarray(Q, float))
    C = w_[1] @ np.diag(np.sqrt(np.clip(w_[0], 0, None)))  # Q = C C^T, also for semi-definite Q
    nodes, weights = np.polynomial.hermite_e.hermegauss(5)
    weights = weights / weights.sum()
    m = C.shape[1]
    Z = np.array(list(itertools.product(nodes, repeat=m)))
    W = np.prod(np.array(list(itertools.product(weights, repeat=m))), axis=1)
    gc = g @ C
    d = max(noise_degree // 2, 1)
    # tau0 such that the perturbation is ~ the size of x: all coefficients enter comparably.
    tau0 = (1.0 + np.linalg.norm(x)) ** 2 / max(np.linalg.norm(gc) ** 2, 1e-300)
    phi0 = np.real(phi(x))
    taus = tau0 * np.arange(1, d + 1)
    E = np.array([np.sum(W * np.array([np.real(phi(x + np.sqrt(tk) * gc @ z)) for z in Z]).T, axis=-1) for tk in taus])
    V = np.vander(taus, d + 1, increasing=True)[:, 1:]  # columns tau, tau^2, ..., tau^d
    coef = np.linalg.solve(V, (E - phi0).reshape(d, -1))
    return transport + coef[0].reshape(np.shape(phi0))


def fun(expr, *args):
    return ca.Function("f", list(args), [expr])


# -- closed forms --------------------------------------------------------------------------


@pytest.fixture(scope="module")
def gbm():
    """dx = a x dt + b x dB, E[dB^2] = q dt (geometric Brownian motion, Ito)."""
    x, a, b, q = ca.SX.sym("x"), ca.SX.sym("a"), ca.SX.sym("b"), ca.SX.sym("q")
    sde = casmom.SDE(x, a * x, b * x, q, params=(casmom.Param("a", a), casmom.Param("b", b), casmom.Param("q", q)))
    return sde, x, ca.vertcat(a, b, q)


def test_scalar_polynomial_gbm(gbm):
    """y = x^3: L y = 3 x^2 (a x) + 1/2 (6 x) (b x)^2 q = (3 a + 3 b^2 q) x^3."""
    sde, x, p = gbm
    F = fun(generator(x**3, sde), x, p)
    for xv, (a, b, q) in [(1.3, (0.4, 0.7, 2.0)), (-0.6, (-1.1, 0.2, 0.5))]:
        assert float(F(xv, [a, b, q])) == pytest.approx((3 * a + 3 * b**2 * q) * xv**3, rel=1e-14)


def test_diffusion_part_holds_D_constant():
    """Regression: for dx = x dB (D = x^2) and y = x^2 the Ito term is 1/2 y'' D = x^2.
    Differentiating y' D = 2x * x^2 as a whole would give 1/2 * 6 x^2 = 3 x^2 (the spurious
    y' D' term, which casmom.generator had before this test was written)."""
    x = ca.SX.sym("x")
    sde = casmom.SDE(x, 0 * x, x)
    F = fun(diffusion_part(x**2, sde), x)
    assert float(F(1.7)) == pytest.approx(1.7**2, rel=1e-15)


def test_scalar_log_is_ito_not_stratonovich(gbm):
    """y = log x: L y = a - 1/2 b^2 q (Ito's correction; Stratonovich calculus would give a)."""
    sde, x, p = gbm
    F = fun(generator(ca.log(x), sde), x, p)
    a, b, q = 0.4, 0.7, 2.0
    assert float(F(2.5, [a, b, q])) == pytest.approx(a - 0.5 * b**2 * q, rel=1e-14)
    assert float(fun(drift_part(ca.log(x), sde), x, p)(2.5, [a, b, q])) == pytest.approx(a, rel=1e-14)


@pytest.fixture(scope="module")
def planar():
    """A 2-state SDE with 3 noise inputs, state-dependent g, non-diagonal Q(t, p) and a
    time-dependent drift:
        f = (x2, -k sin x1 + cos t),   g = [[x1, 0, 1], [0, x1 x2, 1]],
        Q = [[2, q, 0], [q, 1 + t^2, 0.3], [0, 0.3, 0.5]].
    """
    x, t, k, q = ca.SX.sym("x", 2), ca.SX.sym("t"), ca.SX.sym("k"), ca.SX.sym("q")
    f = ca.vertcat(x[1], -k * ca.sin(x[0]) + ca.cos(t))
    g = ca.vertcat(ca.horzcat(x[0], 0, 1), ca.horzcat(0, x[0] * x[1], 1))
    Q = ca.vertcat(ca.horzcat(2, q, 0), ca.horzcat(q, 1 + t**2, 0.3), ca.horzcat(0, 0.3, 0.5))
    sde = casmom.SDE(x, f, g, Q, time=t, params=(casmom.Param("k", k), casmom.Param("q", q)))
    return sde, x, t, ca.vertcat(k, q)


def planar_numeric(xv, t, k, q):
    """f, g, Q, D = g Q g^T of the planar SDE, in numpy."""
    x1, x2 = xv
    f = np.array([x2, -k * np.sin(x1) + np.cos(t)])
    g = np.array([[x1, 0, 1], [0, x1 * x2, 1]])
    Q = np.array([[2, q, 0], [q, 1 + t**2, 0.3], [0, 0.3, 0.5]])
    return f, g, Q, g @ Q @ g.T


PLANAR_POINTS = [((0.7, -1.2), 0.3, 1.5, 0.4), ((-1.4, 0.5), 2.0, 0.8, -0.9)]


def test_diffusion_matrix(planar):
    sde, x, t, p = planar
    F = fun(sde.diffusion_matrix, x, t, p)
    for xv, tv, k, q in PLANAR_POINTS:
        np.testing.assert_allclose(np.array(F(xv, tv, [k, q])), planar_numeric(xv, tv, k, q)[3], rtol=1e-14)


def test_scalar_y_state_dependent_diffusion(planar):
    """y = x1 x2: y_x = (x2, x1), y_xx = [[0, 1], [1, 0]], so L y = x2 f1 + x1 f2 + D12."""
    sde, x, t, p = planar
    F = fun(generator(x[0] * x[1], sde), x, t, p)
    for xv, tv, k, q in PLANAR_POINTS:
        f, _, _, D = planar_numeric(xv, tv, k, q)
        want = xv[1] * f[0] + xv[0] * f[1] + D[0, 1]
        assert float(F(xv, tv, [k, q])) == pytest.approx(want, rel=1e-13)


def test_vector_y(planar):
    """y = (x1^2, x1 x2, sin x2): L y = (2 x1 f1 + D11, x2 f1 + x1 f2 + D12, cos x2 f2 - 1/2 sin x2 D22)."""
    sde, x, t, p = planar
    y = ca.vertcat(x[0] ** 2, x[0] * x[1], ca.sin(x[1]))
    F = fun(generator(y, sde), x, t, p)
    for xv, tv, k, q in PLANAR_POINTS:
        f, _, _, D = planar_numeric(xv, tv, k, q)
        x1, x2 = xv
        want = [
            2 * x1 * f[0] + D[0, 0],
            x2 * f[0] + x1 * f[1] + D[0, 1],
            np.cos(x2) * f[1] - 0.5 * np.sin(x2) * D[1, 1],
        ]
        got = np.array(F(xv, tv, [k, q])).ravel()
        assert got.shape == (3,)
        np.testing.assert_allclose(got, want, rtol=1e-13)


def test_matrix_y_corollary2(planar):
    """y = x x^T (the paper's Corollary 2): L y = x f^T + f x^T + g Q g^T."""
    sde, x, t, p = planar
    F = fun(generator(ca.mtimes(x, x.T), sde), x, t, p)
    for xv, tv, k, q in PLANAR_POINTS:
        f, _, _, D = planar_numeric(xv, tv, k, q)
        xa = np.array(xv)
        np.testing.assert_allclose(np.array(F(xv, tv, [k, q])), np.outer(xa, f) + np.outer(f, xa) + D, rtol=1e-13)


def test_non_square_matrix_y_keeps_layout(planar):
    """A 2x3 y, entries placed by (row, column):
    y = [[x1, x2^2, 1], [x1 x2, 0, exp x1]] ->
    L y = [[f1, 2 x2 f2 + D22, 0], [x2 f1 + x1 f2 + D12, 0, exp(x1) (f1 + D11/2)]]."""
    sde, x, t, p = planar
    y = ca.vertcat(ca.horzcat(x[0], x[1] ** 2, 1), ca.horzcat(x[0] * x[1], 0, ca.exp(x[0])))
    Ly = generator(y, sde)
    assert Ly.shape == (2, 3)
    F = fun(Ly, x, t, p)
    for xv, tv, k, q in PLANAR_POINTS:
        f, _, _, D = planar_numeric(xv, tv, k, q)
        x1, x2 = xv
        want = np.array([
            [f[0], 2 * x2 * f[1] + D[1, 1], 0.0],
            [x2 * f[0] + x1 * f[1] + D[0, 1], 0.0, np.exp(x1) * (f[0] + 0.5 * D[0, 0])],
        ])
        np.testing.assert_allclose(np.array(F(xv, tv, [k, q])), want, rtol=1e-13, atol=1e-15)


def test_generator_against_numeric_generator(planar):
    """casmom.generator against the independent numpy generator on a polynomial y of degree 4
    (noise degree 4: the Ito term needs the tau^2 coefficient to be separated out)."""
    sde, x, t, p = planar
    x1, x2 = x[0], x[1]
    y = x1**3 * x2 - 2 * x1 * x2**3 + x2**2 + 0.5 * x1

    def phi(v):
        return v[0] ** 3 * v[1] - 2 * v[0] * v[1] ** 3 + v[1] ** 2 + 0.5 * v[0]

    F = fun(generator(y, sde), x, t, p)
    for xv, tv, k, q in PLANAR_POINTS:
        f, g, Q, _ = planar_numeric(xv, tv, k, q)
        want = numeric_generator(phi, xv, f, g, Q, noise_degree=4)
        assert float(F(xv, tv, [k, q])) == pytest.approx(want, rel=1e-10)


def test_numeric_generator_is_not_trivially_agreeing(planar):
    """The independent implementation responds to the Ito term, not only to the drift: with the
    noise covariance doubled its answer moves by exactly the Ito term D_01 of the closed form
    (test_scalar_y_state_dependent_diffusion), and with zero noise it is the transport alone."""
    xv, tv, k, q = PLANAR_POINTS[0]
    f, g, Q, D = planar_numeric(xv, tv, k, q)
    assert abs(D[0, 1]) > 1e-3  # the point has a non-trivial Ito term to detect
    got = numeric_generator(lambda v: v[0] * v[1], xv, f, g, Q, noise_degree=2)
    want = xv[1] * f[0] + xv[0] * f[1] + D[0, 1]
    assert got == pytest.approx(want, rel=1e-12)
    doubled = numeric_generator(lambda v: v[0] * v[1], xv, f, g, 2 * np.asarray(Q), noise_degree=2)
    assert doubled - got == pytest.approx(D[0, 1], rel=1e-9)
    silent = numeric_generator(lambda v: v[0] * v[1], xv, f, g, 0 * np.asarray(Q), noise_degree=2)
    assert silent == pytest.approx(xv[1] * f[0] + xv[0] * f[1], rel=1e-12)


def test_y_free_of_state_has_zero_generator(planar):
    sde, x, t, p = planar
    Ly = generator(ca.vertcat(p[0] * 3.0, ca.SX(2.0)), sde)
    assert np.all(np.array(fun(Ly, x, t, p)([0.3, 0.2], 0.1, [1.0, 0.2])) == 0)


# -- the paper's two-body section ---------------------------------------------------------


@pytest.fixture(scope="module")
def two_body():
    """dr = v dt, dv = -mu r / |r|^3 dt + dB, E[dB dB^T] = Q dt with Q a general symmetric
    matrix parameter (eq. (tbd); f = [v; -mu r/|r|^3], g = [0; I])."""
    r, v = ca.SX.sym("r", 3), ca.SX.sym("v", 3)
    x = ca.vertcat(r, v)
    gm = ca.SX.sym("gm")
    Qs = ca.SX.sym("Q", 3, 3)
    f = ca.vertcat(v, -gm * r / ca.norm_2(r) ** 3)
    g = ca.vertcat(ca.SX.zeros(3, 3), ca.SX.eye(3))
    sde = casmom.SDE(x, f, g, Qs, params=(casmom.Param("gm", gm, 1.0), casmom.Param("Q", Qs, np.eye(3))))
    h = ca.sumsqr(ca.cross(r, v))  # |r x v|^2
    return sde, r, v, x, gm, Qs, h


def integer_points(rng, n):
    """n random points (r, v, Q): r, v integers in [-9, 9]; Q = B B^T for an integer B (symmetric
    PSD, generally non-diagonal).  All two-body polynomials evaluate exactly at these points."""
    for _ in range(n):
        B = rng.integers(-3, 4, size=(3, 3)).astype(float)
        yield rng.integers(-9, 10, 3).astype(float), rng.integers(-9, 10, 3).astype(float), B @ B.T


def np_h(r, v):
    return (r @ r) * (v @ v) - (r @ v) ** 2


def np_vvec(r, v):
    """The paper's v := |r|^2 rdot - (r . rdot) r (rdot is our v)."""
    return (r @ r) * v - (r @ v) * r


def test_two_body_h_is_invariant(two_body):
    """h_x^T f = 0: the transport part of L h vanishes (up to rounding: f has 1/|r|^3)."""
    sde, r, v, x, gm, Qs, h = two_body
    F = fun(drift_part(h, sde), x, gm)
    rng = np.random.default_rng(1)
    for _ in range(5):
        xv = rng.normal(size=6)
        scale = 4 * np.linalg.norm(xv) ** 3 * (1 + np.linalg.norm(xv) ** -2)
        assert abs(float(F(xv, 1.3))) < 1e-13 * scale


def test_two_body_gradients(two_body):
    """The paper's dh/dr = 2|v|^2 r - 2 (v.r) v and dh/dv = 2|r|^2 v - 2 (v.r) r: correct."""
    sde, r, v, x, gm, Qs, h = two_body
    F = fun(ca.gradient(h, x), x)
    for rv, vv, _ in integer_points(np.random.default_rng(2), 10):
        want = np.concatenate([2 * (vv @ vv) * rv - 2 * (vv @ rv) * vv, 2 * (rv @ rv) * vv - 2 * (vv @ rv) * rv])
        np.testing.assert_array_equal(np.array(F(np.concatenate([rv, vv]))).ravel(), want)


def paper_Hh(rv, vv):
    """H_h exactly as printed: the same off-diagonal block in both positions."""
    off = 2 * np.outer(rv, vv) - np.outer(vv, rv) - (rv @ vv) * np.eye(3)
    return np.block([[(vv @ vv) * np.eye(3) - np.outer(vv, vv), off], [off, (rv @ rv) * np.eye(3) - np.outer(rv, rv)]])


def test_erratum_E6_Hh_lower_left_block(two_body):
    """E6: H_h = 1/2 d^2h/dx dx^T is symmetric; its lower-left block is the transpose of the
    upper-right, 2 v r^T - r v^T - (r.v) I, not the printed 2 r v^T - v r^T - (r.v) I.  The
    printed matrix misses by 3 (r v^T - v r^T) there; the other three blocks are right."""
    sde, r, v, x, gm, Qs, h = two_body
    F = fun(0.5 * ca.hessian(h, x)[0], x)
    for rv, vv, _ in integer_points(np.random.default_rng(3), 10):
        H = np.array(F(np.concatenate([rv, vv])))
        P = paper_Hh(rv, vv)
        np.testing.assert_array_equal(H[:3, :3], P[:3, :3])
        np.testing.assert_array_equal(H[:3, 3:], P[:3, 3:])
        np.testing.assert_array_equal(H[3:, 3:], P[3:, 3:])
        np.testing.assert_array_equal(P[3:, :3] - H[3:, :3], 3 * (np.outer(rv, vv) - np.outer(vv, rv)))
    # independent: the lower-left block as a central difference of the exact gradient dh/dv
    rv, vv = np.array([1.0, -2.0, 0.5]), np.array([0.3, 0.8, -1.1])
    e = 1e-6
    dhv = lambda rr: 2 * (rr @ rr) * vv - 2 * (vv @ rr) * rr  # noqa: E731
    fd = 0.5 * np.column_stack([(dhv(rv + e * u) - dhv(rv - e * u)) / (2 * e) for u in np.eye(3)])
    np.testing.assert_allclose(fd, 2 * np.outer(vv, rv) - np.outer(rv, vv) - (rv @ vv) * np.eye(3), atol=1e-8)


def test_two_body_GtHG_and_mean_rate(two_body):
    """(htbdhess) G^T H_h G Q = |r|^2 Q - r r^T Q and d/dt E[h] = E[|r|^2 tr Q - r^T Q r]: both
    correct, for a general (non-diagonal) Q; checked exactly at integer points and against the
    numeric generator.  (The lower-left block of E6 never enters: G selects the v-v block.)"""
    sde, r, v, x, gm, Qs, h = two_body
    G = sde.diffusion
    GtHG_Q = ca.mtimes([G.T, 0.5 * ca.hessian(h, x)[0], G, Qs])
    F = fun(ca.vertcat(ca.vec(GtHG_Q), generator(h, sde)), x, gm, ca.vec(Qs))
    rng = np.random.default_rng(4)
    for rv, vv, Q in integer_points(rng, 10):
        out = np.array(F(np.concatenate([rv, vv]), 0.0, Q.ravel(order="F"))).ravel()
        np.testing.assert_array_equal(out[:9].reshape(3, 3, order="F"), (rv @ rv) * Q - np.outer(rv, rv) @ Q)
        # gm = 0 makes the transport term exactly zero at integer points (it is zero anyway)
        assert out[9] == (rv @ rv) * np.trace(Q) - rv @ Q @ rv
    rv, vv, Q = next(integer_points(rng, 1))
    xv = np.concatenate([rv, vv])
    f = np.concatenate([vv, -1.0 * rv / np.linalg.norm(rv) ** 3])
    num = numeric_generator(lambda z: np_h(z[:3], z[3:]), xv, f, np.vstack([np.zeros((3, 3)), np.eye(3)]), Q, 2)
    assert num == pytest.approx((rv @ rv) * np.trace(Q) - rv @ Q @ rv, rel=1e-9)


def test_two_body_mean_rate_bounds(two_body):
    """The paper's E|r|^2 (tr Q - lam_M) <= d/dt E[h] <= E|r|^2 (tr Q - lam_m): correct, since
    the integrand |r|^2 tr Q - r^T Q r lies pointwise in |r|^2 [tr Q - lam_M, tr Q - lam_m];
    both ends are attained (r along an eigenvector)."""
    rng = np.random.default_rng(5)
    B = rng.normal(size=(3, 3))
    Q = B @ B.T
    lam, vecs = np.linalg.eigh(Q)
    rs = rng.normal(size=(2000, 3))
    integrand = np.sum(rs**2, 1) * np.trace(Q) - np.einsum("ni,ij,nj->n", rs, Q, rs)
    r2 = np.sum(rs**2, 1)
    assert np.all(integrand >= r2 * (np.trace(Q) - lam[-1]) - 1e-12 * r2 * np.trace(Q))
    assert np.all(integrand <= r2 * (np.trace(Q) - lam[0]) + 1e-12 * r2 * np.trace(Q))
    for k, bound in ((-1, np.trace(Q) - lam[-1]), (0, np.trace(Q) - lam[0])):
        e = vecs[:, k]
        assert np.trace(Q) - e @ Q @ e == pytest.approx(bound, rel=1e-12)


def paper_Rh_integrand(rv, vv, Q):
    """The paper's R_h' integrand, as printed before eq. (Rhdot)."""
    rr, rd, vQv, rQr, vQr = rv @ rv, rv @ vv, vv @ Q @ vv, rv @ Q @ rv, vv @ Q @ rv
    return (2 * (rr * np.trace(Q) - rQr) * (rr * (vv @ vv) - rd**2) + 4 * rr**2 * vQv + 4 * rd**2 * rQr
            - 8 * rr * rd * vQr)


def test_two_body_Rh_rate_and_Rhdot(two_body):
    """The R_h = E[h^2] rate: L(h^2) = 2 h L h + h_x^T D h_x.  The paper's expanded integrand, its
    v-form (Rhdot) 2 [tr Q |v|^2 - (r^T Q r/|r|^2) |v|^2 + 2 v^T Q v], the identities
    |v|^2 = h |r|^2 and v^T Q v = |r|^4 rdot^T Q rdot + ...: all correct (exact at integer
    points against casmom.generator, and against the numeric generator)."""
    sde, r, v, x, gm, Qs, h = two_body
    F = fun(generator(h**2, sde), x, gm, ca.vec(Qs))
    rng = np.random.default_rng(6)
    for rv, vv, Q in integer_points(rng, 10):
        got = float(F(np.concatenate([rv, vv]), 0.0, Q.ravel(order="F")))
        assert got == paper_Rh_integrand(rv, vv, Q)
        w = np_vvec(rv, vv)
        rr = rv @ rv
        assert w @ w == np_h(rv, vv) * rr
        assert w @ Q @ w == rr**2 * (vv @ Q @ vv) + (rv @ vv) ** 2 * (rv @ Q @ rv) - 2 * rr * (rv @ vv) * (vv @ Q @ rv)
        # (Rhdot) multiplied through by |r|^2 to stay in exact integer arithmetic
        assert got * rr == 2 * (np.trace(Q) * (w @ w) * rr - (rv @ Q @ rv) * (w @ w) + 2 * (w @ Q @ w) * rr)
    rv, vv, Q = next(integer_points(rng, 1))
    num = numeric_generator(lambda z: np_h(z[:3], z[3:]) ** 2, np.concatenate([rv, vv]),
                            np.concatenate([vv, -rv / np.linalg.norm(rv) ** 3]),
                            np.vstack([np.zeros((3, 3)), np.eye(3)]), Q, noise_degree=4)
    assert num == pytest.approx(paper_Rh_integrand(rv, vv, Q), rel=1e-9)


def test_erratum_E7_isotropic_noise_factor_8p_not_24p(two_body):
    """E7: for Q = p I the paper's (Rhdot1) reads R_h' = 24 p E|v|^2 = 24 p E[h |r|^2].
    From (Rhdot): tr Q = 3p, r^T Q r/|r|^2 = p, v^T Q v = p |v|^2, so
    R_h' = 2 E[3p |v|^2 - p |v|^2 + 2 p |v|^2] = 8 p E|v|^2.  Symbolic: casmom's L(h^2) at integer
    points equals 8 p |v|^2 exactly and is 1/3 of the paper's; independent: the numeric
    generator; and the paper's own bounds (Rhdot2) collapse to 8 p at lam_m = lam_M = p."""
    sde, r, v, x, gm, Qs, h = two_body
    F = fun(generator(h**2, sde), x, gm, ca.vec(Qs))
    rng = np.random.default_rng(7)
    checked = 0
    for _ in range(40):
        rv, vv = rng.integers(-9, 10, 3).astype(float), rng.integers(-9, 10, 3).astype(float)
        p = float(rng.integers(1, 6))
        got = float(F(np.concatenate([rv, vv]), 0.0, (p * np.eye(3)).ravel()))
        w2 = np_vvec(rv, vv) @ np_vvec(rv, vv)
        assert got == 8 * p * w2
        if w2 > 0:
            assert 24 * p * w2 - got == 16 * p * w2  # the paper's is 3x ours
            checked += 1
    assert checked >= 30
    # independent numeric generator, away from integer points
    rv, vv, p = np.array([1.1, -0.4, 0.3]), np.array([0.2, 0.9, -0.5]), 0.37
    num = numeric_generator(lambda z: np_h(z[:3], z[3:]) ** 2, np.concatenate([rv, vv]),
                            np.concatenate([vv, -rv / np.linalg.norm(rv) ** 3]),
                            np.vstack([np.zeros((3, 3)), np.eye(3)]), p * np.eye(3), noise_degree=4)
    w2 = np_vvec(rv, vv) @ np_vvec(rv, vv)
    assert num == pytest.approx(8 * p * w2, rel=1e-9)
    assert abs(num - 24 * p * w2) > 10 * p * w2
    # the paper's own general bounds at lam_m = lam_M = p
    trQ, lm, lM = 3 * p, p, p
    assert 2 * (trQ + 2 * lm - lM) == pytest.approx(8 * p) and 2 * (trQ + 2 * lM - lm) == pytest.approx(8 * p)


def test_two_body_Rh_bounds(two_body):
    """(Rhdot2) 2 (tr Q + 2 lam_m - lam_M) |v|^2 <= L(h^2) <= 2 (tr Q + 2 lam_M - lam_m) |v|^2:
    correct pointwise (checked with casmom's L(h^2) at random points, non-isotropic Q)."""
    sde, r, v, x, gm, Qs, h = two_body
    F = fun(generator(h**2, sde), x, gm, ca.vec(Qs))
    rng = np.random.default_rng(8)
    B = rng.normal(size=(3, 3))
    Q = B @ B.T
    lam = np.linalg.eigvalsh(Q)
    lo, hi = 2 * (np.trace(Q) + 2 * lam[0] - lam[-1]), 2 * (np.trace(Q) + 2 * lam[-1] - lam[0])
    ratios = []
    for _ in range(300):
        rv, vv = rng.normal(size=3), rng.normal(size=3)
        w2 = np_vvec(rv, vv) @ np_vvec(rv, vv)
        ratios.append(float(F(np.concatenate([rv, vv]), 0.0, Q.ravel(order="F"))) / w2)
    ratios = np.array(ratios)
    assert np.all(ratios >= lo * (1 - 1e-12)) and np.all(ratios <= hi * (1 + 1e-12))
    assert ratios.min() < ratios.max()  # not a degenerate check: the ratio does vary
