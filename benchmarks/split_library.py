"""Derive the split library of ``casmom.mixture.splits``: symmetric splits of N(0, 1) that keep
its first four moments, the L2-closest at DeMars, Bishop & Jah's (2013, Table 1) spread.

    python benchmarks/split_library.py

A symmetric split ``sum_j a_j N(m_j, s^2)`` keeps the odd moments by symmetry; the variance
and the fourth moment are two conditions:

    sum_j a_j (m_j^2 + s^2) = 1,   sum_j a_j (m_j^4 + 6 m_j^2 s^2 + 3 s^4) = 3.

Three pieces (weights a, 1 - 2a, a; means -m, 0, m): the variance gives 2 a m^2 = 1 - s^2 and
the fourth moment then ``(1 - s^2)^2 / (2a) = 3 (1 - s^2)^2``, so ``a = 1/6`` whatever the
spread, ``m = sqrt(3 (1 - s^2))`` (s -> 0 is the 3-point Gauss-Hermite rule). Five pieces
leave two free parameters (the inner weight and mean), chosen here to minimise the squared
L2 distance ``||N(0,1) - sum_j a_j N(m_j, s^2)||_2^2`` (closed form: Gaussian products).
Printed: every split's weights, means, squared L2 distance, its moments of order 2..8 and
its tail mass beyond 2, 2.5 and 3 standard deviations relative to N(0, 1)'s, against the
L2-optimal splits under the variance condition alone (the library before issue 22's fourth-
moment change). Written to ``results/split_library.json``.
"""

from __future__ import annotations

import sys
from math import comb, erfc, sqrt

import numpy as np
from scipy.optimize import minimize

sys.path.insert(0, str(__import__("pathlib").Path(__file__).resolve().parent))
from _common import write_result  # noqa: E402

S3, S5 = 0.6715662887, 0.4422555386  # DeMars, Bishop & Jah (2013), Table 1


def _gauss(d, v):
    return np.exp(-d**2 / (2 * v)) / np.sqrt(2 * np.pi * v)


def l2_squared(w, m, s):
    """||N(0,1) - sum_j w_j N(m_j, s^2)||_2^2 in closed form."""
    w, m = np.asarray(w), np.asarray(m)
    v = s * s
    return float(_gauss(0.0, 2.0) - 2 * np.sum(w * _gauss(m, 1 + v))
                 + np.sum(w[:, None] * w[None] * _gauss(m[:, None] - m[None], 2 * v)))


def moment(w, m, s, k):
    """E[X^k] of the split (Gaussian moments of each piece)."""
    def z(p):
        return 0.0 if p % 2 else float(np.prod(np.arange(p - 1, 0, -2))) if p else 1.0
    return float(sum(wj * sum(comb(k, p) * mj ** (k - p) * s**p * z(p) for p in range(k + 1))
                     for wj, mj in zip(w, m, strict=True)))


def tail_ratio(w, m, s, c):
    """P(X > c) of the split over that of N(0, 1)."""
    tail = sum(wj * 0.5 * erfc((c - mj) / (s * sqrt(2))) for wj, mj in zip(w, m, strict=True))
    return tail / (0.5 * erfc(c / sqrt(2)))


def three(a, s):
    m = sqrt((1 - s * s) / (2 * a))
    return [a, 1 - 2 * a, a], [-m, 0.0, m]


def five(a2, m2, s):
    """Five pieces: the outer weight and mean solved from the variance and the fourth moment."""
    X = 1 - s * s - 2 * a2 * m2**2  # 2 a1 m1^2
    Y = 3 * (1 - s * s) ** 2 - 2 * a2 * m2**4  # 2 a1 m1^4
    m1, a1 = sqrt(Y / X), X**2 / (2 * Y)
    return [a1, a2, 1 - 2 * a1 - 2 * a2, a2, a1], [-m1, -m2, 0.0, m2, m1]


def best_five(s):
    def cost(z):
        a2, m2 = z
        try:
            w, m = five(a2, m2, s)
        except (ValueError, ZeroDivisionError):
            return 1.0
        if min(w) < 0 or not np.all(np.isfinite(m)) or m2 >= -m[0]:
            return 1.0
        return l2_squared(w, m, s)
    starts = [(a, b) for a in np.linspace(0.05, 0.3, 11) for b in np.linspace(0.3, 1.5, 13)]
    best = min((minimize(cost, z, method="Nelder-Mead", options=dict(xatol=1e-13, fatol=1e-18, maxiter=20000))
                for z in starts if cost(z) < 1.0), key=lambda r: r.fun)
    return best.x


def describe(name, w, m, s):
    row = dict(name=name, weights=list(map(float, w)), means=list(map(float, m)), spread=s,
               l2_squared=l2_squared(w, m, s), moments={k: moment(w, m, s, k) for k in (2, 4, 6, 8)},
               tail_ratio={c: float(tail_ratio(w, m, s, c)) for c in (2.0, 2.5, 3.0)})
    print(f"{name:28s} w={np.round(w, 12).tolist()} m={np.round(m, 12).tolist()} s={s}")
    print(f"{'':28s} L2^2={row['l2_squared']:.3e} moments 2/4/6/8 = "
          + " / ".join(f"{row['moments'][k]:.4f}" for k in (2, 4, 6, 8))
          + " (N(0,1): 1 / 3 / 15 / 105); tail ratio beyond 2/2.5/3 sd = "
          + " / ".join(f"{row['tail_ratio'][c]:.3f}" for c in (2.0, 2.5, 3.0)))
    return row


def main():
    rows = [describe("3 pieces, four moments", *three(1 / 6, S3), S3)]
    a2, m2 = best_five(S5)
    rows.append(describe("5 pieces, four moments", *five(a2, m2, S5), S5))
    # before: L2-optimal under the variance condition only (casmom before this change)
    rows.append(describe("3 pieces, L2 (variance only)", *three(0.212961915970, S3), S3))
    w5 = [0.070546582270, 0.248012806175]
    m5i = 0.835992987688
    m5o = sqrt(((1 - S5**2) / 2 - w5[1] * m5i**2) / w5[0])
    rows.append(describe("5 pieces, L2 (variance only)", [w5[0], w5[1], 1 - 2 * sum(w5), w5[1], w5[0]],
                         [-m5o, -m5i, 0.0, m5i, m5o], S5))
    write_result("split_library", dict(rows=rows))


if __name__ == "__main__":
    main()
