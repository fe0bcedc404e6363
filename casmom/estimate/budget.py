"""The estimate's constants, its time budget, and how its two legs combine into one estimate."""

from __future__ import annotations

import time

import numpy as np

from ..checks import SOLVE_DEADLINE
from ..solution import ErrorEstimate, InvariantError, Run

__all__ = [
    "ESTIMATE_BUDGET_FACTOR", "ESTIMATE_BUDGET_FLOOR", "SAMPLED_PATHS", "SAMPLED_PATH_STEPS", "SAMPLED_CHECKPOINTS",
    "SAMPLED_SOLE_SCALE", "SAMPLED_SOLE_PATHS",
    "SAMPLED_ALPHA", "SAMPLED_SEED", "JUMP_FSP_MEMORY", "SAMPLED_SSA_PATHS", "SAMPLED_SSA_EVENTS", "MODES", "Budget",
    "combine",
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
#: Output times the sample is compared at (every output up to this many, else evenly spread):
#: a closure's error can be sharp in time (the mixture on Duffing: 13 % at t = 2.6, 1.2 % at
#: t = 2 and 0.7 % at t = 3), and the statistics at an output cost little beside the steps.
SAMPLED_CHECKPOINTS = 500
#: A closure whose refinement shares its error (``Closure.certified_by_refinement`` False: the
#: mixture, a solve of tens of seconds) has the sample as its only independent check: it gets
#: this many times the path-steps (2e9), within this many paths.  On Duffing (its default step
#: 0.00104) that is 10^5 paths, the size that resolves its 13 % error at t = 2.6; on the
#: pendulum and the rigid body the cap.
SAMPLED_SOLE_SCALE = 100.0
SAMPLED_SOLE_PATHS = 1_000_000
#: The family-wise probability that an exact closure gets a positive sampled lower bound.
SAMPLED_ALPHA = 0.01
#: The sampled check's seed: the estimate is reproducible.
SAMPLED_SEED = 20_261_222

#: The modes of ``propagate(error_estimate=...)``.
MODES = ("both", "refinement", "sampled")


class Budget:
    """The estimate's time budget: what its legs' solves have spent (the one-time builds -- the
    refined system, the Monte Carlo's compiled kernel, a mixture's compiled probes and
    components -- are not charged: a system builds them once, and a disk cache keeps the
    compiled ones) and what is left."""

    def __init__(self, seconds: float):
        self.seconds, self.spent = float(seconds), 0.0

    @property
    def left(self) -> float:
        return self.seconds - self.spent

    def deadline(self) -> float:
        """The ``time.perf_counter()`` at which what is left runs out, from now (or the
        enclosing solve's deadline, `casmom.checks.SOLVE_DEADLINE`, if that comes first)."""
        outer = SOLVE_DEADLINE.get()
        mine = time.perf_counter() + self.left
        return mine if outer is None else min(mine, outer)

    def charge(self, started: float, one_off: float = 0.0) -> None:
        """Charge the time since `started`, less `one_off` seconds of a build within it."""
        self.spent += max(time.perf_counter() - started - one_off, 0.0)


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
    # an exact reference at every output (the FSP) estimates the error to the end whatever the refinement did
    exact_everywhere = sample is not None and sample["summary"].get("method") == "fsp"
    until = err_ref.valid_until if err_ref is not None and not exact_everywhere else float(run.t[-1])
    err = ErrorEstimate(mean, cov, inv, estimator, err_ref.refinement if err_ref is not None else None,
                        until, worst, decided,
                        sample["summary"] if sample is not None else None)
    # What certifies the estimate as an upper scale of the error: a refinement of a higher order
    # that the sample does not contradict, or an exact reference; otherwise only the sample's
    # upper confidence bound |closure - sample| + z s.e. can (a refinement that shares the error,
    # a heuristic one, none, or one the sample shows to underestimate: the 1-D cubic drift's
    # cumulant:4 is 6.4 % off at t = 40 where |cumulant:5 - cumulant:4| is 1.8 %,
    # benchmarks/stationary_1d.py)
    contradicted = (err_ref is not None and estimator == "refinement" and decided == "sampled"
                    and not exact_everywhere)
    if exact_everywhere:
        certificate = "exact reference"
    elif err_ref is not None and estimator == "refinement" and system.closure.certified_by_refinement \
            and not contradicted:
        certificate = "refinement"
    else:
        certificate = "sample"
    info.update(estimator=estimator, worst_relative_variance=worst, decided_by=decided, where=where,
                refinement_worst=w_ref if err_ref is not None else None,
                sampled_worst=w_s if sample is not None else None,
                certificate=certificate, refinement_contradicted=contradicted)
    parts = []
    if worst > threshold:
        how = (sampled_leg(sample["summary"]) if decided == "sampled" else f"|{err.refinement} - {spec}|"
               + (", a heuristic" if estimator == "heuristic" else ""))
        nxt = (f"its refinement {err.refinement!r} is the next candidate, and " if err.refinement
               and estimator != "heuristic" else "")
        parts.append(
            f"the estimated error of the {spec!r} closure reaches {worst:.1%} in {where} ({how}), above "
            f"error_threshold = {threshold:g}: the closure is likely inadequate here; {nxt}closure='auto' "
            f"(with tol=...) returns the cheapest method certified to a tolerance"
        )
    elif contradicted and sample["summary"].get("upper", 0.0) > threshold:
        summ = sample["summary"]
        parts.append(
            f"the {summ['paths']}-path sampled check finds more error in the {spec!r} closure than its "
            f"refinement {err.refinement!r} does (at least {w_s:.1%} in {where} against {w_ref:.1%}), so the "
            f"refinement underestimates it here, and the sample cannot rule out {summ['upper']:.1%} "
            f"({summ.get('upper_where', '')}), above error_threshold = {threshold:g}; closure='auto' (with tol=...) "
            f"returns a method certified to a tolerance"
        )
    if info.get("refinement_stopped") and not exact_everywhere:
        parts.append(info["refinement_stopped"])
    if parts:
        info["warning"] = "; ".join(parts)
    return err, info


def sampled_leg(summary: dict) -> str:
    """What the independent leg was, in words: the exact master-equation reference (its error
    is the difference itself), or a sample whose bound holds with confidence ``1 - SAMPLED_ALPHA``."""
    if summary.get("method") == "fsp":
        return "against the exact finite-state-projection solution of the master equation"
    return (f"a {summary['paths']}-path sampled check: at least this much with {1 - SAMPLED_ALPHA:.0%} "
            f"confidence")
