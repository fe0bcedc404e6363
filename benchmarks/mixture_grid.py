"""Does the mixture's answer depend on where the user looks at it? Output grids of 0.05, 0.1, 1.0.

The issue-22 case: Duffing (eps = 1, c = 0.1, Q = 0.05, X0 ~ N((2, 0), 0.1 I)), t = 0..20,
``closure=casmom.Mixture()`` (defaults). For each solver -- the default ``Cvodes()``
(rtol 1e-10) and the benchmarks' ``Cvodes(rtol=1e-7, atol=1e-13, compiled=True)`` -- the
mixture on the three grids; reported at t = 5, 10, 15, 20: the largest relative difference of
a state variance against the 0.1 grid, the number of tests, splits and merges per grid, and
the integration tolerance's own effect on the answer (the 0.1 grid at rtol 1e-7 against the
same at rtol 1e-10). The grid changes where CVODES restarts, an effect of the order of the
tolerance; the split and merge decisions amplify it when it flips one of them.

    python benchmarks/mixture_grid.py            # writes results/mixture_grid.json
"""

from __future__ import annotations

import sys
import time
import warnings
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import machine_info, write_result  # noqa: E402
from mixture_accuracy import SOLVER, load, oscillator  # noqa: E402

import casmom  # noqa: E402

REPORT = (5.0, 10.0, 15.0, 20.0)
GRIDS = (0.05, 0.1, 1.0)


def solve(sde, dt, solver):
    t = np.round(np.arange(0.0, 20.0 + dt / 2, dt), 12)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        t0 = time.perf_counter()
        sol = casmom.propagate(sde, t, mean0=[2.0, 0.0], cov0=0.1 * np.eye(2), closure=casmom.Mixture(),
                               solver=solver, error_estimate=False)
        seconds = time.perf_counter() - t0
    k = [int(np.argmin(np.abs(t - x))) for x in REPORT]
    mx = sol.meta["mixture"]
    return dict(var=np.diagonal(sol.cov[k], axis1=1, axis2=2), mean=sol.mean[k], seconds=seconds,
                tests=mx.get("tests"), splits=mx["splits"], merges=mx.get("merges"))


def main():
    sde = oscillator("duffing")
    out = {"load_before": load(), "solvers": {}}
    runs = {}
    for label, solver in (("Cvodes()", casmom.Cvodes()), ("Cvodes(rtol=1e-7, compiled)", SOLVER)):
        solve(sde, 1.0, solver)  # warm-up: compiles what the solver compiles
        runs[label] = {dt: solve(sde, dt, solver) for dt in GRIDS}
        ref = runs[label][0.1]
        rows = {}
        for dt, r in runs[label].items():
            rel = np.abs(r["var"] / ref["var"] - 1).max(axis=1)
            rows[str(dt)] = dict(max_rel_var_diff=rel.tolist(), tests=r["tests"], splits=r["splits"],
                                 merges=r["merges"], seconds=r["seconds"])
            print(f"{label:28s} grid {dt:5.2f}: vs 0.1 at t = {REPORT}: "
                  + " ".join(f"{100 * x:.2e} %" for x in rel)
                  + f"  ({r['tests']} tests, {r['splits']} split times, {r['merges']} merges, {r['seconds']:.1f} s)")
        out["solvers"][label] = rows
    a, b = runs["Cvodes(rtol=1e-7, compiled)"][0.1], runs["Cvodes()"][0.1]
    tol = np.abs(a["var"] / b["var"] - 1).max(axis=1)
    out["tolerance_effect"] = tol.tolist()
    print("the tolerance's own effect (grid 0.1, rtol 1e-7 vs 1e-10): " + " ".join(f"{100 * x:.2e} %" for x in tol))
    out["load_after"] = load()
    write_result("mixture_grid", {**out, "machine": machine_info()})


if __name__ == "__main__":
    main()
