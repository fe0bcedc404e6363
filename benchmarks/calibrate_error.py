"""Calibration of the default error estimate (refinement + sampled check) against the truth.

For each case and closure: ``propagate`` with its default estimate (``sol.error``, the larger
of the two legs), and the true worst relative variance error -- the same maximum over the
output times (t > t0) of ``|Var_closure - Var_ref| / max(|Var_closure|, |Var_ref|)`` over every
state variance and every ``Var U`` -- against

* the exact master equation (``network.fsp``, lost mass <= 1e-6) for the reaction networks, or
* a ``casmom.monte_carlo`` of ``--samples`` paths (default 10^5, seed 2026) at the case's step
  ``dt``, with the step-halving check: the same Monte Carlo at ``dt/2`` (another seed), its
  largest variance change in units of the combined standard error (printed: a value far above
  ~4 would mean the step biases the reference).

Criteria (issue 21): every case whose true worst variance error is above 5 % is flagged (the
estimate above 5 %, or a non-success status); no estimate is below a third of a true error above
5 %; no estimate exceeds a true error above 1 % by more than 10x.  A true error within 4 of the
reference's own relative standard errors of a variance is marked ``~`` (not resolved by it).

``--auto`` instead runs ``closure='auto'`` at tol = 0.01 and 0.05 on the cases issue 21 names,
with the method chosen, its true error, and the wall time against a 10^5-path Monte Carlo of
the same case in the same run.

    python benchmarks/calibrate_error.py [--samples 100000] [--only rigid-body ...] [--md table.md]
    python benchmarks/calibrate_error.py --auto
"""

from __future__ import annotations

import argparse
import sys
import time
import warnings
from pathlib import Path

import casadi as ca
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import machine_info, write_result  # noqa: E402
from reactions_fsp import dimerization  # noqa: E402
from schloegl import X0 as SCHLOEGL_X0  # noqa: E402
from schloegl import schloegl  # noqa: E402

import casmom  # noqa: E402
from casmom.models import MODELS, rigid_body  # noqa: E402
from casmom.models.rigid_body import PAPER_CASE  # noqa: E402


def oscillator(kind: str, q: float = 0.05) -> casmom.SDE:
    """The mixture benchmark's oscillators, velocity noise of intensity ``q``: Duffing (eps = 1,
    c = 0.1), damped pendulum (c = 0.1), Van der Pol (mu = 0.5)."""
    x = ca.SX.sym("x", 2)
    acc = {"duffing": -x[0] - x[0] ** 3 - 0.1 * x[1], "pendulum": -ca.sin(x[0]) - 0.1 * x[1],
           "vanderpol": 0.5 * (1 - x[0] ** 2) * x[1] - x[0]}[kind]
    return casmom.SDE(x, ca.vertcat(x[1], acc), ca.vertcat(0, 1), noise_cov=ca.SX(q), name=kind,
                      state_names=("x1", "x2"))


def cases() -> dict:
    """name -> (sde or network, t, mean0, cov0, reference: 'fsp' or the Monte Carlo step, closures)."""
    rb, tb, j2 = MODELS["rigid-body"], MODELS["two-body"], MODELS["two-body-j2"]
    t_rb = np.linspace(0.0, 100.0, 201)
    t20 = np.linspace(0.0, 20.0, 201)
    q10 = 10 * np.asarray(PAPER_CASE["Q"], float)
    return {
        "rigid-body": (rb.factory(), t_rb, rb.mean0, rb.cov0, 0.1,
                       ["gaussian", "cumulant:3", "cumulant:4", "cumulant:6"]),
        "rigid-body-10Q": (rigid_body(Q=q10), t_rb, rb.mean0, rb.cov0, 0.1,
                           ["gaussian", "cumulant:4", "cumulant:6", "mixture"]),
        "two-body": (tb.factory(), np.linspace(0.0, 10.0, 101), tb.mean0, tb.cov0, tb.mc_dt, ["gaussian"]),
        "two-body-j2": (j2.factory(), np.linspace(0.0, 10.0, 101), j2.mean0, j2.cov0, 0.002, ["gaussian"]),
        "duffing": (oscillator("duffing"), t20, np.array([2.0, 0.0]), 0.1 * np.eye(2), 0.005,
                    ["gaussian", "cumulant:4", "mixture"]),
        "pendulum": (oscillator("pendulum"), t20, np.array([2.0, 0.0]), 0.1 * np.eye(2), 0.005,
                     ["gaussian", "mixture"]),
        "vanderpol": (oscillator("vanderpol"), t20, np.array([1.0, 0.0]), 0.1 * np.eye(2), 0.005,
                      ["gaussian", "cumulant:4", "mixture"]),
        "dimerization": (dimerization(), np.linspace(0.0, 10.0, 11), np.array([5.0, 5.0]), 0.0, "fsp",
                         ["linearized", "gaussian", "cumulant:3", "cumulant:4", "lognormal", "gamma"]),
        "schloegl": (schloegl(), np.linspace(0.0, 10.0, 21), np.array([float(SCHLOEGL_X0)]), 0.0, "fsp",
                     ["gaussian", "cumulant:4", "cumulant:6", "lognormal", "gamma"]),
    }


def variance_series(res) -> dict[str, np.ndarray]:
    out = {f"Var {nm}": res.cov[:, i, i] for i, nm in enumerate(res.state_names)}
    out.update({f"Var {u}": inv.var for u, inv in getattr(res, "invariants", {}).items()})
    return out


def true_error(sol, ref) -> tuple[float, str]:
    """max over t > t0 (the times the closure reached) of |Var - Var_ref| / max(|Var|, |Var_ref|)."""
    refs = variance_series(ref)
    best, where, k = 0.0, "", len(sol.t)
    for label, v in variance_series(sol).items():
        if label not in refs:
            continue
        r = refs[label][1:k]
        rel = np.abs(v[1:k] - r) / np.maximum(np.abs(v[1:k]), np.abs(r))
        j = int(np.nanargmax(rel))
        if rel[j] > best:
            best, where = float(rel[j]), f"{label} at t = {sol.t[1 + j]:g}"
    return best, where


def reference(model, t, mean0, cov0, how, samples: int) -> tuple[object, dict]:
    """The exact FSP, or the Monte Carlo with its step-halving check."""
    t0 = time.perf_counter()
    if how == "fsp":
        ref = model.fsp(t, x0=mean0, tol=1e-6)
        return ref, {"kind": "fsp", "states": ref.states, "lost_mass": float(np.max(ref.lost_mass)),
                     "seconds": time.perf_counter() - t0, "rel_se": 0.0}
    ref = casmom.monte_carlo(model, t, mean0=mean0, cov0=cov0, samples=samples, seed=2026, dt=how)
    seconds = time.perf_counter() - t0
    half = casmom.monte_carlo(model, t, mean0=mean0, cov0=cov0, samples=samples, seed=2027, dt=how / 2)
    d = np.diagonal(ref.cov - half.cov, axis1=1, axis2=2)[1:]
    se = np.hypot(np.diagonal(ref.cov_se, axis1=1, axis2=2), np.diagonal(half.cov_se, axis1=1, axis2=2))[1:]
    halving = float(np.max(np.abs(d) / np.where(se > 0, se, np.inf)))
    rel_se = float(np.nanmax(np.diagonal(ref.cov_se, axis1=1, axis2=2)[1:] / np.diagonal(ref.cov, axis1=1, axis2=2)[1:]))
    return ref, {"kind": "monte_carlo", "samples": samples, "dt": how, "seconds": seconds,
                 "halving_z": halving, "rel_se": rel_se}


def solve(model, t, mean0, cov0, closure, **kw):
    sde = model.cme() if hasattr(model, "cme") else model
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        t0 = time.perf_counter()
        sol = casmom.propagate(sde, t, mean0=mean0, cov0=cov0, closure=closure, raise_on_failure=False, **kw)
        seconds = time.perf_counter() - t0
    flagged = sol.status != "success" or any(issubclass(w.category, casmom.ClosureErrorWarning) for w in caught)
    return sol, seconds, flagged


def calibrate(samples: int, only, md, skip=()) -> dict:
    rows = []
    for name, (model, t, mean0, cov0, how, closures) in cases().items():
        closures = [c for c in closures if c not in skip]
        if (only and name not in only) or not closures:
            continue
        ref, rinfo = reference(model, t, mean0, cov0, how, samples)
        print(f"# {name}: reference {rinfo}", flush=True)
        for closure in closures:
            sol, seconds, flagged = solve(model, t, mean0, cov0, closure)
            true, where = true_error(sol, ref)
            e = sol.error
            est = e.worst_relative_variance if e is not None else float("nan")
            info = sol.meta.get("error_estimate", {})
            ok_flag = flagged or true <= 0.05
            ok_third = not (true > 0.05) or est >= true / 3 or sol.status != "success"
            ok_ratio = not (true > 0.01 and est > 10 * true)
            row = {"case": name, "closure": closure, "status": str(sol.status), "t_reached": float(sol.t[-1]),
                   "estimate": est, "decided_by": None if e is None else e.decided_by,
                   "refinement": info.get("refinement"), "refinement_worst": info.get("refinement_worst"),
                   "sampled_worst": info.get("sampled_worst"),
                   "sampled": None if e is None or not e.sampled else
                   {k: e.sampled.get(k) for k in ("method", "paths", "detectable", "seconds")},
                   "note": info.get("note"), "true": true, "true_where": where,
                   "resolved": true > 4 * rinfo["rel_se"], "flagged": flagged,
                   "ok_flag": ok_flag, "ok_third": ok_third, "ok_ratio": ok_ratio, "seconds": seconds,
                   "reference": rinfo}
            rows.append(row)
            print(f"{name:15s} {closure:11s} estimate {est:7.2%} ({row['decided_by']}) true {true:7.2%}"
                  f"{'' if row['resolved'] else '~'} flagged {'yes' if flagged else 'no '} "
                  f"{'ok' if ok_flag and ok_third and ok_ratio else 'MISS'}  {seconds:6.2f} s  {sol.status}",
                  flush=True)
    result = {"machine": machine_info(), "samples": samples, "rows": rows,
              "all_flagged": all(r["ok_flag"] for r in rows), "none_below_a_third": all(r["ok_third"] for r in rows),
              "none_above_10x": all(r["ok_ratio"] for r in rows)}
    if md:
        lines = ["| case | closure | estimate (decided by) | refinement | sampled | true (reference) | flagged | "
                 "criteria | solve + estimate |", "|---|---|---|---|---|---|---|---|---|"]
        for r in rows:
            ref = r["reference"]
            kind = "FSP" if ref["kind"] == "fsp" else f"MC {ref['samples']:.0e}, halving {ref['halving_z']:.1f} s.e."
            sam = "-" if r["sampled_worst"] is None else f"{r['sampled_worst']:.1%} ({r['sampled']['method']})"
            rf = "-" if r["refinement_worst"] is None else f"{r['refinement_worst']:.1%} ({r['refinement']})"
            status = "" if r["status"] == "success" else f" ({r['status']} at t = {r['t_reached']:g})"
            ok = "ok" if r["ok_flag"] and r["ok_third"] and r["ok_ratio"] else "MISS"
            lines.append(f"| {r['case']} | `{r['closure']}`{status} | {r['estimate']:.1%} ({r['decided_by']}) | {rf} "
                         f"| {sam} | {r['true']:.1%}{'' if r['resolved'] else ' ~'} ({r['true_where']}; {kind}) | "
                         f"{'yes' if r['flagged'] else 'no'} | {ok} | {r['seconds']:.2g} s |")
        Path(md).write_text("\n".join(lines) + "\n")
        print(f"wrote {md}")
    # a partial run (--only, --skip) is written beside the full table, never over it
    part = [*(only or ()), *(f"no-{c}" for c in skip)]
    path = write_result("_".join(["calibrate_error", *part]), result)
    print(f"wrote {path}; every >5% case flagged: {result['all_flagged']}; none below a third: "
          f"{result['none_below_a_third']}; none above 10x: {result['none_above_10x']}")
    return result


AUTO_CASES = ("rigid-body", "rigid-body-10Q", "two-body", "pendulum", "duffing", "dimerization")


def auto_table(samples: int, only) -> dict:
    rows = []
    for name, (model, t, mean0, cov0, how, _) in cases().items():
        if name not in AUTO_CASES or (only and name not in only):
            continue
        ref, rinfo = reference(model, t, mean0, cov0, how, samples)
        mc_seconds = rinfo["seconds"]
        if rinfo["kind"] == "fsp":  # the Monte Carlo a user would run instead: the SSA of that many paths
            t0 = time.perf_counter()
            model.ssa(t, x0=mean0, samples=samples, seed=2026)
            mc_seconds = time.perf_counter() - t0
        for tol in (0.05, 0.01):
            sol, seconds, _ = solve(model, t, mean0, cov0, "auto", tol=tol)
            true, where = true_error(sol, ref)
            auto = sol.meta["auto"]
            rows.append({"case": name, "tol": tol, "chosen": auto["chosen"], "best": auto.get("best"),
                         "status": str(sol.status), "estimate": sol.error.worst_relative_variance,
                         "true": true, "true_where": where, "seconds": seconds, "mc_seconds": mc_seconds,
                         "mc": "SSA" if rinfo["kind"] == "fsp" else "monte_carlo", "tried": auto["tried"]})
            r = rows[-1]
            print(f"{name:15s} tol {tol:<5g} chose {str(r['chosen']):12s} ({r['status']}) estimate {r['estimate']:7.2%}"
                  f" true {true:7.2%}  {seconds:7.2f} s  vs {samples}-path {r['mc']} {mc_seconds:7.2f} s", flush=True)
    result = {"machine": machine_info(), "samples": samples, "rows": rows}
    path = write_result("auto", result)
    print(f"wrote {path}")
    return result


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=100_000, help="Monte Carlo paths of the reference")
    ap.add_argument("--only", nargs="*", default=None, help="case names")
    ap.add_argument("--md", default=None, help="also write the table as markdown to this file")
    ap.add_argument("--auto", action="store_true", help="the closure='auto' table instead")
    ap.add_argument("--skip", nargs="*", default=(), help="closures not to run (e.g. mixture)")
    a = ap.parse_args()
    if a.auto:
        auto_table(a.samples, a.only)
    else:
        calibrate(a.samples, a.only, a.md, a.skip)
