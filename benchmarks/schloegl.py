"""Every number and the figure of docs/bistable.md: the Schloegl model started at its unstable
point, its exact (FSP) bimodal distribution, every closure against it, and what each solve's
error estimate says.

    python benchmarks/schloegl.py    # writes docs/figures/schloegl.png and docs/figures/schloegl.json

Times are wall-clock seconds of one call on this (shared, 2-core) machine: a scale, not a benchmark.
"""

from __future__ import annotations

import json
import time
import warnings
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

import casmom  # noqa: E402
from casmom.reactions import ReactionNetwork  # noqa: E402

FIGURES = Path(__file__).resolve().parents[1] / "docs" / "figures"

#: Rates so that the rate equation k1 x(x-1) - k2 x(x-1)(x-2) + k3 - k4 x has its stable states
#: near 10 and 100 and its unstable one near 40: -k2 (x - 10)(x - 40)(x - 100) expanded.
SCHLOEGL = """
2 X -> 3 X, k1
3 X -> 2 X, k2
0 -> X, k3
X -> 0, k4
"""
PARAMS = {"k1": 0.15, "k2": 1e-3, "k3": 40.0, "k4": 5.4}
CLOSURES = ["linearized", "gaussian", "cumulant:3", "cumulant:4", "cumulant:6", "lognormal", "gamma"]
X0 = 40


def schloegl() -> ReactionNetwork:
    return ReactionNetwork.from_text(SCHLOEGL, params=PARAMS, name="schloegl")


def main():
    net = schloegl()
    t = np.linspace(0.0, 10.0, 21)
    t0 = time.perf_counter()
    exact = net.fsp(t, x0=[X0])
    fsp_seconds = time.perf_counter() - t0
    p = exact.marginal("X")
    x = np.arange(p.shape[1])
    report = {"fsp": {"states": exact.states, "bounds": list(exact.bounds), "seconds": fsp_seconds,
                      "lost_mass": float(exact.lost_mass[-1]), "attempts": exact.meta["attempts"],
                      "mean": exact.mean[:, 0].tolist(), "var": exact.cov[:, 0, 0].tolist(),
                      "p_below_40": p[:, :40].sum(axis=1).tolist(),
                      "modes": [[int(np.argmax(p[k, :40])), int(40 + np.argmax(p[k, 40:]))] for k in range(len(t))]},
              "closures": {}}
    sols = {}
    for c in CLOSURES:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            t0 = time.perf_counter()
            try:
                sol = casmom.propagate(net.cme(), t, mean0=[X0], cov0=0.0, closure=c)
            except casmom.IntegrationError as exc:
                report["closures"][c] = {"error": str(exc)}
                continue
            sec = time.perf_counter() - t0
        sols[c] = sol
        k = len(t) - 1
        true = np.abs(sol.cov[1:, 0, 0] / exact.cov[1:, 0, 0] - 1)
        report["closures"][c] = {
            "seconds": sec, "status": str(sol.status), "mean": float(sol.mean[k, 0]), "var": float(sol.cov[k, 0, 0]),
            "mean_rel_error": float(sol.mean[k, 0] / exact.mean[k, 0] - 1),
            "var_rel_error": float(sol.cov[k, 0, 0] / exact.cov[k, 0, 0] - 1),
            "true_worst_rel_var": float(true.max()),
            "estimate": None if sol.error is None else sol.error.worst_relative_variance,
            "error_estimate": {k_: v for k_, v in sol.meta["error_estimate"].items()
                               if isinstance(v, (str, float, int))},
        }
    t0 = time.perf_counter()
    ssa = net.ssa(t, x0=[X0], samples=500, seed=3)
    report["ssa_cost"] = {"samples": 500, "events": ssa.meta["events"], "seconds": time.perf_counter() - t0}
    (FIGURES / "schloegl.json").write_text(json.dumps(report, indent=1))

    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4.2))
    for k, style in ((1, ":"), (2, "-."), (4, "--"), (10, "-"), (20, "-")):
        ax1.plot(x, p[k], style, lw=1.6 if k < 20 else 2.4, label=f"t = {t[k]:g}")
    ax1.axvline(X0, color="grey", lw=0.8)
    ax1.set_xlim(0, 180)
    ax1.set_xlabel("molecules X")
    ax1.set_ylabel("P(X = x)  (finite state projection)")
    ax1.set_title(f"Schloegl from X(0) = {X0}: the exact distribution")
    ax1.legend()
    ax2.fill_between(t, exact.mean[:, 0] - exact.std[:, 0], exact.mean[:, 0] + exact.std[:, 0], color="0.85",
                     label="FSP mean ± sd")
    ax2.plot(t, exact.mean[:, 0], "k", lw=2.4, label="FSP mean")
    for c, sol in sols.items():
        ax2.plot(t, sol.mean[:, 0], lw=1.3, label=c)
    ax2.set_xlabel("t")
    ax2.set_ylabel("E[X]")
    ax2.set_title("every closure's mean against the exact one")
    ax2.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    fig.savefig(FIGURES / "schloegl.png", dpi=110)

    f = report["fsp"]
    print(f"FSP: {f['states']} states {f['bounds']}, {f['seconds']:.2f} s, lost mass {f['lost_mass']:.1e}; at t = 10 "
          f"mean {f['mean'][-1]:.2f}, var {f['var'][-1]:.1f}, P(X < 40) = {f['p_below_40'][-1]:.3f}, "
          f"modes {f['modes'][-1]}")
    c_ = report["ssa_cost"]
    print(f"SSA: {c_['samples']} paths, {c_['events']:,} events, {c_['seconds']:.1f} s")
    print("| closure | E[X] at t = 10 (error) | Var X at t = 10 (error) | true worst Var error | the estimate says "
          "| estimator |")
    print("|---|---|---|---|---|---|")
    for c, r in report["closures"].items():
        if "error" in r:
            print(f"| {c} | {r['error'][:160]} |")
            continue
        est = "—" if r["estimate"] is None else f"{100 * r['estimate']:.1f} %"
        e = r["error_estimate"]
        how = e.get("estimator", "") + (f" ({e['refinement']})" if e.get("refinement") else "")
        print(f"| {c} | {r['mean']:.2f} ({100 * r['mean_rel_error']:+.0f} %) | {r['var']:.1f} "
              f"({100 * r['var_rel_error']:+.0f} %) | {100 * r['true_worst_rel_var']:.0f} % | {est} | {how} |")


if __name__ == "__main__":
    main()
