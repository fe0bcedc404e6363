r"""Adaptive Gaussian-mixture propagation: all components in one CVODES call per interval.

The density is approximated by

$$
p(x, t) \approx \sum_i w_i\,N\big(x;\ \mu_i(t), P_i(t)\big).
$$

Each component follows the Gaussian-closure moment ODE of the one shared
[`MomentSystem`][casmom.moments.system.MomentSystem] (mean, covariance, per invariant
$\mathbb{E}_i[U]$ and $\operatorname{Var}_i U$); the $N$ components are stacked into one state
of shape `(size, N)` whose right-hand side is the system's `rhs` mapped over the columns,
integrated by CVODES from one test time to the next (stopping at the output times between).

**Test times come from the model, not from the output grid.** At a test time $t$ the
fastest local rate $\rho$ of the flow at the components' points sets the look-ahead
$H = \beta/\rho$, and the next test comes after $\min(H/m,\ c/\bar r)$, $\bar r$ the
components' mean relative growth rate
([`MixtureSettings`][casmom.closures.mixture.MixtureSettings]). The output times only say
where the moments are recorded: the same components, splits and merges, hence the same
answer (to the integration tolerance), whatever grid the user asks for. Between two test
times CVODES stops at each output time in between; that restart is the only effect of the
grid.

At every test time, for all components at once (one flow probe for the components and the
candidate merges):

1. the noise each component will gather over $H$ is added to its covariance (the
   Lyapunov integral $W$ of its linearization) and the curvature index $\nu$ of the flow
   over $H$ is measured on that spread
   ([`casmom.mixture.nonlinearity`][casmom.mixture.nonlinearity]);
2. a component's share of the closure error is $e_i = w_i L_i \nu_i^2$: the closure's
   error is second order in the index, and moves the mixture's covariance in proportion to
   the component's leverage $L_i$ on it (its share of the second moments per unit weight:
   a light component far out weighs on the variances);
3. **merge** ([`casmom.mixture.merges`][casmom.mixture.merges]): neighbours whose Runnalls
   cost per unit weight is below `merge_cost` merge, moment-preserving: the noise has made
   them redundant (the mixture's Kullback-Leibler divergence from its merged self is at most
   that cost times the weight merged, and the Fokker-Planck evolution never increases it);
4. **split** ([`casmom.mixture.splits`][casmom.mixture.splits]): components with
   $\nu > $ `threshold` whose own covariance holds at least `own_share` of the spread along
   the split direction, largest $e_i$ first (at most a quarter of the budget per test), along
   their most bent direction. Free room is used first; then the cheapest merges of the
   other components (Runnalls cost below `room_cost`) pay for the most valuable splits,
   while each pair of merges costs less error (the growth of $\sum e$ it causes) than the
   split it makes room for gains ($e_i (1 - s^2)$): the budget is recycled from where the
   noise has blurred the structure to where the flow bends it. At the initial time split
   children are tested again, up to `passes`.

Weights are constant between splits and merges: the component ODEs transport each
Gaussian with its own closed dynamics and the weights are not re-fitted to the
Fokker-Planck equation (the usual choice of DeMars 2013 and of Kulik & LeGrand 2024; an
after-the-fact re-fit of the weights was measured not to help, issue 22). Splits and merges
preserve the mixture's mean and covariance (and its tracked $\mathbb{E}[U]$,
$\operatorname{Var} U$) exactly; for a linear SDE each component's moments are exact, so the
mixture's are exact for any splits and merges.
"""

from __future__ import annotations

import time as _time
import warnings

import numpy as np

from ..checks import check_memory
from ..closures.mixture import Mixture
from ..moments.system import triu_indices
from ..progress import Progress
from ..solution import Run
from ..solver import BufferedCall, integrator
from ..status import Status
from .compiled import components_solver
from .history import mixture_run
from .merges import candidate_pairs, disjoint_cheapest, merged, runnalls_cost
from .nonlinearity import (
    EntropyProbe,
    FlowProbe,
    LinearProbe,
    _padded,
    bucket,
    chunk_count,
    flow_points,
    principal_directions,
)
from .splits import SPLITS, split_gaussian
from .state import inverse_form, leverage

__all__ = ["propagate_mixture"]

#: A run whose pace projects more tests than this over its span is warned about once
#: (`_Mixture.check_pace`, every `PACE_EVERY` tests): the benchmark's Duffing takes about 1200
#: tests in some 15 s, so this is an hour or more. Seen on an initial spread that reaches where
#: the drift is fast: Duffing from N((2, 0), 10^6 I) tests every 2·10^-7 time units.
MANY_TESTS = 200_000
PACE_EVERY = 100

#: Vectors of its state size that CVODES (Adams, order up to 12) and the mapped right-hand
#: side keep per integrator: the memory check's per-component cost.
_CVODES_VECTORS = 32


def propagate_mixture(system, inputs, solver) -> Run:
    """The propagator of the mixture closure (`Closure.propagator == 'mixture'`): the
    components of the initial state, tested, split and merged at times the model sets
    (module docstring); called by [`casmom.propagate`][casmom.propagate.propagate].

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
        The mixture's moments and its `components`; a CVODES failure (of the components or
        of the probes) returns the moments up to the last output time reached with
        `status='integrator_failed'` (the caller raises or warns).

    Raises
    ------
    MemoryBudgetError
        Before any work, when the budget's components do not fit in memory.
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
    # the one-off build (the probes' and components' compilation, worth_compiling; cached on
    # disk) is not the method's cost: a budget does not pay for it, or a first solve in an empty
    # cache would get less done than every later one
    run.build_seconds = _time.perf_counter() - started
    # a budgeted solve (the error estimate's refinement, a try of closure='auto') stops at its
    # deadline; the refinement needs only the moments, not the component history
    run.deadline = None if inputs.deadline is None else inputs.deadline + run.build_seconds
    run.keep_components = inputs.history
    run.check_budget(len(init.weights))
    # a mixture can take minutes: a bar on a terminal once it has run half a second (casmom.progress)
    with Progress(float(t[-1] - t[0]), desc=f"mixture ({opts.max_components})", unit="s") as bar:
        def report(t_reached: float) -> None:
            bar.set(t_reached - float(t[0]))
            bar.describe(f"{len(run.ids)} components")

        run.progress = report
        try:
            run.start(init)
            status, message = run.go()
        except _ProbeFailed as exc:
            status, message = Status.INTEGRATOR_FAILED, str(exc)
    return run.result(status, message, _time.perf_counter() - started)


class _ProbeFailed(RuntimeError):
    """A CVODES failure inside the mixture's own probes (flow, noise), as a message."""


class _Mixture:
    """The state of one mixture propagation: active components and their history."""

    def __init__(self, system, opts: Mixture, solver, pvec, t):
        self.system, self.opts, self.solver, self.pvec, self.t = system, opts, solver, pvec, t
        self.n = system.n
        self.cfg = opts.settings(self.n)
        self.base = self.n + self.n * (self.n + 1) // 2
        self.n_inv = len(system.invariant_names)
        self.testing = opts.test != "none"
        cache = system.cache
        linear = ("mixture_linear", solver.compiled)
        self.linear = cache.integrator(linear, lambda: LinearProbe(system, solver)) if self.testing else None
        self.flow = FlowProbe(system, solver) if self.testing else None
        self.H = None  # the look-ahead of the last test
        self.entropy = EntropyProbe(system) if opts.test == "entropy" else None
        self.stack_solver = components_solver(system, solver)
        self._stack = system.cache.integrator(("mixture_stacked", self.stack_solver), dict)
        self._calls: dict = {}  # this run's buffered calls of the shared integrators, per column count
        self._initial_calls: dict = {}  # and of the initial map
        self.weight = np.zeros(0)
        self.born = np.zeros(0)
        self.parent = np.zeros(0, int)
        self.split_times: list[float] = []
        self.merge_times: list[float] = []
        self.history: list[tuple[np.ndarray, np.ndarray]] = []
        self.max_index = 0.0
        self.max_lookahead = 0.0
        self.tests = 0
        self.deadline: float | None = None
        self.build_seconds = 0.0
        self.keep_components = True
        self.merges = 0
        self.warned_slow = False  # check_pace warns once
        self.now = float(t[0])
        #: Called with the time reached after each output time is recorded (a progress bar's
        #: update: `progress(t_reached)`); None: nothing is reported.
        self.progress = None

    # -- the budget ------------------------------------------------------------------------
    def check_budget(self, initial: int) -> None:
        """Refuse, before any work, a budget whose components do not fit in memory: the
        stacked state and CVODES' vectors, the probes' points and the recorded history of the
        cap's components at every output time."""
        N = max(self.cfg.max_components, initial)
        size, nt, n = self.system.size, len(self.t), self.n
        check_memory(
            {
                "CVODES state of the components": 8 * _CVODES_VECTORS * size * bucket(N),
                "probes": 8 * _CVODES_VECTORS * flow_points(n) * n * bucket(N) if self.testing else 0,
                "history at the output times": 8 * nt * N * (size + n + n * n),
            },
            None,
            who=f"the Gaussian mixture of {N} components of {self.system.sde.name!r} over {nt} output times",
            fix="pass a smaller Mixture(max_components=...) or fewer output times",
        )

    # -- components --------------------------------------------------------------------
    def _new(self, w, born: float, parent) -> np.ndarray:
        """Ids of new components of weights `w (k,)` born at `born` from `parent` (`(k,)` or a scalar)."""
        w = np.atleast_1d(np.asarray(w, float))
        first = self.weight.size
        self.weight = np.concatenate([self.weight, w])
        self.born = np.concatenate([self.born, np.full(w.size, float(born))])
        self.parent = np.concatenate([self.parent, np.broadcast_to(np.asarray(parent, int), w.shape)])
        return np.arange(first, first + w.size)

    def _initial_moments(self, means, covs) -> np.ndarray:
        """Packed moments `(size, k)` of the Gaussians `means (k, n)`, `covs (k, n, n)`: the
        system's initial map over a bucket of columns (the extra ones repeat the first)."""
        k = means.shape[0]
        if k == 0:
            return np.zeros((self.system.size, 0))
        K = chunk_count(k, 1)
        if K not in self._initial_calls:
            mapped = self.system.initial.map(K, [False, False, True], [False])  # p shared by every column
            self._initial_calls[K] = BufferedCall(mapped, [0, 1, 2], [0])
        pad = np.zeros(K, int)
        pad[:k] = np.arange(k)
        out, = self._initial_calls[K](means[pad].T, np.hstack(list(covs[pad])), self.pvec)
        return out[:, :k]

    def start(self, init) -> None:
        t0 = float(self.t[0])
        self.M = self._initial_moments(init.means, init.covs)
        if not np.all(np.isfinite(self.M)):
            raise ValueError(
                f"the initial moments of {self.system.sde.name!r} are NaN or inf for the initial state: the model "
                f"is singular at a component's mean or at its sigma points; start away from it"
            )
        self.ids = self._new(init.weights, t0, -1)
        self.history.append((self.ids.copy(), self.M.copy()))
        self.step = self._test(t0, self.cfg.passes) if self.testing else float(self.t[-1] - t0)

    # -- the loop ------------------------------------------------------------------------
    def go(self):
        t = self.t
        t_end = float(t[-1])
        k = 1  # the next output time
        while k < len(t):
            t_test = min(self.now + self.step, t_end)
            if t_end - t_test < 1e-9 * max(abs(t_end), self.step):
                t_test = t_end
            # to each output time before the next test, then to the test time
            while k < len(t) and t[k] <= t_test * (1 + 1e-14) + 1e-300:
                failed = self._advance(float(t[k]))
                if failed:
                    return Status.INTEGRATOR_FAILED, failed
                self.history.append((self.ids.copy(), self.M.copy()))
                if self.progress is not None:
                    self.progress(float(t[k]))
                if self.deadline is not None and _time.perf_counter() > self.deadline and k < len(t) - 1:
                    return Status.INTEGRATOR_FAILED, f"the mixture stopped at t = {t[k]:g}: budget"
                k += 1
            if self.now < t_test:
                failed = self._advance(t_test)
                if failed:
                    return Status.INTEGRATOR_FAILED, failed
            if k < len(t) and self.testing:
                self.step = self._test(self.now)
                if self.tests % PACE_EVERY == 0:
                    self.check_pace()
        return Status.SUCCESS, ""

    def check_pace(self) -> None:
        """Warn once when the tests so far, over the share of the span they covered, project more
        than `MANY_TESTS`: a run of hours should say so at its start, not only on a terminal's
        progress bar."""
        t0, span = float(self.t[0]), float(self.t[-1] - self.t[0])
        done = (self.now - t0) / span
        if self.warned_slow or self.tests < done * MANY_TESTS:
            return
        self.warned_slow = True
        projected = self.tests / max(done, 1e-300)
        warnings.warn(
            f"the Gaussian mixture of {self.system.sde.name!r} has made {self.tests} tests in {self.now - t0:.3g} of "
            f"the run's {span:g} time units (the latest {self.step:.3g} apart, after a look-ahead of {self.H:.3g}: "
            f"the flow's fastest rate at the components' points); at this pace the run takes about {projected:.2g} "
            f"tests, hours. The components reach where the drift is fast: a narrower initial state or a shorter "
            f"span gives an answer sooner",
            RuntimeWarning, stacklevel=2,
        )

    def _advance(self, t1: float) -> str | None:
        """Integrate every component from `self.now` to `t1` in one CVODES call; a message on failure."""
        t0 = self.now
        N = len(self.ids)
        K = chunk_count(N, 1)  # one column per component up to 4, else a bucket
        F = self._stacked(K)
        try:
            out, = F(_padded(self.M, K), np.concatenate([self.pvec, [t0, t1 - t0]]))
        except RuntimeError as exc:
            last = str(exc).strip().splitlines()[-1] if str(exc).strip() else ""
            return (
                f"CVODES failed between t = {t0:g} and t = {t1:g} propagating {N} mixture components (last "
                f"output time reached: t = {self.t[len(self.history) - 1]:g}); likely cause: a component's sigma "
                f"points reached a singularity of the model or its covariance lost definiteness (try a larger "
                f"Mixture(max_components=...)). CasADi said: {last}"
            )
        M = out.reshape(-1, K, order="F")[:, :N]
        if not np.all(np.isfinite(M)):
            return f"the component moments became non-finite between t = {t0:g} and t = {t1:g}"
        self.M, self.now = M, t1
        return None

    def _stacked(self, K: int) -> BufferedCall:
        r"""CVODES over $\tau \in [0, 1]$ ($t = t_0 + h\tau$) for `K` stacked components, kept
        per bucket of component counts, `(x0, p) -> xf`: the integrators are the system's
        (shared), their buffered calls this run's."""
        if K not in self._calls:
            if K not in self._stack:
                self._stack[K] = integrator("mixture", self.system.rhs, self.stack_solver, [1.0], t0=0.0, scaled=True,
                                            columns=K, cache=self.system.cache.compiled)
            self._calls[K] = BufferedCall(self._stack[K], ["x0", "p"], ["xf"])
        return self._calls[K]

    # -- the probes ----------------------------------------------------------------------
    def _probe(self, what: str, fn, *args):
        try:
            return fn(*args)
        except RuntimeError as exc:
            last = str(exc).strip().splitlines()[-1] if str(exc).strip() else ""
            raise _ProbeFailed(
                f"CVODES failed in the mixture's {what} probe at t = {self.now:g} ({len(self.ids)} components; "
                f"last output time reached: t = {self.t[len(self.history) - 1]:g}); likely cause: the noise-free "
                f"flow of a component's points leaves the model's domain within the look-ahead. CasADi said: {last}"
            ) from None

    def _horizon(self, t0: float, mean, cov, w):
        r"""The look-ahead $H = \beta / \rho$, the interval to the next test and $A$, $D$ at the
        means.

        $\rho = \max_i \rho_i$ over the components' local rates $\rho_i$, taken at the points
        of the spread they will have over the look-ahead, $P + W(H)$ ($H$ of the
        previous test; at the first, the fixed point $H = \beta/\rho(P + W(H))$ by damped
        steps from $\beta/\rho(P)$: a spread the noise will make wide sees the faster rates out
        there). The interval is $\min(H / m,\ c / \bar r)$, $\bar r = \sum_i w_i r_i$ with the
        components' own rates $r_i = \|P_i^{-1/2} \dot P_i P_i^{-1/2}\|_2$ (linearized:
        $\dot P = AP + PA^\top + D$): a component that the noise grows fast relative to its size
        is tested again soon. The rest of the grid when nothing moves at all, and never more
        than the whole run's span $T$: where the rates are tiny but not zero (the two-body
        problem in equinoctial elements, whose drift's Jacobian is nilpotent: $\beta/\rho$ = 156
        time units in a 10-unit run) a longer look-ahead only integrates, at every test, a
        flow nothing asks for. Below $T$ (every oscillator, the rigid body) nothing changes."""
        cfg = self.cfg
        rest = max(float(self.t[-1]) - t0, 1e-12)
        span = float(self.t[-1] - self.t[0])
        wn = w / w.sum()
        A, D = self.linear.at(t0, mean, self.pvec)

        def rate(H):
            P = cov if H is None else cov + self.linear.noise(A, D, H)
            rho, _, _ = self.linear.linearize(t0, mean, P, self.pvec)
            if not np.all(np.isfinite(rho)):
                if H is None:
                    raise _ProbeFailed(f"the drift's Jacobian is not finite at a component's points at t = {t0:g}: "
                                       f"a component reaches outside the model's domain")
                return H / 4  # the spread of this look-ahead leaves the model's domain: look less far
            r = float(rho.max())
            return min(cfg.lookahead / r, span) if r > 0 else rest

        if self.H is None:
            H = rate(None)
            for _ in range(6):
                H_new = np.sqrt(H * rate(H))
                done = abs(H_new - H) <= 0.05 * H
                H = H_new
                if done:
                    break
        else:
            H = rate(self.H)
        Pdot = A @ cov + cov @ np.swapaxes(A, 1, 2) + D
        lam, U = np.linalg.eigh(cov)
        big = lam > lam.max(axis=1, keepdims=True) * 1e-12 + 1e-300
        root = np.where(big, 1.0 / np.sqrt(np.where(big, lam, 1.0)), 0.0)
        Ph = (U * root[:, None, :]) @ np.swapaxes(U, 1, 2)  # P^(-1/2) on P's range
        r = np.abs(np.linalg.eigvalsh(Ph @ Pdot @ Ph)).max(axis=1)
        own = float(wn @ r) if np.all(np.isfinite(r)) else 0.0
        self.H = H
        self.max_lookahead = max(self.max_lookahead, float(H))
        step = H / cfg.tests_per_lookahead
        if own > 0:
            step = min(step, cfg.growth / own)
        return H, step, A, D

    def _measure(self, t0: float, H: float, mean, cov, A=None, D=None):
        r"""For Gaussians `mean (k, n)`, `cov (k, n, n)`: the index $\nu$ `(k,)` on the spread
        each will have over the look-ahead ($P + W(H)$), the split direction `(k, n)` scaled to
        each own covariance ($v^\top P^{-1} v = 1$), and the share of the tested spread along it
        that the own covariance holds (a split removes nothing of the noise to come),
        $u^\top (P + W)^{-1} u \,/\, u^\top P^{-1} u$ `(k,)`; one flow call."""
        if len(mean) == 0:
            return np.zeros(0), np.zeros((0, self.n)), np.zeros(0)
        if A is None:
            A, D = self.linear.at(t0, mean, self.pvec)
        W = self.linear.noise(A, D, H)
        S = principal_directions(cov + W)
        if self.opts.test == "entropy":
            nu = self.entropy.index(t0, self._initial_moments(mean, cov), self.pvec, H)
            pick = np.zeros(len(nu), int)
        else:
            nu_k = self._probe("flow", self.flow.curvature, mean, S, t0, H, self.pvec)
            pick = np.argmax(nu_k, axis=1)
            nu = nu_k[np.arange(len(nu_k)), pick]
        u = S[np.arange(len(nu)), :, pick]  # (k, n), scaled to P + W(H)
        q_own = inverse_form(cov, u)  # u^T P^+ u
        q_next = inverse_form(cov + W, u)
        share = np.where(q_own > 0, q_next / np.where(q_own > 0, q_own, 1.0), 0.0)
        v = u / np.sqrt(np.where(q_own > 0, q_own, 1.0))[:, None]
        return nu, v, share

    # -- test, merge, split ----------------------------------------------------------------
    def _test(self, t0: float, passes: int = 1) -> float:
        r"""Merge and split at `t0` (steps 1-4 of the module docstring), `passes` split
        passes; the time to the next test."""
        cfg = self.cfg
        self.tests += 1
        mean, cov, _ = self.system.unpack(self.M)
        N = len(self.ids)
        w = self.weight[self.ids]
        H, step, A, D = self._horizon(t0, mean, cov, w)
        i, j, b = self._pairs(mean, cov)
        full = N + cfg.pieces - 1 > cfg.max_components
        cand = disjoint_cheapest(i, j, np.where(b < (cfg.room_cost if full else cfg.merge_cost), b, np.inf), N)
        a, c = i[cand], j[cand]
        wm, mm, Pm = merged(w[a], mean[a], cov[a], w[c], mean[c], cov[c])
        Am, Dm = self.linear.at(t0, mm, self.pvec)
        both = self._measure(t0, H, np.concatenate([mean, mm]), np.concatenate([cov, Pm]),
                             np.concatenate([A, Am]), np.concatenate([D, Dm]))
        m, m_new = tuple(x[:N] for x in both), tuple(x[N:] for x in both)
        nu = m[0]
        if nu.size:
            self.max_index = max(self.max_index, float(np.max(nu)))
        lev = leverage(mean, cov, w, np.concatenate([mean, mm]), np.concatenate([cov, Pm]))
        err = w * lev[:N] * nu**2  # each component's share of the closure error
        want = np.flatnonzero((nu > cfg.threshold) & (m[2] >= cfg.own_share))
        want = want[np.argsort(-err[want], kind="stable")]
        # the components this test may split (a quarter of the budget at most) are not merged
        waiting = np.zeros(N, bool)
        waiting[want[: max(cfg.max_components // 4, 1)]] = True
        want = want[waiting[want]]
        ok = ~waiting[a] & ~waiting[c] & np.isfinite(m_new[0])
        free = ok & (b[cand] < cfg.merge_cost)
        slots = cfg.pieces - 1
        room = cfg.max_components - N + int(free.sum())
        # the merges that pay for splits: each merge's loss (the growth of the error share it
        # causes) against the gain of the split it makes room for, cheapest merges for the most
        # valuable splits, while the loss is the smaller
        loss = np.maximum(wm * lev[N:] * m_new[0] ** 2 - err[a] - err[c], 0.0)
        paying = np.flatnonzero(ok & ~free)
        paying = paying[np.argsort(loss[paying], kind="stable")]
        gain = err[want] * (1.0 - SPLITS[cfg.pieces].spread ** 2)
        cost = np.concatenate([np.zeros(max(room, 0)), loss[paying]])
        k = min(want.size, cost.size // slots)
        worth = cost[: k * slots].reshape(k, slots).sum(axis=1) < gain[:k]
        k = k if worth.all() else int(np.argmin(worth))
        extra = max(k * slots - max(room, 0), 0)
        used = np.concatenate([np.flatnonzero(free), paying[:extra]])
        m = self._merge(t0, a[used], c[used], tuple(x[used] for x in m_new), m)
        gone = np.zeros(N, bool)
        gone[a[used]] = gone[c[used]] = True
        position = np.cumsum(~gone) - 1  # positions after the merges (merged ones at the end)
        chosen = position[want[:k]]
        for p in range(passes):
            born = self._split(t0, chosen, m[1])
            if born is None or p == passes - 1:
                break
            keep, children = born
            mean, cov, _ = self.system.unpack(self.M[:, -children:])
            mc = self._measure(t0, H, mean, cov)
            m = tuple(np.concatenate([x[keep], y]) for x, y in zip(m, mc, strict=True))
            nu = m[0]
            w = self.weight[self.ids]
            mean, cov, _ = self.system.unpack(self.M)
            lev = leverage(mean, cov, w, mean, cov)
            want = np.flatnonzero((nu > cfg.threshold) & (m[2] >= cfg.own_share))
            room = cfg.max_components - len(self.ids)
            chosen = want[np.argsort(-(w * lev * nu**2)[want], kind="stable")][: room // slots]
        return step

    def _pairs(self, mean, cov):
        """Candidate merge pairs `(i, j)` (neighbours) and their Runnalls costs per unit weight."""
        i, j = candidate_pairs(mean, cov, self.cfg.neighbours)
        if i.size == 0:
            return i, j, np.zeros(0)
        w = self.weight[self.ids]
        logdet = np.linalg.slogdet(cov)[1]
        return i, j, runnalls_cost(w[i], mean[i], cov[i], w[j], mean[j], cov[j], logdet[i], logdet[j])

    def _merge(self, t0, a, c, m_new, m):
        r"""Merge the pairs `(a, c)` (positions; `m_new` the merged Gaussians' measurement),
        moment-preserving. Returns the measurement `m` of the components after the merges
        (the kept ones in order, then the merged ones)."""
        if a.size == 0:
            return m
        w = self.weight[self.ids]
        wa, wc = w[a], w[c]
        cols = self._combine(wa / (wa + wc), wc / (wa + wc), self.M[:, a], self.M[:, c])
        used = np.zeros(len(self.ids), bool)
        used[a] = used[c] = True
        keep = np.flatnonzero(~used)
        self.ids = np.concatenate([self.ids[keep], self._new(wa + wc, t0, -2)])
        self.M = np.hstack([self.M[:, keep], cols])
        self.merges += a.size
        self.merge_times.append(t0)
        return tuple(np.concatenate([x[keep], y]) for x, y in zip(m, m_new, strict=True))

    def _split(self, t0, chosen, v):
        """Split the components at positions `chosen` along their directions `v (N, n)`: the
        positions of the components kept and the number of children (appended), or None."""
        if chosen.size == 0:
            return None
        pieces = self.cfg.pieces
        keep = np.setdiff1d(np.arange(len(self.ids)), chosen)
        mean, cov, _ = self.system.unpack(self.M[:, chosen])
        a, means, covs = split_gaussian(mean, cov, v[chosen], pieces)
        cols = self._children(self.M[:, chosen], a, means, covs)
        ids = self.ids[chosen]
        new = self._new((self.weight[ids][:, None] * a).ravel(), t0, np.repeat(ids, pieces))
        self.ids = np.concatenate([self.ids[keep], new])
        self.M = np.hstack([self.M[:, keep], cols])
        self.split_times.append(t0)
        return keep, chosen.size * pieces

    def _children(self, parents: np.ndarray, a, means, covs) -> np.ndarray:
        r"""Packed moments of the pieces of splits, `(size, k * pieces)`: the Gaussian initial
        maps at the pieces' means and covariances, then each invariant's $\mathbb{E}[U]$ shifted
        and $\operatorname{Var} U$ offset by the parent's departure from those Gaussian values,
        so that the pieces' mixture keeps the parent's tracked $\mathbb{E}[U]$ and
        $\operatorname{Var} U$ exactly; integrals (quadratures) are inherited."""
        k, pieces, n = means.shape
        C = self._initial_moments(means.reshape(-1, n), covs.reshape(-1, n, n)).reshape(-1, k, pieces)
        for u in range(self.n_inv):
            ie, iv = self.base + 2 * u, self.base + 2 * u + 1
            e_p, v_p = parents[ie][:, None], parents[iv][:, None]
            e = C[ie] + (e_p - C[ie] @ a[:, None])
            dv = v_p - (C[iv] + (e - e_p) ** 2) @ a[:, None]
            C[ie], C[iv] = e, np.maximum(C[iv] + dv, 0.0)
        q = self.base + 2 * self.n_inv
        C[q:] = parents[q:, :, None]
        return C.reshape(C.shape[0], k * pieces)

    def _combine(self, a, c, Ma, Mc) -> np.ndarray:
        r"""Packed moments of the Gaussians with the mean, covariance, $\mathbb{E}[U]$,
        $\operatorname{Var} U$ and integrals of the pairs of columns `Ma`, `Mc` with relative
        weights `a`, `c` (`(k,)` each)."""
        ma, Pa, inv_a = self.system.unpack(Ma)
        mc, Pc, inv_c = self.system.unpack(Mc)
        _, m, P = merged(a, ma, Pa, c, mc, Pc)
        out = Ma * a + Mc * c
        out[: self.n] = m.T
        for k, (i, j) in enumerate(triu_indices(self.n)):
            out[self.n + k] = P[:, i, j]
        for u, name in enumerate(self.system.invariant_names):
            (ea, va), (ec, vc) = inv_a[name], inv_c[name]
            e = a * ea + c * ec
            out[self.base + 2 * u] = e
            out[self.base + 2 * u + 1] = a * (va + (ea - e) ** 2) + c * (vc + (ec - e) ** 2)
        return out

    # -- the result ----------------------------------------------------------------------
    def result(self, status, message, seconds) -> Run:
        """The mixture's moments, components and metadata (`casmom.mixture.history.mixture_run`)."""
        return mixture_run(self, status, message, seconds)
