r"""The certified error estimate of a closure's solve: two independent legs, combined
(docs/error_estimate.md).

1. **The refinement** ([`Closure.refinement`][casmom.closures.base.Closure.refinement], built
   once per system by [`refined_system`][casmom.estimate.refined_system]): the problem solved
   again by a closure of the same family and higher order, [`compare`][casmom.estimate.compare]d
   moment by moment: $|m_{\text{refined}} - m_{\text{closure}}|$.  Fine-scaled, and blind to
   what the family shares (a bistable law seen by every unimodal closure).
2. **The sampled check** ([`sampled_check`][casmom.estimate.sampled_check]): a small seeded Monte
   Carlo of the SDE itself on the same grid, compared at every output time (up to
   `SAMPLED_CHECKPOINTS`, else that many spread evenly): the lower confidence bound $\max(|m_{\text{closure}} - m_{\text{sample}}| - z\,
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
A closure whose refinement shares its error (`Closure.certified_by_refinement` False: the
mixture) has the sample as its only independent check: `SAMPLED_SOLE_SCALE` times the
path-steps, within `SAMPLED_SOLE_PATHS`.
"""

from __future__ import annotations

import time
from dataclasses import replace

from ..moments import MomentSystem
from ..solution import Run
from .auto import AUTO_MAX_SECONDS as AUTO_MAX_SECONDS
from .auto import AUTO_MIN_SECONDS as AUTO_MIN_SECONDS
from .auto import AUTO_TOL_PER_RTOL as AUTO_TOL_PER_RTOL
from .auto import auto as auto
from .auto import auto_candidates as auto_candidates
from .budget import ESTIMATE_BUDGET_FACTOR as ESTIMATE_BUDGET_FACTOR
from .budget import ESTIMATE_BUDGET_FLOOR as ESTIMATE_BUDGET_FLOOR
from .budget import MODES as MODES
from .budget import SAMPLED_ALPHA as SAMPLED_ALPHA
from .budget import SAMPLED_CHECKPOINTS as SAMPLED_CHECKPOINTS
from .budget import SAMPLED_PATH_STEPS as SAMPLED_PATH_STEPS
from .budget import SAMPLED_PATHS as SAMPLED_PATHS
from .budget import SAMPLED_SEED as SAMPLED_SEED
from .budget import SAMPLED_SOLE_PATHS as SAMPLED_SOLE_PATHS
from .budget import SAMPLED_SOLE_SCALE as SAMPLED_SOLE_SCALE
from .budget import Budget as Budget
from .budget import combine as combine
from .budget import sampled_leg as sampled_leg
from .refinement import compare as compare
from .refinement import estimator_of as estimator_of
from .refinement import exact_estimate as exact_estimate
from .refinement import refined_system as refined_system
from .refinement import worst_relative_variance as worst_relative_variance
from .sampled import sampled_check as sampled_check

__all__ = [
    "error_estimate", "sampled_check", "refined_system", "compare", "combine", "exact_estimate", "estimator_of",
    "worst_relative_variance", "auto", "auto_candidates", "Budget", "MODES", "ESTIMATE_BUDGET_FACTOR",
    "ESTIMATE_BUDGET_FLOOR", "SAMPLED_PATHS", "SAMPLED_PATH_STEPS", "SAMPLED_CHECKPOINTS", "SAMPLED_ALPHA",
    "SAMPLED_SEED", "SAMPLED_SOLE_SCALE", "SAMPLED_SOLE_PATHS", "AUTO_MIN_SECONDS", "AUTO_MAX_SECONDS",
    "AUTO_TOL_PER_RTOL", "sampled_leg",
]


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
        # right-hand side costs seconds, many times the solve it would speed up (a mixture still
        # compiles its small probes and components, casmom.mixture.compiled.worth_compiling)
        r = solve(refined, inputs.on(run.t, deadline=budget.deadline(), stepped=stepped),
                  replace(solver, compiled=False))
    except ValueError as exc:  # e.g. the refinement's own moment rates are not finite at the start
        budget.charge(started)
        return None, {"estimator": "none", "refinement": refined.closure.spec,
                      "note": f"the refinement could not start: {exc}"}
    # a one-off build is not charged (Budget): a mixture's compilation, cached on disk
    budget.charge(started, r.meta.get("mixture", {}).get("build_seconds", 0.0))
    return compare(system, run, refined, r, threshold, refinement)
