"""What the ``casmom`` subcommands share: the help formatter, ``CliError``, the parsers of
numbers, parameters, initial states and time grids, and the options of a model run."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from ..models import get_case

__all__ = ["HelpFormatter", "CliError", "floats", "parse_sets", "cov0_option", "time_grid", "closure_label",
           "print_summary", "case_inputs", "write_result", "add_case_options", "add_mc_options", "CLOSURE_HELP"]

CLOSURE_HELP = ("closure: linearized, gaussian[:RULE] (RULE: fifth, sr3, ut, gh3, isserlis), cumulant:K "
                "(default: the model's: gaussian)")


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Shows ``(default: ...)`` only where there is a default worth showing."""

    def _get_help_string(self, action):
        if action.default in (None, False, [], argparse.SUPPRESS) or "default:" in (action.help or ""):
            return action.help
        return super()._get_help_string(action)


class CliError(Exception):
    """A user error: printed as one line, exit status 2."""


def floats(text: str, what: str) -> np.ndarray:
    try:
        vals = [float(v) for v in text.split(",") if v.strip() != ""]
    except ValueError:
        raise CliError(f"{what}: expected comma-separated numbers, got {text!r}") from None
    if not vals:
        raise CliError(f"{what}: no numbers given")
    return np.array(vals)


def parse_sets(items: list[str], sde) -> dict[str, np.ndarray]:
    values: dict[str, np.ndarray] = {}
    for item in items or []:
        name, eq, text = item.partition("=")
        if not eq:
            raise CliError(f"--set {item!r}: expected NAME=v1,v2,... (e.g. --set J=10,12,14)")
        name = name.strip()
        if name not in sde.param_names:
            raise CliError(f"--set {name}: unknown parameter; {sde.name!r} has {list(sde.param_names)}")
        shape = sde.param(name).shape
        arr = floats(text, f"--set {name}")
        if arr.size != int(np.prod(shape)):
            raise CliError(f"--set {name}: expected {int(np.prod(shape))} values (shape {shape}), got {arr.size}")
        values[name] = arr.reshape(shape) if shape else arr[0]
    return values


def cov0_option(text: str | None, default: np.ndarray, n: int) -> np.ndarray:
    if text is None:
        return default
    arr = floats(text, "--cov0")
    if arr.size == 1:
        return arr[0] * np.eye(n)
    if arr.size == n:
        return np.diag(arr)
    if arr.size == n * n:
        return arr.reshape(n, n)
    raise CliError(f"--cov0: expected 1 (times I), {n} (diagonal) or {n * n} (row-major matrix) values, got {arr.size}")


def time_grid(t_final: float, dt_out: float) -> np.ndarray:
    if not (t_final > 0 and dt_out > 0):
        raise CliError(f"--t-final and --dt-out must be > 0, got {t_final} and {dt_out}")
    k = int(round(t_final / dt_out))
    if k < 1 or abs(k * dt_out - t_final) > 1e-9 * max(1.0, t_final):
        raise CliError(f"--t-final {t_final} is not a whole number of --dt-out {dt_out} steps")
    return np.linspace(0.0, t_final, k + 1)


def closure_label(desc: dict) -> str:
    """'cumulant:6', 'gaussian (fifth)', 'linearized': the closure as a user would name it."""
    rule = desc.get("rule")
    if desc.get("spec"):
        return str(desc["spec"])
    if isinstance(rule, dict) and rule.get("rule"):
        return f"{desc.get('name')} ({rule['rule']} rule for non-polynomial integrands)"
    return str(desc.get("name"))


def print_summary(sol, out=sys.stdout) -> None:
    k = len(sol.t) - 1
    print(f"model {sol.meta.get('model')}  closure {closure_label(sol.meta.get('closure', {}))}  "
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
    exact = [n for n, e in sol.meta.get("equations", {}).items() if e.get("value_exact")]
    print(f"exact (no closure error): {', '.join(exact) if exact else 'none'}", file=out)


def case_inputs(args):
    """Model, parameters, initial state and time grid from the options shared by run/mc/validate."""
    if getattr(args, "out", None) and Path(args.out).suffix not in (".json", ".npz"):
        raise CliError(f"--out {args.out}: use a .json or .npz file name")
    case = get_case(args.model)
    sde = case.factory()
    params = parse_sets(args.set, sde)
    mean0 = case.mean0 if args.mean0 is None else floats(args.mean0, "--mean0")
    cov0 = cov0_option(args.cov0, case.cov0, sde.n)
    t = time_grid(args.t_final or case.t_final, args.dt_out or case.dt_out)
    return case, sde, params, mean0, cov0, t


def write_result(result, out: str | None) -> None:
    if out:
        path = Path(out)
        if path.suffix == ".npz":
            result.to_npz(path)
        else:
            result.to_json(path)
        print(f"wrote {path}")


def add_case_options(q, closure=True, out=True) -> None:
    """The options every model run takes: model, closure, parameters, initial state, time grid, output."""
    q.add_argument("model", help="model name (see `casmom models`)")
    if closure:
        q.add_argument("--closure", default=None, help=CLOSURE_HELP)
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


def add_mc_options(q) -> None:
    """The Monte Carlo options of ``mc`` and ``validate``."""
    q.add_argument("--samples", type=int, default=10_000, help="Monte Carlo paths")
    q.add_argument("--seed", type=int, default=0, help="seed of the random streams")
    q.add_argument("--dt", type=float, default=None,
                   help="time step, model's time unit (default: the model's validated step -- two-body "
                        "0.05/32 TU -- else the output spacing, refined if stiff)")
    q.add_argument("--scheme", default="auto", help="em, heun, platen or auto (heun for additive noise)")
    q.add_argument("--quiet", action="store_true", help="no progress bar")
