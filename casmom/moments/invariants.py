r"""Invariants of the noise-free system: is $U_x^\top f = 0$ for every state and parameter?

$U$ is an invariant of $\dot x = f$ when $U_x^\top f = 0$ identically -- in $t$, $x$
*and the parameters*: a moment system drops the term from $LU$ once, at build time, and
is then solved at whatever parameter values a user passes (`propagate(..., params=...)`,
every point of a sweep). An identity that holds only at the default values (a damping
$c = 0$) must not drop it. The check, in order:

1. **symbolic**: CasADi simplifies $U_x^\top f$ to a structural zero, or the polynomial
   expansion in $x$ ([`expand`][casmom.algebra.hierarchy.expand], parameters as symbols)
   has no non-zero coefficient -- a proof;
2. **identity test**: $U_x^\top f$ at random $(t, x, p)$ with every parameter moved around
   *and off* its default $d$: $p = d\,u + s\,v$, $u \sim \mathcal{U}(0.5, 1.5)$,
   $v \sim \mathcal{U}(-\frac14, \frac14)$, $s = |d|$ (1 where $d = 0$); absolute values for
   declared non-negative parameters. For an expression polynomial (or rational, analytic)
   in $x$ and $p$, a non-zero one vanishes at such random points with probability zero
   (Schwartz-Zippel), so a pass is a proof with probability one; for other models a strong
   check, not a proof.

A failure keeps the term, which is always right (only the closure then sees one more
integrand); a pass drops it, right for every parameter value.
"""

from __future__ import annotations

import warnings
from collections.abc import Mapping
from dataclasses import dataclass

import casadi as ca
import numpy as np

from ..algebra.hierarchy import expand
from ..generator import drift_part
from ..sde import SDE

__all__ = ["InvarianceReport", "NotInvariantWarning", "check_invariance"]


class NotInvariantWarning(UserWarning):
    r"""A declared invariant $U$ has $U_x^\top f \ne 0$; its moments are still propagated."""


@dataclass(frozen=True)
class InvarianceReport:
    r"""The outcome of [`check_invariance`][casmom.moments.invariants.check_invariance].

    Parameters
    ----------
    name : str
        The invariant.
    invariant : bool
        $U_x^\top f = 0$ for every state and parameter value (see the module docstring).
    max_relative_residual : float
        The largest $|U_x^\top f| / (|U_x|\,|f|)$ of the identity test (0 for a symbolic
        proof).
    points : int
        The points the identity test used (0 for a symbolic proof).
    basis : str
        How it was decided: `"symbolic: ..."` or `"identity test ..."`.
    """

    name: str
    invariant: bool
    max_relative_residual: float
    points: int
    basis: str = ""


def _sample_params(sde: SDE, rng: np.random.Generator, values: Mapping[str, np.ndarray] | None) -> np.ndarray:
    """Parameters around and off their nominal values (`values`, else defaults, else 1):
    `d u + s v` with `u ~ U(0.5, 1.5)`, `v ~ U(-1/4, 1/4)`, `s = |d|` (1 where `d =
    0`), so an identity that holds only at one value (equal inertias, a zero damping) fails."""
    parts = []
    for p in sde.params:
        if values is not None and p.name in values:
            base = np.asarray(values[p.name], dtype=float)
        elif p.default is not None:
            base = p.default
        else:
            base = np.ones(p.shape)
        base = np.broadcast_to(np.asarray(base, dtype=float), p.shape)
        scale = np.where(base != 0, np.abs(base), 1.0)
        value = base * rng.uniform(0.5, 1.5, size=base.shape) + scale * rng.uniform(-0.25, 0.25, size=base.shape)
        if p.positive or p.nonnegative:
            value = np.abs(value)
        parts.append(p.flat(value))
    return np.concatenate(parts) if parts else np.zeros(0)


def _symbolic_zero(transport: ca.SX, x: ca.SX) -> str | None:
    """How `transport` was shown to be zero for all `(t, x, p)`, or None."""
    flat = ca.vec(ca.simplify(transport))
    if all(flat[i].is_zero() for i in range(flat.numel())):
        return "symbolic: U_x^T f simplifies to a structural zero"
    polys = expand(flat, x)
    if all(p is not None and not p for p in polys):
        return "symbolic: U_x^T f expanded in x has no non-zero coefficient (parameters as symbols)"
    return None


def check_invariance(
    sde: SDE,
    name: str,
    u: ca.SX,
    *,
    points: int = 32,
    seed: int = 0,
    rtol: float = 1e-9,
    values: Mapping[str, np.ndarray] | None = None,
    warn: bool = True,
) -> InvarianceReport:
    r"""Is $U_x^\top f = 0$ for every $(t, x, p)$? Symbolically where CasADi can show it,
    else at random $(t, x, p)$ with the parameters moved around and off their nominal values
    (see the module docstring); warn if not.

    Parameters
    ----------
    sde : SDE
        The model; $f$ is its drift.
    name : str
        The invariant's name, for the report and the warning.
    u : casadi.SX
        The scalar $U(x, p)$.
    points : int
        Random points of the identity test.
    seed : int
        Seed of those points.
    rtol : float
        The largest relative residual $|U_x^\top f| / (|U_x|\,|f|)$ that passes (scale-free).
    values : mapping, optional
        Nominal parameter values to move around (default: the SDE's defaults, else 1).
    warn : bool
        Issue a [`NotInvariantWarning`][casmom.moments.invariants.NotInvariantWarning] on failure.

    Returns
    -------
    InvarianceReport

    Notes
    -----
    Points where the model is not finite (e.g. $r = 0$) are skipped; fewer than
    `points // 4` usable points is a failure.

    Examples
    --------
    >>> from casmom.models import rigid_body
    >>> sde = rigid_body()
    >>> check_invariance(sde, "K", sde.invariants["K"]).invariant
    True
    """
    transport = drift_part(u, sde)
    proof = _symbolic_zero(transport, sde.state)
    if proof is not None:
        return InvarianceReport(name, True, 0.0, 0, proof)
    grad = ca.gradient(u, sde.state)
    fun = ca.Function(
        "inv", [sde.time, sde.state, sde.param_vector], [transport, ca.norm_2(grad) * ca.norm_2(sde.drift)]
    )
    rng = np.random.default_rng(seed)
    worst = 0.0
    used = 0
    for _ in range(points):
        t = rng.uniform(0.0, 1.0)
        x = rng.normal(size=sde.n)
        p = _sample_params(sde, rng, values)
        res, scale = (float(v) for v in fun(t, x, p))
        if not (np.isfinite(res) and np.isfinite(scale)):
            continue
        used += 1
        worst = max(worst, abs(res) / max(scale, np.finfo(float).tiny))
    ok = used >= max(1, points // 4) and worst <= rtol
    basis = (
        f"identity test: U_x^T f = 0 at {used} random (t, x, p), parameters around and off their defaults"
        if ok
        else f"identity test failed: U_x^T f reaches {worst:.3g} relative to |U_x||f| ({used} usable points)"
    )
    if not ok and warn:
        warnings.warn(
            f"{name!r} is not an invariant of the noise-free {sde.name!r} for every state and parameter "
            f"value: U_x^T f reaches {worst:.3g} relative to |U_x||f| at random points ({used} usable); "
            f"its moments are still propagated, with the U_x^T f term kept in d/dt E[{name}]",
            NotInvariantWarning,
            stacklevel=4,
        )
    return InvarianceReport(name, ok, worst, used, basis)
