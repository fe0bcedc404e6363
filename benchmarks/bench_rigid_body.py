"""The paper's rigid-body case: casmom (CVODES through CasADi) versus scipy solve_ivp.

Both solve the same 13-state moment ODE of the Gaussian closure (mean (3), upper-triangle
covariance (6), E[K], Var K, E[H2], Var H2) over t = 0..100 s with outputs every 0.1 s
(1001 times).  The scipy baseline gets a hand-written numpy right-hand side (the paper's
vector equations, corrected as in docs/errata.md) and RK45 at rtol 1e-8, atol 1e-10.
casmom runs at the same tolerances (the fair comparison) and at its defaults
(rtol 1e-10, atol 1e-14).  Everything is timed in the same run, best of several repeats.

Run from the project root::

    python benchmarks/bench_rigid_body.py            # writes benchmarks/results/rigid_body.json
    python benchmarks/bench_rigid_body.py --repeat 3 # fewer repeats on a busy machine
"""

from __future__ import annotations

import argparse
import time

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


def main(repeat: int = 5) -> dict:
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
    sol_fair = casmom.propagate(system, t, mean0=mean0, cov0=cov0, solver=fair)
    t_first = time.perf_counter() - t0  # includes building the CVODES integrator (cached after)
    sol_default = casmom.propagate(system, t, mean0=mean0, cov0=cov0, solver=default)

    # The bare integrator call, without propagate's validation and Solution building.
    dae = system.dae()
    integ = ca.integrator("bench", "cvodes", dae, 0.0, list(t[1:]), fair.options())
    pvec = system.sde.flat_params(system.sde.resolve_params({}))

    rhs = numpy_rhs(J, Q)

    def scipy_solve(method="RK45", rtol=1e-8, atol=1e-10):
        return solve_ivp(rhs, (t[0], t[-1]), m0, method=method, t_eval=t, rtol=rtol, atol=atol)

    timings = {
        "casmom_fair": timeit_best(lambda: casmom.propagate(system, t, mean0=mean0, cov0=cov0, solver=fair), repeat),
        "casmom_default": timeit_best(
            lambda: casmom.propagate(system, t, mean0=mean0, cov0=cov0, solver=default), repeat
        ),
        "cvodes_call_fair": timeit_best(lambda: integ(x0=m0, p=pvec), repeat),
        "scipy_rk45": timeit_best(scipy_solve, repeat),
        "scipy_dop853": timeit_best(lambda: scipy_solve("DOP853"), repeat),
    }
    rk = scipy_solve()
    dop = scipy_solve("DOP853")
    # A tight reference, independent of both timed runs: DOP853 at rtol 1e-13.
    ref = scipy_solve("DOP853", rtol=1e-13, atol=1e-18).y.T
    A_fair, A_default = packed(sol_fair), packed(sol_default)
    accuracy = {
        "casmom_fair_vs_scipy_rk45": max_rel_diff(A_fair, rk.y.T),
        "casmom_fair_vs_reference": max_rel_diff(A_fair, ref),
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
    base = timings["scipy_rk45"]
    result = {
        "case": "rigid body, paper case: t 0..100 s, 1001 outputs, 13-state Gaussian-closed moment ODE",
        "repeat": repeat,
        "seconds": timings,
        "speedup_vs_scipy_rk45": {k: base / v for k, v in timings.items()},
        "max_relative_difference": accuracy,
        "counts": counts,
        "casmom_build_seconds": t_build,
        "casmom_first_propagate_seconds": t_first,
        "machine": machine_info(),
    }

    print(f"rigid body, paper case ({len(t)} output times, 13 moments); best of {repeat}")
    print(f"  MomentSystem build: {t_build * 1e3:8.2f} ms   first propagate (builds CVODES): {t_first * 1e3:8.2f} ms")
    print(f"  {'solver':<34}{'time/solve':>12}{'speedup vs RK45':>18}")
    labels = {
        "casmom_fair": "casmom.propagate rtol 1e-8/1e-10",
        "casmom_default": "casmom.propagate default 1e-10/1e-14",
        "cvodes_call_fair": "bare CVODES call 1e-8/1e-10",
        "scipy_rk45": "scipy RK45 1e-8/1e-10",
        "scipy_dop853": "scipy DOP853 1e-8/1e-10",
    }
    for k, lab in labels.items():
        print(f"  {lab:<34}{timings[k] * 1e3:>9.2f} ms{base / timings[k]:>15.1f}x")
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
    main(ap.parse_args().repeat)
