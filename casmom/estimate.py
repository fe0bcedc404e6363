r"""The certified error estimate of a closure's solve: two independent legs, combined
(docs/error_estimate.md).

1. **The refinement** ([`Closure.refinement`][casmom.closures.base.Closure.refinement], built
   once per system by [`refined_system`][casmom.estimate.refined_system]): the problem solved
   again by a closure of the same family and higher order, [`compare`][casmom.estimate.compare]d
   moment by moment: $|m_{\text{refined}} - m_{\text{closure}}|$.  Fine-scaled, and blind to
   what the family shares (a bistable law seen by every unimodal closure).
2. **The sampled check** ([`sampled_check`][casmom.estimate.sampled_check]): a small seeded Monte
   Carlo of the SDE itself on the same grid, compared at up to `SAMPLED_CHECKPOINTS` output
   times: the lower confidence bound $\max(|m_{\text{closure}} - m_{\text{sample}}| - z\,
   \mathrm{s.e.}, 0)$ with $z$ Bonferroni-corrected over every comparison (family-wise false
   alarm rate `SAMPLED_ALPHA`), blind to nothing the closure family shares, but coarse: it
   cannot see errors below its detection floor $z\,\mathrm{s.e.}$.

The estimate is the larger of the two, entry by entry; its worst relative variance error

$$
e = \max_{k,\,i} \frac{\text{error}(\Sigma_{ii}(t_k))}{\max(|\Sigma_{ii}(t_k)|, |\Sigma^{\text{other}}_{ii}(t_k)|)}
$$

over the state variances and every $\operatorname{Var} U$ is reported with where it is reached
and which leg decided it.  **Cost**: both legs together within a budget of
`ESTIMATE_BUDGET_FACTOR` times the solve's own wall time, or `ESTIMATE_BUDGET_FLOOR` seconds,
whichever is larger.  The decisions that shape the numbers are fixed by the model and the grid,
never by the machine's speed, so that an estimate is reproducible: the refinement is skipped
when its right-hand side costs more than `ESTIMATE_BUDGET_FACTOR` times the solve's, and
stepped output by output against a wall-clock deadline (a safety net, reported as "stopped:
budget") when it costs more than a quarter of that; the sample has `SAMPLED_PATH_STEPS` divided
by the steps of a path (within `SAMPLED_PATHS`), skipped when a pilot shows it would not fit.
"""

from __future__ import annotations

import math
import time
import warnings
from dataclasses import replace
from statistics import NormalDist

import numpy as np

from .checks import MemoryBudgetError
from .closures import resolve_closure
from .closures.base import is_polynomial_model
from .moments import MomentSystem, make_system
from .montecarlo import monte_carlo
from .montecarlo.lower import lower
from .reactions.fsp import fsp
from .reactions.ssa import JumpProcess, ssa
from .solution import ErrorEstimate, InvariantError, Run
from .status import ClosureErrorWarning, Status

__all__ = [
    "ESTIMATE_BUDGET_FACTOR", "ESTIMATE_BUDGET_FLOOR", "SAMPLED_PATHS", "SAMPLED_PATH_STEPS", "SAMPLED_CHECKPOINTS",
    "SAMPLED_ALPHA",
    "SAMPLED_SEED", "error_estimate", "sampled_check", "refined_system", "compare", "exact_estimate",
    "estimator_of", "worst_relative_variance", "auto_candidates", "auto", "AUTO_MIN_SECONDS", "AUTO_MAX_SECONDS", "Budget", "combine",
]

#: The estimate's budget: its two legs together cost at most this many times the solve ...
ESTIMATE_BUDGET_FACTOR = 20.0
#: ... or this many seconds, whichever is larger (what a small sample of a fast model needs).
ESTIMATE_BUDGET_FLOOR = 0.5
#: The sampled check's paths: at least (else it is skipped, unless forced), at most.
SAMPLED_PATHS = (256, 20_000)
#: A jump process's independent leg: the FSP when its box fits this many bytes (a few thousand
#: states), else an SSA of this many paths when a path fires at most this many reactions.
JUMP_FSP_MEMORY = 64 * 2**20
SAMPLED_SSA_PATHS = 200
SAMPLED_SSA_EVENTS = 2e4
#: The sampled check's size: this many path-steps (its paths are this divided by the steps of
#: one path), 0.3-0.7 s at the 15-35 ns per path-step of the compiled sampler on small models
#: (benchmarks/estimate_cost.py).
SAMPLED_PATH_STEPS = 2e7
#: Output times the sample is compared at (evenly spread over the grid reached).
SAMPLED_CHECKPOINTS = 20
#: The family-wise probability that an exact closure gets a positive sampled lower bound.
SAMPLED_ALPHA = 0.01
#: The sampled check's seed: the estimate is reproducible.
SAMPLED_SEED = 20_261_222

#: The modes of ``propagate(error_estimate=...)``.
MODES = ("both", "refinement", "sampled")


def error_estimate(system: MomentSystem, run: Run, inputs, solver, threshold: float, refinement=None, *, solve,
                   solve_seconds: float, mode: str = "both"):
    """``(ErrorEstimate | None, meta)`` of the solve ``run`` (which took ``solve_seconds``): the
    refinement solved by ``solve(system, inputs, solver) -> Run`` (the driver's propagator
    dispatch) and the sampled check, within the budget, combined (module docstring).  ``mode``:
    ``'both'`` (the default: the sample when the budget affords its minimum), ``'refinement'``
    (no sample) or ``'sampled'`` (the sample always, at least its minimum size)."""
    info: dict = {"threshold": float(threshold)}
    if system.exact:
        err, more = exact_estimate(system, run.t)
        return err, {**info, **more}
    budget = Budget(max(ESTIMATE_BUDGET_FACTOR * solve_seconds, ESTIMATE_BUDGET_FLOOR))
    info["budget_seconds"] = budget.seconds
    ref, ref_info = _refinement(system, run, inputs, solver, threshold, refinement, solve, budget, solve_seconds)
    info.update(ref_info)
    sample = None
    if mode in ("both", "sampled"):
        sample, info["sampled"] = sampled_check(system, run, inputs, budget, force=mode == "sampled")
    info["seconds"] = budget.spent
    return combine(system, run, ref, sample, info, threshold)


class Budget:
    """The estimate's time budget: what its legs' solves have spent (the one-time builds -- the
    refined system, the Monte Carlo's compiled kernel -- are not charged: a system builds them
    once) and what is left."""

    def __init__(self, seconds: float):
        self.seconds, self.spent = float(seconds), 0.0

    @property
    def left(self) -> float:
        return self.seconds - self.spent

    def deadline(self) -> float:
        """The ``time.perf_counter()`` at which what is left runs out, from now."""
        return time.perf_counter() + self.left

    def charge(self, started: float) -> None:
        self.spent += time.perf_counter() - started


def _refinement(system, run, inputs, solver, threshold, refinement, solve, budget, solve_seconds):
    """The refinement leg: ``(ErrorEstimate | None, meta)``."""
    refined = refined_system(system, refinement)
    if not isinstance(refined, MomentSystem):
        return None, {"estimator": "none", "refinement": None, "note": refined}
    if len(run.t) < 2:
        return None, {"estimator": "none", "refinement": refined.closure.spec,
                      "note": "fewer than two output times reached"}
    # its cost against the solve's, by the work of a right-hand side evaluation (the same steps):
    # a decision fixed by the model, so that the estimate does not depend on the machine's speed
    ratio = refined.rhs.n_instructions() / max(system.rhs.n_instructions(), 1)
    if ratio > ESTIMATE_BUDGET_FACTOR:
        return None, {"estimator": "none", "refinement": refined.closure.spec,
                      "note": f"refinement skipped: its right-hand side costs {ratio:.3g} times the solve's, beyond "
                              f"the estimate's budget of {ESTIMATE_BUDGET_FACTOR:g} times the solve"}
    # a sizeable share of the budget: stepped output by output, so that the deadline can stop it
    stepped = refined.closure.one_solve and ratio > ESTIMATE_BUDGET_FACTOR / 4
    started = time.perf_counter()
    try:
        # in CasADi's virtual machine even for Cvodes(compiled=True): compiling the larger refined
        # right-hand side costs seconds, many times the solve it would speed up
        r = solve(refined, inputs.on(run.t, deadline=budget.deadline(), stepped=stepped),
                  replace(solver, compiled=False))
    except ValueError as exc:  # e.g. the refinement's own moment rates are not finite at the start
        return None, {"estimator": "none", "refinement": refined.closure.spec,
                      "note": f"the refinement could not start: {exc}"}
    finally:
        budget.charge(started)
    return compare(system, run, refined, r, threshold, refinement)


def refined_system(system: MomentSystem, refinement=None) -> MomentSystem | str:
    """The system of the closure's refinement (`Closure.refinement`, or ``refinement``, a
    closure or a name, when given), built once per system and refinement and kept in
    ``system.cache.refinement``; a string says why there is none."""
    cache = system.cache.refinement
    key = "system" if refinement is None else ("system", refinement)
    if key not in cache:
        ref = system.closure.refinement(system.sde) if refinement is None else refinement
        if ref is None:
            cache[key] = f"no refinement of the {system.closure.spec!r} closure is known"
        else:
            try:
                with warnings.catch_warnings():
                    # the model's own warnings (an invariant that is not one, a non-polynomial
                    # invariant's initial moments) were given when the system itself was built
                    warnings.simplefilter("ignore")
                    cache[key] = make_system(system.sde, resolve_closure(ref))
            except ValueError as exc:
                cache[key] = (
                    f"the refinement {ref!r} of the {system.closure.spec!r} closure does not fit this model: {exc}"
                )
    return cache[key]


def estimator_of(system: MomentSystem, refinement=None) -> str:
    """``Closure.estimator`` of ``system``'s closure (its polynomial test is symbolic: once per
    system), or ``'refinement'`` for a refinement the caller named."""
    if refinement is not None:
        return "refinement"
    cache = system.cache.refinement
    if "estimator" not in cache:
        cache["estimator"] = system.closure.estimator(system.sde)
    return cache["estimator"]


def exact_estimate(system: MomentSystem, t: np.ndarray) -> tuple[ErrorEstimate, dict]:
    """The zero estimate of a system whose every propagated moment is exact (no second solve)."""
    nt, n = len(t), system.n
    err = ErrorEstimate(
        np.zeros((nt, n)), np.zeros((nt, n, n)),
        {u: InvariantError(np.zeros(nt), np.zeros(nt)) for u in system.invariant_names},
        "exact", None, float(t[-1]), 0.0, "exact",
    )
    info = {"estimator": "exact", "refinement": None, "worst_relative_variance": 0.0,
            "note": "every propagated moment is exact: zero error, no refinement solved"}
    return err, info


def compare(system: MomentSystem, run: Run, refined: MomentSystem, r: Run, threshold: float,
            refinement=None) -> tuple[ErrorEstimate, dict]:
    """The estimate ``|r - run|`` of the closure of ``system`` (solve ``run``) against its
    refinement ``refined`` (solve ``r`` on the same grid, possibly shorter), and the metadata:
    the estimator, the worst relative variance error and where, and a warning text when it
    exceeds ``threshold`` or the refinement stopped early."""
    t = run.t
    nt, n = len(t), system.n
    exact = {e.name: e.value_exact for e in system.equations}
    info: dict = {"threshold": float(threshold)}
    k = len(r.t)

    def pad(a, shape):
        out = np.full(shape, np.nan)
        out[:k] = a
        return out

    e_mean = pad(np.abs(r.mean - run.mean[:k]), (nt, n))
    e_cov = pad(np.abs(r.cov - run.cov[:k]), (nt, n, n))
    names = system.state_names
    for i in range(n):
        if exact.get(f"mean[{names[i]}]"):
            e_mean[:, i] = 0.0
        for j in range(i, n):
            if exact.get(f"cov[{names[i]},{names[j]}]"):
                e_cov[:, i, j] = e_cov[:, j, i] = 0.0
    inv_err = {}
    for u in system.invariant_names:
        a, b = run.invariants[u], r.invariants[u]
        em = pad(np.abs(b.mean - a.mean[:k]), (nt,))
        ev = pad(np.abs(b.var - a.var[:k]), (nt,))
        if exact.get(f"{u}.mean"):
            em[:] = 0.0
        if exact.get(f"{u}.var"):
            ev[:] = 0.0
        inv_err[u] = InvariantError(em, ev)
    series = {f"Var {nm}": (run.cov[:, i, i], pad(r.cov[:, i, i], (nt,)), e_cov[:, i, i]) for i, nm in enumerate(names)}
    series.update({f"Var {u}": (run.invariants[u].var, pad(r.invariants[u].var, (nt,)), inv_err[u].var)
                   for u in system.invariant_names})
    worst, where = worst_relative_variance(t, series)
    estimator = estimator_of(system, refinement)
    spec, rspec = system.closure.spec, refined.closure.spec
    err = ErrorEstimate(e_mean, e_cov, inv_err, estimator, rspec, float(r.t[-1]), worst)
    info.update(estimator=estimator, refinement=rspec, worst_relative_variance=worst, where=where,
                refinement_status=str(r.status), estimated_until=float(r.t[-1]))
    if estimator == "heuristic":
        info["note"] = (
            f"|{rspec} - {spec}|: a scale of the closure's error from a closure of similar "
            f"order, not a refinement of it (heuristic; see docs/error_estimate.md)"
        )
    what = f"|{rspec} - {spec}|" + (", a heuristic" if estimator == "heuristic" else "")
    if worst > threshold:
        info["warning"] = (
            f"the estimated error of the {spec!r} closure reaches {worst:.1%} in {where} "
            f"(estimate {what}), above error_threshold = {threshold:g}: the closure is likely inadequate "
            f"here; try a higher-order or a mixture closure, or check with casmom.monte_carlo"
        )
    if k < nt:
        why = "budget" if r.message.endswith(": budget") else str(r.status)
        info["note"] = f"refinement stopped at t = {r.t[-1]:g}: {why}"
        info["refinement_stopped"] = (
            f"the error of the {spec!r} closure could not be estimated after t = {r.t[-1]:g}: its refinement "
            f"{rspec!r} stopped there ({why}), which itself marks a regime where closures disagree (its error "
            f"set to NaN after it)"
        )
        info["warning"] = (info.get("warning", "") + "; " if info.get("warning") else "") + info["refinement_stopped"]
    return err, info


def worst_relative_variance(t, series) -> tuple[float, str]:
    """``max`` over output times of ``error(Var) / max(|Var|, |Var_refined|)`` over ``series``
    (label -> (closure's Var, refinement's Var, error), ``(nt,)`` each; entries with a zero or
    non-finite variance or error skipped), and where it is reached.  The larger of the two
    variances is the denominator: the truth is unknown, and a closure whose variance collapses
    (far too small) must not turn a 100 % error into a 2000 % estimate."""
    if not series:
        return 0.0, "no variance"
    labels = list(series)
    # one (series, time) array and one argmax: the first maximum in series order, as a loop
    # over the series would find it, in a tenth of the numpy calls
    V, VR, E = (np.array([x[k] for x in series.values()], dtype=float) for k in range(3))
    den = np.fmax(np.abs(V), np.abs(VR))
    with np.errstate(divide="ignore", invalid="ignore"):
        rel = np.where((den > 0) & np.isfinite(E), E / den, -np.inf)
    i, k = divmod(int(np.argmax(rel)), rel.shape[1])
    if not rel[i, k] > 0:
        return 0.0, "no variance"
    return float(rel[i, k]), f"{labels[i]} at t = {t[k]:g}"


# -- the sampled check -------------------------------------------------------------------------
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
    kw = dict(mean0=inputs.mean0, cov0=inputs.cov0, params=inputs.values, seed=SAMPLED_SEED, progress=False)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # the step rule's notes: the step is recorded in the meta
            # two paths on the whole grid: build (or load) the compiled kernel and learn the step
            # rule's dt (not charged: once per model)
            mc = monte_carlo(sde, run.t, samples=2, **kw)
            dt, grid = mc.meta.get("dt"), run.t[np.r_[0, idx]]
            if isinstance(dt, (int, float)) and dt > 0:
                steps_per_path = float((run.t[-1] - run.t[0]) / dt)
                k = np.diff(grid) / dt
                # the same step on the checkpoints only: the statistics at the other outputs are not needed
                on_checkpoints = bool(np.all(np.abs(k - np.round(k)) <= 1e-9 * np.maximum(k, 1)))
            else:  # a step per output interval
                steps_per_path = float(np.sum(np.diff(run.t) / np.asarray(dt, float)))
                on_checkpoints = False
            if on_checkpoints:
                kw["dt"] = float(dt)
            else:
                grid = run.t
            pos = np.arange(1, len(idx) + 1) if on_checkpoints else idx
            paths = int(min(hi, SAMPLED_PATH_STEPS / max(steps_per_path, 1.0)))
            if paths < lo and not force:
                return None, {"note": f"sampled check skipped: a path takes {steps_per_path:.3g} steps, so "
                                      f"{lo} paths exceed its budget of {SAMPLED_PATH_STEPS:.3g} path-steps "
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
            if paths > lo:
                started = time.perf_counter()
                mc = monte_carlo(sde, grid, samples=paths, **kw)
                budget.charge(started)
    except (ValueError, MemoryError, RuntimeError) as exc:
        return None, {"note": f"sampled check skipped: the Monte Carlo cannot run here ({exc})"}
    return _lower_bounds(system, run, mc, idx, pos, per_path, budget.spent)


def _jump_check(system: MomentSystem, run: Run, inputs, budget, idx: np.ndarray, force: bool):
    """The independent leg of a jump process, from the deterministic integer start, on the
    checkpoints: the master equation solved exactly on a truncated box (`casmom.reactions.fsp`,
    lost mass at most `FSP_TOL`) when the box fits `JUMP_FSP_MEMORY`, its error then the
    difference itself; else Gillespie's SSA (`casmom.reactions.ssa`, exact in distribution) of
    `SAMPLED_SSA_PATHS` paths when a path fires at most `SAMPLED_SSA_EVENTS` reactions (predicted
    from the closure's mean propensity), its error the lower confidence bound."""
    mean0, cov0 = inputs.mean0, inputs.cov0
    if np.any(cov0 != 0) or np.any(mean0 < 0) or np.any(mean0 != np.round(mean0)):
        return None, {"note": "sampled check skipped: the master equation's reference starts from a deterministic "
                              "state of whole molecule numbers (cov0 = 0, integer mean0)"}
    process = JumpProcess(system.sde)
    grid = run.t[np.r_[0, idx]]
    pos = np.arange(1, len(idx) + 1)
    started = time.perf_counter()
    try:
        ref = fsp(process, grid, x0=mean0, params=inputs.values, memory_limit=JUMP_FSP_MEMORY)
        budget.charge(started)
        return _lower_bounds(system, run, _Exact(ref), idx, pos, 0.0, budget.spent, method="fsp")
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

    e_mean = np.full((nt, n), np.nan)
    e_cov = np.full((nt, n, n), np.nan)
    series, floors = {}, []
    for i in range(n):
        e_mean[:, i] = bound(run.mean[:, i], mc.mean[:, i], mc.mean_se[:, i], exact.get(f"mean[{names[i]}]"))
        for j in range(i, n):
            e = bound(run.cov[:, i, j], mc.cov[:, i, j], mc.cov_se[:, i, j], exact.get(f"cov[{names[i]},{names[j]}]"))
            e_cov[:, i, j] = e_cov[:, j, i] = e
        series[f"Var {names[i]}"] = (run.cov[:, i, i], at(mc.cov[:, i, i]), e_cov[:, i, i])
        floors.append(z * mc.cov_se[pos[-1], i, i] / max(abs(mc.cov[pos[-1], i, i]), abs(run.cov[idx[-1], i, i]),
                                                         1e-300))
    inv = {}
    for u in inv_names:
        a, b = run.invariants[u], mc.invariants[u]
        em = bound(a.mean, b.mean, b.mean_se, exact.get(f"{u}.mean"))
        ev = bound(a.var, b.var, b.var_se, exact.get(f"{u}.var"))
        inv[u] = InvariantError(em, ev)
        series[f"Var {u}"] = (a.var, at(b.var), ev)
        if not exact.get(f"{u}.var"):
            floors.append(z * b.var_se[pos[-1]] / max(abs(b.var[pos[-1]]), abs(a.var[idx[-1]]), 1e-300))
    worst, where = worst_relative_variance(t, series)
    summary = {
        "method": method, "paths": int(mc.samples), "seed": SAMPLED_SEED, "z": z, "checkpoints": t[idx].tolist(),
        "worst_relative_variance": worst, "where": where, "detectable": float(max(floors)) if floors else 0.0,
        "dt": mc.meta.get("dt"), "scheme": mc.meta.get("scheme"), "status": str(mc.status),
        "seconds": seconds, "seconds_per_path": per_path,
    }
    sample = {"mean": e_mean, "cov": e_cov, "invariants": inv, "worst": worst, "where": where, "summary": summary}
    return sample, summary


def combine(system, run: Run, ref: ErrorEstimate | None, sample: dict | None, info: dict, threshold: float):
    """One estimate from the two legs (the refinement's `ErrorEstimate` from `compare`, the
    sample from `sampled_check`): entrywise the larger, the worst relative variance error
    of either, the leg that decided it, and the warning (in ``info``)."""
    spec = system.closure.spec
    err_ref = ref
    info.pop("warning", None)
    if err_ref is None and sample is None:
        notes = "; ".join(x for x in (info.get("note"), (info.get("sampled") or {}).get("note")) if x)
        info["estimator"] = "none"
        info["warning"] = f"the error of the {spec!r} closure could not be estimated: {notes}"
        return None, info
    if err_ref is None:
        mean, cov = sample["mean"], sample["cov"]
        inv = sample["invariants"]
    else:
        mean, cov = err_ref.mean, err_ref.cov
        inv = dict(err_ref.invariants)
        if sample is not None:
            mean, cov = np.fmax(mean, sample["mean"]), np.fmax(cov, sample["cov"])
            inv = {u: InvariantError(np.fmax(e.mean, sample["invariants"][u].mean),
                                     np.fmax(e.var, sample["invariants"][u].var))
                   if u in sample["invariants"] else e for u, e in inv.items()}
    w_ref = err_ref.worst_relative_variance if err_ref is not None else -1.0
    w_s = sample["worst"] if sample is not None else -1.0
    decided = "sampled" if w_s > w_ref else "refinement"
    worst = max(w_ref, w_s, 0.0)
    where = sample["where"] if decided == "sampled" else info.get("where", "")
    estimator = err_ref.estimator if err_ref is not None else "sampled"
    err = ErrorEstimate(mean, cov, inv, estimator, err_ref.refinement if err_ref is not None else None,
                        err_ref.valid_until if err_ref is not None else float(run.t[-1]), worst, decided,
                        sample["summary"] if sample is not None else None)
    info.update(estimator=estimator, worst_relative_variance=worst, decided_by=decided, where=where,
                refinement_worst=w_ref if err_ref is not None else None,
                sampled_worst=w_s if sample is not None else None)
    parts = []
    if worst > threshold:
        how = (f"a {sample['summary']['paths']}-path sampled check: at least this much with {1 - SAMPLED_ALPHA:.0%} "
               f"confidence" if decided == "sampled" else f"|{err.refinement} - {spec}|"
               + (", a heuristic" if estimator == "heuristic" else ""))
        nxt = (f"its refinement {err.refinement!r} is the next candidate, and " if err.refinement
               and estimator != "heuristic" else "")
        parts.append(
            f"the estimated error of the {spec!r} closure reaches {worst:.1%} in {where} ({how}), above "
            f"error_threshold = {threshold:g}: the closure is likely inadequate here; {nxt}closure='auto' "
            f"(with tol=...) returns the cheapest method certified to a tolerance"
        )
    if info.get("refinement_stopped"):
        parts.append(info["refinement_stopped"])
    if parts:
        info["warning"] = "; ".join(parts)
    return err, info


# -- closure='auto' ------------------------------------------------------------------------------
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
    at most ``tol`` is returned.  Trying stops when the time spent exceeds what a Monte Carlo
    meeting ``tol`` would cost (``N = 8 / tol^2`` paths, the s.e. of a variance at ``z = 2``,
    at the cost per path the sampled checks measured), and at least `AUTO_MIN_SECONDS`, at most
    `AUTO_MAX_SECONDS`.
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
        try:
            system = make_system(sde, spec)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # each try's own warnings: the verdict is auto's
                sol = propagate(system, t, raise_on_failure=False, error_threshold=tol, **kw)
        except ValueError as exc:
            tried.append({"closure": spec, "status": "does not fit", "note": str(exc)[:300],
                          "seconds": time.perf_counter() - s0})
            continue
        err = sol.error
        sampled = (sol.meta.get("error_estimate") or {}).get("sampled") or {}
        per_path = sampled.get("seconds_per_path", per_path)
        worst = err.worst_relative_variance if err is not None else math.inf
        tried.append({"closure": system.closure.spec, "status": str(sol.status), "estimate": worst,
                      "decided_by": err.decided_by if err is not None else None, "seconds": time.perf_counter() - s0})
        ok = sol.success and err is not None and worst <= tol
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
