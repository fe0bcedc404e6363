"""Every number of docs/reactions.md's exact-reference sections: the finite state projection
against closed forms and its cost, the dimerization network's closures and SSA against it, and
the autorepressor (a Hill propensity) with cumulant:3/4/6 against it.

    python benchmarks/reactions_fsp.py        # writes docs/figures/reactions_fsp.json, prints the tables

Times are wall-clock seconds of one call on this (shared, 2-core) machine: a scale, not a benchmark.
"""

from __future__ import annotations

import json
import sys
import time
import warnings
from pathlib import Path

import casadi as ca
import numpy as np
from scipy.stats import poisson

import casmom
from casmom import Param
from casmom.reactions import Reaction, ReactionNetwork

OUT = Path(__file__).resolve().parents[1] / "docs" / "figures" / "reactions_fsp.json"

DIMER_TEXT = """
2 A -> B, k1
B -> 2 A, k2
0 -> A, k3
A -> 0, k4
"""
DIMER_PARAMS = {"k1": 0.05, "k2": 0.2, "k3": 4.0, "k4": 0.1}
CLOSURES = ["linearized", "gaussian", "cumulant:3", "cumulant:4", "cumulant:6", "lognormal", "gamma"]


def dimerization() -> ReactionNetwork:
    return ReactionNetwork.from_text(DIMER_TEXT, params=DIMER_PARAMS, name="dimerization")


def autorepressor(a=6.0, kd=1.0, g=0.1) -> ReactionNetwork:
    """0 -> P at a / (1 + (P / Kd)^2) (negative autoregulation), P -> 0 at g P."""
    prm = [Param("a", ca.SX.sym("a"), a), Param("Kd", ca.SX.sym("Kd"), kd), Param("g", ca.SX.sym("g"), g)]
    return ReactionNetwork(
        ["P"], [Reaction({}, {"P": 1}, None, propensity=lambda s, p: p["a"] / (1 + (s["P"] / p["Kd"]) ** 2),
                         name="repressed birth"), Reaction({"P": 1}, {}, "g")],
        params=prm, name="autorepressor")


def timed(fn):
    t0 = time.perf_counter()
    out = fn()
    return out, time.perf_counter() - t0


def closed_forms() -> dict:
    bd = ReactionNetwork.from_text("0 -> X, k\nX -> 0, g", params={"k": 10.0, "g": 1.0})
    t = np.linspace(0.0, 4.0, 41)
    res, sec = timed(lambda: bd.fsp(t, x0=[0]))
    lam = 10.0 * (1 - np.exp(-t))
    m = res.marginal("X")
    l1 = max(np.abs(m[k] - poisson.pmf(np.arange(m.shape[1]), lam[k])).sum() for k in range(1, len(t)))
    return {"birth_death": {"states": res.states, "bounds": list(res.bounds), "seconds": sec,
                            "lost_mass": float(res.lost_mass[-1]), "l1_error_vs_poisson": float(l1),
                            "mean_rel_error": float(np.max(np.abs(res.mean[1:, 0] / lam[1:] - 1))),
                            "var_rel_error": float(np.max(np.abs(res.cov[1:, 0, 0] / lam[1:] - 1))),
                            "method": res.meta["method"]}}


def dimer_table(samples: int) -> dict:
    net = dimerization()
    t = np.linspace(0.0, 10.0, 11)
    exact, sec = timed(lambda: net.fsp(t, x0=[5, 5]))
    ssa, ssa_sec = timed(lambda: net.ssa(t, x0=[5, 5], samples=samples, seed=7))
    vx = np.diag(exact.cov[-1])
    out = {"fsp": {"states": exact.states, "bounds": list(exact.bounds), "seconds": sec,
                   "lost_mass": float(exact.lost_mass[-1]), "mean": exact.mean[-1].tolist(), "var": vx.tolist(),
                   "attempts": exact.meta["attempts"]},
           "ssa": {"samples": samples, "seconds": ssa_sec, "var_rel_error": (np.diag(ssa.cov[-1]) / vx - 1).tolist(),
                   "var_rel_se": (np.diag(ssa.cov_se[-1]) / vx).tolist(),
                   "mean_rel_error": (ssa.mean[-1] / exact.mean[-1] - 1).tolist()},
           "closures": {}}
    for c in CLOSURES:  # from the deterministic start cov0 = 0
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            sol, s = timed(lambda c=c: casmom.propagate(net.cme(), t, mean0=[5, 5], cov0=0.0, closure=c))
        out["closures"][c] = {
            "seconds": s, "status": str(sol.status),
            "var_rel_error": (np.diag(sol.cov[-1]) / vx - 1).tolist(),
            "mean_rel_error": (sol.mean[-1] / exact.mean[-1] - 1).tolist(),
            "estimate": None if sol.error is None else sol.error.worst_relative_variance,
            "estimator": sol.meta["error_estimate"].get("estimator"),
            "true_worst_rel_var": float(np.max(np.abs(np.diagonal(sol.cov, axis1=1, axis2=2)[1:]
                                                       / np.diagonal(exact.cov, axis1=1, axis2=2)[1:] - 1))),
        }
    # from zero counts
    zero = net.fsp(t, x0=[0, 0])
    out["from_zero"] = {"fsp_var": np.diag(zero.cov[-1]).tolist()}
    for c in ("gamma", "lognormal", "cumulant:4"):
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                sol = casmom.propagate(net.cme(), t, mean0=[0, 0], cov0=0.0, closure=c)
            out["from_zero"][c] = {"var_rel_error": (np.diag(sol.cov[-1]) / np.diag(zero.cov[-1]) - 1).tolist()}
        except casmom.IntegrationError as exc:
            out["from_zero"][c] = {"error": str(exc)}
    return out


def hill_table() -> dict:
    net = autorepressor()
    t = np.linspace(0.0, 20.0, 41)
    at = {5.0: 10, 10.0: 20, 20.0: 40}
    exact, sec = timed(lambda: net.fsp(t, x0=[0], tol=1e-10))
    out = {"fsp": {"states": exact.states, "seconds": sec, "lost_mass": float(exact.lost_mass[-1]),
                   "mean": {str(k): float(exact.mean[i, 0]) for k, i in at.items()},
                   "var": {str(k): float(exact.cov[i, 0, 0]) for k, i in at.items()}},
           "closures": {}}
    for c in ["linearized", "gaussian", "cumulant:3", "cumulant:4", "cumulant:6", "gamma", "lognormal"]:
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                sol, s = timed(lambda c=c: casmom.propagate(net.cme(), t, mean0=[0], cov0=0.0, closure=c))
            true = sol.cov[1:, 0, 0] / exact.cov[1:, 0, 0] - 1
            out["closures"][c] = {
                "seconds": s,
                "var_rel_error": {str(k): float(sol.cov[i, 0, 0] / exact.cov[i, 0, 0] - 1) for k, i in at.items()},
                "var_rel_error_t0.5": float(true[0]), "true_worst_rel_var": float(np.abs(true).max()),
                "estimate": None if sol.error is None else sol.error.worst_relative_variance,
                "estimate_valid_until": None if sol.error is None else sol.error.valid_until,
                "rule": sol.meta["equations"]["cov[P,P]"]["rule"]}
        except casmom.IntegrationError as exc:
            out["closures"][c] = {"error": str(exc)[:300]}
    return out


def main(argv=None):
    samples = 20_000 if "--quick" not in (argv or sys.argv[1:]) else 4000
    report = {"closed_forms": closed_forms(), "dimerization": dimer_table(samples), "autorepressor": hill_table()}
    OUT.write_text(json.dumps(report, indent=1))
    d = report["dimerization"]
    f = d["fsp"]
    print(f"dimerization FSP: {f['states']} states {f['bounds']}, {f['seconds']:.2f} s, lost mass "
          f"{f['lost_mass']:.1e}; mean {np.round(f['mean'], 3)}, var {np.round(f['var'], 3)}")
    print("| closure | solve | Var A: error | Var B: error | means: error | estimate (worst rel. Var) |")
    print("|---|---|---|---|---|---|")
    for c, r in d["closures"].items():
        va, vb = (100 * v for v in r["var_rel_error"])
        ma, mb = (100 * v for v in r["mean_rel_error"])
        est = "—" if r["estimate"] is None else f"{100 * r['estimate']:.1f} %"
        print(f"| {c} | {r['seconds']:.2f} s | {va:+.2f} % | {vb:+.2f} % | {ma:+.2f} %, {mb:+.2f} % | {est} |")
    s = d["ssa"]
    err, se = s["var_rel_error"], s["var_rel_se"]
    print(f"| SSA, {s['samples']:,} paths | {s['seconds']:.2f} s | {100 * err[0]:+.2f} % (± {100 * se[0]:.2f}) | "
          f"{100 * err[1]:+.2f} % (± {100 * se[1]:.2f}) | {100 * s['mean_rel_error'][0]:+.2f} %, "
          f"{100 * s['mean_rel_error'][1]:+.2f} % | |")
    print("from zero counts:", json.dumps(d["from_zero"])[:600])
    h = report["autorepressor"]
    f = h["fsp"]
    print(f"autorepressor FSP: {f['states']} states, {f['seconds']:.2f} s, lost {f['lost_mass']:.1e}, var {f['var']}")
    print("| closure | Var P: error at t = 5 | t = 10 | t = 20 | rule | at t = 0.5 | worst | "
          "estimate (valid until) |")
    print("|---|---|---|---|---|---|---|---|")
    for c, r in h["closures"].items():
        if "error" in r:
            print(f"| {c} | {r['error'][:120]} |")
            continue
        e = r["var_rel_error"]
        est = "—" if r["estimate"] is None else f"{100 * r['estimate']:.2f} % ({r['estimate_valid_until']:g})"
        print(f"| {c} | {100 * e['5.0']:+.3f} % | {100 * e['10.0']:+.3f} % | {100 * e['20.0']:+.3f} % | {r['rule']} | "
              f"{100 * r['var_rel_error_t0.5']:+.2f} % | {100 * r['true_worst_rel_var']:.2f} % | {est} |")
    print("closed forms:", json.dumps(report["closed_forms"]))


if __name__ == "__main__":
    main()
