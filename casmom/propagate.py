"""Propagate a moment system with CVODES (through CasADi) over a user time grid."""

from __future__ import annotations

import warnings
from collections.abc import Mapping
from dataclasses import asdict, dataclass
from typing import Literal

import casadi as ca
import numpy as np

from .checks import check_covariance, check_time_grid, cvodes_failure_cause, first_not_psd
from .codegen.compiler import compiled_dae
from .mixture import propagate_mixture, wants_mixture
from .moments import MomentSystem, make_system
from .sde import SDE
from .solution import InvariantMoments, Solution
from .status import Status
from .versions import versions

__all__ = ["Cvodes", "propagate", "IntegrationError", "CovarianceNotPSDWarning", "initial_moments"]


class IntegrationError(RuntimeError):
    """CVODES failed; ``solution`` holds the moments up to the last time reached."""

    def __init__(self, message: str, solution: Solution):
        super().__init__(message)
        self.solution = solution


class CovarianceNotPSDWarning(UserWarning):
    """The propagated covariance lost positive semi-definiteness."""


@dataclass(frozen=True)
class Cvodes:
    """CVODES settings.  ``rtol``/``atol`` are CVODES' relative and absolute tolerances;
    ``method`` is the linear multistep family (``'adams'`` suits these non-stiff moment
    ODEs; ``'bdf'`` stiff ones); ``max_step_size`` 0 means unlimited.  ``compiled=True``
    evaluates the right-hand side (and its Jacobian) as C compiled with the system
    compiler and cached on disk (see :mod:`casmom._compile`), not in CasADi's virtual
    machine."""

    rtol: float = 1e-10
    atol: float = 1e-14
    max_num_steps: int = 100_000
    max_step_size: float = 0.0
    method: Literal["adams", "bdf"] = "adams"
    compiled: bool = False

    def __post_init__(self) -> None:
        if not isinstance(self.compiled, bool):
            raise TypeError(f"Cvodes(compiled=...) must be True or False, got {self.compiled!r}")
        for name in ("rtol", "atol"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and 0 < v < 1):
                raise ValueError(f"Cvodes({name}=...) must be a number in (0, 1), got {v!r}")
        if not (isinstance(self.max_num_steps, int) and self.max_num_steps > 0):
            raise ValueError(f"Cvodes(max_num_steps=...) must be a positive int, got {self.max_num_steps!r}")
        if self.max_step_size < 0:
            raise ValueError(f"Cvodes(max_step_size=...) must be >= 0 (0: unlimited), got {self.max_step_size!r}")
        if self.method not in ("adams", "bdf"):
            raise ValueError(f"Cvodes(method=...) must be 'adams' or 'bdf', got {self.method!r}")

    def options(self) -> dict:
        opts = {
            "reltol": float(self.rtol),
            "abstol": float(self.atol),
            "max_num_steps": int(self.max_num_steps),
            "linear_multistep_method": self.method,
            "disable_internal_warnings": True,
            # A NaN/inf right-hand side (a negative Cholesky pivot at the sigma points, a model
            # singularity) stops CVODES at once instead of shrinking the step until max_num_steps.
            "regularity_check": True,
        }
        if self.max_step_size > 0:
            opts["max_step_size"] = float(self.max_step_size)
        if self.method == "adams":
            opts["nonlinear_solver_iteration"] = "functional"
        return opts




def initial_moments(system: MomentSystem, mean0, cov0, params: Mapping | None = None) -> np.ndarray:
    """The packed initial moment vector ``m0`` for ``X0 ~ N(mean0, cov0)``."""
    values = system.sde.resolve_params(params)
    return _initial_vector(system, mean0, cov0, system.sde.flat_params(values))


def system_and_solver(system, closure, solver, who: str) -> tuple[MomentSystem, Cvodes]:
    """The entry points' shared argument checks: a MomentSystem (built from an SDE with
    ``closure``, default ``'gaussian'``) and a Cvodes solver (default ``Cvodes()``)."""
    if isinstance(system, SDE):
        system = make_system(system, closure or "gaussian")
    elif closure is not None:
        raise ValueError("closure= is only for an SDE; a MomentSystem already has its closure")
    if not isinstance(system, MomentSystem):
        raise TypeError(f"{who} needs a MomentSystem or an SDE, got {type(system).__name__}")
    if who != "propagate" and wants_mixture(system, None):
        raise ValueError(
            f"{who} does not propagate Gaussian mixtures (closure {system.closure.name!r}): it would silently "
            f"give the Gaussian closure of one component; use casmom.propagate(..., closure='mixture') per point, "
            f"or closure='gaussian'"
        )
    solver = Cvodes() if solver is None else solver
    if not isinstance(solver, Cvodes):
        raise TypeError(f"solver must be casmom.Cvodes(...), got {type(solver).__name__}")
    return system, solver


def _initial_vector(system: MomentSystem, mean0, cov0, pvec: np.ndarray) -> np.ndarray:
    mean0, cov0 = system.sde.initial_state(mean0, cov0)
    return system.initial(mean0, cov0, pvec).full().ravel()


def _run_integrator(F: ca.Function, m0: np.ndarray, pvec: np.ndarray, nt: int) -> np.ndarray:
    """``F(x0=m0, p=pvec)['xf']`` as an array ``(size, nt - 1)``, written by CasADi straight
    into numpy memory: converting the DM result costs more than the solve itself
    (about 0.45 ms against 0.3 ms for the paper's case)."""
    buf, run = F.buffer()
    x0 = np.ascontiguousarray(m0, dtype=float)
    p = np.ascontiguousarray(pvec, dtype=float)
    out = np.empty((nt - 1, x0.size))  # row-major (nt-1, size) is CasADi's column-major (size, nt-1)
    buf.set_arg(F.index_in("x0"), memoryview(x0))
    buf.set_arg(F.index_in("p"), memoryview(p))
    buf.set_res(F.index_out("xf"), memoryview(out))
    run()
    if not buf.ret():
        return out.T
    raise RuntimeError(f"integrator returned status {buf.ret()}")


def _integrator(system: MomentSystem, t: np.ndarray, solver: Cvodes) -> ca.Function:
    def build():
        dae = compiled_dae(system.rhs, system.cache.compiled) if solver.compiled else system.dae()
        return ca.integrator("moments", "cvodes", dae, float(t[0]), [float(v) for v in t[1:]], solver.options())

    return system.cache.integrator((t.tobytes(), solver), build)


def _stepper(system: MomentSystem, solver: Cvodes) -> ca.Function:
    """One interval ``[t0, t0 + h]`` as an integrator over ``tau in [0, 1]``, parameters
    ``(p, t0, h)``: lets the failure path find the interval where CVODES stops
    without building one integrator per interval."""
    steppers = system.cache.steppers
    if solver not in steppers:
        if solver.compiled:
            dae = compiled_dae(system.rhs, system.cache.compiled, stepper=True)
        else:
            dae = system.stepper_dae()
        steppers[solver] = ca.integrator("moment_step", "cvodes", dae, 0.0, 1.0, solver.options())
    return steppers[solver]


def _likely_cause(last: np.ndarray, solver: Cvodes, casadi_msg: str) -> str:
    return cvodes_failure_cause(casadi_msg, rtol=solver.rtol, atol=solver.atol,
                                max_num_steps=solver.max_num_steps, last=last)


def propagate(
    system: MomentSystem | SDE,
    t,
    *,
    mean0,
    cov0,
    params: Mapping[str, object] | None = None,
    closure: str | None = None,
    solver: Cvodes | None = None,
    raise_on_failure: bool = True,
) -> Solution:
    """Integrate the moment ODE of ``system`` from ``X(t[0]) ~ N(mean0, cov0)`` over ``t``.

    Parameters
    ----------
    system : MomentSystem, or an SDE (then built with ``closure``, default ``'gaussian'``)
    t : increasing 1-D array of output times (``t[0]`` is the initial time)
    mean0 : (n,) initial mean, or a :class:`casmom.mixture.GaussianMixture` (with
        ``cov0=None`` and ``closure='mixture'``)
    cov0 : scalar, (n,) variances, or (n, n) covariance
    params : parameter values by name (defaults fill the rest)
    closure : for an SDE: a closure name or object; ``'mixture'`` or :class:`casmom.Mixture`
        propagates an adaptive Gaussian mixture (:mod:`casmom.mixture`; the solution then
        carries ``components``)
    solver : :class:`Cvodes` options
    raise_on_failure : raise :class:`IntegrationError` (holding the partial solution)
        if CVODES fails; otherwise return it with ``status='integrator_failed'``.

    Notes
    -----
    A covariance that stops being positive semi-definite gives
    ``status='covariance_not_psd'``, a :class:`CovarianceNotPSDWarning` naming the
    first time, and the solution as computed.
    """
    system, solver = system_and_solver(system, closure, solver, "propagate")
    if wants_mixture(system, mean0):  # closure='mixture' / casmom.Mixture(...): casmom.mixture
        sol = propagate_mixture(system, t, mean0=mean0, cov0=cov0, params=params, solver=solver)
        if sol.status == Status.INTEGRATOR_FAILED:
            if raise_on_failure:
                raise IntegrationError(sol.message, sol)
            warnings.warn(sol.message, RuntimeWarning, stacklevel=2)
        elif sol.status == Status.COVARIANCE_NOT_PSD:
            warnings.warn(sol.message, CovarianceNotPSDWarning, stacklevel=2)
        return sol
    sde = system.sde
    t = check_time_grid(t)
    values = sde.resolve_params(params)
    pvec = sde.flat_params(values)
    m0 = _start(system, float(t[0]), mean0, cov0, pvec)
    meta = {
        **_static_meta(system),
        "params": {k: v.tolist() for k, v in values.items()},
        "mean0": np.asarray(mean0, float).tolist(),
        "solver": {"name": "cvodes", **asdict(solver)},
        "versions": versions(),
    }
    status, message = Status.SUCCESS, ""
    try:
        M = np.column_stack([m0, _run_integrator(_integrator(system, t, solver), m0, pvec, len(t))])
    except RuntimeError as exc:
        M, message = _localize_failure(system, t, m0, pvec, solver, str(exc))
        status = Status.INTEGRATOR_FAILED
    sol = _solution(system, t[: M.shape[1]], M, status, message, meta)
    if status == Status.INTEGRATOR_FAILED:
        if raise_on_failure:
            raise IntegrationError(message, sol)
        warnings.warn(message, RuntimeWarning, stacklevel=2)
        return sol
    bad = first_not_psd(sol.cov, solver.atol, solver.rtol)
    if bad is not None:
        k, lam = bad
        message = (
            f"covariance lost positive semi-definiteness at t = {t[k]:g} (smallest eigenvalue "
            f"{lam:.3g}); the {system.closure.name!r} closure is likely inadequate here, or the "
            f"tolerances too loose for the covariance's scale"
        )
        warnings.warn(message, CovarianceNotPSDWarning, stacklevel=2)
        sol = _solution(system, t, M, Status.COVARIANCE_NOT_PSD, message, meta)
    return sol


def _localize_failure(system, t, m0, pvec, solver, casadi_msg):
    step = _stepper(system, solver)
    cols = [m0]
    m = m0
    for k in range(len(t) - 1):
        try:
            m = np.array(step(x0=m, p=np.concatenate([pvec, [t[k], t[k + 1] - t[k]]]))["xf"]).ravel()
        except RuntimeError as exc:
            casadi_msg = str(exc).strip().splitlines()[-1] if str(exc).strip() else casadi_msg
            cause = _closure_cause(system, t, k, cols[-1], pvec, step) or _likely_cause(m, solver, casadi_msg)
            msg = (
                f"CVODES failed between t = {t[k]:g} and t = {t[k + 1]:g} (last output time reached: "
                f"t = {t[k]:g}); likely cause: {cause}. CasADi said: {casadi_msg}"
            )
            return np.column_stack(cols), msg
        if not np.all(np.isfinite(m)):
            cause = _closure_cause(system, t, k, cols[-1], pvec, step) or _likely_cause(m, solver, "")
            msg = f"the moments became non-finite between t = {t[k]:g} and t = {t[k + 1]:g}; likely cause: {cause}"
            return np.column_stack(cols), msg
        cols.append(m)
    # The whole-grid call failed but stepping did not: report both facts.
    return np.column_stack(cols), f"CVODES failed on the whole grid but not interval by interval: {casadi_msg}"


def _closure_cause(system, t, k, m, pvec, step):
    """The closure's own explanation of a failure in ``[t[k], t[k+1]]`` from the last good
    moments ``m`` (the Gaussian closure's sigma points: a covariance that is not positive
    definite, or a model singularity at a point), or None."""
    def advance(t1):
        try:
            return np.array(step(x0=m, p=np.concatenate([pvec, [t[k], t1 - t[k]]]))["xf"]).ravel()
        except RuntimeError:
            return None

    return system.closure.explain_failure(system, float(t[k]), float(t[k + 1]), m, pvec, advance)


def _start(system: MomentSystem, t0: float, mean0, cov0, pvec: np.ndarray) -> np.ndarray:
    """Validated initial moments ``m0``: ``Q(t0, p)`` symmetric PSD, ``m0`` and ``d/dt m(t0)``
    finite -- all three from one CasADi call (``start``, built once per system), since each
    call from Python costs tens of microseconds."""
    mean0, cov0 = system.sde.initial_state(mean0, cov0)
    cache = system.cache
    if cache.start is None:
        sde = system.sde
        t, mu0, c0 = ca.SX.sym("t"), ca.SX.sym("mean0", system.n), ca.SX.sym("cov0", system.n, system.n)
        p = ca.SX.sym("p", sde.param_vector.shape[0])
        q = ca.substitute([sde.noise_cov], [sde.time, sde.param_vector], [t, p])[0]
        m = system.initial(mu0, c0, p)
        cache.start = ca.Function("start", [t, mu0, c0, p], [q, m, system.rhs(t, m, p)])
    q, m0, rate = (v.full() for v in cache.start(t0, mean0, cov0, pvec))
    check_covariance(q, f"noise covariance Q(t={t0:g}) of {system.sde.name!r}", fix="check the noise parameters")
    m0 = m0.ravel()
    _check_finite_start(system, t0, m0, rate.ravel(), mean0)
    return m0


def _check_finite_start(system, t0, m0, rate, mean0) -> None:
    """Raise ``ValueError`` if the initial moments, or their rates at ``t0``, are not finite:
    the model is singular at the initial state (e.g. the two-body problem at r = 0)."""
    names = system.names
    bad = [names[i] for i in np.flatnonzero(~np.isfinite(m0))]
    what = "initial moments"
    if not bad:
        bad = [f"d/dt {names[i]}" for i in np.flatnonzero(~np.isfinite(rate))]
        what = f"moment rates at t = {t0:g}"
    if bad:
        more = f" (and {len(bad) - 4} more)" if len(bad) > 4 else ""
        raise ValueError(
            f"the {what} {bad[:4]}{more} are NaN or inf for mean0 = {np.asarray(mean0, float).tolist()}: the "
            f"model is singular at the initial state or at the points where the {system.closure.name!r} "
            f"closure evaluates it (e.g. a division by |r| = 0 in the two-body problem); start away from it"
        )


def _static_meta(system: MomentSystem) -> dict:
    """The part of a solution's metadata fixed by the system (built once per system)."""
    cache = system.cache
    if cache.static_meta is None:
        cache.static_meta = {
            "model": system.sde.name,
            "closure": system.closure.describe(),
            "exact": system.exact,
            "equations": system.exactness(),
            "invariance": system.describe()["invariance"],
            "units": dict(system.sde.units),
        }
    return cache.static_meta


def _solution(system: MomentSystem, t, M, status, message, meta) -> Solution:
    mean, cov, inv = system.unpack(M)
    # Hooks of MomentSystem (empty by default; the cumulant system fills them): further series
    # per invariant (bounds, skewness, kurtosis) and the tracked higher moments.
    extra = system.extra_outputs(M, meta.get("params"))
    invariants = {name: InvariantMoments(e, v, v + e**2, extra.get(name, {})) for name, (e, v) in inv.items()}
    higher = system.higher_moments(M)
    if higher:
        meta = {**meta, "higher_moments": higher}
    return Solution(t, mean, cov, invariants, system.state_names, status, message, meta)
