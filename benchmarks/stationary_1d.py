"""Two 1-D diffusions with an exact stationary law, outside every tuned benchmark.

``dx = f(x) dt + sigma dB`` with ``f = -V'`` has the stationary density ``p ~ exp(-2 V / sigma^2)``,
so its stationary variance is a quadrature (scipy), the exact reference here:

* ``cubic``       V = x^4 / 4, sigma = 1, X0 ~ N(0.5, 0.01): Var x -> sqrt(2) G(3/4) / G(1/4) = 0.4780
* ``doublewell``  V = x^4 / 4 - x^2 / 2, sigma = 0.7, X0 ~ N(0, 0.01) (the unstable point)

For each, on t = 0..40 (201 outputs; the cubic relaxes in about one time unit), with every default:

1. the cumulant ladder (gaussian, cumulant:4, 5, 6, 8) without the estimate, against a
   ``--samples``-path Monte Carlo (default 2e5, seed 5): the worst relative variance error over
   time, and against the exact stationary variance at t = 40;
2. the same closures with the default error estimate: the estimate, the leg that decided it, the
   certificate (``meta['error_estimate']['certificate']``), and whether it warned;
3. ``closure='auto'`` at tol 0.05: what it chose;
4. ``closure='mixture'`` with its estimate on t = 0..20 (``--no-mixture`` skips it: the cubic
   takes about 3 minutes): components, Var x at t = 20 against the exact stationary value.

docs/error_estimate.md ("A refinement the sample contradicts") and docs/mixture.md ("Limits")
quote this run.

    python benchmarks/stationary_1d.py [--samples 200000] [--no-mixture]
"""

from __future__ import annotations

import argparse
import sys
import time
import warnings
from pathlib import Path

import casadi as ca
import numpy as np
from scipy import integrate

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import machine_info, write_result  # noqa: E402

import casmom  # noqa: E402
from casmom.status import ClosureErrorWarning  # noqa: E402

X = ca.SX.sym("x")
CASES = {
    "cubic": dict(drift=-X**3, sigma=1.0, V=lambda z: z**4 / 4, mean0=0.5),
    "doublewell": dict(drift=X - X**3, sigma=0.7, V=lambda z: z**4 / 4 - z**2 / 2, mean0=0.0),
}


def stationary_variance(V, sigma: float) -> float:
    """Var x under p ~ exp(-2 V / sigma^2), by quadrature."""
    def w(z):
        return np.exp(-2.0 * V(z) / sigma**2)

    Z = integrate.quad(w, -np.inf, np.inf, limit=400)[0]
    m1 = integrate.quad(lambda z: z * w(z), -np.inf, np.inf, limit=400)[0] / Z
    m2 = integrate.quad(lambda z: z * z * w(z), -np.inf, np.inf, limit=400)[0] / Z
    return m2 - m1**2


def worst(sol, ref) -> tuple[float, float]:
    a, b = sol.cov[1:, 0, 0], ref.cov[1 : len(sol.t), 0, 0]
    rel = np.abs(a - b) / np.maximum(np.abs(a), np.abs(b))
    k = int(np.argmax(rel))
    return float(rel[k]), float(sol.t[1 + k])


def run_case(name: str, spec: dict, samples: int, mixture: bool) -> dict:
    sde = casmom.SDE(X, spec["drift"], 1.0, noise_cov=spec["sigma"] ** 2, name=name)
    t = np.linspace(0.0, 40.0, 201)
    kw = dict(mean0=[spec["mean0"]], cov0=0.01)
    exact = stationary_variance(spec["V"], spec["sigma"])
    out = {"case": name, "exact_stationary_var": exact, "closures": [], "mixture": None}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        mc = casmom.monte_carlo(sde, t, **kw, samples=samples, seed=5)
        for spec_ in ["gaussian", "cumulant:4", "cumulant:5", "cumulant:6", "cumulant:8"]:
            plain = casmom.propagate(sde, t, **kw, closure=spec_, error_estimate=False, raise_on_failure=False)
            w_mc, where = worst(plain, mc)
            with warnings.catch_warnings(record=True) as caught:
                warnings.simplefilter("always")
                est = casmom.propagate(sde, t, **kw, closure=spec_, raise_on_failure=False)
            info = est.meta.get("error_estimate") or {}
            row = {
                "closure": spec_, "status": str(plain.status), "true_worst": w_mc, "true_where_t": where,
                "var_end": float(plain.cov[-1, 0, 0]), "vs_exact_end": float(plain.cov[-1, 0, 0] / exact - 1),
                "estimate": None if est.error is None else est.error.worst_relative_variance,
                "decided_by": None if est.error is None else est.error.decided_by,
                "certificate": info.get("certificate"), "refinement_worst": info.get("refinement_worst"),
                "sampled_upper": None if est.error is None or not est.error.sampled else est.error.sampled.get("upper"),
                "warned": any(issubclass(c.category, ClosureErrorWarning) for c in caught),
            }
            out["closures"].append(row)
            shown = "none" if row["estimate"] is None else format(row["estimate"], "6.2%")
            print(f"{name:10s} {spec_:11s} true {w_mc:6.2%} (t = {where:4.1f}) end vs exact "
                  f"{row['vs_exact_end']:+6.2%}  estimate {shown} "
                  f"({row['decided_by']}, certificate {row['certificate']}) warned {row['warned']}")
        t0 = time.perf_counter()
        auto = casmom.propagate(sde, t, **kw, closure="auto", tol=0.05)
        out["auto"] = {"chosen": auto.meta["auto"]["chosen"], "seconds": time.perf_counter() - t0,
                       "worst_vs_mc": worst(auto, mc)[0], "tried": auto.meta["auto"]["tried"]}
        print(f"{name:10s} auto tol 0.05: {out['auto']['chosen']}, worst against the Monte Carlo "
              f"{out['auto']['worst_vs_mc']:.2%}, {out['auto']['seconds']:.1f} s")
        if mixture:
            tm = t[t <= 20.0]
            t0 = time.perf_counter()
            m = casmom.propagate(sde, tm, **kw, closure="mixture", raise_on_failure=False)
            out["mixture"] = {
                "status": str(m.status), "components": m.meta["mixture"]["components"],
                "var_20": float(m.cov[-1, 0, 0]), "vs_exact_20": float(m.cov[-1, 0, 0] / exact - 1),
                "estimate": None if m.error is None else m.error.worst_relative_variance,
                "decided_by": None if m.error is None else m.error.decided_by,
                "seconds_with_estimate": time.perf_counter() - t0,
            }
            mx = out["mixture"]
            print(f"{name:10s} mixture: {mx['components']} components, Var x(20) {mx['var_20']:.4f} against "
                  f"{exact:.4f} ({mx['vs_exact_20']:+.1%}), estimate {mx['estimate']:.1%} ({mx['decided_by']}), "
                  f"{mx['seconds_with_estimate']:.1f} s")
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=200_000)
    ap.add_argument("--no-mixture", action="store_true")
    a = ap.parse_args(argv)
    results = [run_case(name, spec, a.samples, not a.no_mixture) for name, spec in CASES.items()]
    path = write_result("stationary_1d", {"results": results, "samples": a.samples, "machine": machine_info()})
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
