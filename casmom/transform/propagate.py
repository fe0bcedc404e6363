"""Propagate a Gaussian initial state in coordinates ``y = phi(x)`` and map the moments back to ``x``."""

from __future__ import annotations

import time
import warnings
from collections.abc import Mapping
from dataclasses import replace

import numpy as np

from ..checks import Inputs
from ..closures import Closure, resolve_closure
from ..closures.sigma_points import Rule
from ..estimate import (
    ESTIMATE_BUDGET_FACTOR,
    ESTIMATE_BUDGET_FLOOR,
    MODES,
    Budget,
    combine,
    compare,
    estimator_of,
    refined_system,
    sampled_check,
)
from ..mixture import GaussianMixture
from ..moments import MomentSystem
from ..propagate import propagate as propagate_moments
from ..solution import InvariantMoments, MixtureComponents, Run, Solution
from ..solver import Cvodes
from ..status import ClosureErrorWarning, IntegrationError, Status
from .backmap import DEFAULT_BACK_RULE
from .ito import Transformed

__all__ = ["propagate"]



def propagate(
    transformed: Transformed,
    t,
    *,
    mean0,
    cov0,
    params: Mapping[str, object] | None = None,
    closure: Closure | str | None = None,
    back_rule: Rule = DEFAULT_BACK_RULE,
    invariants: bool = False,
    solver: Cvodes | None = None,
    raise_on_failure: bool = True,
    error_estimate: bool | str = True,
    error_threshold: float = 0.05,
) -> Solution:
    """Propagate ``X(t[0]) ~ N(mean0, cov0)`` in the coordinates ``y`` and map the moments back.

    1. ``Y0 = phi(X0)``: its mean and covariance by ``back_rule`` (after the round-trip
       check ``phi^-1(phi(x)) = x``, a ValueError otherwise).
    2. The moment ODE of ``y`` under ``closure`` (default: the coordinates' recommended
       ``coords.closure``; `Transformed.system`), integrated by [`propagate`][casmom.propagate]
       with ``solver`` (any closure, the mixture included).
    3. ``E[x]``, ``Cov x`` at every output time by ``back_rule``: every component of the
       solution in ``y`` (one Gaussian ``N(mean_y, cov_y)`` for a single closure) mapped back,
       then combined by the laws of total expectation and covariance (`BackMap.mixture`'s
       formulas).

    Returns a [`Solution`][casmom.Solution] in ``x`` (``state_names`` of the original SDE).
    ``invariants[U]``: with ``invariants=False`` (default) the back-mapped ``E[U(X)]``,
    ``Var U(X)`` (``second_moment = var + mean^2``); with ``invariants=True`` the moments the
    ODE in ``y`` propagates (``d/dt E[U] = E[L_y U]``), the back-mapped values then in
    ``invariants[U].extra['backmap_mean']`` / ``['backmap_var']``.  ``meta['coordinates']``
    names the coordinates and the rules, and holds the moments of ``y`` (``mean``, ``cov``;
    a mixture's components in ``y`` under ``'components'``; the solution's ``components``
    are then each component's back-mapped moments in ``x``).  ``status`` and ``message`` are
    those of the solve in ``y``; a CVODES failure raises [`IntegrationError`][casmom.IntegrationError]
    holding the partial solution mapped back to ``x`` (or, with ``raise_on_failure=False``,
    returns it).
    """
    if not isinstance(transformed, Transformed):
        raise TypeError(
            f"casmom.transform.propagate needs a Transformed (from casmom.transform.transform(sde, coords)), "
            f"got {type(transformed).__name__}"
        )
    if not isinstance(back_rule, Rule):
        raise TypeError(
            f"back_rule must be a cubature rule such as GaussHermite(5) or FifthDegree(), got {back_rule!r}"
        )
    if isinstance(mean0, GaussianMixture):
        raise TypeError(
            "casmom.transform.propagate takes a Gaussian initial state in x (mean0, cov0): its image in y is "
            "computed by the back rule; for a mixture in x, propagate each component and combine them, or "
            "pass the mixture's moments (GaussianMixture.moments())"
        )
    if error_estimate is not False and error_estimate is not True and error_estimate not in MODES:
        raise TypeError(f"error_estimate must be True, False, 'refinement' or 'sampled', got {error_estimate!r}")
    my0, Sy0 = transformed.initial(mean0, cov0, params, back_rule)
    closure = resolve_closure(transformed.coords.closure if closure is None else closure)
    system = transformed.system(closure, invariants=invariants)
    bm = transformed.backmap(back_rule)
    started = time.perf_counter()
    try:
        # the estimate is made in x, below: the solve in y carries none
        sol_y = propagate_moments(system, t, mean0=my0, cov0=Sy0, params=params, solver=solver,
                                  raise_on_failure=raise_on_failure, error_estimate=False)
    except IntegrationError as exc:  # the partial solution, mapped back too
        raise IntegrationError(str(exc), _in_x(transformed, system, bm, exc.solution, mean0, params,
                                               invariants, back_rule)) from None
    sol = _in_x(transformed, system, bm, sol_y, mean0, params, invariants, back_rule)
    seconds = time.perf_counter() - started
    if not error_estimate or not sol.success:
        note = "not estimated: the solve itself failed" if error_estimate else "error_estimate=False"
        return replace(sol, meta={**sol.meta, "error_estimate": {"estimator": "none", "note": note}})
    mode = "both" if error_estimate is True else error_estimate
    err, info = _estimate_in_x(transformed, system, bm, sol, my0, Sy0, mean0, cov0, params, solver, invariants,
                               back_rule, error_threshold, seconds, mode)
    if info.get("warning"):
        warnings.warn(info["warning"], ClosureErrorWarning, stacklevel=2)
    return replace(sol, error=err, meta={**sol.meta, "error_estimate": info})


class _InX:
    """The view of a moment system in ``y`` that the estimate needs, in ``x``: the original SDE,
    its state and invariant names, the closure; no equation is exact in ``x`` (the back-map is a
    cubature rule)."""

    def __init__(self, transformed: Transformed, system: MomentSystem):
        self.sde, self.closure = transformed.original, system.closure
        self.n, self.state_names = transformed.original.n, transformed.original.state_names
        self.invariant_names, self.equations, self.exact = system.invariant_names, (), False
        self.cache = system.cache


def _estimate_in_x(transformed, system, bm, sol, my0, Sy0, mean0, cov0, params, solver, invariants, back_rule,
                   threshold, seconds, mode):
    """The certified estimate of the solution ``sol`` in ``x`` (see `propagate`)."""
    view = _InX(transformed, system)
    run = Run(sol.t, sol.mean, sol.cov, dict(sol.invariants), sol.status)
    info = {"threshold": float(threshold), "coordinates": transformed.coords.name}
    if system.exact:
        info["note"] = "exact in y; the estimate in x is the sampled check's (the back-map is a cubature rule)"
    budget = Budget(max(ESTIMATE_BUDGET_FACTOR * seconds, ESTIMATE_BUDGET_FLOOR))
    info["budget_seconds"] = budget.seconds
    ref = None
    refined = None if system.exact else refined_system(system)
    if isinstance(refined, MomentSystem):
        started = time.perf_counter()
        try:
            r_y = propagate_moments(refined, sol.t, mean0=my0, cov0=Sy0, params=params, solver=solver,
                                    raise_on_failure=False, error_estimate=False)
            r_x = _in_x(transformed, refined, bm, r_y, mean0, params, invariants, back_rule)
            r = Run(r_x.t, r_x.mean, r_x.cov, dict(r_x.invariants), r_x.status, r_x.message)
            ref, more = compare(view, run, refined, r, threshold)
            more["estimator"] = estimator_of(system)
            ref = replace(ref, estimator=more["estimator"])
            info.update(more)
        except ValueError as exc:
            info.update(estimator="none", note=f"the refinement in {transformed.coords.name!r} could not start: {exc}")
        budget.charge(started)
    elif isinstance(refined, str):
        info.update(estimator="none", refinement=None, note=refined)
    sample = None
    if mode in ("both", "sampled"):
        sde = transformed.original
        values = sde.resolve_params(params)
        inputs = Inputs(sol.t, *sde.initial_state(mean0, cov0), None, values, sde.flat_params(values))
        sample, info["sampled"] = sampled_check(view, run, inputs, budget, force=mode == "sampled")
    info["seconds"] = budget.spent
    return combine(view, run, ref, sample, info, threshold)


def _components(sol: Solution) -> MixtureComponents:
    """The components of a solution in ``y``: a mixture's own, or the one Gaussian of any other."""
    if sol.components is not None:
        return sol.components
    return MixtureComponents(weight=np.ones(1), mean=sol.mean[None], cov=sol.cov[None], born=np.array([sol.t[0]]),
                             parent=np.array([-1]), split_times=np.empty(0))


def _in_x(transformed: Transformed, system, bm, sol_y: Solution, mean0, params, invariants: bool,
          back_rule: Rule) -> Solution:
    """The solution ``sol_y`` of the moments of ``y`` as a solution in ``x``: every live
    component ``N(m_c, S_c)`` at every output time mapped back by the rule (one batched
    evaluation), then combined by the laws of total expectation and covariance."""
    comp = _components(sol_y)
    alive = comp.alive  # (k, nt)
    kk, tt = np.nonzero(alive)
    n = transformed.original.n
    mx, cx, inv = bm.moments(comp.mean[kk, tt], comp.cov[kk, tt], params, clip=sol_y.status != Status.SUCCESS)
    nt = len(sol_y.t)
    w = np.where(alive, comp.weight[:, None], 0.0)  # (k, nt); each column sums to 1
    wk = w[kk, tt]
    mean = np.zeros((nt, n))
    np.add.at(mean, tt, wk[:, None] * mx)
    d = mx - mean[tt]
    cov = np.zeros((nt, n, n))
    np.add.at(cov, tt, wk[:, None, None] * (cx + d[:, :, None] * d[:, None, :]))
    back = {}
    for u, (e, v) in inv.items():
        eu = np.zeros(nt)
        np.add.at(eu, tt, wk * e)
        vu = np.zeros(nt)
        np.add.at(vu, tt, wk * (v + (e - eu[tt]) ** 2))
        back[u] = (eu, vu)
    if invariants:
        inv_out = {}
        for nm, im in sol_y.invariants.items():
            extra = dict(im.extra)
            extra["backmap_mean"], extra["backmap_var"] = back[nm]
            inv_out[nm] = InvariantMoments(im.mean, im.var, im.second_moment, extra)
        how = "propagated in y by the closure (d/dt E[U] = E[L_y U]); back-mapped values in extra"
    else:
        inv_out = {nm: InvariantMoments(e, v, v + e**2) for nm, (e, v) in back.items()}
        how = "back-mapped from each component N(mean_y, cov_y) by the back rule, then combined"
    meta = _meta_in_x(transformed, system, bm, sol_y, mean0, back_rule, how)
    comps_x = None
    if sol_y.components is not None:
        cmean = np.full(comp.mean.shape[:2] + (n,), np.nan)
        ccov = np.full(comp.cov.shape[:2] + (n, n), np.nan)
        cmean[kk, tt], ccov[kk, tt] = mx, cx
        comps_x = MixtureComponents(weight=comp.weight, mean=cmean, cov=ccov, born=comp.born, parent=comp.parent,
                                    split_times=comp.split_times, live=comp.live)
        meta["coordinates"]["components"] = comp.to_dict()
    return Solution(sol_y.t, mean, cov, inv_out, transformed.original.state_names, sol_y.status,
                    sol_y.message, meta, components=comps_x)


def _meta_in_x(transformed: Transformed, system, bm, sol_y: Solution, mean0, back_rule: Rule, invariants: str) -> dict:
    """The metadata of a solution mapped back to ``x``: the solve's own, with the model, the
    initial mean, and what the coordinates, the closure in them and the rules were."""
    meta = dict(sol_y.meta)
    meta["model"] = transformed.original.name
    meta["mean0"] = np.asarray(mean0, float).tolist()
    meta["coordinates"] = {
        **transformed.coords.describe(),
        "propagated_model": transformed.sde.name,
        "closure_in_coordinates": system.closure.describe(),
        "back_rule": bm.describe(),
        "initial_rule": back_rule.label(transformed.original.n),
        "invariants": invariants,
        "mean": sol_y.mean,
        "cov": sol_y.cov,
    }
    return meta
