r"""The generator of an SDE (or of a jump process), applied symbolically.

For $dx = f\,dt + g\,dB$ with $\mathbb{E}[dB\,dB^\top] = Q\,dt$ and $D = gQg^\top$ (or $D$
given as `SDE(diffusion_matrix=...)`),

$$
(Ly)(x) = y_x(x)^\top f(t, x, p) + \tfrac12 \operatorname{tr}\big(y_{xx}(x)\,D(t, x, p)\big),
\qquad \frac{d}{dt}\,\mathbb{E}[y(X)] = \mathbb{E}[(Ly)(X)]
$$

(Theorem 1 of Joshi & Subbarao; the paper writes $H_y = \frac12 y_{xx}$). For a pure-jump
process (`SDE(jumps=...)`, a reaction network's master equation) with jumps $s_r$ at rates
$a_r(x)$,

$$
(Ly)(x) = \sum_r a_r(x)\,\big(y(x + s_r) - y(x)\big),
$$

whose first-order part is the same transport $y_x^\top f$ with $f = \sum_r a_r s_r$. `y` may
be a scalar, a vector or a matrix; $L$ acts entry by entry.
"""

from __future__ import annotations

import casadi as ca

from .sde import SDE

__all__ = ["generator", "drift_part", "diffusion_part", "carre_du_champ"]


def drift_part(y: ca.SX, sde: SDE) -> ca.SX:
    r"""The transport term $y_x^\top f$ of $Ly$, entry by entry.

    Parameters
    ----------
    y : casadi.SX
        Scalar, vector or matrix expression in the state of `sde`.
    sde : SDE
        The SDE whose drift $f$ is used.

    Returns
    -------
    casadi.SX
        Same shape as `y`: one Jacobian, $\operatorname{vec}(y)_x\, f$, reshaped.
    """
    y = ca.SX(y)
    flat = ca.vec(y)
    out = ca.mtimes(ca.jacobian(flat, sde.state), sde.drift)
    return ca.reshape(out, y.shape[0], y.shape[1])


def diffusion_part(y: ca.SX, sde: SDE) -> ca.SX:
    r"""$Ly - y_x^\top f$, entry by entry: for an SDE the Itô correction
    $\frac12 \operatorname{tr}(y_{xx} D)$; for a jump process
    $\sum_r a_r\,(y(x + s_r) - y(x)) - y_x^\top f$.

    Parameters
    ----------
    y : casadi.SX
        Scalar, vector or matrix expression in the state of `sde`.
    sde : SDE
        The SDE whose $D$ (or jumps) is used.

    Returns
    -------
    casadi.SX
        Same shape as `y`.

    Notes
    -----
    The Itô term is computed as

    $$
    \tfrac12 \operatorname{tr}(y_{xx} D) = \tfrac12 \sum_l \frac{\partial}{\partial x_l}\,(y_x \bar D)_{:,l}
    \Big|_{\bar D = D},
    $$

    so one Jacobian of $y_x \bar D$ gives every entry, instead of one Hessian per entry.
    $\bar D$ is a placeholder symbol, held constant in that derivative and substituted
    afterwards: for a state-dependent diffusion, differentiating $y_x D(x)$ would add the
    spurious term $y_x\,\partial D/\partial x$.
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
    r"""The generator $Ly$, entry by entry: $y_x^\top f + \frac12 \operatorname{tr}(y_{xx} D)$
    for an SDE, $\sum_r a_r\,(y(x + s_r) - y(x))$ for a jump process.

    Parameters
    ----------
    y : casadi.SX
        Scalar, vector or matrix expression in the state, time and parameters of `sde`.
    sde : SDE
        The Itô SDE $dx = f\,dt + g\,dB$, $\mathbb{E}[dB\,dB^\top] = Q\,dt$, or a jump process.

    Returns
    -------
    casadi.SX
        $Ly$, same shape as `y`: [`drift_part`][casmom.generator.drift_part] plus
        [`diffusion_part`][casmom.generator.diffusion_part].

    Examples
    --------
    >>> import casadi as ca
    >>> from casmom.models import ornstein_uhlenbeck
    >>> sde = ornstein_uhlenbeck()
    >>> generator(sde.state[0] ** 2, sde).shape
    (1, 1)
    """
    y = ca.SX(y)
    if sde.jumps:
        return _jump_generator(y, sde)
    return drift_part(y, sde) + diffusion_part(y, sde)


def carre_du_champ(u: ca.SX, sde: SDE) -> ca.SX:
    r"""$\Gamma(U) = L(U^2) - 2U\,LU$ of a scalar $U$: $U_x^\top D\,U_x$ for an SDE,
    $\sum_r a_r\,(U(x + s_r) - U(x))^2$ for a jump process; so that
    $\frac{d}{dt}\operatorname{Var} U = \mathbb{E}[2(U - \mathbb{E}U)\,LU + \Gamma(U)]$."""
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
