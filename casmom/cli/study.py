"""``casmom study`` and ``casmom paper``: the paper's case studies end to end."""

from __future__ import annotations

from ..studies import paper, rigid_body_study, two_body_study
from .common import HelpFormatter

__all__ = ["add_study_parsers"]


def add_study_parsers(sub) -> None:
    """Register ``study`` and ``paper`` on ``sub``."""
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


def _cmd_study(args) -> int:
    if args.model == "rigid-body":
        rigid_body_study(samples=args.samples, seed=args.seed, out=args.out or "results/rigid-body",
                         closure=args.closure, t_final=args.t_final, echo=True)
    else:
        two_body_study(samples=args.samples, seed=args.seed, out=args.out or "results/two-body",
                       t_final=args.t_final or 10.0, echo=True, halving=not args.no_halving)
    return 0


def _cmd_paper(args) -> int:
    paper(out=args.out, rigid_body_samples=args.rigid_body_samples, two_body_samples=args.two_body_samples,
          seed=args.seed, echo=True)
    return 0
