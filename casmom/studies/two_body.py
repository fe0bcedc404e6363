"""The two-body validation study: the Gaussian closure against a Monte Carlo.

    casmom study two-body [--samples 100000] [--dt 0.0015625] [--t-final 10] [--out DIR]
    python examples/two_body_study.py  (the same, with the docs' defaults)

The default case (``casmom run two-body``: mu = 1, mean0 = (1, 0, 0, 0, 1.1, 0.2),
cov0 = 1e-6 I, Q = diag(1e-5, 2e-5, 4e-5)) through the moment ODE (closure 'gaussian',
the fifth-degree rule; and 'gaussian:sr3' beside it) and through ``samples`` seeded
Monte Carlo paths (weak order 2, step ``dt``).  It checks the step first: the
noise-free orbit integrated with the same scheme at ``dt`` and ``dt/2`` against an
accurate Kepler solution (scipy DOP853), next to the Monte Carlo standard error of
the mean position, and (unless ``--no-halving``) a whole second Monte Carlo at
``2 dt``.  Then it reports E[h], Var h, E[E], Var E, the state mean and covariance,
z-scores, the paper's bounds on E[h] and E[h^2] against the Monte Carlo, and how far
the distribution is from Gaussian (the cloud bends along the orbit).

casmom's best answer beside the paper's: the Gaussian closure (``gaussian:sr3``) in the
model's coordinates (``Case.coordinates``: equinoctial elements with the mean longitude)
mapped back, against the same Monte Carlo along the orbit (``report['best']``,
``two_body_best.png``). The adaptive mixture is not run here: in these elements it kept one
component (it adds nothing measurable, docs/two_body.md), and with today's defaults its tests
on the elements' heavy right-hand side take about 2.4 s each in the virtual machine (37 in the
first 0.2 time units), minutes for the case (docs/mixture.md, Limits).

Writes ``two_body_study.png``, ``two_body_best.png``, ``two_body_study.json`` and
``report.html`` (one self-contained page) into ``--out``.
"""

from __future__ import annotations

import dataclasses
import json
import time
import warnings
from pathlib import Path

import casadi as ca
import numpy as np

from ..bounds import h_rate_coefficients
from ..models import MODELS, two_body
from ..montecarlo.sampler import monte_carlo
from ..propagate import propagate
from ..solution import jsonable
from ..transform import propagate as propagate_in_coordinates
from ..transform import transform
from ..validate import check_validation_samples
from .pages import two_body_report

__all__ = ["two_body_study"]

try:  # the Kepler reference of the step check and the chi-square quantiles
    from scipy.integrate import solve_ivp
    from scipy.stats import chi2
except ImportError:  # pragma: no cover - exercised only without scipy
    solve_ivp = chi2 = None


def _grid(t_final: float, dt_out: float) -> np.ndarray:
    k = int(round(t_final / dt_out))
    return np.linspace(0.0, k * dt_out, k + 1)


def _cumtrapz(t, y):
    return np.concatenate([[0.0], np.cumsum(0.5 * np.diff(t) * (y[1:] + y[:-1]))])


def orbit_check(sde, t, mean0, dts, mc_se_pos) -> dict:
    """Noise-free orbit with the Monte Carlo's own scheme at each step in ``dts`` against
    DOP853 at rtol 1e-13: the orbit's discretization error, beside the Monte Carlo
    standard error of the mean position at the same times (smallest over components)."""

    def kepler(_, y):
        r = y[:3]
        return np.concatenate([y[3:], -r / np.linalg.norm(r) ** 3])

    ref = solve_ivp(kepler, (t[0], t[-1]), mean0, t_eval=t, method="DOP853", rtol=1e-13, atol=1e-14).y.T
    out = {}
    for dt in dts:
        path = monte_carlo(sde, t, mean0=mean0, cov0=0.0, samples=2, seed=0, dt=dt, params={"Q": [0.0, 0.0, 0.0]},
                           progress=False)
        err = np.abs(path.mean[:, :3] - ref[:, :3]).max(axis=1)
        ratio = err[1:] / mc_se_pos[1:]
        out[f"{dt:g}"] = {"max_position_error": float(err.max()), "max_error_over_se": float(ratio.max())}
    return out


def isotropic_check(samples: int, seed: int, dt: float, t_final: float, p: float = 1e-4, progress="auto") -> dict:
    """Q = p I: the paper's summary says d/dt E[h^2] = 24 p E[h|r|^2]; the derivation gives
    8 p.  Monte Carlo of h^2 and h|r|^2 (the latter integrated by the trapezoid rule):
    the ratio (E[h^2](T) - E[h^2](0)) / (p int_0^T E[h|r|^2] dt), with its standard error."""
    case = MODELS["two-body"]
    sde = two_body(Q=p * np.eye(3))
    h = sde.invariants["h"]
    r = sde.state[:3]
    mc_sde = dataclasses.replace(sde, invariants={"h2": h**2, "hr2": h * ca.dot(r, r)}, derived=())
    t = _grid(t_final, case.dt_out)
    mc = monte_carlo(mc_sde, t, mean0=case.mean0, cov0=case.cov0, samples=samples, seed=seed + 200, dt=dt,
                     progress=progress)
    h2, hr2 = mc.invariants["h2"], mc.invariants["hr2"]
    denom = p * _cumtrapz(t, hr2.mean)[-1]
    ratio = (h2.mean[-1] - h2.mean[0]) / denom
    # h^2(0) is nearly deterministic (cov0 = 1e-6 I), so the error is that of E[h^2](T).
    se = np.hypot(h2.mean_se[-1], h2.mean_se[0]) / denom
    return {"p": p, "t_final": float(t[-1]), "samples": samples, "ratio": float(ratio), "ratio_se": float(se),
            "z_vs_8": float((ratio - 8) / se), "z_vs_24": float((ratio - 24) / se)}


def _z(model, mc, se):
    return (model - mc) / np.where(se > 0, se, np.nan)


def _shape_report(sde, t_pick, case, samples, seed, dt, sol, progress="auto") -> dict:
    """Non-Gaussianity from kept paths at a few times: Mahalanobis distances of the paths
    under the Monte Carlo's own mean/covariance and under the closure's, against the
    chi-square(6) law every Gaussian would follow; the bend of the cloud (E|r| - |E r|)."""
    mc = monte_carlo(sde, t_pick, mean0=case.mean0, cov0=case.cov0, samples=samples, seed=seed + 100, dt=dt,
                     keep_paths=True, progress=progress)
    q99 = chi2.ppf(0.99, 6)
    rows = []
    k_sol = [int(np.argmin(np.abs(sol.t - tk))) for tk in t_pick]
    for k, tk in enumerate(t_pick):
        X = mc.paths[k]
        row = {"t": float(tk)}
        for label, m, C in (("mc", mc.mean[k], mc.cov[k]), ("closure", sol.mean[k_sol[k]], sol.cov[k_sol[k]])):
            if tk == t_pick[0]:
                C = C + 1e-300 * np.eye(6)
            d = X - m
            d2 = np.einsum("ij,ij->i", d @ np.linalg.inv(C), d)
            row[f"outside_99_{label}"] = float(np.mean(d2 > q99))
        r = X[:, :3]
        row["E|r|-|E r|"] = float(np.mean(np.linalg.norm(r, axis=1)) - np.linalg.norm(r.mean(axis=0)))
        rows.append(row)
    return {"samples": samples, "rows": rows}, mc


def two_body_study(
    *,
    samples: int = 100_000,
    seed: int = 0,
    t_final: float = 10.0,
    dt: float = 0.0015625,
    halving: bool = True,
    out: str | Path = "results/two-body",
    echo: bool = False,
    progress="auto",
) -> dict:
    """Run the two-body study (see the module docstring); write ``two_body_study.png``,
    ``two_body_study.json`` and ``report.html`` into ``out`` and return the report as a dict.
    ``progress`` is that of its Monte Carlo runs ([`progress`][casmom.progress])."""
    if solve_ivp is None:
        raise ImportError("the two-body study needs scipy for its Kepler reference: pip install 'casmom[study]'")
    check_validation_samples(samples, "two_body_study(samples=...)")
    out = Path(out)
    warnings.filterwarnings("ignore", message="invariant 'E' is not a polynomial")
    case = MODELS["two-body"]
    sde = two_body()
    t = _grid(t_final, case.dt_out)
    # Sampled functionals besides h and E: h^2 and h|r|^2, the integrands of the E[h^2] bound.
    r = sde.state[:3]
    h = sde.invariants["h"]
    mc_sde = dataclasses.replace(sde, invariants={**sde.invariants, "h2": h**2, "hr2": h * ca.dot(r, r)}, derived=())

    report: dict = {"case": {"mean0": case.mean0.tolist(), "cov0_diag": np.diag(case.cov0).tolist(),
                             "Q": sde.resolve_params()["Q"].tolist(), "mu": 1.0, "t_final": float(t[-1]),
                             "dt_out": case.dt_out}, "samples": samples, "seed": seed, "dt": dt}
    tic = time.perf_counter()
    # the error estimate of the paper's closure is shown (report['best']); the other two skip theirs
    sols = {name: propagate(sde, t, mean0=case.mean0, cov0=case.cov0, closure=name,
                            error_estimate=name == "gaussian")
            for name in ("gaussian", "gaussian:sr3", "linearized")}
    sol = sols["gaussian"]
    report["moment_ode_seconds"] = time.perf_counter() - tic
    best, best_seconds = _best_answers(case, sde, t)
    tic = time.perf_counter()
    mc = monte_carlo(mc_sde, t, mean0=case.mean0, cov0=case.cov0, samples=samples, seed=seed, dt=dt,
                     progress=progress)
    report["monte_carlo_seconds"] = time.perf_counter() - tic
    if echo:
        print(f"moment ODEs {report['moment_ode_seconds']:.1f} s; Monte Carlo {samples} paths, dt = {dt:g}: "
              f"{report['monte_carlo_seconds']:.1f} s ({mc.status})")

    # -- 1. is the step small enough? ------------------------------------------------
    se_pos = mc.mean_se[:, :3].min(axis=1)
    report["orbit_check"] = orbit_check(sde, t, case.mean0, (dt, dt / 2), se_pos)
    if halving:
        mc2 = monte_carlo(mc_sde, t, mean0=case.mean0, cov0=case.cov0, samples=samples, seed=seed + 1, dt=2 * dt,
                          progress=progress)
        zs = {
            "mean": np.abs((mc2.mean - mc.mean) / np.hypot(mc.mean_se, mc2.mean_se))[1:].max(),
            **{f"E[{u}]": np.abs((mc2.invariants[u].mean - mc.invariants[u].mean)
                                 / np.hypot(mc.invariants[u].mean_se, mc2.invariants[u].mean_se))[1:].max()
               for u in ("h", "E")},
        }
        report["halving"] = {"coarse_dt": 2 * dt, "max_abs_z_coarse_vs_fine": {k: float(v) for k, v in zs.items()}}
    if echo:
        for k, v in report["orbit_check"].items():
            print(f"noise-free orbit at dt = {k}: max position error {v['max_position_error']:.2e}, "
                  f"at most {v['max_error_over_se']:.2f} x the Monte Carlo standard error of the mean")
        if halving:
            print(f"Monte Carlo at dt = {2 * dt:g} vs {dt:g}: max |z| {report['halving']['max_abs_z_coarse_vs_fine']}")

    # -- 2. agreement ----------------------------------------------------------------
    picks = [int(np.argmin(np.abs(t - f * t[-1]))) for f in (0.25, 0.5, 0.75, 1.0)]
    rows = []
    for name in ("h", "E"):
        ci, mi = sol.invariants[name], mc.invariants[name]
        for what, model, val, se in (("E", ci.mean, mi.mean, mi.mean_se), ("Var", ci.var, mi.var, mi.var_se)):
            z = _z(model, val, se)
            rows.append({"quantity": f"{what}[{name}]", "closure": model[picks].tolist(), "mc": val[picks].tolist(),
                         "se": se[picks].tolist(), "z": z[picks].tolist(), "max_abs_z": float(np.nanmax(np.abs(z)))})
    for label, model, val, se in (("mean", sol.mean, mc.mean, mc.mean_se),
                                   ("var", *(np.diagonal(c, axis1=1, axis2=2) for c in (sol.cov, mc.cov, mc.cov_se)))):
        for i, nm in enumerate(sol.state_names):
            z = _z(model[:, i], val[:, i], se[:, i])
            rows.append({"quantity": f"{label}[{nm}]", "closure": model[picks, i].tolist(),
                         "mc": val[picks, i].tolist(), "se": se[picks, i].tolist(), "z": z[picks].tolist(),
                         "max_abs_z": float(np.nanmax(np.abs(z)))})
    report["times"] = t[picks].tolist()
    report["table"] = rows
    zmean = np.abs(_z(sol.mean, mc.mean, mc.mean_se))
    first = np.flatnonzero(np.nanmax(zmean, axis=1) > 3)
    report["first_time_mean_abs_z_over_3"] = float(t[first[0]]) if first.size else None
    zvar = np.abs(_z(np.diagonal(sol.cov, axis1=1, axis2=2), np.diagonal(mc.cov, axis1=1, axis2=2),
                     np.diagonal(mc.cov_se, axis1=1, axis2=2)))
    first = np.flatnonzero(np.nanmax(zvar, axis=1) > 3)
    report["first_time_var_abs_z_over_3"] = float(t[first[0]]) if first.size else None
    # |z| > 5 is beyond chance over all 6 x nt comparisons (Bonferroni: 6 nt erfc(5/sqrt 2) < 1e-3
    # for nt <= 290), so the first time it happens dates the closure's breakdown, not a fluctuation.
    for label, zz in (("mean", zmean), ("var", zvar)):
        first = np.flatnonzero(np.nanmax(zz, axis=1) > 5)
        report[f"first_time_{label}_abs_z_over_5"] = float(t[first[0]]) if first.size else None
    other = {}
    for name, s in sols.items():
        other[name] = {
            "max_abs_z_mean": float(np.nanmax(np.abs(_z(s.mean, mc.mean, mc.mean_se)))),
            "max_abs_z_E[h]": float(np.nanmax(np.abs(_z(s.invariants["h"].mean, mc.invariants["h"].mean,
                                                        mc.invariants["h"].mean_se)))),
            "max_rel_err_position_std": float(np.nanmax(np.abs(s.std[1:, :3] / mc.std[1:, :3] - 1))),
        }
    report["closures"] = other

    report["best"] = _best_report(best, best_seconds, sol, mc, picks)

    # -- 3. the bounds -----------------------------------------------------------------
    x = sol.invariants["h"].extra
    coef = h_rate_coefficients(np.diag(sde.resolve_params()["Q"]))
    er2 = np.sum(mc.mean[:, :3] ** 2, axis=1) + np.trace(mc.cov[:, :3, :3], axis1=1, axis2=2)
    hr2 = mc.invariants["hr2"].mean
    mch, mch2 = mc.invariants["h"], mc.invariants["h2"]
    bounds = {
        # Bounds from the closure's own moments, against the Monte Carlo E[h], E[h^2]:
        # violations beyond 3 standard errors.
        "closure_bounds_violated_E[h]": int(np.sum((mch.mean < x["mean_lower"] - 3 * mch.mean_se)
                                                    | (mch.mean > x["mean_upper"] + 3 * mch.mean_se))),
        "closure_bounds_violated_E[h2]": int(np.sum((mch2.mean < x["second_moment_lower"] - 3 * mch2.mean_se)
                                                     | (mch2.mean > x["second_moment_upper"] + 3 * mch2.mean_se))),
        # Bounds from the Monte Carlo's own E|r|^2 and E[h|r|^2] (trapezoid in t).
        "mc_mean_lower": (mch.mean[0] + coef["mean"][0] * _cumtrapz(t, er2)).tolist(),
        "mc_mean_upper": (mch.mean[0] + coef["mean"][1] * _cumtrapz(t, er2)).tolist(),
        "mc_second_lower": (mch2.mean[0] + coef["second_moment"][0] * _cumtrapz(t, hr2)).tolist(),
        "mc_second_upper": (mch2.mean[0] + coef["second_moment"][1] * _cumtrapz(t, hr2)).tolist(),
        "at_t_final": {
            "mean_lower": float(x["mean_lower"][-1]), "mean_upper": float(x["mean_upper"][-1]),
            "closure_E[h]": float(sol.invariants["h"].mean[-1]), "mc_E[h]": float(mch.mean[-1]),
            "mc_E[h]_se": float(mch.mean_se[-1]),
            "second_lower": float(x["second_moment_lower"][-1]), "second_upper": float(x["second_moment_upper"][-1]),
            "closure_E[h2]": float(sol.invariants["h"].second_moment[-1]), "mc_E[h2]": float(mch2.mean[-1]),
            "mc_E[h2]_se": float(mch2.mean_se[-1]),
        },
    }
    report["bounds"] = bounds

    # -- 4. where the Gaussian assumption breaks -----------------------------------------
    t_pick = t[picks]
    t_pick = np.concatenate([[0.0], t_pick])
    shape, kept = _shape_report(sde, t_pick, case, min(samples, 20_000), seed, dt, sol, progress)
    report["shape"] = shape

    report["isotropic_check"] = isotropic_check(samples, seed, 2 * dt, min(t_final, 5.0), progress=progress)
    if echo:
        _print(report)
    report["solution_meta"] = jsonable(sol.meta)
    report["monte_carlo_meta"] = jsonable(mc.meta)
    out.mkdir(parents=True, exist_ok=True)
    (out / "two_body_study.json").write_text(json.dumps(report, indent=1) + "\n")
    _figure(out / "two_body_study.png", t, sol, sols, mc, report, kept)
    _figure_best(out / "two_body_best.png", t, sol, best, mc)
    two_body_report(report, out / "report.html", figure=out / "two_body_study.png",
                    best_figure=out / "two_body_best.png")
    if echo:
        print(f"wrote {out / 'two_body_study.json'}, {out / 'two_body_study.png'}, {out / 'two_body_best.png'} "
              f"and {out / 'report.html'}")
    return report


#: Label of casmom's best two-body answer (in the model's coordinates).
BEST_GAUSSIAN = "gaussian:sr3 in equinoctial-mean"


def _best_answers(case, sde, t):
    """casmom's best answer on the case: one Gaussian (``sr3``) in the coordinates the case
    declares, mapped back to the states; with its wall time (the transform's build counted)."""
    tic = time.perf_counter()
    tr = transform(sde, case.coordinates())
    one = propagate_in_coordinates(tr, t, mean0=case.mean0, cov0=case.cov0, closure="gaussian:sr3")
    return {BEST_GAUSSIAN: one}, {BEST_GAUSSIAN: time.perf_counter() - tic}


def _best_report(best, seconds, sol, mc, picks) -> dict:
    """Per answer (and the Cartesian ``gaussian`` for contrast): at the table times, every
    state variance's relative error ``var / var_mc - 1``, the worst mean error in Monte
    Carlo standard deviations, z of E[h] and Var h; the Monte Carlo's relative standard
    error of each variance; components and wall time."""
    vm = np.diagonal(mc.cov, axis1=1, axis2=2)
    out = {"times": [float(mc.t[k]) for k in picks],
           "mc_var_rel_se": (np.diagonal(mc.cov_se, axis1=1, axis2=2)[picks] / vm[picks]).tolist(), "answers": {}}
    for name, s in {"gaussian (Cartesian, the paper's)": sol, **best}.items():
        v = np.diagonal(s.cov, axis1=1, axis2=2)
        h, mh = s.invariants["h"], mc.invariants["h"]
        out["answers"][name] = {
            "var_rel_err": (v[picks] / vm[picks] - 1).tolist(),
            "worst_var_rel_err": np.abs(v[picks] / vm[picks] - 1).max(axis=1).tolist(),
            "worst_mean_err_sd": np.max(np.abs(s.mean[picks] - mc.mean[picks]) / np.sqrt(vm[picks]), axis=1).tolist(),
            "z_E[h]": _z(h.mean[picks], mh.mean[picks], mh.mean_se[picks]).tolist(),
            "z_Var_h": _z(h.var[picks], mh.var[picks], mh.var_se[picks]).tolist(),
            "components": None if s.components is None else int(s.components.count[-1]),
            # the closure's own estimate (worst over the run), or None where none is computed
            "estimated_error": None if s.error is None else float(s.error.worst_relative_variance),
            "estimate_against": None if s.error is None else s.error.refinement,
            "estimator": None if s.error is None else s.error.estimator,
            "seconds": seconds.get(name),
            "status": str(s.status),
        }
    return out


def _figure_best(path: Path, t, sol, best, mc) -> None:
    """Every state's standard deviation along the orbit: the Monte Carlo (+-3 s.e. of the
    std), the paper's Cartesian Gaussian closure, and casmom's best answers."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(3, 2, figsize=(11, 8.5), sharex=True)
    se_std = np.diagonal(mc.cov_se, axis1=1, axis2=2) / (2 * np.maximum(mc.std, 1e-300))
    for i, ax in enumerate(axes.T.ravel()):
        ax.fill_between(t, mc.std[:, i] - 3 * se_std[:, i], mc.std[:, i] + 3 * se_std[:, i], color="0.75",
                        label=f"Monte Carlo ±3 s.e. ({mc.samples} paths)")
        ax.plot(t, mc.std[:, i], "k", lw=0.8)
        ax.plot(t, sol.std[:, i], "C3--", label="gaussian, Cartesian (the paper's)")
        for (name, s), style in zip(best.items(), ("C0-", "C2:"), strict=False):
            comps = "" if s.components is None else f", {int(s.components.count[-1])} component(s)"
            ax.plot(t, s.std[:, i], style, lw=1.6, label=f"{name}{comps}")
        ax.set_ylabel(f"std {sol.state_names[i]}")
    axes[0, 0].legend(fontsize=7)
    axes[-1, 0].set_xlabel("t [TU]")
    axes[-1, 1].set_xlabel("t [TU]")
    fig.suptitle("two-body: state standard deviations along the orbit, casmom's best answers vs Monte Carlo",
                 fontsize=11)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _print(report: dict) -> None:
    times = report["times"]
    print(f"\n{'quantity':>12} {'t':>6} {'closure':>14} {'Monte Carlo':>14} {'s.e.':>10} {'z':>7}")
    for row in report["table"]:
        for k, tk in enumerate(times):
            print(f"{row['quantity']:>12} {tk:6.2f} {row['closure'][k]:14.7e} {row['mc'][k]:14.7e} "
                  f"{row['se'][k]:10.2e} {row['z'][k]:7.2f}")
    print(f"\nfirst time a state-mean |z| exceeds 3: {report['first_time_mean_abs_z_over_3']}; "
          f"a state variance: {report['first_time_var_abs_z_over_3']}")
    for name, v in report["closures"].items():
        print(f"{name:>14}: max |z| mean {v['max_abs_z_mean']:.1f}, E[h] {v['max_abs_z_E[h]']:.1f}; "
              f"position std within {100 * v['max_rel_err_position_std']:.1f} %")
    b = report["bounds"]
    print(f"bounds from the closure violated by the Monte Carlo (beyond 3 s.e.): E[h] at "
          f"{b['closure_bounds_violated_E[h]']} times, E[h^2] at {b['closure_bounds_violated_E[h2]']} times; "
          f"at t_final {json.dumps({k: round(v, 7) for k, v in b['at_t_final'].items()})}")
    b = report["best"]
    print("\nstate variances against the Monte Carlo (var / var_mc - 1; MC relative s.e. "
          + ", ".join(f"t = {tk:g}: <= {100 * max(se):.2f} %"
                      for tk, se in zip(b["times"], b["mc_var_rel_se"], strict=True)) + ")")
    for name, a in b["answers"].items():
        extra = f", {a['components']} components" if a["components"] is not None else ""
        secs = f", {a['seconds']:.1f} s" if a["seconds"] is not None else ""
        if a.get("estimated_error") is not None:
            secs += (f", estimated error {100 * a['estimated_error']:.3g} % "
                     f"(vs {a['estimate_against']}, {a['estimator']})")
        print(f"{name}{extra}{secs}: " + "; ".join(
            f"t = {tk:g}: worst var {100 * wv:.2f} %, mean {wm:.4f} sd, z E[h] {zh:+.1f}"
            for tk, wv, wm, zh in zip(b["times"], a["worst_var_rel_err"], a["worst_mean_err_sd"], a["z_E[h]"],
                                      strict=True)))
    iso = report["isotropic_check"]
    print(f"Q = {iso['p']:g} I: (E[h^2](T) - E[h^2](0)) / (p int E[h|r|^2]) = {iso['ratio']:.3f} "
          f"+- {iso['ratio_se']:.3f} "
          f"(z = {iso['z_vs_8']:.1f} against 8 p, {iso['z_vs_24']:.1f} against the paper's 24 p)")
    for row in report["shape"]["rows"]:
        print(f"t = {row['t']:5.2f}: outside the 99% ellipsoid: MC's own Gaussian {100 * row['outside_99_mc']:.2f} %, "
              f"closure's {100 * row['outside_99_closure']:.2f} % (1 % if Gaussian); "
              f"E|r| - |E r| = {row['E|r|-|E r|']:.2e}")


def _figure(path: Path, t, sol, sols, mc, report, kept) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(3, 2, figsize=(11, 11.5))
    h, mh = sol.invariants["h"], mc.invariants["h"]
    x = h.extra
    b = report["bounds"]
    a = ax[0, 0]
    h0 = h.mean[0]
    a.fill_between(t, mh.mean - 3 * mh.mean_se - h0, mh.mean + 3 * mh.mean_se - h0, color="0.75", label="MC ±3 s.e.")
    a.plot(t, h.mean - h0, "k", label="closure E[h]")
    a.plot(t, x["mean_lower"] - h0, "C0", label="bounds (closure E|r|²)")
    a.plot(t, x["mean_upper"] - h0, "C0")
    a.plot(t, np.array(b["mc_mean_lower"]) - h0, "C1--", label="bounds (MC E|r|²)")
    a.plot(t, np.array(b["mc_mean_upper"]) - h0, "C1--")
    a.set_ylabel("E[h] − E[h](0)")
    a.legend(fontsize=7)
    a = ax[0, 1]
    a.fill_between(t, mh.var - 3 * mh.var_se, mh.var + 3 * mh.var_se, color="0.75", label="MC ±3 s.e.")
    for name, s in sols.items():
        a.plot(t, s.invariants["h"].var, label=name)
    a.set_ylabel("Var h")
    a.legend(fontsize=7)
    a = ax[1, 0]
    me = mc.invariants["E"]
    a.fill_between(t, me.var - 3 * me.var_se, me.var + 3 * me.var_se, color="0.75", label="MC ±3 s.e.")
    for name, s in sols.items():
        a.plot(t, s.invariants["E"].var, label=name)
    a.set_ylabel("Var E   (E[E] − E[E](0) = tr(Q) t/2 exactly)")
    a.legend(fontsize=7)
    a = ax[1, 1]
    z = _z(sol.mean, mc.mean, mc.mean_se)
    for i, nm in enumerate(sol.state_names):
        a.plot(t, z[:, i], label=f"mean {nm}")
    a.plot(t, _z(h.mean, mh.mean, mh.mean_se), "k", lw=2, label="E[h]")
    a.axhline(3, color="r", lw=0.8)
    a.axhline(-3, color="r", lw=0.8)
    a.set_ylabel("z = (closure − MC) / s.e.")
    a.legend(fontsize=7, ncol=2)
    a = ax[2, 0]
    for i in range(3):
        a.plot(t, mc.std[:, i], f"C{i}", lw=3, alpha=0.4, label=f"MC std {sol.state_names[i]}")
        a.plot(t, sol.std[:, i], f"C{i}--", label=f"closure std {sol.state_names[i]}")
    a.set_xlabel("t [TU]")
    a.set_ylabel("position std [DU]")
    a.legend(fontsize=7)
    # The cloud at t_final in the initial orbital plane, with the 3-sigma ellipses.
    a = ax[2, 1]
    r0, v0 = np.asarray(report["case"]["mean0"][:3]), np.asarray(report["case"]["mean0"][3:])
    e1 = r0 / np.linalg.norm(r0)
    e2 = v0 - (v0 @ e1) * e1
    e2 /= np.linalg.norm(e2)
    P = np.vstack([e1, e2])
    X = kept.paths[-1][:, :3] @ P.T
    a.plot(X[:, 0], X[:, 1], ",", color="0.4", alpha=0.5)
    th = np.linspace(0, 2 * np.pi, 200)
    for label, m, C, style in (("MC Gaussian", mc.mean[-1, :3], mc.cov[-1, :3, :3], "C1"),
                               ("closure", sol.mean[-1, :3], sol.cov[-1, :3, :3], "C0")):
        m2, C2 = P @ m, P @ C @ P.T
        L = np.linalg.cholesky(C2)
        ell = m2[:, None] + 3 * L @ np.vstack([np.cos(th), np.sin(th)])
        a.plot(ell[0], ell[1], style, label=f"{label} 3σ")
        a.plot(*m2, "o", color=style, ms=4)
    nominal = solve_ivp(lambda _, y: np.concatenate([y[3:], -y[:3] / np.linalg.norm(y[:3]) ** 3]),
                        (0, t[-1]), np.asarray(report["case"]["mean0"]), max_step=0.01, rtol=1e-10).y[:3].T @ P.T
    a.plot(nominal[:, 0], nominal[:, 1], "k:", lw=0.8, label="noise-free orbit")
    a.set_aspect("equal", "datalim")
    a.set_xlabel("in-plane e1 [DU]")
    a.set_ylabel("in-plane e2 [DU]")
    a.set_title(f"positions at t = {t[-1]:g} ({kept.samples} paths)", fontsize=9)
    a.legend(fontsize=7)
    fig.suptitle("two-body: Gaussian closure (fifth-degree rule) vs Monte Carlo", fontsize=11)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
