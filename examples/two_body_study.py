"""The two-body validation study (same as `casmom study two-body`); the docs' figures come from

    python examples/two_body_study.py --samples 100000 --out docs/figures
"""

import argparse

from casmom.studies import two_body_study

if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--samples", type=int, default=100_000, help="Monte Carlo paths")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--t-final", type=float, default=10.0, help="final time [TU]")
    ap.add_argument("--dt", type=float, default=0.0015625, help="Monte Carlo step (0.05 / 32)")
    ap.add_argument("--no-halving", action="store_true", help="skip the second Monte Carlo at 2 dt")
    ap.add_argument("--out", default="docs/figures", help="folder for two_body_study.png / .json")
    a = ap.parse_args()
    two_body_study(samples=a.samples, seed=a.seed, t_final=a.t_final, dt=a.dt, halving=not a.no_halving,
                   out=a.out, echo=True)
