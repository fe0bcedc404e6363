"""``casmom run``, ``casmom mc`` and ``casmom validate``: one model, propagated, sampled, or both and compared."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from ..closures import resolve_closure
from ..montecarlo import monte_carlo
from ..plot import nonnegative_invariants, plot_invariant, plot_states, time_label
from ..propagate import propagate
from ..transform import propagate as propagate_in_coordinates
from ..transform import transform
from ..validate import validate
from .common import (
    PLOT_SUFFIXES,
    CliError,
    HelpFormatter,
    add_case_options,
    add_mc_options,
    add_scheduler_option,
    build_system,
    case_inputs,
    format_dt,
    positive_float,
    print_summary,
    progress_wanted,
    save_figure,
    write_result,
)

__all__ = ["add_run_parsers"]


def add_run_parsers(sub) -> None:
    """Register ``run``, ``mc`` and ``validate`` on ``sub`` (from ``add_subparsers``)."""
    r = sub.add_parser("run", help="propagate the moment ODE of a built-in model",
                       formatter_class=HelpFormatter)
    add_case_options(r)
    _add_coordinates_option(r)
    r.add_argument("--plot", default=None, help=f"write a figure to FILE ({', '.join(PLOT_SUFFIXES)})")
    r.set_defaults(func=_cmd_run)

    mc = sub.add_parser("mc", help="Monte Carlo sample moments with standard errors",
                        formatter_class=HelpFormatter)
    add_case_options(mc, closure=False)
    add_mc_options(mc)
    add_scheduler_option(mc)
    mc.set_defaults(func=_cmd_mc)

    v = sub.add_parser("validate", help="moment ODE against Monte Carlo: z-scores and verdicts",
                       formatter_class=HelpFormatter)
    add_case_options(v, out=False)
    _add_coordinates_option(v)
    add_mc_options(v)
    add_scheduler_option(v)
    v.add_argument("--level", type=positive_float, default=4.0, help="|z| above which a comparison fails")
    v.set_defaults(func=_cmd_validate)


def _add_coordinates_option(q) -> None:
    q.add_argument("--tol", type=positive_float, default=None,
                   help="with --closure auto: the relative error of the variances to certify (default 0.05)")
    q.add_argument("--coordinates", choices=["auto", "model", "state"], default="auto",
                   help="propagate in the model's declared coordinates and map back (model), in the state "
                        "(state), or as the model recommends for the closure (auto: e.g. two-body's mixture "
                        "in its orbital elements)")


def solve_case(args, case, sde, params, mean0, cov0, t):
    """The moment solve of ``casmom run`` and ``casmom validate`` (the same computation for
    both): the closure of ``--closure`` (default the model's), in the model's coordinates
    when ``--coordinates model`` or, with ``auto``, when the model recommends them for this
    closure (`Case.coordinates_for`), mapped back by `casmom.transform.propagate`; else in
    the state.  Returns the solution and a line saying how it was computed (or None)."""
    spec = args.closure or case.closure
    if args.tol is not None and spec != "auto":
        raise CliError(f"--tol {args.tol:g} is for --closure auto; with --closure {spec} the estimate is reported as is")
    if spec == "auto":
        if args.coordinates == "model":
            raise CliError("--closure auto chooses among closures in the state's coordinates; drop --coordinates model")
        sol = propagate(sde, t, closure="auto", tol=args.tol or 0.05, mean0=mean0, cov0=cov0, params=params,
                        raise_on_failure=False)
        tried = ", ".join(f"{r['closure']} ({r['status']}"
                          + (f", estimated {100 * r['estimate']:.3g} %" if "estimate" in r else "") + ")"
                          for r in sol.meta["auto"]["tried"])
        chosen = sol.meta["auto"]["chosen"] or f"none; best {sol.meta['auto'].get('best')}"
        return sol, f"closure auto, tol {args.tol or 0.05:g}: chose {chosen}; tried {tried}"
    closure = resolve_closure(spec)
    where = args.coordinates
    if where == "auto":
        where = "model" if case.coordinates is not None and closure.name in case.coordinates_for else "state"
    if where == "model" and case.coordinates is None:
        raise CliError(f"--coordinates model: the model {args.model!r} declares no coordinates; use "
                       f"--coordinates state")
    if where == "state":
        system = build_system(sde, spec)
        return propagate(system, t, mean0=mean0, cov0=cov0, params=params, raise_on_failure=False), None
    coords = case.coordinates()
    kind, _, rule = coords.closure.partition(":")
    if args.closure is None and closure.name == kind:
        closure = resolve_closure(coords.closure)  # the model's default closure, as the coordinates recommend it
    elif "rule=" not in spec and kind == "gaussian" and rule and isinstance(getattr(closure, "rule", None), str):
        # a component rule the user did not choose: the coordinates' recommended one (gaussian:sr3
        # for the two-body elements: the same variances as fifth within 0.3 %, 5x faster)
        closure = replace(closure, rule=rule)
    sol = propagate_in_coordinates(transform(sde, coords), t, mean0=mean0, cov0=cov0, params=params,
                                   closure=closure, raise_on_failure=False)
    c = sol.meta["coordinates"]
    rule = closure.rule if isinstance(getattr(closure, "rule", None), str) else None
    line = (f"{closure.spec}{f' (component rule {rule})' if rule else ''} propagated in the model's coordinates "
            f"{c['name']!r}, mapped back to the states by the {c['back_rule']['rule']} rule")
    mx = sol.meta.get("mixture")
    if mx:
        line += f" ({mx.get('components')} mixture components at the end, at most {mx.get('max_components_reached')})"
    return sol, line


def _cmd_run(args) -> int:
    case, sde, params, mean0, cov0, t = case_inputs(args)
    sol, how = solve_case(args, case, sde, params, mean0, cov0, t)
    if how:
        print(how)
    print_summary(sol)
    write_result(sol, args.out)
    if args.plot:
        _plot_run(sol, args.plot, nonnegative_invariants(sde, sol.meta.get("params")))
        print(f"wrote {args.plot}")
    return 0 if sol.success else 1


def _plot_run(sol, path: str, nonnegative=frozenset()) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = sol.mean.shape[1] + len(sol.invariants)
    fig, axes = plt.subplots(rows, 1, figsize=(7, 2.2 * rows), sharex=True, squeeze=False)
    axes = axes[:, 0]
    plot_states(sol, axes=axes[: sol.mean.shape[1]])
    axes[sol.mean.shape[1] - 1].set_xlabel("")  # the time axis is labelled once, at the bottom
    for ax, name in zip(axes[sol.mean.shape[1]:], sol.invariants, strict=True):
        plot_invariant(sol, name, ax=ax, nonnegative=name in nonnegative)
    axes[-1].set_xlabel(time_label(sol))
    fig.tight_layout()
    try:
        save_figure(fig, path)
    finally:
        plt.close(fig)


def _monte_carlo(args, case, sde, params, mean0, cov0, t):
    dt = args.dt if args.dt is not None else case.mc_dt
    return monte_carlo(sde, t, mean0=mean0, cov0=cov0, samples=args.samples, seed=args.seed, params=params,
                       dt=dt, scheme=args.scheme, progress=progress_wanted(args), client=args.scheduler)


def _cmd_mc(args) -> int:
    case, sde, params, mean0, cov0, t = case_inputs(args)
    mc = _monte_carlo(args, case, sde, params, mean0, cov0, t)
    k = len(mc.t) - 1
    dt = format_dt(args.dt if args.dt is not None else case.mc_dt, mc.meta.get("dt"))
    print(f"model {sde.name}  Monte Carlo {mc.samples} paths  scheme {mc.meta.get('scheme')}  dt {dt}"
          f"  seed {args.seed}  status {mc.status}")
    print(f"{'':>10} {'mean':>14} {'s.e.':>11} {'std':>14}   at t = {mc.t[k]:g}")
    for i, nm in enumerate(sde.state_names):
        print(f"{nm:>10} {mc.mean[k, i]:14.6e} {mc.mean_se[k, i]:11.3e} {np.sqrt(mc.cov[k, i, i]):14.6e}")
    for name, inv in mc.invariants.items():
        print(f"{'E[' + name + ']':>10} {inv.mean[k]:14.6e} {inv.mean_se[k]:11.3e}   "
              f"Var {name} = {inv.var[k]:.6e} ± {inv.var_se[k]:.2e}")
    if mc.message:
        print(mc.message)
    write_result(mc, args.out)
    return 0 if mc.status == "success" else 1


def _cmd_validate(args) -> int:
    case, sde, params, mean0, cov0, t = case_inputs(args)
    sol, how = solve_case(args, case, sde, params, mean0, cov0, t)
    if how:
        print(how)
    mc = _monte_carlo(args, case, sde, params, mean0, cov0, t)
    report = validate(sol, mc, level=args.level)
    print(report.format())
    return 0 if report.passed else 1
