"""One step of each SDE scheme, written once as a CasADi SX expression.

All schemes advance ``dx = f(t, x) dt + g(t, x) dB``, ``E[dB dB^T] = Q dt``, by writing
``dB = L dW`` with ``L L^T = Q`` and ``dW`` standard.  With ``b(t, x) = g(t, x) L`` (columns
``b^j``), ``h`` the step and ``xi`` standard normal draws, ``dW = sqrt(h) xi[:m]``:

``em`` -- Euler-Maruyama, weak order 1, any noise::

    x' = x + f(t, x) h + b(t, x) dW

``heun`` -- stochastic Heun for additive noise (``g`` independent of ``x``), weak
order 2 (Kloeden & Platen 1992, eq. 15.1.3; the averaged ``b`` carries the
``(db/dt) dW h / 2`` term of the order-2 weak Taylor scheme when ``g`` depends on ``t``)::

    xbar = x + f(t, x) h + b(t) dW
    x'   = x + (f(t, x) + f(t + h, xbar)) h / 2 + (b(t) + b(t + h)) dW / 2

``platen`` -- Platen's explicit (derivative-free) weak order 2 scheme for general
multi-dimensional noise (Kloeden & Platen 1992, eq. 15.1.5), with two-point variables
``V_{j1,j2} = +-h`` (``j2 < j1``), ``V_{j2,j1} = -V_{j1,j2}`` for the iterated integrals::

    ybar   = x + f h + sum_j b^j dW_j
    R+-_j  = x + f h +- b^j sqrt(h)        U+-_r = x +- b^r sqrt(h)
    x' = x + (f(t+h, ybar) + f) h / 2
       + 1/4 sum_j [ (b^j(R+_j) + b^j(R-_j) + 2 b^j) dW_j
                     + sum_{r!=j} (b^j(U+_r) + b^j(U-_r) - 2 b^j) dW_j / sqrt(h) ]
       + 1/4 sum_j [ (b^j(R+_j) - b^j(R-_j)) (dW_j^2 - h)
                     + sum_{r!=j} (b^j(U+_r) - b^j(U-_r)) (dW_j dW_r + V_{r,j}) ] / sqrt(h)

with ``f``, ``b`` at ``(t, x)`` unless written otherwise and ``b^j(R+-_j)`` at ``t + h``,
``b^j(U+-_r)`` at ``t`` (the scheme applied to the autonomous system with time as a
state).  ``V_{j1,j2} = h sign(xi[m + k])`` for the ``k``-th pair ``j2 < j1``.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca

__all__ = ["SCHEMES", "SchemeInfo", "StepExpression", "step_expression", "is_additive", "pick_scheme"]


@dataclass(frozen=True)
class SchemeInfo:
    name: str
    weak_order: int
    additive_only: bool
    description: str


SCHEMES = {
    "em": SchemeInfo("em", 1, False, "Euler-Maruyama (weak order 1, any noise)"),
    "heun": SchemeInfo("heun", 2, True, "stochastic Heun (weak order 2, additive noise only)"),
    "platen": SchemeInfo("platen", 2, False, "Platen's explicit weak order 2 scheme (any noise)"),
}


def is_additive(sde) -> bool:
    """True when the diffusion ``g`` does not depend on the state (``Q`` never does)."""
    return not ca.depends_on(sde.diffusion, sde.state)


def pick_scheme(sde, scheme: str) -> str:
    """Resolve ``scheme`` ('auto' -> 'heun' for additive noise, else 'platen'), or raise."""
    if not isinstance(scheme, str) or (scheme != "auto" and scheme not in SCHEMES):
        raise ValueError(
            f"scheme must be 'auto' or one of {sorted(SCHEMES)}, got {scheme!r}"
        )
    additive = is_additive(sde)
    if scheme == "auto":
        return "heun" if additive else "platen"
    if SCHEMES[scheme].additive_only and not additive:
        raise ValueError(
            f"scheme {scheme!r} needs additive noise, but the diffusion of {sde.name!r} depends on "
            f"the state; use scheme='platen' (weak order 2) or 'em' (weak order 1)"
        )
    return scheme


def n_draws(scheme: str, m: int) -> int:
    """Standard normal draws per path and step."""
    return m + (m * (m - 1)) // 2 if scheme == "platen" else m


@dataclass(frozen=True)
class StepExpression:
    """``x_next(t, h, x, xi, L0, L1, p)``: symbols and the SX expression of one step.

    ``L0``, ``L1`` are the noise factors ``L(t)``, ``L(t + h)`` (``m x m`` symbols)."""

    t: ca.SX
    h: ca.SX
    x: ca.SX
    xi: ca.SX
    L0: ca.SX
    L1: ca.SX
    x_next: ca.SX


def step_expression(sde, scheme: str) -> StepExpression:
    """The symbolic step of ``scheme`` (``'em'``, ``'heun'``, ``'platen'``) for ``sde``."""
    n, m = sde.n, sde.m
    t, x = sde.time, sde.state
    h = ca.SX.sym("h")
    xi = ca.SX.sym("xi", n_draws(scheme, m))
    L0 = ca.SX.sym("L0", m, m)
    L1 = ca.SX.sym("L1", m, m)
    f, g = sde.drift, sde.diffusion

    def F(tt, y):
        return ca.substitute(f, ca.vertcat(t, x), ca.vertcat(tt, y))

    def B(tt, y, L):
        return ca.mtimes(ca.substitute(g, ca.vertcat(t, x), ca.vertcat(tt, y)), L)

    sh = ca.sqrt(h)
    dW = sh * xi[:m]
    f0 = F(t, x)
    b0 = B(t, x, L0)
    if scheme == "em":
        x_next = x + h * f0 + ca.mtimes(b0, dW)
    elif scheme == "heun":
        noise0 = ca.mtimes(b0, dW)
        xbar = x + h * f0 + noise0
        b1 = B(t + h, x, L1)
        x_next = x + 0.5 * h * (f0 + F(t + h, xbar)) + 0.5 * (noise0 + ca.mtimes(b1, dW))
    elif scheme == "platen":
        x_next = _platen(F, B, t, h, sh, x, xi, dW, f0, b0, L0, L1, m)
    else:  # pragma: no cover - guarded by pick_scheme
        raise ValueError(f"unknown scheme {scheme!r}")
    return StepExpression(t, h, x, xi, L0, L1, x_next)


def _platen(F, B, t, h, sh, x, xi, dW, f0, b0, L0, L1, m):
    # Two-point V_{r,j} / h for the iterated integrals: antisymmetric, diagonal unused.
    V = [[None] * m for _ in range(m)]
    k = m
    for j1 in range(m):
        for j2 in range(j1):
            v = ca.sign(xi[k])
            V[j1][j2] = v
            V[j2][j1] = -v
            k += 1
    ybar = x + h * f0 + ca.mtimes(b0, dW)
    drift = 0.5 * h * (f0 + F(t + h, ybar))
    Up = [B(t, x + b0[:, r] * sh, L0) for r in range(m)]
    Um = [B(t, x - b0[:, r] * sh, L0) for r in range(m)]
    # dW_j / sqrt(h) = xi_j, (dW_j^2 - h) / sqrt(h) = sqrt(h) (xi_j^2 - 1) and
    # (dW_j dW_r + V_rj) / sqrt(h) = sqrt(h) (xi_j xi_r + V_rj / h): no division by sqrt(h).
    first = 0
    second = 0
    for j in range(m):
        bj = b0[:, j]
        Rp = B(t + h, x + h * f0 + bj * sh, L1)[:, j]
        Rm = B(t + h, x + h * f0 - bj * sh, L1)[:, j]
        first = first + (Rp + Rm + 2 * bj) * dW[j]
        second = second + (Rp - Rm) * (xi[j] ** 2 - 1)
        for r in range(m):
            if r == j:
                continue
            first = first + (Up[r][:, j] + Um[r][:, j] - 2 * bj) * xi[j]
            second = second + (Up[r][:, j] - Um[r][:, j]) * (xi[j] * xi[r] + V[r][j])
    return x + drift + 0.25 * first + 0.25 * sh * second
