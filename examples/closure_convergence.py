"""How good is each moment closure on the paper's rigid body?  A convergence study against Monte Carlo.

For the rigid body under random torques (J = diag(10, 12, 14) kg m^2, Q = diag(0.005, 0.002,
0.003) N^2 m^2 s, w0 ~ N(0.02 (1,1,1), 2e-5 I)), every closure -- linearized, gaussian and
cumulant neglect of orders K = 3..6 -- is propagated with CVODES, and its state variances,
E[K] and Var K at t = 25, 50, 100 s are compared with a Monte Carlo reference produced by
casmom.montecarlo (weak order 2, seeded).  A time-step study of the Monte Carlo shows its
discretization bias against its statistical error; a second case with 10x the torque noise
shows the noise-dominated regime.

    python examples/closure_convergence.py                       # the recorded run (minutes)
    python examples/closure_convergence.py --samples 2000 --t-final 10 --out /tmp/cc   # seconds

Writes ``closure_convergence.json`` (every number), ``closure_convergence.md`` (the tables)
and ``closure_convergence.png`` into ``--out`` (default ``docs/figures``).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

import casmom  # noqa: E402
from casmom.models import MODELS, rigid_body  # noqa: E402
from casmom.moments import make_system  # noqa: E402
from casmom.montecarlo import monte_carlo  # noqa: E402
from casmom.solution import jsonable  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def closures(orders: list[int]) -> list[str]:
    return ["linearized", "gaussian"] + [f"cumulant:{k}" for k in orders]


def run_closures(names, t, q_scale, case) -> dict:
    """Propagate every closure on the grid ``t``; record build and solve time."""
    Q = rigid_body().param("Q").default * q_scale
    out = {}
    for name in names:
        t0 = time.perf_counter()
        system = make_system(rigid_body(), name)
        t1 = time.perf_counter()
        sol = casmom.propagate(system, t, mean0=case.mean0, cov0=case.cov0, params={"Q": Q}, raise_on_failure=False)
        t2 = time.perf_counter()
        out[name] = {
            "status": sol.status,
            "var": np.diagonal(sol.cov, axis1=1, axis2=2),
            "K_mean": sol.invariants["K"].mean,
            "K_var": sol.invariants["K"].var,
            "build_s": t1 - t0,
            "solve_s": t2 - t1,
            "size": system.size,
        }
    return out


def run_mc(t, q_scale, case, samples, dt, seed) -> dict:
    Q = rigid_body().param("Q").default * q_scale
    t0 = time.perf_counter()
    mc = monte_carlo(
        rigid_body(), t, mean0=case.mean0, cov0=case.cov0, samples=samples, seed=seed, params={"Q": Q}, dt=dt
    )
    wall = time.perf_counter() - t0
    return {
        "samples": samples,
        "dt": dt,
        "seed": seed,
        "scheme": mc.meta.get("scheme", "auto"),
        "wall_s": wall,
        "var": np.diagonal(mc.cov, axis1=1, axis2=2),
        "var_se": np.diagonal(mc.cov_se, axis1=1, axis2=2),
        "K_mean": mc.invariants["K"].mean,
        "K_mean_se": mc.invariants["K"].mean_se,
        "K_var": mc.invariants["K"].var,
        "K_var_se": mc.invariants["K"].var_se,
        "status": mc.status,
    }


def errors(res: dict, ref: dict) -> dict:
    """Relative errors against the reference and the same in units of its standard error."""
    out = {}
    for key in ("var", "K_mean", "K_var"):
        diff = res[key] - ref[key]
        out[key] = {"rel": diff / ref[key], "z": diff / ref[f"{key}_se"]}
    return out


def study(q_scale, args, case, times, dt_study: bool) -> dict:
    t = np.concatenate([[0.0], times])
    ref = run_mc(t, q_scale, case, args.samples, args.dt, args.seed)
    sols = run_closures(closures(args.orders), t, q_scale, case)
    result = {
        "q_scale": q_scale,
        "t": t,
        "reference": ref,
        "closures": sols,
        "errors": {k: errors(v, ref) for k, v in sols.items()},
    }
    if dt_study:
        # Coarser steps that still divide every output interval (the sampler requires it).
        step = np.min(np.diff(t))
        dts = [args.dt * m for m in (8, 4, 2) if abs(step / (args.dt * m) - round(step / (args.dt * m))) < 1e-9]
        result["dt_study"] = [
            run_mc(t, q_scale, case, args.dt_samples, dt, args.seed + 1 + i) for i, dt in enumerate(dts)
        ]
    return result


def fmt_table(res: dict, times) -> str:
    """Markdown: relative error (%) of each variance, E[K], Var K per closure and time, with
    the reference and its standard error on top."""
    ref = res["reference"]
    lines = [
        f"Noise Q x {res['q_scale']:g}; reference: {ref['samples']} paths, dt = {ref['dt']:g} s, "
        f"scheme {ref['scheme']}, seed {ref['seed']} ({ref['wall_s']:.0f} s).",
        "",
        "| closure | t (s) | Var w1 | Var w2 | Var w3 | E[K] | Var K |",
        "|---|---|---|---|---|---|---|",
    ]
    for k, tk in enumerate(times, start=1):
        cells = [f"{ref['var'][k, i]:.5g} ± {ref['var_se'][k, i]:.2g}" for i in range(3)]
        cells += [
            f"{ref['K_mean'][k]:.5g} ± {ref['K_mean_se'][k]:.2g}",
            f"{ref['K_var'][k]:.5g} ± {ref['K_var_se'][k]:.2g}",
        ]
        lines.append(f"| **MC reference** | {tk:g} | " + " | ".join(cells) + " |")
    for name, err in res["errors"].items():
        for k, tk in enumerate(times, start=1):
            cells = [f"{100 * err['var']['rel'][k, i]:+.2f}% ({err['var']['z'][k, i]:+.1f})" for i in range(3)]
            cells += [f"{100 * err[q]['rel'][k]:+.2f}% ({err[q]['z'][k]:+.1f})" for q in ("K_mean", "K_var")]
            lines.append(f"| {name} | {tk:g} | " + " | ".join(cells) + " |")
    lines += ["", "Each cell: relative error against the reference (its z-score in reference standard errors)."]
    if "dt_study" in res:
        lines += [
            "",
            "Time-step study of the Monte Carlo (independent seeds), at the last time:",
            "",
            "| dt (s) | paths | Var w1 | Var w2 | Var w3 | Var K |",
            "|---|---|---|---|---|---|",
        ]
        for r in [*res["dt_study"], ref]:
            cells = [f"{r['var'][-1, i]:.5g} ± {r['var_se'][-1, i]:.2g}" for i in range(3)]
            lines.append(
                f"| {r['dt']:g} | {r['samples']} | "
                + " | ".join(cells)
                + f" | {r['K_var'][-1]:.5g} ± {r['K_var_se'][-1]:.2g} |"
            )
    return "\n".join(lines)


def figure(results: list[dict], times, path: Path) -> None:
    fig, axes = plt.subplots(1, len(results), figsize=(5.5 * len(results), 4.2), squeeze=False)
    for ax, res in zip(axes[0], results, strict=True):
        names = list(res["errors"])
        xs = np.arange(len(names))
        for k, tk in enumerate(times, start=1):
            worst = [np.max(np.abs(np.asarray(res["errors"][nm]["var"]["rel"])[k])) for nm in names]
            ax.semilogy(xs, worst, "o-", label=f"max |rel. err.| Var w_i, t = {tk:g} s")
        ref = res["reference"]
        se = np.max(np.asarray(ref["var_se"])[1:] / np.asarray(ref["var"])[1:])
        ax.axhline(2 * se, ls=":", color="grey", lw=1, label="2 s.e. of the reference (Var w_i)")
        kv = [abs(res["errors"][nm]["K_var"]["rel"][-1]) for nm in names]
        ax.semilogy(xs, np.maximum(kv, 1e-6), "s--", color="k", label=f"|rel. err.| Var K, t = {times[-1]:g} s")
        ax.set_xticks(xs, [nm.replace("cumulant:", "K=") for nm in names], rotation=30)
        ax.set_title(f"rigid body, torque noise Q x {res['q_scale']:g}")
        ax.set_ylabel("relative error vs Monte Carlo (dotted: 2 s.e.)")
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--samples", type=int, default=1_000_000, help="Monte Carlo paths of the reference")
    p.add_argument("--dt", type=float, default=0.05, help="Monte Carlo time step of the reference (s)")
    p.add_argument(
        "--dt-samples",
        type=int,
        default=None,
        help="paths per run of the time-step study (default: samples/5, >= 2e5 when samples >= 1e6)",
    )
    p.add_argument(
        "--t-final", type=float, default=100.0, help="last comparison time; the others are t_final/4 and t_final/2"
    )
    p.add_argument(
        "--q-scales", default="1,10", help="torque-noise multipliers, comma separated (1 = the paper's case)"
    )
    p.add_argument("--orders", default="3,4,5,6", help="cumulant orders K, comma separated")
    p.add_argument("--seed", type=int, default=2024)
    p.add_argument("--out", default=str(ROOT / "docs" / "figures"), help="folder for the json, md and png")
    p.add_argument("--replot", action="store_true", help="only redraw the figure from the json in --out")
    args = p.parse_args(argv)
    if args.replot:
        data = json.loads((Path(args.out) / "closure_convergence.json").read_text())
        figure(data["results"], data["times"], Path(args.out) / "closure_convergence.png")
        print(f"redrew {Path(args.out) / 'closure_convergence.png'}")
        return 0
    args.orders = [int(k) for k in args.orders.split(",")]
    args.dt_samples = args.dt_samples or max(2, args.samples // 5)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    case = MODELS["rigid-body"]
    times = [args.t_final / 4, args.t_final / 2, args.t_final]
    results = []
    for i, q in enumerate(float(v) for v in args.q_scales.split(",")):
        results.append(study(q, args, case, times, dt_study=(i == 0)))
        print(fmt_table(results[-1], times), "\n", flush=True)
    (out / "closure_convergence.md").write_text("\n\n".join(fmt_table(r, times) for r in results) + "\n")
    (out / "closure_convergence.json").write_text(
        json.dumps(jsonable({"times": times, "results": results}), indent=1) + "\n"
    )
    figure(results, times, out / "closure_convergence.png")
    print(f"wrote {out / 'closure_convergence.json'}, .md and .png")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
