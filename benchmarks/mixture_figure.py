"""The two-body mixture's marginal density on (rx, ry) over a Monte Carlo scatter at t = 5 and 10.

    python benchmarks/mixture_figure.py   # writes docs/figures/two_body_mixture.png

The mixture is ``casmom.Mixture()`` (its defaults) and the solver that of ``mixture_accuracy.py``.
"""

from __future__ import annotations

import sys
import warnings
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from mixture_accuracy import SOLVER, cases  # noqa: E402

import casmom  # noqa: E402
from casmom.plot import plot_mixture_density  # noqa: E402

OUT = Path(__file__).resolve().parents[1] / "docs" / "figures" / "two_body_mixture.png"


def main():
    spec = cases()["two-body"]
    sde = spec["sde"]()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        sol = casmom.propagate(sde, spec["t"], mean0=spec["mean0"], cov0=spec["cov0"], closure=casmom.Mixture(),
                               solver=SOLVER)
        mc = casmom.monte_carlo(sde, [0.0, 5.0, 10.0], mean0=spec["mean0"], cov0=spec["cov0"], samples=20_000,
                                seed=7, dt=spec["dt"], keep_paths=True)
    fig, axes = plt.subplots(1, 2, figsize=(10, 4.2))
    for ax, tk in zip(axes, (5.0, 10.0), strict=True):
        plot_mixture_density(sol, 0, 1, tk, ax=ax, mc=mc, max_points=6000)
    fig.suptitle("two-body default case: Gaussian-mixture density (contours) over 6000 Monte Carlo states", fontsize=10)
    fig.tight_layout()
    OUT.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(OUT, dpi=110)
    print(f"wrote {OUT}")


if __name__ == "__main__":
    main()
