"""A 10^4-point (J, Q) sweep of the paper's rigid-body case: casmom.sweep against a Python
loop over scipy solve_ivp, and the Dask backend with 2 workers against 1.

What is solved at every point: the 13-state Gaussian-closed moment ODE (mean, upper
triangle of Sigma, E[K], Var K, E[H2], Var H2) over t = 0..100 s, keeping E[K](100) and
Var K(100).  The grid: J[1] (the middle inertia) x Q[0] (the first torque-noise
intensity), 100 x 100 values around the paper's J = (10, 12, 14), Q = (0.005, 0.002, 0.003).

Timed in the same run, best of ``--repeat``, the variants in turn within each repeat (so
that the load other jobs put on a shared machine affects them alike):

* ``sweep``: ``casmom.sweep`` as a user calls it (``solver=`` left out: CVODES at its
  defaults, rtol 1e-10, atol 1e-14, with the right-hand side compiled to C when a C
  compiler is found -- recorded under ``rhs_evaluation``), on the local backend (all
  cores, CasADi threads); again with one thread, on a pool of one process per core
  (``LocalBackend(processes=True)``, started once before timing), and with the
  right-hand side in CasADi's virtual machine (``solver=Cvodes()``).
* the same sweeps with ``t`` a 101-point grid (outputs still at the end): the cost should
  not grow with the grid (the output map is evaluated at the requested times only; the
  finiteness and PSD checks at every grid time run inside the mapped call, and only two
  numbers per point leave it).
* the baseline: a Python loop over ``scipy.integrate.solve_ivp`` (RK45, DOP853 and
  LSODA; the fastest is the reference) with the hand-written numpy
  right-hand side of ``bench_rigid_body.numpy_rhs``, at the sweep's tolerances (the same
  rtol and atol, stated in the JSON under ``tolerances``), on a subset
  of ``--subset`` points of the grid (per point: the loop's cost is linear in points).
  Its values are checked against the sweep's at those points.
* Dask: a ``distributed.LocalCluster`` on 127.0.0.1 with 2 worker processes (1 thread
  each) against one with 1 worker (both clusters up, timed in turn), on 2 x 10^4 points
  (each run includes shipping the plan and building the CVODES integrator on each worker).

Every variant is timed both in wall-clock seconds and in CPU seconds of this process (all
its threads; not for the process pool, whose work is in other processes): on the shared
machine the wall time of a threaded sweep depends on how much of the second core other
jobs leave it, its CPU time much less.

Run from the project root::

    python benchmarks/bench_sweep.py             # writes benchmarks/results/sweep.json
    python benchmarks/bench_sweep.py --repeat 2 --no-dask

Instructions per point, which the machine's load does not change (valgrind counts the
user-space instructions inside the mapped sweep call; the kernel's share, such as the
clock reads, is not counted)::

    valgrind --tool=callgrind --callgrind-out-file=/tmp/cg.out '--toggle-collect=casadi::Map::eval(*' \
        python benchmarks/bench_sweep.py --only compiled grid101 --points 100   # "I refs" / 100
"""

from __future__ import annotations

import argparse
import faulthandler
import os
import time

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


def _kw(system, solver=None, n_j=100):
    """The sweep's arguments; ``solver=None``: what a user gets by leaving ``solver=`` out."""
    grid = {"J[1]": np.linspace(11.0, 13.0, n_j), "Q[0]": Q_GRID}
    kw = dict(grid=grid, t=T, mean0=PAPER_CASE["mean0"], cov0=PAPER_CASE["cov0"], outputs=["K.mean", "K.var"])
    if solver is not None:
        kw["solver"] = solver
    return kw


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


def interleaved_best(fns: dict, repeat: int, cpu: dict | None = None) -> dict[str, float]:
    """Best-of-``repeat`` seconds of each callable, timed in turn within every repeat (not
    all repeats of one, then the next), so that a change in the machine's load during the
    run affects all of them alike and their ratios stay meaningful.  ``cpu``, if given,
    receives the best-of-``repeat`` CPU seconds of this process (all threads) per callable."""
    best = {k: float("inf") for k in fns}
    if cpu is not None:
        cpu.update({k: float("inf") for k in fns})
    for _ in range(repeat):
        for k, fn in fns.items():
            c0 = time.process_time()
            best[k] = min(best[k], timeit_best(fn, 1))
            if cpu is not None:
                cpu[k] = min(cpu[k], time.process_time() - c0)
    return best


def dask_timings(system, repeat: int) -> dict:
    """2 x 10^4 points on a 1-worker and a 2-worker LocalCluster, both running, timed in turn."""
    import distributed

    kw = _kw(system, n_j=200)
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


GRID_101 = np.linspace(0.0, T, 101)
BASELINES = ("RK45", "DOP853", "LSODA")


def main(repeat: int = 3, subset: int = 20, with_dask: bool = True) -> dict:
    # A run once stalled (not reproduced since): if that happens, say where, then stop.
    faulthandler.dump_traceback_later(1800, exit=True)
    load_before = os.getloadavg()
    system = casmom.MomentSystem(rigid_body(), "gaussian")
    solver = casmom.Cvodes()  # the tolerances of both the sweep (its default) and the scipy loop
    kw = _kw(system)  # solver= left out: the default (compiled when a C compiler is found)
    gkw = {**kw, "t": GRID_101}  # the same sweep with t a 101-point grid, outputs still at the end
    vkw = _kw(system, solver)  # the virtual machine
    npts = J_GRID.size * Q_GRID.size
    tic = time.perf_counter()
    res = sweep(system, **kw)  # compiles the right-hand side (or loads it from the disk cache); warm-up
    first_s = time.perf_counter() - tic
    resg = sweep(system, **gkw)
    resv = sweep(system, **vkw)
    assert res.success.all() and resg.success.all() and resv.success.all(), res.failures()[:3]
    assert (res.meta["solver"]["rtol"], res.meta["solver"]["atol"]) == (solver.rtol, solver.atol)

    def max_rel(a, b):
        return max(float(np.max(np.abs(a[v] - b[v]) / np.abs(b[v]))) for v in ("K_mean", "K_var"))

    rng = np.random.default_rng(1)
    idx = rng.choice(npts, size=subset, replace=False)
    ij = np.array(np.unravel_index(idx, res.shape)).T
    points = [(J_GRID[i], Q_GRID[j]) for i, j in ij]  # the baseline's subset, spread over the grid

    cpu: dict[str, float] = {}
    with LocalBackend(processes=True) as pool:  # one process per core, started once
        sweep(system, backend=pool, **{**kw, "grid": {"J[1]": [12.0], "Q[0]": [0.005]}})
        fns = {
            "sweep_all_threads": lambda: sweep(system, **kw),
            "sweep_grid101_all_threads": lambda: sweep(system, **gkw),
            "sweep_1_thread": lambda: sweep(system, backend=LocalBackend(threads=1), **kw),
            "sweep_processes": lambda: sweep(system, backend=pool, **kw),
            "sweep_processes_grid101": lambda: sweep(system, backend=pool, **gkw),
            "sweep_vm_all_threads": lambda: sweep(system, **vkw),
            "sweep_vm_grid101_all_threads": lambda: sweep(system, **{**vkw, "t": GRID_101}),
        }
        for method in BASELINES:
            fns[f"scipy_{method.lower()}_subset"] = (
                lambda m=method: scipy_loop(system, points, m, solver.rtol, solver.atol)
            )
        seconds = interleaved_best(fns, repeat, cpu)
    for k in ("sweep_processes", "sweep_processes_grid101"):
        cpu.pop(k)  # its work is in the pool's processes

    per_point, cpu_per_point = {}, {}
    agreement = {
        "sweep_grid101_vs_final_time_max_rel": max_rel(resg, res),
        "sweep_compiled_vs_vm_max_rel": max_rel(res, resv),
    }
    ours = np.column_stack([res["K_mean"][tuple(ij.T)], res["K_var"][tuple(ij.T)]])
    for method in BASELINES:
        key = f"scipy_{method.lower()}"
        per_point[key] = seconds.pop(f"{key}_subset") / subset
        cpu_per_point[key] = cpu.pop(f"{key}_subset") / subset
        vals = scipy_loop(system, points, method, solver.rtol, solver.atol)
        agreement[f"sweep_vs_scipy_{method.lower()}_max_rel"] = float(np.max(np.abs(ours - vals) / np.abs(vals)))
    for k, v in seconds.items():
        per_point[k] = v / npts
    for k, v in cpu.items():
        cpu_per_point[k] = v / npts
    if with_dask:
        dsec = dask_timings(system, repeat)
        seconds.update(dsec)
    load_after = os.getloadavg()

    fastest = min(BASELINES, key=lambda m: per_point[f"scipy_{m.lower()}"]).lower()
    fastest_cpu = min(BASELINES, key=lambda m: cpu_per_point[f"scipy_{m.lower()}"]).lower()
    best_sweep = min(v for k, v in seconds.items() if k.startswith("sweep_"))
    ratios = {
        f"per_point_speedup_vs_{b}": per_point[b] / (best_sweep / npts) for b in per_point if b.startswith("scipy")
    }
    g = per_point["sweep_grid101_all_threads"]
    ratios[f"grid101_default_per_point_vs_fastest_scipy_{fastest}"] = per_point[f"scipy_{fastest}"] / g
    ratios[f"grid101_default_per_point_vs_fastest_scipy_{fastest_cpu}_cpu"] = (
        cpu_per_point[f"scipy_{fastest_cpu}"] / cpu_per_point["sweep_grid101_all_threads"]
    )
    ratios["grid101_default_per_point_vs_scipy_dop853"] = per_point["scipy_dop853"] / g
    ratios["default_per_point_vs_scipy_rk45"] = per_point["scipy_rk45"] / per_point["sweep_all_threads"]
    ratios["grid101_over_final_time_cost"] = seconds["sweep_grid101_all_threads"] / seconds["sweep_all_threads"]
    ratios["grid101_over_final_time_cost_cpu"] = cpu["sweep_grid101_all_threads"] / cpu["sweep_all_threads"]
    ratios["vm_grid101_over_final_time_cost"] = (
        seconds["sweep_vm_grid101_all_threads"] / seconds["sweep_vm_all_threads"]
    )
    ratios["compiled_vs_vm"] = seconds["sweep_vm_all_threads"] / seconds["sweep_all_threads"]
    ratios["compiled_vs_vm_cpu"] = cpu["sweep_vm_all_threads"] / cpu["sweep_all_threads"]
    ratios["threads_speedup"] = seconds["sweep_1_thread"] / seconds["sweep_all_threads"]
    ratios["processes_vs_1_thread"] = seconds["sweep_1_thread"] / seconds["sweep_processes"]
    ratios["processes_grid101_over_final_time_cost"] = seconds["sweep_processes_grid101"] / seconds["sweep_processes"]
    if with_dask:
        ratios["dask_2_vs_1_workers"] = seconds["dask_1_workers"] / seconds["dask_2_workers"]
    result = {
        "case": "rigid body, paper case, J[1] x Q[0] = 100 x 100 points, t 0..100 s (t = 100.0, and a 101-point "
        "grid), outputs E[K](100), Var K(100)",
        "tolerances": {"rtol": solver.rtol, "atol": solver.atol,
                       "note": "the same for the sweep (its default solver) and every scipy method"},
        "solver": {"rtol": solver.rtol, "atol": solver.atol, "method": solver.method},
        "rhs_evaluation": res.meta["rhs_evaluation"],
        "first_sweep_seconds_incl_compile_or_cache_load": first_s,
        "points": npts,
        "repeat": repeat,
        "baseline_subset_points": subset,
        "seconds": seconds,
        "cpu_seconds": cpu,
        "seconds_per_point": per_point,
        "cpu_seconds_per_point": cpu_per_point,
        "ratios": ratios,
        "aims": {
            "(a) grid101_cost_independent_of_grid (<= 1.05x)": ratios["grid101_over_final_time_cost"] <= 1.05,
            f"(b) grid101_default_40x_vs_fastest_scipy_{fastest}": (
                ratios[f"grid101_default_per_point_vs_fastest_scipy_{fastest}"] >= 40
            ),
            "(c) grid101_default_under_2_s": seconds["sweep_grid101_all_threads"] < 2.0,
            "(c') grid101_process_pool_under_2_s": seconds["sweep_processes_grid101"] < 2.0,
            "dask_2_workers_1.6x": (ratios.get("dask_2_vs_1_workers", 0) >= 1.6) if with_dask else None,
        },
        "agreement": {**agreement, "numpy_rhs_vs_system_rhs_max_rel": check_rhs(system)},
        "load_average_before_after": [load_before, load_after],
        "note": "2-core VM shared with other agents' jobs while measuring; compare the ratios, taken in one run",
    }
    print(f"sweep of {npts} points (E[K](100), Var K(100)), CVODES and scipy at rtol {solver.rtol:g}, "
          f"atol {solver.atol:g}; best of {repeat}; rhs: {res.meta['rhs_evaluation']}")
    for k, v in seconds.items():
        print(f"  {k:<36}{v:9.3f} s   cpu {cpu.get(k, float('nan')):9.3f} s")
    for k, v in per_point.items():
        print(f"  per point {k:<32}{v * 1e6:9.1f} us   cpu {cpu_per_point.get(k, float('nan')) * 1e6:9.1f} us")
    for k, v in ratios.items():
        print(f"  {k:<52}{v:8.2f}x")
    for k, v in result["agreement"].items():
        print(f"  {k:<52}{v:10.2e}")
    for k, v in result["aims"].items():
        print(f"  aim {k:<48}{v}")
    print(f"  load average before {load_before}, after {load_after}")
    faulthandler.cancel_dump_traceback_later()
    path = write_result("sweep", result)
    print(f"  wrote {path}")
    return result


def only(rhs: str, grid: str, points: int) -> None:
    """One sweep of ``points`` points on one thread (for an instruction count under valgrind)."""
    system = casmom.MomentSystem(rigid_body(), "gaussian")
    kw = _kw(system, casmom.Cvodes() if rhs == "vm" else None, n_j=max(1, points // 100))
    kw["grid"]["Q[0]"] = Q_GRID[: min(points, 100)]
    if grid == "grid101":
        kw["t"] = GRID_101
    res = sweep(system, backend=LocalBackend(threads=1), **kw)
    print(int(np.prod(res.shape)), "points,", res.meta["rhs_evaluation"])


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", nargs=2, metavar=("RHS", "GRID"), help="one sweep: RHS vm|compiled, GRID final|grid101")
    ap.add_argument("--points", type=int, default=100, help="points of the --only sweep")
    ap.add_argument("--repeat", type=int, default=3, help="repeats per timing (best is reported)")
    ap.add_argument("--subset", type=int, default=20, help="points of the scipy loop")
    ap.add_argument("--no-dask", action="store_true", help="skip the Dask LocalCluster timings")
    a = ap.parse_args()
    if a.only:
        only(*a.only, a.points)
    else:
        main(a.repeat, a.subset, not a.no_dask)
