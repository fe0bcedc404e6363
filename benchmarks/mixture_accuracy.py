"""The Gaussian mixture with its default options against the Gaussian closure and a Monte Carlo.

Every case runs ``closure=casmom.Mixture()`` -- no per-case options (``--max-components N``
runs the one knob at another value for a convergence study). Cases (parameters below, so
each can be rerun):

* ``duffing``   dx1 = x2, dx2 = -x1 - eps x1^3 - c x2 + dB,  eps = 1, c = 0.1, Q = 0.05,
                X0 ~ N((2, 0), 0.1 I), t = 0..20
* ``pendulum``  dx1 = x2, dx2 = -sin x1 - c x2 + dB,  c = 0.1, Q = 0.05, X0 ~ N((2, 0), 0.1 I), t = 0..20
* ``vanderpol`` dx1 = x2, dx2 = mu (1 - x1^2) x2 - x1 + dB,  mu = 0.5, Q = 0.05, X0 ~ N((1, 0), 0.1 I), t = 0..20
* ``pendulum-lownoise``  the pendulum with c = 0.1, Q = 0.002, X0 ~ N((1.5, 0), 0.02 I), t = 0..20
* ``vanderpol-lownoise`` Van der Pol with mu = 0.5, Q = 0.002, X0 ~ N((1, 0), 0.02 I), t = 0..20
* ``duffing-softening``  the Duffing form with eps = -0.1 (softening; barrier at |x1| = sqrt(10)),
                c = 0.1, Q = 0.002, X0 ~ N((2, 0), 0.02 I), t = 0..20
* ``doublewell`` dx1 = x2, dx2 = x1 - x1^3 - c x2 + dB,  c = 0.1, Q = 0.005, X0 ~ N((1.5, 0), 0.02 I),
                t = 0..20 (energy above the barrier: paths cross the separatrix, settle in either well)
* ``rigid-body-q10``  casmom.models.rigid_body with Q = 10x the paper's, the paper's X0, t = 0..100
* ``two-body``  casmom.models.two_body defaults, the default case, t = 0..10

For each: the Gaussian closure, the mixture, and a Monte Carlo of ``--samples`` paths
(default 10^5) at the step ``dt`` and at ``dt/2`` (the step-halving check: the change between
the two in Monte Carlo standard errors). Reported at the listed times: the largest relative
error of a state variance and of an invariant variance, the largest mean error in standard
deviations, the number of components, and the solve times of the mixture and of the
``dt`` Monte Carlo in the same run (the mixture's one-off compilation is a warm-up, not
timed). Machine load (1-minute average) is recorded before and after each case.

    python benchmarks/mixture_accuracy.py duffing pendulum vanderpol
    python benchmarks/mixture_accuracy.py pendulum-lownoise vanderpol-lownoise duffing-softening
    python benchmarks/mixture_accuracy.py rigid-body-q10 two-body
    python benchmarks/mixture_accuracy.py duffing vanderpol --default-solver --tag default-solver

The mixture's solver is ``SOLVER`` (compiled, rtol 1e-7); ``--default-solver`` runs it with
``propagate``'s own default, ``Cvodes()``, as a user who passes no solver gets it.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
import warnings

import casadi as ca
import numpy as np

sys.path.insert(0, str(__import__("pathlib").Path(__file__).resolve().parent))
from _common import machine_info, write_result  # noqa: E402

import casmom  # noqa: E402
from casmom.models import get_case, rigid_body, two_body  # noqa: E402
from casmom.models.rigid_body import PAPER_CASE  # noqa: E402

#: the mixture's solver: compiled right-hand side (built once, cached on disk; the build is not
#: timed), tolerances far below the closure's error
SOLVER = casmom.Cvodes(rtol=1e-7, atol=1e-13, compiled=True)


def oscillator(kind: str, q0: float = 0.05, c0: float = 0.1, eps0: float = 1.0, mu0: float = 0.5) -> casmom.SDE:
    """``kind``: 'duffing' (eps0 < 0 softens), 'pendulum', 'vanderpol' or 'doublewell'
    (dx2 = x1 - x1^3 - c x2 + dB); noise intensity ``q0``, damping ``c0``."""
    x = ca.SX.sym("x", 2)
    q = ca.SX.sym("q")
    c = ca.SX.sym("c")
    params = [casmom.Param("q", q, q0), casmom.Param("c", c, c0)]
    if kind == "duffing":
        eps = ca.SX.sym("eps")
        acc = -x[0] - eps * x[0] ** 3 - c * x[1]
        params.append(casmom.Param("eps", eps, eps0))
    elif kind == "doublewell":
        acc = x[0] - x[0] ** 3 - c * x[1]
    elif kind == "pendulum":
        acc = -ca.sin(x[0]) - c * x[1]
    else:
        mu = ca.SX.sym("mu")
        acc = mu * (1 - x[0] ** 2) * x[1] - x[0] + 0 * c
        params.append(casmom.Param("mu", mu, mu0))
    return casmom.SDE(
        state=x,
        drift=ca.vertcat(x[1], acc),
        diffusion=ca.vertcat(0, 1),
        noise_cov=q,
        params=tuple(params),
        state_names=("x1", "x2"),
        name=kind,
    )


def cases():
    """The cases by name: SDE factory, initial state, grid, reported times and Monte Carlo step.
    No mixture options: every case runs ``casmom.Mixture()`` (or ``--max-components``)."""
    osc = dict(t=np.linspace(0, 20, 201), report=[5, 10, 15, 20], dt=0.01)
    out = {
        "duffing": dict(sde=lambda: oscillator("duffing"), mean0=np.array([2.0, 0.0]), cov0=0.1 * np.eye(2), **osc),
        "pendulum": dict(sde=lambda: oscillator("pendulum"), mean0=np.array([2.0, 0.0]), cov0=0.1 * np.eye(2), **osc),
        "vanderpol": dict(sde=lambda: oscillator("vanderpol"), mean0=np.array([1.0, 0.0]), cov0=0.1 * np.eye(2),
                          **osc),
        # the dynamics, not the noise, bend the distribution: Q = 0.002, a narrower X0
        "pendulum-lownoise": dict(sde=lambda: oscillator("pendulum", q0=0.002), mean0=np.array([1.5, 0.0]),
                                  cov0=0.02 * np.eye(2), **osc),
        "vanderpol-lownoise": dict(sde=lambda: oscillator("vanderpol", q0=0.002), mean0=np.array([1.0, 0.0]),
                                   cov0=0.02 * np.eye(2), **osc),
        "duffing-softening": dict(sde=lambda: oscillator("duffing", q0=0.002, eps0=-0.1), mean0=np.array([2.0, 0.0]),
                                  cov0=0.02 * np.eye(2), **osc),
        # a miss, kept to rerun: the initial energy is just above the barrier, paths cross the
        # separatrix and damping traps them in either well (a bimodal, x1-symmetric-ish state)
        "doublewell": dict(sde=lambda: oscillator("doublewell", q0=0.005), mean0=np.array([1.5, 0.0]),
                           cov0=0.02 * np.eye(2), **osc),
        "rigid-body-q10": dict(sde=lambda: rigid_body(Q=10 * PAPER_CASE["Q"]), mean0=PAPER_CASE["mean0"],
                               cov0=PAPER_CASE["cov0"], t=np.linspace(0, 100, 1001), report=[25, 50, 75, 100],
                               dt=0.05),
    }
    tb = get_case("two-body")
    out["two-body"] = dict(sde=two_body, mean0=tb.mean0, cov0=tb.cov0, t=np.arange(0, 201) * 0.05, report=[5, 10],
                           dt=tb.mc_dt)
    return out


def errors(sol, mc, k):
    var_err = np.max(np.abs(np.diag(sol.cov[k]) / np.diag(mc.cov[k]) - 1))
    mean_sd = np.max(np.abs(sol.mean[k] - mc.mean[k]) / np.sqrt(np.diag(mc.cov[k])))
    inv = {u: float(sol.invariants[u].var[k] / mc.invariants[u].var[k] - 1) for u in sol.invariants}
    return float(var_err), float(mean_sd), inv


def load() -> float:
    """The 1-minute load average (the machine is shared: timings are read with it)."""
    return float(os.getloadavg()[0])


def run_case(name, spec, samples, seed, mixture, solver=SOLVER):
    sde = spec["sde"]()
    t = spec["t"]
    kw = dict(mean0=spec["mean0"], cov0=spec["cov0"])
    load0 = load()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        g = casmom.propagate(sde, t, **kw, error_estimate=False)
        casmom.propagate(sde, t[:2], **kw, closure=mixture, solver=solver, error_estimate=False)  # compile
        t0 = time.perf_counter()
        m = casmom.propagate(sde, t, **kw, closure=mixture, solver=solver, error_estimate=False)
        t_mix = time.perf_counter() - t0
        t0 = time.perf_counter()
        mc = casmom.monte_carlo(sde, t, **kw, samples=samples, seed=seed, dt=spec["dt"])
        t_mc = time.perf_counter() - t0
        mc2 = casmom.monte_carlo(sde, t, **kw, samples=samples, seed=seed + 1, dt=spec["dt"] / 2)
    rows = []
    for tr in spec["report"]:
        k = int(np.argmin(np.abs(t - tr)))
        gv, gm, gi = errors(g, mc, k)
        mv, mm, mi = errors(m, mc, k)
        se = np.max(np.diag(mc.cov_se[k]) / np.diag(mc.cov[k]))
        halving = np.max(
            np.abs(np.diag(mc2.cov[k]) - np.diag(mc.cov[k])) / np.hypot(np.diag(mc.cov_se[k]), np.diag(mc2.cov_se[k]))
        )
        rows.append(dict(t=float(t[k]), gauss_var=gv, gauss_mean_sd=gm, mix_var=mv, mix_mean_sd=mm, gauss_inv=gi,
                         mix_inv=mi, mc_var_rel_se=float(se), halving_z=float(halving),
                         components=int(m.components.count[k])))
    mx = m.meta["mixture"]
    return dict(case=name, samples=samples, mixture=mixture.describe(), settings=mx.get("settings"),
                solver=str(solver if solver is not None else casmom.Cvodes()), status=str(m.status), mixture_seconds=t_mix, mc_seconds=t_mc,
                splits=mx["splits"], merges=mx.get("merges"), tests=mx.get("tests"),
                components_recorded=int(m.components.weight.size), load=[load0, load()], rows=rows)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("cases", nargs="*", default=["duffing", "pendulum", "vanderpol"])
    ap.add_argument("--samples", type=int, default=100_000)
    ap.add_argument("--seed", type=int, default=2026)
    ap.add_argument("--max-components", type=int, default=None,
                    help="the one knob at another value (default: casmom.Mixture()'s)")
    ap.add_argument("--tag", default="", help="appended to the result file's name")
    ap.add_argument("--default-solver", action="store_true",
                    help="the mixture with propagate's default solver, Cvodes() (virtual machine, rtol 1e-10), "
                         "instead of the compiled SOLVER")
    a = ap.parse_args(argv)
    solver = None if a.default_solver else SOLVER
    mixture = casmom.Mixture() if a.max_components is None else casmom.Mixture(max_components=a.max_components)
    specs = cases()
    results = []
    for name in a.cases:
        r = run_case(name, specs[name], a.samples, a.seed, mixture, solver)
        results.append(r)
        print(
            f"\n{name}: {mixture.spec} {r['mixture_seconds']:.2f} s ({r['tests']} tests, {r['splits']} split times, "
            f"{r['merges']} merges), Monte Carlo {a.samples} paths {r['mc_seconds']:.2f} s "
            f"(mixture / Monte Carlo {r['mixture_seconds'] / r['mc_seconds']:.1f}x), load {r['load'][0]:.2f} -> "
            f"{r['load'][1]:.2f}"
        )
        print(
            "   t   comps  gauss var%  mix var%  gauss mean/sd  mix mean/sd  MC var se%  dt-halving z  "
            "invariants var% (gauss -> mix)"
        )
        for row in r["rows"]:
            inv = ", ".join(
                f"{u}: {100 * row['gauss_inv'][u]:+.1f} -> {100 * row['mix_inv'][u]:+.1f}" for u in row["mix_inv"]
            )
            print(
                f"{row['t']:6.1f} {row['components']:5d} {100 * row['gauss_var']:10.1f} {100 * row['mix_var']:9.2f} "
                f"{row['gauss_mean_sd']:13.3f} {row['mix_mean_sd']:12.3f} {100 * row['mc_var_rel_se']:10.2f} "
                f"{row['halving_z']:12.2f}  {inv}"
            )
    write_result("mixture_" + "_".join(a.cases) + (f"_{a.tag}" if a.tag else ""),
                 {"results": results, "machine": machine_info()})


if __name__ == "__main__":
    main()
