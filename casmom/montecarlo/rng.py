"""The random numbers of the compiled Monte Carlo kernel: xoshiro256++ bits, ziggurat normals.

Bits.  Each block of paths has its own generator, seeded from its SeedSequence child
(``SeedSequence(seed).spawn(...)[b]``, as before): ``seq.generate_state(36, uint64)``
fills `LANES` = 8 independent xoshiro256++ lanes of 4 words each and one
fallback lane (`xoshiro_words`).  xoshiro256++ (Blackman & Vigna 2021, ACM TOMS 47(4)) advances
``s = (s0, s1, s2, s3)`` by::

    out = rotl(s0 + s3, 23) + s0;   t = s1 << 17
    s2 ^= s0; s3 ^= s1; s1 ^= s2; s0 ^= s3; s2 ^= t; s3 = rotl(s3, 45)

A request for ``n`` numbers is served in batches of 8: batch ``c`` takes one output of
every lane, number ``8 c + j`` from lane ``j`` (a batch's surplus past ``n`` is
discarded).  The 8 lanes advance as two 4-wide vectors, so the bits come at SIMD speed
(the 128-bit multiply of PCG64, used before, does not vectorize).

Normals.  The 256-strip ziggurat of Marsaglia & Tsang (2000, J. Stat. Softw. 5(8)) on
64-bit draws: strip ``i`` has right edge ``x_i`` (``x_255 = r = 3.6541528853610088``,
``x_{i-1} = f^{-1}(f(x_i) + v / x_i)``, ``f(x) = exp(-x^2/2)``, every strip of area
``v = r f(r) + int_r^inf f``), the base strip is ``[0, v/f(r))`` with the tail beyond
``r`` sampled by Marsaglia's exponential method.  One draw ``u``: strip ``u & 0xff``,
sign bit ``(u >> 8) & 1``, ``rabs = u >> 9`` (52 bits), ``x = rabs * w[i]``; accepted
at once when ``rabs < k[i]`` (98.5% of draws: this test runs 4-wide in the kernel),
else, in order of the number, by the wedge or tail test, whose further uniforms and
any redraw come from the fallback lane.  Every draw is independent uniform bits, so
each normal is exactly the ziggurat's.  The tables are computed here (not copied from
anywhere) and written into the C source; `reference_bits` and
`reference_normals` are pure-Python twins used by the tests.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

__all__ = [
    "ZigguratTables", "ziggurat_tables", "Xoshiro256pp", "xoshiro_words", "reference_bits",
    "reference_normals", "LANES", "STATE_WORDS",
]

#: Vector lanes per block generator; words of state per block (8 lanes + 1 fallback, 4 each).
LANES = 8
STATE_WORDS = 4 * LANES + 4
_R = 3.6541528853610088
_MASK52 = (1 << 52) - 1
_M64 = (1 << 64) - 1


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


class Xoshiro256pp:
    """One xoshiro256++ generator in plain Python (the published algorithm; for tests)."""

    def __init__(self, s):
        self.s = [int(v) & _M64 for v in s]

    @staticmethod
    def _rotl(x: int, k: int) -> int:
        return ((x << k) | (x >> (64 - k))) & _M64

    def next(self) -> int:
        s0, s1, s2, s3 = self.s
        out = (self._rotl((s0 + s3) & _M64, 23) + s0) & _M64
        t = (s1 << 17) & _M64
        s2 ^= s0
        s3 ^= s1
        s1 ^= s2
        s0 ^= s3
        s2 ^= t
        s3 = self._rotl(s3, 45)
        self.s = [s0, s1, s2, s3]
        return out


def xoshiro_words(seq: np.random.SeedSequence) -> np.ndarray:
    """The block generator's state for ``seq``: `STATE_WORDS` uint64, word-major
    (``words[w * LANES + j]`` is word ``w`` of lane ``j``), then the fallback lane's 4 words.
    A lane whose 4 words are all zero (the one state xoshiro cannot leave; probability
    2^-256) gets word 0 = 1."""
    raw = seq.generate_state(STATE_WORDS, np.uint64)
    lanes = raw[: 4 * LANES].reshape(LANES, 4)  # lane-major from the SeedSequence
    fb = raw[4 * LANES :].copy()
    lanes = lanes.copy()
    lanes[~lanes.any(axis=1), 0] = 1
    if not fb.any():
        fb[0] = 1
    return np.concatenate([lanes.T.ravel(), fb]).astype(np.uint64)


def _lanes(words) -> tuple[list[Xoshiro256pp], Xoshiro256pp]:
    w = [int(v) for v in words]
    lanes = [Xoshiro256pp([w[k * LANES + j] for k in range(4)]) for j in range(LANES)]
    return lanes, Xoshiro256pp(w[4 * LANES :])


def reference_bits(words, count: int) -> np.ndarray:
    """The first ``count`` bits of one request to the block generator ``words``
    (number ``8 c + j`` from lane ``j``), in plain Python."""
    lanes, _ = _lanes(words)
    out = [lanes[q % LANES].next() for q in range(-(-count // LANES) * LANES)]
    return np.array(out[:count], dtype=np.uint64)


def _ziggurat(u: int, next64: Callable[[], int], T: ZigguratTables) -> float:
    """The ziggurat's normal whose first draw is ``u``; further draws from ``next64``."""

    def uniform() -> float:
        return (next64() >> 11) * (1.0 / 9007199254740992.0)

    while True:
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
        u = next64()
    return -x if neg else x


def reference_normals(words, count: int, tables: ZigguratTables | None = None) -> np.ndarray:
    """``count`` standard normals of one request to the block generator ``words``, by the
    same algorithm as the C kernel, in plain Python (for tests)."""
    T = ziggurat_tables() if tables is None else tables
    lanes, fb = _lanes(words)
    first = [lanes[q % LANES].next() for q in range(-(-count // LANES) * LANES)][:count]
    return np.array([_ziggurat(u, fb.next, T) for u in first])
