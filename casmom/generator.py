r"""The Itô generator of an SDE, applied symbolically.

For $dx = f\,dt + g\,dB$ with $\mathbb{E}[dB\,dB^\top] = Q\,dt$ and $D = gQg^\top$,

$$
(Ly)(x) = y_x(x)^\top f(t, x, p) + \tfrac12 \operatorname{tr}\big(y_{xx}(x)\,D(t, x, p)\big),
\qquad \frac{d}{dt}\,\mathbb{E}[y(X)] = \mathbb{E}[(Ly)(X)]
$$

(Theorem 1 of Joshi & Subbarao; the paper writes $H_y = \frac12 y_{xx}$). `y` may be a
scalar, a vector or a matrix; $L$ acts entry by entry.
"""

from __future__ import annotations

import casadi as ca

from .sde import SDE

__all__ = ["generator", "drift_part", "diffusion_part"]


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
    r"""The Itô correction $\frac12 \operatorname{tr}(y_{xx} D)$ of $Ly$, entry by entry.

    Parameters
    ----------
    y : casadi.SX
        Scalar, vector or matrix expression in the state of `sde`.
    sde : SDE
        The SDE whose $D = gQg^\top$ is used.

    Returns
    -------
    casadi.SX
        Same shape as `y`.

    Notes
    -----
    Computed as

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
    r"""The generator $Ly = y_x^\top f + \frac12 \operatorname{tr}(y_{xx}\, gQg^\top)$, entry by entry.

    Parameters
    ----------
    y : casadi.SX
        Scalar, vector or matrix expression in the state, time and parameters of `sde`.
    sde : SDE
        The Itô SDE $dx = f\,dt + g\,dB$, $\mathbb{E}[dB\,dB^\top] = Q\,dt$.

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
    return drift_part(y, sde) + diffusion_part(y, sde)
