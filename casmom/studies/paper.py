"""``casmom paper``: both of the paper's case studies in one command.

Writes into ``out``:

    rigid-body/   kinetic_energy.png, angular_velocity.png (the paper's figures 1-2),
                  agreement.md, summary.json, moments.json, monte_carlo.json, report.html
    two-body/     two_body_study.png, two_body_study.json, report.html (E[h] with the paper's bounds,
                  where the Gaussian closure breaks)
    summary.md, summary.json   the headline numbers of both, with their provenance
    report.html                both studies on one self-contained page (figures, tables, model,
                               closure, Monte Carlo settings, versions)
"""

from __future__ import annotations

import json
import time
from pathlib import Path

from ..progress import Progress
from ..solution import jsonable
from ..validate import check_validation_samples
from .pages import paper_report
from .rigid_body import TABLE_TIMES, accuracy_table, rigid_body_study
from .two_body import two_body_study

__all__ = ["paper"]


def paper(
    *,
    out: str | Path = "results/paper",
    rigid_body_samples: int = 10_000,
    two_body_samples: int = 20_000,
    seed: int = 0,
    two_body_dt: float = 0.0015625,
    two_body_t_final: float = 10.0,
    rigid_body_t_final: float | None = None,
    echo: bool = True,
    progress="auto",
) -> dict:
    """Run the rigid-body study ([`rigid_body_study`][casmom.studies.rigid_body_study]) and the two-body
    study ([`two_body_study`][casmom.studies.two_body_study], without its second Monte Carlo at 2 dt),
    and write a joint ``summary.md`` / ``summary.json``.  Returns the summary dict.
    ``progress`` ([`progress`][casmom.progress]) shows the two studies and their Monte Carlo runs."""
    try:  # fail before the first study, not after it
        import scipy  # noqa: F401
    except ImportError:
        raise ImportError("casmom paper needs scipy for the two-body study: pip install 'casmom[study]'") from None
    check_validation_samples(rigid_body_samples, "paper(rigid_body_samples=...)")
    check_validation_samples(two_body_samples, "paper(two_body_samples=...)")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    with Progress(3, mode=progress, desc="casmom paper", unit="study") as bar:
        bar.describe("the rigid body")
        tic = time.perf_counter()
        rb = rigid_body_study(samples=rigid_body_samples, seed=seed, out=out / "rigid-body",
                              t_final=rigid_body_t_final, echo=False, progress=progress)
        t_rb = time.perf_counter() - tic
        bar.update()
        bar.describe("the two-body problem")
        tic = time.perf_counter()
        tb = two_body_study(samples=two_body_samples, seed=seed, t_final=two_body_t_final, dt=two_body_dt,
                            halving=False, out=out / "two-body", echo=False, progress=progress)
        t_tb = time.perf_counter() - tic
        bar.update()
        bar.describe("summary and report")
        summary = _summary(rb, tb, t_rb, t_tb)
        (out / "summary.json").write_text(json.dumps(jsonable(summary), indent=1, default=str) + "\n")
        (out / "summary.md").write_text(_markdown(summary, rb.report.format()))
        paper_report(summary, rb, tb, out / "report.html", times=[t for t in TABLE_TIMES if t <= rb.solution.t[-1]]
                     or [float(rb.solution.t[-1])], rigid_figures=rb.files,
                     two_body_figure=out / "two-body" / "two_body_study.png",
                     two_body_best_figure=out / "two-body" / "two_body_best.png")
        bar.update()
    if echo:
        print((out / "summary.md").read_text())
        print(f"wrote {out}/report.html, summary.md, summary.json, rigid-body/, two-body/")
    return summary


def _summary(rb, tb, t_rb, t_tb) -> dict:
    sol, mc = rb.solution, rb.monte_carlo
    k = len(sol.t) - 1
    rep = rb.report
    rigid = {
        "t_final": float(sol.t[k]),
        "samples": mc.samples,
        "seconds": t_rb,
        "E[K]": {"moment": sol.invariants["K"].mean[k], "mc": mc.invariants["K"].mean[k],
                 "se": mc.invariants["K"].mean_se[k], "exact": True},
        "Var K": {"moment": sol.invariants["K"].var[k], "mc": mc.invariants["K"].var[k],
                  "se": mc.invariants["K"].var_se[k], "exact": False},
        "worst_state_variance_z": max(
            (rep[f"cov[{nm},{nm}]"].worst, nm) for nm in sol.state_names
        ),
        "verdict": rep.verdict,
        # per closure (the paper's Gaussian, casmom's recommended): worst variance errors vs MC, own estimate
        "accuracy": list(rb.accuracy),
    }
    b = tb["bounds"]["at_t_final"]
    two = {
        "t_final": tb["case"]["t_final"],
        "samples": tb["samples"],
        "seconds": t_tb,
        "E[h]": {"closure": b["closure_E[h]"], "mc": b["mc_E[h]"], "se": b["mc_E[h]_se"],
                 "lower_bound": b["mean_lower"], "upper_bound": b["mean_upper"]},
        "E[h^2]": {"closure": b["closure_E[h2]"], "mc": b["mc_E[h2]"], "se": b["mc_E[h2]_se"],
                   "lower_bound": b["second_lower"], "upper_bound": b["second_upper"]},
        "bound_violations_beyond_3se": {"E[h]": tb["bounds"]["closure_bounds_violated_E[h]"],
                                        "E[h^2]": tb["bounds"]["closure_bounds_violated_E[h2]"]},
        "first_time_state_mean_abs_z_over_5": tb["first_time_mean_abs_z_over_5"],
        "first_time_state_var_abs_z_over_5": tb["first_time_var_abs_z_over_5"],
        "isotropic_rate_over_p_E[h|r|^2]": {k2: tb["isotropic_check"][k2] for k2 in ("ratio", "ratio_se", "z_vs_8",
                                                                                  "z_vs_24")},
        "best": tb.get("best"),
    }
    return {"rigid_body": rigid, "two_body": two}


def _markdown(s: dict, rb_table: str) -> str:
    r, t = s["rigid_body"], s["two_body"]
    ek, vk = r["E[K]"], r["Var K"]
    eh, eh2 = t["E[h]"], t["E[h^2]"]
    iso = t["isotropic_rate_over_p_E[h|r|^2]"]
    zv, nm = r["worst_state_variance_z"]
    return f"""# The paper's two case studies (casmom paper)

## Rigid body (J = diag(10, 12, 14) kg m², Q = diag(0.005, 0.002, 0.003) N² m² s)

Moment ODE (Gaussian closure) against {r['samples']} Monte Carlo paths, t = 0 ... {r['t_final']:g} s
({r['seconds']:.1f} s in all). Figures: `rigid-body/kinetic_energy.png`, `rigid-body/angular_velocity.png`.

| at t = {r['t_final']:g} s | moment ODE | Monte Carlo | s.e. | z |
|---|---|---|---|---|
| E[K] (exact: E[K](0) + t/2 tr(J⁻¹Q)) | {ek['moment']:.6g} | {ek['mc']:.6g} | {ek['se']:.2g} | {(ek['moment'] - ek['mc']) / ek['se']:+.2f} |
| Var K | {vk['moment']:.6g} | {vk['mc']:.6g} | {vk['se']:.2g} | {(vk['moment'] - vk['mc']) / vk['se']:+.2f} |

The paper's claim that the moments of K agree with Monte Carlo holds. Its covariance equation is
the Gaussian closure, not exact: the worst state variance is Var {nm} at |z| = {zv:.1f} (see
`docs/cumulant.md` for the closures that fix it).

```
{rb_table}
```

The paper's closure against casmom's recommended one (same Monte Carlo; the estimated error is
each closure's own, `Solution.error`):

{_accuracy_md(r.get("accuracy", ()))}

## Two-body (canonical units, mu = 1, Q = diag(1e-5, 2e-5, 4e-5))

Gaussian closure (fifth-degree rule) against {t['samples']} Monte Carlo paths, t = 0 ... {t['t_final']:g}
({t['seconds']:.1f} s). Figure: `two-body/two_body_study.png`.

| at t = {t['t_final']:g} | closure | lower bound | upper bound | Monte Carlo ± s.e. |
|---|---|---|---|---|
| E[h] | {eh['closure']:.7g} | {eh['lower_bound']:.7g} | {eh['upper_bound']:.7g} | {eh['mc']:.7g} ± {eh['se']:.2g} |
| E[h²] | {eh2['closure']:.7g} | {eh2['lower_bound']:.7g} | {eh2['upper_bound']:.7g} | {eh2['mc']:.7g} ± {eh2['se']:.2g} |

The bounds (integrated from the closure's second moments) are violated by the Monte Carlo beyond
3 s.e. at {t['bound_violations_beyond_3se']['E[h]']} output times for E[h] and
{t['bound_violations_beyond_3se']['E[h^2]']} for E[h²]. The Gaussian assumption breaks along the
orbit: a state variance first exceeds |z| = 5 (beyond chance over all output times) at
t = {t['first_time_state_var_abs_z_over_5']}, a state mean at t = {t['first_time_state_mean_abs_z_over_5']}.

casmom's best answers, in the equinoctial elements with the mean longitude, mapped back
(figure `two-body/two_body_best.png`):

{_best_md(t.get("best"))}

Isotropic noise Q = pI: the sampled rate of E[h²] divided by p E[h|r|²] is
{iso['ratio']:.2f} ± {iso['ratio_se']:.2f} (z = {iso['z_vs_8']:+.1f} against our 8, z = {iso['z_vs_24']:+.1f}
against the paper's 24; erratum E7 in `docs/errata.md`).
"""


def _accuracy_md(accuracy) -> str:
    if not accuracy:
        return "(not run)"
    return accuracy_table(accuracy)


def _best_md(best) -> str:
    if not best:
        return "(not run)"
    lines = ["| answer | t | worst state variance error | MC s.e. (largest) | worst mean error (MC sd) | components | "
             "wall time |", "|---|---|---|---|---|---|---|"]
    for name, a in best["answers"].items():
        for k, tk in enumerate(best["times"]):
            lines.append(f"| {name} | {tk:g} | {100 * a['worst_var_rel_err'][k]:.2f} % | "
                         f"{100 * max(best['mc_var_rel_se'][k]):.2f} % | {a['worst_mean_err_sd'][k]:.4f} | "
                         f"{'—' if a['components'] is None else a['components']} | "
                         f"{'—' if a['seconds'] is None else format(a['seconds'], '.1f') + ' s'} |")
    return "\n".join(lines)
