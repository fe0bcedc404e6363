"""A 10^4-point (J, Q) sweep of the paper's rigid-body case: casmom.sweep against a Python
loop over scipy solve_ivp, and the Dask backend with 2 workers against 1.

What is solved at every point: the 13-state Gaussian-closed moment ODE (mean, upper
triangle of Sigma, E[K], Var K, E[H2], Var H2) over t = 0..100 s, keeping E[K](100) and
Var K(100).  The grid: J[1] (the middle inertia) x Q[0] (the first torque-noise
intensity), 100 x 100 values around the paper's J = (10, 12, 14), Q = (0.005, 0.002, 0.003).

Timed in the same run, best of ``--repeat``, the variants in turn within each repeat (so
that the load other jobs put on a shared machine affects them alike):

* ``sweep``: ``casmom.sweep`` on the local backend (all cores, CasADi threads), CVODES at
  its defaults (rtol 1e-10, atol 1e-14); again with one thread, on a pool of one process
  per core (``LocalBackend(processes=True)``, started once before timing), and with the
  right-hand side compiled to C (``Cvodes(compiled=True)``) when a C compiler is present.
* the baseline: a Python loop over ``scipy.integrate.solve_ivp`` (its default RK45, and
  DOP853, the better scipy choice at tight tolerances) with the hand-written numpy
  right-hand side of ``bench_rigid_body.numpy_rhs``, at the same tolerances, on a subset
  of ``--subset`` points of the grid (per point: the loop's cost is linear in points).
  Its values are checked against the sweep's at those points.
* Dask: a ``distributed.LocalCluster`` on 127.0.0.1 with 2 worker processes (1 thread
  each) against one with 1 worker (both clusters up, timed in turn), on 2 x 10^4 points
  (each run includes shipping the plan and building the CVODES integrator on each worker).

Run from the project root::

    python benchmarks/bench_sweep.py             # writes benchmarks/results/sweep.json
    python benchmarks/bench_sweep.py --repeat 2 --no-dask
"""

from __future__ import annotations

import argparse
import faulthandler
import os

import numpy as np
from _common import timeit_best, write_result
from bench_rigid_body import numpy_rhs
from scipy.integrate import solve_ivp

import casmom
from casmom.models import rigid_body
from casmom.models.rigid_body import PAPER_CASE
from casmom.sweep import LocalBackend, sweep

J_GRID = np.linspace(11.0, 13.0, 100)
Q_GRID = np.linspace(0.001, 0.01, 100)
T = 100.0


def _kw(system, solver, n_j=100):
    grid = {"J[1]": np.linspace(11.0, 13.0, n_j), "Q[0]": Q_GRID}
    return dict(
        grid=grid, t=T, mean0=PAPER_CASE["mean0"], cov0=PAPER_CASE["cov0"], outputs=["K.mean", "K.var"], solver=solver
    )


def _has_compiler() -> bool:
    try:
        from casmom.codegen.compiler import find_compiler

        find_compiler()
        return True
    except Exception:  # no compiler: the compiled variant is skipped, not fatal
        return False


def scipy_loop(system, points, method, rtol, atol):
    """E[K](T), Var K(T) at each (J[1], Q[0]) by a Python loop over solve_ivp."""
    out = []
    for j1, q0 in points:
        J = np.array([10.0, j1, 14.0])
        Q = np.array([q0, 0.002, 0.003])
        m0 = casmom.initial_moments(system, PAPER_CASE["mean0"], PAPER_CASE["cov0"], {"J": J, "Q": Q})
        sol = solve_ivp(numpy_rhs(J, Q), (0.0, T), m0, method=method, rtol=rtol, atol=atol)
        out.append(sol.y[9:11, -1])
    return np.array(out)


def check_rhs(system) -> float:
    """The numpy right-hand side is the same ODE: max relative difference to system.rhs
    at a few random states (K's variance rate uses E_c[K] = E[K], exact here)."""
    rng = np.random.default_rng(0)
    worst = 0.0
    for _ in range(5):
        J = rng.uniform(8, 16, 3)
        Q = rng.uniform(0.001, 0.01, 3)
        m0 = casmom.initial_moments(
            system, rng.normal(0, 0.05, 3), np.diag(rng.uniform(1e-5, 1e-4, 3)), {"J": J, "Q": Q}
        )
        a = numpy_rhs(J, Q)(0.0, m0)
        b = np.array(system.rhs(0.0, m0, np.concatenate([J, Q]))).ravel()
        worst = max(worst, float(np.max(np.abs(a - b) / np.maximum(np.abs(b), 1e-300))))
    return worst


def interleaved_best(fns: dict, repeat: int) -> dict[str, float]:
    """Best-of-``repeat`` seconds of each callable, timed in turn within every repeat (not
    all repeats of one, then the next), so that a change in the machine's load during the
    run affects all of them alike and their ratios stay meaningful."""
    best = {k: float("inf") for k in fns}
    for _ in range(repeat):
        for k, fn in fns.items():
            best[k] = min(best[k], timeit_best(fn, 1))
    return best


def dask_timings(system, repeat: int) -> dict:
    """2 x 10^4 points on a 1-worker and a 2-worker LocalCluster, both running, timed in turn."""
    import distributed

    kw = _kw(system, casmom.Cvodes(), n_j=200)
    opts = dict(threads_per_worker=1, processes=True, host="127.0.0.1", dashboard_address=":0")
    with (
        distributed.LocalCluster(n_workers=1, **opts) as c1,
        distributed.LocalCluster(n_workers=2, **opts) as c2,
        distributed.Client(c1) as one,
        distributed.Client(c2) as two,
    ):
        for client in (one, two):  # workers started and warm
            sweep(system, backend=client, **{**kw, "grid": {"J[1]": [12.0], "Q[0]": [0.005]}})
        return interleaved_best(
            {
                "dask_1_workers": lambda: sweep(system, backend=one, chunk_size=1000, **kw),
                "dask_2_workers": lambda: sweep(system, backend=two, chunk_size=1000, **kw),
            },
            repeat,
        )


def main(repeat: int = 3, subset: int = 20, with_dask: bool = True) -> dict:
    # A run once stalled (not reproduced since): if that happens, say where, then stop.
    faulthandler.dump_traceback_later(1800, exit=True)
    load_before = os.getloadavg()
    system = casmom.MomentSystem(rigid_body(), "gaussian")
    solver = casmom.Cvodes()
    kw = _kw(system, solver)
    npts = J_GRID.size * Q_GRID.size
    res = sweep(system, **kw)  # warm-up, and the values checked below
    assert res.success.all(), res.failures()[:3]
    rng = np.random.default_rng(1)
    idx = rng.choice(npts, size=subset, replace=False)
    ij = np.array(np.unravel_index(idx, res.shape)).T
    points = [(J_GRID[i], Q_GRID[j]) for i, j in ij]  # the baseline's subset, spread over the grid

    compiled = _has_compiler()
    ckw = {**kw, "solver": casmom.Cvodes(compiled=True)}
    with LocalBackend(processes=True) as pool:  # one process per core, started once
        sweep(system, backend=pool, **{**kw, "grid": {"J[1]": [12.0], "Q[0]": [0.005]}})
        fns = {
            "sweep_all_threads": lambda: sweep(system, **kw),
            # the same outputs (at the final time) with t a 101-point grid: should cost the same
            "sweep_all_threads_grid101": lambda: sweep(system, **{**kw, "t": np.linspace(0.0, T, 101)}),
            "sweep_1_thread": lambda: sweep(system, backend=LocalBackend(threads=1), **kw),
            "sweep_processes": lambda: sweep(system, backend=pool, **kw),
            "scipy_rk45_subset": lambda: scipy_loop(system, points, "RK45", solver.rtol, solver.atol),
            "scipy_dop853_subset": lambda: scipy_loop(system, points, "DOP853", solver.rtol, solver.atol),
        }
        if compiled:
            sweep(system, **ckw)  # compiles (or loads from the disk cache) once
            fns["sweep_compiled_all_threads"] = lambda: sweep(system, **ckw)
            fns["sweep_compiled_processes"] = lambda: sweep(system, backend=pool, **ckw)
        seconds = interleaved_best(fns, repeat)

    per_point = {}
    agreement = {}
    for method in ("RK45", "DOP853"):
        per_point[f"scipy_{method.lower()}"] = seconds.pop(f"scipy_{method.lower()}_subset") / subset
        vals = scipy_loop(system, points, method, solver.rtol, solver.atol)
        ours = np.column_stack([res["K_mean"][tuple(ij.T)], res["K_var"][tuple(ij.T)]])
        agreement[f"sweep_vs_scipy_{method.lower()}_max_rel"] = float(np.max(np.abs(ours - vals) / np.abs(vals)))
    for k, v in seconds.items():
        per_point[k] = v / npts
    if with_dask:
        dsec = dask_timings(system, repeat)
        seconds.update(dsec)
    load_after = os.getloadavg()

    best_sweep = min(v for k, v in seconds.items() if k.startswith("sweep_"))
    ratios = {f"per_point_speedup_vs_{b}": per_point[b] / (best_sweep / npts) for b in ("scipy_rk45", "scipy_dop853")}
    ratios["per_point_speedup_default_threads_vs_scipy_rk45"] = per_point["scipy_rk45"] / per_point["sweep_all_threads"]
    ratios["threads_speedup"] = seconds["sweep_1_thread"] / seconds["sweep_all_threads"]
    ratios["grid101_over_final_time"] = seconds["sweep_all_threads_grid101"] / seconds["sweep_all_threads"]
    ratios["processes_vs_1_thread"] = seconds["sweep_1_thread"] / seconds["sweep_processes"]
    if with_dask:
        ratios["dask_2_vs_1_workers"] = seconds["dask_1_workers"] / seconds["dask_2_workers"]
    result = {
        "case": "rigid body, paper case, J[1] x Q[0] = 100 x 100 points, t 0..100 s, outputs E[K](100), Var K(100)",
        "solver": {"rtol": solver.rtol, "atol": solver.atol, "method": solver.method},
        "points": npts,
        "repeat": repeat,
        "baseline_subset_points": subset,
        "seconds": seconds,
        "seconds_per_point": per_point,
        "ratios": ratios,
        "aims": {
            "sweep_under_2_s": best_sweep < 2.0,
            "per_point_40x_vs_scipy_rk45": ratios["per_point_speedup_vs_scipy_rk45"] >= 40,
            "dask_2_workers_1.6x": (ratios.get("dask_2_vs_1_workers", 0) >= 1.6) if with_dask else None,
        },
        "agreement": {**agreement, "numpy_rhs_vs_system_rhs_max_rel": check_rhs(system)},
        "load_average_before_after": [load_before, load_after],
        "note": "2-core VM shared with other agents' jobs while measuring; compare the ratios, taken in one run",
    }
    print(f"sweep of {npts} points (E[K](100), Var K(100)), CVODES rtol {solver.rtol:g}; best of {repeat}")
    for k, v in seconds.items():
        print(f"  {k:<30}{v:9.3f} s")
    for k, v in per_point.items():
        print(f"  per point {k:<26}{v * 1e6:9.1f} us")
    for k, v in ratios.items():
        print(f"  {k:<40}{v:8.2f}x")
    for k, v in result["agreement"].items():
        print(f"  {k:<40}{v:10.2e}")
    print(f"  load average before {load_before}, after {load_after}")
    faulthandler.cancel_dump_traceback_later()
    path = write_result("sweep", result)
    print(f"  wrote {path}")
    return result


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3, help="repeats per timing (best is reported)")
    ap.add_argument("--subset", type=int, default=20, help="points of the scipy loop")
    ap.add_argument("--no-dask", action="store_true", help="skip the Dask LocalCluster timings")
    a = ap.parse_args()
    main(a.repeat, a.subset, not a.no_dask)
