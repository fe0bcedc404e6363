"""``casmom sweep``: a parameter sweep of a built-in model from the command line.

    casmom sweep MODEL --grid NAME=start:stop:num ... [--zip NAME=v1,v2,... ...]
                 [--outputs K.mean K.var ...] [--sensitivities NAME,...]
                 [--backend local|dask] [--scheduler ADDRESS] [--closure NAME]
                 [--t-final T] [--dt-out DT] [--set NAME=v1,...] --out FILE.nc|FILE.npz

Chunks are checkpointed in ``FILE.parts/`` as they finish; running the same command
again after an interruption loads them and computes only the rest.  A different sweep
with the same ``FILE`` is an error naming what differs.
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np

from ..models import get_case
from ..sweep import LocalBackend, sweep
from ..sweep.spec import target
from .common import (
    CliError,
    HelpFormatter,
    build_system,
    closure_help,
    closure_spec,
    count,
    cov0_option,
    floats,
    out_file,
    parse_sets,
    positive_float,
    time_grid,
)

__all__ = ["add_sweep_parser", "parse_grid_item", "MAX_AXIS_VALUES"]

#: Most values one ``--grid`` range may give (``num`` of ``start:stop:num``); the sweep's own
#: memory guard then checks the product of the axes.
MAX_AXIS_VALUES = 10**7


def parse_grid_item(item: str, option: str = "--grid") -> tuple[str, np.ndarray]:
    """``'NAME=start:stop:num'`` -> ``(NAME, linspace(start, stop, num))``;
    ``'NAME=v1,v2,...'`` -> the listed values."""
    name, eq, text = item.partition("=")
    name = name.strip()
    if not eq or not name or not text.strip():
        raise ValueError(
            f"{option} {item!r}: expected NAME=start:stop:num or NAME=v1,v2,... (e.g. {option} J[1]=10:14:5)"
        )
    if ":" in text:
        parts = text.split(":")
        if len(parts) != 3:
            raise ValueError(f"{option} {item!r}: a range is start:stop:num, got {len(parts)} fields")
        try:
            start, stop = float(parts[0]), float(parts[1])
            num = int(parts[2])
        except ValueError:
            raise ValueError(f"{option} {item!r}: start and stop must be numbers and num an integer") from None
        if not (np.isfinite(start) and np.isfinite(stop)):
            raise ValueError(f"{option} {item!r}: start and stop must be finite numbers")
        if num < 1:
            raise ValueError(f"{option} {item!r}: num must be >= 1 (the number of values), got {num}")
        if num > MAX_AXIS_VALUES:
            raise ValueError(f"{option} {item!r}: num must be <= {MAX_AXIS_VALUES:.0e} values per axis, got {num}")
        return name, np.linspace(start, stop, num)
    return name, floats(text, f"{option} {name}")


def add_sweep_parser(subparsers) -> argparse.ArgumentParser:
    """Register the ``sweep`` sub-command on ``subparsers`` (from ``add_subparsers``)."""
    s = subparsers.add_parser(
        "sweep",
        help="sweep parameters / initial moments of a built-in model (checkpointed, resumable)",
        formatter_class=HelpFormatter,
    )
    s.add_argument("model", help="model name (see `casmom models`)")
    s.add_argument(
        "--grid",
        action="append",
        default=[],
        metavar="NAME=start:stop:num",
        help="a product axis, e.g. J[1]=10:14:5 or Q[0]=0.001,0.005 (repeatable)",
    )
    s.add_argument(
        "--zip",
        action="append",
        default=[],
        metavar="NAME=v1,v2,...",
        help="lists of equal length swept together (repeatable)",
    )
    s.add_argument(
        "--outputs",
        nargs="+",
        default=None,
        metavar="OUT",
        help="outputs such as K.mean K.var mean cov, optionally @T (final), @t (series) or @TIME "
        "(default: mean, cov and every invariant's mean and variance at the final time)",
    )
    s.add_argument(
        "--sensitivities",
        default=None,
        metavar="NAME,...",
        help="also d(output)/d(NAME) from CVODES sensitivities, e.g. J[1],Q[0]",
    )
    s.add_argument("--backend", choices=["local", "dask"], default="local", help="where chunks run")
    s.add_argument("--scheduler", default=None, metavar="ADDRESS", help="Dask scheduler, e.g. tcp://HOST:8786")
    s.add_argument("--threads", type=count(1, 4096), default=None, help="local threads (default: all cores)")
    s.add_argument("--closure", default=None, type=closure_spec, help=closure_help())
    s.add_argument("--set", action="append", metavar="NAME=v1,v2,...", help="fix a parameter (repeatable)")
    s.add_argument("--mean0", default=None, help="initial mean, comma-separated (default: the model's)")
    s.add_argument("--cov0", default=None, help="initial covariance: v (times I), n variances or n*n values")
    s.add_argument("--t-final", type=positive_float, default=None, help="final time (default: the model's)")
    s.add_argument(
        "--dt-out",
        type=positive_float,
        default=None,
        help="output spacing, for series outputs (@t, @TIME); default: the model's",
    )
    s.add_argument("--chunk-size", type=count(1), default=None, help="points per chunk (and per checkpoint file)")
    s.add_argument("--quiet", action="store_true", help="no progress bar (default: a bar when stderr is a terminal)")
    s.add_argument("--out", required=True, metavar="FILE", help="result file, .nc (NetCDF) or .npz")
    s.set_defaults(func=_cmd_sweep)
    return s


def _cmd_sweep(args) -> int:
    out_file(args.out, "--out", (".nc", ".npz"))
    case = get_case(args.model)
    sde = case.factory()
    grid = dict(parse_grid_item(item, "--grid") for item in args.grid)
    if len(grid) != len(args.grid):
        raise ValueError("--grid: a name is given twice; give each swept name once")
    zipped = dict(parse_grid_item(item, "--zip") for item in args.zip)
    if len(zipped) != len(args.zip):
        raise ValueError("--zip: a name is given twice; give each zipped name once")
    if not grid and not zipped:
        raise ValueError("nothing to sweep: give at least one --grid NAME=start:stop:num (or --zip NAME=v1,v2,...)")
    for option, names in (("--grid", grid), ("--zip", zipped)):
        for name in names:
            _scalar_axis(name, sde, option)
    params = parse_sets(args.set, sde)
    mean0 = case.mean0 if args.mean0 is None else floats(args.mean0, "--mean0")
    cov0 = cov0_option(args.cov0, case.cov0, sde.n)
    t_final = case.t_final if args.t_final is None else args.t_final
    dt_out = case.dt_out if args.dt_out is None else args.dt_out
    series = any("@" in o and o.split("@", 1)[1].strip() not in ("", "T") for o in (args.outputs or []))
    if series or args.dt_out is not None:
        t = time_grid(t_final, dt_out, sde, who="casmom sweep")
    else:
        t = np.array([0.0, t_final])
    sens = False if args.sensitivities is None else [v.strip() for v in _split_names(args.sensitivities)]
    if args.backend == "local":
        if args.scheduler is not None:
            raise ValueError("--scheduler needs --backend dask")
        backend = LocalBackend(threads=args.threads) if args.threads else "local"
    else:
        if args.threads is not None:
            raise CliError("--threads sets the local backend's threads; with --backend dask the workers are the "
                           "scheduler's (size them there), so drop --threads")
        backend = "dask"
    system = build_system(sde, args.closure or case.closure)
    tic = time.perf_counter()
    try:
        res = sweep(
            system,
            grid=grid,
            zip=zipped or None,
            outputs=args.outputs,
            t=t,
            mean0=mean0,
            cov0=cov0,
            params=params,
            sensitivities=sens,
            backend=backend,
            scheduler=args.scheduler,
            chunk_size=args.chunk_size,
            store=args.out,
            progress=False if args.quiet else "auto",
        )
    except ImportError as exc:  # an optional dependency: a user error with its fix, not a traceback
        raise ValueError(str(exc)) from exc
    except KeyboardInterrupt:
        print(
            f"interrupted; the finished chunks are in {args.out}.parts/: run the same command to resume",
            file=sys.stderr,
        )
        return 130
    elapsed = time.perf_counter() - tic
    counts = {s: int((res.status == s).sum()) for s in np.unique(res.status)}
    npts = int(np.prod(res.shape))
    axes = " x ".join(f"{d} ({n})" for d, n in zip(res.dims, res.shape, strict=True))
    print(
        f"sweep {args.model}: {npts} points over {axes}; "
        f"status {counts}; {res.meta['chunks_computed']} chunk(s) computed, {res.meta['chunks_loaded']} loaded "
        f"from the checkpoint; {elapsed:.2f} s"
    )
    for index, status, message in res.failures()[:5]:
        print(f"  point {index} {res.point(index)}: {status}: {message}", file=sys.stderr)
    print(f"wrote {args.out}")
    return 0 if counts.get("success", 0) == npts else 1


def _scalar_axis(name: str, sde, option: str) -> None:
    """A product axis of ``start:stop:num`` values must be one number per point: a whole
    vector parameter (``J=10:14:3``) would be read as the single point ``J = (10, 12, 14)``."""
    try:
        shape = target(name, sde)["shape"]
    except ValueError:
        return  # the sweep names the unknown name with the valid ones
    if shape:
        example = f"{name}[1]" if len(shape) == 1 else f"{name}[0,1]"
        values = "start:stop:num" if option == "--grid" else "v1,v2,..."
        raise CliError(
            f"{option} {name}=...: {name!r} has shape {shape}, so its values would make one point, not an axis; "
            f"name a component, e.g. {option} {example}={values} (one axis per component)"
        )


def _split_names(text: str) -> list[str]:
    """Split ``'J[1],cov0[0,1]'`` at the commas outside brackets."""
    out, depth, cur = [], 0, ""
    for ch in text:
        depth += (ch == "[") - (ch == "]")
        if ch == "," and depth == 0:
            out.append(cur)
            cur = ""
        else:
            cur += ch
    if cur.strip():
        out.append(cur)
    return [o for o in out if o.strip()]
