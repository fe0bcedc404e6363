"""The ``casmom`` command.

    casmom run MODEL [--closure NAME] [--set NAME=v1,v2,...]... [--mean0 v1,...]
                     [--cov0 v|v1,...] [--t-final T] [--dt-out DT] [--out FILE.json|.npz] [--plot FILE.png]
    casmom mc MODEL --samples N --seed S [--dt DT] [--scheme NAME] [--out FILE]
    casmom validate MODEL [--closure NAME] --samples N
    casmom sweep MODEL --grid NAME=start:stop:num ... --out FILE
    casmom study rigid-body|two-body [--samples N] [--seed S] [--out DIR]
    casmom paper [--out DIR]
    casmom export MODEL [--closure NAME] --out DIR [--overwrite]
    casmom models

One module per subcommand group (``run``, ``sweep``, ``study``, ``export``) registers its
parsers; ``common`` holds what they share. Errors are one line on stderr naming the problem
and the fix, with exit status 2, and every check that needs no computation (numbers, sizes,
output paths, options the subcommand would ignore) is made before any work.
"""

from __future__ import annotations

import argparse
import sys
import warnings

from ..versions import __version__
from .common import ArgumentParser, CliError
from .export import add_export_parsers
from .run import add_run_parsers
from .study import add_study_parsers
from .sweep import add_sweep_parser

__all__ = ["main", "build_parser"]


def build_parser() -> argparse.ArgumentParser:
    p = ArgumentParser(prog="casmom", description="Moment equations of SDEs written in CasADi.")
    p.add_argument("--version", action="version", version=f"casmom {__version__}")
    sub = p.add_subparsers(dest="command", required=True)
    add_run_parsers(sub)
    add_study_parsers(sub)
    add_sweep_parser(sub)
    add_export_parsers(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # a usage error (one line, already printed), --help or --version
        return exc.code if isinstance(exc.code, int) else 2

    def one_line(message, category, *_args, **_kwargs):
        print(f"casmom {args.command}: {category.__name__}: {message}", file=sys.stderr)

    with warnings.catch_warnings():
        warnings.showwarning = one_line  # restored on exit; library callers keep their own
        try:
            return int(args.func(args) or 0)
        except (CliError, ValueError, TypeError, RuntimeError, ImportError, MemoryError, OSError) as exc:
            text = " ".join(str(exc).split()) or type(exc).__name__  # one line, whatever the message holds
            print(f"casmom {args.command}: error: {text}", file=sys.stderr)
            return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
