"""What the default error estimate costs: ``propagate`` with its default estimate against the same
solve with ``error_estimate=False``, for every shipped model (their CLI default cases), the
oscillators of the mixture benchmark, and the two-body problem with J2 -- the case that once took
1,000 times the solve (the linearized refinement chasing a finite escape to max_num_steps).

Rows (each solve on a prebuilt system, best of ``--repeat`` after one warm-up call that builds the
refinement system and the Monte Carlo kernel; the first call's time is reported too):

* ``solve``: ``error_estimate=False``;
* ``refinement``: ``error_estimate='refinement'`` (the refinement leg alone);
* ``default``: ``error_estimate=True`` (refinement + sampled check, within the budget of
  ``casmom.estimate``: 20 x the solve or 0.5 s);
* the ratios default / solve and refinement / solve.

For the J2 case also the table of issue 27: ``make_system``, the solve, the default, the
linearized closure alone (its escape), and ``monte_carlo`` with 20,000 paths at dt = 0.002.

    python benchmarks/estimate_cost.py [--repeat 3] [--only rigid-body two-body-j2]
"""

from __future__ import annotations

import argparse
import sys
import time
import warnings
from pathlib import Path

import casadi as ca
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import machine_info, write_result  # noqa: E402

import casmom  # noqa: E402
from casmom.models import MODELS  # noqa: E402


def two_body_j2() -> casmom.SDE:
    """The two-body problem with the J2 perturbation in canonical units (mu = 1, R = 0.8, J2 a
    Param, default 1e-3), white-noise accelerations Q = 1e-6 I; invariants h_z (invariant under
    J2: the perturbation is axisymmetric) and h^2 = |r x v|^2."""
    r, v = ca.SX.sym("r", 3), ca.SX.sym("v", 3)
    J2 = ca.SX.sym("J2")
    R = 0.8
    rn = ca.sqrt(ca.sumsqr(r))
    zz = 5 * r[2] ** 2 / rn**2
    k = -1.5 * J2 * R**2 / rn**5
    acc = -r / rn**3 + k * ca.vertcat(r[0] * (1 - zz), r[1] * (1 - zz), r[2] * (3 - zz))
    h = ca.cross(r, v)
    return casmom.SDE(ca.vertcat(r, v), ca.vertcat(v, acc), ca.vertcat(ca.SX.zeros(3, 3), ca.SX.eye(3)),
                      noise_cov=1e-6 * ca.SX.eye(3), params=[casmom.Param("J2", J2, 1e-3)],
                      invariants={"hz": h[2], "h2": ca.sumsqr(h)}, name="two-body J2",
                      state_names=("x", "y", "z", "vx", "vy", "vz"))


def oscillator(kind: str, q: float = 0.05) -> casmom.SDE:
    """The mixture benchmark's oscillators with velocity noise of intensity ``q``: Duffing
    (eps = 1, c = 0.1), damped pendulum (c = 0.1), Van der Pol (mu = 0.5)."""
    x = ca.SX.sym("x", 2)
    acc = {"duffing": -x[0] - x[0] ** 3 - 0.1 * x[1], "pendulum": -ca.sin(x[0]) - 0.1 * x[1],
           "vanderpol": 0.5 * (1 - x[0] ** 2) * x[1] - x[0]}[kind]
    return casmom.SDE(x, ca.vertcat(x[1], acc), ca.vertcat(0, 1), noise_cov=ca.SX(q), name=kind)


def cases() -> dict:
    out = {}
    for name, case in MODELS.items():
        t = np.linspace(0.0, case.t_final, int(round(case.t_final / case.dt_out)) + 1)
        out[name] = (case.factory(), case.closure, t, case.mean0, case.cov0)
    t20 = np.linspace(0.0, 20.0, 201)
    for kind, m0 in (("duffing", [2.0, 0.0]), ("pendulum", [2.0, 0.0]), ("vanderpol", [1.0, 0.0])):
        out[kind] = (oscillator(kind), "gaussian", t20, np.array(m0), 0.1 * np.eye(2))
    out["two-body-j2"] = (two_body_j2(), "gaussian", np.linspace(0.0, 10.0, 101),
                          np.array([1.0, 0, 0.1, 0, 1.0, 0.2]), np.diag([1e-4] * 3 + [1e-5] * 3))
    return out


def timed(fn, repeat: int) -> tuple[float, object]:
    best, out = np.inf, None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return best, out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--only", nargs="*", default=None)
    a = ap.parse_args()
    rows = {}
    warnings.simplefilter("ignore")
    for name, (sde, closure, t, m0, c0) in cases().items():
        if a.only and name not in a.only:
            continue
        t0 = time.perf_counter()
        system = casmom.make_system(sde, closure)
        build = time.perf_counter() - t0
        kw = dict(mean0=m0, cov0=c0, raise_on_failure=False)
        t0 = time.perf_counter()
        first = casmom.propagate(system, t, **kw)  # builds the refinement system and the Monte Carlo kernel
        first_default = time.perf_counter() - t0
        solve, _ = timed(lambda s=system, t=t, kw=kw: casmom.propagate(s, t, **kw, error_estimate=False), a.repeat)
        refine, _ = timed(lambda s=system, t=t, kw=kw: casmom.propagate(s, t, **kw, error_estimate="refinement"),
                          a.repeat)
        default, sol = timed(lambda s=system, t=t, kw=kw: casmom.propagate(s, t, **kw), a.repeat)
        info = sol.meta.get("error_estimate", {})
        row = {"closure": closure, "outputs": len(t), "build_s": build, "first_default_s": first_default,
               "solve_s": solve, "refinement_s": refine, "default_s": default,
               "refinement_over_solve": refine / solve, "default_over_solve": default / solve,
               "estimate": sol.error.worst_relative_variance if sol.error is not None else None,
               "decided_by": sol.error.decided_by if sol.error is not None else None,
               "sampled_paths": (sol.error.sampled or {}).get("paths") if sol.error is not None else None,
               "budget_s": info.get("budget_seconds"), "note": info.get("note"), "status": str(first.status)}
        rows[name] = row
        print(f"{name:20s} {closure:10s} solve {solve * 1e3:9.2f} ms  refinement {refine * 1e3:9.2f} ms "
              f"({row['refinement_over_solve']:6.1f}x)  default {default * 1e3:9.2f} ms "
              f"({row['default_over_solve']:6.1f}x)  first default {first_default:6.2f} s  estimate "
              f"{row['estimate']!s:.6} by {row['decided_by']} ({row['sampled_paths']} paths)", flush=True)
    j2 = {}
    if not a.only or "two-body-j2" in a.only:
        sde, _, t, m0, c0 = cases()["two-body-j2"]
        t0 = time.perf_counter()
        g = casmom.make_system(sde, "gaussian")
        j2["make_system_gaussian_s"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        casmom.propagate(g, t, mean0=m0, cov0=c0, error_estimate=False)
        j2["solve_no_estimate_s"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        sol = casmom.propagate(g, t, mean0=m0, cov0=c0)
        j2["default_first_s"] = time.perf_counter() - t0
        j2["default_estimate"] = sol.error.worst_relative_variance if sol.error is not None else None
        j2["default_note"] = sol.meta["error_estimate"].get("note")
        t0 = time.perf_counter()
        lin = casmom.propagate(casmom.make_system(sde, "linearized"), t, mean0=m0, cov0=c0, error_estimate=False,
                               raise_on_failure=False)
        j2["linearized_alone_s"] = time.perf_counter() - t0
        j2["linearized_status"], j2["linearized_message"] = str(lin.status), lin.message[:400]
        t0 = time.perf_counter()
        casmom.monte_carlo(sde, t, mean0=m0, cov0=c0, samples=20_000, seed=1, dt=0.002)
        j2["monte_carlo_20000_s"] = time.perf_counter() - t0
        for k, v in j2.items():
            print(f"J2 {k}: {v}")
    path = write_result("estimate_cost", {"machine": machine_info(), "rows": rows, "j2": j2})
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
