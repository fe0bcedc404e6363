"""The work of one sweep chunk, as a picklable plan and a module-level chunk function.

:class:`SweepPlan` carries everything a worker needs and nothing it cannot rebuild:
the moment system's CasADi Functions as ``Function.serialize()`` strings (right-hand
side, initial map, output map, noise covariance), the solver options, the time grid,
the grid axes and the base point.  On first use in a process (a Dask worker, or the
local process) it deserializes them once and builds, once, the point function

    z = (p, mean0, vec cov0)  ->  M(z) = [m0, m(t_1), ..., m(t_K)]   (size x nt)
                                  [, (dy/dz) S  (ny x k)]               (sensitivities)

with ``m0 = initial(mean0, cov0, p)`` and ``m(t_j)`` from CVODES; :func:`run_chunk`
maps it over the chunk's points with ``Function.map(N, 'thread', threads)``: one call
per chunk, no Python loop per point.  A failure in one point fails the whole mapped
call, so only then the chunk is re-run point by point, and each failing point gets its
status and message while the others keep their values.
"""

from __future__ import annotations

import contextlib
import io
import sys
import threading
from dataclasses import dataclass

import casadi as ca
import numpy as np

from ..checks import check_covariance, cvodes_failure_cause, first_not_psd, not_psd, psd_tolerance
from ..codegen.compiler import compiled_dae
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
        :func:`~casmom.propagate` call would reject: a sign constraint of a declared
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
        opts = {**self.solver.options(), **integrator_options(self.sens_mode)}
        F = ca.integrator(
            "sweep", "cvodes", _dae(rhs, self.solver), float(self.t[0]), [float(v) for v in self.t[1:]], opts
        )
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
        # ... but the checks still cover every time: a screen, inside the mapped call.
        screen = _screen(outputs, self.size, self.solver)
        ok = ca.mmin(screen.map(len(self.t))(M))
        outs = [y, ok]
        if self.seeds is not None:
            outs.append(directional_derivatives(y, z, self.seeds, self.sens_mode))
        point = ca.Function("sweep_point", [z], outs)
        trajectory = ca.Function("sweep_trajectory", [z], [M])
        return {"point": point, "trajectory": trajectory, "outputs": outputs, "noise": noise}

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
        mapped call, written by CasADi straight into numpy memory; a point that fails the
        mapped call's screen (a non-finite moment, or a covariance that is not clearly PSD at
        some grid time) is then checked exactly on its whole trajectory."""
        flags = np.zeros(len(Z[0]))
        try:
            with _casadi_output_captured() as captured:
                self._call_mapped(Z, ok, Y, D, flags)
            captured.replay()
        except RuntimeError:
            # One failing point fails the whole mapped call: re-run this chunk point by point.
            point = self._functions()["point"]
            for j in ok:
                try:
                    with _casadi_output_captured() as captured:
                        r = point(Z[:, j])
                    captured.replay()
                except RuntimeError as exc:
                    status[j] = FAILED
                    messages[int(j)] = _failure_message(str(exc), self.solver)
                    continue
                Y[j] = np.array(r[0]).ravel()
                flags[j] = float(r[1])
                if D is not None:
                    D[j] = np.array(r[2]).T
        for j in ok[(flags[ok] != 1.0) & (status[ok] == SUCCESS)]:
            self._check_trajectory(Z, int(j), Y, D, status, messages)

    def _call_mapped(self, Z, ok, Y, D, flags) -> None:
        fn = self._mapped(len(ok))
        buf, run = fn.buffer()
        zin = np.ascontiguousarray(Z[:, ok].T)  # row-major (N, nz) is CasADi's column-major (nz, N)
        y = np.empty((len(ok), self.ny))
        f = np.empty(len(ok))
        buf.set_arg(0, memoryview(zin))
        buf.set_res(0, memoryview(y))
        buf.set_res(1, memoryview(f))
        d = None
        if D is not None:
            d = np.empty((len(ok), D.shape[1], self.ny))  # column-major (ny, k N)
            buf.set_res(2, memoryview(d))
        run()
        if buf.ret():
            raise RuntimeError(f"the mapped sweep call returned status {buf.ret()}")
        Y[ok] = y
        flags[ok] = f
        if d is not None:
            D[ok] = d

    def _check_trajectory(self, Z, j: int, Y, D, status, messages) -> None:
        """The exact checks of point ``j`` over every grid time, as :func:`casmom.propagate`
        makes them: finite moments, and the covariance PSD within :func:`psd_tolerance`."""
        M = np.array(self._functions()["trajectory"](Z[:, j]))  # (size, nt)
        if not np.isfinite(M).all():
            status[j] = FAILED
            messages[j] = (
                "the moments became non-finite (NaN or inf); likely cause: the closed moment "
                "ODE grows without bound at these parameters"
            )
            Y[j] = np.nan
            if D is not None:
                D[j] = np.nan
            return
        outputs = self._functions()["outputs"]
        if "cov" not in outputs.name_out():
            return
        i = outputs.index_out("cov")
        n = outputs.size_out(i)[0]
        cov = np.array(outputs.map(M.shape[1])(M)[i]).reshape(n, M.shape[1], n).transpose(1, 0, 2)
        bad = first_not_psd(cov, self.solver.atol, self.solver.rtol)
        if bad is not None:
            kt, lam = bad
            status[j] = NOT_PSD
            messages[j] = (
                f"covariance lost positive semi-definiteness at t = {self.t[kt]:g} (smallest eigenvalue "
                f"{lam:.3g}); the closure is likely inadequate here, or the tolerances too "
                f"loose for the covariance's scale"
            )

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


def _dae(rhs: ca.Function, solver) -> dict:
    if solver.compiled:


        return compiled_dae(rhs, {})
    t, m, p = rhs.sx_in()
    # Common subexpressions merged once here: each CVODES step evaluates the right-hand
    # side, which is most of a point's cost (same operations, so the same numbers).
    return {"t": t, "x": m, "p": p, "ode": ca.cse(rhs(t, m, p))}


def _screen(outputs: ca.Function, size: int, solver) -> ca.Function:
    """``m -> 1.0`` when the packed moments ``m`` are finite and their covariance ``S``
    passes the fast test of :func:`casmom.checks.first_not_psd` (``S + tol/2 I`` positive
    definite, ``tol = psd_tolerance(|tr S|)``: its pivots ``d_j`` of ``L D L^T`` all
    ``> 0``), else ``0.0``.  1.0 proves that check passes; 0.0 sends the point to the
    exact check (eigenvalues over its trajectory)."""
    fn = outputs if outputs.is_a("SXFunction") else outputs.expand()
    m = ca.SX.sym("m", size)
    finite = ca.mmin(ca.fabs(m) < ca.inf) if size else ca.SX(1)
    if "cov" not in fn.name_out():
        return ca.Function("screen", [m], [finite])
    S = fn.call({"m": m})["cov"] if fn.name_in() == ["m"] else fn(m)[fn.index_out("cov")]
    n = S.size1()
    tr = sum(S[i, i] for i in range(n))
    # psd_tolerance(scale) = a + b max(scale, 1e-300), taken from it (one formula)
    one, two = (float(psd_tolerance(np.float64(s), solver.atol, solver.rtol)) for s in (1.0, 2.0))
    b = two - one
    a = one - b
    tol = a + b * ca.fmax(ca.fabs(tr), 1e-300)
    A = S + 0.5 * tol * ca.SX.eye(n)
    L = [[ca.SX(0)] * n for _ in range(n)]
    d = []
    for jj in range(n):
        dj = A[jj, jj] - sum((L[jj][k] ** 2 * d[k] for k in range(jj)), ca.SX(0))
        d.append(dj)
        for i in range(jj + 1, n):
            L[i][jj] = (A[i, jj] - sum((L[i][k] * L[jj][k] * d[k] for k in range(jj)), ca.SX(0))) / dj
    flag = finite
    for dj in d:
        flag = ca.logic_and(flag, dj > 0)
    return ca.Function("screen", [m], [flag])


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


class _Captured:
    def __init__(self):
        self.buffer = io.StringIO()

    def replay(self) -> None:
        text = self.buffer.getvalue()
        if text:
            sys.stderr.write(text)


@contextlib.contextmanager
def _casadi_output_captured():
    """CasADi prints the inputs of every mapped point when one of them fails (through
    Python's ``sys.stdout``/``sys.stderr``): thousands of lines for a failed chunk whose
    points are then re-run and recorded one by one.  Hold that text back; it is written
    out (``replay``) only when the call succeeded.  Only in the main thread: the streams
    are process-wide (text other threads print meanwhile is held back with it)."""
    cap = _Captured()
    if threading.current_thread() is not threading.main_thread():
        # Swapping the process-wide streams from two threads at once can leave them swapped
        # for good (each restores what it saw); worker threads (Dask, LocalBackend(workers>1))
        # let CasADi's text through instead.
        yield cap
        return
    with contextlib.redirect_stdout(cap.buffer), contextlib.redirect_stderr(cap.buffer):
        yield cap
