"""``casmom study`` and ``casmom paper``: the paper's case studies end to end."""

from __future__ import annotations

from ..models import get_case
from ..studies import paper, rigid_body_study, two_body_study
from .common import (
    MAX_SAMPLES,
    CliError,
    HelpFormatter,
    add_progress_options,
    check_closure_size,
    check_mc_work,
    check_out_dir,
    closure_help,
    closure_spec,
    count,
    positive_float,
    progress_wanted,
    time_grid,
    validation_samples,
)

__all__ = ["add_study_parsers"]

#: The two-body study's Monte Carlo step (``two_body_study(dt=...)``, the model's validated step).
_TWO_BODY_DT = get_case("two-body").mc_dt


def add_study_parsers(sub) -> None:
    """Register ``study`` and ``paper`` on ``sub``."""
    s = sub.add_parser("study", help="one of the paper's studies: moment ODE vs Monte Carlo, figures, table",
                       formatter_class=HelpFormatter)
    s.add_argument("model", choices=["rigid-body", "two-body"])
    s.add_argument("--samples", type=count(2, MAX_SAMPLES), default=10_000, help="Monte Carlo paths")
    s.add_argument("--seed", type=count(0), default=0, help="Monte Carlo seed (an integer >= 0)")
    s.add_argument("--closure", default=None, type=closure_spec,
                   help="rigid-body only: " + closure_help("gaussian"))
    s.add_argument("--t-final", type=positive_float, default=None,
                   help="final time, a whole number of output steps (default: 100 s / 10 TU)")
    s.add_argument("--no-halving", action="store_true", help="two-body only: skip the second Monte Carlo at 2 dt")
    s.add_argument("--out", default=None, help="output folder (default: results/MODEL)")
    add_progress_options(s)
    s.set_defaults(func=_cmd_study)

    pp = sub.add_parser("paper", help="both of the paper's case studies: figures, tables, summary.md/json",
                        formatter_class=HelpFormatter)
    pp.add_argument("--out", default="results/paper", help="output folder")
    pp.add_argument("--rigid-body-samples", type=count(2, MAX_SAMPLES), default=10_000,
                    help="Monte Carlo paths, rigid body")
    pp.add_argument("--two-body-samples", type=count(2, MAX_SAMPLES), default=20_000,
                    help="Monte Carlo paths, two-body")
    pp.add_argument("--seed", type=count(0), default=0, help="Monte Carlo seed (an integer >= 0)")
    add_progress_options(pp)
    pp.set_defaults(func=_cmd_paper)


def _cmd_study(args) -> int:
    validation_samples(args.samples, "--samples")  # the study compares with Monte Carlo by z-scores
    case = get_case(args.model)
    sde = case.factory()
    t_final = case.t_final if args.t_final is None else args.t_final
    time_grid(t_final, case.dt_out, sde, who="casmom study")  # checked here; the study builds its own
    out = str(check_out_dir(args.out or f"results/{args.model}"))
    if args.model == "rigid-body":
        if args.no_halving:
            raise CliError("--no-halving applies to the two-body study only (the rigid-body study has one Monte Carlo)")
        closure = args.closure or "gaussian"
        check_closure_size(sde, closure)
        check_mc_work(args.samples, t_final, case.mc_dt)
        rigid_body_study(samples=args.samples, seed=args.seed, out=out, closure=closure, t_final=t_final, echo=True,
                         progress=progress_wanted(args))
    else:
        if args.closure is not None:
            raise CliError(
                "--closure applies to the rigid-body study only: the two-body study compares its fixed set "
                "(gaussian, gaussian:sr3, linearized); use `casmom validate two-body --closure ...` for another"
            )
        # the halving run adds as many paths at 2 dt: half the steps again
        check_mc_work(args.samples if args.no_halving else args.samples * 3 // 2, t_final, _TWO_BODY_DT)
        two_body_study(samples=args.samples, seed=args.seed, out=out, t_final=t_final, dt=_TWO_BODY_DT,
                       echo=True, halving=not args.no_halving, progress=progress_wanted(args))
    return 0


def _cmd_paper(args) -> int:
    validation_samples(args.rigid_body_samples, "--rigid-body-samples")
    validation_samples(args.two_body_samples, "--two-body-samples")
    out = str(check_out_dir(args.out))
    tb = get_case("two-body")
    check_mc_work(args.two_body_samples, tb.t_final, _TWO_BODY_DT)
    paper(out=out, rigid_body_samples=args.rigid_body_samples, two_body_samples=args.two_body_samples,
          seed=args.seed, two_body_dt=_TWO_BODY_DT, echo=True, progress=progress_wanted(args))
    return 0
