r"""CVODES through CasADi: the options, the one function that builds an integrator, and the
one capture of CasADi's printout.

Every integrator casmom creates -- a solve over the user's grid
([`casmom.propagate`][casmom.propagate.propagate]), the one-interval stepper of the failure
search ([`casmom.failure`][casmom.failure]), the stacked components and the flow probe of the
Gaussian mixture ([`casmom.mixture`][casmom.mixture]), a sweep point
([`casmom.sweep`][casmom.sweep]) and the differentiable moment function -- comes from
[`integrator`][casmom.solver.integrator], so that the choice between compiled C, CasADi's
virtual machine with the symbolic Jacobian, and the virtual machine without it is made in
one place:

| right-hand side | when |
|---|---|
| compiled C (`casmom.codegen.compiler`), with its Jacobian | `Cvodes(compiled=True)` |
| a call of the Function with finite-difference derivatives only | Adams (functional iteration, never a Jacobian) and more than `JACOBIAN_FREE_MIN_INSTRUCTIONS` instructions |
| the SX expressions themselves (CVODES gets the exact symbolic Jacobian) | otherwise |

Time scaling: an integrator over $\tau$ with $t = t_0 + h\,\tau$ solves
$\frac{dm}{d\tau} = h\,\mathrm{rhs}(t_0 + h\tau, m, p)$ with the parameters $(p, t_0, h)$, so
one integrator serves every interval of a grid (the failure search, the mixture).
"""

from __future__ import annotations

import contextlib
import io
import sys
import threading
import warnings
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, replace
from typing import Literal

import casadi as ca
import numpy as np

from .codegen.compiler import CompileError, CompilerNotFoundError, UnsafeCacheError, compiled_rhs
from .moments import MomentSystem, make_system
from .sde import SDE

__all__ = [
    "Cvodes", "integrator", "captured_printout", "system_and_solver", "compiled_when_it_pays", "BufferedCall",
    "JACOBIAN_FREE_MIN_INSTRUCTIONS", "REUSE_COMPILED_MIN_INSTRUCTIONS",
]

#: Right-hand sides above this many instructions get integrators without the symbolic
#: Jacobian when the method never uses it (Adams with functional iteration): CasADi forms
#: ``d rhs / d m`` symbolically when it creates an integrator from expressions, which grows
#: faster than the right-hand side (benchmarks/bench_scaling.py); below, the SX expressions
#: save an MX call per evaluation.
JACOBIAN_FREE_MIN_INSTRUCTIONS = 10_000

#: A right-hand side from this many instructions up runs compiled when this process already
#: holds its library (`compiled_when_it_pays`): below, a compiled call saves about nothing (the
#: measurement: benchmarks/README.md, "Thresholds"; the sweep's threshold, for the same reason).
REUSE_COMPILED_MIN_INSTRUCTIONS = 400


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
    max_growth : float
        The growth guard of a moment solve that is not exact: the integration stops (and the
        solve reports a finite escape, with the time) as soon as a moment exceeds `max_growth`
        times its scale at the start ([`casmom.propagate`][casmom.propagate.propagate]), instead
        of CVODES chasing the escape to `max_num_steps`. `0` switches it off (for a closed
        moment ODE whose moments legitimately grow by more than that).
    reuse_compiled : bool
        With `compiled=False`: still run the compiled right-hand side where it pays and costs
        nothing to choose -- this process already holds it, compiled or loaded for the same
        system by a sweep, a moment function or a `compiled=True` solve, and the right-hand
        side is large enough that the library call costs less than it saves
        ([`compiled_when_it_pays`][casmom.solver.compiled_when_it_pays]; `casmom.propagate`
        and `casmom.moment_function` ask it). The same operations in C, hence the same
        numbers. `False`: CasADi's virtual machine whenever `compiled=False`.
    """

    rtol: float = 1e-10
    atol: float = 1e-14
    max_num_steps: int = 100_000
    max_step_size: float = 0.0
    method: Literal["adams", "bdf"] = "adams"
    compiled: bool = False
    max_growth: float = 1e10
    reuse_compiled: bool = True

    def __post_init__(self) -> None:
        for name in ("compiled", "reuse_compiled"):
            if not isinstance(getattr(self, name), bool):
                raise TypeError(f"Cvodes({name}=...) must be True or False, got {getattr(self, name)!r}")
        for name in ("rtol", "atol"):
            v = getattr(self, name)
            if isinstance(v, bool) or not (isinstance(v, (int, float)) and 0 < v < 1):
                raise ValueError(f"Cvodes({name}=...) must be a number in (0, 1), got {v!r}")
        if isinstance(self.max_num_steps, bool) or not (isinstance(self.max_num_steps, int) and self.max_num_steps > 0):
            raise ValueError(f"Cvodes(max_num_steps=...) must be a positive int, got {self.max_num_steps!r}")
        if not (isinstance(self.max_step_size, (int, float)) and self.max_step_size >= 0):
            raise ValueError(f"Cvodes(max_step_size=...) must be >= 0 (0: unlimited), got {self.max_step_size!r}")
        if self.method not in ("adams", "bdf"):
            raise ValueError(f"Cvodes(method=...) must be 'adams' or 'bdf', got {self.method!r}")
        g = self.max_growth
        if isinstance(g, bool) or not isinstance(g, (int, float)) or not (g == 0 or 1 < g < float("inf")):
            raise ValueError(f"Cvodes(max_growth=...) must be a number > 1, or 0 to switch the growth guard off; "
                             f"got {g!r}")

    def options(self) -> dict:
        """The CasADi integrator options of these settings."""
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

    def jacobian_free(self, rhs: ca.Function) -> bool:
        """Whether an integrator of `rhs` with these settings is built without the symbolic
        Jacobian: Adams (run with functional iteration, which never evaluates it) and more
        than `JACOBIAN_FREE_MIN_INSTRUCTIONS` instructions."""
        return self.method == "adams" and rhs.n_instructions() > JACOBIAN_FREE_MIN_INSTRUCTIONS


def compiled_when_it_pays(rhs: ca.Function, solver: Cvodes, cache: dict | None) -> Cvodes:
    """The settings to integrate `rhs` with: `solver`, or `solver` with `compiled=True` where
    the compiled right-hand side pays and costs nothing to choose.

    The rule (`Cvodes.reuse_compiled`, on by default): compiled when `cache` (a system's
    `cache.compiled`) already holds the compiled library of `rhs` -- a sweep, a moment function
    or a `compiled=True` solve of the same system compiled or loaded it in this process -- and
    `rhs` has at least `REUSE_COMPILED_MIN_INSTRUCTIONS` instructions.

    Never a compilation (it pays after thousands of solves, more than a solve plan of
    `propagate` usually serves: that is `compiled=True`'s, or the sweep's, decision), and no
    look-up on disk either: it generates the library's C source from the symbolic Jacobian,
    which pays after tens of solves and is lost on every system without a library (the
    break-even counts: `benchmarks/design_speed.py`, benchmarks/README.md "Thresholds"). A library
    this process holds costs nothing to choose. The decision is made when a solve plan is built
    (once per system, grid and solver): a plan built before the library was loaded stays in
    the virtual machine."""
    if solver.compiled or not solver.reuse_compiled or cache is None:
        return solver
    # compiled_rhs keeps the library of the default cache directory under the key None
    if None not in cache or rhs.n_instructions() < REUSE_COMPILED_MIN_INSTRUCTIONS:
        return solver
    return replace(solver, compiled=True)


def _without_jacobian(rhs: ca.Function, cache: dict | None) -> ca.Function:
    """``rhs`` with finite-difference derivatives only: a CasADi integrator built on a call of
    it does not form the symbolic Jacobian (kept in ``cache['no_jacobian']``)."""
    if cache is not None and ("no_jacobian",) in cache:
        return cache[("no_jacobian",)]
    args = rhs.sx_in() if rhs.is_a("SXFunction") else rhs.mx_in()
    f = ca.Function(rhs.name(), args, rhs.call(args), rhs.name_in(), rhs.name_out(),
                    {"enable_jacobian": False, "enable_forward": False, "enable_reverse": False, "enable_fd": True})
    if cache is not None:
        cache[("no_jacobian",)] = f
    return f


def _evaluator(rhs: ca.Function, solver: Cvodes, cache: dict | None, fallback: bool,
               differentiable: bool) -> ca.Function | None:
    """The Function the integrator calls (compiled, or without Jacobian), or None for the SX
    expressions of ``rhs`` itself (the table of the module docstring)."""
    if solver.compiled:
        try:
            return compiled_rhs(rhs, cache if cache is not None else {})
        except (CompileError, CompilerNotFoundError, UnsafeCacheError, OSError) as exc:
            if not fallback:
                raise
            # a worker without a compiler (a Dask node) still computes, in the virtual machine
            warnings.warn(f"the right-hand side runs in CasADi's virtual machine here ({exc})",
                          RuntimeWarning, stacklevel=3)
    if not differentiable and solver.jacobian_free(rhs):
        return _without_jacobian(rhs, cache)
    if not rhs.is_a("SXFunction"):
        return rhs
    return None


def integrator(
    name: str,
    rhs: ca.Function,
    solver: Cvodes,
    grid: Sequence[float],
    *,
    t0: float | None = None,
    scaled: bool = False,
    columns: int = 1,
    cache: dict | None = None,
    fallback: bool = False,
    differentiable: bool = False,
    guard: bool = False,
    options: dict | None = None,
) -> ca.Function:
    r"""A CVODES integrator of $\dot m = \mathrm{rhs}(t, m, p)$: the one place casmom builds one.

    Parameters
    ----------
    name : str
        The integrator's name.
    rhs : casadi.Function
        `(t, m, p) -> dm/dt` (an SX Function: a moment system's `rhs`, or a model's drift).
    solver : Cvodes
        Tolerances, method, step limits and whether the right-hand side is compiled.
    grid : sequence of float
        The output times (in $\tau$ when `scaled`).
    t0 : float, optional
        The initial time (in $\tau$ when `scaled`); default `grid[0]`.
    scaled : bool
        Integrate over $\tau$ with $t = t_0 + h\tau$: $\frac{dm}{d\tau} = h\,\mathrm{rhs}(t_0
        + h\tau, m, p)$, the parameters becoming $(p, t_0, h)$.
    columns : int
        Integrate `columns` independent copies at once (the state `vec(X)`, `X (size, columns)`,
        the right-hand side mapped over the columns, the same `p` for every column).
    cache : dict, optional
        Where the compiled and the Jacobian-free right-hand sides are kept between calls (a
        system's `cache.compiled`).
    fallback : bool
        With `Cvodes(compiled=True)`: fall back to the virtual machine, with a warning, where
        the right-hand side cannot be compiled (instead of raising).
    differentiable : bool
        The integrator will be differentiated (sensitivities, a moment function inside an
        optimizer): keep the right-hand side's exact derivatives (never Jacobian-free).
    guard : bool
        The growth guard: a parameter block `g` (one weight per state entry) follows `p`
        (before `t0, h` when `scaled`), and the right-hand side is NaN wherever
        $\sum_i |m_i| g_i > 1$ (so as soon as any $|m_i| > 1/g_i$), which stops CVODES at once
        (its regularity check): the caller sets $g_i = 1/\text{bound}_i$, 0 for an unguarded
        entry.
    options : dict, optional
        Further CasADi integrator options (e.g. sensitivity settings), over `solver.options()`.

    Returns
    -------
    casadi.Function
        The integrator `(x0, p) -> xf (size*columns, len(grid))`.
    """
    f = _evaluator(rhs, solver, cache, fallback, differentiable)
    if f is None and columns == 1:
        t, m, p = rhs.sx_in()
        ode = rhs(t, m, p)  # SX expressions: CVODES gets the exact symbolic Jacobian
        sym = ca.SX
    else:
        f = rhs if f is None else f
        sym = ca.MX
        t, p = sym.sym("t"), sym.sym("p", rhs.size1_in(2))
        m = sym.sym("m", rhs.size1_in(1) * columns)
        if columns == 1:
            ode = f(t, m, p)
        else:
            X = ca.reshape(m, rhs.size1_in(1), columns)
            ode = ca.vec(f.map(columns)(t, X, ca.repmat(p, 1, columns)))
    if guard:
        g = sym.sym("g", m.shape[0])
        # one NaN entry stops CVODES (its regularity check): the test is one dot product, added
        # to the first entry only (sum_i |m_i| g_i >= max_i: it trips no later than the bound)
        trip = ca.if_else(ca.dot(ca.fabs(m), g) > 1, float("nan"), 0)
        ode = ca.vertcat(ode[0] + trip, ode[1:]) if ode.shape[0] > 1 else ode + trip
        p = ca.vertcat(p, g)
    if scaled:
        tau, t0s, h = sym.sym("tau"), sym.sym("t0"), sym.sym("h")
        ode = h * ca.substitute([ode], [t], [t0s + h * tau])[0]
        dae = {"t": tau, "x": m, "p": ca.vertcat(p, t0s, h), "ode": ode}
    else:
        dae = {"t": t, "x": m, "p": p, "ode": ode}
    grid = [float(v) for v in grid]
    opts = {**solver.options(), **(options or {})}
    return ca.integrator(name, "cvodes", dae, float(grid[0] if t0 is None else t0), grid, opts)


class BufferedCall:
    r"""Numeric calls of one CasADi Function through its buffer (`Function.buffer()`): the
    inputs are copied into numpy arrays the buffer reads and the outputs read from arrays it
    writes, with no conversion to and from `DM` (a `DM` goes to numpy through a Python list:
    about 0.25 ms per 3000 numbers, and a numpy input costs as much again on the way in -- more
    than a small probe's whole evaluation, `benchmarks/mixture_speed.py`).

    The numbers are those of an ordinary call (the same evaluation on the same memory layout).
    The buffer holds one checked-out memory of the Function: one instance per caller and
    thread (a propagation keeps its own; a Function shared between threads is not).

    Parameters
    ----------
    f : casadi.Function
        The Function; its inputs must be dense.
    inputs : sequence of str or int
        The inputs a call passes, by name or index, in the order of the call's arguments; the
        others are zero (CasADi's null argument).
    outputs : sequence of str or int
        The outputs a call returns, in that order; the others are not computed.

    Examples
    --------
    >>> import casadi as ca
    >>> x = ca.SX.sym("x", 2)
    >>> call = BufferedCall(ca.Function("f", [x], [ca.diag(x)]), [0], [0])
    >>> call([1.0, 2.0])[0].tolist()
    [[1.0, 0.0], [0.0, 2.0]]
    """

    def __init__(self, f: ca.Function, inputs: Sequence[str | int], outputs: Sequence[str | int]):
        self.function = f
        self.buffer, self._run = f.buffer()
        self._args = []
        for name in inputs:
            i = f.index_in(name) if isinstance(name, str) else int(name)
            sp = f.sparsity_in(i)
            if not sp.is_dense():
                raise ValueError(f"BufferedCall needs dense inputs; input {f.name_in(i)!r} of {f.name()!r} is sparse")
            a = np.zeros(sp.nnz())
            self.buffer.set_arg(i, memoryview(a))
            self._args.append(a)
        self._res = []
        for name in outputs:
            i = f.index_out(name) if isinstance(name, str) else int(name)
            sp = f.sparsity_out(i)
            r = np.zeros(sp.nnz())
            self.buffer.set_res(i, memoryview(r))
            # where each nonzero sits in the dense column-major matrix (None: dense already)
            where = None if sp.is_dense() else np.array(sp.find(), dtype=np.intp)
            self._res.append((r, sp.shape, where))

    def __call__(self, *args) -> list[np.ndarray]:
        """Evaluate at `args` (arrays of each input's shape, or its column-major vector);
        the outputs as new dense arrays of their shapes. Raises `RuntimeError` where CasADi
        fails (as an ordinary call does)."""
        if len(args) != len(self._args):
            raise TypeError(f"{self.function.name()!r} takes {len(self._args)} inputs here, got {len(args)}")
        for a, v in zip(self._args, args, strict=True):
            v = np.asarray(v, dtype=float)
            a[:] = v.ravel(order="F") if v.ndim > 1 else v
        self._run()
        if self.buffer.ret():
            raise RuntimeError(f"{self.function.name()!r} returned status {self.buffer.ret()}")
        out = []
        for r, shape, where in self._res:
            if where is None:
                out.append(r.reshape(shape, order="F").copy())
            else:
                dense = np.zeros(shape[0] * shape[1])
                dense[where] = r
                out.append(dense.reshape(shape, order="F"))
        return out


#: The process-wide ``sys.stdout``/``sys.stderr`` are swapped under this lock only, so that
#: two threads never swap them at once (each would restore what it saw, leaving them swapped).
_STREAMS = threading.RLock()


@contextlib.contextmanager
def captured_printout(*, block: bool = True) -> Iterator[io.StringIO]:
    """Collect what CasADi prints during the block (its failure dumps go through Python's
    `sys.stdout`/`sys.stderr`) into the yielded buffer instead of the terminal: the callers
    report the cause in words and keep the dump for the message.

    Parameters
    ----------
    block : bool
        `True`: hold the lock of the process-wide streams for the block (calls serialize;
        what a solve through shared buffers needs anyway). `False`: redirect only in the
        main thread, and let the text of other threads through: a sweep's worker threads
        must not serialize on one lock.
    """
    buf = io.StringIO()
    if not block and threading.current_thread() is not threading.main_thread():
        yield buf
        return
    with _STREAMS:
        old = sys.stdout, sys.stderr
        sys.stdout = sys.stderr = buf
        try:
            yield buf
        finally:
            sys.stdout, sys.stderr = old


def system_and_solver(system, closure, solver, who: str, *, one_solve: bool = False) -> tuple[MomentSystem, Cvodes]:
    """The entry points' shared argument checks: a MomentSystem (built from an SDE with
    `closure`, default `'gaussian'`) and a Cvodes solver (default `Cvodes()`); with
    `one_solve`, a closure whose solve is one CVODES integration (`Closure.one_solve`: what a
    sweep, the C export and `casmom.moment_function` need)."""
    if isinstance(system, SDE):
        system = make_system(system, "gaussian" if closure is None else closure)
    elif closure is not None:
        raise ValueError("closure= is only for an SDE; a MomentSystem already has its closure")
    if not isinstance(system, MomentSystem):
        raise TypeError(f"{who} needs a MomentSystem or an SDE, got {type(system).__name__}")
    if one_solve and not system.closure.one_solve:
        raise ValueError(
            f"{who} needs a closure whose solve is one CVODES integration of a fixed moment ODE; the "
            f"{system.closure.spec!r} closure is propagated by its own {system.closure.propagator!r} propagator "
            f"(e.g. a mixture's components split between solves): use casmom.propagate(..., closure="
            f"{system.closure.spec!r}) per point, or a closure such as 'gaussian' or 'cumulant:4'"
        )
    solver = Cvodes() if solver is None else solver
    if not isinstance(solver, Cvodes):
        raise TypeError(f"solver must be casmom.Cvodes(...), got {type(solver).__name__}")
    return system, solver
