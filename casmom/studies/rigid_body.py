"""The paper's rigid-body study, end to end: moment ODE, Monte Carlo, figures, agreement table.

Joshi & Subbarao's case: J = diag(10, 12, 14) kg m^2, Q = diag(0.005, 0.002, 0.003) N^2 m^2 s,
w0 ~ N((0.02, 0.02, 0.02) rad/s, 2e-5 I rad^2/s^2), t in [0, 100] s every 0.1 s, 10^4 paths.
Figure 1 of the paper: E[K] with its +-3 sigma band and Var K, against Monte Carlo;
figure 2: the angular-velocity means with +-3 sigma bands, against Monte Carlo.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..models import get_case
from ..moments import make_system
from ..montecarlo.sampler import monte_carlo
from ..plot import plot_invariant, plot_states
from ..propagate import propagate
from ..solution import jsonable
from ..validate import validate
from .report import rigid_body_report

__all__ = ["rigid_body_study", "StudyResult", "TABLE_TIMES"]

#: Times (s) at which the agreement table is printed.
TABLE_TIMES = (10.0, 25.0, 50.0, 75.0, 100.0)


@dataclass(frozen=True)
class StudyResult:
    solution: object
    monte_carlo: object
    report: object
    files: dict
    timings: dict


def rigid_body_study(
    *,
    samples: int = 10_000,
    seed: int = 0,
    out: str | Path | None = "results/rigid-body",
    closure: str = "gaussian",
    t_final: float | None = None,
    dt_out: float | None = None,
    mc_dt: float | None = None,
    echo: bool = False,
) -> StudyResult:
    """Run the paper's rigid-body study and (if ``out``) write into that folder:
    ``kinetic_energy.png`` (paper fig. 1), ``angular_velocity.png`` (fig. 2),
    ``agreement.md`` / ``summary.json`` (moment value, Monte Carlo value, its standard
    error and the z-score at :data:`TABLE_TIMES`), ``moments.json``, ``monte_carlo.json``
    and ``report.html`` (all of it on one self-contained page).
    """

    case = get_case("rigid-body")
    sde = case.factory()
    t_final = case.t_final if t_final is None else float(t_final)
    dt_out = case.dt_out if dt_out is None else float(dt_out)
    t = np.linspace(0.0, t_final, int(round(t_final / dt_out)) + 1)
    timings = {}
    tic = time.perf_counter()
    system = make_system(sde, closure)
    timings["build_s"] = time.perf_counter() - tic
    tic = time.perf_counter()
    sol = propagate(system, t, mean0=case.mean0, cov0=case.cov0)
    timings["propagate_s"] = time.perf_counter() - tic
    tic = time.perf_counter()
    mc = monte_carlo(sde, t, mean0=case.mean0, cov0=case.cov0, samples=samples, seed=seed, dt=mc_dt)
    timings["monte_carlo_s"] = time.perf_counter() - tic
    report = validate(sol, mc)
    times = [tt for tt in TABLE_TIMES if tt <= t_final] or [t_final]
    table = report.format(times=times)
    files = {}
    if out is not None:
        outdir = Path(out)
        outdir.mkdir(parents=True, exist_ok=True)
        files["kinetic_energy"] = _figure_energy(sol, mc, outdir / "kinetic_energy.png")
        files["angular_velocity"] = _figure_states(sol, mc, outdir / "angular_velocity.png")
        files["moments"] = outdir / "moments.json"
        sol.to_json(files["moments"])
        files["monte_carlo"] = outdir / "monte_carlo.json"
        mc.to_json(files["monte_carlo"])
        files["agreement"] = outdir / "agreement.md"
        files["agreement"].write_text(_markdown(sol, mc, table, timings))
        files["summary"] = outdir / "summary.json"
        files["summary"].write_text(
            json.dumps(jsonable({"timings": timings, "samples": samples, "seed": seed, "closure": closure,
                                 "report": report.to_dict()}), indent=1, default=str)
        )
        files["report"] = rigid_body_report(StudyResult(sol, mc, report, {}, timings), outdir / "report.html",
                                            times=times, figures=files)
    if echo:
        print(f"rigid-body study: closure {closure}, {samples} Monte Carlo paths (seed {seed})")
        print(f"build {timings['build_s'] * 1e3:.0f} ms, moment ODE {timings['propagate_s'] * 1e3:.1f} ms, "
              f"Monte Carlo {timings['monte_carlo_s']:.2f} s")
        print(table)
        for v in files.values():
            print(f"wrote {v}")
    return StudyResult(sol, mc, report, {k: str(v) for k, v in files.items()}, timings)


def _markdown(sol, mc, table, timings) -> str:
    eq = sol.meta.get("equations", {})
    exact = [k for k, v in eq.items() if v.get("value_exact")]
    return (
        "# Rigid-body study (Joshi & Subbarao's case)\n\n"
        f"Closure: `{sol.meta['closure']['name']}`; Monte Carlo: {mc.samples} paths, scheme "
        f"`{mc.meta.get('scheme')}`, dt = {mc.meta.get('dt')} s, seed {mc.meta.get('seed')}.\n\n"
        f"Moment ODE solve: {timings['propagate_s'] * 1e3:.1f} ms; Monte Carlo: {timings['monte_carlo_s']:.2f} s.\n\n"
        f"Exact equations (no closure error): {', '.join(exact) or 'none'}.\n\n"
        "z = (moment ODE - Monte Carlo) / (Monte Carlo standard error).\n\n"
        "```\n" + table + "\n```\n"
    )


def _figure_energy(sol, mc, path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt


    fig, axes = plt.subplots(2, 1, figsize=(7, 6), sharex=True)
    plot_invariant(sol, "K", ax=axes[0], mc=mc, which="mean")
    plot_invariant(sol, "K", ax=axes[1], mc=mc, which="var")
    axes[0].set_title("Kinetic energy: mean ± 3σ and variance (moment ODE vs Monte Carlo)")
    axes[1].set_xlabel("t [s]")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def _figure_states(sol, mc, path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt


    fig, axes = plt.subplots(3, 1, figsize=(7, 7), sharex=True)
    plot_states(sol, axes=axes, mc=mc)
    axes[0].set_title("Angular velocity [rad/s]: mean ± 3σ (moment ODE vs Monte Carlo)")
    axes[-1].set_xlabel("t [s]")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
