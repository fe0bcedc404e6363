"""The three studies' report pages (the rigid body, the two-body problem, the paper's), built with
[`Report`][casmom.studies.report.Report]: the verdict first, then figures, tables, model,
closures, Monte Carlo settings and versions."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

from ..solution import leg_label
from .report import Report, validation_table

__all__ = ["rigid_body_report", "two_body_report", "paper_report", "closure_name"]


RIGID_BODY_MODEL = (
    r"J\,d\omega = -\omega \times (J\omega)\,dt + dB, \qquad \mathbb{E}[dB\,dB^\top] = \operatorname{diag}(Q)\,dt,"
    r"\qquad K = \tfrac12\,\omega^\top J\omega, \quad H_2 = |J\omega|^2"
)
TWO_BODY_MODEL = (
    r"dr = v\,dt, \qquad dv = -\mu\,\frac{r}{|r|^3}\,dt + dB, \qquad \mathbb{E}[dB\,dB^\top] = Q\,dt,"
    r"\qquad h = |r \times v|^2, \quad E = \tfrac12|v|^2 - \frac{\mu}{|r|}"
)


def _z(a: float, b: float, se: float) -> str:
    return f"{(a - b) / se:+.2f}" if se > 0 else "—"


def _short(value) -> str:
    if isinstance(value, Mapping):
        return ", ".join(f"{k} {_short(v)}" for k, v in value.items())
    if isinstance(value, float):
        return f"{value:.3g}"
    return str(value)[:80]


def _estimate_cell(est: Mapping) -> str:
    """A closure's own error estimate (``casmom.studies.rigid_body.estimate_info``) in one cell:
    the worst relative variance error, how and where, and a sampled cross-check if present."""
    worst = est.get("worst_relative_variance")
    if worst is None:
        return "none" + (f" ({est['note']})" if est.get("note") else "")
    how = []
    if est.get("decided_by"):
        how.append(f"decided by the {leg_label(est['decided_by'], est.get('sampled'))}")
    if est.get("refinement"):
        ref = est.get("refinement_worst")
        how.append(f"{est.get('estimator') or 'refinement'} against `{est['refinement']}`"
                   + ("" if ref is None else f": {100 * ref:.1f} %"))
    s = est.get("sampled") or {}
    if s.get("paths") is not None:
        what = "the exact master equation" if s.get("method") == "fsp" else f"a {s['paths']}-path sampled check"
        how.append(f"{what}: at least {100 * s['worst_relative_variance']:.1f} %"
                   + (f", detecting errors above {100 * s['detectable']:.1f} %" if s.get("method") != "fsp" else ""))
    if est.get("where"):
        how.append(f"in {est['where']}")
    return f"**{100 * worst:.1f} %**" + (f" ({'; '.join(how)})" if how else "")


def _rigid_body_verdict(rep: Report, result) -> None:
    """The box the rigid-body report opens with: per closure, agree or disagree with the Monte
    Carlo, the worst ``|z|``, the worst variance error and the closure's own estimate."""
    verdicts = getattr(result, "verdicts", ())
    if not verdicts:
        return
    mc, val = result.monte_carlo, result.report
    rows = []
    for v in verdicts:
        w = v["worst_error"]
        worst = "—" if w is None else (f"**{100 * w['error']:.1f} %** ({w['of']} at $t = {w['t']:g}$; "
                                       f"the Monte Carlo's s.e. there {100 * w['mc_rel_se']:.1f} %)")
        rows.append((f"`{v['closure']}`", f"{v['worst_z']:.2f} (`{v['worst_z_of']}` at $t = {v['worst_z_t']:g}$)",
                     worst, _estimate_cell(v["estimate"])))
    times = ", ".join(f"{r['t']:g}" for r in result.accuracy[0]["at"]) if result.accuracy else ""
    rep.verdict(
        f"Verdict: each closure against {mc.samples} Monte Carlo paths",
        ["closure", "verdict", "worst $|z|$", "worst variance error against the Monte Carlo",
         "estimated error (the closure's own, without Monte Carlo)"],
        rows, [v["verdict"] for v in verdicts],
        notes=[f"**agree**: every moment within $|z| \\le {val.level:g}$ of the Monte Carlo at every output time "
               f"($z$ = difference / Monte Carlo standard error, {val.n_tests} comparisons per closure). "
               f"Worst variance error: $|\\text{{closure}} - \\text{{MC}}| / \\text{{MC}}$ of the state and invariant "
               f"variances at $t$ = {times} s. Estimated error: the closure's own estimate over the whole run "
               "(`Solution.error.worst_relative_variance`), which needs no Monte Carlo."],
    )


def _rigid_body_sections(rep: Report, result, times: Sequence[float], figures: Mapping[str, str | Path]) -> None:
    sol, mc, val = result.solution, result.monte_carlo, result.report
    meta = sol.meta
    k = len(sol.t) - 1
    rep.section("Model")
    rep.text(
        "Euler's equations in principal axes under white-noise torques (`casmom.models.rigid_body`), "
        "with the invariants $K$ (kinetic energy) and $H_2$ (squared angular momentum):"
    )
    rep.equation(RIGID_BODY_MODEL)
    units = meta.get("units", {})
    params = meta.get("params", {})
    rep.table(
        ["", "value", "unit"],
        [(f"${'J' if name == 'J' else 'Q'}$", f"`{list(map(float, v))}`", "") for name, v in params.items()]
        + [
            (r"$\mu_0$", f"`{list(map(float, meta.get('mean0', [])))}`", units.get("state", "")),
            (r"$\Sigma_0$", f"`{float(mc.meta['cov0'][0][0]):g} I`" if "cov0" in mc.meta else "—", ""),
            ("$t$", f"0 … {float(sol.t[-1]):g}, {len(sol.t)} outputs", units.get("t", "")),
        ],
        caption="the case (the paper's: $J$ in kg m², $Q$ in N² m² s)",
    )
    rep.section("Result")
    ek, mk = sol.invariants["K"], mc.invariants["K"]
    rep.table(
        ["at $t = " + f"{float(sol.t[k]):g}$ s", "moment ODE", "Monte Carlo", "s.e.", "$z$"],
        [
            (
                r"$\mathbb{E}[K]$ (exact: $\mathbb{E}[K](0) + \frac t2 \operatorname{tr}(J^{-1}Q)$)",
                float(ek.mean[k]),
                float(mk.mean[k]),
                float(mk.mean_se[k]),
                _z(float(ek.mean[k]), float(mk.mean[k]), float(mk.mean_se[k])),
            ),
            (
                r"$\operatorname{Var} K$",
                float(ek.var[k]),
                float(mk.var[k]),
                float(mk.var_se[k]),
                _z(float(ek.var[k]), float(mk.var[k]), float(mk.var_se[k])),
            ),
        ],
    )
    for name, caption in (
        (
            "kinetic_energy",
            "Kinetic energy: $\\mathbb{E}[K]$ with its $\\pm 3\\sigma$ band and $\\operatorname{Var} K$, "
            "moment ODE against Monte Carlo (the paper's figure 1). The band is the paper's, mean $\\pm$ 3 standard "
            "deviations; it reaches below 0, where $K \\ge 0$ never goes, because $K$ is far from Gaussian",
        ),
        (
            "angular_velocity",
            "Angular velocity: means with $\\pm 3\\sigma$ bands, moment ODE against Monte Carlo (the paper's figure 2)",
        ),
    ):
        if name in figures:
            rep.figure(figures[name], caption)
    accuracy = getattr(result, "accuracy", ())
    if accuracy:
        rep.section("The paper's closure and casmom's recommended one")
        rows = []
        for a in accuracy:
            for r in a["at"]:
                rows.append((f"`{a['closure']}`", f"{r['t']:g}",
                             f"{100 * r['worst_state_var_rel']:.2f} % ({r['worst_state']})",
                             f"{100 * r['mc_rel_se']:.2f} %",
                             f"{100 * r['worst_invariant_var_rel']:.2f} % ({r['worst_invariant']})",
                             f"{r['worst_mean_sd']:.3f}"))
        estimates = "; ".join(f"`{a['closure']}` {_estimate_cell(a.get('estimate') or {})}" for a in accuracy)
        rep.table(["closure", "$t$ [s]", "worst state variance error", "MC s.e. of it",
                   "worst invariant variance error", "worst mean error (MC sd)"], rows,
                  caption="relative variance errors $|\\text{closure} - \\text{MC}| / \\text{MC}$ against the same "
                  f"Monte Carlo. Each closure's own estimate of its error over the whole run, without Monte Carlo: "
                  f"{estimates}")
        if "variances" in figures:
            rep.figure(figures["variances"], "State variances over time: each closure against the Monte Carlo "
                       "(grey: $\\pm 2$ s.e.)")
    rep.section("Agreement with the Monte Carlo")
    validation_table(rep, val, times)
    if getattr(result, "recommended_report", None) is not None:
        rep.text(f"The recommended closure `{accuracy[-1]['closure']}` against the same Monte Carlo:")
        validation_table(rep, result.recommended_report, times)
    rep.closure(meta, title=f"Closure `{_closure_spec(meta)}`")
    if getattr(result, "recommended", None) is not None:
        rep.closure(result.recommended.meta, title=f"Closure `{_closure_spec(result.recommended.meta)}` (recommended)")
    rep.monte_carlo(mc.meta, mc.samples)
    timings = {k2: f"{v * 1e3:.1f} ms" if v < 1 else f"{v:.2f} s" for k2, v in result.timings.items()}
    if timings:
        rep.items(timings, caption="wall-clock time")


def closure_name(desc: Mapping) -> str:
    """``'cumulant:6'``, ``'gaussian'``: the closure of ``Solution.meta["closure"]`` as a spec."""
    if desc.get("spec"):
        return str(desc["spec"])
    name = desc.get("name", "?")
    return f"cumulant:{desc['order']}" if name == "cumulant" and "order" in desc else name


def _closure_spec(meta: Mapping) -> str:
    return closure_name(meta.get("closure", {}))


def rigid_body_report(result, path: str | Path, *, times: Sequence[float], figures: Mapping[str, str | Path]) -> Path:
    """``report.html`` of ``casmom study rigid-body`` from its `StudyResult`: the verdict
    per closure first, then the model, the results, the agreement tables and the settings."""
    sol, mc = result.solution, result.monte_carlo
    rep = Report(
        "Rigid-body study (Joshi & Subbarao's case)",
        f"closure `{_closure_spec(sol.meta)}` against {mc.samples} Monte Carlo paths "
        f"(scheme `{mc.meta.get('scheme')}`, seed {mc.meta.get('seed')})",
    )
    _rigid_body_verdict(rep, result)
    _rigid_body_sections(rep, result, times, figures)
    rep.versions(sol.meta.get("versions"))
    return rep.write(path)


def _two_body_best(rep: Report, study: Mapping, figure: str | Path | None) -> None:
    """casmom's best two-body answers (``study['best']``) against the Monte Carlo."""
    b = study.get("best")
    if not b:
        return
    rep.section("casmom's best answer: the distribution in orbital elements")
    rep.text(
        "The paper's Gaussian closure in Cartesian coordinates loses the state covariance after half an orbit. "
        "casmom propagates the moments in the coordinates the model declares (equinoctial elements with the mean "
        "longitude, `casmom.transform`) and maps them back to the states."
    )
    rows = []
    for name, a in b["answers"].items():
        for k, tk in enumerate(b["times"]):
            rows.append((f"`{name}`", f"{tk:g}", f"{100 * a['worst_var_rel_err'][k]:.2f} %",
                         f"{100 * max(b['mc_var_rel_se'][k]):.2f} %", f"{a['worst_mean_err_sd'][k]:.4f}",
                         f"{a['z_E[h]'][k]:+.2f}", f"{a['z_Var_h'][k]:+.2f}",
                         "—" if a["components"] is None else a["components"],
                         "—" if a["seconds"] is None else f"{a['seconds']:.1f} s"))
    rep.table(["answer", "$t$", "worst state variance error", "MC s.e. (largest)", "worst mean error (MC sd)",
               r"$z$ of $\mathbb{E}[h]$", r"$z$ of $\operatorname{Var} h$", "components", "wall time"], rows,
              caption="relative variance error $\\max_i |\\Sigma_{ii} / \\Sigma^{MC}_{ii} - 1|$ over the six states")
    for name, a in b["answers"].items():
        if a.get("estimated_error") is not None:
            rep.text(f"`{name}`: its own error estimate (against `{a['estimate_against']}`, without Monte Carlo) "
                     f"reaches {100 * a['estimated_error']:.3g} % over the run, above the 5 % warning threshold "
                     "— it flags the failure the table measures." if a["estimated_error"] > 0.05 else
                     f"`{name}`: its own error estimate reaches {100 * a['estimated_error']:.3g} % over the run.")
    if figure is not None:
        rep.figure(figure, "State standard deviations along the orbit: the Monte Carlo, the paper's Cartesian "
                   "Gaussian closure and casmom's answers in orbital elements")


def _two_body_sections(rep: Report, study: Mapping, figure: str | Path | None,
                       best_figure: str | Path | None = None) -> None:
    _two_body_main(rep, study, figure)
    _two_body_best(rep, study, best_figure)


def _two_body_main(rep: Report, study: Mapping, figure: str | Path | None) -> None:
    case = study["case"]
    rep.section("Model")
    rep.text(
        "The perturbed two-body problem in canonical units (`casmom.models.two_body`), white-noise "
        "accelerations, with the invariants $h$ (squared angular momentum, a polynomial) and $E$ (energy, not one):"
    )
    rep.equation(TWO_BODY_MODEL)
    rep.items(
        {
            "mu": case["mu"],
            "Q": case["Q"],
            "mean0 = (r, v)": case["mean0"],
            "cov0 (diagonal)": case["cov0_diag"],
            "t": f"0 … {case['t_final']:g} every {case['dt_out']:g}",
        },
        caption="the default case (`casmom run two-body`)",
    )
    if figure is not None:
        rep.figure(
            figure,
            "$\\mathbb{E}[h]$ with the paper's bounds, $\\operatorname{Var} h$, "
            "$\\operatorname{Var} E$, the state-mean $z$-scores, the position spread and the cloud "
            "at the last time: Gaussian closure against Monte Carlo",
        )
    rep.section("Agreement with the Monte Carlo")
    times = study["times"]
    rows = []
    bad = []
    for i, row in enumerate(study["table"]):
        rows.append([f"`{row['quantity']}`"] + [f"{z:+.2f}" for z in row["z"]] + [f"{row['max_abs_z']:.2f}"])
        if row["max_abs_z"] > 5:
            bad.append((i, len(times) + 1))
    rep.table(
        ["quantity"] + [f"$z$ at $t = {tt:g}$" for tt in times] + ["max $|z|$ over all $t$"],
        rows,
        caption="$z = (\\text{closure} - \\text{Monte Carlo}) / \\text{s.e.}$; flagged: $|z| > 5$, beyond chance "
        "over all output times",
        bad=bad,
    )
    first = {
        k: "never"
        if study[f"first_time_{k}_abs_z_over_5"] is None
        else f"at $t$ = {study[f'first_time_{k}_abs_z_over_5']:g}"
        for k in ("mean", "var")
    }
    rep.text(f"A state mean first exceeds $|z| = 5$ {first['mean']}; a state variance {first['var']}.")
    rep.table(
        ["closure", "max $|z|$ of the mean", "max $|z|$ of $\\mathbb{E}[h]$", "max rel. error of the position std"],
        [
            (
                f"`{name}`",
                f"{v['max_abs_z_mean']:.2f}",
                f"{v['max_abs_z_E[h]']:.2f}",
                f"{100 * v['max_rel_err_position_std']:.1f} %",
            )
            for name, v in study["closures"].items()
        ],
        caption="every closure over the whole run",
    )
    b = study["bounds"]
    a = b["at_t_final"]
    rep.section("The paper's bounds")
    rep.table(
        [f"at $t = {case['t_final']:g}$", "closure", "lower bound", "upper bound", "Monte Carlo", "s.e."],
        [
            (r"$\mathbb{E}[h]$", a["closure_E[h]"], a["mean_lower"], a["mean_upper"], a["mc_E[h]"], a["mc_E[h]_se"]),
            (
                r"$\mathbb{E}[h^2]$",
                a["closure_E[h2]"],
                a["second_lower"],
                a["second_upper"],
                a["mc_E[h2]"],
                a["mc_E[h2]_se"],
            ),
        ],
        caption=f"bounds integrated from the closure's moments; the Monte Carlo falls outside them by more "
        f"than 3 s.e. at {b['closure_bounds_violated_E[h]']} output times for $\\mathbb{{E}}[h]$ and "
        f"{b['closure_bounds_violated_E[h2]']} for $\\mathbb{{E}}[h^2]$",
    )
    iso = study["isotropic_check"]
    rep.text(
        f"Isotropic noise $Q = pI$ ($p$ = {iso['p']:g}, {iso['samples']} paths): the sampled rise of "
        f"$\\mathbb{{E}}[h^2]$ over $p\\int \\mathbb{{E}}[h|r|^2]\\,dt$ is "
        f"**{iso['ratio']:.2f} ± {iso['ratio_se']:.2f}**: "
        f"$z$ = {iso['z_vs_8']:+.1f} against the derived $8$, $z$ = {iso['z_vs_24']:+.1f} against the paper's $24$."
    )
    rep.section("How far from Gaussian")
    rep.table(
        ["$t$", "outside the 99 % ellipsoid (MC's Gaussian)", "outside (closure's Gaussian)", "$E|r| - |E r|$"],
        [
            (r["t"], f"{100 * r['outside_99_mc']:.2f} %", f"{100 * r['outside_99_closure']:.2f} %", r["E|r|-|E r|"])
            for r in study["shape"]["rows"]
        ],
        caption=f"{study['shape']['samples']} kept paths; a Gaussian puts 1 % outside",
    )
    rep.section("The Monte Carlo step")
    rep.table(
        ["step", "max position error of the noise-free orbit", "in Monte Carlo s.e. of the mean"],
        [(k, v["max_position_error"], v["max_error_over_se"]) for k, v in study["orbit_check"].items()],
    )
    if "halving" in study:
        rep.items(
            study["halving"]["max_abs_z_coarse_vs_fine"],
            caption=f"max $|z|$ of a second Monte Carlo at step {study['halving']['coarse_dt']:g}",
        )
    if "solution_meta" in study:
        rep.closure(study["solution_meta"])
    rep.monte_carlo(
        study.get("monte_carlo_meta", {"samples": study["samples"], "seed": study["seed"], "dt": study["dt"]})
    )
    rep.items(
        {"moment ODEs": f"{study['moment_ode_seconds']:.2f} s", "Monte Carlo": f"{study['monte_carlo_seconds']:.1f} s"},
        caption="wall-clock time",
    )


def two_body_report(study: Mapping, path: str | Path, *, figure: str | Path | None = None,
                    best_figure: str | Path | None = None) -> Path:
    """``report.html`` of ``casmom study two-body`` from the study's result dict."""
    rep = Report(
        "Two-body study: the Gaussian closure against Monte Carlo",
        f"{study['samples']} Monte Carlo paths, step {study['dt']:g}, seed {study['seed']}",
    )
    _two_body_sections(rep, study, figure, best_figure)
    rep.versions(study.get("solution_meta", {}).get("versions"))
    return rep.write(path)


def paper_report(
    summary: Mapping,
    rigid,
    two_body: Mapping,
    path: str | Path,
    *,
    times: Sequence[float],
    rigid_figures: Mapping[str, str | Path],
    two_body_figure: str | Path | None,
    two_body_best_figure: str | Path | None = None,
) -> Path:
    """``report.html`` of ``casmom paper``: the headline numbers, then both studies' pages."""
    r, t = summary["rigid_body"], summary["two_body"]
    rep = Report(
        "The paper's two case studies (casmom paper)",
        "Joshi & Subbarao, *Uncertainty quantification and analysis of dynamical systems with invariants*, "
        "AAS 19-368, recomputed",
    )
    _rigid_body_verdict(rep, rigid)
    rep.section("Headline numbers")
    ek, vk = r["E[K]"], r["Var K"]
    eh, eh2 = t["E[h]"], t["E[h^2]"]
    zv, nm = r["worst_state_variance_z"]
    rep.table(
        ["", "moment ODE / closure", "Monte Carlo", "s.e.", "$z$"],
        [
            (
                f"rigid body, $\\mathbb{{E}}[K]$ at $t = {r['t_final']:g}$",
                ek["moment"],
                ek["mc"],
                ek["se"],
                _z(ek["moment"], ek["mc"], ek["se"]),
            ),
            (
                f"rigid body, $\\operatorname{{Var}} K$ at $t = {r['t_final']:g}$",
                vk["moment"],
                vk["mc"],
                vk["se"],
                _z(vk["moment"], vk["mc"], vk["se"]),
            ),
            (
                f"two-body, $\\mathbb{{E}}[h]$ at $t = {t['t_final']:g}$",
                eh["closure"],
                eh["mc"],
                eh["se"],
                _z(eh["closure"], eh["mc"], eh["se"]),
            ),
            (
                f"two-body, $\\mathbb{{E}}[h^2]$ at $t = {t['t_final']:g}$",
                eh2["closure"],
                eh2["mc"],
                eh2["se"],
                _z(eh2["closure"], eh2["mc"], eh2["se"]),
            ),
        ],
        caption=f"rigid body: {r['samples']} paths ({r['seconds']:.1f} s), worst state variance "
        f"`Var {nm}` at $|z|$ = {zv:.1f}; two-body: {t['samples']} paths ({t['seconds']:.1f} s)",
    )
    with rep.part("Part 1 — the rigid body"):
        _rigid_body_sections(rep, rigid, times, rigid_figures)
    with rep.part("Part 2 — the two-body problem"):
        _two_body_sections(rep, two_body, two_body_figure, two_body_best_figure)
    rep.versions(rigid.solution.meta.get("versions"))
    return rep.write(path)
