"""Parameter sweeps: the moment ODE over product grids and zipped lists of parameters and
initial moments, in chunks, on local threads or a Dask cluster; failures isolated,
checkpoints resumable, sensitivities from CVODES.

A sweep evaluates, for every point ``z`` of the grid, the moments a single
[`propagate`][casmom.propagate] call would give,

    m(t) solves dm/dt = r(t, m, p),  m(t0) = initial(mean0, cov0, p),

and keeps the outputs asked for (``'K.var'`` at the final time, ``'mean@t'`` over the
grid, ...), and optionally their derivatives ``d out / d theta`` with respect to named
quantities (see [`sensitivity`][casmom.sensitivity]).

Names of swept quantities are written as in Python: a declared parameter ``'Q'``, a
component ``'J[1]'`` (a matrix parameter ``'A[0,1]'``, column-major inside), the initial
mean ``'mean0[2]'`` and covariance ``'cov0[0,1]'`` (sets both symmetric entries).
``grid`` axes form a product (C order, first name slowest); ``zip`` lists (all the same
length) run together along one more dimension named ``'zip'``, last.
"""

from __future__ import annotations

import hashlib
import importlib.util
import json
import os
import time
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import asdict, replace
from pathlib import Path

import casadi as ca
import numpy as np

from ..checks import check_memory, check_time_grid
from ..codegen.compiler import CompileError, CompilerNotFoundError, UnsafeCacheError, compiled_rhs, find_compiler
from ..estimate import estimator_of, refined_system
from ..files import check_writable
from ..moments.system import MomentSystem
from ..progress import Progress, progress_mode
from ..propagate import Cvodes, system_and_solver
from ..sde import SDE
from .backends import Backend, DaskBackend, LocalBackend, resolve_backend
from .kernel import STATUS_NAMES, ChunkSpec, OutputSel, ParamCheck, SweepPlan, run_chunk
from .result import SweepResult, plot_heatmap, plot_line
from .sensitivity import choose_mode, seed_matrix
from .spec import build_axes, parse_output, select_outputs, target, variable_info
from .store import ChunkStore, parts_directory, stored_chunk_size

__all__ = [
    "sweep",
    "SweepResult",
    "Backend",
    "LocalBackend",
    "DaskBackend",
    "plot_heatmap",
    "plot_line",
    "parse_output",
    "estimate_bytes",
]

_CHUNK_BYTES = 32 * 2**20  # working memory a chunk aims at (its packed moments over time)

#: The default sweep compiles its right-hand side from this many instructions up: below, calling
#: the compiled library costs more than it saves (benchmarks/README.md, "Thresholds").
SWEEP_COMPILE_MIN_INSTRUCTIONS = 400


# -- memory --------------------------------------------------------------------------------
def estimate_bytes(
    npoints: int, outputs: Sequence[OutputSel], *, k: int, size: int, n_out: int, nt: int, chunk: int,
    threads: int = 1,
) -> dict:
    """Bytes the sweep holds: the results of every point (its outputs and ``k``
    derivatives of each, 8 bytes a number, plus status and a message slot), and the
    working arrays of one chunk: its inputs, the requested outputs and derivatives of its
    points and two check numbers each, twice (CasADi's buffers and the chunk's arrays), and
    per CasADi thread the one point in flight: its moments and output map over the ``nt``
    grid times (``size + n_out`` numbers a time) and CVODES' vectors (about 25 of
    ``size``).  The other moments over the grid never leave CasADi: the output map is
    evaluated and copied out at the requested times only, and the finiteness and PSD
    checks at every grid time run inside the call (only a point that fails the PSD test
    has its covariance trajectory computed again, one point's worth)."""
    per_point = sum(int(np.prod(s.per_point, dtype=np.int64)) for s in outputs)
    results = npoints * (8 * per_point * (1 + k) + 1 + 16)
    in_flight = max(1, int(threads)) * 8 * (nt * (size + n_out) * (1 + k) + 25 * size)
    working = chunk * 8 * (2 * per_point * (1 + k) + 2 * (size + 4)) + in_flight
    return {"results": int(results), "per_chunk": int(working)}


# -- the entry point --------------------------------------------------------------------------
def sweep(
    system: MomentSystem | SDE,
    *,
    grid: Mapping[str, object] | None = None,
    zip: Mapping[str, object] | None = None,  # noqa: A002 -- the name the API documents
    outputs: Sequence[str] | str | None = None,
    t,
    mean0,
    cov0,
    params: Mapping[str, object] | None = None,
    closure: str | None = None,
    solver: Cvodes | None = None,
    sensitivities: bool | Sequence[str] = False,
    sensitivity_mode: str = "auto",
    backend: str | Backend | object = "local",
    scheduler: str | None = None,
    chunk_size: int | None = None,
    store: str | os.PathLike | None = None,
    progress: bool | str | object = "auto",
    memory_limit: int | None = None,
    error_estimate: bool | str = False,
) -> SweepResult:
    """Moments of ``system`` at every point of a parameter grid.

    Parameters
    ----------
    system : MomentSystem, or an SDE (built with ``closure``, default ``'gaussian'``)
    grid : name -> values; a product over the names, first name slowest
    zip : name -> values, all the same length: one more dimension ``'zip'``, last
    outputs : e.g. ``['K.mean', 'K.var']`` (final time), ``['mean@t']`` (series),
        ``['cov@50']`` (a grid time); default: mean, cov and every invariant's mean and
        variance at the final time (see `parse_output`)
    t : time grid (``t[0]`` initial), or a final time ``T`` meaning ``[0, T]``
    mean0, cov0 : initial state as for [`propagate`][casmom.propagate] (swept names override)
    params : fixed parameter values (defaults fill the rest; swept names override)
    solver : [`Cvodes`][casmom.Cvodes] options (the same as propagate's).  Default: ``Cvodes()``
        with the right-hand side compiled to C (``compiled=True``) when a C compiler is found,
        else in CasADi's virtual machine (same tolerances and numbers either way;
        ``meta['rhs_evaluation']`` says which and why).  Pass ``solver=Cvodes()`` for the
        virtual machine regardless
    sensitivities : ``True`` (w.r.t. every swept scalar name) or names (any scalar
        quantity, swept or not): adds ``d out / d name`` from CVODES' sensitivities
    sensitivity_mode : ``'forward'``, ``'adjoint'`` or ``'auto'`` (see [`sensitivity`][casmom.sensitivity])
    backend : ``'local'`` (all cores, CasADi threads), ``'dask'`` with ``scheduler=``
        address, a ``distributed.Client``, or a `Backend`
    chunk_size : points per chunk, and per checkpoint file (default: about four chunks
        per concurrent task, at most 4096 and what fits ``_CHUNK_BYTES``; a resumed run
        reuses its checkpoint's)
    store : result file (``.nc`` or ``.npz``); chunks are checkpointed in
        ``<store>.parts/`` as they finish, and the same call resumes from them
    progress : ``'auto'`` (a bar with the time left when stderr is a terminal), ``True``
        (a bar on stderr regardless), ``False``, or a callable ``f(done, total, elapsed_s,
        eta_s)`` ([`Progress`][casmom.progress.Progress])
    memory_limit : bytes the sweep may hold (default half the physical memory)
    error_estimate : ``False`` (the default here: a sweep is many solves), or ``True`` /
        ``'refinement'``: the same sweep again with the closure's refinement
        ([`refined_system`][casmom.estimate.refined_system]), ``SweepResult.meta['error_estimate']`` naming it
        and ``SweepResult.error[var]`` the entrywise ``|refined - closure|`` of every output
        (NaN where either point failed).  ``'sampled'`` is refused: its Monte Carlo per point
        would dwarf the sweep -- propagate the points of interest with ``error_estimate=True``

    Notes
    -----
    Every point carries a status (``SweepResult.status``) and a message; one that cannot
    be integrated never stops the others.  Bad input (unknown names, empty or
    inconsistent axes, a sweep too large for the memory, an unwritable store) raises
    ``ValueError``/``TypeError`` before any work.
    """
    tic = time.perf_counter()
    progress = progress_mode(progress)
    default_solver = solver is None
    system, solver = system_and_solver(system, closure, solver, "sweep", one_solve=True)
    if error_estimate is not False:
        return _with_error_estimate(system, error_estimate, dict(
            grid=grid, zip=zip, outputs=outputs, t=t, mean0=mean0, cov0=cov0, params=params,
            solver=None if default_solver else solver, sensitivities=sensitivities, sensitivity_mode=sensitivity_mode,
            backend=backend, scheduler=scheduler, chunk_size=chunk_size, store=store, progress=progress,
            memory_limit=memory_limit))
    sde = system.sde
    t = check_time_grid([0.0, float(t)] if np.ndim(t) == 0 else t)
    values = sde.resolve_params(params)
    sde.check_noise_cov(values, float(t[0]))
    mean0, cov0 = system.sde.initial_state(mean0, cov0)
    axes, dims, shape, coords, coord_dims, info = build_axes(sde, grid, zip)
    sels = select_outputs(system, outputs, t)
    store = _check_store(store)
    npoints = int(np.prod(shape, dtype=object))

    wrt, seeds, mode = _sensitivity_setup(sde, sensitivities, sensitivity_mode, info, sels, system)
    if chunk_size is not None and (
        not isinstance(chunk_size, (int, np.integer)) or isinstance(chunk_size, bool) or chunk_size < 1
    ):
        raise ValueError(f"chunk_size must be a positive int (points per chunk), got {chunk_size!r}")
    solver, rhs_info = _rhs_evaluation(system, solver, default_solver, bool(wrt))
    backend_obj, owned = resolve_backend(backend, scheduler=scheduler)
    try:
        per_point = sum(int(np.prod(s.per_point, dtype=np.int64)) for s in sels) * (1 + len(wrt))
        chunk = _chunk_size(chunk_size, npoints, per_point, store, backend_obj.concurrency)
        n_out = sum(system.outputs.numel_out(i) for i in range(system.outputs.n_out()))
        est = estimate_bytes(npoints, sels, k=len(wrt), size=system.size, n_out=n_out, nt=len(t), chunk=chunk,
                             threads=backend_obj.threads_per_task)
        # Working arrays of the chunks in flight live in this process only for the local backend.
        in_flight = backend_obj.concurrency if isinstance(backend_obj, LocalBackend) else 1
        _check_memory(est, in_flight, npoints, memory_limit)
        base_z = np.concatenate([sde.flat_params(values), mean0, cov0.ravel(order="F")])
        swept_params = {
            info[a.name]["param"].name: info[a.name]["param"] for a in axes if info[a.name]["param"] is not None
        }
        checks, start = [], 0
        for prm in sde.params:
            if prm.name in swept_params and (prm.positive or prm.nonnegative):
                checks.append(ParamCheck(prm.name, start, prm.size, prm.positive, prm.nonnegative, prm.description))
            start += prm.size
        plan = SweepPlan(
            blobs=_blobs(system),
            solver=solver,
            t=t,
            shape=shape,
            axes=tuple(axes),
            base_z=base_z,
            n=system.n,
            n_p=len(sde.flat_params(values)),
            size=system.size,
            outputs=sels,
            seeds=seeds,
            sens_mode=mode,
            checks=tuple(checks),
            check_noise=bool(swept_params),
            check_cov0=any(a.target == "cov0" for a in axes),
            threads=backend_obj.threads_per_task,
            compiled_by_default=rhs_info["chosen"] == "default" and rhs_info["compiled"],
        )
        specs = [ChunkSpec(i, s, min(s + chunk, npoints)) for i, s in enumerate(range(0, npoints, chunk))]
        fingerprint = _fingerprint(system, plan, dims, sels, wrt, chunk)
        result = _run(plan, specs, backend_obj, store, fingerprint, progress, npoints, wrt)
        backend_info = backend_obj.describe()
    finally:
        if owned:
            backend_obj.close()
    status_codes, messages, vals, sens, counts = result
    status = np.array(STATUS_NAMES, dtype=object)[status_codes].reshape(shape)
    message = np.full(npoints, "", dtype=object)
    for i, msg in messages.items():
        message[i] = msg
    out = SweepResult(
        dims=dims,
        coords=coords,
        coord_dims=coord_dims,
        values={k: v.reshape(shape + v.shape[1:]) for k, v in vals.items()},
        status=status,
        message=message.reshape(shape),
        t=t,
        variables={s.var: variable_info(system, s, t) for s in sels},
        sensitivities={k: v.reshape(shape + v.shape[1:]) for k, v in sens.items()},
        wrt=tuple(wrt),
        meta={
            "model": sde.name,
            "closure": system.closure.describe(),
            "state_names": list(system.state_names),
            "solver": {"name": "cvodes", **asdict(solver)},
            "rhs_evaluation": rhs_info,
            "backend": backend_info,
            "chunk_size": chunk,
            "chunks": len(specs),
            "chunks_computed": counts[0],
            "chunks_loaded": counts[1],
            "function_builds": counts[2],
            "sensitivity_mode": mode,
            "params": {k: v.tolist() for k, v in values.items()},
            "mean0": mean0.tolist(),
            "cov0": cov0.tolist(),
            "units": dict(sde.units),
            "axis_units": {name: info[name]["unit"] for name in info},
            "wrt_units": [(info.get(name) or target(name, sde))["unit"] for name in wrt],
            "elapsed_s": time.perf_counter() - tic,
        },
    )
    if store is not None:
        out.save(store)
    return out


def _with_error_estimate(system: MomentSystem, mode, kw: dict) -> SweepResult:
    """The sweep of ``system`` and the same sweep of its refinement, ``error = |refined - it|``."""
    if mode not in (True, "refinement"):
        raise ValueError(
            f"sweep(error_estimate=...) takes False (default), True or 'refinement', got {mode!r}: a sampled "
            f"check per point would run a Monte Carlo per point; propagate the points of interest with "
            f"error_estimate=True (or 'sampled')"
        )
    out = sweep(system, **kw)
    refined = refined_system(system)
    if isinstance(refined, str):
        return replace(out, meta={**out.meta, "error_estimate": {"estimator": "none", "note": refined}})
    ref = sweep(refined, **{**kw, "store": None, "sensitivities": False})
    error = {var: np.abs(ref.values[var] - v) for var, v in out.values.items() if var in ref.values}
    info = {"estimator": estimator_of(system), "refinement": refined.closure.spec,
            "note": "|refined - closure| per point and output (the sweep's estimate has no sampled leg)"}
    return replace(out, error=error, meta={**out.meta, "error_estimate": info})


def _rhs_evaluation(system: MomentSystem, solver: Cvodes, default: bool, sens: bool) -> tuple[Cvodes, dict]:
    """The solver a sweep runs with, and how its right-hand side is evaluated.

    Asked for (``solver=`` given): as given.  Default (``solver=None``): ``Cvodes()`` with
    ``compiled=True`` when the right-hand side has at least
    `SWEEP_COMPILE_MIN_INSTRUCTIONS` instructions and a C compiler is found -- the
    right-hand side and its Jacobian as
    C, compiled once into the on-disk cache (``casmom.codegen.compiler``; a later sweep of the
    same system, in any process, only loads the library) and evaluated at a fraction of the
    cost of CasADi's virtual machine, with the same operations and hence the same numbers.
    Without a compiler, or when compiling fails (a warning then says why), the virtual
    machine; also with ``sensitivities=``, whose CVODES sensitivity equations need second
    derivatives, which the compiled library does not provide.  ``meta['rhs_evaluation']``
    records which, and why."""
    if not default:
        if solver.compiled and sens:
            raise ValueError(
                "sensitivities= with Cvodes(compiled=True): CVODES' sensitivity equations need second "
                "derivatives of the right-hand side, which the compiled library does not provide; pass "
                "solver=Cvodes() (or leave solver= out) for sensitivities"
            )
        return solver, {"compiled": solver.compiled, "chosen": "solver= as given"}
    if sens:
        return solver, {"compiled": False, "chosen": "default", "reason": (
            "CasADi's virtual machine: sensitivities need second derivatives of the right-hand side")}
    size = system.rhs.n_instructions()
    if size < SWEEP_COMPILE_MIN_INSTRUCTIONS:
        return solver, {"compiled": False, "chosen": "default", "reason": (
            f"CasADi's virtual machine: the right-hand side has {size} instructions, fewer than "
            f"{SWEEP_COMPILE_MIN_INSTRUCTIONS}, below which a compiled call costs more than it saves")}
    try:
        compiler = find_compiler()
    except CompilerNotFoundError as exc:
        return solver, {"compiled": False, "chosen": "default", "reason": f"CasADi's virtual machine: {exc}"}
    try:
        compiled_rhs(system.rhs, system.cache.compiled)  # compiled (or loaded) once, here
    except (CompileError, UnsafeCacheError, OSError) as exc:
        warnings.warn(
            f"sweep: compiling the right-hand side failed, so it runs in CasADi's virtual machine (slower, same "
            f"numbers): {exc}", RuntimeWarning, stacklevel=3,
        )
        return solver, {"compiled": False, "chosen": "default", "reason": f"CasADi's virtual machine: {exc}"}
    return replace(solver, compiled=True), {
        "compiled": True, "chosen": "default", "reason": f"compiled C ({' '.join(compiler)})",
    }


def _sensitivity_setup(sde, sensitivities, mode, info, sels, system):
    if sensitivities is False or sensitivities is None:
        if mode != "auto":
            raise ValueError(f"sensitivity_mode={mode!r} without sensitivities=; pass sensitivities=True or names")
        return (), None, None
    if sensitivities is True:
        wrt = [name for name, tgt in info.items() if tgt["shape"] == ()]
        if not wrt:
            raise ValueError(
                "sensitivities=True needs a scalar swept name (e.g. 'J[1]'); whole vectors such as "
                f"{list(info)} are swept: name the components, e.g. sensitivities=['J[0]', 'J[1]']"
            )
    elif isinstance(sensitivities, str):
        wrt = [sensitivities]
    else:
        wrt = list(sensitivities)
    if not wrt:
        raise ValueError("sensitivities= is empty: pass True or names such as ['J[1]', 'Q[0]']")
    directions = []
    for name in wrt:
        tgt = info.get(name) or target(name, sde)
        if tgt["shape"] != ():
            raise ValueError(f"sensitivity with respect to {name!r}: name one scalar, e.g. {name}[0]")
        directions.append((tgt["target"], tgt["offsets"][0]))
    if len(set(wrt)) != len(wrt):
        raise ValueError(f"sensitivities= names a quantity twice: {wrt}")
    S = seed_matrix(directions, n_p=int(sde.param_vector.numel()), n=sde.n)
    ny = sum(int(np.prod(s.per_point, dtype=np.int64)) for s in sels)
    return tuple(wrt), S, choose_mode(mode, k=len(wrt), ny=ny)


def _chunk_size(chunk_size, npoints, per_point, store, concurrency) -> int:
    """Points per chunk: as asked; else the size an existing checkpoint of ``store`` was
    made with (resuming must cut the grid the same way); else about four chunks per
    concurrent task (balance, and progress to report), at most 4096 points and at most
    the points whose requested outputs (and derivatives) fill ``_CHUNK_BYTES``."""
    if chunk_size is not None:
        return int(min(chunk_size, npoints))
    if store is not None:
        stored = stored_chunk_size(store)
        if stored is not None:
            return int(min(stored, npoints))
    per = 8 * 4 * max(per_point, 1)
    chunk = min(4096, max(64, -(-npoints // (4 * concurrency))), max(1, _CHUNK_BYTES // per))
    return int(max(1, min(chunk, npoints)))


def _check_memory(est: dict, in_flight: int, npoints: int, memory_limit) -> None:
    check_memory(
        {"results": est["results"], f"{in_flight} chunk(s) in flight": in_flight * est["per_chunk"]},
        memory_limit, who=f"this sweep of {npoints} points",
        fix="use fewer points, fewer outputs or outputs at one time (not '@t'), a smaller chunk_size, "
            "or raise memory_limit=",
    )


def _check_netcdf_writer(path: Path) -> None:
    """Fail before any work, not after it, when the .nc result could not be written."""
    if importlib.util.find_spec("xarray") is None:
        raise ImportError(f"writing {path} needs xarray: `pip install casmom[xarray]`, or use a .npz file name")
    if importlib.util.find_spec("netCDF4") is None and importlib.util.find_spec("h5netcdf") is None:
        raise ImportError(f"writing {path} needs a NetCDF engine: `pip install netCDF4` (or h5netcdf), or use .npz")


def _blobs(system: MomentSystem) -> dict[str, str]:
    sde = system.sde
    noise = ca.Function("noise", [sde.time, sde.param_vector], [sde.noise_cov])
    return {
        "rhs": system.rhs.serialize(),
        "initial": system.initial.serialize(),
        "outputs": system.outputs.serialize(),
        "noise": noise.serialize(),
    }


def _sha(obj) -> str:
    h = hashlib.sha256()
    if isinstance(obj, np.ndarray):
        h.update(str(obj.shape).encode())
        h.update(np.ascontiguousarray(obj, dtype=float).tobytes())
    else:
        h.update(json.dumps(obj, sort_keys=True, default=str).encode())
    return h.hexdigest()


def _fingerprint(system, plan: SweepPlan, dims, sels, wrt, chunk) -> dict[str, str]:
    """A hash per part of what the sweep computes, so that a stale checkpoint is named."""
    model = hashlib.sha256(
        "\0".join(plan.blobs[k] for k in ("rhs", "initial", "outputs", "noise")).encode()
    ).hexdigest()
    grid = hashlib.sha256()
    for ax in plan.axes:
        grid.update(f"{ax.name}|{ax.dim}|{ax.target}|{ax.offsets}".encode())
        grid.update(_sha(ax.values).encode())
    return {
        "model": model,
        "grid": grid.hexdigest() + _sha(list(dims))[:8],
        "fixed values (params, mean0, cov0)": _sha(plan.base_z),
        "time grid": _sha(plan.t),
        "outputs": _sha([(s.var, s.times, s.series) for s in sels]),
        "sensitivities": _sha([list(wrt), plan.sens_mode]),
        "solver": _sha(asdict(plan.solver)),
        "chunk_size": _sha(chunk),
    }


def _check_store(store) -> Path | None:
    """The result file ``store`` checked before any work: its suffix, its directory, that
    it can be written (and for ``.nc`` that a NetCDF writer is installed)."""
    if store is None:
        return None
    path = Path(store)
    if path.suffix not in (".nc", ".npz"):
        raise ValueError(f"store={str(store)!r}: the result file must end in .nc or .npz")
    if not path.parent.exists():
        raise ValueError(f"store={str(store)!r}: directory {path.parent} does not exist; create it first")
    check_writable(path, what="store= result file")
    parts = parts_directory(path)
    if parts.exists() and not (parts.is_dir() and os.access(parts, os.W_OK | os.X_OK)):
        raise ValueError(
            f"store={str(store)!r}: its checkpoint directory {parts} is not a writable directory; "
            f"remove it or use another output file"
        )
    if path.suffix == ".nc":
        _check_netcdf_writer(path)
    return path


def _run(plan, specs, backend, store, fingerprint, progress, npoints, wrt):
    status = np.full(npoints, -1, np.int8)
    messages: dict[int, str] = {}
    vals = {s.var: np.full((npoints,) + s.per_point, np.nan) for s in plan.outputs}
    k = len(wrt)
    sens = {s.var: np.full((npoints, k) + s.per_point, np.nan) for s in plan.outputs} if k else {}

    def shapes(spec: ChunkSpec) -> dict[str, tuple[int, ...]]:
        n = spec.stop - spec.start
        out = {"status": (n,)}
        for sel in plan.outputs:
            out[f"value:{sel.var}"] = (n,) + sel.per_point
            if k:
                out[f"sens:{sel.var}"] = (n, k) + sel.per_point
        return out

    def absorb(spec: ChunkSpec, arrays: dict, msgs: dict[int, str]) -> None:
        sl = slice(spec.start, spec.stop)
        status[sl] = arrays["status"]
        for var in vals:
            vals[var][sl] = arrays[f"value:{var}"]
            if k:
                sens[var][sl] = arrays[f"sens:{var}"]
        for j, msg in msgs.items():
            messages[spec.start + j] = msg

    chunk_store = None
    loaded: set[int] = set()
    if store is not None:
        chunk_store = ChunkStore(store, fingerprint, nchunks=len(specs), chunk_size=specs[0].stop - specs[0].start)
    try:
        if chunk_store is not None:
            for i in sorted(chunk_store.finished()):
                got = chunk_store.load(i, specs[i].start, specs[i].stop, shapes(specs[i]))
                if got is not None:  # else: warned, and computed again below
                    absorb(specs[i], *got)
                    loaded.add(i)
        todo = [s for s in specs if s.index not in loaded]
        builds = 0
        done_before = sum(s.stop - s.start for s in specs if s.index in loaded)
        with Progress(npoints, mode=progress, initial=done_before, desc="sweep", unit="pt") as bar:
            for j, res in backend.map(run_chunk, todo, plan):
                spec = todo[j]
                builds += bool(res.get("built"))
                arrays = {"status": res["status"]}
                arrays.update({f"value:{v}": a for v, a in res["values"].items()})
                arrays.update({f"sens:{v}": a for v, a in res.get("sensitivities", {}).items()})
                if chunk_store is not None:
                    chunk_store.save(spec.index, spec.start, spec.stop, arrays, res["messages"])
                absorb(spec, arrays, res["messages"])
                bar.update(spec.stop - spec.start)
    finally:
        if chunk_store is not None:
            chunk_store.close()
    return status, messages, vals, sens, (len(todo), len(loaded), builds)


# Re-exported for the command line and for users who build stores by hand.
__all__ += ["parts_directory"]
