"""Propagate a moment system over a user time grid: the driver.

[`propagate`][casmom.propagate.propagate] parses its inputs once ([`Inputs`][casmom.propagate.Inputs]),
hands them to the closure's propagator (`Closure.propagator`: the moment ODE's one CVODES solve,
[`solve_ode`][casmom.propagate.solve_ode], or the Gaussian mixture's
[`casmom.mixture.propagate.propagate_mixture`][casmom.mixture.propagate.propagate_mixture]), estimates the closure's
error ([`casmom.estimate`][casmom.estimate]) and builds the one
[`Solution`][casmom.solution.Solution], with one policy for warnings and failures.

One ODE solve is three CasADi calls (`_Plan`): start checks, integration, per-output tests
([`casmom.realizability`][casmom.realizability]); what fails there is redone by the slow path,
which gives the exact diagnosis ([`casmom.failure`][casmom.failure]).
"""

from __future__ import annotations

import functools
import time
import warnings
from collections.abc import Mapping
from dataclasses import asdict

import casadi as ca
import numpy as np

from .checks import Inputs, parse_inputs
from .closures import Closure, resolve_closure
from .codegen.compiler import compiled_function
from .estimate import MODES, auto
from .estimate import error_estimate as estimate_error
from .failure import check_start, diagnose, domain_message, localize, not_realizable_message, start_function
from .mixture.propagate import propagate_mixture
from .moments import MomentSystem
from .realizability import (
    CASADI,
    PSD_MAX_N,
    covariance_entries,
    covariance_passes,
    first_not_psd,
    first_outside_domain,
    moment_matrix_entries,
    moment_matrix_passes,
    psd_fast,
    realizable_sx,
    selection_index,
)
from .sde import SDE
from .solution import InvariantMoments, Run, Solution
from .solver import Cvodes, captured_printout, compiled_when_it_pays, integrator, system_and_solver
from .status import (
    ClosureErrorWarning,
    CovarianceNotPSDWarning,
    IntegrationError,
    NotRealizableWarning,
    Status,
)
from .versions import versions

__all__ = [
    "propagate",
    "solve_ode",
    "initial_moments",
    "system_and_solver",
    "Inputs",
    "parse_inputs",
    # re-exported: the result vocabulary every caller of propagate meets
    "Cvodes",
    "IntegrationError",
    "CovarianceNotPSDWarning",
    "NotRealizableWarning",
    "ClosureErrorWarning",
]


def initial_moments(system: MomentSystem, mean0, cov0, params: Mapping | None = None) -> np.ndarray:
    r"""The packed initial moment vector `m0` for $X_0 \sim N(\mu_0, \Sigma_0)$ (`mean0`, `cov0`)."""
    values = system.sde.resolve_params(params)
    mean0, cov0 = system.sde.initial_state(mean0, cov0)
    return system.initial(mean0, cov0, system.sde.flat_params(values)).full().ravel()


# -- one ODE solve ---------------------------------------------------------------------------
class _Plan:
    """Everything an ODE solve on one (system, time grid, solver) reuses: three CasADi Functions
    called through preallocated buffers on numpy memory -- the start ``(t0, mean0, cov0, p) ->
    (m0, flags (4))`` (``Q(t0)`` ok, ``cov0`` ok, ``m0`` and ``d/dt m(t0)`` finite: sufficient
    conditions of the exact checks), the integrator ``(m0, p) -> M (size, nt)`` (the transposed
    view of the array CVODES writes, no copy) and the per-output tests ``M -> (real (nt,), psd)``
    (the closure's realizability test; every covariance passing
    [`covariance_passes`][casmom.realizability.covariance_passes], for ``n <= PSD_MAX_N``),
    vectorized over the output times inside CasADi.  Three calls, not one composite Function:
    a composite copies ``M`` from its work vector, the integrator's buffer writes it in place.
    """

    def __init__(self, system: MomentSystem, t: np.ndarray, solver: Cvodes):
        n, size, nt = system.n, system.size, len(t)
        self.nt, self.n, self.size = nt, n, size
        self.t0 = float(t[0])
        self.realizability = system.closure.realizability(system)
        tri = [(i, j) for j in range(n) for i in range(j + 1)]
        idx = np.empty((n, n), dtype=np.intp)
        for k, (i, j) in enumerate(tri):
            idx[i, j] = idx[j, i] = n + k
        self.cov_index = idx
        self.inv_cols = {u: (n + len(tri) + 2 * k, n + len(tri) + 2 * k + 1)
                         for k, u in enumerate(system.invariant_names)}
        # the output grid includes t0 (CasADi returns x0 there): M comes out whole, no concatenation;
        # the integrator's parameters are (p, g): the growth guard's weights follow p
        rhs_solver = compiled_when_it_pays(system.rhs, solver, system.cache.compiled)
        self.integrator = integrator("moments", system.rhs, rhs_solver, t, cache=system.cache.compiled, guard=True)
        self.n_p = system.sde.param_vector.shape[0]
        self.bound = np.array([0.0 if system.exact else float(solver.max_growth)])
        self.start = start_function(system)  # (t0, mean0, cov0, p, bound) -> (q, m0, rate, flags, g)
        self.start_buf, self.start_run = self.start.buffer()
        self.integ_buf, self.integ_run = self.integrator.buffer()
        self.x0_in, self.p_in = self.integrator.index_in("x0"), self.integrator.index_in("p")
        self.xf_out = self.integrator.index_out("xf")
        self.real_index = None
        self.has_psd = n <= PSD_MAX_N
        names = []
        if self.realizability is not None:
            self.real_index = selection_index(self.realizability.matrix, size)
            names.append("real")
        if self.has_psd:
            names.append("psd")
        M = ca.MX.sym("M", size, nt)
        if solver.compiled and self.realizability is not None:
            # compiled only where the tests cost (a closure's moment matrix): one more library
            # per grid length is not worth the covariance test alone
            outs = self._compiled_tests(system, M, solver)
        else:
            outs = self._tests(M, size, nt, solver.atol, solver.rtol)
        self.out_index = {name: k for k, name in enumerate(names)}
        self.checks = ca.Function("checks", [M], outs, ["M"], names) if outs else None
        if self.checks is not None:
            self.checks_buf, self.checks_run = self.checks.buffer()

    def _tests(self, M, size: int, nt: int, atol, rtol) -> list:
        """The per-output tests on the trajectory ``M (size x nt)`` (MX, or SX with symbolic
        tolerances): ``[real (1 x nt)]`` with a realizability test, then ``[psd (1)]``."""
        outs = []
        if self.realizability is not None and self.real_index is not None:
            N = self.real_index.shape[0]
            outs.append(moment_matrix_passes(moment_matrix_entries(M, self.real_index), N, atol, rtol, CASADI))
        elif self.realizability is not None:
            m = ca.SX.sym("m", size)
            ok = realizable_sx(self.realizability.matrix(m), atol, rtol)
            outs.append(ca.Function("realizable", [m], [ok]).map(nt)(M))
        if self.has_psd:
            outs.append(ca.mmin(covariance_passes(covariance_entries(M, self.cov_index), self.n, atol, rtol, CASADI)))
        return outs

    def _compiled_tests(self, system: MomentSystem, M: ca.MX, solver: Cvodes) -> list:
        """The tests of `_tests` as compiled C (one column written in SX, mapped over the
        ``nt`` columns inside the generated code; the tolerances are inputs), cached per
        system and grid length."""
        key = ("checks", self.nt, self.real_index is not None, self.has_psd)
        cache = system.cache.compiled
        if key not in cache:
            m, tol = ca.SX.sym("m", self.size), ca.SX.sym("tol", 2)
            column = ca.Function("casmom_checks_column", [m, tol], self._tests(m, self.size, 1, tol[0], tol[1]))
            mapped = column.map(self.nt, [False, True], [False] * column.n_out())
            Ms, ts = ca.MX.sym("M", self.size, self.nt), ca.MX.sym("tol", 2)
            r = mapped(Ms, ts)
            f = ca.Function("casmom_checks", [Ms, ts], list(r) if isinstance(r, (list, tuple)) else [r])
            cache[key] = compiled_function(f, "casmom_checks", required=True)
        res = cache[key](M, ca.DM([solver.atol, solver.rtol]))
        res = list(res) if isinstance(res, (list, tuple)) else [res]
        if self.has_psd:
            res[-1] = ca.mmin(res[-1])
        return res

    def __call__(self, mean0: np.ndarray, cov0: np.ndarray, pvec: np.ndarray):
        """``(flags, M, real, psd_ok)``: numpy arrays (``real`` None without a realizability
        test) and whether every output's covariance passed the fast test (False also when it
        did not run: then the caller checks); or ``None`` where CasADi fails (its printout
        collected, not shown: the slow path gives the diagnosis)."""
        flags = np.empty(4)
        m0 = np.empty(self.size)
        MT = np.empty((self.nt, self.size))
        real = np.empty(self.nt) if self.realizability is not None else None
        psd = np.zeros(1)
        t0 = np.array([self.t0])
        mean0 = np.ascontiguousarray(mean0, dtype=float)
        cov0 = np.ascontiguousarray(cov0, dtype=float)  # CasADi reads its transpose: every check is symmetric
        pg = np.empty(self.n_p + self.size)  # (p, g): the start writes the guard's weights g
        pg[: self.n_p] = pvec
        pvec = pg[: self.n_p]
        with captured_printout():  # also serializes the calls: the buffers are shared
            b = self.start_buf
            for k, a in enumerate((t0, mean0, cov0, pvec, self.bound)):
                b.set_arg(k, memoryview(a))
            b.set_res(1, memoryview(m0))
            b.set_res(3, memoryview(flags))
            b.set_res(4, memoryview(pg[self.n_p:]))
            b = self.integ_buf
            b.set_arg(self.x0_in, memoryview(m0))
            b.set_arg(self.p_in, memoryview(pg))
            b.set_res(self.xf_out, memoryview(MT))
            try:
                self.start_run()
                self.integ_run()
            except RuntimeError:
                return None
            if self.start_buf.ret() or b.ret():
                return None
            if self.checks is not None:
                b = self.checks_buf
                b.set_arg(0, memoryview(MT))
                if real is not None:
                    b.set_res(self.out_index["real"], memoryview(real))
                if self.has_psd:
                    b.set_res(self.out_index["psd"], memoryview(psd))
                self.checks_run()
        if real is not None and self.real_index is not None and not np.isfinite(MT).all():
            real = real * np.isfinite(MT).all(axis=1)  # the pivot test passed; a moment is not finite
        return flags, MT.T, real, bool(psd[0] == 1)

    def unpack(self, M: np.ndarray):
        """``mean (nt, n)`` (a view), ``cov (nt, n, n)`` (one gather) and the invariants'
        moments (views but ``E[U^2]``) from ``M (size, nt)``."""
        mean = M[: self.n].T
        cov = M.T[:, self.cov_index]
        inv = {u: InvariantMoments(M[a], M[b], M[b] + M[a] * M[a]) for u, (a, b) in self.inv_cols.items()}
        return mean, cov, inv


def solve_ode(system: MomentSystem, inputs: Inputs, solver: Cvodes) -> Run:
    """The propagator of every closure whose solve is one CVODES integration (`'moment_ode'`):
    the fast path (one CasADi call), the slow path where it reports a problem, and the tests of
    every output (covariance PSD, the closure's realizability and domain).  With
    ``inputs.stepped`` (a budgeted solve: the error estimate's refinement) it steps output
    interval by output interval and stops at ``inputs.deadline``."""
    if inputs.mixture0 is not None:
        raise ValueError(
            f"a GaussianMixture initial state needs a closure that propagates mixtures (closure='mixture' or "
            f"casmom.Mixture(...)); the system was built with {system.closure.spec!r}: pass the SDE with "
            f"closure='mixture', or the mixture's mean and covariance (GaussianMixture.moments())"
        )
    t = inputs.t
    plan = system.cache.integrator((t.tobytes(), solver), lambda: _Plan(system, t, solver))
    out = None if inputs.stepped else plan(inputs.mean0, inputs.cov0, inputs.pvec)
    if out is None or not out[0].all():
        # a start check failed (or CasADi did): the exact checks raise their message here
        mean0, cov0 = system.sde.initial_state(inputs.mean0, inputs.cov0)
        q, m0, rate, _, g = (v.full() for v in start_function(system)(t[0], mean0, cov0, inputs.pvec,
                                                                        plan.bound))
        check_start(system, float(t[0]), mean0, cov0, q, m0.ravel(), rate.ravel())
        pg = np.concatenate([inputs.pvec, g.ravel()])
        if inputs.stepped:
            M, message, status = localize(system, t, m0.ravel(), pg, solver, deadline=inputs.deadline)
            if status != Status.SUCCESS:
                mean, cov, inv = plan.unpack(M)
                return Run(t[: M.shape[1]], mean, cov, inv, status, message, M)
            out = (None, M, None, False)
        elif out is None:
            return diagnose(system, t, m0.ravel(), pg, solver, deadline=inputs.deadline)
    _, M, real, psd_ok = out
    mean, cov, inv = plan.unpack(M)
    run = Run(t, mean, cov, inv, Status.SUCCESS, "", M)
    stop = len(t)
    if real is not None and not real.all():
        k = int(np.flatnonzero(real == 0)[0])
        run.status, run.warning, stop = Status.NOT_REALIZABLE, NotRealizableWarning, k
        run.message = not_realizable_message(system, plan.realizability, M[:, k], t, k, solver)
    if not psd_ok and not psd_fast(M[:, :stop], plan.cov_index, solver.atol, solver.rtol):
        bad = first_not_psd(cov[:stop], solver.atol, solver.rtol)
        if bad is not None:
            k, lam = bad
            if plan.realizability is not None:  # the covariance is part of a closure's realizability test
                run.status, run.warning, stop = Status.NOT_REALIZABLE, NotRealizableWarning, k
                run.message = not_realizable_message(system, plan.realizability, M[:, k], t, k, solver, covariance=lam)
            else:
                run.status, run.warning = Status.COVARIANCE_NOT_PSD, CovarianceNotPSDWarning
                run.message = (
                    f"covariance lost positive semi-definiteness at t = {t[k]:g} (smallest eigenvalue "
                    f"{lam:.3g}); the {system.closure.spec!r} closure is likely inadequate here, or the "
                    f"tolerances too loose for the covariance's scale"
                )
    outside = first_outside_domain(system.closure, t[:stop], mean[:stop], cov[:stop])
    if outside is not None:
        k, msg = outside
        run.status, run.warning, stop = Status.NOT_REALIZABLE, NotRealizableWarning, k
        run.message = domain_message(system, msg, t, k)
    return run.head(stop) if stop < len(t) else run


# -- the propagators ---------------------------------------------------------------------------
#: ``Closure.propagator`` -> ``(system, inputs, solver) -> Run``.
PROPAGATORS = {"moment_ode": solve_ode, "mixture": propagate_mixture}


def run_closure(system: MomentSystem, inputs: Inputs, solver: Cvodes) -> Run:
    """The closure's propagator (`Closure.propagator`) on ``inputs``."""
    name = system.closure.propagator
    if name not in PROPAGATORS:
        raise ValueError(f"the {system.closure.spec!r} closure asks for the propagator {name!r}; known: "
                         f"{sorted(PROPAGATORS)}")
    return PROPAGATORS[name](system, inputs, solver)


# -- the entry point -------------------------------------------------------------------------
def propagate(
    system: MomentSystem | SDE,
    t,
    *,
    mean0,
    cov0,
    params: Mapping[str, object] | None = None,
    closure: Closure | str | None = None,
    solver: Cvodes | None = None,
    raise_on_failure: bool = True,
    error_estimate: bool | Closure | str = True,
    error_threshold: float = 0.05,
    tol: float | None = None,
) -> Solution:
    r"""Integrate the moment ODE of `system` from $X(t_0) \sim N(\mu_0, \Sigma_0)$ over `t`.

    Parameters
    ----------
    system : MomentSystem or SDE
        The closed moment system; an SDE is built into one with `closure`.
    t : array_like
        Increasing 1-D array of output times; `t[0]` is the initial time $t_0$.
    mean0 : array_like or GaussianMixture
        The initial mean $\mu_0$, shape `(n,)`; or a `casmom.mixture.GaussianMixture` (with
        `cov0=None` and `closure='mixture'`).
    cov0 : float or array_like
        The initial covariance $\Sigma_0$: a scalar (times $I$), `(n,)` variances, or an
        `(n, n)` symmetric positive semi-definite matrix.
    params : Mapping, optional
        Parameter values by name; the SDE's defaults fill the rest.
    closure : Closure or str, optional
        Only with an SDE: the closure to build with (default `'gaussian'`). `'mixture'` or
        `casmom.Mixture(...)` propagates an adaptive Gaussian mixture (`casmom.mixture`; the
        solution then carries `components`). `'auto'`: the cheapest method whose certified
        estimate meets `tol` (`casmom.estimate.auto`; `meta['auto']` lists every try), or the
        best one tried with `status='not_certified'`.
    solver : Cvodes, optional
        CVODES options (default `Cvodes()`).
    raise_on_failure : bool
        If CVODES fails, raise `IntegrationError` (holding the partial solution); with
        `False`, return it with `status='integrator_failed'`. Default `True`.
    error_estimate : bool or str or Closure
        `True` (default): `Solution.error`, the certified estimate of `casmom.estimate` --
        the closure's refinement (`Closure.refinement`: `cumulant:K` $\to$ `K+1`, ...) and a
        small seeded Monte Carlo on the same grid, entrywise the larger, within a budget of
        20 times the solve (or 0.5 s); zero, with no second solve, when every moment is
        exact. `'refinement'` skips the sample, `'sampled'` always runs it, `False` skips
        both; a closure or a name (`'mixture'`, `'cumulant:6'`) is the refinement to use
        (docs/error_estimate.md).
    error_threshold : float
        A `ClosureErrorWarning` when the worst estimated relative error of a variance,
        $e_{ii}/\max(\Sigma_{ii}, \Sigma^{\text{refined}}_{ii})$ (and of each $\operatorname{Var} U$:
        `Solution.error.worst_relative_variance`), exceeds it. Default 0.05.
    tol : float, optional
        With `closure='auto'`: the relative error of the state and invariant variances to
        certify (default `error_threshold`).

    Returns
    -------
    Solution
        `mean (nt, n)`, `cov (nt, n, n)`, `invariants[U].mean`, `.var`, `.second_moment`
        `(nt,)`, `error`, the status and the metadata (closure, exactness per equation,
        solver, versions).

    Notes
    -----
    The moment ODE is $\dot m = \mathrm{rhs}(t, m, p)$ with $m = (\mu, \operatorname{triu}\Sigma,
    \mathbb{E}[U], \operatorname{Var} U, \dots)$ (see `casmom.moments.system`). A covariance that
    stops being positive semi-definite gives `status='covariance_not_psd'`, a
    `CovarianceNotPSDWarning` naming the first time, and the solution as computed. A closure
    with a realizability test (cumulant closures: the covariance; from order 4 the moment
    matrix of the monomials of degree $\le 2$) that fails at an output time, or whose moments
    leave the closure's domain (`Closure.check_moments`: the log-normal and gamma closures
    need a positive mean), gives `status='not_realizable'`, a `NotRealizableWarning`, and the
    solution up to the last valid output; an integrator failure preceded by such a violation
    is reported the same way (raised as `IntegrationError` when `raise_on_failure`).

    Examples
    --------
    >>> import numpy as np, casmom
    >>> from casmom.models import rigid_body
    >>> sol = casmom.propagate(rigid_body(), np.linspace(0, 10, 11), mean0=[0.02] * 3, cov0=2e-5)
    >>> sol.success, sol.mean.shape
    (True, (11, 3))
    """
    if isinstance(error_threshold, bool) or not isinstance(error_threshold, (int, float)) or not error_threshold > 0:
        raise ValueError(
            f"error_threshold must be a positive number (a relative error, e.g. 0.05), got {error_threshold!r}"
        )
    if isinstance(closure, str) and closure == "auto":
        return auto(system, t, mean0=mean0, cov0=cov0, params=params, solver=solver, tol=tol or error_threshold,
                    raise_on_failure=raise_on_failure, propagate=propagate)
    if tol is not None:
        raise ValueError(f"tol={tol!r} is for closure='auto'; with a chosen closure use error_threshold=...")
    system, solver = system_and_solver(system, closure, solver, "propagate")
    refinement, mode = None, "both"
    if isinstance(error_estimate, str) and error_estimate in MODES:
        mode, error_estimate = error_estimate, True
    elif not isinstance(error_estimate, bool):
        try:
            refinement = resolve_closure(error_estimate)
        except (TypeError, ValueError) as exc:
            raise TypeError(
                f"error_estimate must be True, False, 'refinement', 'sampled', or the closure to estimate the error "
                f"against (e.g. 'cumulant:6', 'mixture', casmom.Mixture(...)), got {error_estimate!r}: {exc}"
            ) from None
        error_estimate = True
    inputs = parse_inputs(system, t, mean0, cov0, params)
    started = time.perf_counter()
    run = run_closure(system, inputs, solver)
    seconds = time.perf_counter() - started
    meta = {
        **system.static_meta,
        "params": {k: v.tolist() for k, v in inputs.values.items()},
        "mean0": np.asarray(inputs.mean_start, float).tolist(),
        "solver": _solver_meta(solver),
        "versions": versions(),
        **run.meta,
    }
    error = None
    failed = run.status == Status.INTEGRATOR_FAILED or (run.status == Status.NOT_REALIZABLE and run.warning is None)
    if error_estimate and failed:
        meta["error_estimate"] = {"estimator": "none", "note": "not estimated: the solve itself failed"}
    elif error_estimate:
        error, info = estimate_error(system, run, inputs, solver, error_threshold, refinement, solve=run_closure,
                                     solve_seconds=seconds, mode=mode)
        meta["error_estimate"] = info
        if info.get("warning"):
            warnings.warn(info["warning"], ClosureErrorWarning, stacklevel=2)
    sol = Solution.from_run(run, system, inputs.values, meta, error)
    if failed:
        if raise_on_failure:
            raise IntegrationError(run.message, sol)
        warnings.warn(run.message, RuntimeWarning, stacklevel=2)
    elif run.warning is not None:
        warnings.warn(run.message, run.warning, stacklevel=2)
    return sol


@functools.lru_cache(maxsize=64)
def _solver_meta(solver: Cvodes) -> dict:
    return {"name": "cvodes", **asdict(solver)}
