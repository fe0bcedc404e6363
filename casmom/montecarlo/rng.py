"""The random numbers of the compiled Monte Carlo kernel: PCG64 bits, ziggurat normals.

Bits.  Each block of paths has its own PCG64 stream, seeded exactly as numpy seeds it
(``numpy.random.PCG64(SeedSequence(seed).spawn(...)[b])``); the kernel advances the
128-bit LCG ``s <- s * 0x2360ED051FC65DA44385DF649FCCF645 + inc`` and outputs
``rotr64(hi(s) ^ lo(s), s >> 122)``, so its raw stream equals numpy's ``random_raw``
(checked in the tests).

Normals.  The 256-strip ziggurat of Marsaglia & Tsang (2000, J. Stat. Softw. 5(8)) on
64-bit draws: strip ``i`` has right edge ``x_i`` (``x_255 = r = 3.6541528853610088``,
``x_{i-1} = f^{-1}(f(x_i) + v / x_i)``, ``f(x) = exp(-x^2/2)``, every strip of area
``v = r f(r) + int_r^inf f``), the base strip is ``[0, v/f(r))`` with the tail beyond
``r`` sampled by Marsaglia's exponential method.  One draw ``u``: strip ``u & 0xff``,
sign bit ``(u >> 8) & 1``, ``rabs = u >> 9`` (52 bits), ``x = rabs * w[i]``; accepted
at once when ``rabs < k[i]`` (99% of draws), else by the wedge or tail test.  The tables
are computed here (not copied from anywhere) and written into the C source;
:func:`reference_normals` is a pure-Python twin used by the tests.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

__all__ = ["ZigguratTables", "ziggurat_tables", "reference_normals", "pcg64_words", "PCG64_MULTIPLIER"]

PCG64_MULTIPLIER = 0x2360ED051FC65DA44385DF649FCCF645
_R = 3.6541528853610088
_MASK52 = (1 << 52) - 1


@dataclass(frozen=True)
class ZigguratTables:
    k: tuple[int, ...]  # acceptance thresholds on rabs (52-bit)
    w: tuple[float, ...]  # x = rabs * w[i]
    f: tuple[float, ...]  # exp(-x_i^2 / 2), f[0] = 1
    r: float
    v: float


def _f(x: float) -> float:
    return math.exp(-0.5 * x * x)


def ziggurat_tables() -> ZigguratTables:
    """The 256-strip tables: ``x_i`` by the Marsaglia-Tsang recursion from ``r``."""
    r = _R
    v = r * _f(r) + math.sqrt(math.pi / 2) * math.erfc(r / math.sqrt(2))
    x = [0.0] * 256
    x[255] = r
    for i in range(255, 1, -1):
        x[i - 1] = math.sqrt(-2.0 * math.log(v / x[i] + _f(x[i])))
    m1 = 2.0**52
    q = v / _f(r)
    k = [int(r / q * m1), 0] + [int(x[i - 1] / x[i] * m1) for i in range(2, 256)]
    w = [q / m1] + [x[i] / m1 for i in range(1, 256)]
    f = [1.0] + [_f(x[i]) for i in range(1, 256)]
    return ZigguratTables(tuple(k), tuple(w), tuple(f), r, v)


def reference_normals(next64: Callable[[], int], count: int, tables: ZigguratTables | None = None) -> np.ndarray:
    """``count`` standard normals from the raw 64-bit draws ``next64()``, by the same
    algorithm as the C kernel, in plain Python (for tests)."""
    T = ziggurat_tables() if tables is None else tables
    out = np.empty(count)

    def uniform() -> float:
        return (next64() >> 11) * (1.0 / 9007199254740992.0)

    for c in range(count):
        while True:
            u = next64()
            i = u & 0xFF
            neg = (u >> 8) & 1
            rabs = (u >> 9) & _MASK52
            x = rabs * T.w[i]
            if rabs < T.k[i]:
                break
            if i == 0:
                while True:
                    a = -math.log1p(-uniform()) / T.r
                    b = -math.log1p(-uniform())
                    if b + b > a * a:
                        break
                x = T.r + a
                break
            if T.f[i] + uniform() * (T.f[i - 1] - T.f[i]) < math.exp(-0.5 * x * x):
                break
        out[c] = -x if neg else x
    return out


def pcg64_words(seq: np.random.SeedSequence) -> np.ndarray:
    """numpy's PCG64 state for ``seq`` as 4 uint64: state hi, lo, increment hi, lo."""
    st = np.random.PCG64(seq).state["state"]
    s, inc = int(st["state"]), int(st["inc"])
    m = (1 << 64) - 1
    return np.array([s >> 64, s & m, inc >> 64, inc & m], dtype=np.uint64)
