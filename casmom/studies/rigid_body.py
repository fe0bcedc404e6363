"""The paper's rigid-body study, end to end: moment ODE, Monte Carlo, figures, agreement table.

Joshi & Subbarao's case: J = diag(10, 12, 14) kg m^2, Q = diag(0.005, 0.002, 0.003) N^2 m^2 s,
w0 ~ N((0.02, 0.02, 0.02) rad/s, 2e-5 I rad^2/s^2), t in [0, 100] s every 0.1 s, 10^4 paths.
Figure 1 of the paper: E[K] with its +-3 sigma band and Var K, against Monte Carlo;
figure 2: the angular-velocity means with +-3 sigma bands, against Monte Carlo.
"""

from __future__ import annotations

import json
import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..models import get_case
from ..moments import make_system
from ..montecarlo.sampler import monte_carlo
from ..plot import plot_invariant, plot_states, state_units, time_label
from ..progress import Progress
from ..propagate import propagate
from ..solution import jsonable, leg_label
from ..validate import check_validation_samples, validate
from .pages import closure_name, rigid_body_report

__all__ = ["rigid_body_study", "StudyResult", "TABLE_TIMES", "RECOMMENDED_CLOSURE", "closure_accuracy",
           "estimate_info", "closure_verdicts", "verdict_lines"]

#: Times (s) at which the agreement table is printed.
TABLE_TIMES = (10.0, 25.0, 50.0, 75.0, 100.0)

#: The closure casmom recommends for the paper's case: every variance within ~0.6 % of a
#: 4e5-path Monte Carlo at t = 100 (benchmarks/bench_cumulant.py), estimated error (against
#: cumulant:7) 0.9 %; the paper's Gaussian closure is 14 % off in Var w2 there.
RECOMMENDED_CLOSURE = "cumulant:6"


@dataclass(frozen=True)
class StudyResult:
    solution: object
    monte_carlo: object
    report: object
    files: dict
    timings: dict
    #: The recommended closure's solution and its validation against the same Monte Carlo
    #: (None when the study ran with ``recommended=None`` or it equals ``closure``).
    recommended: object = None
    recommended_report: object = None
    #: Per closure (the study's, then the recommended): `closure_accuracy` at the table times.
    accuracy: tuple = ()
    #: Per closure, in the same order: `closure_verdicts` (what the report shows first).
    verdicts: tuple = ()


def closure_accuracy(sol, mc, times) -> dict:
    """How close ``sol`` is to the Monte Carlo ``mc`` at ``times``: the worst relative error of
    a state variance and of an invariant variance, ``|var - var_mc| / var_mc``, the Monte
    Carlo's relative standard error of that variance, the worst mean error in Monte Carlo
    standard deviations, and the closure's own estimate (``sol.error.worst_relative_variance``,
    over the whole grid)."""
    t = np.asarray(sol.t)
    rows = []
    for tt in times:
        k = int(np.argmin(np.abs(t - tt)))
        v, vm, vse = np.diag(sol.cov[k]), np.diag(mc.cov[k]), np.diag(mc.cov_se[k])
        rel = np.abs(v - vm) / vm
        i = int(np.argmax(rel))
        inv = {u: abs(float(sol.invariants[u].var[k]) / float(mc.invariants[u].var[k]) - 1) for u in sol.invariants}
        u = max(inv, key=inv.get) if inv else None
        rows.append({
            "t": float(t[k]),
            "worst_state_var_rel": float(rel[i]), "worst_state": sol.state_names[i],
            "mc_rel_se": float(vse[i] / vm[i]),
            "worst_invariant_var_rel": inv.get(u, float("nan")), "worst_invariant": u,
            "invariant_mc_rel_se": (float(mc.invariants[u].var_se[k] / mc.invariants[u].var[k]) if u is not None
                                    else float("nan")),
            "worst_mean_sd": float(np.max(np.abs(sol.mean[k] - mc.mean[k]) / np.sqrt(vm))),
        })
    est = estimate_info(sol)
    return {
        "closure": closure_name(sol.meta.get("closure", {})),
        "estimated_worst_relative_variance": est["worst_relative_variance"],
        "estimate_against": est["refinement"],
        "estimate": est,
        "at": rows,
    }


def estimate_info(sol) -> dict:
    """The closure's own error estimate of ``sol``, as the study shows it: the worst relative
    variance error (``sol.error.worst_relative_variance``), how it was estimated, where it is
    reached and any warning (``sol.meta["error_estimate"]``), and the fields of a sampled
    cross-check when the estimate carries one (any key naming a sample, a cross-check or a
    Monte Carlo).  Read defensively: a field the solve did not write is ``None``."""
    meta = sol.meta.get("error_estimate")
    meta = dict(meta) if isinstance(meta, Mapping) else {}
    err = getattr(sol, "error", None)
    worst = err.worst_relative_variance if err is not None else meta.get("worst_relative_variance")
    sampled = getattr(err, "sampled", None) or {}
    return {
        "worst_relative_variance": None if worst is None else float(worst),
        "estimator": meta.get("estimator", getattr(err, "estimator", None)),
        "refinement": meta.get("refinement", getattr(err, "refinement", None)),
        "decided_by": getattr(err, "decided_by", None),
        "refinement_worst": meta.get("refinement_worst"),
        "where": meta.get("where"),
        "warning": meta.get("warning"),
        "note": meta.get("note"),
        "sampled": {k: sampled[k] for k in ("method", "paths", "worst_relative_variance", "detectable")
                    if k in sampled},
    }


def estimate_words(e: Mapping) -> str:
    """An estimate of `estimate_info` in words: its value, the leg that decided it, both legs."""
    est = e.get("worst_relative_variance")
    if est is None:
        return "none" + (f" ({e['note']})" if e.get("note") else "")
    legs = []
    if e.get("refinement"):
        ref = e.get("refinement_worst")
        legs.append(f"refinement against {e['refinement']}" + ("" if ref is None else f" {100 * ref:.1f} %"))
    s = e.get("sampled") or {}
    if s.get("paths") is not None:
        what = "the exact master equation" if s.get("method") == "fsp" else f"a {s['paths']}-path sample"
        legs.append(f"{what} >= {100 * s['worst_relative_variance']:.1f} %"
                    + (f", detects above {100 * s['detectable']:.1f} %" if s.get("method") != "fsp" else ""))
    decided = f"decided by the {leg_label(e['decided_by'], s)}; " if e.get("decided_by") else ""
    return f"{100 * est:.1f} % ({decided}{'; '.join(legs)})"


def closure_verdicts(reports, accuracy) -> list[dict]:
    """Per closure (``reports[i]`` its [`ValidationReport`][casmom.validate.ValidationReport],
    ``accuracy[i]`` its `closure_accuracy`): the verdict against the Monte Carlo, the
    worst ``|z|`` and where, the worst relative variance error at the table times (state or
    invariant, with the Monte Carlo's relative standard error there) and the closure's own
    estimated error.  What the report's verdict box and the study's last lines show."""
    out = []
    for rep, acc in zip(reports, accuracy, strict=True):
        worst = None
        for r in acc["at"]:
            for err, name, se in ((r["worst_state_var_rel"], f"Var {r['worst_state']}", r["mc_rel_se"]),
                                  (r["worst_invariant_var_rel"], f"Var {r['worst_invariant']}",
                                   r.get("invariant_mc_rel_se", float("nan")))):
                if np.isfinite(err) and (worst is None or err > worst["error"]):
                    worst = {"error": float(err), "of": name, "t": r["t"], "mc_rel_se": float(se)}
        out.append({"closure": acc["closure"], "verdict": rep.verdict, "level": rep.level, "worst_z": rep.worst,
                    "worst_z_of": rep.worst_name, "worst_z_t": rep.worst_time, "worst_error": worst,
                    "estimate": acc.get("estimate") or {"worst_relative_variance":
                                                        acc["estimated_worst_relative_variance"],
                                                        "refinement": acc["estimate_against"]}})
    return out


def verdict_lines(verdicts, samples: int) -> str:
    """`closure_verdicts` as the plain-text lines the study prints last."""
    lines = [f"verdict per closure, against the same {samples}-path Monte Carlo:"]
    for v in verdicts:
        w, e = v["worst_error"], v["estimate"]
        worst = "—" if w is None else (f"{100 * w['error']:.1f} % ({w['of']} at t = {w['t']:g}; MC s.e. "
                                       f"{100 * w['mc_rel_se']:.1f} %)")
        est = estimate_words(e)
        lines.append(f"  {v['closure']:<12} {v['verdict'].upper():<8}  worst |z| {v['worst_z']:.2f} "
                     f"({v['worst_z_of']} at t = {v['worst_z_t']:g});  worst variance error {worst};  "
                     f"estimated error {est}")
    return "\n".join(lines)


def accuracy_table(accuracy, t_final=None) -> str:
    """The accuracy rows as a markdown table (one row per closure and time), then each
    closure's own estimate of its error over the whole run, once."""
    lines = ["| closure | t | worst state variance error | MC s.e. of it | worst invariant variance error | "
             "worst mean error (MC sd) |", "|---|---|---|---|---|---|"]
    for a in accuracy:
        for r in a["at"]:
            lines.append(
                f"| `{a['closure']}` | {r['t']:g} | {100 * r['worst_state_var_rel']:.2f} % ({r['worst_state']}) | "
                f"{100 * r['mc_rel_se']:.2f} % | {100 * r['worst_invariant_var_rel']:.2f} % ({r['worst_invariant']}) | "
                f"{r['worst_mean_sd']:.3f} |"
            )
    est = []
    for a in accuracy:
        e = a["estimated_worst_relative_variance"]
        est.append(f"`{a['closure']}` "
                   + ("none" if e is None else f"{100 * e:.2f} % (against {a['estimate_against']})"))
    return "\n".join(lines) + "\n\nEstimated error over the whole run (each closure's own): " + "; ".join(est)


def rigid_body_study(
    *,
    samples: int = 10_000,
    seed: int = 0,
    out: str | Path | None = "results/rigid-body",
    closure: str = "gaussian",
    recommended: str | None = RECOMMENDED_CLOSURE,
    t_final: float | None = None,
    dt_out: float | None = None,
    mc_dt: float | None = None,
    echo: bool = False,
    progress="auto",
) -> StudyResult:
    """Run the paper's rigid-body study and (if ``out``) write into that folder:
    ``kinetic_energy.png`` (paper fig. 1), ``angular_velocity.png`` (fig. 2),
    ``agreement.md`` / ``summary.json`` (moment value, Monte Carlo value, its standard
    error and the z-score at `TABLE_TIMES`), ``moments.json``, ``monte_carlo.json``
    and ``report.html`` (all of it on one self-contained page).

    ``recommended`` (default `RECOMMENDED_CLOSURE`; ``None`` or the same as ``closure``
    skips it) is solved too and shown beside ``closure`` against the same Monte Carlo in
    the figures (``variances.png``: the state variances over time), in ``agreement.md``,
    ``summary.json`` and the report: per closure the worst relative variance error at
    `TABLE_TIMES` and its own error estimate (`closure_accuracy`).

    ``progress`` ([`progress`][casmom.progress]; default ``'auto'``: on stderr when it is a terminal)
    shows the study's stages, and the Monte Carlo's own bar beneath them.
    """

    check_validation_samples(samples, "rigid_body_study(samples=...)")
    case = get_case("rigid-body")
    sde = case.factory()
    t_final = case.t_final if t_final is None else float(t_final)
    dt_out = case.dt_out if dt_out is None else float(dt_out)
    t = np.linspace(0.0, t_final, int(round(t_final / dt_out)) + 1)
    with_rec = recommended is not None and recommended != closure
    stages = 3 + with_rec + (out is not None)
    with Progress(stages, mode=progress, desc="rigid-body study", unit="stage") as bar:
        sol, mc, report, rec, rec_report, timings = _solve_and_sample(
            sde, case, t, closure, recommended if with_rec else None, samples, seed, mc_dt, bar, progress)
        times = [tt for tt in TABLE_TIMES if tt <= t_final] or [t_final]
        table = report.format(times=times)
        accuracy = tuple(closure_accuracy(s_, mc, times) for s_ in (sol, rec) if s_ is not None)
        acc_table = accuracy_table(accuracy)
        verdicts = tuple(closure_verdicts([r for r in (report, rec_report) if r is not None], accuracy))
        result = StudyResult(sol, mc, report, {}, timings, rec, rec_report, accuracy, verdicts)
        bar.describe("figures and report")
        files = _write(out, result, times, table, acc_table, samples, seed, closure, recommended)
        bar.update(int(out is not None))
    if echo:
        print(f"rigid-body study: closure {closure}, {samples} Monte Carlo paths (seed {seed})")
        print(f"build {timings['build_s'] * 1e3:.0f} ms, moment ODE {timings['propagate_s'] * 1e3:.1f} ms, "
              f"Monte Carlo {timings['monte_carlo_s']:.2f} s")
        print(table)
        if rec is not None:
            print(f"recommended closure {recommended}: build {timings['recommended_build_s'] * 1e3:.0f} ms, "
                  f"moment ODE {timings['recommended_propagate_s'] * 1e3:.1f} ms (with its error estimate)")
            print(rec_report.format(times=times))
        print(acc_table)
        for v in files.values():
            print(f"wrote {v}")
        print(verdict_lines(verdicts, samples))
    return StudyResult(sol, mc, report, {k: str(v) for k, v in files.items()}, timings, rec, rec_report, accuracy,
                       verdicts)


def _solve_and_sample(sde, case, t, closure, recommended, samples, seed, mc_dt, bar, progress):
    """The study's moment ODE (and the recommended closure's, unless ``None``) and its Monte
    Carlo, each stage shown on ``bar``; the validations and the timings."""
    timings = {}
    bar.describe(f"moment ODE, {closure}")
    tic = time.perf_counter()
    system = make_system(sde, closure)
    timings["build_s"] = time.perf_counter() - tic
    tic = time.perf_counter()
    sol = propagate(system, t, mean0=case.mean0, cov0=case.cov0)
    timings["propagate_s"] = time.perf_counter() - tic
    bar.update()
    bar.describe(f"Monte Carlo, {samples} paths")
    tic = time.perf_counter()
    mc = monte_carlo(sde, t, mean0=case.mean0, cov0=case.cov0, samples=samples, seed=seed, dt=mc_dt,
                     progress=progress)
    timings["monte_carlo_s"] = time.perf_counter() - tic
    bar.update()
    bar.describe("validation")
    report = validate(sol, mc)
    bar.update()
    rec = rec_report = None
    if recommended is not None:
        bar.describe(f"moment ODE, {recommended} (recommended)")
        tic = time.perf_counter()
        rec_system = make_system(sde, recommended)
        timings["recommended_build_s"] = time.perf_counter() - tic
        tic = time.perf_counter()
        rec = propagate(rec_system, t, mean0=case.mean0, cov0=case.cov0)
        timings["recommended_propagate_s"] = time.perf_counter() - tic
        rec_report = validate(rec, mc)
        bar.update()
    return sol, mc, report, rec, rec_report, timings


def _write(out, result: StudyResult, times, table, acc_table, samples, seed, closure, recommended) -> dict:
    """The study's files in ``out`` (none when ``out`` is None), by name."""
    sol, mc, report, rec, rec_report = (result.solution, result.monte_carlo, result.report, result.recommended,
                                        result.recommended_report)
    timings, accuracy = result.timings, result.accuracy
    files = {}
    if out is not None:
        outdir = Path(out)
        outdir.mkdir(parents=True, exist_ok=True)
        files["kinetic_energy"] = _figure_energy(sol, mc, outdir / "kinetic_energy.png")
        files["angular_velocity"] = _figure_states(sol, mc, outdir / "angular_velocity.png")
        files["variances"] = _figure_variances([x for x in (sol, rec) if x is not None], mc, outdir / "variances.png")
        if rec is not None:
            files["recommended_moments"] = outdir / "moments_recommended.json"
            rec.to_json(files["recommended_moments"])
        files["moments"] = outdir / "moments.json"
        sol.to_json(files["moments"])
        files["monte_carlo"] = outdir / "monte_carlo.json"
        mc.to_json(files["monte_carlo"])
        files["agreement"] = outdir / "agreement.md"
        files["agreement"].write_text(_markdown(sol, mc, table, timings, acc_table, rec, rec_report, times))
        files["summary"] = outdir / "summary.json"
        files["summary"].write_text(
            json.dumps(jsonable({"timings": timings, "samples": samples, "seed": seed, "closure": closure,
                                 "recommended": None if rec is None else recommended,
                                 "report": report.to_dict(), "accuracy": list(accuracy),
                                 "verdicts": list(result.verdicts),
                                 **({"recommended_report": rec_report.to_dict()} if rec_report is not None else {})}),
                       indent=1, default=str)
        )
        files["report"] = rigid_body_report(result, outdir / "report.html", times=times, figures=files)
    return files


def _markdown(sol, mc, table, timings, acc_table="", rec=None, rec_report=None, times=()) -> str:
    eq = sol.meta.get("equations", {})
    exact = [k for k, v in eq.items() if v.get("value_exact")]
    more = ""
    if acc_table:
        more += ("\n## Against the Monte Carlo, per closure\n\nRelative variance errors "
                 "|closure - MC| / MC; the estimated error is the closure's own "
                 "(`Solution.error.worst_relative_variance`, worst over the run).\n\n" + acc_table + "\n")
    if rec is not None:
        more += (f"\n## Recommended closure `{closure_name(rec.meta['closure'])}`\n\n"
                 f"Moment ODE solve (with its error estimate): {timings['recommended_propagate_s'] * 1e3:.1f} ms.\n\n"
                 "```\n" + rec_report.format(times=times) + "\n```\n")
    return (
        "# Rigid-body study (Joshi & Subbarao's case)\n\n"
        f"Closure: `{sol.meta['closure']['name']}`; Monte Carlo: {mc.samples} paths, scheme "
        f"`{mc.meta.get('scheme')}`, dt = {mc.meta.get('dt')} s, seed {mc.meta.get('seed')}.\n\n"
        f"Moment ODE solve: {timings['propagate_s'] * 1e3:.1f} ms; Monte Carlo: {timings['monte_carlo_s']:.2f} s.\n\n"
        f"Exact equations (no closure error): {', '.join(exact) or 'none'}.\n\n"
        "z = (moment ODE - Monte Carlo) / (Monte Carlo standard error).\n\n"
        "```\n" + table + "\n```\n" + more
    )


def _figure_energy(sol, mc, path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt


    fig, axes = plt.subplots(2, 1, figsize=(7, 6), sharex=True)
    arts = plot_invariant(sol, "K", ax=axes[0], mc=mc, which="mean")
    plot_invariant(sol, "K", ax=axes[1], mc=mc, which="var")
    # The paper's figure: mean +- 3 sd. Short labels in two columns at the top left, where the
    # band (which widens with t) leaves room; the caption says what a band below 0 means.
    short = ["E[K], moment ODE", "± 3σ, moment ODE", f"Monte Carlo ({mc.samples} paths)", "MC ± 3 s.e.",
             "± 3σ, MC sample"]
    axes[0].legend(arts[:5], short, fontsize=7, ncol=2, loc="upper left", framealpha=0.9)
    axes[0].set_title("Kinetic energy: mean ± 3σ and variance (moment ODE vs Monte Carlo)")
    axes[1].set_xlabel(time_label(sol))
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def _figure_variances(sols, mc, path: Path) -> Path:
    """The state variances over time: the Monte Carlo (+-2 s.e. band) and each closure in ``sols``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = mc.cov.shape[1]
    units = state_units(sols[0])
    fig, axes = plt.subplots(n, 1, figsize=(7, 2.3 * n), sharex=True, squeeze=False)
    styles = ("-", "--", ":")
    for i, ax in enumerate(axes[:, 0]):
        v, se = mc.cov[:, i, i], mc.cov_se[:, i, i]
        ax.fill_between(mc.t, v - 2 * se, v + 2 * se, color="0.8", label=f"Monte Carlo ±2 s.e. ({mc.samples} paths)")
        ax.plot(mc.t, v, color="k", lw=0.8)
        for s_, ls in zip(sols, styles, strict=False):
            est = s_.error.worst_relative_variance if s_.error is not None else float("nan")
            ax.plot(s_.t, s_.cov[:, i, i], ls, lw=1.4,
                    label=f"{closure_name(s_.meta['closure'])} (estimated error {100 * est:.2g} %)")
        unit = units[i]
        ax.set_ylabel(f"Var {mc.state_names[i]}" + (f" [({unit})²]" if unit else ""))
    axes[0, 0].set_title("State variances: closures against Monte Carlo")
    axes[0, 0].legend(fontsize=8)
    axes[-1, 0].set_xlabel(time_label(sols[0]))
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
