"""Calibration of the build-time guard of ``make_system``: measured cumulant-system builds
against the counts of ``casmom.moments.cost`` (T_chain, T_eq, T_neglect), and the fitted coefficients.

    python benchmarks/calibrate_build_cost.py [--stop-after 30] [--quick]

For each model below the orders K rise until a build takes more than ``--stop-after`` seconds
(or the estimate says the next one would take more than twice that). Each build is timed once
(``make_system(sde, 'cumulant:K', build_budget=math.inf)``: the guard itself off), in this
process, after one warm-up build of the smallest order, in CPU seconds of this process (the
build is single-threaded; CPU time does not count the other jobs of a shared machine, which
wall time does; both are recorded). The coefficients
``(c0, c_chain, c_eq, c_neglect)`` of ``t = c0 + c_chain T_chain + c_eq T_eq + c_neglect T_neglect``
are fitted by
non-negative least squares on the relative error (every row divided by its measured time),
and the ratio estimate / measured is reported per build for the fitted coefficients and for
the ones in ``casmom.moments.cost.BUILD_COST`` (what the guard uses; copy the fitted ones
there, rounded up, when they drift).

Models: Ornstein-Uhlenbeck with n = 1, 2, 3 (high orders) and 8, 16 (low orders; linear: the
hierarchy closes, T_neglect = 0), the paper's rigid body (quadratic drift, invariants of degree
2), a cubic 1-state model dx = (-x - x^3) dt + 0.5 dB, a Duffing oscillator (2 states, cubic)
and a Lorenz-96-type model (quadratic, n = 4, 6 at high orders, 12, 24 at low ones: the
regime of bench_scaling.py).

Writes ``benchmarks/results/build_cost.json``.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
import warnings
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import write_result  # noqa: E402
from bench_scaling import lorenz96  # noqa: E402


def cubic():
    import casadi as ca

    import casmom

    x = ca.SX.sym("x")
    return casmom.SDE(x, -x - x**3, ca.SX(0.5), name="cubic")


def duffing():
    import casadi as ca

    import casmom

    x = ca.SX.sym("x", 2)
    return casmom.SDE(x, ca.vertcat(x[1], -x[0] - x[0] ** 3 - 0.1 * x[1]), ca.vertcat(0, 0.3), name="duffing")


def models():
    from casmom.models import ornstein_uhlenbeck, rigid_body

    return {
        "ou1": (lambda: ornstein_uhlenbeck(1), (10, 20, 40, 80, 120, 160, 200, 240)),
        "ou2": (lambda: ornstein_uhlenbeck(2), (4, 8, 16, 24, 32, 40, 48)),
        "ou3": (lambda: ornstein_uhlenbeck(3), (4, 8, 12, 16, 20)),
        "rigid-body": (rigid_body, (2, 4, 6, 8, 10, 12, 14, 16, 18)),
        "cubic": (cubic, (4, 8, 16, 24, 32, 48, 64)),
        "duffing": (duffing, (4, 6, 8, 10, 12, 14, 16, 20)),
        "lorenz96-4": (lambda: lorenz96(4), (2, 3, 4, 5, 6, 7)),
        "lorenz96-6": (lambda: lorenz96(6), (2, 3, 4, 5)),
        # many states, low orders: the regime of benchmarks/bench_scaling.py
        "ou8": (lambda: ornstein_uhlenbeck(8), (3, 4, 5, 6)),
        "ou16": (lambda: ornstein_uhlenbeck(16), (2, 3, 4)),
        "lorenz96-12": (lambda: lorenz96(12), (2, 3, 4)),
        "lorenz96-24": (lambda: lorenz96(24), (2, 3)),
    }


QUICK = {"ou1": 3, "ou2": 3, "ou3": 2, "rigid-body": 4, "cubic": 3, "duffing": 3, "lorenz96-4": 3, "lorenz96-6": 2,
         "ou8": 1, "ou16": 1, "lorenz96-12": 1, "lorenz96-24": 1}


def measure(stop_after: float, quick: bool) -> list[dict]:
    from casmom.moments import make_system
    from casmom.moments.cost import cumulant_build_cost

    rows = []
    for name, (factory, orders) in models().items():
        sde = factory()
        orders = orders[: QUICK[name]] if quick else orders
        make_system(sde, f"cumulant:{orders[0]}", build_budget=math.inf)  # warm-up (imports, caches)
        ratio = None  # measured / estimate of the last build: the next one's prediction
        for K in orders:
            cost = cumulant_build_cost(sde, K)
            if ratio is not None and cost.seconds * ratio > 2 * stop_after:
                print(f"{name:12s} K = {K:3d}: skipped (predicted {cost.seconds * ratio:.3g} s)", flush=True)
                break
            t0, c0 = time.perf_counter(), time.process_time()
            system = make_system(sde, f"cumulant:{K}", build_budget=math.inf)
            seconds, wall = time.process_time() - c0, time.perf_counter() - t0
            rows.append({"model": name, "n": sde.n, "K": K, "moments": int(system.size),
                         "T_chain": cost.chain_terms, "T_eq": cost.equation_terms,
                         "T_neglect": cost.neglect_terms, "rhs_instructions": int(system.rhs.n_instructions()),
                         "build_s": seconds, "build_wall_s": wall})
            ratio = seconds / cost.seconds
            print(f"{name:12s} K = {K:3d}: {system.size:6d} moments, T_eq {cost.equation_terms:9d}, T_neglect "
                  f"{cost.neglect_terms:10d}, build {seconds:8.3f} s", flush=True)
            if seconds > stop_after:
                break
    return rows


def fit(rows: list[dict]) -> tuple[float, ...]:
    """``(c0, c_chain, c_eq, c_neglect) >= 0`` minimizing the sum of squared relative errors."""
    from scipy.optimize import nnls

    t = np.array([r["build_s"] for r in rows])
    X = np.array([[1.0, r["T_chain"], r["T_eq"], r["T_neglect"]] for r in rows])
    scale = X.max(axis=0)
    scale[scale == 0] = 1.0
    c, _ = nnls((X / scale) / t[:, None], np.ones_like(t))
    return tuple(float(v) for v in c / scale)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--stop-after", type=float, default=30.0, help="stop a model's series after a build this long (s)")
    p.add_argument("--quick", action="store_true", help="the first few orders of each model only")
    args = p.parse_args(argv)
    warnings.simplefilter("ignore")
    from casmom.moments.cost import BUILD_COST

    rows = measure(args.stop_after, args.quick)
    fitted = fit(rows)

    def ratio(c, r):
        return (c[0] + c[1] * r["T_chain"] + c[2] * r["T_eq"] + c[3] * r["T_neglect"]) / r["build_s"]

    print(f"\nfitted (c0, c_chain, c_eq, c_neglect) = ({', '.join(f'{c:.3g}' for c in fitted)}); "
          f"in casmom: {BUILD_COST}")
    print(f"{'model':12s} {'K':>4s} {'moments':>8s} {'build s':>9s} {'est/meas (fit)':>15s} {'est/meas (casmom)':>18s}")
    for r in rows:
        r["ratio_fitted"], r["ratio_casmom"] = ratio(fitted, r), ratio(BUILD_COST, r)
        print(f"{r['model']:12s} {r['K']:4d} {r['moments']:8d} {r['build_s']:9.3f} {r['ratio_fitted']:15.2f} "
              f"{r['ratio_casmom']:18.2f}")
    big = [r for r in rows if r["build_s"] >= 1.0]  # where a guard matters: builds of a second or more
    summary = {
        "fitted": fitted, "casmom_BUILD_COST": list(BUILD_COST),
        "ratio_casmom_range_all": [min(r["ratio_casmom"] for r in rows), max(r["ratio_casmom"] for r in rows)],
        "ratio_casmom_range_over_1s": ([min(r["ratio_casmom"] for r in big), max(r["ratio_casmom"] for r in big)]
                                       if big else None),
    }
    print(f"estimate / measured with casmom's coefficients: {summary['ratio_casmom_range_all'][0]:.2f} .. "
          f"{summary['ratio_casmom_range_all'][1]:.2f} (builds >= 1 s: {summary['ratio_casmom_range_over_1s']})")
    command = f"python benchmarks/calibrate_build_cost.py --stop-after {args.stop_after:g}" + (" --quick" if args.quick
                                                                                            else "")
    write_result("build_cost", {"command": command,
                                "stop_after_s": args.stop_after, "rows": rows, **summary})
    return 0


if __name__ == "__main__":
    sys.exit(main())
