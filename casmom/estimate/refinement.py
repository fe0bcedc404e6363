r"""The refinement leg of the estimate: the closure's refinement built once per system, and the
comparison of two solves moment by moment, $|m_{\text{refined}} - m_{\text{closure}}|$, with
the worst relative variance error and where it is reached."""

from __future__ import annotations

import warnings

import numpy as np

from ..closures import resolve_closure
from ..moments import MomentSystem, make_system
from ..solution import ErrorEstimate, InvariantError, Run

__all__ = ["refined_system", "estimator_of", "exact_estimate", "compare", "worst_relative_variance"]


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
