"""Seeded, streaming Monte Carlo of a casmom SDE: sample moments with standard errors.

`monte_carlo` simulates ``samples`` paths of ``dx = f dt + g dB`` from
``X(t[0]) ~ N(mean0, cov0)`` with a scheme of [`_mc_schemes`][casmom._mc_schemes], compiled once
from the CasADi expressions (lowered to numpy by [`_lower`][casmom._lower], or to C by
[`_mc_ckernel`][casmom._mc_ckernel]), and returns per output time the sample mean, covariance,
invariant moments and their standard errors (`MonteCarloResult`).

Reproducibility.  Paths are cut into fixed blocks of ``min(1024, samples)`` paths;
block ``b`` draws all its variates (initial state, then per step ``n_draws x block``
standard normals) from its own stream seeded by ``numpy.random.SeedSequence(seed).spawn(...)[b]``
(numpy backend: PCG64; C backend: 8 xoshiro256++ lanes, `casmom.montecarlo.rng`).
``chunk_size`` only says how many blocks are advanced together, and the
per-block statistics are merged in block order (`casmom.montecarlo.stats`), so the same
seed gives bitwise the same numbers for any ``chunk_size`` or ``workers``, and on a Dask
cluster (``client=``: the chunks are tasks, [`cluster`][casmom.montecarlo.cluster]) the numbers of
the local run.

Standard errors (``N`` paths, ``s^2`` the unbiased variance, ``m_k`` central moments)::

    se(mean_i)   = sqrt(s_ii / N)
    se(s^2)      = sqrt((m_4 - (N-3)/(N-1) s^4) / N)            (diagonal, invariants)
    se(s_ij)     = sqrt(var_hat[(x_i - xbar_i)(x_j - xbar_j)] / N)   (off-diagonal)
"""

from __future__ import annotations

import warnings
from collections.abc import Mapping
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import casadi as ca
import numpy as np

from ..checks import MemoryBudgetError, check_memory, check_time_grid
from ..progress import Progress, progress_mode
from ..sde import SDE
from ..status import Status
from ..versions import versions
from . import cluster
from . import stats as st
from .engines import factor, make_engine
from .result import InvariantStats, MonteCarloResult
from .schemes import SCHEMES, pick_scheme

__all__ = ["monte_carlo", "automatic_steps", "MonteCarloResult", "InvariantStats", "BLOCK_SIZE"]

#: Paths per random stream; fixed so that results never depend on the chunk size.
BLOCK_SIZE = 1024
#: Default number of paths advanced together (a whole number of blocks), at most; smaller
#: chunks when the run has fewer than `_MIN_CHUNKS` of them, so that its progress shows.
DEFAULT_CHUNK = 8 * BLOCK_SIZE
_MIN_CHUNKS = 16
#: Bytes of standard normal draws buffered per chunk (steps are drawn in groups).
_NOISE_BUFFER = 16 * 2**20


def monte_carlo(
    sde: SDE,
    t,
    *,
    mean0,
    cov0,
    samples: int,
    seed,
    params: Mapping[str, object] | None = None,
    dt: float | None = None,
    scheme: str = "auto",
    chunk_size: int | None = None,
    keep_paths: bool = False,
    progress: bool | str = "auto",
    workers: int = 1,
    memory_limit: int | None = None,
    max_path_steps: int | None = None,
    backend: str = "auto",
    client=None,
) -> MonteCarloResult:
    """Sample moments of ``sde`` on the output grid ``t`` from ``samples`` seeded paths.

    Parameters
    ----------
    sde : casmom.SDE
    t : strictly increasing 1-D array of output times; ``X(t[0]) ~ N(mean0, cov0)``
    mean0 : (n,);  cov0 : scalar (times I), (n,) variances or (n, n) covariance
    samples : number of paths (>= 2)
    seed : int >= 0 or ``numpy.random.SeedSequence``; the only source of randomness
    params : parameter values by name (``sde.resolve_params``)
    dt : internal step; each output interval ``t[k+1] - t[k]`` must be an integer
        multiple of it.  Default: the output spacing, subdivided where needed so that,
        with ``lambda`` the eigenvalues of ``df/dx`` at ``(t[0], mean0)``, ``rho = max |lambda|``,
        ``omega = max |Im lambda|``, ``T = t[-1] - t[0]`` and ``p`` the scheme's weak order,

        - ``dt <= 0.05 / rho`` (stiffness: explicit schemes need ``rho dt`` small; a
          ``UserWarning`` says when this rule set the step), and
        - ``dt <= (1e-3 / (omega T))^(1/p) / omega`` (oscillation: the scheme's phase and
          amplitude error over the horizon, of order ``omega T (omega dt)^p``, stays near
          ``1e-3``; an undamped oscillator over 20 periods needs ~45,000 Heun steps).

        An automatic step implying more than 10^6 steps raises ``MemoryBudgetError``
        naming the rule: pass ``dt`` to choose the step yourself.
    scheme : ``'auto'`` (``'heun'`` for additive noise, else ``'platen'``, both weak
        order 2), ``'em'``, ``'heun'`` or ``'platen'``
    chunk_size : paths advanced together (rounded up to whole blocks of 1024);
        bounds the memory; never changes the numbers
    keep_paths : also return ``paths (nt, samples, n)`` (not with ``client``)
    progress : ``'auto'`` (a bar on stderr when it is a terminal and the run takes more than
        half a second), ``True``, ``False``, or a callable ``f(done, total, elapsed_s, eta_s)``
        counting paths ([`Progress`][casmom.progress.Progress])
    workers : threads advancing chunks concurrently; never changes the numbers
    memory_limit : bytes the run may use on this machine (default: half the physical
        memory); a run that would not fit raises ``casmom.checks.MemoryBudgetError`` (a
        ``MemoryError`` and a ``ValueError``) before any work
    max_path_steps : the work budget, ``samples x`` total steps (default ``10^11``, about
        half an hour of one core at ~15 ns per path-step); a larger run raises
        ``MemoryBudgetError`` before any work, with the numbers
    backend : ``'auto'`` (compiled C when a compiler is found and ``Q`` does not depend
        on time, else numpy), ``'c'`` or ``'numpy'``.  The backends draw different
        normals from the same seeded bits: a seed fixes the numbers per backend.
    client : a ``distributed.Client``, or the address of a Dask scheduler
        (``'tcp://HOST:8786'``; a client is opened and closed here): the chunks run as
        tasks on the cluster's workers, the same numbers bitwise as the local run for the
        seed.  The backend is chosen here and used on every worker (a worker that cannot
        load it fails the run with the reason, rather than giving other numbers); at most
        twice as many chunks as the cluster has threads are in flight, so memory stays
        bounded; a chunk whose worker dies is run again elsewhere.  A chunk must fit a
        worker's memory limit times its threads (else ``MemoryBudgetError``: use a smaller
        ``chunk_size``).  Needs ``casmom[dask]``

    Returns
    -------
    MonteCarloResult.  A path that becomes non-finite is counted, excluded from the
    statistics from the first output time at which it is non-finite, and reported in
    ``status='nonfinite_paths'`` / ``message``.  At a time with no surviving path every
    statistic is NaN (with one path, the variances and standard errors are NaN).
    """
    if not isinstance(sde, SDE):
        raise TypeError(f"monte_carlo needs a casmom.SDE, got {type(sde).__name__}")
    t = check_time_grid(t)
    samples = _positive_int("samples", samples, minimum=2, fix="pass e.g. samples=10_000")
    root = _seed_sequence(seed)
    values = sde.resolve_params(params)
    sde.check_noise_cov(values, float(t[0]))
    mean0, cov0 = sde.initial_state(mean0, cov0)
    scheme = pick_scheme(sde, scheme)
    workers = _positive_int("workers", workers, fix="pass workers=1 (default) or the number of threads")
    if not isinstance(keep_paths, bool):
        raise TypeError(f"keep_paths must be True or False, got {keep_paths!r}")
    progress = progress_mode(progress)
    if client is not None and workers != 1:
        raise ValueError(f"workers={workers} sets local threads; with client= the cluster's threads run the chunks: "
                         "leave workers=1")
    if client is not None and keep_paths:
        raise ValueError("keep_paths=True gathers every path on this machine, which client= is for avoiding; run "
                         "without client= to keep the paths, or without keep_paths on the cluster")
    steps, rule = _steps(sde, t, dt, values, mean0, scheme)
    block = min(BLOCK_SIZE, samples)
    nblocks = -(-samples // block)
    if chunk_size is None:
        chunk_blocks = max(1, min(DEFAULT_CHUNK // block, nblocks // _MIN_CHUNKS))
    else:
        chunk_size = _positive_int("chunk_size", chunk_size, fix="pass e.g. chunk_size=8192 or None")
        chunk_blocks = -(-chunk_size // block)
    chunk_blocks = min(chunk_blocks, nblocks)
    _check_work(samples, steps, rule, max_path_steps)
    engine = make_engine(sde, scheme, values, backend, _NOISE_BUFFER)
    plan = _Plan(t, steps, block, nblocks, samples, chunk_blocks, engine.draws, mean0, factor(cov0))
    if client is None:
        _check_memory(plan, sde, engine, keep_paths, workers, memory_limit)
        return _sample(sde, plan, engine, root, progress, workers, keep_paths, None, (values, seed, cov0, dt, rule))
    dask_client, owned = cluster.connect(client)
    try:
        window = _check_cluster_memory(plan, sde, engine, dask_client, memory_limit)
        return _sample(sde, plan, engine, root, progress, window, False, dask_client, (values, seed, cov0, dt, rule))
    finally:
        if owned:
            dask_client.close()


def _sample(sde: SDE, plan: _Plan, engine, root, progress, concurrency: int, keep_paths: bool, client, inputs):
    """Every chunk, here (``concurrency`` threads) or on the cluster of ``client`` (at most
    ``concurrency`` chunks in flight), merged in block order into the result."""
    pairs = st.PairSet.build(sde.n, len(sde.invariants))
    d = sde.n + len(sde.invariants)
    nt = plan.t.size
    acc = st.Moments.zeros((nt,), d, pairs.I.size)
    paths = np.full((nt, plan.samples, sde.n), np.nan) if keep_paths else None
    chunks = [range(c, min(c + plan.chunk_blocks, plan.nblocks)) for c in range(0, plan.nblocks, plan.chunk_blocks)]
    dead_count, dead_first = 0, None
    with Progress(plan.samples, mode=progress, desc="monte_carlo", unit="path") as bar:
        if client is None:
            results = _local_chunks(plan, engine, pairs, chunks, root, paths, bar, concurrency)
        else:
            results = cluster.ordered_map(client, _chunk_task, _Task(plan, engine, pairs, root), chunks,
                                          window=concurrency, on_done=lambda blocks: bar.update(plan.paths(blocks)))
        for count, mean, M, ndead, kdead in results:  # in block order
            acc = st.fold(acc, count, mean, M, pairs)
            dead_count += ndead
            if kdead is not None and (dead_first is None or kdead < dead_first):
                dead_first = kdead
    values, seed, cov0, dt, rule = inputs
    return _result(sde, plan, engine, acc, pairs, values, root, seed, cov0, paths, dead_count, dead_first,
                   dt, rule)


def _local_chunks(plan, engine, pairs, chunks, root, paths, bar, workers: int):
    """The chunks' results in chunk order, ``workers`` chunks at a time in threads."""
    with ThreadPoolExecutor(max_workers=workers) as pool:
        run = map if workers == 1 else pool.map  # one worker: no thread hand-off
        for start in range(0, len(chunks), workers):
            wave = chunks[start : start + workers]
            yield from run(lambda blocks: _run_chunk(plan, engine, pairs, blocks, root, paths, bar), wave)


@dataclass(frozen=True)
class _Task:
    """What every chunk of a cluster run shares (scattered to each worker once)."""

    plan: _Plan
    engine: object
    pairs: st.PairSet
    root: np.random.SeedSequence


def _chunk_task(task: _Task, blocks: range):
    """One chunk on a Dask worker: the blocks' per-block statistics (no paths kept, no bar)."""
    count, mean, M, ndead, kdead = _run_chunk(task.plan, task.engine, task.pairs, blocks, task.root, None, None)
    return count, mean, np.ascontiguousarray(M), ndead, kdead


# -- inputs ------------------------------------------------------------------
def _positive_int(name: str, value, *, minimum: int = 1, fix: str) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise TypeError(f"{name} must be an integer >= {minimum}, got {value!r} ({type(value).__name__}); {fix}")
    if value < minimum:
        raise ValueError(f"{name} must be >= {minimum}, got {value}; {fix}")
    return int(value)


def _seed_sequence(seed) -> np.random.SeedSequence:
    if isinstance(seed, np.random.SeedSequence):
        return seed
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)):
        raise TypeError(
            f"seed must be a non-negative integer or numpy.random.SeedSequence, got {seed!r} "
            f"({type(seed).__name__}); pass e.g. seed=0 (every run is reproducible from its seed)"
        )
    if seed < 0:  # the right type, a bad value
        raise ValueError(
            f"seed must be a non-negative integer or numpy.random.SeedSequence, got {seed}; pass e.g. seed=0 (every "
            f"run is reproducible from its seed)"
        )
    return np.random.SeedSequence(int(seed))


#: Automatic steps beyond this many in total are refused (pass ``dt`` to choose them).
MAX_AUTO_STEPS = 10**6
#: Default work budget: samples x total steps.
MAX_PATH_STEPS = 10**11
#: Stiffness rule dt <= STIFF / rho; oscillation rule's error target over the horizon.
_STIFF, _PHASE = 0.05, 1e-3


def automatic_steps(sde: SDE, t, mean0, params=None, scheme: str = "auto", *,
                    phase: float = _PHASE) -> tuple[np.ndarray, str]:
    """The steps per output interval ``(nt-1,)`` that `monte_carlo` takes with ``dt=None`` (its
    docstring gives the rules), and the rule that set them, without running it (the error
    estimate sizes its sample by them); ``phase`` is the oscillation rule's error target
    ``omega T (omega dt)^p`` (`monte_carlo` uses 1e-3). The target is a heuristic, not a bound:
    at 0.05 the two-body problem's step gives a 2.5 % bias in a variance at t = 9.8
    (docs/error_estimate.md)."""
    t = check_time_grid(t)
    values = sde.resolve_params(params)
    mean0, _ = sde.initial_state(mean0, 0.0)
    return _steps(sde, t, None, values, mean0, pick_scheme(sde, scheme), phase=phase)


def _steps(sde: SDE, t: np.ndarray, dt, values, mean0, scheme: str, phase: float = _PHASE) -> tuple[np.ndarray, str]:
    """Steps per output interval (int array, ``(nt-1,)``) and the rule that set them."""
    gaps = np.diff(t)
    if dt is None:
        jac = ca.Function("J", [sde.time, sde.state, sde.param_vector], [ca.jacobian(sde.drift, sde.state)])
        J = np.array(jac(t[0], mean0, sde.flat_params(values)), dtype=float)
        lam = np.linalg.eigvals(J) if np.all(np.isfinite(J)) else np.zeros(1)
        rho, omega = float(np.max(np.abs(lam))), float(np.max(np.abs(lam.imag)))
        horizon, p = float(t[-1] - t[0]), SCHEMES[scheme].weak_order
        cands = {"the output spacing": float(gaps.min())}
        if rho > 0.0:
            cands[f"the stiffness rule dt <= {_STIFF:g} / rho (rho = {rho:.4g}, the spectral radius of df/dx "
                  f"at mean0)"] = _STIFF / rho
        if omega > 0.0:
            cands[f"the oscillation rule dt <= ({phase:g} / (omega T))^(1/{p}) / omega (omega = {omega:.4g}, the "
                  f"largest |Im| of the eigenvalues of df/dx at mean0, T = {horizon:.4g}, weak order {p} of "
                  f"scheme {scheme!r})"] = (phase / (omega * horizon)) ** (1.0 / p) / omega
        rule = min(cands, key=cands.get)
        target = cands[rule]
        steps = np.maximum(1, np.ceil(gaps / target * (1 - 1e-12))).astype(np.int64)
        total = int(steps.sum())
        if total > MAX_AUTO_STEPS:
            raise MemoryBudgetError(
                f"monte_carlo: the automatic step dt = {target:.3g}, set by {rule}, implies {total:.3g} steps over "
                f"[{t[0]:g}, {t[-1]:g}] (more than {MAX_AUTO_STEPS:.0e}); pass dt= to choose the step yourself"
                + (", or use a weak order 2 scheme (scheme='heun' for additive noise, else 'platen')" if p < 2 else "")
                + ", or a shorter time span"
            )
        if rule.startswith("the stiffness rule") and target < gaps.min():
            warnings.warn(
                f"monte_carlo: the automatic step dt = {target:.3g} ({int(steps.max())} steps per output interval) "
                f"was set by {rule}, finer than the output spacing {gaps.min():.3g} so that the explicit scheme "
                f"resolves the drift's fastest rate; pass dt= to choose the step yourself",
                UserWarning, stacklevel=3,
            )
        return steps, rule
    if isinstance(dt, bool) or not isinstance(dt, (int, float, np.integer, np.floating)) or not np.isfinite(dt) or dt <= 0:
        raise ValueError(f"dt must be a positive finite number (the internal step), got {dt!r}")
    ratio = gaps / float(dt)
    steps = np.rint(ratio)
    bad = np.flatnonzero((steps < 1) | (np.abs(ratio - steps) > 1e-9 * np.maximum(1.0, ratio)))
    if bad.size:
        k = int(bad[0])
        raise ValueError(
            f"dt={dt!r} does not divide the output interval t[{k + 1}] - t[{k}] = {gaps[k]:.17g} "
            f"(ratio {ratio[k]:.6g}); each interval must be a whole number of steps: use "
            f"dt = {gaps[k]:.6g} / k for an integer k (e.g. {gaps[k] / max(1, np.ceil(ratio[k])):.6g}), or dt=None"
        )
    return steps.astype(np.int64), "given"


def _check_work(samples: int, steps: np.ndarray, rule: str, max_path_steps) -> None:
    """The work budget: ``samples x sum(steps)`` path-steps, before any work."""
    if max_path_steps is None:
        limit = MAX_PATH_STEPS
    else:
        limit = _positive_int("max_path_steps", max_path_steps,
                              fix=f"pass e.g. max_path_steps={MAX_PATH_STEPS} (the default) or None")
    total = int(steps.sum())
    work = samples * total
    if work > limit:
        how = "given dt" if rule == "given" else f"automatic step set by {rule}"
        raise MemoryBudgetError(
            f"monte_carlo would take {samples:.3g} paths x {total:.3g} steps = {work:.3g} path-steps (steps from the "
            f"{how}), more than max_path_steps = {limit:.3g} (at ~15 ns per path-step: about "
            f"{work * 15e-9 / 3600:.3g} h of one core); use fewer samples, a larger dt or a shorter time span, "
            f"or raise max_path_steps"
        )


# -- running -----------------------------------------------------------------
@dataclass(frozen=True)
class _Plan:
    t: np.ndarray
    steps: np.ndarray
    block: int
    nblocks: int
    samples: int
    chunk_blocks: int
    draws: int
    mean0: np.ndarray
    chol0: np.ndarray

    def block_len(self, b: int) -> int:
        return min(self.block, self.samples - b * self.block)

    def paths(self, blocks: range) -> int:
        """Paths in the blocks ``blocks``."""
        return sum(self.block_len(b) for b in blocks)


def _run_chunk(plan: _Plan, engine, pairs: st.PairSet, blocks: range, root, paths, bar):
    """Advance the blocks ``blocks`` over the whole grid; per-block moments at each time.

    Floating-point warnings are silenced here (``np.errstate`` is per thread): a path
    that overflows is expected input, counted and reported by ``record``."""
    with np.errstate(all="ignore"):
        return _run_chunk_quiet(plan, engine, pairs, blocks, root, paths, bar)


def _run_chunk_quiet(plan: _Plan, engine, pairs: st.PairSet, blocks: range, root, paths, bar):
    nbc, L, n = len(blocks), plan.block, plan.mean0.size
    nt = plan.t.size
    sim = engine.start(blocks, L, root, plan.mean0, plan.chol0, int(plan.steps.max()))
    lens = np.array([plan.block_len(b) for b in blocks])
    alive = np.arange(L)[None, :] < lens[:, None]  # padding of the last block never counts
    d = pairs.diag.size  # states, then invariants
    fused = engine.fused  # C: steps, checks, invariants and block moments in one call
    V = None if fused else np.empty((d, nbc, L))
    count = np.empty((nt, nbc))
    mean = np.empty((nt, nbc, d))
    M = np.empty((nt, len(st.ORDERS), nbc, pairs.I.size))  # M[k] contiguous for the C kernel
    ndead, kdead = 0, None
    if fused and paths is None:  # the whole grid in one kernel call, no Python per output time
        newly = engine.run_grid(sim, alive, pairs, plan.t, plan.steps, count, mean, M)
        if bar is not None:
            bar.update(int(lens.sum()))
        hit = np.flatnonzero(newly)
        return count, mean, M.transpose(1, 0, 2, 3), int(newly.sum()), (int(hit[0]) if hit.size else None)
    if fused:
        interval = engine.recorder(sim, alive, pairs, count, mean, M)

    def record(k: int, t0: float = 0.0, h: float = 0.0, nsub: int = 0) -> None:
        nonlocal ndead, kdead
        if fused:
            bad = interval(k, t0, h, nsub)
            X = sim.X
        else:
            if nsub:
                engine.advance(sim, t0, h, nsub)
            X = sim.X  # the numpy engine swaps its buffers
            bad_paths = alive & ~np.isfinite(X).all(axis=0)
            bad = int(bad_paths.sum())
            alive[bad_paths] = False
            V[:n] = X
            engine.invariants(V, X)
            engine.block_moments_into(V, alive, pairs, count[k], mean[k], M[k])
        if bad:
            ndead += bad
            kdead = k if kdead is None else kdead
        if paths is not None:
            for i, b in enumerate(blocks):
                paths[k, b * L : b * L + lens[i]] = X[:, i, : lens[i]].T

    record(0)
    total = int(lens.sum())
    for k in range(nt - 1):
        nsub = int(plan.steps[k])
        record(k + 1, float(plan.t[k]), float((plan.t[k + 1] - plan.t[k]) / nsub), nsub)
        if bar is not None:  # the chunk's paths, in proportion to the intervals done
            bar.update(total * (k + 1) // (nt - 1) - total * k // (nt - 1))
    return count, mean, M.transpose(1, 0, 2, 3), ndead, kdead


# -- checks and results ------------------------------------------------------
def _chunk_bytes(plan: _Plan, sde: SDE, engine) -> tuple[int, int]:
    """Bytes one chunk works in (its paths, temporaries and noise buffer) and bytes of its
    result (per block and output time: count, means and co-moment sums)."""
    n, nt = sde.n, plan.t.size
    d = n + len(sde.invariants)
    npairs = n * (n + 1) // 2 + len(sde.invariants)
    P = plan.chunk_blocks * plan.block
    noise = min(_NOISE_BUFFER, 8 * P * engine.draws * int(plan.steps.max()))
    return 8 * P * (2 * n + d + 4 * npairs + engine.work) + noise, 8 * nt * plan.chunk_blocks * (1 + d + 4 * npairs)


def _statistics_bytes(plan: _Plan, sde: SDE) -> int:
    n, nt = sde.n, plan.t.size
    d = n + len(sde.invariants)
    npairs = n * (n + 1) // 2 + len(sde.invariants)
    return 8 * nt * (2 + 2 * d + 4 * npairs + 2 * n * n)


def _check_memory(plan: _Plan, sde: SDE, engine, keep_paths: bool, workers: int, memory_limit) -> None:
    n, nt = sde.n, plan.t.size
    P = plan.chunk_blocks * plan.block
    per_chunk = sum(_chunk_bytes(plan, sde, engine))
    parts = {
        f"{min(workers, -(-plan.nblocks // plan.chunk_blocks))} chunk(s) of {P} paths": per_chunk * min(workers, -(-plan.nblocks // plan.chunk_blocks)),
        f"statistics at {nt} output times": _statistics_bytes(plan, sde),
        f"bookkeeping of {-(-plan.nblocks // plan.chunk_blocks)} chunk(s)": 200 * -(-plan.nblocks // plan.chunk_blocks),
    }
    if keep_paths:
        parts[f"kept paths ({nt} x {plan.samples} x {n})"] = 8 * nt * plan.samples * n
    check_memory(parts, memory_limit, who="monte_carlo",
                 fix="use a smaller chunk_size, keep_paths=False, fewer output times, or raise memory_limit")


def _check_cluster_memory(plan: _Plan, sde: SDE, engine, client, memory_limit) -> int:
    """The number of chunks a cluster run keeps in flight (twice the cluster's threads), after
    checking that a chunk fits every worker (its threads each working on one, and holding the
    finished results until they are sent) and that the results in flight fit here."""
    workers = cluster.worker_resources(client)
    if not workers:
        raise ValueError("monte_carlo(client=...): the Dask cluster has no workers; start some (`dask worker "
                         "ADDRESS`) or pass a Client of a cluster that has")
    work, result = _chunk_bytes(plan, sde, engine)
    P = plan.chunk_blocks * plan.block
    for address, threads, limit in workers:
        need = threads * (work + result)
        if limit and need > limit:
            raise MemoryBudgetError(
                f"monte_carlo: a chunk of {P} paths needs {(work + result) / 2**20:.3g} MiB, and worker {address} "
                f"runs {threads} at once ({need / 2**20:.3g} MiB) within its memory limit of {limit / 2**20:.3g} MiB; "
                f"pass a smaller chunk_size (e.g. chunk_size={max(BLOCK_SIZE, P // 4)}), or give the workers "
                "more memory"
            )
    window = max(2, 2 * sum(threads for _, threads, _ in workers))
    nchunks = -(-plan.nblocks // plan.chunk_blocks)
    check_memory({f"results of up to {min(window, nchunks)} chunk(s) in flight": min(window, nchunks) * result,
                  f"statistics at {plan.t.size} output times": _statistics_bytes(plan, sde)},
                 memory_limit, who="monte_carlo(client=...)",
                 fix="use a smaller chunk_size, fewer output times, or raise memory_limit")
    return window


def _result(sde, plan, engine, acc: st.Moments, pairs, values, root, seed, cov0, paths, dead_count, dead_first,
            dt_given, dt_rule):
    n, t = sde.n, plan.t
    N = acc.count
    empty = N == 0  # no surviving path: every statistic is NaN, not the 0 of an empty sum
    if empty.any():
        acc = st.Moments(acc.count, np.where(empty[:, None], np.nan, acc.mean),
                         np.where(empty[None, :, None], np.nan, acc.M))
    with np.errstate(all="ignore"):
        m11, _, _, m22 = acc.M
        var = m11 / (N - 1)[:, None]  # (nt, npairs): unbiased co-variances
        fourth = m22 / N[:, None]
        second = m11 / N[:, None]
        diag_se = np.sqrt(np.maximum(fourth - ((N - 3) / (N - 1))[:, None] * var**2, 0.0) / N[:, None])
        prod_se = np.sqrt(np.maximum(fourth - second**2, 0.0) / (N - 1)[:, None])
    is_diag = pairs.I == pairs.J
    pair_se = np.where(is_diag[None, :], diag_se, prod_se)
    cov = np.empty((t.size, n, n))
    cov_se = np.empty((t.size, n, n))
    ntri = n * (n + 1) // 2
    for k in range(ntri):
        i, j = pairs.I[k], pairs.J[k]
        cov[:, i, j] = cov[:, j, i] = var[:, k]
        cov_se[:, i, j] = cov_se[:, j, i] = pair_se[:, k]
    mean = acc.mean[:, :n].copy()
    mean_se = np.sqrt(np.maximum(np.diagonal(cov, axis1=1, axis2=2), 0.0) / N[:, None])
    invariants = {}
    for u, name in enumerate(sde.invariants):
        k = pairs.diag[n + u]
        mu = acc.mean[:, n + u]
        with np.errstate(all="ignore"):
            invariants[name] = InvariantStats(
                mean=mu.copy(), var=var[:, k].copy(), second_moment=second[:, k] + mu**2,
                mean_se=np.sqrt(np.maximum(var[:, k], 0.0) / N), var_se=pair_se[:, k].copy(),
                third=acc.M[1][:, k] / N, fourth=fourth[:, k].copy(),
            )
    status, message = Status.SUCCESS, ""
    if dead_count:
        k = dead_first
        status = Status.NONFINITE_PATHS
        message = (
            f"{dead_count} of {plan.samples} paths became non-finite (the first between t = {t[k - 1]:g} "
            f"and t = {t[k]:g}); they are excluded from the statistics from the output time they were "
            f"found on (count per time in .count); reduce dt, or check the model for finite escape"
        )
        warnings.warn(message, RuntimeWarning, stacklevel=3)
    info = SCHEMES[engine.scheme]
    h = np.diff(t) / plan.steps
    if dt_given is not None:  # as the user wrote it (0.05, not 0.050000000000000044)
        dt_meta = float(dt_given)
    elif np.allclose(h, h[0], rtol=1e-12, atol=0):
        dt_meta = float(f"{h[0]:.15g}")
    else:
        dt_meta = [float(f"{v:.15g}") for v in h]
    meta = {
        "method": "monte_carlo",
        "model": sde.name,
        "scheme": engine.scheme,
        # the noise factor the paths use: "g" (given) or "cholesky(D)" (a factor of a given D, per path)
        "diffusion": sde.diffusion_source,
        "weak_order": info.weak_order,
        "dt": dt_meta,
        "dt_rule": "given" if dt_given is not None else dt_rule,
        "steps_per_output": int(plan.steps[0]) if np.all(plan.steps == plan.steps[0]) else plan.steps.tolist(),
        "seed": seed if isinstance(seed, (int, np.integer)) else {"entropy": root.entropy, "spawn_key": list(root.spawn_key)},
        "samples": plan.samples,
        "chunk_size": plan.chunk_blocks * plan.block,
        "block_size": plan.block,
        "backend": engine.name,
        "rng": engine.rng,
        "params": {k: v.tolist() for k, v in values.items()},
        "mean0": plan.mean0.tolist(),
        "cov0": cov0.tolist(),
        "nonfinite_paths": int(dead_count),
        "versions": versions(),
    }
    return MonteCarloResult(
        t=t, mean=mean, cov=cov, mean_se=mean_se, cov_se=cov_se, invariants=invariants,
        state_names=tuple(sde.state_names), samples=plan.samples, count=N.copy(),
        status=status, message=message, meta=meta, paths=paths,
    )
