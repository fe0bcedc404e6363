r"""Gillespie's direct method, vectorized over paths.

Every path carries its state $x$ (molecule numbers), its time and the index of the next
output time; one iteration fires one reaction in every path that has not passed the last
output time: with $u_1, u_2 \sim \mathcal{U}(0, 1)$, the waiting time is

$$
\tau = -\frac{\ln u_1}{a_0}, \qquad a_0 = \sum_r a_r(x),
$$

and the reaction $r$ the first with $\sum_{j \le r} a_j > u_2\, a_0$. Propensities are
evaluated for all paths at once by the lowered numpy form of the network's CasADi
expressions (`casmom.montecarlo.lower`).

Random numbers come from one `numpy.random.Generator` per block of `SSA_BLOCK` paths, seeded
from `numpy.random.SeedSequence(seed)` spawned per block, so a path's draws do not depend on
how many paths run with it.
"""

from __future__ import annotations

from collections.abc import Mapping

import casadi as ca
import numpy as np

from ..checks import check_memory, check_time_grid, positive_int
from ..montecarlo.lower import lower
from ..montecarlo.result import MonteCarloResult
from ..montecarlo.sampler import _seed_sequence
from ..versions import versions

__all__ = ["ssa", "SSA_BLOCK", "JumpProcess"]

#: Paths per random stream: the draws of a path depend only on the seed and its block.
SSA_BLOCK = 1024


def ssa(network, t, *, x0, samples: int, seed: int, params: Mapping[str, object] | None = None,
        max_events: int = 10**8, memory_limit: float | None = None) -> MonteCarloResult:
    """Exact sample moments of a network's master equation at the output times.

    Parameters
    ----------
    network : ReactionNetwork
        The network.
    t : array_like (nt,)
        Output times, strictly increasing.
    x0 : array_like (n,)
        Initial molecule numbers (a deterministic start): non-negative integers.
    samples : int
        Paths, at least 2.
    seed : int or numpy.random.SeedSequence
        Seed of the random streams (one per block of `SSA_BLOCK` paths): a non-negative
        integer.
    params : mapping, optional
        Parameter values (default: the network's defaults).
    max_events : int
        Bound on the reactions fired over all paths: an explosive network fails with a
        message, not a hang.
    memory_limit : float, optional
        Bytes the paths and their statistics may take (default: half the physical memory,
        as [`monte_carlo`][casmom.montecarlo.monte_carlo]).

    Returns
    -------
    MonteCarloResult
        Means, covariances and their standard errors, the paths at the output times in
        `paths`; so [`validate`][casmom.validate.validate] compares a closure of the master
        equation with it.

    Raises
    ------
    ValueError
        A bad time grid, sample count, seed or `x0`, a parameter value that breaks its
        declaration (a negative rate, `omega <= 0`), or a propensity that is negative or not
        finite at the initial state or at a state a path reaches (naming the reaction).
    TypeError
        A seed or count of the wrong type.
    MemoryBudgetError
        If the paths would exceed `memory_limit`.
    RuntimeError
        More than `max_events` reactions fired.
    """
    root = _seed_sequence(seed)
    t = check_time_grid(t)
    samples = positive_int("samples", samples, minimum=2)
    max_events = positive_int("max_events", max_events)
    n = network.n
    x0 = check_counts(x0, n)
    check_memory({f"paths at {len(t)} output times ({len(t)} x {samples} x {n})": 8 * len(t) * samples * n,
                  "their deviations and one product at a time": 8 * len(t) * samples * (n + 1)},
                 memory_limit, who="ssa", fix="use fewer samples or output times, or raise memory_limit")
    sde = network.cme()
    values = sde.resolve_params(params)
    pvec = sde.flat_params(values)
    prop = lower("propensities", [network.state, sde.param_vector], [network.propensities()])
    check_propensities(network, prop, x0[:, None], pvec, "at the initial state")
    S = network.stoichiometry.astype(float)  # (n, R)
    out = np.empty((len(t), samples, n))
    fired = 0
    for start in range(0, samples, SSA_BLOCK):
        stop = min(samples, start + SSA_BLOCK)
        block = np.random.SeedSequence(root.entropy, spawn_key=(*root.spawn_key, start // SSA_BLOCK))
        rng = np.random.default_rng(block)
        fired += _simulate_block(network, prop, S, pvec, x0, t, rng, out[:, start:stop], max_events - fired)
    mean = out.mean(axis=1)
    d = out - mean[:, None, :]
    N = samples
    cov = np.einsum("tpi,tpj->tij", d, d) / (N - 1)
    mean_se = np.sqrt(np.maximum(np.diagonal(cov, axis1=1, axis2=2), 0.0) / N)
    cov_se = np.empty_like(cov)
    for i in range(n):  # one (nt, N) product at a time: the (nt, N, n, n) array of all of them is n^2 x the paths
        for j in range(i + 1):
            cov_se[:, i, j] = cov_se[:, j, i] = np.sqrt(np.maximum((d[..., i] * d[..., j]).var(axis=1), 0.0) / N)
    meta = {"method": "ssa (Gillespie direct)", "block": SSA_BLOCK, "events": int(fired),
            "seed": int(seed) if isinstance(seed, (int, np.integer)) else
            {"entropy": root.entropy, "spawn_key": list(root.spawn_key)},
            "x0": x0.tolist(), "params": {k: np.asarray(v).tolist() for k, v in values.items()},
            "model": network.name, "versions": versions()}
    return MonteCarloResult(t, mean, cov, mean_se, cov_se, {}, tuple(network.species), samples,
                            np.full(len(t), samples), meta=meta, paths=out)


def check_counts(x0, n: int) -> np.ndarray:
    """`x0` as `n` non-negative integer molecule numbers (floats), or a `ValueError`."""
    arr = np.asarray(x0, dtype=float)
    if arr.shape != (n,) or not np.all(np.isfinite(arr)) or np.any(arr < 0) or np.any(arr != np.round(arr)):
        raise ValueError(f"x0 must be {n} non-negative integers (molecule numbers), got {x0!r}")
    return arr


def check_propensities(network, prop, x: np.ndarray, pvec: np.ndarray, where: str, out: np.ndarray | None = None,
                       time: np.ndarray | None = None) -> np.ndarray:
    """The propensities `a (R, P)` at the states `x (n, P)`, or a `ValueError` naming the first
    reaction, value and state where one is negative or not finite (`where` and `time` say
    when, for the message)."""
    a = np.empty((len(network.reactions), x.shape[1])) if out is None else out
    with np.errstate(all="ignore"):  # a log(0) or 1/0 is reported below, naming the reaction
        prop(a, x, pvec)
    bad = ~(np.isfinite(a) & (a >= 0))
    if bad.any():
        r, p = (int(v[0]) for v in np.nonzero(bad))
        state = dict(zip(network.species, x[:, p].astype(int).tolist(), strict=True))
        when = "" if time is None else f" (t = {time[p]:g})"
        raise ValueError(
            f"reaction {network.reactions[r].label!r}: its propensity is {float(a[r, p])!r} {where}{when}, at the "
            f"state {state}; a propensity must be a finite number >= 0 at every state the network reaches (check the "
            f"rate's sign, the formula's domain, and the parameter values)"
        )
    return a


def _simulate_block(network, prop, S, pvec, x0, t, rng, out, budget) -> int:
    """Fill `out (nt, P, n)` with the states of `P` paths at the output times; returns
    the number of reactions fired."""
    nt, P, n = out.shape
    R = S.shape[1]
    x = np.repeat(x0[:, None], P, axis=1)  # (n, P): the lowered function's path axis is last
    time = np.full(P, t[0])
    nxt = np.zeros(P, dtype=int)  # next output index to record
    out[0] = x.T
    nxt[:] = 1
    a = np.empty((R, P))
    fired = 0
    active = np.arange(P)
    while active.size:
        xa = x[:, active]
        a_act = check_propensities(network, prop, xa, pvec, "at a state a path reached", a[:, : active.size],
                                   time[active])
        a0 = a_act.sum(axis=0)
        u1 = rng.random(active.size)
        u2 = rng.random(active.size)
        with np.errstate(divide="ignore"):
            tau = np.where(a0 > 0, -np.log1p(-u1) / np.where(a0 > 0, a0, 1.0), np.inf)
        t_new = time[active] + tau
        # record every output time the path passes before its next reaction
        while True:
            k = nxt[active]
            passing = (k < nt) & (t_new > t[np.minimum(k, nt - 1)])
            if not passing.any():
                break
            idx = active[passing]
            out[k[passing], idx] = x[:, idx].T
            nxt[idx] += 1
        done = nxt[active] >= nt
        go = ~done
        if go.any():
            cum = np.cumsum(a_act[:, go], axis=0)
            r = (cum < (u2[go] * a0[go])[None, :]).sum(axis=0)
            r = np.minimum(r, R - 1)
            idx = active[go]
            x[:, idx] += S[:, r]
            time[idx] = t_new[go]
            fired += int(go.sum())
            if fired > budget:
                raise RuntimeError(
                    f"ssa fired more than max_events reactions before t = {t[-1]:g}: the network is explosive "
                    f"or very fast here; raise max_events or shorten t"
                )
        active = active[go]
    return fired


class _Jump:
    def __init__(self, k: int):
        self.label = f"jump {k}"


class JumpProcess:
    """A jump SDE (`SDE.jumps`: `(stoichiometry, propensity)` pairs, e.g. `ReactionNetwork.cme()`)
    read as [`ssa`][casmom.reactions.ssa.ssa] reads a network: what its error estimate's sampled
    check simulates."""

    def __init__(self, sde):
        if not sde.jumps:
            raise ValueError(f"{sde.name!r} has no jumps: the SSA simulates jump processes (casmom.monte_carlo "
                             f"simulates diffusions)")
        self._sde = sde
        self.n, self.state, self.name = sde.n, sde.state, sde.name
        self.species = tuple(sde.state_names)
        self.reactions = tuple(_Jump(k) for k in range(len(sde.jumps)))
        self.stoichiometry = np.column_stack([s for s, _ in sde.jumps])

    def cme(self):
        return self._sde

    def propensities(self):
        return ca.vertcat(*[a for _, a in self._sde.jumps])
