"""A mixture propagation's history (the live components' moments at each output time) turned
into its result: the mixture's moments at every output time, and its components, kept densely
``(k, nt, n, n)`` up to `COMPONENT_HISTORY_BYTES` (merges recycle the budget, so the
components alive at some output time are far more than the cap: the rigid body at 10x Q over
1001 outputs, 21 000 of them, 2 GB) and at every 2^j-th output time and the last beyond it."""

from __future__ import annotations

import numpy as np

from ..realizability import first_not_psd
from ..solution import InvariantMoments, MixtureComponents, Run
from ..status import CovarianceNotPSDWarning, Status
from .state import total_mean_cov, total_mean_var

__all__ = ["mixture_run", "COMPONENT_HISTORY_BYTES"]

#: The largest dense component history ``sol.components`` keeps (its mean and covariance at
#: every output time for every component alive at one): beyond it, every 2^j-th output time.
COMPONENT_HISTORY_BYTES = 512 * 2**20


def mixture_run(mix, status, message, seconds) -> Run:
    """The `Run` of a mixture propagation ``mix`` (`casmom.mixture.propagate`): its moments at
    the output times reached (laws of total expectation and covariance over the live
    components, `casmom.mixture.state`), its components (those alive at a kept output time)
    and its metadata."""
    system, n = mix.system, mix.n
    nt = len(mix.history)
    t = mix.t[:nt]
    # the components at the output times where the dense history (k, nt, n, n) fits
    # COMPONENT_HISTORY_BYTES (merges recycle the budget: k is far above the cap), every
    # stride-th output time and the last otherwise; none for a budgeted solve
    ids_at = [ids for ids, _ in mix.history]
    keep, stride_used = np.zeros(nt, bool), 1
    if mix.keep_components:
        while True:
            keep[:] = False
            keep[::stride_used], keep[-1] = True, True
            seen = _alive(ids_at, keep)
            if seen.size * nt * (n + n * n) * 8 <= COMPONENT_HISTORY_BYTES or keep.sum() <= 2:
                break
            stride_used *= 2
    seen = _alive(ids_at, keep)
    slot = np.full(len(mix.weight), -1)
    slot[seen] = np.arange(seen.size)
    w_all = mix.weight
    K = seen.size
    kept = np.flatnonzero(keep)
    cmean = np.full((K, nt, n), np.nan) if K else None
    ccov = np.full((K, nt, n, n), np.nan) if K else None
    mean = np.empty((nt, n))
    cov = np.empty((nt, n, n))
    names = system.invariant_names
    e_inv = {u: np.empty(nt) for u in names}
    v_inv = {u: np.empty(nt) for u in names}
    counts = np.empty(nt, int)
    for k, (ids, M) in enumerate(mix.history):
        mu, P, inv = system.unpack(M)
        if keep[k]:
            cmean[slot[ids], k] = mu
            ccov[slot[ids], k] = P
        w = w_all[ids]
        m1, P1 = total_mean_cov(w, mu[None], P[None])
        mean[k], cov[k] = m1[0], P1[0]
        for u in names:
            e, v = total_mean_var(w, inv[u][0][None], inv[u][1][None])
            e_inv[u][k], v_inv[u][k] = e[0], v[0]
        counts[k] = len(ids)
    invariants = {u: InvariantMoments(e_inv[u], v_inv[u], v_inv[u] + e_inv[u] ** 2) for u in names}
    # a parent that lived only between two output times is not in the result: its
    # nearest ancestor that is stands in (or its origin, -1 initial / -2 a merge)
    parent = mix.parent.copy()
    while True:
        hidden = (parent >= 0) & (slot[np.maximum(parent, 0)] < 0)
        if not hidden.any():
            break
        parent[hidden] = mix.parent[parent[hidden]]
    parent = np.where(parent >= 0, slot[np.maximum(parent, 0)], parent)[seen]
    comps = MixtureComponents(
        weight=w_all[seen], mean=cmean, cov=ccov, born=mix.born[seen], parent=parent,
        split_times=np.asarray(sorted(set(mix.split_times)), float), live=counts,
    ) if K else None
    cfg = mix.cfg
    meta = {
        "mixture": {
            "components": int(counts[-1]),
            "max_components_reached": int(counts.max()),
            "splits": len(mix.split_times),
            "merges": mix.merges,
            "tests": mix.tests,
            "largest_index": mix.max_index,
            "longest_lookahead": mix.max_lookahead,
            "components_kept_at": ("none (a budgeted solve: the error estimate's)" if not K else
                                   "every output time" if kept.size == nt else
                                   f"every {stride_used}th output time and the last "
                                   f"({kept.size} of {nt}: the dense history would exceed "
                                   f"{COMPONENT_HISTORY_BYTES / 2**20:.0f} MiB)"),
            "weights_constant": True,
            "settings": {f: getattr(cfg, f) for f in cfg.__dataclass_fields__},
            "derived_outputs": "not computed for a mixture" if system.sde.derived else "none",
            "seconds": seconds,
            # of which the one-off build (the probes' and components' compilation): no budget pays it
            "build_seconds": mix.build_seconds,
        },
    }
    run = Run(t, mean, cov, invariants, status, message, components=comps, meta=meta)
    if status == Status.SUCCESS:
        bad = first_not_psd(cov, mix.solver.atol, mix.solver.rtol)
        if bad is not None:
            run.status, run.warning = Status.COVARIANCE_NOT_PSD, CovarianceNotPSDWarning
            run.message = (
                f"the mixture covariance lost positive semi-definiteness at t = {t[bad[0]]:g} (smallest "
                f"eigenvalue {bad[1]:.3g}): a component's closure failed; try a larger Mixture(max_components=...)"
            )
    return run


def _alive(ids_at: list[np.ndarray], keep: np.ndarray) -> np.ndarray:
    """The ids of the components alive at some kept output time (sorted)."""
    kept = [ids for ids, k in zip(ids_at, keep, strict=True) if k]
    return np.unique(np.concatenate(kept)) if kept else np.zeros(0, int)
