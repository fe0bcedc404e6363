"""The mixture's error estimate: its refinement (twice the budget) solved alongside, against the truth.

For each case of ``mixture_accuracy.py`` named on the command line, ``casmom.propagate`` with
``closure=casmom.Mixture()`` and the default ``error_estimate=True``: the estimate
``Solution.error.worst_relative_variance`` (the largest relative difference of a variance
between the mixture and ``Mixture(max_components=512)``) against the largest relative error
of a state variance against a 10^5-path Monte Carlo, over the reported times, with the time
the two solves took (the refinement runs in CasADi's virtual machine: ``casmom.estimate``).

    python benchmarks/mixture_refinement.py vanderpol rigid-body-q10
"""

from __future__ import annotations

import argparse
import sys
import time
import warnings
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import machine_info, write_result  # noqa: E402
from mixture_accuracy import SOLVER, cases, load  # noqa: E402

import casmom  # noqa: E402


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("cases", nargs="*", default=["vanderpol", "rigid-body-q10"])
    ap.add_argument("--samples", type=int, default=100_000)
    a = ap.parse_args(argv)
    specs = cases()
    out = []
    for name in a.cases:
        spec = specs[name]
        sde, t = spec["sde"](), spec["t"]
        kw = dict(mean0=spec["mean0"], cov0=spec["cov0"])
        load0 = load()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            t0 = time.perf_counter()
            sol = casmom.propagate(sde, t, **kw, closure=casmom.Mixture(), solver=SOLVER)
            seconds = time.perf_counter() - t0
            mc = casmom.monte_carlo(sde, t, **kw, samples=a.samples, seed=2026, dt=spec["dt"])
        k = [int(np.argmin(np.abs(t - x))) for x in spec["report"]]
        true = np.abs(np.diagonal(sol.cov[k], axis1=1, axis2=2) / np.diagonal(mc.cov[k], axis1=1, axis2=2) - 1)
        est = sol.error.cov[k].diagonal(axis1=1, axis2=2) / np.diagonal(sol.cov[k], axis1=1, axis2=2)
        row = dict(case=name, refinement=sol.error.refinement, estimated_worst=sol.error.worst_relative_variance,
                   where=sol.meta["error_estimate"].get("where"), true_worst=float(true.max()),
                   estimated_at_report=est.max(axis=1).tolist(), true_at_report=true.max(axis=1).tolist(),
                   seconds_with_refinement=seconds, load=[load0, load()])
        out.append(row)
        print(f"{name}: estimate |{row['refinement']} - mixture| worst {100 * row['estimated_worst']:.2f} % "
              f"({row['where']}); against the Monte Carlo {100 * row['true_worst']:.2f} % at the reported times; "
              f"per reported time estimate / true: "
              + ", ".join(f"{100 * e:.2f} / {100 * x:.2f} %" for e, x in zip(row["estimated_at_report"],
                                                                             row["true_at_report"], strict=True))
              + f"; {seconds:.1f} s for both solves")
    write_result("mixture_refinement", {"results": out, "machine": machine_info()})


if __name__ == "__main__":
    main()
