"""Invariants of the noise-free system: the numerical invariance check.

``U`` is an invariant of ``dx/dt = f`` when ``U_x^T f == 0`` identically.  We test the
identity at random points; for a polynomial ``U_x^T f`` a non-zero polynomial
vanishes at random points with probability zero (Schwartz-Zippel), so a pass is
a proof with probability one.  For non-polynomial models it is a strong check,
not a proof.
"""

from __future__ import annotations

import warnings
from collections.abc import Mapping
from dataclasses import dataclass

import casadi as ca
import numpy as np

from .generator import drift_part
from .sde import SDE

__all__ = ["InvarianceReport", "NotInvariantWarning", "check_invariance"]


class NotInvariantWarning(UserWarning):
    """A declared invariant ``U`` has ``U_x^T f != 0``; its moments are still propagated."""


@dataclass(frozen=True)
class InvarianceReport:
    name: str
    invariant: bool
    max_relative_residual: float
    points: int


def _sample_params(sde: SDE, rng: np.random.Generator, values: Mapping[str, np.ndarray] | None) -> np.ndarray:
    parts = []
    for p in sde.params:
        if values is not None and p.name in values:
            base = np.asarray(values[p.name], dtype=float)
        elif p.default is not None:
            base = p.default
        else:
            base = np.ones(p.shape)
        # Perturb the nominal values so an identity that holds only at one
        # parameter value (e.g. equal inertias) is not mistaken for invariance.
        parts.append(p.flat(base * rng.uniform(0.5, 1.5, size=np.shape(base))))
    return np.concatenate(parts) if parts else np.zeros(0)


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
    """Test ``U_x^T f == 0`` at ``points`` random ``(t, x, p)``; warn if it fails.

    The residual is measured relative to ``|U_x| |f|`` at each point, so the test is
    scale-free.  Points where the model is not finite (e.g. ``r = 0``) are skipped.
    """
    grad = ca.gradient(u, sde.state)
    fun = ca.Function(
        "inv", [sde.time, sde.state, sde.param_vector], [drift_part(u, sde), ca.norm_2(grad) * ca.norm_2(sde.drift)]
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
    ok = used > 0 and worst <= rtol
    if not ok and warn:
        warnings.warn(
            f"{name!r} is not an invariant of the noise-free {sde.name!r}: U_x^T f reaches "
            f"{worst:.3g} relative to |U_x||f| at random points; its moments are still "
            f"propagated, with the U_x^T f term kept in d/dt E[{name}]",
            NotInvariantWarning,
            stacklevel=3,
        )
    return InvarianceReport(name, ok, worst, used)
