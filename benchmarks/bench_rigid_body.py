"""The paper's rigid-body case: casmom (CVODES through CasADi) versus scipy solve_ivp.

Both solve the same 13-state moment ODE of the Gaussian closure (mean (3), upper-triangle
covariance (6), E[K], Var K, E[H2], Var H2) over t = 0..100 s with outputs every 0.1 s
(1001 times).  The scipy baseline gets a hand-written numpy right-hand side (the paper's
vector equations, corrected as in docs/errata.md) and RK45, DOP853 and LSODA at rtol 1e-8,
atol 1e-10; the ratios are against the fastest of the three.  casmom runs at the same
tolerances (the fair comparison; ``error_estimate=False`` and, as a second row, with its
error estimate on) and at its defaults (rtol 1e-10, atol 1e-14).  ``propagate``'s overhead
is measured against the bare CVODES call it makes, both as CasADi's dict call
(``integrator(x0=, p=)``) and through a preallocated buffer (the fastest way to call it
from Python).  Everything is timed in the same run, best of several repeats; ``--profile``
adds the top five entries of a cProfile of ``propagate``.

Run from the project root::

    python benchmarks/bench_rigid_body.py            # writes benchmarks/results/rigid_body.json
    python benchmarks/bench_rigid_body.py --repeat 3 # fewer repeats on a busy machine
    python benchmarks/bench_rigid_body.py --profile  # also the top 5 of a cProfile of propagate
"""

from __future__ import annotations

import argparse
import cProfile
import io
import pstats
import time
import warnings

import casadi as ca
import numpy as np
from _common import machine_info, timeit_best, write_result
from scipy.integrate import solve_ivp

import casmom
from casmom.models import rigid_body
from casmom.models.rigid_body import PAPER_CASE
from casmom.moments import triu_indices

TRI = triu_indices(3)
IU, JU = np.array([i for i, _ in TRI]), np.array([j for _, j in TRI])


def numpy_rhs(J: np.ndarray, Q: np.ndarray):
    """The moment right-hand side in plain numpy, written from the paper's equations:

        mu'    = -J^-1 (mu x J mu) + J^-1 sigma,  sigma = [(J2-J3) S23, (J3-J1) S31, (J1-J2) S12]
        Sigma' = A Sigma + Sigma A^T + J^-1 Q J^-1,  A = df/dw (mu)
        E[K]'  = 1/2 tr(J^-1 Q),   Var K'  = tr(Q R)
        E[H2]' = tr(Q),            Var H2' = 4 tr(J Q J R)

    with R = Sigma + mu mu^T (see tests/test_paper_rigid_body.py::hand_rhs for the
    derivation of the H2 rates).
    """
    J = np.asarray(J, float)
    Q = np.asarray(Q, float)
    c = np.array([(J[1] - J[2]) / J[0], (J[2] - J[0]) / J[1], (J[0] - J[1]) / J[2]])
    D = np.diag(Q / J**2)
    trJiQ, trQ = np.sum(Q / J), np.sum(Q)

    def rhs(t, m):
        mu = m[:3]
        S = np.empty((3, 3))
        S[IU, JU] = m[3:9]
        S[JU, IU] = m[3:9]
        m1, m2, m3 = mu
        dmu = c * np.array([S[1, 2] + m2 * m3, S[0, 2] + m1 * m3, S[0, 1] + m1 * m2])
        A = np.array([[0.0, c[0] * m3, c[0] * m2], [c[1] * m3, 0.0, c[1] * m1], [c[2] * m2, c[2] * m1, 0.0]])
        AS = A @ S
        dS = AS + AS.T + D
        Rd = np.diag(S) + mu**2  # diag(R); Q and J are diagonal, so only it enters
        dVK = np.dot(Q, Rd)
        dVH = 4 * np.dot(J**2 * Q, Rd)
        return np.concatenate([dmu, dS[IU, JU], [0.5 * trJiQ, dVK, trQ, dVH]])

    return rhs


def packed(sol: casmom.Solution) -> np.ndarray:
    """Solution -> (nt, 13) in the packed order."""
    cols = [sol.mean, sol.cov[:, IU, JU]]
    for name in ("K", "H2"):
        inv = sol.invariants[name]
        cols.append(np.column_stack([inv.mean, inv.var]))
    return np.hstack(cols)


def max_rel_diff(a: np.ndarray, b: np.ndarray) -> float:
    """max over components of max_t |a - b| / max_t |b|: each moment judged on its own scale
    (off-diagonal covariances pass through zero, so pointwise relative errors are meaningless)."""
    return float(np.max(np.max(np.abs(a - b), axis=0) / np.max(np.abs(b), axis=0)))


def profile_top(fn, calls: int = 300, top: int = 5) -> list[str]:
    """The ``top`` entries (by own time) of a cProfile of ``calls`` calls of ``fn``."""
    pr = cProfile.Profile()
    pr.enable()
    for _ in range(calls):
        fn()
    pr.disable()
    out = io.StringIO()
    pstats.Stats(pr, stream=out).sort_stats("tottime").print_stats(top)
    lines = out.getvalue().splitlines()
    start = next(i for i, line in enumerate(lines) if "ncalls" in line)
    return [line for line in lines[start : start + top + 1] if line.strip()]


def main(repeat: int = 5, profile: bool = False) -> dict:
    J, Q = PAPER_CASE["J"], PAPER_CASE["Q"]
    mean0, cov0 = PAPER_CASE["mean0"], PAPER_CASE["cov0"]
    t = np.round(np.arange(0.0, PAPER_CASE["t_final"] + 1e-9, PAPER_CASE["dt_out"]), 10)

    t0 = time.perf_counter()
    system = casmom.MomentSystem(rigid_body(), "gaussian")
    t_build = time.perf_counter() - t0
    m0 = casmom.initial_moments(system, mean0, cov0)

    fair = casmom.Cvodes(rtol=1e-8, atol=1e-10)
    default = casmom.Cvodes()
    t0 = time.perf_counter()
    sol_fair = casmom.propagate(system, t, mean0=mean0, cov0=cov0, solver=fair, error_estimate=False)
    t_first = time.perf_counter() - t0  # includes building the CVODES integrator (cached after)
    sol_default = casmom.propagate(system, t, mean0=mean0, cov0=cov0, solver=default, error_estimate=False)
    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the estimate rightly flags the Gaussian closure (16.6 % at t = 100)
        sol_err = casmom.propagate(system, t, mean0=mean0, cov0=cov0, solver=fair)
    t_first_err = time.perf_counter() - t0  # builds the refinement (cumulant:4) system once

    # The bare integrator call, without propagate's validation and Solution building.
    dae = system.dae()
    integ = ca.integrator("bench", "cvodes", dae, 0.0, list(t[1:]), fair.options())
    pvec = system.sde.flat_params(system.sde.resolve_params({}))
    buf, run = integ.buffer()
    xf = np.empty((len(t) - 1, m0.size))

    def bare_buffer():
        buf.set_arg(integ.index_in("x0"), memoryview(m0))
        buf.set_arg(integ.index_in("p"), memoryview(pvec))
        buf.set_res(integ.index_out("xf"), memoryview(xf))
        run()

    def fair_solve():
        return casmom.propagate(system, t, mean0=mean0, cov0=cov0, solver=fair, error_estimate=False)

    compiled = casmom.Cvodes(rtol=1e-8, atol=1e-10, compiled=True)
    sol_compiled = casmom.propagate(system, t, mean0=mean0, cov0=cov0, solver=compiled, error_estimate=False)

    def compiled_solve():
        return casmom.propagate(system, t, mean0=mean0, cov0=cov0, solver=compiled, error_estimate=False)

    def fair_solve_err():
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            return casmom.propagate(system, t, mean0=mean0, cov0=cov0, solver=fair)

    rhs = numpy_rhs(J, Q)

    def scipy_solve(method="RK45", rtol=1e-8, atol=1e-10):
        return solve_ivp(rhs, (t[0], t[-1]), m0, method=method, t_eval=t, rtol=rtol, atol=atol)

    # Interleaved: every repeat times each entry once, in a shuffled turn, so that a burst of load on the
    # shared machine hits all entries alike (the ratios are what this benchmark reports); many
    # calls per repeat for the sub-millisecond ones, so that the best is not one lucky call.
    entries = {
        "casmom_fair": (fair_solve, 20),
        "casmom_fair_error_estimate": (fair_solve_err, 3),
        "casmom_fair_compiled": (compiled_solve, 20),
        "casmom_default": (
            lambda: casmom.propagate(system, t, mean0=mean0, cov0=cov0, solver=default, error_estimate=False), 5
        ),
        "cvodes_call_fair": (lambda: integ(x0=m0, p=pvec), 20),
        "cvodes_buffer_fair": (bare_buffer, 20),
        "scipy_rk45": (scipy_solve, 2),
        "scipy_dop853": (lambda: scipy_solve("DOP853"), 2),
        "scipy_lsoda": (lambda: scipy_solve("LSODA"), 2),
    }
    timings = {k: float("inf") for k in entries}
    order = np.random.default_rng(0)  # a new order each round: no entry always follows scipy's cache sweep
    for _ in range(repeat):
        for k in order.permutation(list(entries)):
            fn, number = entries[k]
            timings[k] = min(timings[k], timeit_best(fn, 1, number=number))
    rk = scipy_solve()
    dop = scipy_solve("DOP853")
    # A tight reference, independent of both timed runs: DOP853 at rtol 1e-13.
    ref = scipy_solve("DOP853", rtol=1e-13, atol=1e-18).y.T
    A_fair, A_default = packed(sol_fair), packed(sol_default)
    accuracy = {
        "casmom_fair_vs_scipy_rk45": max_rel_diff(A_fair, rk.y.T),
        "casmom_fair_vs_reference": max_rel_diff(A_fair, ref),
        "casmom_compiled_vs_reference": max_rel_diff(packed(sol_compiled), ref),
        "casmom_default_vs_reference": max_rel_diff(A_default, ref),
        "scipy_rk45_vs_reference": max_rel_diff(rk.y.T, ref),
        "scipy_dop853_vs_reference": max_rel_diff(dop.y.T, ref),
    }
    integ(x0=m0, p=pvec)
    cv = integ.stats()
    counts = {
        "scipy_rk45_nfev": int(rk.nfev),
        "scipy_dop853_nfev": int(dop.nfev),
        "cvodes_fair_nsteps": int(cv["nsteps"]),
        "cvodes_fair_nfevals": int(cv["nfevals"]),
    }
    fastest = min(("scipy_rk45", "scipy_dop853", "scipy_lsoda"), key=timings.get)
    base = timings[fastest]
    overhead = {
        "over_cvodes_dict_call": timings["casmom_fair"] / timings["cvodes_call_fair"] - 1,
        "over_cvodes_buffer_call": timings["casmom_fair"] / timings["cvodes_buffer_fair"] - 1,
    }
    top = {"error_estimate_off": profile_top(fair_solve)} if profile else {}
    result = {
        "case": "rigid body, paper case: t 0..100 s, 1001 outputs, 13-state Gaussian-closed moment ODE",
        "repeat": repeat,
        "seconds": timings,
        "fastest_scipy": fastest,
        "speedup_vs_fastest_scipy": {k: base / v for k, v in timings.items()},
        "propagate_overhead": overhead,
        "error_estimate_cost": timings["casmom_fair_error_estimate"] / timings["casmom_fair"],
        "profile_top5": top,
        "max_relative_difference": accuracy,
        "counts": counts,
        "casmom_build_seconds": t_build,
        "casmom_first_propagate_seconds": t_first,
        "casmom_first_propagate_error_estimate_seconds": t_first_err,
        "error_estimate_worst_relative_variance": sol_err.error.worst_relative_variance,
        "machine": machine_info(),
    }

    print(f"rigid body, paper case ({len(t)} output times, 13 moments); best of {repeat}")
    print(f"  MomentSystem build: {t_build * 1e3:8.2f} ms   first propagate (builds CVODES): {t_first * 1e3:8.2f} ms")
    print(f"  first propagate with the error estimate (builds cumulant:4 once): {t_first_err * 1e3:8.2f} ms")
    print(f"  {'solver':<44}{'time/solve':>12}{'vs fastest scipy (' + fastest[6:] + ')':>26}")
    labels = {
        "casmom_fair": "casmom.propagate 1e-8/1e-10, no estimate",
        "casmom_fair_error_estimate": "casmom.propagate 1e-8/1e-10, error estimate",
        "casmom_fair_compiled": "casmom.propagate 1e-8/1e-10, compiled rhs",
        "casmom_default": "casmom.propagate default 1e-10/1e-14",
        "cvodes_call_fair": "bare CVODES dict call 1e-8/1e-10",
        "cvodes_buffer_fair": "bare CVODES buffer call 1e-8/1e-10",
        "scipy_rk45": "scipy RK45 1e-8/1e-10",
        "scipy_dop853": "scipy DOP853 1e-8/1e-10",
        "scipy_lsoda": "scipy LSODA 1e-8/1e-10",
    }
    for k, lab in labels.items():
        print(f"  {lab:<44}{timings[k] * 1e3:>9.3f} ms{base / timings[k]:>22.1f}x")
    print(f"  propagate overhead: {overhead['over_cvodes_dict_call']:+.0%} over the dict call, "
          f"{overhead['over_cvodes_buffer_call']:+.0%} over the buffer call; the error estimate costs "
          f"{result['error_estimate_cost']:.1f}x a solve (estimated worst variance error "
          f"{sol_err.error.worst_relative_variance:.1%})")
    for k, lines in top.items():
        print(f"  cProfile of propagate ({k}), top 5 by own time:")
        for line in lines:
            print("    " + line)
    print("  max relative difference (per moment, on its own scale):")
    for k, v in accuracy.items():
        print(f"    {k:<32}{v:10.2e}")
    print(
        f"  rhs evaluations: scipy RK45 {counts['scipy_rk45_nfev']}, DOP853 {counts['scipy_dop853_nfev']}, "
        f"CVODES (1e-8/1e-10) {counts['cvodes_fair_nfevals']} in {counts['cvodes_fair_nsteps']} steps"
    )
    path = write_result("rigid_body", result)
    print(f"  wrote {path}")
    return result


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=5, help="repeats per timing (best is reported)")
    ap.add_argument("--profile", action="store_true", help="also print the top 5 of a cProfile of propagate")
    a = ap.parse_args()
    main(a.repeat, a.profile)
