"""The ``casmom`` command.

    casmom run MODEL [--closure NAME] [--set NAME=v1,v2,...]... [--mean0 v1,...]
                     [--cov0 v|v1,...] [--t-final T] [--dt-out DT] [--out FILE.json|.npz] [--plot FILE.png]
    casmom mc MODEL --samples N --seed S [--dt DT] [--scheme NAME] [--out FILE]
    casmom validate MODEL [--closure NAME] --samples N
    casmom study rigid-body|two-body [--samples N] [--seed S] [--out DIR]
    casmom paper [--out DIR]
    casmom export MODEL [--closure NAME] --out DIR [--overwrite]
    casmom models

Errors are one line on stderr naming the problem and the fix, with exit status 2.
"""

from __future__ import annotations

import argparse
import sys
import warnings
from pathlib import Path

import numpy as np

__all__ = ["main"]


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Shows ``(default: ...)`` only where there is a default worth showing."""

    def _get_help_string(self, action):
        if action.default in (None, False, [], argparse.SUPPRESS) or "default:" in (action.help or ""):
            return action.help
        return super()._get_help_string(action)


class CliError(Exception):
    """A user error: printed as one line, exit status 2."""


def _floats(text: str, what: str) -> np.ndarray:
    try:
        vals = [float(v) for v in text.split(",") if v.strip() != ""]
    except ValueError:
        raise CliError(f"{what}: expected comma-separated numbers, got {text!r}") from None
    if not vals:
        raise CliError(f"{what}: no numbers given")
    return np.array(vals)


def _parse_sets(items: list[str], sde) -> dict[str, np.ndarray]:
    values: dict[str, np.ndarray] = {}
    for item in items or []:
        name, eq, text = item.partition("=")
        if not eq:
            raise CliError(f"--set {item!r}: expected NAME=v1,v2,... (e.g. --set J=10,12,14)")
        name = name.strip()
        if name not in sde.param_names:
            raise CliError(f"--set {name}: unknown parameter; {sde.name!r} has {list(sde.param_names)}")
        shape = sde.param(name).shape
        arr = _floats(text, f"--set {name}")
        if arr.size != int(np.prod(shape)):
            raise CliError(f"--set {name}: expected {int(np.prod(shape))} values (shape {shape}), got {arr.size}")
        values[name] = arr.reshape(shape) if shape else arr[0]
    return values


def _cov0(text: str | None, default: np.ndarray, n: int) -> np.ndarray:
    if text is None:
        return default
    arr = _floats(text, "--cov0")
    if arr.size == 1:
        return arr[0] * np.eye(n)
    if arr.size == n:
        return np.diag(arr)
    if arr.size == n * n:
        return arr.reshape(n, n)
    raise CliError(f"--cov0: expected 1 (times I), {n} (diagonal) or {n * n} (row-major matrix) values, got {arr.size}")


def _time_grid(t_final: float, dt_out: float) -> np.ndarray:
    if not (t_final > 0 and dt_out > 0):
        raise CliError(f"--t-final and --dt-out must be > 0, got {t_final} and {dt_out}")
    k = int(round(t_final / dt_out))
    if k < 1 or abs(k * dt_out - t_final) > 1e-9 * max(1.0, t_final):
        raise CliError(f"--t-final {t_final} is not a whole number of --dt-out {dt_out} steps")
    return np.linspace(0.0, t_final, k + 1)


def _closure_label(desc: dict) -> str:
    """'cumulant:6', 'gaussian (fifth)', 'linearized': the closure as a user would name it."""
    rule = desc.get("rule")
    if desc.get("spec"):
        return str(desc["spec"])
    if isinstance(rule, dict) and rule.get("rule"):
        return f"{desc.get('name')} ({rule['rule']} rule for non-polynomial integrands)"
    return str(desc.get("name"))


def _print_summary(sol, out=sys.stdout) -> None:
    k = len(sol.t) - 1
    print(f"model {sol.meta.get('model')}  closure {_closure_label(sol.meta.get('closure', {}))}  "
          f"status {sol.status}  t = {sol.t[0]:g} .. {sol.t[-1]:g} ({len(sol.t)} outputs)", file=out)
    print(f"{'':>10} {'mean':>14} {'std':>14}   at t = {sol.t[k]:g}", file=out)
    for i, nm in enumerate(sol.state_names):
        print(f"{nm:>10} {sol.mean[k, i]:14.6e} {sol.std[k, i]:14.6e}", file=out)
    for name, inv in sol.invariants.items():
        print(f"{'E[' + name + ']':>10} {inv.mean[k]:14.6e} {inv.std[k]:14.6e}   Var {name} = {inv.var[k]:.6e}", file=out)
        for moment in ("mean", "second_moment"):
            lo, hi = inv.extra.get(f"{moment}_lower"), inv.extra.get(f"{moment}_upper")
            if lo is not None and hi is not None:
                label = f"E[{name}]" if moment == "mean" else f"E[{name}^2]"
                print(f"{'':>10} bounds on {label}: [{lo[k]:.7g}, {hi[k]:.7g}]", file=out)
    exact = [n for n, e in sol.meta.get("equations", {}).items() if e.get("exact")]
    print(f"exact (no closure error): {', '.join(exact) if exact else 'none'}", file=out)


def _case_inputs(args):
    """Model, parameters, initial state and time grid from the options shared by run/mc/validate."""
    from .models import get_case

    if getattr(args, "out", None) and Path(args.out).suffix not in (".json", ".npz"):
        raise CliError(f"--out {args.out}: use a .json or .npz file name")
    case = get_case(args.model)
    sde = case.factory()
    params = _parse_sets(args.set, sde)
    mean0 = case.mean0 if args.mean0 is None else _floats(args.mean0, "--mean0")
    cov0 = _cov0(args.cov0, case.cov0, sde.n)
    t = _time_grid(args.t_final or case.t_final, args.dt_out or case.dt_out)
    return case, sde, params, mean0, cov0, t


def _write(result, out: str | None) -> None:
    if out:
        path = Path(out)
        if path.suffix == ".npz":
            result.to_npz(path)
        else:
            result.to_json(path)
        print(f"wrote {path}")


def _cmd_run(args) -> int:
    from .moments import make_system
    from .propagate import propagate

    case, sde, params, mean0, cov0, t = _case_inputs(args)
    system = make_system(sde, args.closure or case.closure)
    sol = propagate(system, t, mean0=mean0, cov0=cov0, params=params, raise_on_failure=False)
    _print_summary(sol)
    _write(sol, args.out)
    if args.plot:
        _plot_run(sol, args.plot)
        print(f"wrote {args.plot}")
    return 0 if sol.success else 1


def _plot_run(sol, path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from .plot import plot_invariant, plot_states

    rows = sol.mean.shape[1] + len(sol.invariants)
    fig, axes = plt.subplots(rows, 1, figsize=(7, 2.2 * rows), sharex=True, squeeze=False)
    axes = axes[:, 0]
    plot_states(sol, axes=axes[: sol.mean.shape[1]])
    for ax, name in zip(axes[sol.mean.shape[1]:], sol.invariants, strict=True):
        plot_invariant(sol, name, ax=ax)
    axes[-1].set_xlabel("t")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _monte_carlo(args, case, sde, params, mean0, cov0, t):
    from .montecarlo import monte_carlo

    if args.samples < 2:
        raise CliError(f"--samples must be >= 2, got {args.samples}")
    dt = args.dt if args.dt is not None else case.mc_dt
    return monte_carlo(sde, t, mean0=mean0, cov0=cov0, samples=args.samples, seed=args.seed, params=params,
                       dt=dt, scheme=args.scheme, progress=not args.quiet)


def _cmd_mc(args) -> int:
    case, sde, params, mean0, cov0, t = _case_inputs(args)
    mc = _monte_carlo(args, case, sde, params, mean0, cov0, t)
    k = len(mc.t) - 1
    print(f"model {sde.name}  Monte Carlo {mc.samples} paths  scheme {mc.meta.get('scheme')}  dt {mc.meta.get('dt')}"
          f"  seed {args.seed}  status {mc.status}")
    print(f"{'':>10} {'mean':>14} {'s.e.':>11} {'std':>14}   at t = {mc.t[k]:g}")
    for i, nm in enumerate(sde.state_names):
        print(f"{nm:>10} {mc.mean[k, i]:14.6e} {mc.mean_se[k, i]:11.3e} {np.sqrt(mc.cov[k, i, i]):14.6e}")
    for name, inv in mc.invariants.items():
        print(f"{'E[' + name + ']':>10} {inv.mean[k]:14.6e} {inv.mean_se[k]:11.3e}   "
              f"Var {name} = {inv.var[k]:.6e} ± {inv.var_se[k]:.2e}")
    if mc.message:
        print(mc.message)
    _write(mc, args.out)
    return 0 if mc.status == "success" else 1


def _cmd_validate(args) -> int:
    from .moments import make_system
    from .propagate import propagate
    from .validate import validate

    case, sde, params, mean0, cov0, t = _case_inputs(args)
    system = make_system(sde, args.closure or case.closure)
    sol = propagate(system, t, mean0=mean0, cov0=cov0, params=params, raise_on_failure=False)
    mc = _monte_carlo(args, case, sde, params, mean0, cov0, t)
    report = validate(sol, mc, level=args.level)
    print(report.format())
    return 0 if report.passed else 1


def _cmd_models(args) -> int:
    from .models import MODELS

    for name, case in sorted(MODELS.items()):
        print(f"{name:20s} {case.description}")
        sde = case.factory()
        for prm in sde.params:
            default = "none" if prm.default is None else ",".join(f"{v:g}" for v in np.ravel(prm.default))
            unit = f" [{prm.unit}]" if prm.unit else ""
            print(f"{'':20s}   --set {prm.name}=...  shape {prm.shape}{unit} (row-major), default {default}")
    return 0


def _cmd_study(args) -> int:
    from .studies import rigid_body_study, two_body_study

    if args.model == "rigid-body":
        rigid_body_study(samples=args.samples, seed=args.seed, out=args.out or "results/rigid-body",
                         closure=args.closure, t_final=args.t_final, echo=True)
    else:
        two_body_study(samples=args.samples, seed=args.seed, out=args.out or "results/two-body",
                       t_final=args.t_final or 10.0, echo=True, halving=not args.no_halving)
    return 0


def _cmd_paper(args) -> int:
    from .studies import paper

    paper(out=args.out, rigid_body_samples=args.rigid_body_samples, two_body_samples=args.two_body_samples,
          seed=args.seed, echo=True)
    return 0


def _cmd_export(args) -> int:
    from .codegen import export_model

    res = export_model(args.model, args.out, closure=args.closure, overwrite=args.overwrite,
                       prefix=args.prefix, steps_per_output=args.steps_per_output)
    for f in res.files:
        print(f"wrote {f}")
    print(f"build and run: make -C {res.directory} && {res.directory}/main")
    return 0


def build_parser() -> argparse.ArgumentParser:
    from . import __version__
    from .closures import closure_names

    p = argparse.ArgumentParser(prog="casmom", description="Moment equations of SDEs written in CasADi.")
    p.add_argument("--version", action="version", version=f"casmom {__version__}")
    sub = p.add_subparsers(dest="command", required=True)

    closures = ("closure: linearized, gaussian[:RULE] (RULE: fifth, sr3, ut, gh3, isserlis), cumulant:K "
                "(default: the model's: gaussian)")

    def case_options(q, closure=True, out=True):
        q.add_argument("model", help="model name (see `casmom models`)")
        if closure:
            q.add_argument("--closure", default=None, help=closures)
        q.add_argument("--set", action="append", metavar="NAME=v1,v2,...", help="set a parameter, e.g. J=10,12,14 (repeatable; names, units and defaults: `casmom models`)")
        q.add_argument("--mean0", default=None,
                       help="initial mean, comma-separated, in the state's units (default: the model's)")
        q.add_argument("--cov0", default=None,
                       help="initial covariance: v (times I), n variances or n*n row-major values "
                            "(default: the model's)")
        q.add_argument("--t-final", type=float, default=None,
                       help="final time in the model's time unit (default: the model's: rigid-body 100 s, "
                            "two-body 10 TU, ornstein-uhlenbeck 5)")
        q.add_argument("--dt-out", type=float, default=None,
                       help="output spacing, same unit (default: the model's: 0.1 s, 0.05 TU, 0.05)")
        if out:
            q.add_argument("--out", default=None, help="write the result to FILE.json or FILE.npz")

    def mc_options(q):
        q.add_argument("--samples", type=int, default=10_000, help="Monte Carlo paths")
        q.add_argument("--seed", type=int, default=0, help="seed of the random streams")
        q.add_argument("--dt", type=float, default=None,
                       help="time step, model's time unit (default: the model's validated step -- two-body "
                            "0.05/32 TU -- else the output spacing, refined if stiff)")
        q.add_argument("--scheme", default="auto", help="em, heun, platen or auto (heun for additive noise)")
        q.add_argument("--quiet", action="store_true", help="no progress bar")

    r = sub.add_parser("run", help="propagate the moment ODE of a built-in model",
                       formatter_class=HelpFormatter)
    case_options(r)
    r.add_argument("--plot", default=None, help="write a figure to FILE.png")
    r.set_defaults(func=_cmd_run)

    mc = sub.add_parser("mc", help="Monte Carlo sample moments with standard errors",
                        formatter_class=HelpFormatter)
    case_options(mc, closure=False)
    mc_options(mc)
    mc.set_defaults(func=_cmd_mc)

    v = sub.add_parser("validate", help="moment ODE against Monte Carlo: z-scores and verdicts",
                       formatter_class=HelpFormatter)
    case_options(v, out=False)
    mc_options(v)
    v.add_argument("--level", type=float, default=4.0, help="|z| above which a comparison fails")
    v.set_defaults(func=_cmd_validate)

    s = sub.add_parser("study", help="one of the paper's studies: moment ODE vs Monte Carlo, figures, table",
                       formatter_class=HelpFormatter)
    s.add_argument("model", choices=["rigid-body", "two-body"])
    s.add_argument("--samples", type=int, default=10_000, help="Monte Carlo paths")
    s.add_argument("--seed", type=int, default=0, help="Monte Carlo seed")
    s.add_argument("--closure", default="gaussian", help="closure of the moment ODE (rigid-body)")
    s.add_argument("--t-final", type=float, default=None, help="final time (default: 100 s / 10 TU)")
    s.add_argument("--no-halving", action="store_true", help="two-body: skip the second Monte Carlo at 2 dt")
    s.add_argument("--out", default=None, help="output folder (default: results/MODEL)")
    s.set_defaults(func=_cmd_study)

    pp = sub.add_parser("paper", help="both of the paper's case studies: figures, tables, summary.md/json",
                        formatter_class=HelpFormatter)
    pp.add_argument("--out", default="results/paper", help="output folder")
    pp.add_argument("--rigid-body-samples", type=int, default=10_000, help="Monte Carlo paths, rigid body")
    pp.add_argument("--two-body-samples", type=int, default=20_000, help="Monte Carlo paths, two-body")
    pp.add_argument("--seed", type=int, default=0, help="Monte Carlo seed")
    pp.set_defaults(func=_cmd_paper)

    from ._cli_sweep import add_sweep_parser

    add_sweep_parser(sub)

    e = sub.add_parser("export", help="write the moment ODE as C99 sources, a header, main.c and a Makefile",
                       formatter_class=HelpFormatter)
    e.add_argument("model", help="model name (see `casmom models`)")
    e.add_argument("--closure", default=None, help="closure (default: the model's)")
    e.add_argument("--out", required=True, help="output folder")
    e.add_argument("--prefix", default=None, help="C name prefix (default: from the model name)")
    e.add_argument("--steps-per-output", type=int, default=4, help="RK4 steps per output interval in the C propagator")
    e.add_argument("--overwrite", action="store_true", help="replace an existing non-empty output folder")
    e.set_defaults(func=_cmd_export)

    m = sub.add_parser("models", help="list the built-in models")
    m.set_defaults(func=_cmd_models)
    return p


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)

    def one_line(message, category, *_args, **_kwargs):
        print(f"casmom {args.command}: {category.__name__}: {message}", file=sys.stderr)

    with warnings.catch_warnings():
        warnings.showwarning = one_line  # restored on exit; library callers keep their own
        try:
            return int(args.func(args) or 0)
        except (CliError, ValueError, TypeError, RuntimeError, ImportError) as exc:
            print(f"casmom {args.command}: error: {exc}", file=sys.stderr)
            return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
