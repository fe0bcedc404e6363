"""How much of a mixture's error at the report times is its decisions, and how much the solver's
tolerance: one case of ``mixture_accuracy.py`` with ``Mixture()`` at ``Cvodes(rtol=...)`` for
rtol 1e-9, 1e-10 (the default) and 1e-11, against one Monte Carlo of ``--samples`` paths at the
case's ``dt`` (seed ``--seed``). ``--casmom-from DIR`` imports casmom from another checkout, so
that two versions are compared against the same reference (the Monte Carlo is the same: the
same seed, paths and step).

    python benchmarks/mixture_tolerance.py rigid-body-q10
    python benchmarks/mixture_tolerance.py rigid-body-q10 --casmom-from /path/to/old --tag old

Writes ``results/mixture_tolerance_<case>[_<tag>].json``: per rtol the worst relative
state-variance error at each report time and the number of tests.
"""

from __future__ import annotations

import argparse
import os
import sys
import warnings

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("case")
    ap.add_argument("--samples", type=int, default=400_000)
    ap.add_argument("--seed", type=int, default=2026)
    ap.add_argument("--casmom-from", default=None, help="import casmom from this checkout instead")
    ap.add_argument("--tag", default="")
    a = ap.parse_args(argv)
    if a.casmom_from:
        sys.path.insert(0, os.path.abspath(a.casmom_from))
    sys.path.insert(1 if a.casmom_from else 0, HERE)
    from _common import machine_info, write_result
    from mixture_accuracy import cases

    import casmom

    spec = cases()[a.case]
    sde, t = spec["sde"](), spec["t"]
    kw = dict(mean0=spec["mean0"], cov0=spec["cov0"])
    ks = [int(np.argmin(np.abs(t - tr))) for tr in spec["report"]]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        mc = casmom.monte_carlo(sde, t, **kw, samples=a.samples, seed=a.seed, dt=spec["dt"])
        v = np.array([np.diag(mc.cov[k]) for k in ks])
        rows = []
        for rtol in (1e-9, 1e-10, 1e-11):
            m = casmom.propagate(sde, t, **kw, closure=casmom.Mixture(), error_estimate=False,
                                 solver=casmom.Cvodes(rtol=rtol))
            err = np.max(np.abs(np.array([np.diag(m.cov[k]) for k in ks]) / v - 1), axis=1)
            rows.append(dict(rtol=rtol, worst_relative_variance=err.tolist(), tests=m.meta["mixture"]["tests"]))
            print(f"{a.case} casmom from {os.path.dirname(casmom.__file__)} rtol {rtol:g}: worst variance error at "
                  f"t = {spec['report']}: {np.round(100 * err, 2)} % ({rows[-1]['tests']} tests)", flush=True)
    write_result(f"mixture_tolerance_{a.case}" + (f"_{a.tag}" if a.tag else ""),
                 dict(case=a.case, samples=a.samples, seed=a.seed, report=list(spec["report"]), rows=rows,
                      machine=machine_info()))


if __name__ == "__main__":
    main()
