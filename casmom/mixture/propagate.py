r"""Adaptive Gaussian-mixture propagation: all components in one CVODES call per test interval.

The density is approximated by

$$
p(x, t) \approx \sum_i w_i\,N\big(x;\ \mu_i(t), P_i(t)\big).
$$

Each component follows the Gaussian-closure moment ODE of the one shared
[`MomentSystem`][casmom.moments.system.MomentSystem] (mean, covariance, per invariant
$\mathbb{E}_i[U]$ and $\operatorname{Var}_i U$); the $N$ components are stacked into one state
of shape `(size, N)` whose right-hand side is the system's `rhs` mapped over the columns
(`rhs.map(N)`), integrated by CVODES from one test time to the next with outputs at the
output times between. At every test time each component's nonlinearity index $\nu$
([`casmom.mixture.nonlinearity`][casmom.mixture.nonlinearity]) is computed for all components
at once; the components above the threshold are split, worst first (largest $w_i \nu_i$),
while the count stays within `max_components`
([`casmom.mixture.splits`][casmom.mixture.splits]: the mean and covariance of a split
component are preserved exactly, and so are its tracked $\mathbb{E}[U]$, $\operatorname{Var} U$).

Weights are constant between splits: the component ODEs transport each Gaussian with
its own closed dynamics and the weights are not re-fitted to the Fokker-Planck equation
(the usual choice of DeMars 2013 and of Kulik & LeGrand 2024). For a linear SDE each
component's moments are exact, so the mixture's are exact for any splits.
"""

from __future__ import annotations

import time as _time

import numpy as np

from ..closures.mixture import Mixture
from ..moments.system import triu_indices
from ..realizability import first_not_psd
from ..solution import InvariantMoments, MixtureComponents, Run
from ..solver import integrator
from ..status import CovarianceNotPSDWarning, Status
from .nonlinearity import EntropyProbe, FlowProbe, principal_directions
from .splits import split_gaussian
from .state import total_mean_cov, total_mean_var

__all__ = ["propagate_mixture"]


def propagate_mixture(system, inputs, solver) -> Run:
    """The propagator of the mixture closure (`Closure.propagator == 'mixture'`): the
    components of the initial state, tested and split between output times, merged where
    they coincide (module docstring); called by [`casmom.propagate`][casmom.propagate.propagate].

    Parameters
    ----------
    system : MomentSystem
        A system built with the [`Mixture`][casmom.closures.mixture.Mixture] closure: the
        one component system all components share.
    inputs : casmom.propagate.Inputs
        The parsed grid, initial state (a Gaussian, split at `t[0]` while the test fails, or a
        `GaussianMixture`) and parameters.
    solver : Cvodes
        The CVODES options.

    Returns
    -------
    Run
        The mixture's moments and its `components`; a CVODES failure returns the moments up
        to the last output time reached with `status='integrator_failed'` (the caller raises
        or warns).
    """
    opts = system.closure
    if not isinstance(opts, Mixture):
        raise ValueError(f"the mixture propagator needs the mixture closure, got {system.closure.spec!r}")
    started = _time.perf_counter()
    sde = system.sde
    t = inputs.t
    sde.check_noise_cov(inputs.values, float(t[0]))
    init = inputs.mixture(sde)
    run = _Mixture(system, opts, solver, inputs.pvec, t)
    run.start(init)
    status, message = run.go()
    return run.result(status, message, _time.perf_counter() - started)


class _Mixture:
    """The state of one mixture propagation: active components and their history."""

    def __init__(self, system, opts: Mixture, solver, pvec, t):
        self.system, self.opts, self.solver, self.pvec, self.t = system, opts, solver, pvec, t
        self.n = system.n
        self.base = self.n + self.n * (self.n + 1) // 2
        self.n_inv = len(system.invariant_names)
        needs_flow = opts.test == "curvature" or opts.direction == "curvature"
        self.flow = FlowProbe(system, solver) if needs_flow else None
        self.entropy = EntropyProbe(system) if opts.test == "entropy" else None
        self.weight: list[float] = []
        self.born: list[float] = []
        self.parent: list[int] = []
        self.split_times: list[float] = []
        self.history: list[tuple[np.ndarray, np.ndarray]] = []
        self.max_index = 0.0

    # -- components ----------------------------------------------------------------
    def _new(self, w, born, parent) -> int:
        self.weight.append(float(w))
        self.born.append(float(born))
        self.parent.append(int(parent))
        return len(self.weight) - 1

    def _initial_moments(self, means, covs) -> np.ndarray:
        k = means.shape[0]
        f = self.system.initial.map(k)
        return np.asarray(f(means.T, np.hstack(list(covs)), np.repeat(self.pvec[:, None], k, axis=1)), float)

    def start(self, init) -> None:
        t0 = float(self.t[0])
        self.M = self._initial_moments(init.means, init.covs)
        if not np.all(np.isfinite(self.M)):
            raise ValueError(
                f"the initial moments of {self.system.sde.name!r} are NaN or inf for the initial state: the model "
                f"is singular at a component's mean or at its sigma points; start away from it"
            )
        self.ids = np.array([self._new(w, t0, -1) for w in init.weights])
        if self.opts.test != "none":
            h = self._horizon(0, min(self.opts.check_every, len(self.t) - 1))
            for _ in range(self.opts.initial_splits):
                if not self._test_and_split(t0, h):
                    break
        self.history.append((self.ids.copy(), self.M.copy()))

    # -- the loop --------------------------------------------------------------------
    def go(self):
        t, k, nt = self.t, 0, len(self.t)
        while k < nt - 1:
            K = self._segment(k)
            if k > 0 and self.opts.test != "none":
                self._test_and_split(float(t[k]), self._horizon(k, K))
            h = (t[k + K] - t[k]) / K
            try:
                X = self._integrate(float(t[k]), h, K)
            except RuntimeError as exc:
                last = str(exc).strip().splitlines()[-1] if str(exc).strip() else ""
                return Status.INTEGRATOR_FAILED, (
                    f"CVODES failed between t = {t[k]:g} and t = {t[k + K]:g} propagating {len(self.ids)} mixture "
                    f"components (last output time reached: t = {t[k]:g}); likely cause: a component's sigma "
                    f"points reached a singularity of the model or its covariance lost definiteness (try a "
                    f"smaller threshold or a larger max_components). CasADi said: {last}"
                )
            for j in range(K):
                Mj = X[:, j].reshape(self.M.shape, order="F")
                self.history.append((self.ids.copy(), Mj))
            self.M = self.history[-1][1].copy()
            if not np.all(np.isfinite(self.M)):
                self.history.pop()
                return Status.INTEGRATOR_FAILED, f"the component moments became non-finite before t = {t[k + K]:g}"
            if self.opts.merge is not None:
                self._merge(float(t[k + K]))
            k += K
        return Status.SUCCESS, ""

    def _segment(self, k: int) -> int:
        """Output intervals integrated in one call from `t[k]`: `check_every`, fewer at the
        end of the grid or where the spacing is not uniform."""
        t = self.t
        K = min(self.opts.check_every, len(t) - 1 - k)
        dt = np.diff(t[k : k + K + 1])
        if K > 1 and np.ptp(dt) > 1e-9 * abs(dt).max():
            K = 1
        return K

    def _horizon(self, k: int, K: int) -> float:
        return float(self.opts.horizon) if self.opts.horizon is not None else float(self.t[k + K] - self.t[k])

    def _integrate(self, t0: float, h: float, K: int) -> np.ndarray:
        N = len(self.ids)
        F = self._stacked(N, K)
        out = F(x0=self.M.ravel(order="F"), p=np.concatenate([self.pvec, [t0, h]]))["xf"]
        return np.asarray(out, float).reshape(-1, K)

    def _stacked(self, N: int, K: int):
        r"""CVODES over $\tau \in [0, K]$ ($t = t_0 + h\tau$) for `N` stacked components,
        outputs at $\tau = 1, \dots, K$; cached in `system.cache` per `(N, K, solver)`."""
        system = self.system
        return system.cache.integrator(
            ("mixture", N, K, self.solver),
            lambda: integrator("mixture", system.rhs, self.solver, [float(j) for j in range(1, K + 1)], t0=0.0,
                               scaled=True, columns=N, cache=system.cache.compiled),
        )

    # -- test and split --------------------------------------------------------------
    def _measure(self, t0: float, horizon: float):
        r"""Per active component: the nonlinearity index $\nu$ `(N,)` and split direction `(N, n)`."""
        mean, cov, _ = self.system.unpack(self.M)
        S = nu_dir = None
        if self.flow is not None:
            nu_dir, S = self.flow.curvature(mean, cov, t0, horizon, self.pvec)
        if self.opts.test == "entropy":
            nu = self.entropy.index(t0, self.M, self.pvec, horizon)
        else:
            nu = nu_dir.max(axis=1)
        if S is None:
            S = principal_directions(cov)
        pick = np.argmax(nu_dir, axis=1) if self.opts.direction == "curvature" else np.zeros(len(nu), int)
        return nu, S[np.arange(len(nu)), :, pick]

    def _test_and_split(self, t0: float, horizon: float) -> bool:
        """Split the components whose index exceeds the threshold, worst first, within the cap;
        True if any was split."""
        room = self.opts.max_components - len(self.ids)
        pieces = self.opts.split
        if room < pieces - 1:
            return False
        nu, dirs = self._measure(t0, horizon)
        if nu.size:
            self.max_index = max(self.max_index, float(np.max(nu)))
        # worst first by weight x index: a component's share of the mixture's error
        w = np.asarray(self.weight)[self.ids]
        order = [int(i) for i in np.argsort(-(w * nu)) if nu[i] > self.opts.threshold]
        chosen = order[: room // (pieces - 1)]
        if not chosen:
            return False
        keep = np.setdiff1d(np.arange(len(self.ids)), chosen)
        new_ids, new_cols = [self.ids[keep]], [self.M[:, keep]]
        mean, cov, _ = self.system.unpack(self.M)
        for i in chosen:
            a, means, covs = split_gaussian(mean[i], cov[i], dirs[i], pieces)
            cols = self._children(self.M[:, i], a, means, covs)
            w = self.weight[self.ids[i]]
            new_ids.append(np.array([self._new(w * aj, t0, self.ids[i]) for aj in a]))
            new_cols.append(cols)
        self.ids = np.concatenate(new_ids)
        self.M = np.hstack(new_cols)
        self.split_times.append(t0)
        return True

    def _children(self, parent: np.ndarray, a, means, covs) -> np.ndarray:
        r"""Packed moments of the pieces of a split: the Gaussian initial maps at the pieces'
        means and covariances, then each invariant's $\mathbb{E}[U]$ shifted and
        $\operatorname{Var} U$ offset by the parent's departure from those Gaussian values, so
        that the pieces' mixture keeps the parent's tracked $\mathbb{E}[U]$ and
        $\operatorname{Var} U$ exactly; integrals (quadratures) are inherited."""
        C = self._initial_moments(means, covs)
        for u in range(self.n_inv):
            ie, iv = self.base + 2 * u, self.base + 2 * u + 1
            e_p, v_p = parent[ie], parent[iv]
            e = C[ie] + (e_p - a @ C[ie])
            dv = v_p - a @ (C[iv] + (e - e_p) ** 2)
            C[ie], C[iv] = e, np.maximum(C[iv] + dv, 0.0)
        q = self.base + 2 * self.n_inv
        C[q:] = parent[q:, None]
        return C

    def _merge(self, t0: float) -> None:
        r"""Merge near-duplicate pairs, moment-preserving: components $i, j$ whose means are
        closer than `merge` in the metric $(P_i + P_j)^{-1}$ and whose covariances differ by
        less than `merge` relative to $\|P_i + P_j\|_F$, closest pairs first, each
        component in at most one merge per test time."""
        tol = float(self.opts.merge)
        N = len(self.ids)
        if N < 2:
            return
        mean, cov, _ = self.system.unpack(self.M)
        iu, ju = np.triu_indices(N, 1)
        S = cov[iu] + cov[ju]
        d = mean[iu] - mean[ju]
        scale = np.einsum("kii->k", S)[:, None, None]
        Sn = S / scale + 1e-12 * np.eye(self.n)
        quad = np.einsum("ki,ki->k", d, np.linalg.solve(Sn, d[..., None])[..., 0]) / scale[:, 0, 0]
        dist = np.sqrt(np.maximum(quad, 0.0))
        diff = np.linalg.norm((cov[iu] - cov[ju]).reshape(len(iu), -1), axis=1)
        rel = diff / np.linalg.norm(S.reshape(len(iu), -1), axis=1)
        close = np.flatnonzero((dist < tol) & (rel < tol))
        if close.size == 0:
            return
        used = np.zeros(N, bool)
        new_ids, cols = [], []
        for c in close[np.argsort(dist[close])]:
            i, j = iu[c], ju[c]
            if used[i] or used[j]:
                continue
            used[i] = used[j] = True
            wi, wj = self.weight[self.ids[i]], self.weight[self.ids[j]]
            cols.append(self._combine(np.array([wi, wj]) / (wi + wj), self.M[:, [i, j]]))
            new_ids.append(self._new(wi + wj, t0, -2))
        keep = np.flatnonzero(~used)
        self.ids = np.concatenate([self.ids[keep], np.array(new_ids)])
        self.M = np.hstack([self.M[:, keep], np.column_stack(cols)])

    def _combine(self, a: np.ndarray, M: np.ndarray) -> np.ndarray:
        r"""Packed moments of one Gaussian with the mean, covariance, $\mathbb{E}[U]$,
        $\operatorname{Var} U$ and integrals of the mixture with weights $a_j$ of the columns of `M`."""
        mean, cov, inv = self.system.unpack(M)
        m, P = total_mean_cov(a, mean[None], cov[None])
        out = (M @ a).copy()
        out[: self.n] = m[0]
        for k, (i, j) in enumerate(triu_indices(self.n)):
            out[self.n + k] = P[0, i, j]
        for u, (e, v) in enumerate(inv.values()):
            em, vm = total_mean_var(a, e[None], v[None])
            out[self.base + 2 * u], out[self.base + 2 * u + 1] = em[0], vm[0]
        return out

    # -- the result --------------------------------------------------------------------
    def result(self, status, message, seconds) -> Run:
        """The mixture's moments at the output times reached (laws of total expectation and
        covariance over the live components), its components and its metadata."""
        system, n = self.system, self.n
        nt = len(self.history)
        t = self.t[:nt]
        K = len(self.weight)
        w_all = np.asarray(self.weight)
        cmean = np.full((K, nt, n), np.nan)
        ccov = np.full((K, nt, n, n), np.nan)
        mean = np.empty((nt, n))
        cov = np.empty((nt, n, n))
        names = system.invariant_names
        e_inv = {u: np.empty(nt) for u in names}
        v_inv = {u: np.empty(nt) for u in names}
        counts = np.empty(nt, int)
        for k, (ids, M) in enumerate(self.history):
            mu, P, inv = system.unpack(M)
            cmean[ids, k] = mu
            ccov[ids, k] = P
            w = w_all[ids]
            m1, P1 = total_mean_cov(w, mu[None], P[None])
            mean[k], cov[k] = m1[0], P1[0]
            for u in names:
                e, v = total_mean_var(w, inv[u][0][None], inv[u][1][None])
                e_inv[u][k], v_inv[u][k] = e[0], v[0]
            counts[k] = len(ids)
        invariants = {u: InvariantMoments(e_inv[u], v_inv[u], v_inv[u] + e_inv[u] ** 2) for u in names}
        comps = MixtureComponents(
            weight=w_all, mean=cmean, cov=ccov, born=np.asarray(self.born), parent=np.asarray(self.parent, int),
            split_times=np.asarray(sorted(set(self.split_times)), float),
        )
        meta = {
            "mixture": {
                "components": int(counts[-1]),
                "max_components_reached": int(counts.max()),
                "splits": len(self.split_times),
                "largest_index": self.max_index,
                "weights_constant": True,
                "derived_outputs": "not computed for a mixture" if system.sde.derived else "none",
                "seconds": seconds,
            },
        }
        run = Run(t, mean, cov, invariants, status, message, components=comps, meta=meta)
        if status == Status.SUCCESS:
            bad = first_not_psd(cov, self.solver.atol, self.solver.rtol)
            if bad is not None:
                run.status, run.warning = Status.COVARIANCE_NOT_PSD, CovarianceNotPSDWarning
                run.message = (
                    f"the mixture covariance lost positive semi-definiteness at t = {t[bad[0]]:g} (smallest "
                    f"eigenvalue {bad[1]:.3g}): a component's closure failed; try a smaller threshold"
                )
        return run
