"""Cumulant closure: build and solve time against the order K and the state dimension n,
beside the Monte Carlo time needed for the same accuracy.

    python benchmarks/bench_cumulant.py [--mc-samples 200000] [--quick]

Cases
    rigid body (n = 3, the paper's case, t = 0..100 s, 1001 output times), K = 2..6;
    a 6-state Lorenz-96-type quadratic system with additive noise (below), K = 2..4;
    build only: the same system for n = 4, 6, 8 and K = 2..4.

Measured (best of ``--repeat``, seconds)
    build: ``make_system(sde, 'cumulant:K')`` (symbolic construction and casadi Functions);
    first solve: ``propagate`` including CVODES integrator creation (cached afterwards);
    solve: ``propagate`` with the cached integrator -- what a user pays per run;
    baseline: the Gaussian closure's ``MomentSystem`` (casmom's other code path) solved in
    the same process; ratios are reported against it.
Accuracy and Monte Carlo
    One seeded Monte Carlo run per case (``casmom.montecarlo``, weak order 2) gives the cost
    per path; the accuracy reference is that run, or for the rigid body the 10^6-path
    reference of the convergence study (docs/figures/closure_convergence.json) when present.
    For each K the
    largest relative error of a state variance at the last time, and the number of paths a
    Monte Carlo needs for its standard error to equal that error, ``N = (s/err)^2`` with
    ``s`` the reference's relative standard error per path; its time from the reference's
    measured cost per path.  An error below two reference standard errors is unresolved:
    then ``err`` is replaced by that bound and the Monte Carlo time is a lower bound.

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


def bench_case(name: str, orders, repeat: int, mc_samples: int) -> dict:
    factory, mean0, cov0, t, mc_dt = case_setup(name)
    kw = dict(mean0=mean0, cov0=cov0)
    timing = mc_reference(factory, mean0, cov0, t, mc_samples, mc_dt)
    recorded = recorded_reference(RECORDED, float(t[-1])) if name == "rigid-body" else None
    # Accuracy against the recorded large reference when there is one; else against this run.
    # The Monte Carlo cost per path is always the one measured here.
    ref = recorded or {"source": "this benchmark's run", **{k: timing[k] for k in ("samples", "dt", "var", "var_se")}}
    var_ref, se_ref = np.array(ref["var"]), np.array(ref["var_se"])
    rel_se_per_path = np.max(se_ref / var_ref) * np.sqrt(ref["samples"])

    g = make_system(factory(), "gaussian")
    casmom.propagate(g, t, **kw)
    base = timeit_best(lambda: casmom.propagate(g, t, **kw), repeat=repeat)
    rows = []
    for K in orders:
        build = timeit_best(lambda K=K: make_system(factory(), f"cumulant:{K}"), repeat=max(1, repeat // 2))
        system = make_system(factory(), f"cumulant:{K}")
        t0 = time.perf_counter()
        sol = casmom.propagate(system, t, **kw, raise_on_failure=False)
        first = time.perf_counter() - t0
        solve = timeit_best(lambda s=system: casmom.propagate(s, t, **kw, raise_on_failure=False), repeat=repeat)
        err = np.diagonal(sol.cov[-1]) / var_ref - 1
        worst = float(np.max(np.abs(err)))
        resolved = bool(np.any(np.abs(err) > 2 * se_ref / var_ref))
        used = worst if resolved else float(np.max(2 * se_ref / var_ref))
        n_eq = (rel_se_per_path / used) ** 2
        mc_time = n_eq * timing["s_per_path"]
        rows.append(
            {
                "K": K,
                "size": system.size,
                "build_s": build,
                "first_solve_s": first,
                "solve_s": solve,
                "solve_over_gaussian": solve / base,
                "status": sol.status,
                "max_rel_err_var": worst,
                "rel_err_var": err.tolist(),
                "error_resolved": resolved,
                "mc_paths_same_accuracy": n_eq,
                "mc_time_same_accuracy_s": mc_time,
                "mc_time_is_lower_bound": not resolved,
                "mc_over_solve": mc_time / solve,
            }
        )
        print(
            f"{name:10s} K={K} size={system.size:3d} build {build:6.3f} s  first {first * 1e3:7.1f} ms  "
            f"solve {solve * 1e3:7.2f} ms ({solve / base:5.2f} x gaussian)  max|err var| {worst:.2e}"
            f"{'' if resolved else ' (unresolved)'}  MC same accuracy {'>=' if not resolved else ''}{mc_time:9.1f} s "
            f"({mc_time / solve:9.3g} x)",
            flush=True,
        )
    return {
        "n": len(mean0),
        "t_final": float(t[-1]),
        "n_out": int(t.size),
        "gaussian_solve_s": base,
        "mc_reference": ref,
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
    args = p.parse_args(argv)
    if args.quick:
        args.mc_samples, args.repeat = 2000, 2
    rb_orders = [2, 3] if args.quick else [2, 3, 4, 5, 6]
    l96_orders = [2, 3] if args.quick else [2, 3, 4]
    result = {
        "benchmark": "cumulant",
        "command": "python benchmarks/bench_cumulant.py " + " ".join(argv if argv is not None else sys.argv[1:]),
        "rigid_body": bench_case("rigid-body", rb_orders, args.repeat, args.mc_samples),
        "lorenz96_6": bench_case("lorenz96", l96_orders, args.repeat, args.mc_samples),
        "build_scaling_lorenz96": build_scaling(
            [4, 6] if args.quick else [4, 6, 8], [2, 3] if args.quick else [2, 3, 4]
        ),
        "machine": machine_info(),
    }
    if not args.quick:
        path = write_result("cumulant", result)
        print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
