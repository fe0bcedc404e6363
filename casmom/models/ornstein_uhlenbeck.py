r"""Ornstein-Uhlenbeck process (linear SDE), the exact reference for every closure.

$$
dx = A x\,dt + B\,dB, \qquad \mathbb{E}[dB\,dB^\top] = Q\,dt .
$$

The state is Gaussian for all time (given a Gaussian start), and its mean and covariance
solve, exactly,

$$
\dot\mu = A\mu, \qquad \dot\Sigma = A\Sigma + \Sigma A^\top + B Q B^\top .
$$
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from ..sde import SDE, Param

__all__ = ["ornstein_uhlenbeck"]


def ornstein_uhlenbeck(n: int = 2, A=None, B=None, Q=None) -> SDE:
    r"""The linear SDE $dx = A x\,dt + B\,dB$, $\mathbb{E}[dB\,dB^\top] = Q\,dt$: the
    invariant-free exact reference.

    Parameters
    ----------
    n : int
        The state dimension.
    A, B, Q : array_like (n, n), optional
        Defaults of the parameters `A`, `B`, `Q` (each overridable at propagation time):
        $A = -I$, $B = I$, $Q = I$.

    Returns
    -------
    SDE
        States `x1` ... `xn`.

    Raises
    ------
    ValueError
        If `n` is not a positive integer.

    Examples
    --------
    >>> sde = ornstein_uhlenbeck(3)
    >>> sde.n, sde.param_names
    (3, ('A', 'B', 'Q'))
    """
    if not isinstance(n, (int, np.integer)) or n < 1:
        raise ValueError(f"ornstein_uhlenbeck: n must be a positive integer, got {n!r}")
    x = ca.SX.sym("x", n)
    As = ca.SX.sym("A", n, n)
    Bs = ca.SX.sym("B", n, n)
    Qs = ca.SX.sym("Q", n, n)
    eye = np.eye(n)
    return SDE(
        state=x,
        drift=ca.mtimes(As, x),
        diffusion=Bs,
        noise_cov=Qs,
        params=(
            Param("A", As, -eye if A is None else A, description="drift matrix"),
            Param("B", Bs, eye if B is None else B, description="diffusion matrix"),
            Param("Q", Qs, eye if Q is None else Q, description="noise covariance"),
        ),
        state_names=tuple(f"x{i + 1}" for i in range(n)),
        name="ornstein-uhlenbeck",
    )
