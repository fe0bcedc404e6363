"""Where and why a solve failed, in words.

When CVODES stops, or the moments stop being realizable, [`casmom.propagate`][casmom.propagate.propagate]
calls [`localize`][casmom.failure.localize]: it steps output interval by output interval with one
scaled integrator (the solver's [`integrator`][casmom.solver.integrator] over `tau in [0, 1]`) to
the interval where the integration stops and names the cause, in this order:

1. a realizability violation of the closure, before or inside that interval (the closure has
   failed, not the integrator);
2. the closure's own explanation (`Closure.explain_failure`: e.g. the Gaussian closure's sigma
   points leaving the model's domain);
3. a finite escape of the closed moment ODE (the moments grow by more than 10^3 before CVODES stops);
4. CVODES' message, translated by [`cvodes_failure_cause`][casmom.failure.cvodes_failure_cause].

CasADi's printout is collected ([`casmom.solver.captured_printout`][casmom.solver.captured_printout]),
not shown: the message says which right-hand side entry became NaN or inf.
"""

from __future__ import annotations

import re
import time

import casadi as ca
import numpy as np

from .checks import check_covariance
from .realizability import covariance_ok_sx, finite_sx, first_outside_domain, realizable_np
from .solution import InvariantMoments, Run
from .solver import Cvodes, captured_printout, integrator
from .status import Status

__all__ = [
    "start_function", "guard_weights", "localize", "diagnose", "check_start", "cvodes_failure_cause", "not_realizable_message", "domain_message",
    "escape_cause",
]


def start_function(system) -> ca.Function:
    """``(t0, mean0, cov0, p, bound) -> (Q(t0, p), m0, d/dt m(t0), flags (4), g)``, built once per
    system: flags are the sufficient conditions of the start checks (Q ok, cov0 ok, m0 finite,
    rate finite; the exact checks run in numpy only when one fails), ``g`` the growth guard's
    weights ([`guard_weights`][casmom.failure.guard_weights])."""
    cache = system.cache
    if cache.start is None:
        sde = system.sde
        t, mu0, c0 = ca.SX.sym("t"), ca.SX.sym("mean0", system.n), ca.SX.sym("cov0", system.n, system.n)
        p, bound = ca.SX.sym("p", sde.param_vector.shape[0]), ca.SX.sym("bound")
        q = ca.substitute([sde.noise_cov], [sde.time, sde.param_vector], [t, p])[0]
        m = system.initial(mu0, c0, p)
        rate = system.rhs(t, m, p)
        flags = ca.vertcat(covariance_ok_sx(q), covariance_ok_sx(c0), finite_sx(m), finite_sx(rate))
        g = guard_weights(system, mu0, c0, m, bound)
        cache.start = ca.Function("start", [t, mu0, c0, p, bound], [q, m, rate, flags, g])
    return cache.start


def guard_weights(system, mean0, cov0, m0, bound):
    r"""The growth guard's weights $g_i = 1/(\mathrm{bound}\,S_i)$ (0: unguarded) of the packed
    moments, from the initial state: with $a = \max_i \max(|\mu_{0,i}|, \sqrt{\Sigma_{0,ii}})$
    (1 if zero), a moment of order $d$ (mean, covariance, a tracked central moment;
    `MomentSystem.entry_degrees`) has the scale $S = \max(|m_0|, a^d)$, an invariant's
    $\mathbb{E}[U]$ the scale $\max(|\mathbb{E}U_0|, \sqrt{\operatorname{Var}U_0})$ and its
    $\operatorname{Var} U$ the square of that; a quadrature, a zero scale or ``bound = 0`` is
    unguarded.  The solve stops as soon as $\sum_i |m_i| g_i > 1$: a moment beyond ``bound``
    times its scale (`Cvodes.max_growth`), the signature of a finite escape."""
    d = system.entry_degrees()
    a = ca.fmax(ca.mmax(ca.fabs(mean0)), ca.mmax(ca.sqrt(ca.fmax(ca.diag(cov0), 0))))
    a = ca.if_else(a > 0, a, 1)
    scales = []
    for i, di in enumerate(d):
        if di > 0:
            scales.append(ca.fmax(ca.fabs(m0[i]), a ** int(di)))
        elif di == -1:
            scales.append(ca.fmax(ca.fabs(m0[i]), ca.sqrt(ca.fabs(m0[i + 1]))))
        elif di == -2:
            scales.append(ca.fmax(ca.fabs(m0[i]), m0[i - 1] ** 2))
        else:
            scales.append(ca.SX(0))
    S = ca.vertcat(*scales)
    return ca.if_else(bound * S > 0, 1 / (bound * S), 0)


def cvodes_failure_cause(casadi_msg: str, *, rtol: float, atol: float, max_num_steps: int,
                         last: np.ndarray | None = None) -> str:
    """The likely cause of a CVODES failure: the one translation of CasADi's message used by
    [`propagate`][casmom.propagate.propagate] and [`sweep`][casmom.sweep.sweep].

    Parameters
    ----------
    casadi_msg : str
        CasADi's error message.
    rtol, atol : float
        The tolerances of the failed solve.
    max_num_steps : int
        Its step limit.
    last : numpy.ndarray, optional
        The last moments reached, when known: non-finite or above $10^{12}$ in magnitude
        means the moments grow without bound.

    Returns
    -------
    str
        One sentence: the cause and the fix.
    """
    if last is not None and (not np.all(np.isfinite(last)) or np.max(np.abs(last)) > 1e12):
        return "the moments grow without bound (finite escape of the closed moment ODE, or a model singularity)"
    said = casadi_msg.lower().replace("_", " ")
    if "max num steps" in said or "mxstep" in said or "too much work" in said:
        return (
            f"max_num_steps={max_num_steps} was reached before the next output time: the moments may be "
            f"growing without bound (finite escape), or the problem is stiff (try Cvodes(method='bdf')); "
            f"otherwise raise Cvodes(max_num_steps=...)"
        )
    if "conv failure" in said or "err failure" in said:
        return "the moment ODE is too stiff or grows without bound at these parameters"
    return (
        f"the tolerances (rtol={rtol:g}, atol={atol:g}) may be too tight for the scale of the moments, "
        f"or the model is singular there"
    )


def stepper(system, solver: Cvodes):
    """One interval `[t0, t0 + h]` as an integrator over `tau in [0, 1]` with parameters
    `(p, g, t0, h)` (`g` the growth guard's weights; built once per system and solver): the
    failure search steps with it without building one integrator per interval."""
    steppers = system.cache.steppers
    if solver not in steppers:
        steppers[solver] = integrator("moment_step", system.rhs, solver, [1.0], t0=0.0, scaled=True,
                                      cache=system.cache.compiled, guard=True)
    return steppers[solver]


def _quiet(step, **kw):
    """``step(**kw)['xf']`` as an array, CasADi's printout collected: ``(m, None)`` or
    ``(None, (exception text, printout))``."""
    with captured_printout() as out:
        try:
            return np.array(step(**kw)["xf"]).ravel(), None
        except RuntimeError as exc:
            return None, (str(exc), out.getvalue())


def not_realizable_message(system, real, m, t, k, solver, *, covariance=None, between=None) -> str:
    """Why the moments of ``system`` are not realizable at ``t[k]`` (or at ``between``, inside
    ``[t[k], t[k+1]]``) by the closure's test ``real``, naming the closure as the cause."""
    if covariance is not None:
        what = f"the covariance has a negative eigenvalue ({covariance:.3g})"
    else:
        R = np.array(real.matrix(m), dtype=float)[None]
        _, lam = realizable_np(R, solver.atol, solver.rtol)
        what = f"the {real.label} has a negative eigenvalue ({lam[0]:.3g} relative to its diagonal)"
    when = (f"at t = {t[k]:g}" if between is None
            else f"at t = {between:.6g}, between the output times {t[k]:g} and {t[k + 1]:g}")
    last = f"returned up to t = {t[k - 1]:g}" if k > 0 and between is None else f"returned up to t = {t[k]:g}"
    return (
        f"the moments tracked by the {system.closure.spec!r} closure stopped being realizable {when}: {what}, so no "
        f"distribution has these moments and the closure itself has failed here -- not the integrator or its "
        f"tolerances; the solution is {last} ({Status.NOT_REALIZABLE.hint})"
    )


def localize(system, t, m0, pvec, solver, *, deadline: float | None = None):
    """``(M (size, k), message, status)``: step interval by interval to the one where CVODES
    stops, and name the cause (module docstring); ``pvec`` holds the parameters and the growth
    guard's weights ``(p, g)``.  Every interval passing gives ``status='success'``; past the
    wall-clock ``deadline`` (``time.perf_counter()``), checked between output times, the moments
    up to there with ``status='integrator_failed'`` and a message saying so (a budget)."""
    step = stepper(system, solver)
    real = system.closure.realizability(system)
    cols = [m0]
    for k in range(len(t) - 1):
        if deadline is not None and time.perf_counter() > deadline:
            return np.column_stack(cols), f"stopped at t = {t[k]:g}: budget", Status.INTEGRATOR_FAILED
        m, fail = _quiet(step, x0=cols[-1], p=np.concatenate([pvec, [t[k], t[k + 1] - t[k]]]))
        if fail is None and np.all(np.isfinite(m)):
            cols.append(m)
            if real is not None and not realizable_np(np.array(real.matrix(m), dtype=float)[None], solver.atol,
                                                      solver.rtol)[0][0]:
                # the first unrealizable output: the closure has failed here, whatever CVODES does later
                msg = not_realizable_message(system, real, m, t, k + 1, solver)
                return np.column_stack(cols[:-1]), msg + "; CVODES fails later on this grid", Status.NOT_REALIZABLE
            continue
        M = np.column_stack(cols)
        casadi_msg = ""
        if fail is not None:
            lines = fail[0].strip().splitlines()
            casadi_msg = lines[-1] if lines else ""
        reached, m_reached = _last_reached(step, cols[-1], pvec, t[k], t[k + 1])
        if real is not None:
            found = _first_unrealizable(system, real, M, t, cols[-1], pvec, step, k, reached, solver)
            if found is not None:
                then = f"; CVODES then stopped between t = {t[k]:g} and t = {t[k + 1]:g}."
                return found[0], found[1] + then, Status.NOT_REALIZABLE
        leaving = _leaving_domain(system, t[k], cols[-1], reached, m_reached, t[k + 1])
        if leaving is not None:
            return M, leaving + f"; CVODES then stopped between t = {t[k]:g} and t = {t[k + 1]:g}", \
                Status.NOT_REALIZABLE
        cause = _closure_cause(system, t, k, cols[-1], pvec, step)
        if cause is None:
            cause = escape_cause(system, t[k], cols[-1], reached, m_reached, casadi_msg, solver,
                                 guard=pvec[len(pvec) - system.size:])
        if cause is None:
            cause = cvodes_failure_cause(casadi_msg, rtol=solver.rtol, atol=solver.atol,
                                         max_num_steps=solver.max_num_steps, last=m if m is not None else None)
        said = "" if "growth guard" in cause else _printout_summary(system, fail[1] if fail is not None else "")
        if fail is None:
            msg = f"the moments became non-finite between t = {t[k]:g} and t = {t[k + 1]:g}; likely cause: {cause}"
        else:
            msg = (
                f"CVODES failed between t = {t[k]:g} and t = {t[k + 1]:g} (last output time reached: "
                f"t = {t[k]:g}); likely cause: {cause}. CasADi said: {casadi_msg}{said}"
            )
        return M, msg, Status.INTEGRATOR_FAILED
    return np.column_stack(cols), "", Status.SUCCESS


def _last_reached(step, m, pvec, t0, t1):
    """The last time in ``[t0, t1]`` CVODES reaches from ``(t0, m)`` with finite moments
    (bisection, 20 halvings), and the moments there."""
    lo, mlo, hi = t0, m, t1
    for _ in range(20):
        mid = 0.5 * (lo + hi)
        mm, fail = _quiet(step, x0=m, p=np.concatenate([pvec, [t0, mid - t0]]))
        if fail is None and np.all(np.isfinite(mm)):
            lo, mlo = mid, mm
        else:
            hi = mid
    return lo, mlo


def _first_unrealizable(system, real, M, t, m_last, pvec, step, k, reached, solver):
    """``(M up to the last realizable output, message)`` when the closure's realizability test
    fails at an output time before the failure, or at one of 32 times between ``t[k]`` and the
    last time reached; else None."""
    R = np.array(real.matrix.map(M.shape[1])(M), dtype=float).reshape(-1, M.shape[1], order="F")
    N = int(round(np.sqrt(R.shape[0])))
    ok, _ = realizable_np(np.moveaxis(R.reshape(N, N, -1, order="F"), -1, 0), solver.atol, solver.rtol)
    if not ok.all():
        j = int(np.flatnonzero(~ok)[0])
        return M[:, : max(j, 1)], not_realizable_message(system, real, M[:, j], t, j, solver)
    for s in np.linspace(t[k], reached, 33)[1:]:
        mm, fail = _quiet(step, x0=m_last, p=np.concatenate([pvec, [t[k], s - t[k]]]))
        if mm is None:
            break
        ok, _ = realizable_np(np.array(real.matrix(mm), dtype=float)[None], solver.atol, solver.rtol)
        if not ok[0]:
            return M, not_realizable_message(system, real, mm, t, k, solver, between=float(s))
    return None


def _leaving_domain(system, t0, m0, reached, m_reached, t1) -> str | None:
    """Why CVODES stopped when the moments were crossing the boundary of the closure's domain
    (a log-normal or gamma law's ``E[x] > 0``: its closed rates are NaN at the boundary, so the
    step where it is crossed never completes): the moments at the last time reached, or their
    linear extrapolation through ``(t0, m0)`` to ``t1``, outside the domain."""
    if not reached > t0:
        return None
    m_ext = m_reached + (m_reached - m0) * (t1 - reached) / (reached - t0)
    mean, cov, _ = system.unpack(np.column_stack([m0, m_reached, m_ext]))
    hit = first_outside_domain(system.closure, np.array([t0, reached, t1]), mean, cov)
    if hit is None:
        return None
    return (
        f"the moments were leaving the domain of the {system.closure.spec!r} closure when CVODES stopped at "
        f"t = {reached:.6g} (E[x] = [{', '.join(f'{v:.3g}' for v in mean[1])}] there, "
        f"{'heading out: ' if hit[0] == 2 else ''}{hit[1]}); the solution is returned up to t = {t0:g} "
        f"({Status.NOT_REALIZABLE.hint})"
    )


def escape_cause(system, t0, m0, reached, m_reached, casadi_msg, solver, guard=None) -> str | None:
    """A finite escape of the closed moment ODE: the moments grow by more than 1e3 (or without
    bound, or past the growth guard's bound, whose weights are ``guard``) between the last
    output time and the last time CVODES reached."""
    a = float(np.max(np.abs(m0))) if np.all(np.isfinite(m0)) else np.inf
    b = float(np.max(np.abs(m_reached))) if np.all(np.isfinite(m_reached)) else np.inf
    # the guard turns the right-hand side NaN past its bound: CVODES then reports an rhs failure at once
    guarded = guard is not None and bool(np.any(guard > 0)) and "rhsfunc" in casadi_msg.lower()
    if not (b > 1e3 * max(a, 1e-300) or b > 1e12 or guarded):
        return None
    said = casadi_msg.lower().replace("_", " ")
    steps = (
        f" (CVODES reached max_num_steps={solver.max_num_steps} chasing it)"
        if ("max num steps" in said or "too much work" in said) else ""
    )
    if guarded:
        steps = (f", where CVODES was stopped at once by the growth guard (a moment beyond Cvodes(max_growth="
                 f"{solver.max_growth:g}) times its initial scale) or by the moments becoming non-finite")
    return (
        f"a finite escape of the closed moment ODE: the largest moment grew from {a:.3g} at t = {t0:g} to "
        f"{b:.3g} at t = {reached:.6g}{steps}; the {system.closure.spec!r} closure (or the model itself) drives the "
        f"moments to infinity here -- not a tolerance problem; a different closure (or a shorter horizon) is needed"
    )


def _printout_summary(system, text: str) -> str:
    """CasADi's collected printout in one clause: which right-hand side entry became NaN/inf."""
    found = re.search(r"(NaN|Inf) detected for output ode, at \(row (\d+)", text or "")
    if not found:
        return ""
    row = int(found.group(2))
    name = system.names[row] if row < len(system.names) else f"entry {row}"
    return f" (the right-hand side of {name!r} became {found.group(1)})"


def _closure_cause(system, t, k, m, pvec, step):
    """The closure's own explanation of a failure in `[t[k], t[k+1]]` from the last good
    moments `m` (the Gaussian closure's sigma points: a covariance that is not positive
    definite, or a model singularity at a point), or None."""
    def advance(t1):
        mm, _ = _quiet(step, x0=m, p=np.concatenate([pvec, [t[k], t1 - t[k]]]))
        return mm

    return system.closure.explain_failure(system, float(t[k]), float(t[k + 1]), m, pvec, advance)


def domain_message(system, msg: str, t, k: int) -> str:
    """The message of moments that left the closure's domain at ``t[k]`` (the closure's own
    ``msg``); at the initial time a ``ValueError`` (the input is outside the domain)."""
    if k == 0:
        raise ValueError(f"the initial state is outside the domain of the {system.closure.spec!r} closure: {msg}")
    return (
        f"the moments left the domain of the {system.closure.spec!r} closure at t = {t[k]:g}: {msg}; the solution "
        f"is returned up to t = {t[k - 1]:g} ({Status.NOT_REALIZABLE.hint})"
    )


def diagnose(system, t, m0: np.ndarray, pvec: np.ndarray, solver: Cvodes, *, deadline: float | None = None) -> Run:
    """The slow path of an integrator failure from ``m0`` on the grid ``t``: localize it, and
    name the cause (a departure from the closure's domain before the failure is the cause
    when there is one); within the ``deadline`` when there is one."""
    M, message, status = localize(system, t, m0, pvec, solver, deadline=deadline)
    if status == Status.SUCCESS:
        message, status = "CVODES failed on the whole grid but not interval by interval", Status.INTEGRATOR_FAILED
    t = t[: M.shape[1]]
    mean, cov, inv = system.unpack(M)
    inv = {u: InvariantMoments(e, v, v + e**2) for u, (e, v) in inv.items()}
    run = Run(t, mean, cov, inv, status, message, M)
    outside = first_outside_domain(system.closure, t, mean, cov)
    if outside is not None and status == Status.INTEGRATOR_FAILED:
        k, msg = outside
        run = run.head(k)
        run.status = Status.NOT_REALIZABLE
        run.message = domain_message(system, msg, t, k) + f"; CVODES then failed ({message})"
    return run


def check_start(system, t0: float, mean0, cov0, q, m0, rate) -> None:
    """The exact start checks, with their messages, of a solve whose fast start test failed:
    ``Q(t0)`` symmetric PSD, the initial state inside the closure's domain, the initial
    moments ``m0`` and their rates ``rate`` at ``t0`` finite (``mean0``, ``cov0`` validated)."""
    check_covariance(q, f"noise covariance Q(t={t0:g}) of {system.sde.name!r}", fix="check the noise parameters")
    outside = first_outside_domain(system.closure, np.array([t0]), mean0[None], cov0[None])
    if outside is not None:
        domain_message(system, outside[1], [t0], 0)
    names = system.names
    bad = [names[i] for i in np.flatnonzero(~np.isfinite(m0))]
    what = "initial moments"
    if not bad:
        bad = [f"d/dt {names[i]}" for i in np.flatnonzero(~np.isfinite(rate))]
        what = f"moment rates at t = {t0:g}"
    if bad:
        more = f" (and {len(bad) - 4} more)" if len(bad) > 4 else ""
        raise ValueError(
            f"the {what} {bad[:4]}{more} are NaN or inf for mean0 = {np.asarray(mean0).tolist()}: the "
            f"model is singular at the initial state or at the points where the {system.closure.spec!r} "
            f"closure evaluates it (e.g. a division by |r| = 0 in the two-body problem); start away from it"
        )
