"""Calibration of propagate's error estimate against Monte Carlo.

For each case (the shipped models and three nonlinear oscillators) and closure: the
estimated worst relative variance error ``sol.error.worst_relative_variance`` (the maximum
over output times of ``|refined - closure| / closure`` for every state variance and every
invariant variance), whether ``propagate`` flagged it (a ``ClosureErrorWarning``, or a
``not_realizable`` status), and the true worst relative variance error against a
``casmom.monte_carlo`` reference (same maximum over the same series), with the reference's
own relative standard error of a variance, ``sqrt(2 / N)``.

Criteria (issue 12): every case whose true error is above 5 % is flagged; no estimate
exceeds a true error above 1 % by more than 10x.  A true error within 4 reference standard
errors is not resolved by the reference (marked ``~``).

Run from the project root::

    python benchmarks/calibrate_error.py --samples 20000         # ~2 min on 2 shared cores
    python benchmarks/calibrate_error.py --samples 100000 --md docs/error_estimate_table.md
"""

from __future__ import annotations

import argparse
import time
import warnings

import casadi as ca
import numpy as np
from _common import write_result

import casmom
from casmom.models import MODELS
from casmom.propagate import ClosureErrorWarning, NotRealizableWarning


def duffing(eps: float = 1.0, c: float = 0.1, s: float = 0.3) -> casmom.SDE:
    """Hardening Duffing oscillator ``x'' = -x - eps x^3 - c x' + s xi``."""
    x = ca.SX.sym("x", 2)
    return casmom.SDE(x, ca.vertcat(x[1], -x[0] - eps * x[0] ** 3 - c * x[1]), ca.vertcat(0, s),
                      state_names=("x", "v"), name="duffing")


def van_der_pol(mu: float = 1.0, s: float = 0.3) -> casmom.SDE:
    """Van der Pol oscillator ``x'' = mu (1 - x^2) x' - x + s xi``."""
    x = ca.SX.sym("x", 2)
    return casmom.SDE(x, ca.vertcat(x[1], mu * (1 - x[0] ** 2) * x[1] - x[0]), ca.vertcat(0, s),
                      state_names=("x", "v"), name="van-der-pol")


def pendulum(c: float = 0.1, s: float = 0.3) -> casmom.SDE:
    """Damped pendulum ``th'' = -sin th - c th' + s xi`` (not polynomial)."""
    x = ca.SX.sym("x", 2)
    return casmom.SDE(x, ca.vertcat(x[1], -ca.sin(x[0]) - c * x[1]), ca.vertcat(0, s),
                      state_names=("th", "om"), name="pendulum")


def cases(fast: bool):
    """(label, sde, mean0, cov0, t grid, mc dt, closures)."""
    rb, tb, ou = MODELS["rigid-body"], MODELS["two-body"], MODELS["ornstein-uhlenbeck"]
    out = [
        ("ornstein-uhlenbeck (defaults)", ou.factory(), ou.mean0, ou.cov0, np.linspace(0, ou.t_final, 101), None,
         ["gaussian"]),
        ("rigid-body (paper case, t = 0..100)", rb.factory(), rb.mean0, rb.cov0, np.linspace(0, 100, 201), 0.05,
         ["gaussian", "cumulant:3", "cumulant:4", "cumulant:5"]),
        ("duffing eps=1 c=0.1 s=0.3, x0=(2,0), cov0=0.05 I, t = 0..10", duffing(), np.array([2.0, 0.0]),
         0.05 * np.eye(2), np.linspace(0, 10, 101), 0.0125, ["gaussian", "linearized", "cumulant:4"]),
        ("van der Pol mu=1 s=0.3, x0=(2,0), cov0=0.05 I, t = 0..20", van_der_pol(), np.array([2.0, 0.0]),
         0.05 * np.eye(2), np.linspace(0, 20, 201), 0.0125, ["gaussian", "cumulant:3"]),
        ("pendulum c=0.1 s=0.3, th0=(2.5,0), cov0=0.05 I, t = 0..10", pendulum(), np.array([2.5, 0.0]),
         0.05 * np.eye(2), np.linspace(0, 10, 101), 0.025,
         ["gaussian", "linearized", ("gaussian", "mixture:max_components=16")]),
        ("duffing small amplitude, x0=(0.3,0), cov0=0.01 I, t = 0..10", duffing(), np.array([0.3, 0.0]),
         0.01 * np.eye(2), np.linspace(0, 10, 101), 0.0125, ["gaussian"]),
    ]
    if not fast:
        out.insert(2, ("two-body (defaults, t = 0..10)", tb.factory(), tb.mean0, tb.cov0,
                       np.round(np.arange(0, 10 + 1e-9, 0.1), 10), tb.mc_dt,
                       ["gaussian", ("gaussian", "mixture:max_components=16")]))
    return out


def variance_series(sol) -> dict[str, np.ndarray]:
    out = {f"Var {nm}": sol.cov[:, i, i] for i, nm in enumerate(sol.state_names)}
    out.update({f"Var {u}": inv.var for u, inv in sol.invariants.items()})
    return out


def true_error(sol, mc) -> tuple[float, str]:
    """max_k |Var_closure - Var_mc| / Var_mc over the times the closure reached (t > t0)."""
    ref = variance_series(mc)
    best, where = 0.0, ""
    k = len(sol.t)
    for label, v in variance_series(sol).items():
        r = ref[label][1:k]
        rel = np.abs(v[1:k] - r) / np.abs(r)
        j = int(np.nanargmax(rel))
        if rel[j] > best:
            best, where = float(rel[j]), f"{label} at t = {sol.t[1 + j]:g}"
    return best, where


def main(samples: int, fast: bool, md: str | None) -> dict:
    rows = []
    se = np.sqrt(2.0 / samples)
    for label, sde, mean0, cov0, t, dt, closures in cases(fast):
        t0 = time.perf_counter()
        mc = casmom.monte_carlo(sde, t, mean0=mean0, cov0=cov0, samples=samples, seed=2026, dt=dt)
        t_mc = time.perf_counter() - t0
        for closure in closures:
            # an entry (closure, refinement) estimates against that refinement (error_estimate=refinement)
            closure, estimate = closure if isinstance(closure, tuple) else (closure, True)
            with warnings.catch_warnings(record=True) as caught:
                warnings.simplefilter("always")
                t0 = time.perf_counter()
                sol = casmom.propagate(sde, t, mean0=mean0, cov0=cov0, closure=closure, raise_on_failure=False,
                                       error_estimate=estimate)
                t_solve = time.perf_counter() - t0
            flagged_by = [w.category.__name__ for w in caught
                          if issubclass(w.category, (ClosureErrorWarning, NotRealizableWarning))
                          or sol.status != "success"]
            true, where = true_error(sol, mc)
            est = sol.error.worst_relative_variance if sol.error is not None else float("nan")
            info = sol.meta.get("error_estimate", {})
            flagged = bool(flagged_by) or sol.status != "success"
            ok_flag = flagged or true <= 0.05
            ok_ratio = not (true > 0.01 and est > 10 * true)
            rows.append({
                "case": label, "closure": closure if estimate is True else f"{closure}, error_estimate='{estimate}'",
                "status": str(sol.status), "t_reached": float(sol.t[-1]),
                "estimator": info.get("estimator"), "refinement": info.get("refinement"),
                "estimated": est, "estimated_until": info.get("estimated_until"),
                "true": true, "true_where": where, "mc_rel_se": se, "resolved": true > 4 * se,
                "flagged": flagged, "ok_flag": ok_flag, "ok_ratio": ok_ratio,
                "solve_seconds": t_solve, "mc_seconds": t_mc,
            })
            r = rows[-1]
            print(f"{label[:38]:38s} {r['closure']:11s} est {est:8.2%} true {true:8.2%}{'' if r['resolved'] else '~'} "
                  f"flag {'yes' if flagged else 'no ':3s} {'OK' if ok_flag and ok_ratio else 'MISS'} "
                  f"({r['estimator']}, {sol.status}, t={sol.t[-1]:g})", flush=True)
    result = {"samples": samples, "mc_rel_se_of_variance": se, "rows": rows,
              "all_flagged": all(r["ok_flag"] for r in rows), "all_within_10x": all(r["ok_ratio"] for r in rows)}
    if md:
        lines = [
            f"| case | closure | estimator (refinement) | estimated | true (MC, {samples} paths) | flagged "
            f"| criteria | build + solve + estimate |",
            "|---|---|---|---|---|---|---|---|",
        ]
        for r in rows:
            until = "" if r["estimated_until"] is None or r["estimated_until"] >= r["t_reached"] else \
                f", estimated to t = {r['estimated_until']:g}"
            status = "" if r["status"] == "success" else f" ({r['status']} at t = {r['t_reached']:g})"
            lines.append(
                f"| {r['case']} | `{r['closure']}`{status} | {r['estimator']} ({r['refinement'] or '-'}) | "
                f"{r['estimated']:.2%}{until} | {r['true']:.2%}{'' if r['resolved'] else ' ~'} ({r['true_where']}) | "
                f"{'yes' if r['flagged'] else 'no'} | {'ok' if r['ok_flag'] and r['ok_ratio'] else 'MISS'} | "
                f"{r['solve_seconds']:.2g} s |"
            )
        from pathlib import Path

        Path(md).write_text("\n".join(lines) + "\n")
        print(f"wrote {md}")
    path = write_result("calibrate_error", result)
    print(f"wrote {path}; every >5% case flagged: {result['all_flagged']}; no estimate > 10x a true error > 1%: "
          f"{result['all_within_10x']}")
    return result


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=20000, help="Monte Carlo paths per case")
    ap.add_argument("--fast", action="store_true", help="skip the two-body case (its Monte Carlo is the slow one)")
    ap.add_argument("--md", default=None, help="also write the table as markdown to this file")
    a = ap.parse_args()
    main(a.samples, a.fast, a.md)
