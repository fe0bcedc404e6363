"""Propagate a moment system with CVODES (through CasADi) over a user time grid.

One solve is one CasADi call (:class:`_Plan`, built once per system, time grid and solver):
the start checks (``Q(t0)`` and ``cov0`` symmetric PSD, finite initial moments and rates, as
sufficient conditions evaluated symbolically), the integration and, for a closure with a
realizability test (cumulant closures), that test at every output time, all written straight
into numpy memory.  The covariance check of every output (``Sigma(t)`` PSD) runs on the packed
moments in vectorized numpy, and the :class:`~casmom.Solution` holds views into the one
output array.  Whatever fails there is redone by the slow path, which gives the exact
diagnosis: the inputs are checked in numpy (the same messages as always), and an integrator
failure is localized interval by interval and blamed on its cause (a realizability violation
of the closure, the closure's own explanation, a finite escape, or CVODES' message, with
CasADi's printout collected rather than shown).

Every solve also carries an estimate of the closure's own error (``error_estimate=True``):
the same problem solved alongside with the closure's refinement
(:meth:`~casmom.closures.Closure.refinement`), ``Solution.error = |refined - closure|``
(docs/error_estimate.md).
"""

from __future__ import annotations

import io
import re
import sys
import threading
import warnings
from collections.abc import Mapping
from dataclasses import asdict, dataclass, replace
from typing import Literal

import casadi as ca
import numpy as np

from .algebra.linalg import all_positive, ldl_pivots
from .checks import (
    PSD_EPS_FACTOR,
    SYMMETRY_RTOL,
    check_covariance,
    check_time_grid,
    cvodes_failure_cause,
    first_not_psd,
)
from .closures import resolve_closure
from .codegen.compiler import compiled_dae, load_library
from .mixture import propagate_mixture, wants_mixture
from .moments import MomentSystem, make_system
from .sde import SDE
from .solution import ErrorEstimate, InvariantError, InvariantMoments, Solution
from .status import Status
from .versions import versions

__all__ = [
    "Cvodes",
    "propagate",
    "IntegrationError",
    "CovarianceNotPSDWarning",
    "NotRealizableWarning",
    "ClosureErrorWarning",
    "initial_moments",
    "refined_system",
]


class IntegrationError(RuntimeError):
    """CVODES failed; `solution` holds the moments up to the last time reached."""

    def __init__(self, message: str, solution: Solution):
        super().__init__(message)
        self.solution = solution


class CovarianceNotPSDWarning(UserWarning):
    """The propagated covariance lost positive semi-definiteness."""


class NotRealizableWarning(UserWarning):
    """The tracked moments of a closure stopped being those of any distribution."""


class ClosureErrorWarning(UserWarning):
    """The estimated error of the closure exceeds ``error_threshold`` (or cannot be estimated)."""


@dataclass(frozen=True)
class Cvodes:
    """CVODES settings.

    Parameters
    ----------
    rtol, atol : float
        CVODES' relative and absolute tolerances.
    max_num_steps : int
        Most internal steps between two output times.
    max_step_size : float
        Largest internal step; 0 means unlimited.
    method : {'adams', 'bdf'}
        The linear multistep family: `'adams'` suits these non-stiff moment ODEs, `'bdf'`
        stiff ones.
    compiled : bool
        Evaluate the right-hand side (and its Jacobian) as C compiled with the system compiler
        and cached on disk (`casmom.codegen.compiler`), not in CasADi's virtual machine.
    """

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
    r"""The packed initial moment vector `m0` for $X_0 \sim N(\mu_0, \Sigma_0)$ (`mean0`, `cov0`)."""
    values = system.sde.resolve_params(params)
    return _initial_vector(system, mean0, cov0, system.sde.flat_params(values))


def system_and_solver(system, closure, solver, who: str) -> tuple[MomentSystem, Cvodes]:
    """The entry points' shared argument checks: a MomentSystem (built from an SDE with
    `closure`, default `'gaussian'`) and a Cvodes solver (default `Cvodes()`)."""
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


#: Serializes the solver calls that redirect ``sys.stderr`` (CasADi prints its failure dumps
#: through it) and reuse a plan's buffer: synchronization only, no state that changes a result.
_CASADI_CALL = threading.RLock()

#: Largest state dimension whose covariance test runs as an elementwise LDL^T (n^3/6
#: vector operations); larger ones go to the exact eigenvalue check.
PSD_MAX_N = 8


# -- symbolic checks (SX), evaluated inside the one CasADi call of a solve --------------------
def _positive_definite(S: ca.SX) -> ca.SX:
    """1 where the symmetric ``S`` is positive definite (every LDL^T pivot > 0), else 0."""
    n = S.shape[0]
    return all_positive(ldl_pivots([[S[i, j] for j in range(i + 1)] for i in range(n)], n), ca.logic_and, ca.SX(1))


def _finite(v: ca.SX) -> ca.SX:
    """1 where every entry of ``v`` is finite (``x - x == 0`` fails for NaN and inf)."""
    v = ca.vec(v)
    ok = ca.SX(1)
    for i in range(v.numel()):
        ok = ca.logic_and(ok, (v[i] - v[i]) == 0)
    return ok


def _covariance_ok(S: ca.SX) -> ca.SX:
    """Sufficient for :func:`casmom.checks.check_covariance` to accept ``S`` (finite,
    symmetric within ``SYMMETRY_RTOL``, ``S + tol I`` positive definite with its ``tol``)."""
    n = S.shape[0]
    scale = ca.fmax(ca.mmax(ca.fabs(S)), np.finfo(float).tiny)
    asym = ca.mmax(ca.fabs(S - S.T))
    tol = PSD_EPS_FACTOR * np.finfo(float).eps * scale * n
    sym = 0.5 * (S + S.T) + tol * ca.SX.eye(n)
    return ca.logic_and(ca.logic_and(_finite(S), asym <= SYMMETRY_RTOL * scale), _positive_definite(sym))


def _realizability_shift(d, atol: float, rtol: float, N: int):
    """The diagonal shift of the normalized moment matrix below which a negative eigenvalue
    is the integrator's error, not the closure's: ``100 atol / d_i + 1e3 rtol N``."""
    return 100 * atol / d + 1e3 * rtol * N


def _realizable_sx(R: ca.SX, atol: float, rtol: float) -> ca.SX:
    """1 where the moment matrix ``R`` is PSD within the integrator's error: its diagonal not
    negative beyond it and ``D^-1/2 R D^-1/2 + shift`` positive definite."""
    N = R.shape[0]
    d = ca.diag(R)
    dp = ca.fmax(d, 1e-300)
    ok = _finite(R)
    for i in range(N):
        ok = ca.logic_and(ok, d[i] >= -(100 * atol + 1e3 * rtol * ca.fabs(d[i])))
    s = 1 / ca.sqrt(dp)
    S = R * ca.mtimes(s, s.T) + ca.diag(_realizability_shift(dp, atol, rtol, N))
    return ca.logic_and(ok, _positive_definite(S))


def _selection_index(fun: ca.Function, size: int) -> np.ndarray | None:
    """``index[i, j] = k`` when entry ``(i, j)`` of ``fun(m)`` is the packed moment ``m[k]``,
    ``-1`` for the constant 0 and ``-2`` for the constant 1; ``None`` when some entry is
    anything else (then the realizability test runs as a CasADi map)."""
    m = ca.SX.sym("m", size)
    R = fun(m)
    N = R.shape[0]
    where = {m[k].element_hash(): k for k in range(size)}
    index = np.empty((N, N), dtype=np.intp)
    for i in range(N):
        for j in range(N):
            e = R[i, j]
            if e.is_constant():
                v = float(ca.DM(e))
                if v not in (0.0, 1.0):
                    return None
                index[i, j] = -1 if v == 0.0 else -2
                continue
            k = where.get(e.element_hash()) if e.is_symbolic() else None
            if k is None:
                return None
            index[i, j] = k
    return index


def _realizability_entries(M, index: np.ndarray, atol: float, rtol: float, fmax) -> list:
    """The lower entries of ``R + diag(100 atol + 1e3 rtol N max(d, tiny))`` per output time,
    ``R`` the moment matrix whose entries ``index`` selects (:func:`_selection_index`) from the
    rows of ``M (size, nt)`` (numpy or MX; ``fmax`` the matching maximum).  The shifted ``R``
    is ``D^1/2 (S + shift) D^1/2`` of the normalized test of :func:`_realizable_np`: the same
    criterion, no division by the diagonal."""
    N = index.shape[0]

    def entry(i, j):
        k = index[i, j]
        return M[int(k), :] if k >= 0 else (0.0 if k == -1 else 1.0)

    a = [[entry(i, j) for j in range(i + 1)] for i in range(N)]
    for j in range(N):
        a[j][j] = a[j][j] + (100 * atol + 1e3 * rtol * N * fmax(a[j][j], 1e-300))
    return a


def _realizable_rows(M: np.ndarray, index: np.ndarray, atol: float, rtol: float) -> np.ndarray:
    """Per output time of ``M (size, nt)`` (numpy), the test of :func:`_realizable_np` on the
    moment matrix whose entries ``index`` selects, without building the matrices: every pivot
    of the LDL^T of the shifted matrix (:func:`_realizability_entries`) positive, and every
    moment finite.  The solve itself runs the same test inside its CasADi call
    (:func:`_realizable_mx`); this one serves the slow paths and the tests."""
    N = index.shape[0]
    with np.errstate(all="ignore"):  # a zero or NaN pivot makes later ones NaN: caught by "> 0"
        pivots = ldl_pivots(_realizability_entries(M, index, atol, rtol, np.maximum), N)
        ok = all_positive(pivots, np.logical_and, np.ones(M.shape[1], dtype=bool))
    return ok & np.isfinite(M).all(axis=0)


def _realizable_mx(M: ca.MX, index: np.ndarray, atol: float, rtol: float) -> ca.MX:
    """The pivot test of :func:`_realizable_rows` on the MX (or SX) trajectory ``M (size x nt)``:
    ``(1 x nt)``, 1 where every pivot of the output's shifted moment matrix is positive.
    Vectorized over the output times (each operation one loop in CasADi's C), so the test
    costs no Python calls and no copy of ``M``.  The finiteness of every moment, the other
    half of :func:`_realizable_rows`, is the caller's (:meth:`_Plan.__call__`: one numpy
    pass over ``M``, 10x cheaper than the same test written per output in CasADi)."""
    N = index.shape[0]
    return all_positive(ldl_pivots(_realizability_entries(M, index, atol, rtol, ca.fmax), N), ca.logic_and, 1)


def _psd_columns(M, n: int, cov_index: np.ndarray):
    """Per column of the trajectory ``M (size x nt)`` (MX or SX), 1 when its covariance is
    positive definite (every LDL^T pivot > 0; NaN fails), else 0: the test of
    :func:`_psd_fast`."""
    a = [[M[int(cov_index[i, j]), :] for j in range(i + 1)] for i in range(n)]
    return all_positive(ldl_pivots(a, n), ca.logic_and, 1)


def _psd_mx(M: ca.MX, n: int, cov_index: np.ndarray) -> ca.MX:
    """1 when the covariance at every output time of the MX trajectory ``M (size x nt)`` is
    positive definite, else 0 (:func:`_psd_columns`, vectorized over the output times inside
    the solve's Function)."""
    return ca.mmin(_psd_columns(M, n, cov_index))


def _compiled_checks(system: MomentSystem, plan: _Plan, M: ca.MX, solver: Cvodes) -> list[ca.MX]:
    """The per-output tests of a ``Cvodes(compiled=True)`` solve as compiled C, called on the
    MX trajectory ``M``: ``[real (1 x nt)]`` with a realizability test, then ``[psd (1)]`` for
    ``n <= PSD_MAX_N`` -- the same tests as :func:`_realizable_mx`/:func:`_realizable_sx` and
    :func:`_psd_mx`, written once per output column in SX and mapped over the ``nt`` columns
    inside the generated code (one C loop; the tolerances are inputs).  Used for closures
    with a realizability test, where CasADi's own evaluation of the tests is a large part of
    the solve (``cumulant:6`` of the rigid body at 1001 outputs: 0.86 -> 0.72 ms CPU per
    solve).  One library per system and grid length (compiled once, about 0.2 s, then cached
    on disk by its source like the compiled right-hand side)."""
    size, nt = plan.size, plan.nt
    key = ("checks", nt, plan.real_index is not None, plan.has_psd, solver.atol, solver.rtol)
    cache = system.cache.compiled
    if key not in cache:
        m = ca.SX.sym("m", size)
        tol = ca.SX.sym("tol", 2)  # (atol, rtol)
        outs = []
        if plan.realizability is not None:
            if plan.real_index is not None:
                outs.append(_realizable_mx(m, plan.real_index, tol[0], tol[1]))
            else:
                outs.append(_realizable_sx(plan.realizability.matrix(m), tol[0], tol[1]))
        if plan.has_psd:
            outs.append(_psd_columns(m, plan.n, plan.cov_index))
        column = ca.Function("casmom_checks_column", [m, tol], outs)
        mapped = column.map(nt, [False, True], [False] * len(outs))
        name = "casmom_checks"
        Ms, ts = ca.MX.sym("M", size, nt), ca.MX.sym("tol", 2)
        r = mapped(Ms, ts)
        f = ca.Function(name, [Ms, ts], list(r) if isinstance(r, (list, tuple)) else [r])
        cg = ca.CodeGenerator(f"{name}.c", {"with_header": False})
        cg.add(f)
        cache[key] = load_library(cg.dump(), lambda lib: ca.external(name, str(lib)), stem=name)
    res = cache[key](M, ca.DM([solver.atol, solver.rtol]))
    res = list(res) if isinstance(res, (list, tuple)) else [res]
    if plan.has_psd:
        res[-1] = ca.mmin(res[-1])
    return res


def _realizable_np(R: np.ndarray, atol: float, rtol: float) -> tuple[np.ndarray, np.ndarray]:
    """Numpy twin of :func:`_realizable_sx` over a stack ``R (k, N, N)``: per matrix whether it
    passes, and the smallest eigenvalue of ``D^-1/2 R D^-1/2`` (for the message)."""
    N = R.shape[-1]
    d = np.diagonal(R, axis1=1, axis2=2)
    finite = np.isfinite(R).all(axis=(1, 2))
    R = np.where(finite[:, None, None], R, 0.0)
    dp = np.maximum(d, 1e-300)
    s = 1 / np.sqrt(dp)
    S = R * s[:, :, None] * s[:, None, :]
    lam = np.linalg.eigvalsh(S)[:, 0]
    shifted = np.linalg.eigvalsh(S + np.einsum("ki,ij->kij", _realizability_shift(dp, atol, rtol, N), np.eye(N)))[:, 0]
    ok = finite & (d >= -(100 * atol + 1e3 * rtol * np.abs(d))).all(axis=1) & (shifted > 0)
    return ok, np.where(finite, lam, np.nan)


# -- one solve -------------------------------------------------------------------------------
class _Plan:
    """Everything a solve on one (system, time grid, solver) reuses: three CasADi Functions
    called through preallocated buffers that read and write numpy memory -- the start
    ``(t0, mean0, cov0, p) -> (m0, flags (4))``, the integrator ``(m0, p) -> M`` and the
    per-output tests ``M -> (real, psd)`` -- the index maps that unpack ``M`` with one gather,
    and the default parameter vector.

    ``flags``: ``Q(t0)`` ok, ``cov0`` ok, ``m0`` finite, ``d/dt m(t0)`` finite (sufficient
    conditions of the exact start checks); ``M (size, nt)``: the packed moments at every
    output time, returned as the transposed view of the ``(nt, size)`` array CVODES writes
    (its column-major ``xf``: one output time after the other), no copy;
    ``real (nt,)``: the closure's realizability test per output (only with one);
    ``psd``: 1 when the covariance is positive definite at every output (only for
    ``n <= PSD_MAX_N``).  Both tests are vectorized over the output times
    (:func:`_realizable_mx`, :func:`_psd_mx`: each operation one C loop over the times; with
    ``Cvodes(compiled=True)`` and a realizability test, compiled C): after CVODES has run,
    the same tests as numpy calls cost 3-4x more (measured: 80 vs 20 us for the rigid body's
    covariance at 1001 outputs), and a CasADi ``map`` over the times more still.  Three calls,
    not one composite Function: a composite copies ``M`` from its work vector to its output
    (0.1 ms of a 0.9 ms ``cumulant:6`` solve), and the integrator's own buffer writes it in
    place.
    """

    def __init__(self, system: MomentSystem, t: np.ndarray, solver: Cvodes):
        sde = system.sde
        n, size, nt = system.n, system.size, len(t)
        self.nt, self.n, self.size = nt, n, size
        self.t0 = float(t[0])
        self.solver_meta = {"name": "cvodes", **asdict(solver)}
        self.defaults = sde.resolve_params(None) if all(p.default is not None for p in sde.params) else None
        self.default_pvec = sde.flat_params(self.defaults) if self.defaults is not None else None
        self.realizability = system.closure.realizability(system)
        tri = [(i, j) for j in range(n) for i in range(j + 1)]
        idx = np.empty((n, n), dtype=np.intp)
        for k, (i, j) in enumerate(tri):
            idx[i, j] = idx[j, i] = n + k
        self.cov_index = idx
        self.diag_cols = np.array([n + tri.index((i, i)) for i in range(n)])
        base = n + len(tri)
        self.inv_cols = [(base + 2 * k, base + 2 * k + 1) for k in range(len(system.invariant_names))]
        if solver.compiled:
            dae = compiled_dae(system.rhs, system.cache.compiled)
        else:
            # Adams with functional iteration never evaluates the Jacobian that CasADi builds
            # symbolically when it creates the integrator: skipped where it costs (large rhs)
            dae = system.dae(symbolic_jacobian=not system.jacobian_free(solver.method))
        # the output grid includes t0 (CasADi returns x0 there): M comes out whole, no concatenation
        self.integrator = ca.integrator("moments", "cvodes", dae, float(t[0]), [float(v) for v in t], solver.options())

        self.start = _start_function(system)  # (t0, mean0, cov0, p) -> (q, m0, rate, flags)
        self.start_buf, self.start_run = self.start.buffer()
        self.integ_buf, self.integ_run = self.integrator.buffer()
        self.x0_in, self.p_in = self.integrator.index_in("x0"), self.integrator.index_in("p")
        self.xf_out = self.integrator.index_out("xf")
        M = ca.MX.sym("M", size, nt)
        outs, names = [], []
        # the realizability test: vectorized over the rows of M when the moment matrix only
        # selects tracked moments (cumulant closures), else a CasADi map of the symbolic test
        self.real_index = None
        self.tolerances = (solver.atol, solver.rtol)
        self.has_psd = n <= PSD_MAX_N
        if self.realizability is not None:
            self.real_index = _selection_index(self.realizability.matrix, size)
            names.append("real")
        if self.has_psd:
            names.append("psd")
        # compiled only where the tests cost (a closure's moment matrix): one more library per
        # grid length is not worth the covariance test's 20 us
        if solver.compiled and self.realizability is not None:
            outs += _compiled_checks(system, self, M, solver)
        else:
            if self.realizability is not None and self.real_index is not None:
                outs.append(_realizable_mx(M, self.real_index, solver.atol, solver.rtol))
            elif self.realizability is not None:
                m = ca.SX.sym("m", size)
                ok = _realizable_sx(self.realizability.matrix(m), solver.atol, solver.rtol)
                outs.append(ca.Function("realizable", [m], [ok]).map(nt)(M))
            if self.has_psd:
                outs.append(_psd_mx(M, n, self.cov_index))
        self.out_index = {name: k for k, name in enumerate(names)}
        self.checks = ca.Function("checks", [M], outs, ["M"], names) if outs else None
        if self.checks is not None:
            self.checks_buf, self.checks_run = self.checks.buffer()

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
        pvec = np.ascontiguousarray(pvec, dtype=float)
        with _CASADI_CALL:  # the buffers and sys.stderr are shared: one call at a time
            b = self.start_buf
            for k, a in enumerate((t0, mean0, cov0, pvec)):
                b.set_arg(k, memoryview(a))
            b.set_res(1, memoryview(m0))
            b.set_res(3, memoryview(flags))
            b = self.integ_buf
            b.set_arg(self.x0_in, memoryview(m0))
            b.set_arg(self.p_in, memoryview(pvec))
            b.set_res(self.xf_out, memoryview(MT))
            old, sys.stderr = sys.stderr, io.StringIO()
            try:
                self.start_run()
                self.integ_run()
            except RuntimeError:
                return None
            finally:
                sys.stderr = old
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
        """``mean (nt, n)`` (a view), ``cov (nt, n, n)`` (one gather, contiguous) and per
        invariant ``(E[U], Var U, E[U^2])`` (views but the last) from ``M (size, nt)``."""
        mean = M[: self.n].T
        cov = M.T[:, self.cov_index]
        inv = []
        for a, b in self.inv_cols:
            e, v = M[a], M[b]
            inv.append((e, v, v + e * e))
        return mean, cov, inv


def _psd_fast(M: np.ndarray, n: int, cov_index: np.ndarray) -> bool:
    """True when every covariance of the trajectory ``M (size, nt)`` is positive definite: an
    elementwise LDL^T factorization on the packed rows (:func:`casmom.algebra.linalg.ldl_pivots`: about n^3/6 array
    operations of length nt, no matrices built; every pivot ``d_j > 0``).  Sufficient for
    :func:`casmom.checks.first_not_psd` to pass (it only adds a tolerance); False means
    "check exactly" (a singular or indefinite covariance, a NaN, or n > 8).  The solve runs it
    inside its CasADi call (:func:`_psd_mx`); this one checks a prefix of the outputs."""
    if n > PSD_MAX_N:
        return False
    a = [[M[cov_index[i, j]] for j in range(i + 1)] for i in range(n)]
    with np.errstate(all="ignore"):  # a zero or NaN pivot makes later ones NaN: fails "> 0"
        return bool(all_positive(ldl_pivots(a, n), np.logical_and, True).all())


def _plan(system: MomentSystem, t: np.ndarray, key: bytes, solver: Cvodes) -> _Plan:
    return system.cache.integrator((key, solver), lambda: _Plan(system, t, solver))


def _start_function(system: MomentSystem) -> ca.Function:
    """``(t0, mean0, cov0, p) -> (Q(t0, p), m0, d/dt m(t0), flags (4))``, built once per system:
    flags are the sufficient conditions of the start checks (Q ok, cov0 ok, m0 finite, rate
    finite); the exact checks run in numpy only when one fails."""
    cache = system.cache
    if cache.start is None:
        sde = system.sde
        t, mu0, c0 = ca.SX.sym("t"), ca.SX.sym("mean0", system.n), ca.SX.sym("cov0", system.n, system.n)
        p = ca.SX.sym("p", sde.param_vector.shape[0])
        q = ca.substitute([sde.noise_cov], [sde.time, sde.param_vector], [t, p])[0]
        m = system.initial(mu0, c0, p)
        rate = system.rhs(t, m, p)
        flags = ca.vertcat(_covariance_ok(q), _covariance_ok(c0), _finite(m), _finite(rate))
        cache.start = ca.Function("start", [t, mu0, c0, p], [q, m, rate, flags])
    return cache.start


@dataclass
class _Run:
    """The outcome of one solve before it becomes a :class:`Solution`."""

    t: np.ndarray
    M: np.ndarray  # (size, nt)
    mean: np.ndarray
    cov: np.ndarray
    inv: list  # per invariant (E[U], Var U, E[U^2]), each (nt,)
    status: Status
    message: str
    values: dict
    pvec: np.ndarray
    warning: type | None = None
    solver_meta: dict | None = None


def _fast_state(n: int, mean0, cov0) -> tuple[np.ndarray, np.ndarray] | None:
    """``mean0 (n,)``, ``cov0 (n, n)`` as float arrays when their shapes are right (the values are
    checked inside the solve), else None (then :meth:`SDE.initial_state` raises the message)."""
    try:
        mean0 = np.asarray(mean0, dtype=float)
        cov0 = np.asarray(cov0, dtype=float)
    except (TypeError, ValueError):
        return None
    if cov0.ndim == 0:
        cov0 = float(cov0) * np.eye(n)
    elif cov0.shape == (n,):
        cov0 = np.diag(cov0)
    if mean0.shape != (n,) or cov0.shape != (n, n):
        return None
    return mean0, cov0


def _solve(system: MomentSystem, t, mean0, cov0, params, solver: Cvodes) -> _Run:
    """One solve: the fast path (one CasADi call), and the slow path where it reports a problem."""
    sde = system.sde
    try:
        ta = np.asarray(t, dtype=float)
        plan = system.cache.integrators.get((ta.tobytes(), solver)) if ta.ndim == 1 else None
    except (TypeError, ValueError):
        plan = None
    if plan is None:  # a cached grid was checked when its plan was built
        t = check_time_grid(t)
        plan = _plan(system, t, t.tobytes(), solver)
    else:
        t = ta
    if params is None and plan.defaults is not None:
        values, pvec = plan.defaults, plan.default_pvec
    else:
        values = sde.resolve_params(params)
        pvec = sde.flat_params(values)
    state = _fast_state(system.n, mean0, cov0)
    out = None if state is None else plan(state[0], state[1], pvec)
    if out is None or not out[0].all():
        # A start check failed (or its shape): the exact checks raise their message here.
        m0 = _start(system, float(t[0]), mean0, cov0, pvec)
        if state is None:  # shapes the fast conversion does not take but the exact check does
            state = system.sde.initial_state(mean0, cov0)
            out = plan(state[0], state[1], pvec)
        if out is None:
            return _failed(system, t, m0, values, pvec, solver, plan.solver_meta)
    _, M, real, psd_ok = out
    mean, cov, inv = plan.unpack(M)
    status, message, warning = Status.SUCCESS, "", None
    stop = len(t)
    if real is not None and not real.all():
        k = int(np.flatnonzero(real == 0)[0])
        status, warning = Status.NOT_REALIZABLE, NotRealizableWarning
        message = _not_realizable_message(system, plan.realizability, M[:, k], t, k, solver)
        stop = k
    if not psd_ok and not _psd_fast(M[:, :stop], system.n, plan.cov_index):
        bad = first_not_psd(cov[:stop], solver.atol, solver.rtol)
        if bad is not None:
            k, lam = bad
            if plan.realizability is not None:  # the covariance is part of a closure's realizability test
                status, warning, stop = Status.NOT_REALIZABLE, NotRealizableWarning, k
                message = _not_realizable_message(system, plan.realizability, M[:, k], t, k, solver, covariance=lam)
            else:
                status, warning = Status.COVARIANCE_NOT_PSD, CovarianceNotPSDWarning
                message = (
                    f"covariance lost positive semi-definiteness at t = {t[k]:g} (smallest eigenvalue "
                    f"{lam:.3g}); the {_spec(system)!r} closure is likely inadequate here, or the "
                    f"tolerances too loose for the covariance's scale"
                )
    if stop < len(t):
        stop = max(stop, 1)
        inv = [(e[:stop], v[:stop], e2[:stop]) for e, v, e2 in inv]
        return _Run(t[:stop], M[:, :stop], mean[:stop], cov[:stop], inv, status, message, values, pvec,
                    warning, plan.solver_meta)
    return _Run(t, M, mean, cov, inv, status, message, values, pvec, warning, plan.solver_meta)


def _spec(system) -> str:
    d = system.closure.describe()
    return str(d.get("spec", d.get("name", system.closure.name)))


def _not_realizable_message(system, real, m, t, k, solver, *, covariance=None, between=None) -> str:
    """Why the moments of ``system`` are not realizable at ``t[k]`` (or at ``between``, inside
    ``[t[k], t[k+1]]``) by the closure's test ``real``, naming the closure as the cause."""
    label = real.label
    if covariance is not None:
        what = f"the covariance has a negative eigenvalue ({covariance:.3g})"
    else:
        R = np.array(real.matrix(m), dtype=float)[None]
        _, lam = _realizable_np(R, solver.atol, solver.rtol)
        what = f"the {label} has a negative eigenvalue ({lam[0]:.3g} relative to its diagonal)"
    when = (f"at t = {t[k]:g}" if between is None
            else f"at t = {between:.6g}, between the output times {t[k]:g} and {t[k + 1]:g}")
    last = f"returned up to t = {t[k - 1]:g}" if k > 0 and between is None else f"returned up to t = {t[k]:g}"
    return (
        f"the moments tracked by the {_spec(system)!r} closure stopped being realizable {when}: {what}, so no "
        f"distribution has these moments and the closure itself has failed here -- not the integrator or its "
        f"tolerances; the solution is {last} ({Status.NOT_REALIZABLE.hint})"
    )


def _failed(system, t, m0, values, pvec, solver, solver_meta) -> _Run:
    """The slow path of an integrator failure: localize it, and name the cause."""
    M, message, status = _localize_failure(system, t, m0, pvec, solver)
    mean, cov, inv = system.unpack(M)
    inv = [(e, v, v + e**2) for e, v in inv.values()]
    return _Run(t[: M.shape[1]], M, mean, cov, inv, status, message, values, pvec, None, solver_meta)


# -- the entry point -------------------------------------------------------------------------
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
    error_estimate: bool = True,
    error_threshold: float = 0.05,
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
        solution then carries `components`).
    solver : Cvodes, optional
        CVODES options (default `Cvodes()`).
    raise_on_failure : bool
        If CVODES fails, raise `IntegrationError` (holding the partial solution); with
        `False`, return it with `status='integrator_failed'`. Default `True`.
    error_estimate : bool or Closure or str
        Also solve with the closure's refinement (`cumulant:K` $\to$ `K+1`;
        `gaussian`/`linearized` $\to$ `cumulant:4` on a polynomial model, the other of the
        two on a non-polynomial one, a heuristic) and return `Solution.error`, the entrywise
        $|m_{\text{refined}} - m_{\text{closure}}|$ of mean, covariance and invariant moments
        (zero for moments propagated exactly; no second solve when all are). `False` skips
        it; a closure or a name (`'mixture'`, `'cumulant:6'`) is the refinement to use
        (`docs/error_estimate.md`).
    error_threshold : float
        A `ClosureErrorWarning` when the worst estimated relative error of a variance,
        $e_{ii}/\max(\Sigma_{ii}, \Sigma^{\text{refined}}_{ii})$ (and of each $\operatorname{Var} U$:
        `Solution.error.worst_relative_variance`), exceeds it. Default 0.05.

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
    matrix of the monomials of degree $\le 2$) that fails at an output time gives
    `status='not_realizable'`, a `NotRealizableWarning`, and the solution up to the last
    realizable output; an integrator failure preceded by such a violation is reported the
    same way (raised as `IntegrationError` when `raise_on_failure`).

    Examples
    --------
    >>> import numpy as np, casmom
    >>> from casmom.models import rigid_body
    >>> sol = casmom.propagate(rigid_body(), np.linspace(0, 10, 11), mean0=[0.02] * 3, cov0=2e-5)
    >>> sol.success, sol.mean.shape
    (True, (11, 3))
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
    refinement = None
    if not isinstance(error_estimate, bool):
        try:
            refinement = resolve_closure(error_estimate)
        except (TypeError, ValueError) as exc:
            raise TypeError(
                f"error_estimate must be True, False, or the closure to estimate the error against (e.g. "
                f"'cumulant:6', 'mixture', casmom.Mixture(...)), got {error_estimate!r}: {exc}"
            ) from None
        error_estimate = True
    if isinstance(error_threshold, bool) or not isinstance(error_threshold, (int, float)) or not error_threshold > 0:
        raise ValueError(
            f"error_threshold must be a positive number (a relative error, e.g. 0.05), got {error_threshold!r}"
        )
    run = _solve(system, t, mean0, cov0, params, solver)
    meta = {
        **_static_meta(system),
        "params": {k: v.tolist() for k, v in run.values.items()},
        "mean0": np.asarray(mean0, float).tolist(),
        "solver": run.solver_meta,
        "versions": versions(),
    }
    error = None
    failed = run.status == Status.INTEGRATOR_FAILED or (run.status == Status.NOT_REALIZABLE and run.warning is None)
    if error_estimate and failed:
        meta["error_estimate"] = {"estimator": "none", "note": "not estimated: the solve itself failed"}
    elif error_estimate:
        error, info = _error_estimate(system, run, mean0, cov0, params, solver, error_threshold, refinement)
        meta["error_estimate"] = info
        if info.get("warning"):
            warnings.warn(info["warning"], ClosureErrorWarning, stacklevel=2)
    sol = _solution(system, run, meta, error)
    if failed:
        if raise_on_failure:
            raise IntegrationError(run.message, sol)
        warnings.warn(run.message, RuntimeWarning, stacklevel=2)
    elif run.warning is not None:
        warnings.warn(run.message, run.warning, stacklevel=2)
    return sol


# -- the error estimate ----------------------------------------------------------------------
def _error_estimate(system, run: _Run, mean0, cov0, params, solver, threshold, refinement=None):
    """``(ErrorEstimate | None, meta)`` of the closure of ``system`` on the solve ``run``, against
    the closure's own refinement or, when given, ``refinement``."""
    t = run.t
    nt, n = len(t), system.n
    exact = {e.name: e.value_exact for e in system.equations}
    info: dict = {"threshold": float(threshold)}
    inv_names = system.invariant_names
    if system.exact:
        err = ErrorEstimate(
            np.zeros((nt, n)), np.zeros((nt, n, n)),
            {u: InvariantError(np.zeros(nt), np.zeros(nt)) for u in inv_names},
            "exact", None, float(t[-1]), 0.0,
        )
        info.update(estimator="exact", refinement=None, worst_relative_variance=0.0,
                    note="every propagated moment is exact: zero error, no refinement solved")
        return err, info
    refined = refined_system(system, refinement)
    if not isinstance(refined, MomentSystem):
        info.update(estimator="none", refinement=None, note=refined)
        return None, info
    if nt < 2:
        info.update(estimator="none", refinement=_spec(refined), note="fewer than two output times reached")
        return None, info
    try:
        # in CasADi's virtual machine even for Cvodes(compiled=True): compiling the larger refined
        # right-hand side costs seconds, many times the solve it would speed up
        r = _refined_run(refined, t, mean0, cov0, params, replace(solver, compiled=False))
    except ValueError as exc:  # e.g. the refinement's own moment rates are not finite at the start
        info.update(estimator="none", refinement=_spec(refined), note=f"the refinement could not start: {exc}")
        return None, info
    k = len(r.t)
    mean_r, cov_r = r.mean, r.cov
    inv_r = _invariant_arrays(refined, r)
    inv_b = _invariant_arrays(system, run)

    def pad(a, shape):
        out = np.full(shape, np.nan)
        out[:k] = a
        return out

    e_mean = pad(np.abs(mean_r - run.mean[:k]), (nt, n))
    e_cov = pad(np.abs(cov_r - run.cov[:k]), (nt, n, n))
    names = system.state_names
    for i in range(n):
        if exact.get(f"mean[{names[i]}]"):
            e_mean[:, i] = 0.0
        for j in range(i, n):
            if exact.get(f"cov[{names[i]},{names[j]}]"):
                e_cov[:, i, j] = e_cov[:, j, i] = 0.0
    inv_err = {}
    for u in inv_names:
        em = pad(np.abs(inv_r[u][0] - inv_b[u][0][:k]), (nt,))
        ev = pad(np.abs(inv_r[u][1] - inv_b[u][1][:k]), (nt,))
        if exact.get(f"{u}.mean"):
            em[:] = 0.0
        if exact.get(f"{u}.var"):
            ev[:] = 0.0
        inv_err[u] = InvariantError(em, ev)
    series = {f"Var {nm}": (run.cov[:, i, i], pad(cov_r[:, i, i], (nt,)), e_cov[:, i, i]) for i, nm in enumerate(names)}
    series.update({f"Var {u}": (inv_b[u][1], pad(inv_r[u][1], (nt,)), inv_err[u].var) for u in inv_names})
    worst, where = _worst_relative_variance(t, series)
    estimator = _estimator(system, refinement)
    err = ErrorEstimate(e_mean, e_cov, inv_err, estimator, _spec(refined), float(r.t[-1]), worst)
    info.update(estimator=estimator, refinement=_spec(refined), worst_relative_variance=worst,
                refinement_status=str(r.status), estimated_until=float(r.t[-1]))
    if estimator == "heuristic":
        info["note"] = (
            f"|{_spec(refined)} - {_spec(system)}|: a scale of the closure's error from a closure of similar "
            f"order, not a refinement of it (heuristic; see docs/error_estimate.md)"
        )
    what = f"|{_spec(refined)} - {_spec(system)}|" + (", a heuristic" if estimator == "heuristic" else "")
    if worst > threshold:
        info["warning"] = (
            f"the estimated error of the {_spec(system)!r} closure reaches {worst:.1%} in {where} "
            f"(estimate {what}), above error_threshold = {threshold:g}: the closure is likely inadequate "
            f"here; try a higher-order or a mixture closure, or check with casmom.monte_carlo"
        )
    if k < nt:
        info["warning"] = (info.get("warning", "") + "; " if info.get("warning") else "") + (
            f"the error of the {_spec(system)!r} closure could not be estimated after t = {r.t[-1]:g}: its "
            f"refinement {_spec(refined)!r} stopped there ({r.status}), which itself marks a regime where "
            f"closures disagree (error set to NaN after it)"
        )
    return err, info


def refined_system(system: MomentSystem, refinement=None) -> MomentSystem | str:
    """The system of the closure's refinement (:meth:`Closure.refinement`, or ``refinement``, a
    closure or a name, when given), built once per system and refinement and kept in
    ``system.cache.refinement``; a string says why there is none.  What a caller other than
    :func:`propagate` (e.g. a sweep) solves beside ``system`` for the error estimate
    ``|refined - closure|``."""
    cache = system.cache.refinement
    key = "system" if refinement is None else ("system", refinement)
    if key not in cache:
        ref = system.closure.refinement(system.sde) if refinement is None else refinement
        if ref is None:
            cache[key] = (
                f"no refinement of the {_spec(system)!r} closure is known (cumulant orders refine up to 8)"
            )
        else:
            try:
                with warnings.catch_warnings():
                    # the model's own warnings (an invariant that is not one, a non-polynomial
                    # invariant's initial moments) were given when the system itself was built
                    warnings.simplefilter("ignore")
                    cache[key] = make_system(system.sde, resolve_closure(ref))
            except ValueError as exc:
                cache[key] = (
                    f"the refinement {ref!r} of the {_spec(system)!r} closure does not fit this model: {exc}"
                )
    return cache[key]


def _estimator(system, refinement) -> str:
    """``Closure.estimator`` of ``system``'s closure (its polynomial test is symbolic: once per
    system), or ``'refinement'`` for a refinement the caller named."""
    if refinement is not None:
        return "refinement"
    cache = system.cache.refinement
    if "estimator" not in cache:
        cache["estimator"] = system.closure.estimator(system.sde)
    return cache["estimator"]


def _refined_run(refined, t, mean0, cov0, params, solver) -> _Run:
    """The refinement's solve on ``t`` as a :class:`_Run` (a Gaussian mixture through
    :mod:`casmom.mixture`, every other closure through :func:`_solve`)."""
    if not wants_mixture(refined, mean0):
        return _solve(refined, t, mean0, cov0, params, solver)
    sol = propagate_mixture(refined, t, mean0=mean0, cov0=cov0, params=params, solver=solver)
    inv = [(u.mean, u.var, u.second_moment) for u in sol.invariants.values()]
    return _Run(sol.t, np.empty((0, len(sol.t))), sol.mean, sol.cov, inv, sol.status, sol.message, {}, np.empty(0))


def _invariant_arrays(system, run: _Run) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    return {u: run.inv[k][:2] for k, u in enumerate(system.invariant_names)}


def _worst_relative_variance(t, series) -> tuple[float, str]:
    """``max`` over output times of ``error(Var) / max(|Var|, |Var_refined|)`` over ``series``
    (label -> (closure's Var, refinement's Var, error), ``(nt,)`` each; entries with a zero or
    non-finite variance or error skipped), and where it is reached.  The larger of the two
    variances is the denominator: the truth is unknown, and a closure whose variance collapses
    (far too small) must not turn a 100 % error into a 2000 % estimate."""
    if not series:
        return 0.0, "no variance"
    labels = list(series)
    # one (series, time) array and one argmax: the first maximum in series order, as a loop
    # over the series would find it, in a tenth of the numpy calls
    V, VR, E = (np.array([x[k] for x in series.values()], dtype=float) for k in range(3))
    den = np.fmax(np.abs(V), np.abs(VR))
    with np.errstate(divide="ignore", invalid="ignore"):
        rel = np.where((den > 0) & np.isfinite(E), E / den, -np.inf)
    i, k = divmod(int(np.argmax(rel)), rel.shape[1])
    if not rel[i, k] > 0:
        return 0.0, "no variance"
    return float(rel[i, k]), f"{labels[i]} at t = {t[k]:g}"


# -- failures --------------------------------------------------------------------------------
def _stepper(system: MomentSystem, solver: Cvodes) -> ca.Function:
    """One interval `[t0, t0 + h]` as an integrator over `tau in [0, 1]`, parameters
    `(p, t0, h)`: lets the failure path find the interval where CVODES stops
    without building one integrator per interval."""
    steppers = system.cache.steppers
    if solver not in steppers:
        if solver.compiled:
            dae = compiled_dae(system.rhs, system.cache.compiled, stepper=True)
        else:
            dae = system.stepper_dae()
        steppers[solver] = ca.integrator("moment_step", "cvodes", dae, 0.0, 1.0, solver.options())
    return steppers[solver]


def _quiet(step, **kw):
    """``step(**kw)['xf']`` as an array, with CasADi's printout on failure collected, not
    shown: returns ``(m, None)`` or ``(None, (exception text, printout))``."""
    with _CASADI_CALL:
        old, sys.stderr = sys.stderr, io.StringIO()
        try:
            return np.array(step(**kw)["xf"]).ravel(), None
        except RuntimeError as exc:
            return None, (str(exc), sys.stderr.getvalue())
        finally:
            sys.stderr = old


def _localize_failure(system, t, m0, pvec, solver):
    """``(M (size, k), message, status)``: step interval by interval to the one where CVODES
    stops, and name the cause: a realizability violation of the closure (before or inside
    that interval), the closure's own explanation, a finite escape, or CVODES' message."""
    step = _stepper(system, solver)
    real = system.closure.realizability(system)
    cols = [m0]
    for k in range(len(t) - 1):
        m, fail = _quiet(step, x0=cols[-1], p=np.concatenate([pvec, [t[k], t[k + 1] - t[k]]]))
        if fail is None and np.all(np.isfinite(m)):
            cols.append(m)
            if real is not None and not _realizable_np(np.array(real.matrix(m), dtype=float)[None], solver.atol,
                                                       solver.rtol)[0][0]:
                # the first unrealizable output: the closure has failed here, whatever CVODES does later
                msg = _not_realizable_message(system, real, m, t, k + 1, solver)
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
        cause = _closure_cause(system, t, k, cols[-1], pvec, step)
        if cause is None:
            cause = _escape_cause(system, t[k], cols[-1], reached, m_reached, casadi_msg, solver)
        if cause is None:
            cause = cvodes_failure_cause(casadi_msg, rtol=solver.rtol, atol=solver.atol,
                                         max_num_steps=solver.max_num_steps, last=m if m is not None else None)
        said = _printout_summary(system, fail[1] if fail is not None else "")
        if fail is None:
            msg = f"the moments became non-finite between t = {t[k]:g} and t = {t[k + 1]:g}; likely cause: {cause}"
        else:
            msg = (
                f"CVODES failed between t = {t[k]:g} and t = {t[k + 1]:g} (last output time reached: "
                f"t = {t[k]:g}); likely cause: {cause}. CasADi said: {casadi_msg}{said}"
            )
        return M, msg, Status.INTEGRATOR_FAILED
    msg = "CVODES failed on the whole grid but not interval by interval"
    return np.column_stack(cols), msg, Status.INTEGRATOR_FAILED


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
    ok, _ = _realizable_np(np.moveaxis(R.reshape(N, N, -1, order="F"), -1, 0), solver.atol, solver.rtol)
    if not ok.all():
        j = int(np.flatnonzero(~ok)[0])
        return M[:, : max(j, 1)], _not_realizable_message(system, real, M[:, j], t, j, solver)
    for s in np.linspace(t[k], reached, 33)[1:]:
        mm, fail = _quiet(step, x0=m_last, p=np.concatenate([pvec, [t[k], s - t[k]]]))
        if mm is None:
            break
        ok, _ = _realizable_np(np.array(real.matrix(mm), dtype=float)[None], solver.atol, solver.rtol)
        if not ok[0]:
            return M, _not_realizable_message(system, real, mm, t, k, solver, between=float(s))
    return None


def _escape_cause(system, t0, m0, reached, m_reached, casadi_msg, solver) -> str | None:
    """A finite escape of the closed moment ODE: the moments grow by more than 1e3 (or without
    bound) between the last output time and the last time CVODES reached."""
    a = float(np.max(np.abs(m0))) if np.all(np.isfinite(m0)) else np.inf
    b = float(np.max(np.abs(m_reached))) if np.all(np.isfinite(m_reached)) else np.inf
    if not (b > 1e3 * max(a, 1e-300) or b > 1e12):
        return None
    said = casadi_msg.lower().replace("_", " ")
    steps = (
        f" (CVODES reached max_num_steps={solver.max_num_steps} chasing it)"
        if ("max num steps" in said or "too much work" in said) else ""
    )
    return (
        f"a finite escape of the closed moment ODE: the largest moment grew from {a:.3g} at t = {t0:g} to "
        f"{b:.3g} at t = {reached:.6g}{steps}; the {_spec(system)!r} closure (or the model itself) drives the "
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


# -- the start -------------------------------------------------------------------------------
def _start(system: MomentSystem, t0: float, mean0, cov0, pvec: np.ndarray) -> np.ndarray:
    """Validated initial moments ``m0`` (the exact checks, with their messages): ``mean0``,
    ``cov0`` (:meth:`SDE.initial_state`), ``Q(t0, p)`` symmetric PSD, ``m0`` and
    ``d/dt m(t0)`` finite."""
    mean0, cov0 = system.sde.initial_state(mean0, cov0)
    q, m0, rate, _ = (v.full() for v in _start_function(system)(t0, mean0, cov0, pvec))
    check_covariance(q, f"noise covariance Q(t={t0:g}) of {system.sde.name!r}", fix="check the noise parameters")
    m0 = m0.ravel()
    _check_finite_start(system, t0, m0, rate.ravel(), mean0)
    return m0


def _check_finite_start(system, t0, m0, rate, mean0) -> None:
    """Raise `ValueError` if the initial moments, or their rates at `t0`, are not finite:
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


def _solution(system: MomentSystem, run: _Run, meta, error) -> Solution:
    """The :class:`Solution` of a run: views into the run's arrays, no copies."""
    M = run.M
    # Hooks of MomentSystem (empty by default; the cumulant system fills them): further series
    # per invariant (bounds, skewness, kurtosis) and the tracked higher moments.
    extra = system.extra_outputs(M, meta.get("params"))
    invariants = {
        name: InvariantMoments(*run.inv[k], extra.get(name, {})) for k, name in enumerate(system.invariant_names)
    }
    higher = system.higher_moments(M)
    if higher:
        meta = {**meta, "higher_moments": higher}
    return Solution(run.t, run.mean, run.cov, invariants, system.state_names, run.status, run.message, meta,
                    error=error)
