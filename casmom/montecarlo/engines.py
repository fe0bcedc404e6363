"""The two ways the sampler advances paths: compiled C (default) or lowered numpy.

Both share the reproducibility design of [`montecarlo`][casmom.montecarlo] (fixed blocks, one
random stream per block seeded from its ``SeedSequence.spawn`` child, per block first the
``n x L`` initial draws, then per step ``n_draws x L`` draws in row-major order) and the
statistics of `casmom.montecarlo.stats`, but not their generator: numpy's PCG64 and
``standard_normal`` (numpy engine), the kernel's own xoshiro256++ lanes and ziggurat
(C engine, `casmom.montecarlo.rng`).  So a seed fixes the numbers for a given backend, scheme, step and
block size, and the two backends agree statistically, not bitwise.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from . import stats as st
from .ckernel import CKernel, CompilerUnavailable, compiler
from .lower import UnsupportedOperation, lower
from .rng import xoshiro_words
from .schemes import n_draws, step_expression

__all__ = ["NumpyEngine", "CEngine", "make_engine", "factor"]


def factor(S: np.ndarray) -> np.ndarray:
    """A matrix ``C`` with ``C C^T = S`` (S symmetric PSD): the square roots of a
    diagonal, else Cholesky, else the eigen-factor (singular ``S``)."""
    S = np.asarray(S, dtype=float)
    if np.count_nonzero(S - np.diag(np.diag(S))) == 0:
        return np.diag(np.sqrt(np.maximum(np.diag(S), 0.0)))
    try:
        return np.linalg.cholesky(S)
    except np.linalg.LinAlgError:
        lam, V = np.linalg.eigh(S)
        return V * np.sqrt(np.maximum(lam, 0.0))


def block_sequence(root: np.random.SeedSequence, b: int) -> np.random.SeedSequence:
    """Child ``b`` of ``root.spawn(...)``, built directly (what ``spawn`` does)."""
    return np.random.SeedSequence(root.entropy, spawn_key=tuple(root.spawn_key) + (b,), pool_size=root.pool_size)


@dataclass
class Sim:
    """The state of one chunk: paths ``X (n, nb, L)`` and the blocks' random streams."""

    X: np.ndarray
    rng: object
    scratch: dict = field(default_factory=dict)


class NumpyEngine:
    """The SX step lowered to numpy ufuncs ([`_lower`][casmom._lower]); normals from
    ``numpy.random.Generator(PCG64).standard_normal``.  Handles a time-dependent ``Q``
    (factored at every step)."""

    name = "numpy"
    fused = False  # steps, checks and statistics are separate calls
    rng = "PCG64 per block (SeedSequence(seed).spawn), numpy standard_normal"

    def __init__(self, sde, scheme: str, values, buffer_bytes: int):
        p_sym, p_val = sde.param_vector, sde.flat_params(values)
        se = step_expression(sde, scheme)
        sub = (lambda e: ca.substitute(e, p_sym, ca.DM(p_val))) if p_sym.numel() else (lambda e: e)
        x_next, Q = sub(se.x_next), sub(sde.noise_cov)
        inputs = [se.t, se.h, se.x, se.xi]
        self._noise_cov = None
        if ca.depends_on(Q, sde.time):
            inputs += [ca.vec(se.L0), ca.vec(se.L1)]
            self._noise_cov = lower("noise_cov", [sde.time], [Q])
        else:
            Lnum = ca.DM(factor(np.array(ca.evalf(Q), dtype=float)))
            Ls = ca.vertcat(ca.vec(se.L0), ca.vec(se.L1))
            x_next = ca.substitute(x_next, Ls, ca.vertcat(ca.vec(Lnum), ca.vec(Lnum)))
        self.step = lower(f"step_{scheme}", inputs, [x_next])
        self._inv = lower("invariants", [sde.state], [sub(ca.vertcat(*sde.invariants.values()))]) if sde.invariants else None
        self.scheme, self.n, self.m = scheme, sde.n, sde.m
        self.draws = n_draws(scheme, sde.m)
        self.work = ca.Function("w", inputs, [x_next]).sz_w()  # live temporaries per path
        self._buffer = buffer_bytes

    def _factors(self, t: float) -> np.ndarray:
        out = np.zeros(self.m * self.m)
        self._noise_cov(out, (t,))
        return factor(out.reshape(self.m, self.m, order="F")).ravel(order="F")

    def start(self, blocks: range, L: int, root, mean0: np.ndarray, C0: np.ndarray, max_steps: int) -> Sim:
        n = self.n
        rngs = [np.random.Generator(np.random.PCG64(block_sequence(root, b))) for b in blocks]
        X = np.empty((n, len(blocks), L))
        for i, rng in enumerate(rngs):
            z = rng.standard_normal((n, L))
            for r in range(n):  # explicit sums, no BLAS: independent of threading
                row = np.full(L, mean0[r])
                for c in range(n):
                    if C0[r, c] != 0.0:
                        row += C0[r, c] * z[c]
                X[r, i] = row
        group = max(1, self._buffer // (8 * self.draws * len(blocks) * L))
        Z = np.empty((len(blocks), min(group, max_steps), self.draws, L))
        return Sim(X, rngs, {"Xn": np.empty_like(X), "Z": Z})

    def advance(self, sim: Sim, t0: float, h: float, nsteps: int) -> None:
        X, Xn, Z = sim.X, sim.scratch["Xn"], sim.scratch["Z"]
        s = 0
        while s < nsteps:  # steps drawn in groups: the same stream as one draw per step
            g = min(Z.shape[1], nsteps - s)
            for i, rng in enumerate(sim.rng):
                rng.standard_normal(out=Z[i, :g])
            for j in range(g):
                tk = t0 + (s + j) * h
                xi = Z[:, j].transpose(1, 0, 2)
                if self._noise_cov is None:
                    self.step(Xn, (tk,), (h,), X, xi)
                else:
                    self.step(Xn, (tk,), (h,), X, xi, self._factors(tk), self._factors(tk + h))
                X, Xn = Xn, X
            s += g
        sim.X, sim.scratch["Xn"] = X, Xn

    def invariants(self, V: np.ndarray, X: np.ndarray) -> None:
        if self._inv is not None:
            self._inv(V[self.n :], X)

    @staticmethod
    def block_moments_into(V, valid, pairs, count, mean, M) -> None:
        count[...], mean[...], M[...] = st.block_moments(V, valid, pairs)


class CEngine:
    """The SX step compiled to C with its own normals ([`_mc_ckernel`][casmom._mc_ckernel])."""

    name = "c"
    fused = True  # steps, checks, invariants and block moments in one kernel call
    rng = ("xoshiro256++ x 8 lanes per block (SeedSequence(seed).spawn), 256-strip ziggurat "
           "in the C kernel")

    def __init__(self, sde, scheme: str, values):
        se = step_expression(sde, scheme)
        p_sym, p_val = sde.param_vector, sde.flat_params(values)
        Q = ca.substitute(sde.noise_cov, p_sym, ca.DM(p_val)) if p_sym.numel() else sde.noise_cov
        self.kernel = CKernel.build(sde, se, values, factor(np.array(ca.evalf(Q), dtype=float)))
        self.scheme, self.n, self.m = scheme, sde.n, sde.m
        self.draws = n_draws(scheme, sde.m)
        self.work = 0

    def start(self, blocks: range, L: int, root, mean0: np.ndarray, C0: np.ndarray, max_steps: int) -> Sim:
        states = np.concatenate([xoshiro_words(block_sequence(root, b)) for b in blocks])
        X = np.empty((self.n, len(blocks), L))
        self.kernel.init(X, states, mean0, C0)
        return Sim(X, states)

    def advance(self, sim: Sim, t0: float, h: float, nsteps: int) -> None:
        self.kernel.advance(sim.X, sim.rng, nsteps, t0, h)

    def invariants(self, V: np.ndarray, X: np.ndarray) -> None:
        self.kernel.invariants(V, X)

    def block_moments_into(self, V, valid, pairs, count, mean, M) -> None:
        self.kernel.block_moments_into(V, valid, pairs, count, mean, M)

    def run_grid(self, sim: Sim, alive, pairs, t, steps, count, mean, M) -> np.ndarray:
        """Every output time in one kernel call ([`run_grid`][casmom.montecarlo.ckernel.CKernel.run_grid]):
        the numbers of `recorder` at each time in turn; returns the newly non-finite
        paths per output time."""
        return self.kernel.run_grid(sim.X, sim.rng, alive, pairs, t, steps, count, mean, M)

    def recorder(self, sim: Sim, alive, pairs, count, mean, M):
        """``run(k, t0, h, nsteps) -> retired``: advance ``nsteps`` (0: none) and reduce every
        block at output time ``k`` in one kernel call, the same numbers as `advance`,
        the finiteness check, `invariants` and `block_moments_into` in turn
        ([`recorder`][casmom._mc_ckernel.CKernel.recorder])."""
        run = self.kernel.recorder(sim.X, sim.rng, alive, pairs, count, mean, M)
        return lambda k, t0, h, nsteps: run(k, nsteps, t0, h)


def make_engine(sde, scheme: str, values, backend: str, buffer_bytes: int):
    """``backend`` 'c' (compiled; needs a C compiler and a time-independent ``Q``),
    'numpy', or 'auto' (C when possible)."""

    if backend not in ("auto", "c", "numpy"):
        raise ValueError(f"backend must be 'auto', 'c' or 'numpy', got {backend!r}")
    time_q = ca.depends_on(sde.noise_cov, sde.time)
    if backend == "c" and time_q:
        raise ValueError(
            f"backend='c' needs a noise covariance Q that does not depend on time; Q of {sde.name!r} "
            f"does: use backend='numpy' or 'auto'"
        )
    if backend == "numpy" or (backend == "auto" and (time_q or compiler() is None)):
        return NumpyEngine(sde, scheme, values, buffer_bytes)
    try:
        return CEngine(sde, scheme, values)
    except (CompilerUnavailable, UnsupportedOperation):
        if backend == "c":
            raise
        return NumpyEngine(sde, scheme, values, buffer_bytes)
