r"""Closed moment systems: the packed moment state, its right-hand side, initial and output maps.

[`MomentSystem`][casmom.moments.MomentSystem] tracks $(\mu, \Sigma, \mathbb{E}[U], \operatorname{Var} U)$
(the equations are in `casmom.moments.system`, below);
[`CumulantSystem`][casmom.moments.CumulantSystem] tracks every central moment up to order
$K$. [`make_system`][casmom.moments.make_system] picks the one a closure needs.
"""

from __future__ import annotations

import math
import os

from ..checks import BuildBudgetError, check_build_time
from ..checks import build_budget as resolve_build_budget
from ..closures import Closure, resolve_closure
from ..closures.cumulant import CumulantClosure
from ..sde import SDE
from .common import Equation as Equation
from .common import triu_indices as triu_indices
from .cost import cumulant_build_cost, largest_order_within
from .cumulant import CumulantSystem as CumulantSystem
from .system import DerivedInputs as DerivedInputs
from .system import MomentSystem as MomentSystem

__all__ = ["MomentSystem", "CumulantSystem", "Equation", "DerivedInputs", "make_system", "check_build_budget",
           "check_cumulant_precision", "MAX_CUMULANT_ORDER",
           "triu_indices"]


def make_system(sde: SDE, closure: Closure | str = "gaussian", *, build_budget: float | None = None) -> MomentSystem:
    r"""Build the moment system of `sde` under `closure`.

    Parameters
    ----------
    sde : SDE
        The Itô SDE.
    closure : Closure or str
        An object or a name such as `'gaussian'`, `'linearized'`, `'cumulant:4'`.
    build_budget : float, optional
        Seconds the build of a cumulant system may be estimated to take
        ([`cumulant_build_cost`][casmom.moments.cost.cumulant_build_cost], counted from the
        drift and diffusion before building: the equations of the
        $\binom{n + K}{n} - 1$ tracked moments and the cumulant recursion above $K$). Default:
        the environment variable `CASMOM_BUILD_BUDGET` (seconds, `inf` for no limit), else
        60 s (`casmom.checks.DEFAULT_BUILD_BUDGET`).

    Returns
    -------
    MomentSystem
        A [`CumulantSystem`][casmom.moments.CumulantSystem] (every central moment up to $K$)
        for a cumulant closure of order $K$; for every other closure the standard
        $(\mu, \Sigma, \mathbb{E}[U], \operatorname{Var} U)$ system.

    Raises
    ------
    BuildBudgetError
        (a `ValueError`) Before building, when the estimate exceeds the budget: the message
        gives the estimate, the moment count and the largest order that fits
        (`cumulant:40` of the rigid body: 12,340 moments).
    """
    closure = resolve_closure(closure)
    check_build_budget(sde, closure, build_budget)
    if isinstance(closure, CumulantClosure):
        return CumulantSystem(sde, closure)
    return MomentSystem(sde, closure)


#: The highest cumulant order whose moment equations double precision resolves: on the linear
#: Ornstein-Uhlenbeck process, where every order is exact in theory, cumulant:20, 24, 26 solve to
#: 8e-11, 8e-10, 6e-9 of the exact variance and cumulant:28 ends in a CVODES failure after a
#: minute (the raw moments of order K span K decades and their cancellations lose the rest).
MAX_CUMULANT_ORDER = 24


def check_cumulant_precision(order: int) -> None:
    """Refuse ``cumulant:K`` above `MAX_CUMULANT_ORDER` (or the environment variable
    ``CASMOM_MAX_CUMULANT_ORDER``) before any work, as a `BuildBudgetError`."""
    text = os.environ.get("CASMOM_MAX_CUMULANT_ORDER", "").strip()
    try:
        limit = int(text) if text else MAX_CUMULANT_ORDER
    except ValueError:
        raise ValueError(f"the environment variable CASMOM_MAX_CUMULANT_ORDER={text!r} must be an integer") from None
    if order > limit:
        raise BuildBudgetError(
            f"closure 'cumulant:{order}': orders above {limit} lose their digits in double precision (on the "
            f"linear Ornstein-Uhlenbeck process, exact at every order, cumulant:26 is off by 6e-9 and cumulant:28 "
            f"fails after a minute of CVODES steps); use cumulant:{limit} or lower, or set "
            f"CASMOM_MAX_CUMULANT_ORDER to try anyway"
        )


def check_build_budget(sde: SDE, closure: Closure | str, build_budget: float | None = None) -> None:
    """The build-time guard of [`make_system`][casmom.moments.make_system], on its own: what
    the command line checks before any other work.

    Parameters
    ----------
    sde : SDE
        The model.
    closure : Closure or str
        The closure; only a cumulant closure's build is estimated (the others' builds grow
        with the state dimension only, and take seconds at n = 32).
    build_budget : float, optional
        Seconds; default `CASMOM_BUILD_BUDGET`, else 60 s (see `make_system`).

    Raises
    ------
    BuildBudgetError
        When the estimated build time exceeds the budget, with the estimate and the largest
        order that fits.
    """
    closure = resolve_closure(closure)
    if not isinstance(closure, CumulantClosure):
        return
    _check_build_cost(sde, closure.order, build_budget)
    check_cumulant_precision(closure.order)


def _check_build_cost(sde: SDE, order: int, build_budget: float | None) -> None:
    budget = resolve_build_budget(build_budget)
    if budget == math.inf:
        return
    cost = cumulant_build_cost(sde, order)
    if cost is None or cost.seconds <= budget:
        return
    fit = largest_order_within(sde, budget, upto=order)
    fix = (f"use cumulant:{fit} or lower (estimated {cumulant_build_cost(sde, fit).seconds:.3g} s)" if fit is not None
           else "no cumulant order fits: use 'gaussian' or 'linearized'")
    check_build_time(cost.seconds, budget, fix=fix,
                     who=f"closure 'cumulant:{order}' on {sde.name!r} ({sde.n} states) tracks {cost.moments:,} moments")
