"""`closure='auto'`: the cheapest closure whose certified estimate meets a tolerance."""

from __future__ import annotations

import math
import time
import warnings
from dataclasses import replace

from ..checks import SOLVE_DEADLINE
from ..closures.base import is_polynomial_model
from ..moments import MomentSystem, make_system
from ..status import ClosureErrorWarning, Status

__all__ = ["auto", "auto_candidates", "AUTO_MIN_SECONDS", "AUTO_MAX_SECONDS"]


def auto_candidates(sde) -> list[str]:
    """The closures ``closure='auto'`` tries on ``sde``, from cheap to expensive: the Gaussian
    closure, then on a polynomial model the cumulant neglects of orders 3, 4 and 6, then the
    Gaussian mixture."""
    out = ["gaussian"]
    if is_polynomial_model(sde):
        out += ["cumulant:3", "cumulant:4", "cumulant:6"]
    return out + ["mixture"]


#: closure='auto' keeps trying closures while it has spent less than what a Monte Carlo meeting
#: the tolerance would cost, within these bounds (seconds).
AUTO_MIN_SECONDS, AUTO_MAX_SECONDS = 10.0, 120.0


def auto(sde, t, *, mean0, cov0, params=None, solver=None, tol: float = 0.05, raise_on_failure: bool = True,
         propagate):
    """``propagate(sde, t, closure='auto', tol=...)``: the cheapest closure whose certified error
    estimate meets ``tol`` (a relative error of the state variances and of every ``Var U``).

    An exact system is solved once.  Otherwise the closures of `auto_candidates` are
    solved in turn, each with the full estimate (refinement and sampled check) at
    ``error_threshold=tol``, and the first whose ``Solution.error.worst_relative_variance`` is
    at most ``tol`` is returned (for a closure whose refinement shares its error,
    ``Closure.certified_by_refinement`` False -- the mixture --, only when the sampled check's
    detection floor is at most ``tol`` too).  Trying stops when the time spent exceeds what a Monte Carlo
    meeting ``tol`` would cost (``N = 8 / tol^2`` paths, the s.e. of a variance at ``z = 2``,
    at the cost per path the sampled checks measured), and at least `AUTO_MIN_SECONDS`, at most
    `AUTO_MAX_SECONDS`; a try after the first is stopped at that limit
    (`casmom.checks.SOLVE_DEADLINE`: the mixture honours it, as its estimate's refinement does).
    When none is certified, the one with the smallest estimate is returned with
    ``status='not_certified'`` and a message naming what was tried and what meeting ``tol``
    would cost.  ``meta['auto']`` records every try: closure, status, estimate, the leg that
    decided it, seconds.

    ``propagate`` is `casmom.propagate` (passed in: this module sits below the driver).
    """
    if not (isinstance(tol, (int, float)) and not isinstance(tol, bool) and 0 < tol < 1):
        raise ValueError(f"closure='auto' needs tol, a relative error in (0, 1) such as 0.01, got {tol!r}")
    if isinstance(sde, MomentSystem):
        raise ValueError("closure='auto' chooses the closure: pass the SDE, not a MomentSystem built with one")
    started = time.perf_counter()
    tried, best = [], None
    kw = dict(mean0=mean0, cov0=cov0, params=params, solver=solver)
    mc_paths = int(math.ceil(8.0 / tol**2))
    per_path = None
    for spec in auto_candidates(sde):
        spent = time.perf_counter() - started
        limit = AUTO_MAX_SECONDS if per_path is None else min(AUTO_MAX_SECONDS, max(AUTO_MIN_SECONDS,
                                                                                     mc_paths * per_path))
        if tried and spent > limit:
            tried.append({"closure": spec, "status": "not tried", "note": f"budget: {spent:.3g} s spent > {limit:.3g} s"})
            continue
        s0 = time.perf_counter()
        # a try after the first stops at the search's limit (a mixture of a large model would
        # otherwise run for many minutes): it is then not certified, with the note "budget"
        token = SOLVE_DEADLINE.set(started + limit) if tried else None
        try:
            system = make_system(sde, spec)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # each try's own warnings: the verdict is auto's
                sol = propagate(system, t, raise_on_failure=False, error_threshold=tol, **kw)
        except ValueError as exc:
            tried.append({"closure": spec, "status": "does not fit", "note": str(exc)[:300],
                          "seconds": time.perf_counter() - s0})
            continue
        finally:
            if token is not None:
                SOLVE_DEADLINE.reset(token)
        err = sol.error
        sampled = (sol.meta.get("error_estimate") or {}).get("sampled") or {}
        per_path = sampled.get("seconds_per_path", per_path)
        worst = err.worst_relative_variance if err is not None else math.inf
        tried.append({"closure": system.closure.spec, "status": str(sol.status), "estimate": worst,
                      "decided_by": err.decided_by if err is not None else None, "seconds": time.perf_counter() - s0})
        ok = sol.success and err is not None and worst <= tol
        if ok and not system.closure.certified_by_refinement and not system.exact:
            floor = sampled.get("detectable")  # could the independent leg have seen an error of tol?
            if not (isinstance(floor, (int, float)) and floor <= tol):
                ok = False
                tried[-1]["note"] = (f"not certified: its refinement shares its error (Closure.certified_by_refinement) "
                                     f"and the sampled check detects only errors above "
                                     f"{'?' if floor is None else f'{floor:.1%}'}")
        if sol.success and err is not None and (best is None or worst < best[1]):
            best = (sol, worst, system.closure.spec)
        if ok or system.exact:
            return replace(sol, meta={**sol.meta, "auto": {"tol": tol, "chosen": system.closure.spec, "tried": tried}})
    if best is None:
        raise ValueError(f"closure='auto' found no closure that solves this problem; tried: {tried}")
    sol, worst, chosen = best
    cost = f"~{mc_paths * per_path:.3g} s" if per_path else "its cost unknown (no sampled check ran)"
    summary = ", ".join(f"{r['closure']} ({r['status']}" + (f", {r['estimate']:.1%}" if "estimate" in r else "") + ")"
                        for r in tried)
    message = (f"closure='auto' certified no method to tol = {tol:g}: tried {summary}; returned "
               f"{chosen} (estimated {worst:.1%}); a Monte Carlo meeting tol needs about "
               f"{mc_paths} paths ({cost}): casmom.monte_carlo(..., samples={mc_paths})")
    warnings.warn(message, ClosureErrorWarning, stacklevel=3)
    return replace(sol, status=Status.NOT_CERTIFIED, message=message,
                   meta={**sol.meta, "auto": {"tol": tol, "chosen": None, "best": chosen, "tried": tried}})
