"""Cumulant closure: build and solve time against the order K and the state dimension n,
beside the Monte Carlo time needed for the same accuracy.

    python benchmarks/bench_cumulant.py [--mc-samples 200000] [--quick] [--cases rigid-body,lorenz96]
    python benchmarks/bench_cumulant.py --cases solver-scan   # what the solver rule rests on

Cases
    rigid body (n = 3, the paper's case, t = 0..100 s, 1001 output times), K = 2..6;
    a 6-state Lorenz-96-type quadratic system with additive noise (below), K = 2..4;
    build only: the same system for n = 4, 6, 8 and K = 2..4.

Measured (best of ``--repeat``, seconds)
    build: ``make_system(sde, 'cumulant:K')`` (symbolic construction and casadi Functions);
    first solve: ``propagate`` including CVODES integrator creation (cached afterwards);
    solve: ``propagate(..., error_estimate=False)`` with the cached integrator and the solver of
    :func:`cumulant_solver` (compiled right-hand side, tolerances from the closure's error: the
    rule is there), beside ``Cvodes()``'s default solve and the same solve with the error
    estimate on (``error_estimate=True``, the default: it solves cumulant:K+1 beside it); the
    integration error of each (worst relative state-variance error over every output time)
    against a rtol = 1e-12 solve;
    baseline: the Gaussian closure's ``MomentSystem`` (casmom's other code path) solved in
    the same process; ratios are reported against it.
Accuracy and Monte Carlo
    One seeded Monte Carlo run per case (``casmom.montecarlo``, compiled kernel, weak order 2,
    one thread like the solve) gives the reference's standard errors; the accuracy reference is
    that run, or for the rigid body the 10^6-path reference of the convergence study
    (docs/figures/closure_convergence.json) when present.  For each K the largest relative
    error of a state variance at the last time (of the closure: from the rtol = 1e-12 solve),
    and the number of paths a Monte Carlo needs for its standard error to equal that error,
    ``N = (s/err)^2`` with ``s`` the reference's relative standard error per path.  An error
    below two reference standard errors is unresolved: then ``err`` is replaced by that bound
    and the Monte Carlo time is a lower bound.  Both counts are kept (``counts``): against the
    recorded reference and against this run's.
Monte Carlo time of the same accuracy
    ``N`` paths times the cost per path *at N paths*: a Monte Carlo of exactly ``ceil(N)``
    paths is run and timed (best of up to ``--repeat``, seeds differ), so its fixed cost (kernel
    set-up, ~10 ms) counts as much as it does for a user running N paths -- neither amortized
    over a larger run nor inflated by a smaller one.  Timed on the solve's own output grid
    (``mc_time_same_accuracy_s``: the same outputs, mean and covariance at every output time;
    the headline) and on ``[t0, t_final]`` only (``mc_time_final_only_s``: the Monte Carlo's
    cheapest form, no statistics in between).  For comparison ``N`` times the amortized cost per
    path of the large reference run (``mc_time_amortized_s``).

Writes ``benchmarks/results/cumulant.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
import warnings
from pathlib import Path

import casadi as ca
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import machine_info, timeit_best, write_result  # noqa: E402

import casmom  # noqa: E402
from casmom.closures.cumulant import CumulantClosure  # noqa: E402
from casmom.codegen.compiler import compiled_rhs, load_library  # noqa: E402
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


def best_wall_cpu(fn, repeat: int, budget_s: float = np.inf) -> tuple[float, float]:
    """Best-of-``repeat`` wall time and, separately, best-of-``repeat`` CPU time of this process
    (``time.process_time``) of one call to ``fn``; stops early once ``budget_s`` of wall time is
    spent.  Both sides of the ratio run on one thread, so the CPU-time ratio is the cross-check
    that load on the shared machine (time spent waiting for a core) cannot move."""
    wall = cpu = np.inf
    spent = 0.0
    for _ in range(repeat):
        w0, c0 = time.perf_counter(), time.process_time()
        fn()
        w, c = time.perf_counter() - w0, time.process_time() - c0
        wall, cpu, spent = min(wall, w), min(cpu, c), spent + w
        if spent > budget_s:
            break
    return wall, cpu


class McTimer:
    """Wall time of ``casmom.montecarlo.monte_carlo`` at a given number of paths (best of
    ``repeat`` runs with different seeds, fewer when one run is long), cached per (paths, grid)."""

    def __init__(self, factory, mean0, cov0, t, dt, repeat: int, budget_s: float = 4.0):
        self.args = (factory, mean0, cov0)
        self.grids = {"same_grid": t, "final_only": np.array([t[0], t[-1]])}
        self.dt, self.repeat, self.budget_s = dt, repeat, budget_s
        self.times: dict = {}

    def __call__(self, paths: float, grid: str) -> tuple[float, float]:
        """(best wall, best CPU) seconds of a run of ``ceil(paths)`` paths on ``grid``."""
        n = max(2, int(np.ceil(paths)))
        key = (n, grid)
        if key not in self.times:
            factory, mean0, cov0 = self.args
            seeds = iter(range(100, 100 + self.repeat))
            self.times[key] = best_wall_cpu(
                lambda: monte_carlo(factory(), self.grids[grid], mean0=mean0, cov0=cov0, samples=n,
                                    seed=next(seeds), dt=self.dt),
                self.repeat, self.budget_s)
        return self.times[key]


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


def solve_breakdown(system, t, mean0, cov0, solver, repeat: int) -> dict:
    """Where one solve's time goes, in best-of CPU seconds (``5 repeat`` calls each, interleaved
    rounds): ``propagate(..., error_estimate=False)``; its cached plan's call (``_Plan.__call__``:
    the start checks, the CVODES call and the per-output tests, each a CasADi Function through
    its buffer); the per-output tests alone (``plan.checks``: realizability and covariance,
    compiled C with ``Cvodes(compiled=True)``); the bare CVODES call (the cached integrator
    through a buffer: no conversions); and, for comparison, the realizability test in numpy
    (``_realizable_rows``) and this script's own compiled version of it
    (:func:`compiled_realizability`) -- private internals, timed here to show what is left
    beside the integrator."""
    prop = sys.modules["casmom.propagate"]
    kw = dict(mean0=mean0, cov0=cov0, solver=solver, error_estimate=False)
    casmom.propagate(system, t, **kw)
    plan = next(v for k, v in system.cache.integrators.items() if k[1] == solver)
    m0 = np.ascontiguousarray(casmom.initial_moments(system, mean0, cov0), dtype=float)
    pvec = np.ascontiguousarray(plan.default_pvec, dtype=float)
    state = (np.ascontiguousarray(mean0, dtype=float), np.ascontiguousarray(cov0, dtype=float))
    F = plan.integrator
    buf, run = F.buffer()
    buf.set_arg(F.index_in("x0"), memoryview(m0))
    buf.set_arg(F.index_in("p"), memoryview(pvec))
    xf = np.empty(system.size * t.size)
    buf.set_res(F.index_out("xf"), memoryview(xf))
    F(x0=m0, p=pvec)
    st = F.stats()
    # the plan's per-output tests through their own buffer, pointed at arrays kept alive here
    # (the plan points it at its call's locals, freed after each call)
    outs = [np.empty(plan.checks.nnz_out(k)) for k in range(plan.checks.n_out())]

    def checks_function():
        plan.checks_buf.set_arg(0, memoryview(xf))
        for k, a in enumerate(outs):
            plan.checks_buf.set_res(k, memoryview(a))
        plan.checks_run()

    parts = {
        "propagate_cpu_s": lambda: casmom.propagate(system, t, **kw),
        "plan_call_cpu_s": lambda: plan(*state, pvec),
        "checks_function_cpu_s": checks_function,
        "cvodes_call_cpu_s": run,
    }
    out = {"steps": int(st["nsteps"]), "rhs_evaluations": int(st["nfevals"])}
    if plan.real_index is not None:
        run()
        M = np.ascontiguousarray(xf.reshape(t.size, system.size).T)
        ok = prop._realizable_rows(M, plan.real_index, *plan.tolerances)
        run_c, res = compiled_realizability(plan.real_index, system.size, t.size, *plan.tolerances, M)
        run_c()
        out["moment_matrix_size"] = int(plan.real_index.shape[0])
        out["realizability_compiled_agrees"] = bool(np.array_equal(res.astype(bool), ok))
        parts["realizability_numpy_cpu_s"] = lambda: prop._realizable_rows(M, plan.real_index, *plan.tolerances)
        parts["realizability_compiled_cpu_s"] = run_c
    best = dict.fromkeys(parts, np.inf)
    for _ in range(5):  # interleaved rounds: a load spike hits every part alike
        for k, fn in parts.items():
            best[k] = min(best[k], best_wall_cpu(fn, repeat)[1])
    out.update(best)
    return out


def compiled_realizability(index, size: int, nt: int, atol: float, rtol: float, M: np.ndarray):
    """The test of ``propagate``'s ``_realizable_rows`` (LDL^T of the shifted moment matrix, every
    pivot > 0) written as one CasADi SX function of a moment column, mapped over the ``nt``
    output columns and compiled (``casmom.codegen.compiler``): a measured alternative to the
    numpy loop, reading ``M``'s columns where CVODES writes them (no transpose).  Returns the
    buffer call and its result array."""
    N = index.shape[0]
    m = ca.SX.sym("m", size)
    a = [[m[int(index[i, j])] if index[i, j] >= 0 else ca.SX(0.0 if index[i, j] == -1 else 1.0)
          for j in range(N)] for i in range(N)]
    ok, low, u = ca.SX(1), {}, {}
    for j in range(N):
        dj = a[j][j] + (100 * atol + 1e3 * rtol * N * ca.fmax(a[j][j], 1e-300))
        for k in range(j):
            dj = dj - low[j, k] * u[j, k]
        ok = ca.logic_and(ok, dj > 0)
        for i in range(j + 1, N):
            uij = a[i][j]
            for k in range(j):
                uij = uij - low[i, k] * u[j, k]
            u[i, j], low[i, j] = uij, uij / dj
    one = ca.Function("real1", [m], [ok])
    Ms = ca.MX.sym("M", size, nt)
    name = "casmom_real_bench"
    f = ca.Function(name, [Ms], [one.map(nt)(Ms)])
    cg = ca.CodeGenerator(f"{name}.c", {"with_header": False})
    cg.add(f)
    ext = load_library(cg.dump(), lambda lib: ca.external(name, str(lib)), stem=name)
    buf, run = ext.buffer()
    cols = np.ascontiguousarray(M.T)  # (nt, size) C order: CasADi's (size, nt) column-major
    res = np.empty(nt)
    buf.set_arg(0, memoryview(cols))
    buf.set_res(0, memoryview(res))

    def call(_keep=(cols, buf)):  # the buffer reads and writes these arrays' memory: keep them alive
        run()

    return call, res


def bench_case(name: str, orders, repeat: int, mc_samples: int) -> dict:
    factory, mean0, cov0, t, mc_dt = case_setup(name)
    kw = dict(mean0=mean0, cov0=cov0, raise_on_failure=False)
    load = [os.getloadavg()[0]]
    timing = mc_reference(factory, mean0, cov0, t, mc_samples, mc_dt)
    recorded = recorded_reference(RECORDED, float(t[-1])) if name == "rigid-body" else None
    # Two counts of the accuracy: against the recorded large reference when there is one, and
    # against this run's own Monte Carlo.  The Monte Carlo cost is always measured here.
    this_run = {"source": "this benchmark's run", **{k: timing[k] for k in ("samples", "dt", "var", "var_se")}}
    refs = {"recorded": recorded, "this_run": this_run} if recorded else {"this_run": this_run}
    ref = refs.get("recorded") or this_run

    g = make_system(factory(), "gaussian")
    gsol = casmom.propagate(g, t, **kw, error_estimate=False)
    var_scale = float(np.max(np.diagonal(gsol.cov, axis1=1, axis2=2)))
    base = timeit_best(lambda: casmom.propagate(g, t, **kw, error_estimate=False), repeat=repeat)
    rows = []
    for K in orders:
        build = timeit_best(lambda K=K: make_system(factory(), f"cumulant:{K}"), repeat=max(1, repeat // 2))
        system = make_system(factory(), f"cumulant:{K}")
        t0 = time.perf_counter()
        sol_default = casmom.propagate(system, t, **kw, error_estimate=False)
        first = time.perf_counter() - t0
        solve_default = timeit_best(lambda s=system: casmom.propagate(s, t, **kw, error_estimate=False), repeat=repeat)
        tight = casmom.propagate(system, t, **kw, solver=TIGHT, error_estimate=False)
        v_tight = np.diagonal(tight.cov, axis1=1, axis2=2)
        var_tight = v_tight[-1]
        counts = {}
        for key, r in refs.items():
            var_ref, se_ref = np.array(r["var"]), np.array(r["var_se"])
            n_eq, resolved, worst = _paths_needed(var_tight / var_ref - 1, var_ref, se_ref, r["samples"])
            counts[key] = {"max_rel_err_var": worst, "error_resolved": resolved, "mc_paths_same_accuracy": n_eq,
                           "mc_time_is_lower_bound": not resolved}
        main = counts["recorded" if "recorded" in counts else "this_run"]
        solver = cumulant_solver(main["max_rel_err_var"], K, var_scale)
        sol = casmom.propagate(system, t, **kw, solver=solver, error_estimate=False)

        def worst_rel(s, ref=v_tight):  # over every output time reached and every state variance
            v = np.diagonal(s.cov, axis1=1, axis2=2)
            return float(np.max(np.abs(v / ref[: len(v)] - 1)))

        int_err, default_err = worst_rel(sol), worst_rel(sol_default)
        solve, solve_cpu = best_wall_cpu(
            lambda s=system, sv=solver: casmom.propagate(s, t, **kw, solver=sv, error_estimate=False), repeat)
        with warnings.catch_warnings():  # the estimate's own warning (error above its threshold)
            warnings.simplefilter("ignore", casmom.ClosureErrorWarning)
            casmom.propagate(system, t, **kw, solver=solver)  # the refinement's integrator, built once
            solve_ee = timeit_best(lambda s=system, sv=solver: casmom.propagate(s, t, **kw, solver=sv), repeat=repeat)
        rows.append(
            {
                "K": K,
                "size": system.size,
                "build_s": build,
                "first_solve_s": first,
                "solver": {"rtol": solver.rtol, "atol": solver.atol, "method": solver.method,
                           "compiled": solver.compiled},
                "solve_s": solve,
                "solve_cpu_s": solve_cpu,
                "solve_with_error_estimate_s": solve_ee,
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
                "_solver": solver,
                "_system": system,
            }
        )
    # The Monte Carlo of the same accuracy, run and timed at exactly the paths it needs (after
    # the solves, so both sides see the same machine load).
    mc = McTimer(factory, mean0, cov0, t, mc_dt, repeat=max(1, repeat // 2 + 1))
    for row in rows:
        main = row.pop("_main")
        solver, system = row.pop("_solver"), row.pop("_system")
        for c in row["counts"].values():
            n_eq = c["mc_paths_same_accuracy"]
            (c["mc_time_same_accuracy_s"], c["mc_time_same_accuracy_cpu_s"]) = mc(n_eq, "same_grid")
            (c["mc_time_final_only_s"], c["mc_time_final_only_cpu_s"]) = mc(n_eq, "final_only")
            c["mc_time_amortized_s"] = n_eq * timing["s_per_path"]
            c["mc_cost_per_path_s"] = c["mc_time_same_accuracy_s"] / max(2, int(np.ceil(n_eq)))
            c["mc_over_solve"] = c["mc_time_same_accuracy_s"] / row["solve_s"]
            c["mc_final_only_over_solve"] = c["mc_time_final_only_s"] / row["solve_s"]
            c["mc_over_solve_cpu"] = c["mc_time_same_accuracy_cpu_s"] / row["solve_cpu_s"]
            c["mc_final_only_over_solve_cpu"] = c["mc_time_final_only_cpu_s"] / row["solve_cpu_s"]
            c["mc_amortized_over_solve"] = c["mc_time_amortized_s"] / row["solve_s"]
            c["mc_over_solve_with_error_estimate"] = c["mc_time_same_accuracy_s"] / row["solve_with_error_estimate_s"]
        row.update({k: main[k] for k in ("max_rel_err_var", "error_resolved", "mc_paths_same_accuracy",
                                         "mc_time_same_accuracy_s", "mc_time_final_only_s", "mc_time_is_lower_bound",
                                         "mc_over_solve", "mc_final_only_over_solve", "mc_over_solve_cpu",
                                         "mc_final_only_over_solve_cpu")})
        if row is rows[-1]:
            row["breakdown"] = solve_breakdown(system, t, mean0, cov0, solver, repeat)
        other = row["counts"].get("this_run") if "recorded" in row["counts"] else None
        unresolved = "" if main["error_resolved"] else " (unresolved)"
        ge = ">=" if unresolved else ""
        also = ""
        if other:
            also = (f"; vs this run's MC: err {other['max_rel_err_var']:.2e}"
                    f"{'' if other['error_resolved'] else ' (unresolved)'} {other['mc_over_solve']:8.3g} x")
        print(
            f"{name:10s} K={row['K']} size={row['size']:3d} build {row['build_s']:6.3f} s  "
            f"first {row['first_solve_s'] * 1e3:7.1f} ms  solve {row['solve_s'] * 1e3:7.2f} ms "
            f"(+error estimate {row['solve_with_error_estimate_s'] * 1e3:6.2f} ms; "
            f"default Cvodes {row['solve_default_cvodes_s'] * 1e3:6.2f} ms; rtol {row['solver']['rtol']:.0e}, "
            f"int. err {row['integration_error_var']:.1e} = "
            f"{row['integration_over_closure_error']:.1e} of closure err)  "
            f"max|err var| {main['max_rel_err_var']:.2e}{unresolved}  "
            f"MC same accuracy ({main['mc_paths_same_accuracy']:.3g} paths) "
            f"{ge}{main['mc_time_same_accuracy_s']:7.3f} s ({ge}{main['mc_over_solve']:7.3g} x; "
            f"final time only {main['mc_time_final_only_s']:7.3f} s, "
            f"{main['mc_final_only_over_solve']:7.3g} x; CPU-time ratios {main['mc_over_solve_cpu']:.3g} x, "
            f"{main['mc_final_only_over_solve_cpu']:.3g} x){also}",
            flush=True,
        )
        if "breakdown" in row:
            b = row["breakdown"]
            print(f"{'':10s} K={row['K']} breakdown (CPU): propagate {b['propagate_cpu_s'] * 1e3:.3f} ms, "
                  f"_Plan.__call__ {b['plan_call_cpu_s'] * 1e3:.3f} ms, "
                  f"its per-output tests {b['checks_function_cpu_s'] * 1e3:.3f} ms, "
                  f"bare CVODES call {b['cvodes_call_cpu_s'] * 1e3:.3f} ms "
                  f"({b['steps']} steps, {b['rhs_evaluations']} rhs evaluations)"
                  + (f", realizability test in numpy {b['realizability_numpy_cpu_s'] * 1e3:.3f} ms "
                     f"({b['moment_matrix_size']}x{b['moment_matrix_size']} per output; compiled "
                     f"{b['realizability_compiled_cpu_s'] * 1e3:.3f} ms, agrees: {b['realizability_compiled_agrees']})"
                     if "realizability_numpy_cpu_s" in b else ""), flush=True)
    load.append(os.getloadavg()[0])
    return {
        "n": len(mean0),
        "t_final": float(t[-1]),
        "n_out": int(t.size),
        "gaussian_solve_s": base,
        "mc_reference": ref,
        "mc_references": refs,
        "mc_timing": timing,
        "mc_timed_runs": [{"paths": n, "grid": g_, "best_s": w, "best_cpu_s": c}
                          for (n, g_), (w, c) in sorted(mc.times.items())],
        "load_average_1min": {"start": load[0], "end": load[1]},
        "orders": rows,
    }


SCAN_RTOLS = (1e-6, 1e-5, 1e-4, 1e-3)
SCAN_METHODS = {
    "adams, functional iteration": {"linear_multistep_method": "adams", "nonlinear_solver_iteration": "functional"},
    "bdf, newton, dense LU": {"linear_multistep_method": "bdf", "nonlinear_solver_iteration": "newton"},
    "bdf, newton, csparse": {"linear_multistep_method": "bdf", "nonlinear_solver_iteration": "newton",
                             "linear_solver": "csparse"},
    "bdf, newton, qr": {"linear_multistep_method": "bdf", "nonlinear_solver_iteration": "newton",
                        "linear_solver": "qr"},
    "bdf, newton, gmres": {"linear_multistep_method": "bdf", "nonlinear_solver_iteration": "newton",
                           "newton_scheme": "gmres"},
    "adams, newton, csparse": {"linear_multistep_method": "adams", "nonlinear_solver_iteration": "newton",
                               "linear_solver": "csparse"},
}


def solver_scan(name: str, orders, repeat: int) -> dict:
    """What the solver rule rests on: for each K, the integration error (worst relative state-
    variance error over every output, against a rtol = 1e-12 solve) and the solve time of
    ``propagate`` for rtol in :data:`SCAN_RTOLS` (atol as in the rule); and the bare CVODES call
    (compiled right-hand side, buffer) with each method / linear solver of :data:`SCAN_METHODS`
    at the rule's rtol for the top order."""
    factory, mean0, cov0, t, _ = case_setup(name)
    kw = dict(mean0=mean0, cov0=cov0, raise_on_failure=False, error_estimate=False)
    g = casmom.propagate(make_system(factory(), "gaussian"), t, **kw)
    var_scale = float(np.max(np.diagonal(g.cov, axis1=1, axis2=2)))
    out: dict = {"rtol": [], "methods": []}
    for K in orders:
        system = make_system(factory(), f"cumulant:{K}")
        v_tight = np.diagonal(casmom.propagate(system, t, **kw, solver=TIGHT).cov, axis1=1, axis2=2)
        for rtol in SCAN_RTOLS:
            solver = casmom.Cvodes(rtol=rtol, atol=rtol * var_scale ** (K / 2), compiled=True)
            sol = casmom.propagate(system, t, **kw, solver=solver)
            v = np.diagonal(sol.cov, axis1=1, axis2=2)
            err = float(np.max(np.abs(v / v_tight[: len(v)] - 1)))
            wall = timeit_best(lambda s=system, sv=solver: casmom.propagate(s, t, **kw, solver=sv), repeat=repeat)
            out["rtol"].append({"K": K, "rtol": rtol, "error": err, "error_over_rtol": err / rtol, "solve_s": wall})
            print(f"{name:10s} K={K} rtol {rtol:.0e}: integration error {err:.2e} = {err / rtol:4.2f} rtol, "
                  f"solve {wall * 1e3:6.2f} ms", flush=True)
    rtol = 1e-4 if name == "rigid-body" else 3e-5
    m0 = np.ascontiguousarray(casmom.initial_moments(system, mean0, cov0), dtype=float)
    pvec = np.ascontiguousarray(system.sde.flat_params(system.sde.resolve_params(None)), dtype=float)
    f = compiled_rhs(system.rhs, system.cache.compiled)
    tt, mm, pp = ca.MX.sym("t"), ca.MX.sym("m", system.size), ca.MX.sym("p", pvec.size)
    dae = {"t": tt, "x": mm, "p": pp, "ode": f(tt, mm, pp)}
    base = {k: v for k, v in casmom.Cvodes(rtol=rtol, atol=rtol * var_scale ** (orders[-1] / 2)).options().items()
            if k not in ("linear_multistep_method", "nonlinear_solver_iteration")}
    for label, extra in SCAN_METHODS.items():
        F = ca.integrator("scan", "cvodes", dae, float(t[0]), [float(v) for v in t], {**base, **extra})
        F(x0=m0, p=pvec)
        st = F.stats()
        buf, run = F.buffer()
        buf.set_arg(F.index_in("x0"), memoryview(m0))
        buf.set_arg(F.index_in("p"), memoryview(pvec))
        xf = np.empty(system.size * t.size)
        buf.set_res(F.index_out("xf"), memoryview(xf))
        wall = timeit_best(run, repeat=repeat)
        out["methods"].append({"K": orders[-1], "rtol": rtol, "method": label, "cvodes_call_s": wall,
                               "steps": int(st["nsteps"]), "rhs_evaluations": int(st["nfevals"]),
                               "linear_setups": int(st["nlinsetups"])})
        print(f"{name:10s} K={orders[-1]} {label:28s} bare CVODES call {wall * 1e3:8.3f} ms, {st['nsteps']} steps, "
              f"{st['nlinsetups']} linear setups", flush=True)
    return out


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
    p.add_argument("--cases", default="rigid-body,lorenz96",
                   help="comma-separated: rigid-body, lorenz96, scaling, solver-scan")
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
    if "solver-scan" in cases:
        result["solver_scan"] = {"rigid_body": solver_scan("rigid-body", [4, 5, 6], args.repeat),
                                 "lorenz96_6": solver_scan("lorenz96", [2, 3, 4], args.repeat)}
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
