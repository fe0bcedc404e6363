"""Ornstein-Uhlenbeck process (linear SDE), the exact reference for every closure.

    dx = A x dt + B dB,   E[dB dB^T] = Q dt

Mean and covariance are Gaussian for all time and solve
``dmu/dt = A mu``, ``dSigma/dt = A Sigma + Sigma A^T + B Q B^T`` exactly.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from ..sde import SDE, Param

__all__ = ["ornstein_uhlenbeck"]


def ornstein_uhlenbeck(n: int = 2, A=None, B=None, Q=None) -> SDE:
    """Linear SDE of dimension ``n`` with parameters ``A`` (n,n), ``B`` (n,n), ``Q`` (n,n).

    Defaults: ``A = -I``, ``B = I``, ``Q = I``.  The invariant-free exact reference.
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
