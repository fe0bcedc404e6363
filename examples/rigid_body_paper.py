"""The paper's rigid-body study end to end (same as `casmom study rigid-body`).

    python examples/rigid_body_paper.py [--samples 10000] [--out results/rigid-body]
"""

import argparse

from casmom.studies import rigid_body_study

if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--samples", type=int, default=10_000, help="Monte Carlo paths")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--t-final", type=float, default=None, help="final time [s] (default 100)")
    ap.add_argument("--out", default="results/rigid-body")
    a = ap.parse_args()
    rigid_body_study(samples=a.samples, seed=a.seed, out=a.out, t_final=a.t_final, echo=True)
