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

__all__ = ["two_body", "DEFAULT_CASE"]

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
