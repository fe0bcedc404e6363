r"""Perturbed two-body problem: relative orbit under white-noise accelerations.

$$
dr = v\,dt, \qquad dv = -\mu\,\frac{r}{|r|^3}\,dt + dB, \qquad \mathbb{E}[dB\,dB^\top] = Q\,dt .
$$

State $x = (r, v) \in \mathbb{R}^6$, $f = (v, -\mu r/|r|^3)$, $g = [0;\ I_3]$ (noise in the
velocity only), so $D = g Q g^\top = \begin{bmatrix} 0 & 0 \\ 0 & Q \end{bmatrix}$.
Invariants of the unperturbed orbit: the squared specific angular momentum
$h = |r \times v|^2$ (a polynomial of degree 4) and the specific energy
$E = \frac12 |v|^2 - \mu/|r|$ (not a polynomial).

Both generators are simple, whatever the closure:

$$
L h = \operatorname{tr}(Q)\,|r|^2 - r^\top Q r, \qquad L E = \tfrac12 \operatorname{tr} Q,
$$

the first of degree 2 (exact given the true second moments), the second a constant
($E_x^\top f = 0$ and $E_{vv} = I$: no closure at all).

The model is singular at $r = 0$ (the drift divides by $|r|^3$); casmom reports
initial moments or sigma points that reach it instead of passing NaNs on. Default
values: canonical units ($\mu = 1$, distance unit DU and time unit TU such that the
circular orbit of radius 1 has period $2\pi$), $Q = \operatorname{diag}(10^{-5}, 2\cdot
10^{-5}, 4\cdot 10^{-5})$. The objects returned also carry the paper's bounds on
$\mathbb{E}[h]$ and $\mathbb{E}[h^2]$
([`angular_momentum_bounds`][casmom.bounds.angular_momentum_bounds]) as derived outputs.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from ..bounds import angular_momentum_bounds
from ..sde import SDE, Param
from ..transform.coordinates import Coordinates

__all__ = [
    "two_body", "two_body_j2", "DEFAULT_CASE", "J2_CASE", "equinoctial", "COORDINATES", "DEFAULT_COORDINATES",
    "KEPLER_NEWTON_STEPS",
]

#: The validation study's case (issue 3), canonical units.
DEFAULT_CASE = {
    "mu": 1.0,  # DU^3/TU^2
    "Q": np.array([1e-5, 2e-5, 4e-5]),  # DU^2/TU^3, acceleration-noise intensities (diagonal)
    "mean0": np.array([1.0, 0.0, 0.0, 0.0, 1.1, 0.2]),  # r in DU, v in DU/TU (an inclined ellipse)
    "cov0": 1e-6 * np.eye(6),
    "t_final": 10.0,  # TU (about 1.1 orbital periods)
    "dt_out": 0.05,  # TU
}


def two_body(mu: float = DEFAULT_CASE["mu"], Q=DEFAULT_CASE["Q"]) -> SDE:
    r"""Two-body SDE with state `(rx, ry, rz, vx, vy, vz)`.

    Parameters
    ----------
    mu : float
        Gravitational parameter $\mu > 0$; default 1 (canonical units).
    Q : array_like (3,) or (3, 3)
        Acceleration-noise covariance: 3 values (a diagonal $Q$, parameter of shape (3,),
        $\ge 0$) or a symmetric positive semi-definite 3x3 matrix (parameter of shape
        (3, 3)); the shape of the value picks the parameter's shape. Default
        `(1e-5, 2e-5, 4e-5)`.

    Returns
    -------
    SDE
        Invariants `h` and `E`; derived outputs the bounds on $\mathbb{E}[h]$, $\mathbb{E}[h^2]$.

    Raises
    ------
    ValueError
        If `Q` has another shape.

    Notes
    -----
    The values are the parameters' defaults, overridable at propagation time.

    Examples
    --------
    >>> sde = two_body()
    >>> sde.n, sorted(sde.invariants)
    (6, ['E', 'h'])
    """
    Qv = np.asarray(Q, dtype=float)
    if Qv.shape == (3,):
        Qs = ca.SX.sym("Q", 3)
        noise_cov = ca.diag(Qs)
        q_param = Param("Q", Qs, Qv, unit="DU^2/TU^3", description="acceleration-noise intensities (diagonal of Q)",
                        nonnegative=True)
    elif Qv.shape == (3, 3):
        Qs = ca.SX.sym("Q", 3, 3)
        noise_cov = Qs  # symmetry and semi-definiteness are checked at the parameter values
        q_param = Param("Q", Qs, Qv, unit="DU^2/TU^3", description="acceleration-noise covariance")
    else:
        raise ValueError(
            f"two_body: Q must be 3 noise intensities (a diagonal covariance) or a 3x3 symmetric matrix, "
            f"got shape {Qv.shape} ({np.array2string(Qv, threshold=12)})"
        )
    x = ca.SX.sym("x", 6)
    r, v = x[:3], x[3:]
    mus = ca.SX.sym("mu")
    r2 = ca.dot(r, r)
    accel = -mus * r / (r2 * ca.sqrt(r2))
    h = ca.sumsqr(ca.cross(r, v))
    energy = 0.5 * ca.dot(v, v) - mus / ca.sqrt(r2)
    return SDE(
        state=x,
        drift=ca.vertcat(v, accel),
        diffusion=ca.vertcat(ca.SX(3, 3), ca.SX.eye(3)),  # structural zeros: no noise on r
        noise_cov=noise_cov,
        params=(
            Param("mu", mus, mu, unit="DU^3/TU^2", description="gravitational parameter", positive=True),
            q_param,
        ),
        invariants={"h": h, "E": energy},
        state_names=("rx", "ry", "rz", "vx", "vy", "vz"),
        name="two-body",
        units={"state": "DU, DU/TU", "t": "TU", "h": "DU^4/TU^2", "E": "DU^2/TU^2"},
        derived=angular_momentum_bounds(r, v, "h"),
    )


#: The J2 study's case, canonical units: an inclined, slightly eccentric orbit about an oblate
#: body of radius R = 0.8 DU, velocity noise Q = 1e-6 I.
J2_CASE = {
    "J2": 1e-3, "R": 0.8, "Q": 1e-6,
    "mean0": np.array([1.0, 0.0, 0.1, 0.0, 1.0, 0.2]),
    "cov0": np.diag([1e-4] * 3 + [1e-5] * 3),
    "t_final": 10.0,
    "dt_out": 0.1,
}


def two_body_j2(mu: float = DEFAULT_CASE["mu"], J2: float = J2_CASE["J2"], R: float = J2_CASE["R"],
                Q: float = J2_CASE["Q"]) -> SDE:
    r"""The two-body problem with the $J_2$ perturbation of an oblate central body, under
    white-noise accelerations $Q\,I_3$:

    $$
    \dot v = -\mu\frac{r}{|r|^3} - \frac{3}{2} J_2 \mu \frac{R^2}{|r|^5}
    \begin{pmatrix} x (1 - 5 z^2/|r|^2) \\ y (1 - 5 z^2/|r|^2) \\ z (3 - 5 z^2/|r|^2) \end{pmatrix} .
    $$

    The perturbation is axisymmetric, so $h_z = (r \times v)_z$ is an invariant of the
    noise-free flow; $h^2 = |r \times v|^2$ is not (its moments are still propagated, with the
    transport term kept). Parameters `mu`, `J2` (both `Param`s, default 1 and 1e-3), `R` (the
    body's radius, a constant) and `Q` (the noise intensity, a `Param`).

    Examples
    --------
    >>> sorted(two_body_j2().invariants)
    ['h2', 'hz']
    """
    if not (np.isfinite(R) and R > 0):
        raise ValueError(f"two_body_j2: R (the central body's radius) must be a positive number, got {R!r}")
    x = ca.SX.sym("x", 6)
    r, v = x[:3], x[3:]
    mus, j2, q = ca.SX.sym("mu"), ca.SX.sym("J2"), ca.SX.sym("Q")
    rn = ca.sqrt(ca.dot(r, r))
    zz = 5 * r[2] ** 2 / rn**2
    accel = -mus * r / rn**3 - 1.5 * j2 * mus * R**2 / rn**5 * ca.vertcat(r[0] * (1 - zz), r[1] * (1 - zz),
                                                                         r[2] * (3 - zz))
    h = ca.cross(r, v)
    return SDE(
        state=x,
        drift=ca.vertcat(v, accel),
        diffusion=ca.vertcat(ca.SX(3, 3), ca.SX.eye(3)),
        noise_cov=q * ca.SX.eye(3),
        params=(
            Param("mu", mus, mu, unit="DU^3/TU^2", description="gravitational parameter", positive=True),
            Param("J2", j2, J2, description="the central body's oblateness coefficient"),
            Param("Q", q, Q, unit="DU^2/TU^3", description="acceleration-noise intensity (Q I)", nonnegative=True),
        ),
        invariants={"hz": h[2], "h2": ca.sumsqr(h)},
        state_names=("rx", "ry", "rz", "vx", "vy", "vz"),
        name="two-body-j2",
        units={"state": "DU, DU/TU", "t": "TU", "hz": "DU^2/TU", "h2": "DU^4/TU^2"},
    )


#: Newton steps of the equinoctial Kepler equation in the inverse of the mean-longitude
#: elements, unrolled in the expression graph: from ``K0 = lambda`` the error falls
#: quadratically, below 1e-15 within 6 steps for ``e <= 0.5`` (tested).
KEPLER_NEWTON_STEPS = 8


def equinoctial(longitude: str = "true") -> Coordinates:
    """Modified equinoctial elements ``y = (p, f, g, h, k, L)`` (Walker, Ireland & Owens,
    Celest. Mech. 36, 1985) of the state ``(r, v)``, gravitational parameter ``mu``;
    ``longitude='mean'``: the same with the mean longitude ``lambda`` in place of ``L``.

    From ``r, v``: ``w = r x v``, ``p = |w|^2 / mu`` (semi-latus rectum), ``w_hat = w / |w|``,
    ``h = -w_hat_y / (1 + w_hat_z) = tan(i/2) cos(Omega)``, ``k = w_hat_x / (1 + w_hat_z) =
    tan(i/2) sin(Omega)``; the equinoctial frame ``f_hat = (1 - k^2 + h^2, 2hk, -2k) / s^2``,
    ``g_hat = (2hk, 1 + k^2 - h^2, 2h) / s^2`` with ``s^2 = 1 + h^2 + k^2``; the eccentricity
    vector ``e = v x w / mu - r / |r|`` gives ``f = e . f_hat = e cos(omega + Omega)``,
    ``g = e . g_hat = e sin(omega + Omega)``, and ``L = atan2(r . g_hat, r . f_hat)`` is the
    true longitude ``Omega + omega + nu`` (an angle: unwrapped, never reduced mod 2 pi, in the ODE).

    Back (``a^2 = h^2 - k^2``, ``q = 1 + f cos L + g sin L``, ``|r| = p / q``)::

        r = |r| / s^2 (cos L + a^2 cos L + 2hk sin L,  sin L - a^2 sin L + 2hk cos L,  2(h sin L - k cos L))
        v = -sqrt(mu/p) / s^2 (sin L + a^2 sin L - 2hk cos L + g - 2fhk + a^2 g,
                               -cos L + a^2 cos L + 2hk sin L - f + 2ghk + a^2 f,
                               -2(h cos L + k sin L + fh + gk))

    Mean longitude (Broucke & Cefola, Celest. Mech. 5, 1972): with ``b = 1/(1 + sqrt(1 - f^2 - g^2))``,
    the semi-major axis ``A = p / (1 - f^2 - g^2)`` and ``(X, Y) = |r| (cos L, sin L)`` in the
    equinoctial frame, the eccentric longitude ``K`` has
    ``cos K = f + ((1 - f^2 b) X - f g b Y) / (A sqrt(1 - f^2 - g^2))``,
    ``sin K = g + ((1 - g^2 b) Y - f g b X) / (A sqrt(1 - f^2 - g^2))``, and
    ``lambda = K - f sin K + g cos K`` (Kepler's equation, non-singular at ``e = 0``).  Back:
    ``K`` by `KEPLER_NEWTON_STEPS` Newton steps from ``K = lambda``, then
    ``X = A ((1 - g^2 b) cos K + f g b sin K - f)``, ``Y = A ((1 - f^2 b) sin K + f g b cos K - g)``
    give ``cos L``, ``sin L``.  Noise-free, ``lambda`` moves at the constant mean motion
    ``n = sqrt(mu (1 - f^2 - g^2)^3 / p^3)``.

    Why these elements: they are non-singular for circular (``e = 0``) and equatorial
    (``i = 0``) orbits -- the classical elements lose ``omega`` and ``Omega`` there -- singular
    only for retrograde equatorial orbits (``i = pi``); and five of the six are constants of
    the noise-free motion (only the longitude moves), so the noise diffuses slow variables and
    the along-track phase spread that bends a Cartesian Gaussian into a banana is one
    coordinate.  ``L`` moves at ``dL/dt = sqrt(mu p) (q / p)^2``, fast at perigee, which
    stretches the cloud unevenly along ``L`` (skewness -0.13 at t = 10 on the default case);
    ``lambda`` moves at a rate constant along the orbit (skewness 0.02): see docs/coordinates.md.
    The invariants take simple forms: ``|r x v|^2 = mu p`` and ``E = -mu (1 - f^2 - g^2) / (2 p)``.
    """
    if longitude not in ("true", "mean"):
        raise ValueError(
            f"equinoctial(longitude=...) must be 'true' (the modified equinoctial elements, L) or 'mean' "
            f"(the mean longitude lambda), got {longitude!r}"
        )
    x = ca.SX.sym("x", 6)
    mu = ca.SX.sym("mu")
    r, v = x[:3], x[3:]
    w = ca.cross(r, v)
    wn = ca.norm_2(w)
    what = w / wn
    h = -what[1] / (1 + what[2])
    k = what[0] / (1 + what[2])
    s2 = 1 + h**2 + k**2
    fhat = ca.vertcat(1 - k**2 + h**2, 2 * h * k, -2 * k) / s2
    ghat = ca.vertcat(2 * h * k, 1 + k**2 - h**2, 2 * h) / s2
    ecc = ca.cross(v, w) / mu - r / ca.norm_2(r)
    p_, f_, g_ = ca.dot(w, w) / mu, ca.dot(ecc, fhat), ca.dot(ecc, ghat)
    X_, Y_ = ca.dot(r, fhat), ca.dot(r, ghat)
    if longitude == "true":
        lon = ca.atan2(Y_, X_)
    else:
        root = ca.sqrt(1 - f_**2 - g_**2)
        b_ = 1 / (1 + root)
        A_ = p_ / (1 - f_**2 - g_**2)
        cK = f_ + ((1 - f_**2 * b_) * X_ - f_ * g_ * b_ * Y_) / (A_ * root)
        sK = g_ + ((1 - g_**2 * b_) * Y_ - f_ * g_ * b_ * X_) / (A_ * root)
        lon = ca.atan2(sK, cK) - f_ * sK + g_ * cK
    forward = ca.vertcat(p_, f_, g_, h, k, lon)

    y = ca.SX.sym("y", 6)
    p, f, g, hh, kk, lam = (y[i] for i in range(6))
    if longitude == "true":
        cl, sl = ca.cos(lam), ca.sin(lam)
        transport = ca.sqrt(mu * p) * ((1 + f * cl + g * sl) / p) ** 2
    else:
        K = lam
        for _ in range(KEPLER_NEWTON_STEPS):
            K = K - (K - f * ca.sin(K) + g * ca.cos(K) - lam) / (1 - f * ca.cos(K) - g * ca.sin(K))
        root = ca.sqrt(1 - f**2 - g**2)
        b_ = 1 / (1 + root)
        A_ = p / (1 - f**2 - g**2)
        cK, sK = ca.cos(K), ca.sin(K)
        X = A_ * ((1 - g**2 * b_) * cK + f * g * b_ * sK - f)
        Y = A_ * ((1 - f**2 * b_) * sK + f * g * b_ * cK - g)
        rn_ = ca.sqrt(X**2 + Y**2)
        cl, sl = X / rn_, Y / rn_
        transport = ca.sqrt(mu * (1 - f**2 - g**2) ** 3 / p**3)
    a2 = hh**2 - kk**2
    ss = 1 + hh**2 + kk**2
    rn = p / (1 + f * cl + g * sl)
    rr = rn / ss * ca.vertcat(cl + a2 * cl + 2 * hh * kk * sl, sl - a2 * sl + 2 * hh * kk * cl,
                              2 * (hh * sl - kk * cl))
    vv = -ca.sqrt(mu / p) / ss * ca.vertcat(
        sl + a2 * sl - 2 * hh * kk * cl + g - 2 * f * hh * kk + a2 * g,
        -cl + a2 * cl + 2 * hh * kk * sl - f + 2 * g * hh * kk + a2 * f,
        -2 * (hh * cl + kk * sl + f * hh + g * kk),
    )
    mean = longitude == "mean"
    return Coordinates(
        name="equinoctial-mean" if mean else "equinoctial",
        x=x,
        forward=forward,
        y=y,
        inverse=ca.vertcat(rr, vv),
        names=("p", "f", "g", "h", "k", "lambda" if mean else "L"),
        params={"mu": mu},
        angles=(5,),
        invariants={"h": mu * p, "E": -mu * (1 - f**2 - g**2) / (2 * p)},
        # Kepler motion: only the longitude moves
        transport=ca.vertcat(0, 0, 0, 0, 0, transport),
        # measured on the default case (docs/coordinates.md): in the elements the drift is nearly
        # linear over the cloud, so the 12-point third-degree rule is within 1.4 % of the variance of
        # the 73-point fifth-degree one at t = 10 (0.1 % at t = 5) and builds 4x faster
        closure="gaussian:sr3",
        description=(
            f"{'equinoctial elements with the mean longitude' if mean else 'modified equinoctial elements'} "
            f"(p, f, g, h, k, {'lambda' if mean else 'L'}): non-singular for circular and equatorial orbits, "
            f"five slow elements and the {'mean' if mean else 'true'} longitude"
        ),
    )


#: The model's better coordinates, by name (``casmom.transform.transform(two_body(), COORDINATES[name]())``).
COORDINATES = {"equinoctial": equinoctial, "equinoctial-mean": lambda: equinoctial("mean")}

#: The coordinates the model recommends (a key of `COORDINATES`): on the default case a
#: single Gaussian in them maps back to every state variance within 1.4 % of a 10^5-path Monte
#: Carlo at t = 5 and 10 (docs/coordinates.md), against 10.8 % with the true longitude and 63 %
#: in Cartesian coordinates.
DEFAULT_COORDINATES = "equinoctial-mean"
