"""The independent leg of the estimate: a seeded Monte Carlo of the SDE (or, for a jump process,
its master equation on a box or its SSA) compared with the closure at the checkpoint times by
lower confidence bounds (the package docstring)."""

from __future__ import annotations

import time
import warnings
from statistics import NormalDist

import numpy as np

from ..checks import SOLVE_DEADLINE, MemoryBudgetError
from ..moments import MomentSystem
from ..montecarlo import automatic_steps, monte_carlo
from ..montecarlo.lower import lower
from ..reactions.fsp import fsp
from ..reactions.ssa import JumpProcess, ssa
from ..solution import InvariantError, Run
from .budget import (
    ESTIMATE_BUDGET_FLOOR,
    JUMP_FSP_MEMORY,
    SAMPLED_ALPHA,
    SAMPLED_CHECKPOINTS,
    SAMPLED_PATH_STEPS,
    SAMPLED_PATHS,
    SAMPLED_SEED,
    SAMPLED_SOLE_PATHS,
    SAMPLED_SOLE_SCALE,
    SAMPLED_SSA_EVENTS,
    SAMPLED_SSA_PATHS,
)
from .refinement import worst_relative_variance

__all__ = ["sampled_check"]


def sampled_check(system: MomentSystem, run: Run, inputs, budget, *, force: bool = False):
    """The sampled leg: ``(sample | None, meta)``.

    A seeded `casmom.monte_carlo` of ``system.sde`` from the solve's initial state and parameters
    on the grid ``run`` reached (its default step rule, weak order 2), of
    ``SAMPLED_PATH_STEPS / steps`` paths (``steps`` the steps of one path) within
    `SAMPLED_PATHS`: the size is fixed by the model and the grid, never by the machine's
    speed, so the estimate is reproducible.  When fewer than the minimum would fit, or a
    minimum-size pilot shows that the sample would not fit what is left of ``budget`` (a
    pathologically slow model), it is skipped unless ``force``.  At up to
    `SAMPLED_CHECKPOINTS` output times every mean, covariance entry and invariant moment of the
    closure is compared with the sample's: the lower confidence bound
    ``max(|closure - sample| - z s.e., 0)``, ``z`` the Bonferroni quantile of `SAMPLED_ALPHA`
    over all the comparisons, zero for a moment the system propagates exactly.  ``sample`` holds
    the bounds (``mean (nt, n)``, ``cov (nt, n, n)``, ``invariants {U: (mean, var)}``, NaN off the
    checkpoints), the worst relative variance bound and where, and the summary
    (`ErrorEstimate.sampled`)."""
    sde = system.sde
    why = None
    if inputs.mixture0 is not None:
        why = "a Gaussian-mixture initial state"
    elif len(run.t) < 2:
        why = "fewer than two output times reached"
    if why is not None:
        return None, {"note": f"sampled check skipped: {why}"}
    nt = len(run.t)
    idx = np.unique(np.round(np.linspace(0, nt - 1, SAMPLED_CHECKPOINTS + 1)).astype(int))[1:]
    if sde.jumps:
        return _jump_check(system, run, inputs, budget, idx, force)
    lo, hi = SAMPLED_PATHS
    path_steps = SAMPLED_PATH_STEPS
    if not system.closure.certified_by_refinement:
        # the sample is the only independent check of such a closure (the mixture), whose solve
        # costs seconds: a larger sample
        hi, path_steps = SAMPLED_SOLE_PATHS, SAMPLED_PATH_STEPS * SAMPLED_SOLE_SCALE
    kw = dict(mean0=inputs.mean0, cov0=inputs.cov0, params=inputs.values, seed=SAMPLED_SEED, progress=False)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # the step rule's notes: the step is recorded in the meta
            # the Monte Carlo's default step (a coarser one biased the two-body problem's Var rx by
            # 2.5 % at t = 9.8: its rule's error model is no bound); a uniform step is passed on
            # so that the sample can run on the checkpoints alone
            steps, _ = automatic_steps(sde, run.t, inputs.mean0, inputs.values)
            h = np.diff(run.t) / steps
            if np.all(np.abs(h - h[0]) <= 1e-9 * h[0]):
                kw["dt"] = float(h[0])
            steps_per_path = float(np.sum(steps))
            grid = run.t[np.r_[0, idx]]
            k = np.diff(grid) / kw["dt"] if "dt" in kw else np.zeros(0)
            # the same step on the checkpoints only: the statistics at the other outputs are not needed
            on_checkpoints = "dt" in kw and bool(np.all(np.abs(k - np.round(k)) <= 1e-9 * np.maximum(k, 1)))
            if not on_checkpoints:
                grid = run.t
            pos = np.arange(1, len(idx) + 1) if on_checkpoints else idx
            # two paths: build (or load) the compiled kernel (not charged: once per model)
            monte_carlo(sde, grid, samples=2, **kw)
            paths = int(min(hi, path_steps / max(steps_per_path, 1.0)))
            if paths < lo and not force:
                return None, {"note": f"sampled check skipped: a path takes {steps_per_path:.3g} steps, so "
                                      f"{lo} paths exceed its budget of {path_steps:.3g} path-steps "
                                      f"(error_estimate='sampled' forces it)"}
            paths = max(paths, lo)
            started = time.perf_counter()
            monte_carlo(sde, grid, samples=2, **kw)  # a run's fixed cost on this grid
            fixed = time.perf_counter() - started
            started = time.perf_counter()
            mc = monte_carlo(sde, grid, samples=lo, **kw)  # the pilot: what a path costs here
            per_path = max(time.perf_counter() - started - fixed, 0.0) / lo
            budget.charge(started)
            # a safety net for heavy models only (its margin keeps the size fixed on ordinary ones)
            if paths * per_path > 4 * max(budget.left, 0.0) + ESTIMATE_BUDGET_FLOOR and not force:
                return None, {"note": f"sampled check skipped: {paths} paths would take about {paths * per_path:.3g} s, "
                                      f"beyond the estimate's budget ({budget.seconds:.3g} s; "
                                      f"error_estimate='sampled' forces it)", "seconds_per_path": per_path}
            outer = SOLVE_DEADLINE.get()  # closure='auto' gives each try a deadline
            if outer is not None and time.perf_counter() + paths * per_path > outer and not force:
                return None, {"note": f"sampled check skipped: {paths} paths would take about "
                                      f"{paths * per_path:.3g} s, past the solve's deadline",
                              "seconds_per_path": per_path}
            if paths > lo:
                started = time.perf_counter()
                mc = monte_carlo(sde, grid, samples=paths, **kw)
                budget.charge(started)
    except (ValueError, MemoryError, RuntimeError) as exc:
        return None, {"note": f"sampled check skipped: the Monte Carlo cannot run here ({exc})"}
    return _lower_bounds(system, run, mc, idx, pos, per_path, budget.spent)


def _jump_check(system: MomentSystem, run: Run, inputs, budget, idx: np.ndarray, force: bool):
    """The independent leg of a jump process, from the deterministic integer start: the master
    equation solved exactly on a truncated box (`casmom.reactions.fsp`, lost mass at most
    `FSP_TOL`) at every output time when the box fits `JUMP_FSP_MEMORY`, its error then the
    difference itself; else, on the checkpoints, Gillespie's SSA (`casmom.reactions.ssa`, exact in distribution) of
    `SAMPLED_SSA_PATHS` paths when a path fires at most `SAMPLED_SSA_EVENTS` reactions (predicted
    from the closure's mean propensity), its error the lower confidence bound."""
    mean0, cov0 = inputs.mean0, inputs.cov0
    if np.any(cov0 != 0) or np.any(mean0 < 0) or np.any(mean0 != np.round(mean0)):
        return None, {"note": "sampled check skipped: the master equation's reference starts from a deterministic "
                              "state of whole molecule numbers (cov0 = 0, integer mean0)"}
    process = JumpProcess(system.sde)
    # the exact reference costs one linear ODE solve whatever the outputs: compare at every one
    # (a checkpoint grid missed the Hill network's early transient, 44 % true against 18 % seen)
    every = np.arange(1, len(run.t))
    started = time.perf_counter()
    try:
        ref = fsp(process, run.t, x0=mean0, params=inputs.values, memory_limit=JUMP_FSP_MEMORY)
        budget.charge(started)
        return _lower_bounds(system, run, _Exact(ref), every, every, 0.0, budget.spent, method="fsp")
    except MemoryBudgetError:
        budget.charge(started)
    except (ValueError, RuntimeError, ImportError) as exc:
        budget.charge(started)
        return None, {"note": f"sampled check skipped: the master equation's reference cannot run here ({exc})"}
    # the reactions a path fires: the integral of the total propensity at the closure's mean
    a0 = lower("propensities", [process.state, system.sde.param_vector], [process.propensities()])
    rates = np.empty((len(process.reactions), len(run.t)))
    with np.errstate(all="ignore"):
        a0(rates, np.ascontiguousarray(run.mean.T), inputs.pvec)
    events = float(np.trapezoid(np.nansum(np.maximum(rates, 0), axis=0), run.t))
    if not (events <= SAMPLED_SSA_EVENTS) and not force:
        return None, {"note": f"sampled check skipped: a path would fire about {events:.3g} reactions, more than "
                              f"the SSA's budget of {SAMPLED_SSA_EVENTS:.3g} (error_estimate='sampled' forces it)"}
    grid, pos = run.t[np.r_[0, idx]], np.arange(1, len(idx) + 1)
    started = time.perf_counter()
    try:
        mc = ssa(process, grid, x0=mean0, params=inputs.values, seed=SAMPLED_SEED, samples=SAMPLED_SSA_PATHS)
    except (ValueError, MemoryError, RuntimeError) as exc:
        return None, {"note": f"sampled check skipped: the SSA cannot run here ({exc})"}
    finally:
        budget.charge(started)
    return _lower_bounds(system, run, mc, idx, pos, (time.perf_counter() - started) / SAMPLED_SSA_PATHS,
                         budget.spent, method="ssa")


class _Exact:
    """An exact reference (the FSP) in the shape of a sample with zero standard errors."""

    def __init__(self, ref):
        self.mean, self.cov, self.invariants, self.meta = ref.mean, ref.cov, {}, {"method": "fsp"}
        self.mean_se, self.cov_se = np.zeros_like(ref.mean), np.zeros_like(ref.cov)
        self.samples, self.status = 0, ref.status
        self.lost_mass = float(np.max(ref.lost_mass))


def _lower_bounds(system: MomentSystem, run: Run, mc, idx: np.ndarray, pos: np.ndarray, per_path: float,
                  seconds: float, method: str = "monte_carlo"):
    """The sampled lower bounds of the closure's errors at the outputs ``idx`` of ``run`` against
    the Monte Carlo ``mc`` at its outputs ``pos`` (see `sampled_check`)."""
    t = run.t
    nt, n = len(t), system.n
    exact = {e.name: e.value_exact for e in system.equations}
    names = system.state_names
    inv_names = [u for u in system.invariant_names if u in mc.invariants]
    m = len(idx) * (n + n * (n + 1) // 2 + 2 * len(inv_names))
    z = NormalDist().inv_cdf(1 - SAMPLED_ALPHA / (2 * m))

    def bound(c, s, se, is_exact):
        out = np.full(nt, np.nan)
        out[idx] = 0.0 if is_exact else np.maximum(np.abs(c[idx] - s[pos]) - z * se[pos], 0.0)
        return out

    def at(s):  # the sample's series on the closure's grid (NaN off the checkpoints)
        out = np.full(nt, np.nan)
        out[idx] = s[pos]
        return out

    def upper(c, s, se, is_exact):  # the upper confidence bound |closure - sample| + z s.e.
        out = np.full(nt, np.nan)
        out[idx] = 0.0 if is_exact else np.abs(c[idx] - s[pos]) + z * se[pos]
        return out

    e_mean = np.full((nt, n), np.nan)
    e_cov = np.full((nt, n, n), np.nan)
    series, uppers, floors = {}, {}, []
    for i in range(n):
        e_mean[:, i] = bound(run.mean[:, i], mc.mean[:, i], mc.mean_se[:, i], exact.get(f"mean[{names[i]}]"))
        for j in range(i, n):
            e = bound(run.cov[:, i, j], mc.cov[:, i, j], mc.cov_se[:, i, j], exact.get(f"cov[{names[i]},{names[j]}]"))
            e_cov[:, i, j] = e_cov[:, j, i] = e
        series[f"Var {names[i]}"] = (run.cov[:, i, i], at(mc.cov[:, i, i]), e_cov[:, i, i])
        uppers[f"Var {names[i]}"] = (run.cov[:, i, i], at(mc.cov[:, i, i]),
                                     upper(run.cov[:, i, i], mc.cov[:, i, i], mc.cov_se[:, i, i],
                                           exact.get(f"cov[{names[i]},{names[i]}]")))
        floors.append(z * mc.cov_se[pos[-1], i, i] / max(abs(mc.cov[pos[-1], i, i]), abs(run.cov[idx[-1], i, i]),
                                                         1e-300))
    inv = {}
    for u in inv_names:
        a, b = run.invariants[u], mc.invariants[u]
        em = bound(a.mean, b.mean, b.mean_se, exact.get(f"{u}.mean"))
        ev = bound(a.var, b.var, b.var_se, exact.get(f"{u}.var"))
        inv[u] = InvariantError(em, ev)
        series[f"Var {u}"] = (a.var, at(b.var), ev)
        uppers[f"Var {u}"] = (a.var, at(b.var), upper(a.var, b.var, b.var_se, exact.get(f"{u}.var")))
        if not exact.get(f"{u}.var"):
            floors.append(z * b.var_se[pos[-1]] / max(abs(b.var[pos[-1]]), abs(a.var[idx[-1]]), 1e-300))
    worst, where = worst_relative_variance(t, series)
    up, up_where = worst_relative_variance(t, uppers)
    summary = {
        "method": method, "paths": int(mc.samples), "seed": SAMPLED_SEED, "z": z, "checkpoints": t[idx].tolist(),
        "worst_relative_variance": worst, "where": where, "detectable": float(max(floors)) if floors else 0.0,
        "upper": up, "upper_where": up_where,
        "dt": mc.meta.get("dt"), "scheme": mc.meta.get("scheme"), "status": str(mc.status),
        "seconds": seconds, "seconds_per_path": per_path,
    }
    sample = {"mean": e_mean, "cov": e_cov, "invariants": inv, "worst": worst, "where": where, "summary": summary}
    return sample, summary
