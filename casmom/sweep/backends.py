"""Where chunks of work run: one generic mechanism, "map a picklable chunk function over
chunk specs", shared by parameter sweeps and (later) the Monte Carlo engine.

A backend evaluates ``fn(shared, spec)`` for every ``spec`` of a sequence and yields
``(index, result)`` pairs *as they finish* (not in order), so that the caller can write
each result to disk at once and show progress::

    with LocalBackend() as backend:                      # or DaskBackend(client)
        for i, result in backend.map(fn, specs, shared):
            ...

``shared`` is the large, read-only part of the work (the serialized model, the grid): a
backend ships it to each worker once, not once per chunk (Dask: ``Client.scatter(...,
broadcast=True)``; local: passed by reference).  ``fn`` and every ``spec`` must be
picklable for `DaskBackend` (a module-level function, small tuples or
dataclasses of numbers); results too (numpy arrays, dicts).  ``threads_per_task`` says
how many threads one ``fn`` call may use itself (CasADi's ``map(N, 'thread', k)``), so
that a chunk function never oversubscribes the cores a backend gives it.

No module-level state: a backend is an object the caller creates (and closes).
"""

from __future__ import annotations

import multiprocessing
import os
from abc import ABC, abstractmethod
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, ThreadPoolExecutor, wait
from typing import Any

__all__ = ["Backend", "LocalBackend", "DaskBackend", "resolve_backend"]


def _cpu_count() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


class Backend(ABC):
    """Runs ``fn(shared, spec)`` for each spec; see the module docstring."""

    #: Short name recorded in results (``'local'``, ``'dask'``).
    name: str = "backend"

    @property
    @abstractmethod
    def threads_per_task(self) -> int:
        """Threads one ``fn`` call may use for itself."""

    @abstractmethod
    def map(self, fn: Callable[[Any, Any], Any], specs: Sequence, shared: Any = None) -> Iterator[tuple[int, Any]]:
        """Yield ``(i, fn(shared, specs[i]))`` for every ``i``, in order of completion.

        An exception raised by ``fn`` propagates out of the iterator; results already
        yielded stay with the caller (a chunk function that must not sink the whole
        run catches its own failures and returns them as data)."""

    @property
    def concurrency(self) -> int:
        """How many chunk functions run at once (callers size chunks from it)."""
        return 1

    def describe(self) -> dict:
        return {"name": self.name, "threads_per_task": self.threads_per_task}

    def close(self) -> None:  # noqa: B027 -- optional hook, deliberately not abstract
        """Release what the backend started (nothing, unless it started it)."""

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class LocalBackend(Backend):
    """Chunks on this machine.

    ``workers`` chunk functions run at once (1: one after the other, in the calling
    thread); each may use ``threads // workers`` threads itself.  For sweeps the default
    (``workers=1``, all cores inside each chunk through CasADi's threaded ``map``) needs
    one Python call per chunk and no Python thread per point.  Work that parallelizes
    in Python threads instead (numpy kernels that release the GIL, such as Monte Carlo
    chunks) uses ``workers=threads``.

    ``processes=True`` runs the ``workers`` chunk functions in a pool of worker
    processes (``spawn``: nothing inherited but what is pickled), created at the first
    `map` and kept until `close` -- reuse one backend for several sweeps.
    CasADi's threaded map scales poorly (measured in ``benchmarks/bench_sweep.py``:
    1.04-1.2x on 2 threads): its CVODES interface reads the process CPU clock twice per
    right-hand-side call, and each read sums the CPU time of all the process's threads,
    taking the other running thread's run-queue lock in the kernel; separate processes do
    not share that contention (1.8x over one thread in the same run).
    """

    name = "local"

    def __init__(self, workers: int | None = None, threads: int | None = None, *, processes: bool = False):
        if not isinstance(processes, bool):
            raise TypeError(f"LocalBackend(processes=...) must be True or False, got {processes!r}")
        threads = _cpu_count() if threads is None else threads
        workers = (threads if processes else 1) if workers is None else workers
        for label, v in (("workers", workers), ("threads", threads)):
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ValueError(f"LocalBackend({label}=...) must be a positive int, got {v!r}")
        self.workers = workers
        self.threads = max(threads, workers)
        self.processes = processes
        self._pool = None

    @property
    def threads_per_task(self) -> int:
        return max(1, self.threads // self.workers)

    @property
    def concurrency(self) -> int:
        return self.workers

    def map(self, fn, specs, shared=None):
        specs = list(specs)
        if self.workers == 1 and not self.processes:
            for i, spec in enumerate(specs):
                yield i, fn(shared, spec)
            return
        if self.processes:
            if self._pool is None:
                self._pool = ProcessPoolExecutor(self.workers, mp_context=multiprocessing.get_context("spawn"))
            yield from _bounded(self._pool, fn, specs, shared, self.workers)
            return
        with ThreadPoolExecutor(max_workers=self.workers) as pool:
            yield from _bounded(pool, fn, specs, shared, self.workers)

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(cancel_futures=True)
            self._pool = None

    def describe(self) -> dict:
        return {**super().describe(), "workers": self.workers, "threads": self.threads, "processes": self.processes}

    def __repr__(self) -> str:
        return f"LocalBackend(workers={self.workers}, threads={self.threads}, processes={self.processes})"


def _bounded(pool, fn, specs, shared, in_flight: int):
    """Yield ``(i, fn(shared, specs[i]))`` as they finish, with at most ``in_flight``
    submitted at once: results are handed back (and written to disk) while the rest
    run, and memory stays bounded."""
    pending = {}
    todo = iter(enumerate(specs))
    try:
        for i, spec in todo:
            pending[pool.submit(fn, shared, spec)] = i
            if len(pending) >= in_flight:
                break
        while pending:
            done, _ = wait(pending, return_when=FIRST_COMPLETED)
            for fut in done:
                i = pending.pop(fut)
                yield i, fut.result()
                nxt = next(todo, None)
                if nxt is not None:
                    pending[pool.submit(fn, shared, nxt[1])] = nxt[0]
    finally:
        for fut in pending:
            fut.cancel()


def _import_distributed():
    try:
        import distributed
    except ImportError as exc:  # optional dependency
        raise ImportError(
            "the Dask backend needs dask.distributed, which is not installed; install the "
            "extra with `pip install casmom[dask]` (or `pip install dask distributed`)"
        ) from exc
    return distributed


class DaskBackend(Backend):
    """Chunks on the workers of a ``dask.distributed`` cluster.

    Pass a ``distributed.Client`` (left open when the backend closes: the caller owns
    it) or a scheduler ``address`` such as ``'tcp://10.0.0.5:8786'`` (a Client is then
    opened, and closed with the backend).  ``shared`` is scattered to every worker
    once (``broadcast=True``) and each task receives the worker's copy, so a chunk
    function that caches what it builds from ``shared`` (a CasADi integrator) on that
    object builds it once per worker, not once per chunk.  Each task runs on one
    worker thread (``threads_per_task = 1``); the cluster's threads are the
    parallelism.  ``retries`` re-runs a task whose worker died.
    """

    name = "dask"

    def __init__(self, client=None, *, address: str | None = None, timeout: float = 30.0, retries: int = 1):
        distributed = _import_distributed()
        if (client is None) == (address is None):
            raise ValueError(
                "DaskBackend needs exactly one of client= (a distributed.Client) or address= "
                f"(a scheduler address such as 'tcp://127.0.0.1:8786'); got client={client!r}, address={address!r}"
            )
        if client is not None and not isinstance(client, distributed.Client):
            raise TypeError(f"DaskBackend(client=...) must be a distributed.Client, got {type(client).__name__}")
        self._owns = client is None
        if client is None:
            try:
                client = distributed.Client(address, timeout=timeout)
            except OSError as exc:
                raise ValueError(
                    f"could not reach the Dask scheduler at {address!r} within {timeout:g} s ({exc}); "
                    "check the address (e.g. tcp://HOST:8786) and that `dask scheduler` is running"
                ) from exc
        self.client = client
        self.retries = int(retries)

    @property
    def threads_per_task(self) -> int:
        return 1

    @property
    def concurrency(self) -> int:
        workers = self.client.scheduler_info().get("workers", {})
        return max(1, sum(w.get("nthreads", 1) for w in workers.values()))

    def map(self, fn, specs, shared=None):
        distributed = _import_distributed()
        specs = list(specs)
        if not specs:
            return
        shared_future = self.client.scatter(shared, broadcast=True, hash=False)
        futures = {
            self.client.submit(fn, shared_future, spec, pure=False, retries=self.retries): i
            for i, spec in enumerate(specs)
        }
        try:
            for fut, result in distributed.as_completed(list(futures), with_results=True):
                i = futures.pop(fut)
                yield i, result
        finally:
            # An abandoned iteration (an exception, a kill) must not leave work queued.
            if futures:
                self.client.cancel(list(futures))
            self.client.cancel([shared_future])

    def describe(self) -> dict:
        info = self.client.scheduler_info() if self.client.status == "running" else {}
        workers = info.get("workers", {})
        return {
            **super().describe(),
            "scheduler": info.get("address"),
            "workers": len(workers),
            "threads": sum(w.get("nthreads", 0) for w in workers.values()),
        }

    def close(self) -> None:
        if self._owns:
            self.client.close()

    def __repr__(self) -> str:
        return f"DaskBackend({self.client!r})"


def resolve_backend(backend="local", *, scheduler: str | None = None) -> tuple[Backend, bool]:
    """``(backend object, owned)`` from ``'local'``, ``'dask'`` (with ``scheduler=``
    ADDRESS), a `Backend`, or a ``distributed.Client``; ``owned`` says whether the
    caller must close it."""
    if isinstance(backend, Backend):
        if scheduler is not None:
            raise ValueError("scheduler= is only for backend='dask'; a Backend object is already configured")
        return backend, False
    if isinstance(backend, str):
        if backend == "local":
            if scheduler is not None:
                raise ValueError(f"scheduler={scheduler!r} needs backend='dask', got backend='local'")
            return LocalBackend(), True
        if backend == "dask":
            if scheduler is None:
                raise ValueError(
                    "backend='dask' needs scheduler='tcp://HOST:PORT' (or pass a distributed.Client "
                    "or DaskBackend(client) as backend=)"
                )
            return DaskBackend(address=scheduler), True
        raise ValueError(f"backend must be 'local', 'dask', a Backend or a distributed.Client, got {backend!r}")
    if type(backend).__module__.split(".")[0] == "distributed" and type(backend).__name__ == "Client":
        return DaskBackend(backend), True  # the wrapper is ours to close; the Client stays open
    raise TypeError(
        f"backend must be 'local', 'dask', a casmom Backend or a distributed.Client, got {type(backend).__name__}"
    )
