"""The Ito generator of an SDE, applied symbolically.

For ``dx = f dt + g dB`` with ``E[dB dB^T] = Q dt`` and ``D = g Q g^T``::

    (L y)(x) = y_x(x)^T f(t, x, p) + 1/2 tr( y_xx(x) D(t, x, p) )
    d/dt E[y(X)] = E[(L y)(X)]

(Theorem 1 of Joshi & Subbarao; the paper writes ``H_y = 1/2 y_xx``.)  ``y`` may be a
scalar, a vector or a matrix; ``L`` acts entry by entry.
"""

from __future__ import annotations

import casadi as ca

from .sde import SDE

__all__ = ["generator", "drift_part", "diffusion_part"]


def drift_part(y: ca.SX, sde: SDE) -> ca.SX:
    """``y_x^T f`` entry-wise (the transport term of ``L y``), same shape as ``y``."""
    y = ca.SX(y)
    flat = ca.vec(y)
    out = ca.mtimes(ca.jacobian(flat, sde.state), sde.drift)
    return ca.reshape(out, y.shape[0], y.shape[1])


def diffusion_part(y: ca.SX, sde: SDE) -> ca.SX:
    """``1/2 tr(y_xx D)`` entry-wise (the Ito correction of ``L y``), same shape as ``y``.

    Computed as ``1/2 sum_l d/dx_l (y_x D)[:, l]`` so one Jacobian of ``y_x D`` gives
    every entry, instead of one Hessian per entry.  ``D`` is held constant in that
    derivative (a placeholder symbol, substituted afterwards): for a state-dependent
    diffusion ``d/dx (y_x D)`` would otherwise add the spurious term ``y_x dD/dx``.
    """
    y = ca.SX(y)
    flat = ca.vec(y)
    x = sde.state
    n = sde.n
    d_const = ca.SX.sym("D_const", n, n)
    yd = ca.mtimes(ca.jacobian(flat, x), d_const)
    acc = ca.SX.zeros(flat.shape[0], 1)
    for k in range(n):
        acc += ca.jacobian(yd[:, k], x[k])
    acc = ca.substitute(acc, d_const, ca.densify(sde.diffusion_matrix))
    return ca.reshape(0.5 * acc, y.shape[0], y.shape[1])


def generator(y: ca.SX, sde: SDE) -> ca.SX:
    """``L y = y_x^T f + 1/2 tr(y_xx g Q g^T)``, entry-wise, same shape as ``y``."""
    return drift_part(y, sde) + diffusion_part(y, sde)
