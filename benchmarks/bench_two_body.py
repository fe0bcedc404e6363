"""Two-body moment ODE per sigma-point rule: points, build and solve time, accuracy; and the
Monte Carlo of the same study, timed in the same run.

    python benchmarks/bench_two_body.py [--repeat 3] [--reference gh4|gh5] [--mc-samples 100000] [--quick]

For each closure: the number of sigma points (n = 6), the size of the right-hand side
(CasADi instructions), the build time (``MomentSystem``), the first solve (CVODES
integrator construction + solve) and the best-of-``repeat`` solve of the default case
(t = 0..10, 201 outputs, ``Cvodes()`` defaults), and the largest deviation from the
reference closure (tensor Gauss-Hermite, ``--reference``) -- the rule's quadrature
error, not the closure's (that one is measured against Monte Carlo in
examples/two_body_study.py).  Deviations are relative to each series' scale
(max_t |a - b| / max_t |b|, the worst entry for mean and cov).
The Monte Carlo baseline: ``--mc-samples`` paths at dt = 0.0015625 (the study's step).
Writes results/two_body.json.
"""

from __future__ import annotations

import argparse
import sys
import time
import warnings
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import timeit_best, write_result  # noqa: E402

import casmom  # noqa: E402
from casmom.closures import resolve_closure  # noqa: E402
from casmom.models import MODELS, two_body  # noqa: E402
from casmom.montecarlo import monte_carlo  # noqa: E402

#: The validation study's Monte Carlo step (examples/two_body_study.py): its orbit error is
#: below 0.3 standard errors of the mean at 10^5 paths.
DT_MC = 0.0015625
CLOSURES = ["linearized", "gaussian:sr3", "gaussian:ut", "gaussian:ut(kappa=-3)", "gaussian:fifth", "gaussian:gh3"]


def _series(sol) -> dict:
    return {"mean": sol.mean, "cov": sol.cov, "E[h]": sol.invariants["h"].mean, "Var h": sol.invariants["h"].var,
            "Var E": sol.invariants["E"].var}


def _deviation(a: dict, b: dict) -> dict:
    out = {}
    for k in a:
        x, y = a[k].reshape(a[k].shape[0], -1), b[k].reshape(b[k].shape[0], -1)
        scale = np.maximum(np.abs(y).max(axis=0), 1e-300)
        out[k] = float((np.abs(x - y).max(axis=0) / scale).max())
    return out


def bench(name: str, sde, t, case, repeat: int) -> tuple[dict, dict]:
    closure = resolve_closure(name)
    rule = getattr(closure, "rule", None)
    tic = time.perf_counter()
    system = casmom.MomentSystem(sde, closure)
    build = time.perf_counter() - tic
    tic = time.perf_counter()
    sol = casmom.propagate(system, t, mean0=case.mean0, cov0=case.cov0)
    first = time.perf_counter() - tic
    solve = timeit_best(lambda: casmom.propagate(system, t, mean0=case.mean0, cov0=case.cov0), repeat=repeat)
    row = {
        "closure": name,
        "points": rule.num_points(6) if rule is not None else 1,
        "degree": rule.degree if rule is not None else None,
        "rhs_instructions": int(system.rhs.n_instructions()),
        "build_s": build,
        "first_solve_s": first,
        "solve_ms": 1e3 * solve,
        "status": sol.status,
    }
    return row, _series(sol)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--reference", default="gh4", help="reference rule: gh4 (4096 points) or gh5 (15625, ~2 min)")
    ap.add_argument("--mc-samples", type=int, default=100_000)
    ap.add_argument("--quick", action="store_true", help="no reference, 10^4 Monte Carlo paths")
    a = ap.parse_args()
    warnings.filterwarnings("ignore", message="invariant 'E' is not a polynomial")
    case = MODELS["two-body"]
    sde = two_body()
    t = np.linspace(0.0, case.t_final, int(round(case.t_final / case.dt_out)) + 1)
    extra = ["gaussian:gh4"] if a.reference == "gh5" else []  # shows the reference has converged
    names = CLOSURES + ([] if a.quick else [*extra, f"gaussian:{a.reference}"])
    rows, series = [], {}
    for name in names:
        row, ser = bench(name, sde, t, case, a.repeat if "gh4" not in name and "gh5" not in name else 1)
        rows.append(row)
        series[name] = ser
        print(f"{name:24s} {row['points']:6d} points  rhs {row['rhs_instructions']:8d} instr  "
              f"build {row['build_s']:6.2f} s  first solve {row['first_solve_s']:6.2f} s  "
              f"solve {row['solve_ms']:8.1f} ms", flush=True)
    if not a.quick:
        ref = series[names[-1]]
        for row in rows[:-1]:
            row["deviation_from_reference"] = _deviation(series[row["closure"]], ref)
            d = row["deviation_from_reference"]
            print(f"{row['closure']:24s} vs {a.reference}: " + "  ".join(f"{k} {v:.1e}" for k, v in d.items()))
    samples = 10_000 if a.quick else a.mc_samples
    tic = time.perf_counter()
    mc = monte_carlo(sde, t, mean0=case.mean0, cov0=case.cov0, samples=samples, seed=0, dt=DT_MC)
    mc_s = time.perf_counter() - tic
    fifth = next(r for r in rows if r["closure"] == "gaussian:fifth")
    print(f"Monte Carlo {samples} paths, dt = {DT_MC} ({round(case.t_final / DT_MC)} steps): {mc_s:.1f} s "
          f"({mc.status}); "
          f"= {mc_s / (1e-3 * fifth['solve_ms']):.0f} x a fifth-degree closure solve, "
          f"{mc_s / (fifth['build_s'] + fifth['first_solve_s']):.0f} x its build + first solve")
    path = write_result("two_body", {
        "case": "two-body default (casmom run two-body), t = 0..10, 201 outputs, Cvodes() defaults",
        "reference": None if a.quick else names[-1],
        "closures": rows,
        "monte_carlo": {"samples": samples, "dt": DT_MC, "seconds": mc_s, "status": mc.status},
        "ratios": {
            "mc_over_fifth_solve": mc_s / (1e-3 * fifth["solve_ms"]),
            "mc_over_fifth_build_and_first_solve": mc_s / (fifth["build_s"] + fifth["first_solve_s"]),
        },
    })
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
