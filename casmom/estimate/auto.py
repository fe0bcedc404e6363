"""`closure='auto'`: the cheapest closure whose certified estimate meets a tolerance."""

from __future__ import annotations

import math
import time
import warnings
from dataclasses import replace

import numpy as np

from ..checks import SOLVE_DEADLINE
from ..closures.base import is_polynomial_model
from ..moments import MomentSystem, make_system
from ..montecarlo import monte_carlo
from ..solution import ErrorEstimate, InvariantError, InvariantMoments
from ..solver import Cvodes
from ..status import ClosureErrorWarning, Status
from .budget import SAMPLED_SEED

__all__ = ["auto", "auto_candidates", "AUTO_MIN_SECONDS", "AUTO_MAX_SECONDS", "AUTO_TOL_PER_RTOL"]


def auto_candidates(sde) -> list[str]:
    """The closures ``closure='auto'`` tries on ``sde``, from cheap to expensive: the Gaussian
    closure, then on a polynomial model the cumulant neglects of orders 3, 4 and 6, then the
    Gaussian mixture."""
    out = ["gaussian"]
    if is_polynomial_model(sde):
        out += ["cumulant:3", "cumulant:4", "cumulant:6"]
    return out + ["mixture"]


#: closure='auto' keeps trying closures while it has spent less than what a Monte Carlo meeting
#: the tolerance would cost, within these bounds (seconds).  The minimum is what the cumulant
#: ladder needs on the shipped models (cumulant:6 certified at 2.0 s on the paper's case, at
#: tol 0.01); it was 10 s, which bought nothing measured: on every row where no closure was
#: certified (benchmarks/results/auto.json) the mixture was cut at the limit, and the search was
#: 7-9 times slower than the Monte Carlo it then returned.
AUTO_MIN_SECONDS, AUTO_MAX_SECONDS = 3.0, 120.0

#: closure='auto' refuses a tol below this multiple of the solver's rtol.
AUTO_TOL_PER_RTOL = 100.0


def auto(sde, t, *, mean0, cov0, params=None, solver=None, tol: float = 0.05, raise_on_failure: bool = True,
         propagate):
    """``propagate(sde, t, closure='auto', tol=...)``: the cheapest closure whose certified error
    estimate meets ``tol`` (a relative error of the state variances and of every ``Var U``).

    An exact system is solved once.  Otherwise the closures of `auto_candidates` are
    solved in turn, each with the full estimate (refinement and sampled check) at
    ``error_threshold=tol``, and the first whose ``Solution.error.worst_relative_variance`` is
    at most ``tol`` is returned -- when no refinement or exact reference certifies the estimate
    (``meta['error_estimate']['certificate'] == 'sample'``: a refinement that shares the error,
    ``Closure.certified_by_refinement`` False as for the mixture, a heuristic one, none, or one
    the sample contradicts), only when the sampled check's upper confidence bound ``|closure -
    sample| + z s.e.`` relative to the variance is at most ``tol`` at every checkpoint too: the
    lower bound is no certificate.  A ``tol`` below `AUTO_TOL_PER_RTOL` times the solver's rtol is
    refused.  Trying stops when the time spent exceeds what a Monte Carlo meeting ``tol`` would
    cost (``N = 8 / tol^2`` paths, the s.e. of a variance at ``z = 2``,
    at the cost per path the sampled checks measured), and at least `AUTO_MIN_SECONDS`, at most
    `AUTO_MAX_SECONDS`; a try after the first is stopped at that limit
    (`casmom.checks.SOLVE_DEADLINE`: the mixture honours it, as its estimate's refinement does).
    When none is certified and the Monte Carlo meeting ``tol`` costs at most
    `AUTO_MAX_SECONDS` (a diffusion), its moments are returned, labelled
    ``meta['auto']['chosen'] = 'monte_carlo'`` with their standard errors (`_monte_carlo_answer`);
    otherwise the closure with the smallest estimate is returned with
    ``status='not_certified'`` and a message naming what was tried and what meeting ``tol``
    would cost.  ``meta['auto']`` records every try: closure, status, estimate, the leg that
    decided it, seconds.

    ``propagate`` is `casmom.propagate` (passed in: this module sits below the driver).
    """
    if not (isinstance(tol, (int, float)) and not isinstance(tol, bool) and 0 < tol < 1):
        raise ValueError(f"closure='auto' needs tol, a relative error in (0, 1) such as 0.01, got {tol!r}")
    if isinstance(sde, MomentSystem):
        raise ValueError("closure='auto' chooses the closure: pass the SDE, not a MomentSystem built with one")
    rtol = float((solver if solver is not None else Cvodes()).rtol)
    if tol < AUTO_TOL_PER_RTOL * rtol:
        # a refinement's difference at the integrator's own error level certifies nothing
        raise ValueError(f"closure='auto' with tol={tol:g} asks for less than {AUTO_TOL_PER_RTOL:g} times the "
                         f"integrator's rtol = {rtol:g}, where the closures' differences are the integrator's own "
                         f"error: pass tol >= {AUTO_TOL_PER_RTOL * rtol:g}, or solver=casmom.Cvodes(rtol=...) tighter")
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
        if not sol.success and sol.message:  # why it failed (a try cut at the search's limit says "budget")
            tried[-1]["note"] = sol.message[:300]
        ok = sol.success and err is not None and worst <= tol
        info = sol.meta.get("error_estimate") or {}
        if ok and not system.exact and info.get("certificate", "sample") == "sample":
            # no refinement certifies it (one that shares its error, a heuristic one, none, or one the
            # sample contradicts): the sample's upper confidence bound must meet tol
            up = sampled.get("upper")
            if not (isinstance(up, (int, float)) and up <= tol):
                ok = False
                scale = "a heuristic scale" if info.get("estimator") == "heuristic" else "the sample"
                why = ("the sampled check finds more error than its refinement" if info.get("refinement_contradicted")
                       else "its refinement shares its error (Closure.certified_by_refinement)"
                       if not system.closure.certified_by_refinement else f"its estimate is {scale}")
                tried[-1]["note"] = (f"not certified: {why}, and the sampled check bounds its error only by "
                                     f"{'?' if up is None else f'{up:.1%}'} (|closure - sample| + z s.e., "
                                     f"{sampled.get('upper_where', '')})")
        if sol.success and err is not None and (best is None or worst < best[1]):
            best = (sol, worst, system.closure.spec)
        if ok or system.exact:
            return replace(sol, meta={**sol.meta, "auto": {"tol": tol, "chosen": system.closure.spec, "tried": tried}})
    if best is None:
        raise ValueError(f"closure='auto' found no closure that solves this problem; tried: {tried}")
    sol, worst, chosen = best
    if per_path is not None and not sde.jumps and mc_paths * per_path <= AUTO_MAX_SECONDS:
        # no closure certified, and the Monte Carlo meeting tol is affordable: that is the answer
        return _monte_carlo_answer(sde, t, kw, mc_paths, tol, sol, tried)
    cost = f"~{mc_paths * per_path:.3g} s" if per_path else "its cost unknown (no sampled check ran)"
    summary = ", ".join(f"{r['closure']} ({r['status']}" + (f", {r['estimate']:.1%}" if "estimate" in r else "") + ")"
                        for r in tried)
    message = (f"closure='auto' certified no method to tol = {tol:g}: tried {summary}; returned "
               f"{chosen} (estimated {worst:.1%}); a Monte Carlo meeting tol needs about "
               f"{mc_paths} paths ({cost}): casmom.monte_carlo(..., samples={mc_paths})")
    warnings.warn(message, ClosureErrorWarning, stacklevel=3)
    return replace(sol, status=Status.NOT_CERTIFIED, message=message,
                   meta={**sol.meta, "auto": {"tol": tol, "chosen": None, "best": chosen, "tried": tried}})


#: The confidence multiple of the Monte Carlo answer's standard errors in its error estimate.
AUTO_MC_Z = 2.0


def _monte_carlo_answer(sde, t, kw, paths: int, tol: float, template, tried):
    """``closure='auto'``'s answer when no closure is certified and a Monte Carlo of ``paths =
    8/tol^2`` paths (the s.e. of a variance, ``sqrt(2/N)``, times ``AUTO_MC_Z`` within ``tol``)
    costs at most `AUTO_MAX_SECONDS`: that run sizes a second one (1.2 times the paths its worst
    relative s.e. says ``tol`` needs, when affordable; heavy tails and the troughs of an
    oscillating variance need more than ``8/tol^2``), and the second a third if it still misses
    ``tol``; the last one's moments are returned, labelled ``meta['auto']['chosen'] =
    'monte_carlo'``, with ``AUTO_MC_Z`` standard errors as the error estimate (``estimator
    'sampled'``) and the standard errors themselves in ``meta['monte_carlo']`` and each
    invariant's ``extra``.  ``status='success'`` when that estimate is within ``tol``, else
    ``'not_certified'`` (heavy tails make a variance's s.e. larger than ``sqrt(2/N)``)."""
    started = time.perf_counter()
    names = template.state_names
    # the first run sizes the next: its worst s.e. sets the paths tol needs; a third when the
    # second's worst (a maximum over every output, noisy itself) still misses tol by a little
    # (the rigid body at J = (5, 12, 30), tol 0.05: 19,893 paths gave 5.09 %)
    for _ in range(3):
        run_started = time.perf_counter()
        mc = monte_carlo(sde, t, mean0=kw["mean0"], cov0=kw["cov0"], params=kw["params"], samples=paths,
                         seed=SAMPLED_SEED, progress=False)
        worst = _worst_relative_se(mc, names, t)[0]
        need = int(math.ceil(paths * (worst / tol) ** 2 * 1.2))
        per_path = (time.perf_counter() - run_started) / paths
        if worst <= tol or need * per_path > AUTO_MAX_SECONDS:
            break
        paths = need
    seconds = time.perf_counter() - started
    inv = {u: InvariantMoments(s.mean, s.var, s.second_moment, {"mean_se": s.mean_se, "var_se": s.var_se})
           for u, s in mc.invariants.items()}
    worst, where = _worst_relative_se(mc, names, t)
    err = ErrorEstimate(
        AUTO_MC_Z * mc.mean_se, AUTO_MC_Z * mc.cov_se,
        {u: InvariantError(AUTO_MC_Z * s.mean_se, AUTO_MC_Z * s.var_se) for u, s in mc.invariants.items()},
        "sampled", None, float(t[-1]), worst, "sampled",
        {"method": "monte_carlo", "role": "answer", "paths": int(mc.samples), "seed": SAMPLED_SEED, "z": AUTO_MC_Z,
         "worst_relative_variance": worst, "where": where, "detectable": worst},
    )
    certified = worst <= tol
    tried.append({"closure": "monte_carlo", "status": "success" if certified else "not_certified", "estimate": worst,
                  "decided_by": "sampled", "seconds": seconds, "paths": int(mc.samples)})
    message = (f"closure='auto' certified no closure to tol = {tol:g} and returned the Monte Carlo moments of "
               f"{mc.samples} paths (seed {SAMPLED_SEED}, {seconds:.3g} s): {AUTO_MC_Z:g} standard errors are at most "
               f"{worst:.2%} of a variance ({where})" + ("" if certified else ", above tol: more paths needed"))
    if not certified:
        warnings.warn(message, ClosureErrorWarning, stacklevel=3)
    meta = {**template.meta, "closure": {"name": "monte_carlo"},
            "monte_carlo": {"samples": int(mc.samples), "seed": SAMPLED_SEED, "dt": mc.meta.get("dt"),
                            "scheme": mc.meta.get("scheme"), "mean_se": mc.mean_se.tolist(),
                            "cov_se": mc.cov_se.tolist()},
            "auto": {"tol": tol, "chosen": "monte_carlo", "tried": tried}}
    meta.pop("equations", None)  # the closure's exactness report does not describe a sample
    return replace(template, t=np.asarray(t, float), mean=mc.mean, cov=mc.cov, invariants=inv, components=None,
                   error=err, status=Status.SUCCESS if certified else Status.NOT_CERTIFIED, message=message,
                   meta=meta)


def _worst_relative_se(mc, names, t) -> tuple[float, str]:
    """``AUTO_MC_Z`` standard errors of the sample's variances relative to them, the worst over
    the states' and the invariants' variances and the times after the first, and where."""
    series = {f"Var {nm}": (mc.cov[:, i, i], mc.cov_se[:, i, i]) for i, nm in enumerate(names)}
    series.update({f"Var {u}": (s.var, s.var_se) for u, s in mc.invariants.items()})
    worst, where = 0.0, ""
    for label, (v, se) in series.items():
        rel = AUTO_MC_Z * se[1:] / np.maximum(np.abs(v[1:]), 1e-300)
        if rel.size and float(np.nanmax(rel)) > worst:
            k = int(np.nanargmax(rel)) + 1
            worst, where = float(rel[k - 1]), f"{label} at t = {t[k]:g}"
    return worst, where
