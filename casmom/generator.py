"""The generator of an SDE (or of a jump process), applied symbolically.

For ``dx = f dt + g dB`` with ``E[dB dB^T] = Q dt`` and ``D = g Q g^T`` (or ``D`` given)::

    (L y)(x) = y_x(x)^T f(t, x, p) + 1/2 tr( y_xx(x) D(t, x, p) )
    d/dt E[y(X)] = E[(L y)(X)]

(Theorem 1 of Joshi & Subbarao; the paper writes ``H_y = 1/2 y_xx``.)  For a pure-jump
process (``SDE(jumps=...)``, a reaction network's master equation) with jumps ``s_r`` at
rates ``a_r(x)``::

    (L y)(x) = sum_r a_r(x) (y(x + s_r) - y(x))

whose first-order part is the same transport ``y_x^T f`` with ``f = sum_r a_r s_r``.
``y`` may be a scalar, a vector or a matrix; ``L`` acts entry by entry.
"""

from __future__ import annotations

import casadi as ca

from .sde import SDE

__all__ = ["generator", "drift_part", "diffusion_part", "carre_du_champ"]


def drift_part(y: ca.SX, sde: SDE) -> ca.SX:
    """``y_x^T f`` entry-wise (the transport term of ``L y``), same shape as ``y``."""
    y = ca.SX(y)
    flat = ca.vec(y)
    out = ca.mtimes(ca.jacobian(flat, sde.state), sde.drift)
    return ca.reshape(out, y.shape[0], y.shape[1])


def diffusion_part(y: ca.SX, sde: SDE) -> ca.SX:
    """``L y - y_x^T f`` entry-wise, same shape as ``y``: for an SDE the Ito correction
    ``1/2 tr(y_xx D)``; for a jump process ``sum_r a_r (y(x + s_r) - y(x)) - y_x^T f``.

    The Ito term is computed as ``1/2 sum_l d/dx_l (y_x D)[:, l]`` so one Jacobian of
    ``y_x D`` gives every entry, instead of one Hessian per entry.  ``D`` is held constant
    in that derivative (a placeholder symbol, substituted afterwards): for a
    state-dependent diffusion ``d/dx (y_x D)`` would otherwise add the spurious term
    ``y_x dD/dx``.
    """
    y = ca.SX(y)
    if sde.jumps:
        return _jump_generator(y, sde) - drift_part(y, sde)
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
    """``L y`` entry-wise, same shape as ``y``: ``y_x^T f + 1/2 tr(y_xx D)`` for an SDE,
    ``sum_r a_r (y(x + s_r) - y(x))`` for a jump process."""
    y = ca.SX(y)
    if sde.jumps:
        return _jump_generator(y, sde)
    return drift_part(y, sde) + diffusion_part(y, sde)


def carre_du_champ(u: ca.SX, sde: SDE) -> ca.SX:
    """``Gamma(U) = L(U^2) - 2 U L U`` of a scalar ``U``: ``U_x^T D U_x`` for an SDE,
    ``sum_r a_r (U(x + s_r) - U(x))^2`` for a jump process. ``d/dt Var U`` is
    ``E[2 (U - E U) L U + Gamma(U)]``."""
    u = ca.SX(u)
    if sde.jumps:
        x = sde.state
        return sum((a * (ca.substitute(u, x, x + ca.DM(s)) - u) ** 2 for s, a in sde.jumps), ca.SX(0))
    ux = ca.gradient(u, sde.state)
    return ca.mtimes([ux.T, sde.diffusion_matrix, ux])


def _jump_generator(y: ca.SX, sde: SDE) -> ca.SX:
    x = sde.state
    acc = ca.SX.zeros(*y.shape)
    for s, a in sde.jumps:
        acc += a * (ca.substitute(y, x, x + ca.DM(s)) - y)
    return acc
