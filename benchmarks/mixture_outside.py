"""The mixture with every default on models and parameters no benchmark was tuned for.

    python benchmarks/mixture_outside.py [--samples 100000] [--only NAME ...]
    python benchmarks/mixture_outside.py --only vanderpol-mu2 --max-components 64 256 1024 --no-estimate

For each case: ``casmom.propagate(..., closure="mixture")`` exactly as a user calls it (default
``Mixture()``, default ``Cvodes()``, the default error estimate), against a Monte Carlo of
``--samples`` paths with its step-halving check (``calibrate_error.reference``). Printed: the
true worst relative variance error over the output times (``calibrate_error.true_error``, the
same measure as the calibration), the estimate and the leg that decided it, whether the solve
was flagged (a ``ClosureErrorWarning`` or a non-success status), the Gaussian closure's true
error for scale, components and wall times. The criterion is the calibration's: a case whose
true error is above 5 % must be flagged (an unflagged one is a silent wrong answer).
``--max-components`` runs the one knob at other budgets (``--no-estimate``: the solve alone,
for a convergence study; the result file then carries the budgets in its name).

Cases (none of them in ``mixture_accuracy.py`` or the calibration):

* ``duffing-q02``    Duffing eps = 1, c = 0.1 at four times the benchmark's noise, Q = 0.2,
                     X0 ~ N((2, 0), 0.1 I), t = 0..20
* ``vanderpol-mu2``  Van der Pol mu = 2 (a relaxation oscillator), Q = 0.05, X0 ~ N((1, 0), 0.1 I), t = 0..20
* ``pendulum-c05``   the pendulum with c = 0.5, Q = 0.1, X0 ~ N((2.5, 0), 0.05 I), t = 0..15
* ``parametric``     dx1 = x2, dx2 = -x1 - x1^3 - 0.1 x2 + 0.3 x1 dB (noise in the stiffness:
                     multiplicative), X0 ~ N((1.5, 0), 0.05 I), t = 0..20
* ``lorenz``         Lorenz-63 (sigma = 10, rho = 28, beta = 8/3) with additive noise Q = 0.5 I,
                     X0 ~ N((1, 1, 20), 0.1 I), t = 0..1
* ``duffing-origin`` Duffing eps = 1, c = 0.1, Q = 0.05 from X0 ~ N(0, I), t = 0..20: a start at a
                     symmetry point of the flow (its drift is odd), where the flow's bend is odd
* ``pendulum-origin`` the pendulum with c = 0.1, Q = 0.05 from X0 ~ N(0, I), t = 0..20 (likewise)
* ``doublewell-barrier`` dx2 = x1 - x1^3 - 0.3 x2 + dB, Q = 0.1, from X0 ~ N(0, 0.05 I), t = 0..20:
                     on the barrier, the paths fall into either well

Writes ``results/mixture_outside.json``.
"""

from __future__ import annotations

import argparse
import sys
import warnings
from pathlib import Path

import casadi as ca
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import machine_info, write_result  # noqa: E402
from calibrate_error import reference, solve, true_error  # noqa: E402
from mixture_accuracy import oscillator  # noqa: E402

import casmom  # noqa: E402


def parametric() -> casmom.SDE:
    x = ca.SX.sym("x", 2)
    return casmom.SDE(x, ca.vertcat(x[1], -x[0] - x[0] ** 3 - 0.1 * x[1]), ca.vertcat(0, 0.3 * x[0]),
                      noise_cov=ca.DM(1.0), name="parametric", state_names=("x1", "x2"))


def lorenz() -> casmom.SDE:
    x = ca.SX.sym("x", 3)
    f = ca.vertcat(10 * (x[1] - x[0]), x[0] * (28 - x[2]) - x[1], x[0] * x[1] - 8 / 3 * x[2])
    return casmom.SDE(x, f, ca.DM.eye(3), noise_cov=0.5 * ca.DM.eye(3), name="lorenz",
                      state_names=("x", "y", "z"))


def cases() -> dict:
    t20 = np.linspace(0, 20, 201)
    return {
        "duffing-q02": (lambda: oscillator("duffing", q0=0.2), t20, [2.0, 0.0], 0.1 * np.eye(2), 0.005),
        "vanderpol-mu2": (lambda: oscillator("vanderpol", mu0=2.0), t20, [1.0, 0.0], 0.1 * np.eye(2), 0.0025),
        "pendulum-c05": (lambda: oscillator("pendulum", q0=0.1, c0=0.5), np.linspace(0, 15, 151), [2.5, 0.0],
                         0.05 * np.eye(2), 0.005),
        "parametric": (parametric, t20, [1.5, 0.0], 0.05 * np.eye(2), 0.005),
        "lorenz": (lorenz, np.linspace(0, 1, 101), [1.0, 1.0, 20.0], 0.1 * np.eye(3), 0.0005),
        "duffing-origin": (lambda: oscillator("duffing"), t20, [0.0, 0.0], np.eye(2), 0.005),
        "pendulum-origin": (lambda: oscillator("pendulum"), t20, [0.0, 0.0], np.eye(2), 0.005),
        "doublewell-barrier": (lambda: oscillator("doublewell", q0=0.1, c0=0.3), t20, [0.0, 0.0], 0.05 * np.eye(2),
                               0.005),
    }


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=100_000)
    ap.add_argument("--only", nargs="*", default=None)
    ap.add_argument("--max-components", type=int, nargs="*", default=None,
                    help="budgets to run instead of the default Mixture()")
    ap.add_argument("--no-estimate", action="store_true", help="error_estimate=False (the solve alone)")
    a = ap.parse_args(argv)
    budgets = a.max_components or [None]
    rows = []
    for name, (factory, t, mean0, cov0, dt) in cases().items():
        if a.only and name not in a.only:
            continue
        sde = factory()
        mean0 = np.asarray(mean0, float)
        ref, rinfo = reference(sde, t, mean0, cov0, dt, a.samples)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            g = casmom.propagate(sde, t, mean0=mean0, cov0=cov0, error_estimate=False, raise_on_failure=False)
        g_true, _ = true_error(g, ref)
        for N in budgets:
            rows.append(run(name, sde, t, mean0, cov0, ref, rinfo, g_true, N, not a.no_estimate))
    tag = ("_" + "_".join(a.only) if a.only else "") + ("_N" + "_".join(map(str, budgets)) if a.max_components else "")
    path = write_result("mixture_outside" + tag + ("_no-estimate" if a.no_estimate else ""),
                        dict(samples=a.samples, rows=rows, machine=machine_info()))
    print(f"wrote {path}; every case above 5 % flagged: {all(r['ok'] for r in rows)}")


def run(name, sde, t, mean0, cov0, ref, rinfo, g_true, N, estimate):
    """One mixture solve of a case against its reference: the row of the table."""
    closure = "mixture" if N is None else casmom.Mixture(max_components=N)
    sol, seconds, flagged = solve(sde, t, mean0, cov0, closure, error_estimate=estimate)
    true, where = true_error(sol, ref)
    e = sol.error
    est = e.worst_relative_variance if e is not None else float("nan")
    row = dict(case=name, max_components=N or casmom.Mixture().max_components, estimate_on=estimate,
               status=str(sol.status), t_reached=float(sol.t[-1]), true=true, true_where=where,
               estimate=est, decided_by=None if e is None else e.decided_by, flagged=flagged,
               ok=bool(flagged or true <= 0.05 or not estimate), gaussian_true=g_true,
               components=int(np.nanmax(sol.components.count)) if sol.components is not None else None,
               seconds=seconds, reference=rinfo, resolved=bool(true > 4 * rinfo["rel_se"]))
    verdict = "ok" if row["ok"] else "SILENT WRONG"
    print(f"{name:14s} mixture({row['max_components']}) true {true:6.1%}{'' if row['resolved'] else '~'} ({where}) "
          f"estimate {est:6.1%} ({row['decided_by']}) flagged {'yes' if flagged else 'no '} {verdict} | "
          f"gaussian true {g_true:6.1%} | {row['components']} components, {seconds:.0f} s, {sol.status} | "
          f"MC halving {rinfo['halving_z']:.1f} s.e., rel s.e. {rinfo['rel_se']:.1%}", flush=True)
    return row


if __name__ == "__main__":
    main()
