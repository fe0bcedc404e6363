r"""Rigid body under random torques (Euler's equations in principal axes).

$$
J\,\dot\omega = -\omega \times (J\omega) + \tau, \qquad \tau\,dt = dB, \qquad
\mathbb{E}[dB\,dB^\top] = \operatorname{diag}(Q)\,dt,
$$

so $f(\omega) = -J^{-1}(\omega \times J\omega)$, $g = J^{-1}$. Invariants of the torque-free
body: the kinetic energy $K = \frac12 \omega^\top J \omega$ and the squared angular momentum
$H_2 = |J\omega|^2$. Defaults are the paper's case (SI units, `PAPER_CASE`).
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from ..sde import SDE, Param

__all__ = ["rigid_body", "PAPER_CASE"]

#: The paper's numerical case (Joshi & Subbarao, section "Numerical Verification").
PAPER_CASE = {
    "J": np.array([10.0, 12.0, 14.0]),  # kg m^2, principal inertias
    "Q": np.array([0.005, 0.002, 0.003]),  # N^2 m^2 s, torque-noise intensities
    "mean0": np.array([0.02, 0.02, 0.02]),  # rad/s
    "cov0": 2e-5 * np.eye(3),  # rad^2/s^2
    "t_final": 100.0,  # s
    "dt_out": 0.1,  # s
}


def rigid_body(J=PAPER_CASE["J"], Q=PAPER_CASE["Q"]) -> SDE:
    r"""Rigid-body angular velocity $\omega$ (rad/s) under white-noise torques.

    Parameters
    ----------
    J : array_like (3,)
        Principal inertias (kg m$^2$, $> 0$).
    Q : array_like (3,)
        Torque-noise intensities (N$^2$ m$^2$ s, $\ge 0$): the diagonal noise covariance.

    Returns
    -------
    SDE
        States `w1`, `w2`, `w3`; invariants `K` and `H2`. The values given are the
        parameters' defaults, overridable at propagation time.

    Examples
    --------
    >>> sde = rigid_body()
    >>> sde.state_names, sorted(sde.invariants)
    (('w1', 'w2', 'w3'), ['H2', 'K'])
    """
    w = ca.SX.sym("w", 3)
    Js = ca.SX.sym("J", 3)
    Qs = ca.SX.sym("Q", 3)
    Jm = ca.diag(Js)
    Jinv = ca.diag(1 / Js)
    f = -ca.mtimes(Jinv, ca.cross(w, ca.mtimes(Jm, w)))
    Jw = ca.mtimes(Jm, w)
    return SDE(
        state=w,
        drift=f,
        diffusion=Jinv,
        noise_cov=ca.diag(Qs),
        params=(
            Param("J", Js, J, unit="kg m^2", description="principal moments of inertia", positive=True),
            Param("Q", Qs, Q, unit="N^2 m^2 s", description="torque-noise intensities", nonnegative=True),
        ),
        invariants={"K": 0.5 * ca.dot(w, Jw), "H2": ca.dot(Jw, Jw)},
        state_names=("w1", "w2", "w3"),
        name="rigid-body",
        units={"state": "rad/s", "t": "s", "K": "J", "H2": "kg^2 m^4 s^-2"},
    )
