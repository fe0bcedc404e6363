"""Cumulant closure: build and solve time against the order K and the state dimension n,
beside the Monte Carlo time needed for the same accuracy.

    python benchmarks/bench_cumulant.py [--mc-samples 200000] [--quick] [--cases rigid-body,lorenz96]

Cases
    rigid body (n = 3, the paper's case, t = 0..100 s, 1001 output times), K = 2..6;
    a 6-state Lorenz-96-type quadratic system with additive noise (below), K = 2..4;
    build only: the same system for n = 4, 6, 8 and K = 2..4.

Measured (best of ``--repeat``, seconds)
    build: ``make_system(sde, 'cumulant:K')`` (symbolic construction and casadi Functions);
    first solve: ``propagate`` including CVODES integrator creation (cached afterwards);
    solve: ``propagate`` with the cached integrator and the solver of :func:`cumulant_solver`
    (compiled right-hand side, tolerances from the closure's error: the rule is there), beside
    ``Cvodes()``'s default solve; the integration error of each against a rtol = 1e-12 solve;
    baseline: the Gaussian closure's ``MomentSystem`` (casmom's other code path) solved in
    the same process; ratios are reported against it.
Accuracy and Monte Carlo
    One seeded Monte Carlo run per case (``casmom.montecarlo``, weak order 2) gives the cost
    per path; the accuracy reference is that run, or for the rigid body the 10^6-path
    reference of the convergence study (docs/figures/closure_convergence.json) when present.
    For each K the
    largest relative error of a state variance at the last time (of the closure: from the
    rtol = 1e-12 solve), and the number of paths a Monte Carlo needs for its standard error to
    equal that error, ``N = (s/err)^2`` with
    ``s`` the reference's relative standard error per path; its time from the reference's
    measured cost per path.  An error below two reference standard errors is unresolved:
    then ``err`` is replaced by that bound and the Monte Carlo time is a lower bound.  Both
    counts are kept (``counts``): against the recorded reference and against this run's.

Writes ``benchmarks/results/cumulant.json``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import casadi as ca
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import machine_info, timeit_best, write_result  # noqa: E402

import casmom  # noqa: E402
from casmom.closures.cumulant import CumulantClosure  # noqa: E402
from casmom.models import MODELS, rigid_body  # noqa: E402
from casmom.moments import make_system  # noqa: E402
from casmom.montecarlo import monte_carlo  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
RECORDED = ROOT / "docs" / "figures" / "closure_convergence.json"


def lorenz96(n: int = 6) -> casmom.SDE:
    """``dx_i = ((x_{i+1} - x_{i-2}) x_{i-1} - x_i + F) dt + s dB_i`` (indices mod n): quadratic,
    energy-conserving advection, linear damping; the fixed point ``x = F`` is stable for F < 1."""
    x = ca.SX.sym("x", n)
    F = ca.SX.sym("F")
    s = ca.SX.sym("s")
    f = ca.vertcat(*[(x[(i + 1) % n] - x[(i - 2) % n]) * x[(i - 1) % n] - x[i] + F for i in range(n)])
    return casmom.SDE(
        x,
        f,
        s * ca.SX.eye(n),
        params=(casmom.Param("F", F, 0.5), casmom.Param("s", s, 0.6, nonnegative=True)),
        state_names=tuple(f"x{i + 1}" for i in range(n)),
        name="lorenz96",
    )


def case_setup(name: str):
    if name == "rigid-body":
        c = MODELS["rigid-body"]
        return rigid_body, c.mean0, c.cov0, np.round(np.arange(0.0, 100.0 + 1e-9, 0.1), 10), 0.1
    mean0 = 0.5 + 0.1 * np.arange(6)
    return lorenz96, mean0, 0.01 * np.eye(6), np.round(np.arange(0.0, 10.0 + 1e-9, 0.05), 10), 0.01


def mc_reference(factory, mean0, cov0, t, samples, dt, seed=11):
    t_mc = np.array([t[0], t[-1]])
    t0 = time.perf_counter()
    mc = monte_carlo(factory(), t_mc, mean0=mean0, cov0=cov0, samples=samples, seed=seed, dt=dt)
    wall = time.perf_counter() - t0
    var = np.diagonal(mc.cov[-1])
    se = np.diagonal(mc.cov_se[-1])
    return {
        "samples": samples,
        "dt": dt,
        "wall_s": wall,
        "s_per_path": wall / samples,
        "var": var.tolist(),
        "var_se": se.tolist(),
    }


def mc_cost_per_path(factory, mean0, cov0, t, dt, samples: int, repeat: int = 3) -> float:
    """Seconds per path of the Monte Carlo (same scheme, step and horizon as the reference run),
    best of ``repeat`` runs of ``samples`` paths: timed like the solves (best of several), so a
    load spike on the shared machine cannot inflate the Monte Carlo side of the ratio."""
    t_mc = np.array([t[0], t[-1]])
    best = np.inf
    for k in range(repeat):
        t0 = time.perf_counter()
        monte_carlo(factory(), t_mc, mean0=mean0, cov0=cov0, samples=samples, seed=100 + k, dt=dt)
        best = min(best, time.perf_counter() - t0)
    return best / samples


def recorded_reference(path: Path, t_final: float) -> dict | None:
    """The convergence study's reference (examples/closure_convergence.py, paper case Q x 1),
    if it was run with this final time: far more paths than this benchmark can afford."""
    if not path.exists():
        return None
    data = json.loads(path.read_text())
    res = next((r for r in data["results"] if r["q_scale"] == 1.0), None)
    if res is None or abs(res["t"][-1] - t_final) > 1e-9:
        return None
    ref = res["reference"]
    return {
        "source": str(path.relative_to(ROOT)),
        "samples": ref["samples"],
        "dt": ref["dt"],
        "var": ref["var"][-1],
        "var_se": ref["var_se"][-1],
    }


TIGHT = casmom.Cvodes(rtol=1e-12, atol=1e-20)


def cumulant_solver(closure_error: float, K: int, var_scale: float) -> casmom.Cvodes:
    """The solver of the cumulant solve: :meth:`CumulantClosure.solver_settings` (the rule --
    integration error below 1 % of the closure's own -- is stated there)."""
    return casmom.Cvodes(**CumulantClosure(K).solver_settings(closure_error, var_scale))


def _paths_needed(err: np.ndarray, var_ref: np.ndarray, se_ref: np.ndarray, samples: int) -> tuple[float, bool, float]:
    """Paths a Monte Carlo needs for its variance standard error to equal the closure's worst
    variance error: ``N = (s / err)^2`` with ``s`` the reference's relative standard error per
    path; an error below two reference standard errors is unresolved (bound used instead)."""
    rel_se_per_path = float(np.max(se_ref / var_ref) * np.sqrt(samples))
    worst = float(np.max(np.abs(err)))
    resolved = bool(np.any(np.abs(err) > 2 * se_ref / var_ref))
    used = worst if resolved else float(np.max(2 * se_ref / var_ref))
    return (rel_se_per_path / used) ** 2, resolved, worst


def bench_case(name: str, orders, repeat: int, mc_samples: int) -> dict:
    factory, mean0, cov0, t, mc_dt = case_setup(name)
    kw = dict(mean0=mean0, cov0=cov0)
    timing = mc_reference(factory, mean0, cov0, t, mc_samples, mc_dt)
    recorded = recorded_reference(RECORDED, float(t[-1])) if name == "rigid-body" else None
    # Two counts of the accuracy: against the recorded large reference when there is one, and
    # against this run's own Monte Carlo.  The Monte Carlo cost per path is always measured here.
    this_run = {"source": "this benchmark's run", **{k: timing[k] for k in ("samples", "dt", "var", "var_se")}}
    refs = {"recorded": recorded, "this_run": this_run} if recorded else {"this_run": this_run}
    ref = refs.get("recorded") or this_run

    g = make_system(factory(), "gaussian")
    gsol = casmom.propagate(g, t, **kw)
    var_scale = float(np.max(np.diagonal(gsol.cov, axis1=1, axis2=2)))
    base = timeit_best(lambda: casmom.propagate(g, t, **kw), repeat=repeat)
    rows = []
    for K in orders:
        build = timeit_best(lambda K=K: make_system(factory(), f"cumulant:{K}"), repeat=max(1, repeat // 2))
        system = make_system(factory(), f"cumulant:{K}")
        t0 = time.perf_counter()
        sol_default = casmom.propagate(system, t, **kw, raise_on_failure=False)
        first = time.perf_counter() - t0
        solve_default = timeit_best(
            lambda s=system: casmom.propagate(s, t, **kw, raise_on_failure=False), repeat=repeat
        )
        tight = casmom.propagate(system, t, **kw, solver=TIGHT, raise_on_failure=False)
        var_tight = np.diagonal(tight.cov[-1])
        counts = {}
        for key, r in refs.items():
            var_ref, se_ref = np.array(r["var"]), np.array(r["var_se"])
            n_eq, resolved, worst = _paths_needed(var_tight / var_ref - 1, var_ref, se_ref, r["samples"])
            counts[key] = {"max_rel_err_var": worst, "error_resolved": resolved, "mc_paths_same_accuracy": n_eq,
                           "mc_time_same_accuracy_s": n_eq * timing["s_per_path"]}
        main = counts["recorded" if "recorded" in counts else "this_run"]
        solver = cumulant_solver(main["max_rel_err_var"], K, var_scale)
        sol = casmom.propagate(system, t, **kw, solver=solver, raise_on_failure=False)
        int_err = float(np.max(np.abs(np.diagonal(sol.cov[-1]) / var_tight - 1)))
        default_err = float(np.max(np.abs(np.diagonal(sol_default.cov[-1]) / var_tight - 1)))
        solve = timeit_best(lambda s=system, sv=solver: casmom.propagate(s, t, **kw, solver=sv, raise_on_failure=False),
                            repeat=repeat)
        for c in counts.values():
            c["mc_time_is_lower_bound"] = not c["error_resolved"]
        rows.append(
            {
                "K": K,
                "size": system.size,
                "build_s": build,
                "first_solve_s": first,
                "solver": {"rtol": solver.rtol, "atol": solver.atol, "method": solver.method,
                           "compiled": solver.compiled},
                "solve_s": solve,
                "solve_default_cvodes_s": solve_default,
                "speedup_over_default_cvodes": solve_default / solve,
                "integration_error_var": int_err,
                "integration_error_default_cvodes": default_err,
                "integration_over_closure_error": int_err / max(main["max_rel_err_var"], 1e-300),
                "solve_over_gaussian": solve / base,
                "status": sol.status,
                "rel_err_var": (var_tight / np.array(ref["var"]) - 1).tolist(),
                "counts": counts,
                "_main": main,
            }
        )
    # The Monte Carlo cost per path: the best of the reference run and of a few timed runs now.
    s_per_path = min(timing["s_per_path"], mc_cost_per_path(factory, mean0, cov0, t, mc_dt, max(2000, mc_samples // 8)))
    timing["s_per_path_best"] = s_per_path
    for row in rows:
        main = row.pop("_main")
        for c in row["counts"].values():
            c["mc_time_same_accuracy_s"] = c["mc_paths_same_accuracy"] * s_per_path
            c["mc_over_solve"] = c["mc_time_same_accuracy_s"] / row["solve_s"]
        row.update({k: main[k] for k in ("max_rel_err_var", "error_resolved", "mc_paths_same_accuracy",
                                         "mc_time_same_accuracy_s", "mc_time_is_lower_bound", "mc_over_solve")})
        other = row["counts"].get("this_run") if "recorded" in row["counts"] else None
        unresolved = "" if main["error_resolved"] else " (unresolved)"
        also = ""
        if other:
            also = (f"; vs this run's MC: err {other['max_rel_err_var']:.2e}"
                    f"{'' if other['error_resolved'] else ' (unresolved)'} {other['mc_over_solve']:8.3g} x")
        print(
            f"{name:10s} K={row['K']} size={row['size']:3d} build {row['build_s']:6.3f} s  "
            f"first {row['first_solve_s'] * 1e3:7.1f} ms  solve {row['solve_s'] * 1e3:7.2f} ms "
            f"(default Cvodes {row['solve_default_cvodes_s'] * 1e3:6.2f} ms; rtol {row['solver']['rtol']:.0e}, "
            f"int. err {row['integration_error_var']:.1e} = "
            f"{row['integration_over_closure_error']:.1e} of closure err)  "
            f"max|err var| {main['max_rel_err_var']:.2e}{unresolved}  "
            f"MC same accuracy {'>=' if unresolved else ''}{main['mc_time_same_accuracy_s']:8.2f} s "
            f"({main['mc_over_solve']:8.3g} x){also}",
            flush=True,
        )
    return {
        "n": len(mean0),
        "t_final": float(t[-1]),
        "n_out": int(t.size),
        "gaussian_solve_s": base,
        "mc_reference": ref,
        "mc_references": refs,
        "mc_timing": timing,
        "orders": rows,
    }


def build_scaling(ns, orders) -> list[dict]:
    """Build time, state size and right-hand-side size (CasADi instructions) of lorenz96(n)."""
    rows = []
    for n in ns:
        for K in orders:
            t0 = time.perf_counter()
            system = make_system(lorenz96(n), f"cumulant:{K}")
            build = time.perf_counter() - t0
            rows.append(
                {"n": n, "K": K, "size": system.size, "build_s": build, "rhs_instructions": system.rhs.n_instructions()}
            )
            print(
                f"lorenz96({n}) K={K} size={system.size:4d} build {build:6.3f} s  "
                f"rhs {system.rhs.n_instructions()} instructions",
                flush=True,
            )
    return rows


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description="cumulant closure build/solve benchmark")
    p.add_argument("--mc-samples", type=int, default=200_000)
    p.add_argument("--repeat", type=int, default=5)
    p.add_argument("--quick", action="store_true", help="K <= 3, 2000 Monte Carlo paths, 2 repeats (a smoke run)")
    p.add_argument("--cases", default="rigid-body,lorenz96", help="comma-separated: rigid-body, lorenz96, scaling")
    args = p.parse_args(argv)
    cases = set(args.cases.split(","))
    if args.quick:
        args.mc_samples, args.repeat = 2000, 2
    rb_orders = [2, 3] if args.quick else [2, 3, 4, 5, 6]
    l96_orders = [2, 3] if args.quick else [2, 3, 4]
    result = {
        "benchmark": "cumulant",
        "command": "python benchmarks/bench_cumulant.py " + " ".join(argv if argv is not None else sys.argv[1:]),
        "machine": machine_info(),
    }
    if "rigid-body" in cases:
        result["rigid_body"] = bench_case("rigid-body", rb_orders, args.repeat, args.mc_samples)
    if "lorenz96" in cases:
        result["lorenz96_6"] = bench_case("lorenz96", l96_orders, args.repeat, args.mc_samples)
    if "scaling" in cases or "lorenz96" in cases:
        result["build_scaling_lorenz96"] = build_scaling(
            [4, 6] if args.quick else [4, 6, 8], [2, 3] if args.quick else [2, 3, 4]
        )
    if not args.quick:
        # run.py reads benchmarks/results/cumulant.json with every case; a partial run goes beside it.
        full = {"rigid-body", "lorenz96"} <= cases
        path = write_result("cumulant" if full else "cumulant_" + "_".join(sorted(cases)).replace("-", "_"), result)
        print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
