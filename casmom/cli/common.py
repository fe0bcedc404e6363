"""What the ``casmom`` subcommands share: the argument parser (one-line errors), the
``type=`` functions that check numbers where they are parsed, ``CliError``, the parsers of
parameters, initial states and time grids, the checks made before any work (output paths,
grid, Monte Carlo and closure sizes), and the options of a model run.

Every number of every subcommand is checked when it is parsed (`finite_float`,
`positive_float`, `count`): ``0``, ``inf``, ``nan``, negative values and counts
that are not whole numbers are one-line errors with exit status 2, before any work.
"""

from __future__ import annotations

import argparse
import math
import os
import re
import sys
import tempfile
import textwrap
from pathlib import Path

import numpy as np

from ..checks import MemoryBudgetError, check_memory
from ..closures import CumulantClosure, closure_names, resolve_closure
from ..closures.sigma_points import _ALIASES as _RULE_ALIASES  # the rule table itself, so --help cannot drift
from ..closures.sigma_points import _RULES as _RULE_CLASSES
from ..files import atomic_path, check_writable
from ..models import get_case
from ..moments import check_build_budget, make_system
from ..montecarlo.schemes import SCHEMES, pick_scheme
from ..solution import leg_label
from ..validate import check_validation_samples

__all__ = ["ArgumentParser", "HelpFormatter", "CliError", "finite_float", "positive_float", "count", "closure_spec",
           "rule_names", "closure_help", "check_closure_size", "build_system", "floats", "parse_sets",
           "cov0_option", "time_grid", "check_grid_size", "check_mc_work", "validation_samples", "check_out_dir",
           "out_file",
           "closure_label", "print_summary", "case_inputs", "write_result", "save_figure", "progress_wanted",
           "format_dt", "add_case_options", "add_mc_options", "MAX_SAMPLES", "MAX_PATH_STEPS", "MAX_STEPS",
           "MAX_TRACKED_MOMENTS", "OUT_SUFFIXES", "PLOT_SUFFIXES"]

#: Largest ``--samples``: 10^9 paths give a relative standard error of 3e-5 and take hours;
#: more is a typo (``1e12``), not a run.
MAX_SAMPLES = 10**9
#: Largest Monte Carlo work (paths x internal steps) the command line starts: about three
#: hours at 10^8 path-steps per second.
MAX_PATH_STEPS = 10**12
#: Most internal steps per path the command line starts (``--dt 1e-9`` over 1 s is 10^9: a
#: typo, not a run; 10^7 is the scale issue 13 names for the automatic step's guard).
MAX_STEPS = 10**7
#: Largest moment state a closure may build from the command line: ``cumulant:K`` tracks
#: ``C(n + K, n) - 1`` moments of n states, and the build's cost grows faster than the count
#: (benchmarks/calibrate_build_cost.py).
MAX_TRACKED_MOMENTS = 1000
OUT_SUFFIXES = (".json", ".npz")
PLOT_SUFFIXES = (".png", ".pdf", ".svg")


#: A value that starts like a negative number (``-1``, ``-.5``, ``-1,-1``, ``-2e-3,1``): argparse
#: takes ``--mean0 -1,-1`` for an option followed by another option and says "expected one
#: argument" (it knows ``-1`` but not ``-1,-1`` as a number).
_NEGATIVE_VALUE = re.compile(r"-(\d|\.\d)")


class ArgumentParser(argparse.ArgumentParser):
    """``argparse`` with its errors on one line (``casmom run: error: ...``), exit status 2, and
    a negative value accepted after an option that takes one (``--mean0 -1,-1`` is read as
    ``--mean0=-1,-1``)."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} (see `{self.prog} --help`)\n")

    def parse_known_args(self, args=None, namespace=None):
        args = list(sys.argv[1:] if args is None else args)
        joined, i = [], 0
        while i < len(args):
            tok = args[i]
            action = self._option_string_actions.get(tok) if tok.startswith("-") else None
            if (action is not None and action.nargs is None and i + 1 < len(args)
                    and _NEGATIVE_VALUE.match(args[i + 1])):
                joined.append(f"{tok}={args[i + 1]}")
                i += 2
                continue
            joined.append(tok)
            i += 1
        return super().parse_known_args(joined, namespace)


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Shows ``(default: ...)`` only where there is a default worth showing."""

    def _get_help_string(self, action):
        if action.default in (None, False, [], argparse.SUPPRESS) or "default:" in (action.help or ""):
            return action.help
        return super()._get_help_string(action)

    def _split_lines(self, text, width):
        # never break inside a hyphenated name ('spherical-radial'): a reader copies it from the help
        return textwrap.wrap(" ".join(text.split()), width, break_on_hyphens=False)


class CliError(ValueError):
    """A user error: printed as one line, exit status 2 (a ``ValueError``: bad input)."""


# -- numbers, checked where they are parsed (argparse ``type=``) -----------------------------
def finite_float(text: str) -> float:
    """``text`` as a finite float (``nan``, ``inf`` refused)."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
    return v


def positive_float(text: str) -> float:
    """``text`` as a finite float ``> 0`` (``0``, negatives, ``nan``, ``inf`` refused)."""
    v = finite_float(text)
    if not v > 0:
        raise argparse.ArgumentTypeError(f"expected a number > 0, got {text!r}")
    return v


def count(minimum: int = 1, maximum: int | None = None):
    """An argparse ``type=``: a whole number in ``[minimum, maximum]``. ``'1e4'`` is read as
    10000 (a float with no fractional part); ``'2.5'``, ``'nan'``, ``'inf'`` are refused."""

    def whole_number(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            try:
                f = float(text)
            except ValueError:
                raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
            if not (math.isfinite(f) and f.is_integer()):
                raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
            v = int(f)
        if v < minimum:
            raise argparse.ArgumentTypeError(f"expected a whole number >= {minimum}, got {text!r}")
        if maximum is not None and v > maximum:
            raise argparse.ArgumentTypeError(f"expected a whole number <= {maximum:.0e}, got {text!r}")
        return v

    return whole_number


# -- closures --------------------------------------------------------------------------------
def rule_names() -> list[str]:
    """The rules ``gaussian:RULE`` accepts: the table of [`sigma_points`][casmom.closures.sigma_points]
    (``gh`` as ``gh<p>``), its aliases, and ``isserlis`` (no rule: the exact series)."""
    names = [("gh<p>" if r == "gh" else r) for r in sorted(_RULE_CLASSES)]
    return names + sorted(_RULE_ALIASES) + ["isserlis"]


def closure_help(default: str = "the model's") -> str:
    """The ``--closure`` help: every registered closure name and every accepted rule."""
    return (f"closure: {', '.join(closure_names())}; gaussian:RULE with RULE one of {', '.join(rule_names())} "
            f"(gh<p>: p Gauss-Hermite points per axis, e.g. gh3, gh5; ut(alpha=..,beta=..,kappa=..) sets the "
            f"unscented transform's options); cumulant:K with K >= 2; auto: the cheapest closure whose certified "
            f"error estimate meets --tol (default: {default})")


def closure_spec(text: str) -> str:
    """An argparse ``type=``: ``text`` if [`resolve_closure`][casmom.closures.resolve_closure] accepts it
    (any registered name, including ones registered later) or it is ``auto`` (the cheapest
    closure certified to ``--tol``), else the resolver's message."""
    if text == "auto":
        return text
    try:
        resolve_closure(text)
    except (ValueError, TypeError) as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return text


def check_closure_size(sde, spec: str) -> None:
    """Refuse a closure whose moment state exceeds `MAX_TRACKED_MOMENTS`
    (``cumulant:100`` on 3 states would track C(103, 3) - 1 = 176,850 moments) or whose build
    is estimated to exceed the build budget ([`check_build_budget`][casmom.moments.check_build_budget]);
    ``auto`` is checked per candidate when it builds."""
    if spec == "auto":
        return
    closure = resolve_closure(spec)
    if isinstance(closure, CumulantClosure):
        n, k = sde.n, closure.order
        tracked = math.comb(n + k, n) - 1
        if tracked > MAX_TRACKED_MOMENTS:
            fit = max((j for j in range(2, k) if math.comb(n + j, n) - 1 <= MAX_TRACKED_MOMENTS), default=2)
            raise CliError(
                f"--closure {spec}: tracks {tracked:,} moments of {n} states (C(n+K, n) - 1), more than the "
                f"{MAX_TRACKED_MOMENTS} the command line builds; use cumulant:K with K <= {fit}"
            )
    try:
        check_build_budget(sde, closure)
    except ValueError as exc:
        raise CliError(f"--closure {spec}: {exc}") from None


def build_system(sde, spec: str):
    """``make_system(sde, spec)`` after `check_closure_size`."""
    check_closure_size(sde, spec)
    return make_system(sde, spec)


# -- values ----------------------------------------------------------------------------------
def floats(text: str, what: str) -> np.ndarray:
    """Comma-separated finite numbers; an empty entry (``1,,0``), ``nan`` or ``inf`` is an error."""
    items = [v.strip() for v in text.split(",")]
    if all(v == "" for v in items):
        raise CliError(f"{what}: no numbers given")
    vals = []
    for i, v in enumerate(items, start=1):
        if v == "":
            raise CliError(f"{what} {text!r}: entry {i} is empty; write every value, e.g. 1,0,0")
        try:
            vals.append(float(v))
        except ValueError:
            raise CliError(f"{what} {text!r}: entry {i} ({v!r}) is not a number") from None
        if not math.isfinite(vals[-1]):
            raise CliError(f"{what} {text!r}: entry {i} is {v}; every value must be finite")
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
        if name in values:
            raise CliError(f"--set {name}: given twice; give each parameter once")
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


# -- sizes and paths, checked before any work ------------------------------------------------
def check_grid_size(sde, nt: int, *, who: str) -> None:
    """A ``CliError`` when ``nt`` output times of ``sde`` would not fit the memory budget of
    [`check_memory`][casmom.checks.check_memory]: the result holds ``t``, ``mean``, ``cov`` and three
    series per invariant (8 bytes each), and the integrator and conversions about two copies more."""
    n, m = sde.n, len(sde.invariants)
    per_time = 1 + n + n * n + 3 * m
    try:
        check_memory({f"{nt:,} output times x {per_time} values x 3 copies": 24 * nt * per_time}, None,
                     who=who, fix="use a larger --dt-out or a smaller --t-final")
    except MemoryBudgetError as exc:
        raise CliError(str(exc)) from None


def time_grid(t_final: float, dt_out: float, sde=None, *, who: str = "casmom") -> np.ndarray:
    """``0, dt_out, ..., t_final``: both finite and > 0, ``t_final`` a whole number of steps,
    and (given ``sde``) the result's arrays within the memory budget -- before allocating it."""
    if not (math.isfinite(t_final) and math.isfinite(dt_out) and t_final > 0 and dt_out > 0):
        raise CliError(f"--t-final and --dt-out must be finite and > 0, got {t_final:g} and {dt_out:g}")
    k = round(t_final / dt_out)
    if k < 1 or abs(k * dt_out - t_final) > 1e-9 * max(1.0, t_final):
        raise CliError(f"--t-final {t_final:g} is not a whole number of --dt-out {dt_out:g} steps")
    if sde is not None:
        check_grid_size(sde, k + 1, who=who)
    return np.linspace(0.0, t_final, k + 1)


def check_mc_work(samples: int, t_final: float, dt: float | None) -> None:
    """Refuse more than `MAX_STEPS` steps ``ceil(t_final / dt)`` per path or more than
    `MAX_PATH_STEPS` path-steps (when the step is known before the run)."""
    if dt is None:
        return
    steps = math.ceil(t_final / dt * (1 - 1e-12))
    if steps > MAX_STEPS:
        raise CliError(
            f"--dt {dt:g} over --t-final {t_final:g} is {steps:,} steps per path, more than the {MAX_STEPS:.0e} the "
            f"command line runs; use a larger --dt (or leave it out for the model's step)"
        )
    if samples * steps > MAX_PATH_STEPS:
        raise CliError(
            f"Monte Carlo of {samples:,} paths x {steps:,} steps (t_final {t_final:g} / dt {dt:g}) = "
            f"{samples * steps:.2g} path-steps, more than the {MAX_PATH_STEPS:.0e} the command line runs; "
            f"use fewer --samples, a larger --dt or a smaller --t-final"
        )


def validation_samples(samples: int, option: str) -> None:
    """[`check_validation_samples`][casmom.validate.check_validation_samples] for a ``--samples`` option of a command
    that compares moments with Monte Carlo (validate, study, paper), before any work."""
    try:
        check_validation_samples(samples, option)
    except ValueError as exc:
        raise CliError(str(exc)) from None


def check_out_dir(path: str, option: str = "--out") -> Path:
    """An output folder that exists and takes a new file, or that can be created (a probe
    folder is made and removed in its nearest existing ancestor): permissions alone say yes
    to root and on read-only mounts."""
    p = Path(path)
    if p.exists() and not p.is_dir():
        raise CliError(f"{option} {path}: exists and is not a folder; give a folder name")
    anc = p.absolute()
    while not anc.exists():
        anc = anc.parent
    if not anc.is_dir():
        raise CliError(f"{option} {path}: cannot be created, {str(anc)!r} is not a folder")
    try:
        probe = tempfile.mkdtemp(prefix=".casmom-probe-", dir=anc)
    except OSError as exc:
        what = "is not writable" if p.exists() else f"cannot be created in {str(anc)!r}"
        raise CliError(f"{option} {path}: the folder {what} ({exc.strerror or exc})") from None
    os.rmdir(probe)
    return p


def out_file(path: str | None, option: str, suffixes: tuple[str, ...]) -> Path | None:
    """[`check_writable`][casmom.files.check_writable] for a file option, its message as a ``CliError``."""
    if path is None:
        return None
    if Path(path).suffix.lower() not in suffixes:
        raise CliError(f"{option} {path}: use a {' or '.join(suffixes)} file name")
    try:
        p = check_writable(path, what=option)
    except ValueError as exc:
        raise CliError(str(exc)) from None
    try:  # permissions can say yes where the file system says no (root, read-only mounts, /proc)
        with tempfile.TemporaryFile(dir=p.parent if str(p.parent) else "."):
            pass
    except OSError as exc:
        raise CliError(f"{option} {path}: cannot create a file in {str(p.parent)!r} ({exc.strerror or exc})") from None
    return p


# -- output ----------------------------------------------------------------------------------
def closure_label(desc: dict) -> str:
    """'cumulant:6', 'gaussian (fifth)', 'linearized': the closure as a user would name it."""
    rule = desc.get("rule")
    if desc.get("spec"):
        return str(desc["spec"])
    if isinstance(rule, dict) and rule.get("rule"):
        return f"{desc.get('name')} ({rule['rule']} rule for non-polynomial integrands)"
    return str(desc.get("name"))


def print_summary(sol, out=None) -> None:
    out = sys.stdout if out is None else out  # looked up per call (a redirected stdout is honoured)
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
    print(error_line(sol), file=out)


def error_line(sol) -> str:
    """One line: the certified estimate of the worst relative variance error (``sol.error``),
    which leg decided it, what each leg said, or why there is none."""
    err = sol.error
    info = sol.meta.get("error_estimate", {}) if isinstance(sol.meta, dict) else {}
    if err is None:
        note = info.get("warning") or info.get("note")
        return f"estimated closure error: not estimated{' (' + note + ')' if note else ''}"
    if err.estimator == "exact":
        return "estimated closure error: 0 (every moment is propagated exactly)"
    s = err.sampled
    if s and s.get("role") == "answer":  # closure='auto' returned a Monte Carlo: its error is sampling error
        return (f"estimated error of the Monte Carlo answer: at most {100 * err.worst_relative_variance:.3g} % of a "
                f"variance ({s.get('z', 2):g} standard errors of {s['paths']} paths, seed {s.get('seed')}; "
                f"sampling error only, not the bias of the step)")
    legs = []
    if err.refinement is not None and info.get("refinement_worst") is not None:
        kind = "heuristic scale" if err.estimator == "heuristic" else "refinement"
        legs.append(f"{kind} against {err.refinement}: {100 * info['refinement_worst']:.3g} %")
    elif err.refinement is not None:
        legs.append(f"against {err.refinement}")
    if s:
        if s.get("method") == "fsp":
            legs.append(f"exact master-equation reference (FSP): {100 * s['worst_relative_variance']:.3g} %")
        else:
            legs.append(f"{s['paths']}-path sampled check: at least {100 * s['worst_relative_variance']:.3g} %, "
                        f"detects errors above {100 * s['detectable']:.3g} %")
    elif (info.get("sampled") or {}).get("note"):
        legs.append(info["sampled"]["note"])
    return (f"estimated closure error: worst relative variance error {100 * err.worst_relative_variance:.3g} % "
            f"(decided by the {leg_label(err.decided_by, s)}; {'; '.join(legs)})")


def case_inputs(args):
    """Model, parameters, initial state and time grid from the options shared by run/mc/validate,
    after every check that needs no computation: output paths (``--out``, ``--plot``), the
    closure's name and size, the grid's memory and the Monte Carlo work."""
    who = f"casmom {args.command}"
    out_file(getattr(args, "out", None), "--out", OUT_SUFFIXES)
    out_file(getattr(args, "plot", None), "--plot", PLOT_SUFFIXES)
    case = get_case(args.model)
    sde = case.factory()
    params = parse_sets(args.set, sde)
    mean0 = case.mean0 if args.mean0 is None else floats(args.mean0, "--mean0")
    if np.size(mean0) != sde.n:
        raise CliError(f"--mean0: expected {sde.n} values (one per state {list(sde.state_names)}), "
                       f"got {np.size(mean0)}")
    cov0 = cov0_option(args.cov0, case.cov0, sde.n)
    t_final = case.t_final if args.t_final is None else args.t_final
    dt_out = case.dt_out if args.dt_out is None else args.dt_out
    t = time_grid(t_final, dt_out, sde, who=who)
    if getattr(args, "closure", "absent") != "absent":
        check_closure_size(sde, args.closure or case.closure)
    if getattr(args, "samples", None) is not None:
        if args.command == "validate":
            validation_samples(args.samples, "--samples")
        pick_scheme(sde, args.scheme)  # a scheme that does not fit the model fails here, not after the moment ODE
        check_mc_work(args.samples, t_final, args.dt if args.dt is not None else case.mc_dt)
    return case, sde, params, mean0, cov0, t


def write_result(result, out: str | None) -> None:
    """``result.to_npz`` or ``.to_json`` (both atomic: see [`files`][casmom.files])."""
    if out:
        path = Path(out)
        if path.suffix == ".npz":
            result.to_npz(path)
        else:
            result.to_json(path)
        print(f"wrote {path}")


def save_figure(fig, path: str | os.PathLike, dpi: int = 120) -> Path:
    """``fig.savefig`` to a temporary name beside ``path``, renamed into place (atomic)."""
    path = Path(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format=path.suffix.lstrip(".").lower() or "png", dpi=dpi)
    return path


def progress_wanted(args) -> bool | str:
    """The ``progress=`` of the work a subcommand starts ([`progress`][casmom.progress]): ``--progress``
    a bar on stderr (``True``), ``--quiet`` none (``False``), neither ``'auto'`` (a bar only
    when stderr is a terminal)."""
    if args.progress:
        return True
    if args.quiet:
        return False
    return "auto"


__all__ += ["add_progress_options", "add_scheduler_option"]


def add_progress_options(q) -> None:
    """``--progress`` / ``--quiet`` (mutually exclusive) of the subcommands that run long work."""
    bar = q.add_mutually_exclusive_group()
    bar.add_argument("--progress", action="store_true", help="a progress bar on stderr, even when it is not a terminal")
    bar.add_argument("--quiet", action="store_true",
                     help="no progress bar (default: a bar on stderr when it is a terminal)")


def add_scheduler_option(q) -> None:
    """``--scheduler ADDRESS``: run the Monte Carlo's chunks on a Dask cluster."""
    q.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="run the Monte Carlo on the Dask cluster of this scheduler, e.g. tcp://HOST:8786 "
                        "(the same numbers as a local run; needs casmom[dask])")


def format_dt(asked: float | None, used) -> str:
    """The Monte Carlo step for a summary line: as asked when that is the step used (``0.05``,
    not the ``0.050000000000000044`` of interval / steps), else the step used, 6 digits."""
    if isinstance(used, (list, tuple)) and used and all(isinstance(v, (int, float)) for v in used):
        lo, hi = min(used), max(used)  # a step per output interval (non-uniform grid)
        if asked is not None and all(math.isclose(asked, v, rel_tol=1e-9) for v in used):
            return f"{asked:g}"
        return f"{lo:.6g}" if math.isclose(lo, hi, rel_tol=1e-9) else f"{lo:.6g} .. {hi:.6g} (per output interval)"
    if not isinstance(used, (int, float)):
        return str(used)
    if asked is not None and math.isclose(asked, used, rel_tol=1e-9):
        return f"{asked:g}"
    return f"{used:.6g}" + ("" if asked is None else f" (asked {asked:g}; a whole number of steps per output)")


def add_case_options(q, closure=True, out=True) -> None:
    """The options every model run takes: model, closure, parameters, initial state, time grid, output."""
    q.add_argument("model", help="model name (see `casmom models`)")
    if closure:
        q.add_argument("--closure", default=None, type=closure_spec, help=closure_help())
    q.add_argument("--set", action="append", metavar="NAME=v1,v2,...", help="set a parameter, e.g. J=10,12,14 (repeatable; names, units and defaults: `casmom models`)")
    q.add_argument("--mean0", default=None,
                   help="initial mean, comma-separated, in the state's units (default: the model's)")
    q.add_argument("--cov0", default=None,
                   help="initial covariance: v (times I), n variances or n*n row-major values "
                        "(default: the model's)")
    q.add_argument("--t-final", type=positive_float, default=None,
                   help="final time in the model's time unit (default: the model's: rigid-body 100 s, "
                        "two-body 10 TU, ornstein-uhlenbeck 5)")
    q.add_argument("--dt-out", type=positive_float, default=None,
                   help="output spacing, same unit (default: the model's: 0.1 s, 0.05 TU, 0.05)")
    if out:
        q.add_argument("--out", default=None, help="write the result to FILE.json or FILE.npz")


def add_mc_options(q) -> None:
    """The Monte Carlo options of ``mc`` and ``validate``."""
    q.add_argument("--samples", type=count(2, MAX_SAMPLES), default=10_000, help="Monte Carlo paths (2 .. 1e9)")
    q.add_argument("--seed", type=count(0), default=0, help="seed of the random streams (an integer >= 0)")
    q.add_argument("--dt", type=positive_float, default=None,
                   help="time step, model's time unit (default: the model's validated step -- two-body "
                        "0.05/32 TU -- else the output spacing, refined if stiff)")
    q.add_argument("--scheme", default="auto", choices=["auto", *sorted(SCHEMES)],
                   help="the sampler's scheme (auto: heun for additive noise, else platen)")
    add_progress_options(q)
