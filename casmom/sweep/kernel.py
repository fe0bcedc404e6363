"""The work of one sweep chunk, as a picklable plan and a module-level chunk function.

`SweepPlan` carries everything a worker needs and nothing it cannot rebuild:
the moment system's CasADi Functions as ``Function.serialize()`` strings (right-hand
side, initial map, output map, noise covariance), the solver options, the time grid,
the grid axes and the base point.  On first use in a process (a Dask worker, or the
local process) it deserializes them once and builds, once, the point function

    z = (p, mean0, vec cov0)  ->  M(z) = [m0, m(t_1), ..., m(t_K)]   (size x nt)
                                  [, (dy/dz) S  (ny x k)]               (sensitivities)

with ``m0 = initial(mean0, cov0, p)`` and ``m(t_j)`` from CVODES; `run_chunk`
maps it over the chunk's points with ``Function.map(N, 'thread', threads)``: one call
per chunk, no Python loop per point.  A failure in one point fails the whole mapped
call, so only then the chunk is re-run point by point, and each failing point gets its
status and message while the others keep their values.
"""

from __future__ import annotations

import sys
import threading
from dataclasses import dataclass

import casadi as ca
import numpy as np

from ..checks import check_covariance
from ..codegen.compiler import compiled_function
from ..failure import cvodes_failure_cause
from ..realizability import CASADI, covariance_passes, lower_entries, not_psd, psd_failures
from ..solver import captured_printout, integrator
from ..status import SWEEP_CODES, Status
from .sensitivity import directional_derivatives, integrator_options

__all__ = ["Axis", "OutputSel", "ChunkSpec", "SweepPlan", "run_chunk", "STATUS_NAMES"]

#: Status codes of a sweep point (int8 on disk, indices into SWEEP_CODES); -1: not computed.
STATUS_NAMES = tuple(str(c) for c in SWEEP_CODES)
SUCCESS, FAILED, NOT_PSD, INVALID = (SWEEP_CODES.index(c) for c in (
    Status.SUCCESS, Status.INTEGRATOR_FAILED, Status.COVARIANCE_NOT_PSD, Status.INVALID_INPUT))


@dataclass(frozen=True)
class Axis:
    """One swept quantity: ``values[k]`` (``nelem`` numbers) set, for element ``e``, the
    entries ``offsets[e]`` of ``target`` (``'p'``, ``'mean0'``, or ``'cov0'`` as ``vec``
    column-major); the axis runs along dimension ``dim`` of the sweep."""

    name: str
    dim: int
    target: str
    offsets: tuple[tuple[int, ...], ...]
    values: np.ndarray


@dataclass(frozen=True)
class OutputSel:
    """Output ``source`` of the system's output map, at the time indices ``times``;
    ``series`` keeps a time dimension; ``shape`` is its shape at one time."""

    var: str
    source: str
    index: int
    times: tuple[int, ...]
    series: bool
    shape: tuple[int, ...]

    @property
    def per_point(self) -> tuple[int, ...]:
        return ((len(self.times),) if self.series else ()) + self.shape


@dataclass(frozen=True)
class ChunkSpec:
    index: int
    start: int
    stop: int


@dataclass(frozen=True)
class ParamCheck:
    """A declared sign constraint of a swept parameter (``Param.positive`` / ``nonnegative``)."""

    name: str
    start: int
    size: int
    positive: bool
    nonnegative: bool
    description: str


class SweepPlan:
    """Everything a chunk needs; picklable (its built CasADi objects are not pickled but
    rebuilt once per process from the serialized Functions)."""

    def __init__(
        self,
        *,
        blobs: dict[str, str],
        solver,
        t: np.ndarray,
        shape: tuple[int, ...],
        axes: tuple[Axis, ...],
        base_z: np.ndarray,
        n: int,
        n_p: int,
        size: int,
        outputs: tuple[OutputSel, ...],
        seeds: np.ndarray | None,
        sens_mode: str | None,
        checks: tuple[ParamCheck, ...],
        check_noise: bool,
        check_cov0: bool,
        threads: int = 1,
        compiled_by_default: bool = False,
    ):
        self.blobs = dict(blobs)
        self.solver = solver
        self.t = np.asarray(t, float)
        self.shape = tuple(shape)
        self.axes = tuple(axes)
        self.base_z = np.asarray(base_z, float)
        self.n, self.n_p, self.size = n, n_p, size
        self.outputs = tuple(outputs)
        self.seeds = seeds
        self.sens_mode = sens_mode
        self.checks = tuple(checks)
        self.check_noise = check_noise
        self.check_cov0 = check_cov0
        self.threads = int(threads)
        # The compiled right-hand side was the sweep's default choice, not the user's: a worker
        # that cannot compile it (a Dask worker on a machine without a C compiler) falls back
        # to CasADi's virtual machine, the same operations, instead of failing its chunks.
        self.compiled_by_default = bool(compiled_by_default)
        self._init_runtime()

    def _init_runtime(self) -> None:
        self._lock = threading.Lock()
        self._built: dict | None = None
        self._maps: dict[int, ca.Function] = {}

    def __getstate__(self) -> dict:
        state = dict(self.__dict__)
        for key in ("_lock", "_built", "_maps"):
            state.pop(key, None)
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._init_runtime()

    @property
    def npoints(self) -> int:
        return int(np.prod(self.shape, dtype=np.int64))

    # -- the points ----------------------------------------------------------------
    def points(self, idx: np.ndarray) -> np.ndarray:
        """Inputs ``z`` (``nz x N``) of the flat point indices ``idx`` (C order over ``shape``)."""
        Z = np.repeat(self.base_z[:, None], len(idx), axis=1)
        multi = np.unravel_index(idx, self.shape)
        base = {"p": 0, "mean0": self.n_p, "cov0": self.n_p + self.n}
        for ax in self.axes:
            vals = ax.values[multi[ax.dim]]  # (N, nelem)
            for e, offs in enumerate(ax.offsets):
                for off in offs:
                    Z[base[ax.target] + off] = vals[:, e]
        return Z

    def split(self, Z: np.ndarray):
        n, n_p = self.n, self.n_p
        P = Z[:n_p]
        C = Z[n_p + n :].reshape(n, n, -1, order="F").transpose(2, 0, 1)  # (N, n, n)
        return P, C

    # -- per-point validation -----------------------------------------------------------
    def validate(self, Z: np.ndarray) -> dict[int, str]:
        """Messages of the points (column indices of ``Z``) whose values a single
        [`propagate`][casmom.propagate] call would reject: a sign constraint of a declared
        parameter, a noise covariance ``Q(t0, p)`` or an initial covariance that is not
        symmetric positive semi-definite."""
        bad: dict[int, str] = {}
        P, C = self.split(Z)
        for chk in self.checks:
            block = P[chk.start : chk.start + chk.size]
            wrong = (block <= 0) if chk.positive else (block < 0) if chk.nonnegative else np.zeros_like(block, bool)
            for j in np.flatnonzero(wrong.any(axis=0)):
                rel = ">" if chk.positive else ">="
                bad.setdefault(
                    int(j),
                    f"parameter {chk.name!r} must be {rel} 0 element-wise "
                    f"({chk.description or 'declared'}), got {block[:, j]}",
                )
        if self.check_noise:
            Q = self._noise(P)
            for j in not_psd(Q):
                if j not in bad:
                    bad[j] = _psd_message(Q[j], f"noise covariance Q(t={self.t[0]:g})", "check the noise parameters")
        if self.check_cov0:
            for j in not_psd(C):
                if j not in bad:
                    bad[j] = _psd_message(
                        C[j], "initial covariance cov0", "sweep values that keep cov0 positive semi-definite"
                    )
        return bad

    def _noise(self, P: np.ndarray) -> np.ndarray:
        fq = self._functions()["noise"]
        N = P.shape[1]
        m = fq.size1_out(0)
        Q = np.array(fq.map(N)(self.t[0], P))  # (m, m*N), blocks per point
        return Q.reshape(m, N, m).transpose(1, 0, 2)

    # -- the CasADi objects, built once per process ------------------------------------------
    def _functions(self) -> dict:
        with self._lock:
            if self._built is None:
                self._built = self._build()
            return self._built

    def _build(self) -> dict:
        rhs = ca.Function.deserialize(self.blobs["rhs"])
        initial = ca.Function.deserialize(self.blobs["initial"])
        outputs = ca.Function.deserialize(self.blobs["outputs"])
        noise = ca.Function.deserialize(self.blobs["noise"])
        # No ca.cse here: MomentSystem merges the common subexpressions of its right-hand side
        # once at build, so the sweep's integrator evaluates the same instructions as propagate's.
        F = integrator("sweep", rhs, self.solver, self.t[1:], t0=float(self.t[0]), cache={},
                       fallback=self.compiled_by_default, differentiable=self.seeds is not None,
                       options=integrator_options(self.sens_mode))
        n, n_p = self.n, self.n_p
        z = ca.MX.sym("z", n_p + n + n * n)
        p, mean0, cov0 = z[:n_p], z[n_p : n_p + n], ca.reshape(z[n_p + n :], n, n)
        m0 = initial(mean0, cov0, p)
        M = ca.horzcat(m0, F(x0=m0, p=p)["xf"])
        # Only the outputs asked for leave the point, at their times: the output map is
        # never evaluated (nor copied out) at the other times of the grid.
        ys = []
        for sel in self.outputs:
            cols = M[:, list(sel.times)]
            ys.append(ca.vec(outputs.map(len(sel.times))(cols)[sel.index]))
        y = ca.vertcat(*ys)
        # ... but the checks still cover every time, inside the mapped call, so that only
        # two numbers per point leave it: the sum of all moments (non-finite iff some moment
        # is NaN/inf, or they overflow), and whether the covariance passes the fast PSD test
        # of casmom.realizability.first_not_psd at every grid time (a Cholesky factorization of
        # S + tol/2 I).  Only a point that fails it has its covariance trajectory computed
        # again (``trajectory``) for the exact test.
        outs = [y, ca.sum1(ca.sum2(M))]
        psd = _psd_pass(outputs, self.size, len(self.t), self.solver.atol, self.solver.rtol)
        if psd is not None and self.solver.compiled and psd.is_a("SXFunction"):
            psd = compiled_function(psd, "casmom_psd_pass")
        trajectory = None
        if psd is not None:
            outs.append(psd(M))
            trajectory = ca.Function("sweep_cov", [z], [_cov_trajectory(outputs, self.size, len(self.t))(M)])
        if self.seeds is not None:
            outs.append(directional_derivatives(y, z, self.seeds, self.sens_mode))
        point = ca.Function("sweep_point", [z], outs)
        return {"point": point, "outputs": outputs, "noise": noise, "trajectory": trajectory}

    def _mapped(self, N: int) -> ca.Function:
        with self._lock:
            fn = self._maps.get(N)
        if fn is None:
            point = self._functions()["point"]
            fn = point.map(N, "thread", self.threads) if self.threads > 1 else point.map(N, "serial")
            with self._lock:
                if len(self._maps) >= 4:
                    self._maps.pop(next(iter(self._maps)))
                self._maps[N] = fn
        return fn

    # -- one chunk -----------------------------------------------------------------------
    @property
    def ny(self) -> int:
        """Numbers of the requested outputs of one point (the rows of ``y``)."""
        return sum(int(np.prod(sel.per_point, dtype=np.int64)) for sel in self.outputs)

    def run(self, spec: ChunkSpec) -> dict:
        """Status, messages and output arrays of the points ``spec.start <= i < spec.stop``."""
        built_here = self._built is None  # reported, so that "built once per worker" can be checked
        idx = np.arange(spec.start, spec.stop, dtype=np.int64)
        N = len(idx)
        Z = self.points(idx)
        status = np.full(N, SUCCESS, np.int8)
        messages = self.validate(Z)
        for j in messages:
            status[j] = INVALID
        ok = np.flatnonzero(status == SUCCESS)
        Y = np.full((N, self.ny), np.nan)
        k = 0 if self.seeds is None else self.seeds.shape[1]
        D = np.full((N, k, self.ny), np.nan) if k else None
        if ok.size:
            self._integrate(Z, ok, Y, D, status, messages)
        result = {
            "index": spec.index,
            "start": spec.start,
            "stop": spec.stop,
            "status": status,
            "messages": messages,
            "values": self._split_values(Y),
            "built": built_here,
        }
        if D is not None:
            result["sensitivities"] = self._split_sens(D)
        return result

    def _integrate(self, Z, ok, Y, D, status, messages) -> None:
        """Requested outputs ``Y[ok]`` (and derivatives ``D[ok]``) of the points ``ok``: one
        mapped call, written by CasADi straight into numpy memory, which also makes the
        checks [`propagate`][casmom.propagate] makes at every time of the grid: finite moments,
        and the covariance PSD (the fast test inside the call; the exact one,
        `_psd_failures`, on the trajectories of the points that fail it)."""
        N = len(Z[0])
        sums = np.full(N, np.nan)
        has_psd = self._functions()["trajectory"] is not None
        passed = np.ones(N) if not has_psd else np.full(N, np.nan)
        try:
            with _held_back() as captured:
                self._call_mapped(Z, ok, Y, D, sums, passed if has_psd else None)
            _replay(captured)
        except RuntimeError:
            # One failing point fails the whole mapped call: re-run this chunk point by point.
            point = self._functions()["point"]
            for j in ok:
                try:
                    with _held_back() as captured:
                        r = point(Z[:, j])
                    _replay(captured)
                except RuntimeError as exc:
                    status[j] = FAILED
                    messages[int(j)] = _failure_message(str(exc), self.solver)
                    continue
                Y[j] = np.array(r[0]).ravel()
                sums[j] = float(r[1])
                if has_psd:
                    passed[j] = float(r[2])
                if D is not None:
                    D[j] = np.array(r[-1]).T
        alive = ok[status[ok] == SUCCESS]
        for j in alive[~np.isfinite(sums[alive])]:
            status[j] = FAILED
            messages[int(j)] = (
                "the moments became non-finite (NaN or inf); likely cause: the closed moment "
                "ODE grows without bound at these parameters"
            )
            Y[j] = np.nan
            if D is not None:
                D[j] = np.nan
        alive = alive[np.isfinite(sums[alive])]
        suspect = alive[~(passed[alive] > 0.5)]
        if suspect.size:
            try:
                C = self._cov_trajectories(Z[:, suspect])
            except RuntimeError as exc:  # they integrated once; if not again, say so per point
                for j in suspect:
                    status[j] = FAILED
                    messages[int(j)] = _failure_message(str(exc), self.solver)
                    Y[j] = np.nan
                    if D is not None:
                        D[j] = np.nan
                return
            for g, (kt, lam) in psd_failures(C, self.solver.atol, self.solver.rtol).items():
                j = int(suspect[g])
                status[j] = NOT_PSD
                messages[j] = (
                    f"covariance lost positive semi-definiteness at t = {self.t[kt]:g} (smallest eigenvalue "
                    f"{lam:.3g}); the closure is likely inadequate here, or the tolerances too "
                    f"loose for the covariance's scale"
                )

    def _cov_trajectories(self, Zs: np.ndarray) -> np.ndarray:
        """``(G, nt, n, n)`` covariances over the grid of the points ``Zs`` (``nz x G``), which
        integrated before (so they do again: the same calls, the same numbers)."""
        G, nt, n = Zs.shape[1], len(self.t), self.n
        fn = self._functions()["trajectory"].map(G)
        c = np.empty((G, nt, n, n))  # column-major (n, n nt G): [point, time, column, row]
        buf, run = fn.buffer()
        zin = np.ascontiguousarray(Zs.T)
        buf.set_arg(0, memoryview(zin))
        buf.set_res(0, memoryview(c))
        with _held_back() as captured:
            run()
        if buf.ret():
            raise RuntimeError(f"integrating again for the covariance trajectories returned status {buf.ret()}")
        _replay(captured)
        return c  # symmetric: [column, row] is [row, column]

    def _call_mapped(self, Z, ok, Y, D, sums, passed) -> None:
        fn = self._mapped(len(ok))
        buf, run = fn.buffer()
        zin = np.ascontiguousarray(Z[:, ok].T)  # row-major (N, nz) is CasADi's column-major (nz, N)
        y = np.empty((len(ok), self.ny))
        f = np.empty(len(ok))
        buf.set_arg(0, memoryview(zin))
        buf.set_res(0, memoryview(y))
        buf.set_res(1, memoryview(f))
        c = d = None
        if passed is not None:
            c = np.empty(len(ok))
            buf.set_res(2, memoryview(c))
        if D is not None:
            d = np.empty((len(ok), D.shape[1], self.ny))  # column-major (ny, k N)
            buf.set_res(fn.n_out() - 1, memoryview(d))
        run()
        if buf.ret():
            raise RuntimeError(f"the mapped sweep call returned status {buf.ret()}")
        Y[ok] = y
        sums[ok] = f
        if c is not None:
            passed[ok] = c
        if d is not None:
            D[ok] = d

    def _split_values(self, Y: np.ndarray) -> dict[str, np.ndarray]:
        """``Y (N, ny)`` -> one array per output, ``(N,) + per_point``; each block of ``Y`` is
        the vec (column-major) of the ``r x (c nt)`` output matrix over its times."""
        N = Y.shape[0]
        out, pos = {}, 0
        for sel in self.outputs:
            nt = len(sel.times)
            m = nt * int(np.prod(sel.shape, dtype=np.int64))
            block = Y[:, pos : pos + m]
            pos += m
            r = sel.shape[0] if sel.shape else 1
            c = sel.shape[1] if len(sel.shape) == 2 else 1
            a = block.reshape(N, nt, c, r).transpose(0, 1, 3, 2).reshape((N, nt) + sel.shape)
            out[sel.var] = np.ascontiguousarray(a if sel.series else a[:, 0])
        return out

    def _split_sens(self, D: np.ndarray) -> dict[str, np.ndarray]:
        N, k, _ = D.shape
        out, pos = {}, 0
        for sel in self.outputs:
            nt = len(sel.times)
            m = nt * int(np.prod(sel.shape, dtype=np.int64))
            block = D[:, :, pos : pos + m]
            pos += m
            # vec of the (r x c*nt) output matrix, column-major: element (i, s*c + j) at i + r*(s*c + j).
            r = sel.shape[0] if sel.shape else 1
            c = sel.shape[1] if len(sel.shape) == 2 else 1
            a = block.reshape(N, k, nt, c, r).transpose(0, 1, 2, 4, 3).reshape((N, k, nt) + sel.shape)
            out[sel.var] = a if sel.series else a[:, :, 0]
        return out


def run_chunk(plan: SweepPlan, spec: ChunkSpec) -> dict:
    """The chunk function the backends map: ``plan.run(spec)``."""
    return plan.run(spec)


def _cov_trajectory(outputs: ca.Function, size: int, nt: int) -> ca.Function | None:
    """``M (size x nt) -> [S(t_1), ..., S(t_nt)] (n x n nt)``: the covariance output of
    the output map at every grid time, and nothing else of it (None without a ``cov``
    output).  Flat SX for grids up to 1000 times (no per-time call), a map beyond."""
    if "cov" not in outputs.name_out():
        return None
    fn = outputs if outputs.is_a("SXFunction") else outputs.expand()
    i = fn.index_out("cov")
    m = ca.SX.sym("m", size)
    one = ca.Function("cov_of_m", [m], [fn(m)[i] if fn.n_out() > 1 else fn(m)])
    if nt > 1000:
        Mm = ca.MX.sym("M", size, nt)
        return ca.Function("cov_trajectory", [Mm], [one.map(nt)(Mm)])
    Ms = ca.SX.sym("M", size, nt)
    return ca.Function("cov_trajectory", [Ms], [ca.horzcat(*[one(Ms[:, k]) for k in range(nt)])])


def _psd_pass(outputs: ca.Function, size: int, nt: int, atol: float, rtol: float) -> ca.Function | None:
    r"""``M (size x nt) -> 1`` if the covariance ``S`` of every column of ``M`` passes the fast
    test of [`first_not_psd`][casmom.realizability.first_not_psd] -- ``S + \tau/2 I`` positive definite, with
    :math:`\tau` = [`psd_tolerance`][casmom.realizability.psd_tolerance] of ``|tr S|`` -- else 0 (also for NaN).

    The LDL^T pivot test of [`ldl_pivots`][casmom.algebra.linalg.ldl_pivots] (the one behind
    [`all_positive_definite`][casmom.realizability.all_positive_definite] and propagate's per-output test), symbolic
    (``n^3/6`` operations a time), evaluated inside the mapped sweep call.  It only sorts
    out the points whose trajectories need the exact test: rounding can only flip it where
    ``S + tau/2 I`` is within rounding of singular, i.e. where the smallest eigenvalue is
    about ``-tau/2``, which the exact test (``< -tau``) passes.  None without a ``cov`` output.
    """
    if "cov" not in outputs.name_out():
        return None
    fn = outputs if outputs.is_a("SXFunction") else outputs.expand()
    i = fn.index_out("cov")
    m = ca.SX.sym("m", size)
    S = fn(m)[i] if fn.n_out() > 1 else fn(m)
    ok = covariance_passes(lower_entries(S), S.shape[0], atol, rtol, CASADI)
    one = ca.Function("psd_pass", [m], [ok])
    if nt > 1000:
        Mm = ca.MX.sym("M", size, nt)
        return ca.Function("psd_pass_trajectory", [Mm], [ca.mmin(one.map(nt)(Mm))])
    # Flat SX up to 1000 times: one call, no per-time call overhead; the product of the 0/1
    # verdicts is 1 iff every time passes.
    Ms = ca.SX.sym("M", size, nt)
    verdicts = one.map(nt)(Ms)
    return ca.Function("psd_pass_trajectory", [Ms], [ca.mmin(verdicts)])


def _psd_message(S: np.ndarray, what: str, fix: str) -> str:
    try:
        check_covariance(S, what, fix=fix)
    except ValueError as exc:
        return str(exc)
    return f"{what} is not positive semi-definite; {fix}"


def _failure_message(casadi_msg: str, solver) -> str:
    last = casadi_msg.strip().splitlines()[-1] if casadi_msg.strip() else casadi_msg
    cause = cvodes_failure_cause(last, rtol=solver.rtol, atol=solver.atol, max_num_steps=solver.max_num_steps)
    return (
        f"CVODES failed; likely cause: {cause}. Propagate this point alone (casmom.propagate) to see "
        f"the time reached. CasADi said: {last}"
    )


def _held_back():
    """CasADi prints the inputs of every mapped point when one of them fails: thousands of
    lines for a failed chunk whose points are then re-run and recorded one by one.  Hold that
    text back (`_replay` writes it out when the call succeeded); only in the main
    thread, a sweep's worker threads let it through (`casmom.solver.captured_printout`)."""
    return captured_printout(block=False)


def _replay(captured) -> None:
    text = captured.getvalue()
    if text:
        sys.stderr.write(text)
