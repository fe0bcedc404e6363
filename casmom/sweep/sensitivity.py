"""Derivatives of sweep outputs with respect to parameters and initial moments, through
CVODES' own sensitivity equations (never finite differences).

For a point ``z = (p, mean0, vec cov0)`` the sweep evaluates ``y(z) = O(M(z))``: the
packed moments ``M`` at the output times, from ``m0 = initial(mean0, cov0, p)`` and the
moment ODE ``dm/dt = r(t, m, p)``, mapped through the output map ``O`` (means,
covariances, invariant moments).  A quantity ``theta`` the user names moves ``z`` along
a fixed direction ``s_theta`` (a unit vector for ``J[1]`` or ``mean0[0]``; ``e_ij + e_ji``
for ``cov0[i,j]``, which sets both symmetric entries), so

    dy/dtheta = (dy/dz) s_theta,

and all ``k`` named quantities at once are ``(dy/dz) S`` with ``S = [s_1 ... s_k]``.

Two ways CasADi differentiates through the integrator:

* ``'forward'``: ``jtimes(y, z, S)``: CVODES integrates the ``k`` forward sensitivity
  systems ``dS_m/dt = r_m S_m + r_p S_p`` alongside the moments (one augmented,
  error-controlled solve); cost grows with ``k``.
* ``'adjoint'``: ``(J^T I_ny)^T S`` through ``jtimes(..., tr=True)``: one backward
  (adjoint) solve per output component, whose parameter gradients are backward
  quadratures; pays when there are more named quantities than scalar outputs
  (``k > ny``).  CasADi's CVODES interface does *not* error-control those quadratures
  by default (``quad_err_con=False``), and then returns wrong derivatives: with
  CasADi 3.8.2 the reproduction of casadi/casadi#4383 (``dx/dt = a(1-t) + (b+c) t``,
  ``x(1) = (a+b+c)/2``) gives ``[0.768, 0.232, 0.232]`` for ``ca.jacobian(x(1), (a,b,c))``
  instead of ``[0.5, 0.5, 0.5]``.  The issue's title blames "3 or more directions";
  the mechanism is that ``ca.jacobian`` switches to reverse mode when the inputs
  outnumber the outputs (2 parameters: forward, right).  Forward ``jtimes`` with 3, 4,
  6 directions is right.  So casmom never calls ``ca.jacobian`` on an integrator: it
  asks forward or adjoint derivatives explicitly, and builds adjoint-mode integrators
  with ``quad_err_con=True``, which makes the reproduction exact (tests:
  ``tests/test_sensitivity.py``).
"""

from __future__ import annotations

from typing import Literal

import casadi as ca
import numpy as np

__all__ = ["SensitivityMode", "seed_matrix", "directional_derivatives", "choose_mode", "integrator_options"]

SensitivityMode = Literal["auto", "forward", "adjoint"]
_MODES = ("auto", "forward", "adjoint")


def seed_matrix(directions: list[tuple[str, tuple[int, ...]]], *, n_p: int, n: int) -> np.ndarray:
    """The direction matrix ``S`` (``n_p + n + n*n`` rows, one column per quantity) in the
    input space ``z = (p, mean0, vec cov0)`` (``vec`` column-major).

    ``directions``: per quantity, its target (``'p'``, ``'mean0'`` or ``'cov0'``) and the
    offsets into that target it moves together (two for an off-diagonal ``cov0[i,j]``).
    """
    base = {"p": 0, "mean0": n_p, "cov0": n_p + n}
    S = np.zeros((n_p + n + n * n, len(directions)))
    for k, (target, offsets) in enumerate(directions):
        for off in offsets:
            S[base[target] + off, k] = 1.0
    return S


def choose_mode(mode: str, *, k: int, ny: int) -> Literal["forward", "adjoint"]:
    """``'auto'``: forward unless the named quantities outnumber the scalar outputs
    (``k > ny``), where one backward solve per output is cheaper than ``k`` forward
    systems."""
    if mode not in _MODES:
        raise ValueError(f"sensitivity_mode must be one of {list(_MODES)}, got {mode!r}")
    if mode == "auto":
        return "adjoint" if k > ny else "forward"
    return mode  # type: ignore[return-value]


def integrator_options(mode: str | None) -> dict:
    """Extra CVODES options a derivative mode needs: the adjoint's parameter gradients are
    backward quadratures, which must be error-controlled to be right (casadi#4383)."""
    return {"quad_err_con": True} if mode == "adjoint" else {}


def directional_derivatives(y: ca.MX, z: ca.MX, S: np.ndarray, mode: Literal["forward", "adjoint"]) -> ca.MX:
    """``(dy/dz) S`` (``ny x k``) as an MX expression, in the given mode (see the module
    docstring).  ``y`` and ``z`` are column vectors."""
    S = ca.DM(S)
    if S.shape[1] == 0:
        return ca.MX(y.shape[0], 0)
    if mode == "forward":
        return ca.jtimes(y, z, S, False)
    if mode == "adjoint":
        jt = ca.jtimes(y, z, ca.DM.eye(y.shape[0]), True)  # J^T (nz x ny), ny backward solves
        return ca.mtimes(jt.T, S)
    raise ValueError(f"mode must be 'forward' or 'adjoint', got {mode!r}")
