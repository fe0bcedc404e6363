"""``casmom export`` (the moment ODE as C) and ``casmom models`` (the built-in models)."""

from __future__ import annotations

import numpy as np

from ..codegen import export_model
from ..models import MODELS
from .common import HelpFormatter, closure_help, closure_spec, count

__all__ = ["add_export_parsers"]


def add_export_parsers(sub) -> None:
    """Register ``export`` and ``models`` on ``sub``."""
    e = sub.add_parser("export", help="write the moment ODE as C99 sources, a header, main.c and a Makefile",
                       formatter_class=HelpFormatter)
    e.add_argument("model", help="model name (see `casmom models`)")
    e.add_argument("--closure", default=None, type=closure_spec, help=closure_help())
    e.add_argument("--out", required=True, help="output folder")
    e.add_argument("--prefix", default=None, help="C name prefix (default: from the model name)")
    e.add_argument("--steps-per-output", type=count(1, 10**6), default=4,
                   help="RK4 steps per output interval in the C propagator")
    e.add_argument("--overwrite", action="store_true", help="replace an existing non-empty output folder")
    e.set_defaults(func=_cmd_export)

    m = sub.add_parser("models", help="list the built-in models")
    m.set_defaults(func=_cmd_models)


def _cmd_export(args) -> int:
    res = export_model(args.model, args.out, closure=args.closure, overwrite=args.overwrite,
                       prefix=args.prefix, steps_per_output=args.steps_per_output)
    for f in res.files:
        print(f"wrote {f}")
    print(f"build and run: {res.build_command}")
    return 0


def _cmd_models(args) -> int:
    for name, case in sorted(MODELS.items()):
        print(f"{name:20s} {case.description}")
        sde = case.factory()
        for prm in sde.params:
            default = "none" if prm.default is None else ",".join(f"{v:g}" for v in np.ravel(prm.default))
            unit = f" [{prm.unit}]" if prm.unit else ""
            print(f"{'':20s}   --set {prm.name}=...  shape {prm.shape}{unit} (row-major), default {default}")
    return 0
