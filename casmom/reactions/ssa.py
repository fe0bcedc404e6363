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

import numpy as np

from ..checks import check_time_grid, positive_int
from ..montecarlo.lower import lower
from ..montecarlo.result import MonteCarloResult
from ..versions import versions

__all__ = ["ssa", "SSA_BLOCK"]

#: Paths per random stream: the draws of a path depend only on the seed and its block.
SSA_BLOCK = 1024


def ssa(network, t, *, x0, samples: int, seed: int, params: Mapping[str, object] | None = None,
        max_events: int = 10**8) -> MonteCarloResult:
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
    seed : int
        Seed of the random streams (one per block of `SSA_BLOCK` paths).
    params : mapping, optional
        Parameter values (default: the network's defaults).
    max_events : int
        Bound on the reactions fired over all paths: an explosive network fails with a
        message, not a hang.

    Returns
    -------
    MonteCarloResult
        Means, covariances and their standard errors, the paths at the output times in
        `paths`; so [`validate`][casmom.validate.validate] compares a closure of the master
        equation with it.

    Raises
    ------
    ValueError
        A bad time grid, sample count or `x0`.
    RuntimeError
        More than `max_events` reactions fired.
    """
    t = check_time_grid(t)
    samples = positive_int("samples", samples, minimum=2)
    max_events = positive_int("max_events", max_events)
    n = network.n
    x0 = np.asarray(x0, dtype=float)
    if x0.shape != (n,) or not np.all(np.isfinite(x0)) or np.any(x0 < 0) or np.any(x0 != np.round(x0)):
        raise ValueError(f"x0 must be {n} non-negative integers (molecule numbers), got {x0}")
    sde = network.cme()
    values = sde.resolve_params(params)
    pvec = sde.flat_params(values)
    a_sym = network.propensities()
    prop = lower("propensities", [network.state, sde.param_vector], [a_sym])
    S = network.stoichiometry.astype(float)  # (n, R)
    out = np.empty((len(t), samples, n))
    fired = 0
    for start in range(0, samples, SSA_BLOCK):
        stop = min(samples, start + SSA_BLOCK)
        rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(start // SSA_BLOCK,)))
        fired += _simulate_block(prop, S, pvec, x0, t, rng, out[:, start:stop], max_events - fired)
    mean = out.mean(axis=1)
    d = out - mean[:, None, :]
    N = samples
    cov = np.einsum("tpi,tpj->tij", d, d) / (N - 1)
    mean_se = np.sqrt(np.maximum(np.diagonal(cov, axis1=1, axis2=2), 0.0) / N)
    prod4 = np.einsum("tpi,tpj->tpij", d, d)
    cov_se = np.sqrt(np.maximum(prod4.var(axis=1), 0.0) / N)
    meta = {"method": "ssa (Gillespie direct)", "seed": int(seed), "block": SSA_BLOCK, "events": int(fired),
            "x0": x0.tolist(), "params": {k: np.asarray(v).tolist() for k, v in values.items()},
            "model": network.name, "versions": versions()}
    return MonteCarloResult(t, mean, cov, mean_se, cov_se, {}, tuple(network.species), samples,
                            np.full(len(t), samples), meta=meta, paths=out)


def _simulate_block(prop, S, pvec, x0, t, rng, out, budget) -> int:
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
        a_act = a[:, : active.size]
        prop(a_act, xa, pvec)
        a_act = np.maximum(a_act, 0.0)  # a propensity below 0 is a model error at x; it never fires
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
