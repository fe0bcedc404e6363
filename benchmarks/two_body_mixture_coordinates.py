"""Two-body default case: the mixture in the model's coordinates (equinoctial, mean longitude)
against a Monte Carlo of 10^5 paths, with the times of both in the same run.

Runs ``casmom run two-body --closure mixture`` the way the CLI does
(:func:`casmom.cli.run.solve_case`: in the model's coordinates, each component with the
coordinates' recommended rule ``sr3``), the single Gaussian ``gaussian:sr3`` in the
same elements, and ``casmom.monte_carlo`` (the model's validated step ``Case.mc_dt``, seed 1;
what ``casmom mc two-body --samples 100000`` runs).  Printed at t = 5 and 10: the largest
mean error in Monte Carlo standard deviations, every state variance's relative error, the z
of E[h] and Var h, the number of components, and the wall times.

    PYTHONPATH=$PWD python benchmarks/two_body_mixture_coordinates.py [--samples 100000] [--max-components 256]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

import casmom
from casmom.models import MODELS
from casmom.transform import propagate, transform


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--samples", type=int, default=100_000)
    ap.add_argument("--max-components", type=int, default=256)
    a = ap.parse_args()
    case = MODELS["two-body"]
    sde = case.factory()
    t = np.linspace(0.0, case.t_final, int(round(case.t_final / case.dt_out)) + 1)
    s0 = time.perf_counter()
    mix = propagate(transform(sde, case.coordinates()), t, mean0=case.mean0, cov0=case.cov0, closure=casmom.Mixture(
        rule="sr3", max_components=a.max_components), raise_on_failure=False)
    t_mix = time.perf_counter() - s0
    s0 = time.perf_counter()
    tr = transform(sde, case.coordinates())
    t_tr = time.perf_counter() - s0
    s0 = time.perf_counter()
    mix2 = propagate(tr, t, mean0=case.mean0, cov0=case.cov0, closure=casmom.Mixture(
        rule=mix.meta["closure"]["rule"], max_components=a.max_components))
    t_mix2 = time.perf_counter() - s0
    assert np.allclose(mix2.cov, mix.cov, rtol=1e-8, atol=0)
    s0 = time.perf_counter()
    one = propagate(tr, t, mean0=case.mean0, cov0=case.cov0)
    t_one = time.perf_counter() - s0
    s0 = time.perf_counter()
    mc = casmom.monte_carlo(sde, t, mean0=case.mean0, cov0=case.cov0, samples=a.samples, seed=1, dt=case.mc_dt)
    t_mc = time.perf_counter() - s0
    print(f"mixture in {mix.meta['coordinates']['name']} (rule {mix.meta['closure']['rule']}, budget "
          f"{a.max_components}): {mix.meta['mixture']['components']} components at the end (max "
          f"{mix.meta['mixture']['max_components_reached']}, "
          f"largest index {mix.meta['mixture']['largest_index']:.3g}); "
          f"status {mix.status}")
    print(f"wall s: mixture, first call (transform + moment system build + solve + back-map) {t_mix:.2f}; "
          f"transform build alone {t_tr:.2f}; mixture again on that transform (system build + solve + back-map) "
          f"{t_mix2:.2f}; single Gaussian in elements {t_one:.2f}; Monte Carlo {a.samples} paths {t_mc:.2f}; "
          f"MC / mixture first call = {t_mc / t_mix:.1f}x, MC / mixture on a built transform = {t_mc / t_mix2:.1f}x")
    for name, sol in (("mixture", mix), ("gaussian:sr3 in elements", one)):
        for tt in (5.0, 10.0):
            k = int(np.argmin(abs(t - tt)))
            sd = np.sqrt(np.diag(mc.cov[k]))
            dm = (sol.mean[k] - mc.mean[k]) / sd
            dv = np.diag(sol.cov[k]) / np.diag(mc.cov[k]) - 1
            se = np.diag(mc.cov_se[k]) / np.diag(mc.cov[k])
            h, mh = sol.invariants["h"], mc.invariants["h"]
            print(f"{name:>26} t = {tt:g}: max |mean err| {np.abs(dm).max():.4f} sd; var err "
                  + " ".join(f"{nm} {100 * x:+.2f}%" for nm, x in zip(sde.state_names, dv, strict=True))
                  + f" (worst {100 * np.abs(dv).max():.2f}%, MC s.e. <= {100 * se.max():.2f}%); "
                  f"z E[h] {(h.mean[k] - mh.mean[k]) / mh.mean_se[k]:+.2f}, "
                  f"z Var h {(h.var[k] - mh.var[k]) / mh.var_se[k]:+.2f}")


if __name__ == "__main__":
    main()
