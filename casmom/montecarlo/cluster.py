"""Monte Carlo chunks as tasks of a Dask cluster (``monte_carlo(..., client=...)``).

The sampler's reproducibility design makes the distribution simple: a chunk is a range of
fixed blocks, each block draws from its own stream (`casmom.montecarlo.rng`), and the
per-block statistics are merged in block order on the caller's side
(`casmom.montecarlo.stats`).  So a chunk computed on any worker, once or again after its
worker died, gives the same per-block numbers, and the merged result is bitwise the one of a
local run with the same seed.

What travels: the run's plan, its random root and its engine, scattered once to every worker
(a compiled kernel travels as its C source and is loaded, or compiled, once per worker
process: `casmom.montecarlo.ckernel.CKernel`); per task only the block range; back, per
block and output time, the count, mean and co-moment sums.

Bounds.  At most ``window`` chunks are submitted and not yet merged (computing, waiting on a
worker or waiting here for an earlier chunk), so the memory of the caller and of every worker
stays bounded whatever the number of paths.  A worker that dies takes its running chunks with
it; the scheduler runs them again on another worker (``retries`` re-runs a chunk whose task
raised), and nothing is lost because nothing was merged before its turn.
"""

from __future__ import annotations

import uuid
from collections.abc import Callable, Iterator, Sequence

__all__ = ["connect", "ordered_map", "worker_resources", "SCHEDULER_TIMEOUT"]

#: Seconds to wait for a scheduler named by its address before giving up with a message.
SCHEDULER_TIMEOUT = 10.0


def _distributed():
    try:
        import distributed
    except ImportError as exc:  # optional dependency
        raise ImportError(
            "monte_carlo(client=...) needs dask.distributed, which is not installed; install the extra with "
            "`pip install casmom[dask]` (or `pip install dask distributed`), or run without client="
        ) from exc
    return distributed


def connect(client, timeout: float | None = None):
    """``(distributed.Client, owned)`` from a Client (``owned=False``: the caller keeps it) or
    a scheduler address such as ``'tcp://10.0.0.5:8786'`` (a Client opened here, which the
    caller must close).  An address with no scheduler behind it within ``timeout`` seconds
    (default `SCHEDULER_TIMEOUT`) is a ``ValueError`` naming it."""
    distributed = _distributed()
    timeout = SCHEDULER_TIMEOUT if timeout is None else timeout
    if isinstance(client, distributed.Client):
        if client.status not in ("running", "connecting", "newly-created"):
            raise ValueError(f"monte_carlo(client=...): the distributed.Client is {client.status!r}; pass an open one")
        return client, False
    if not isinstance(client, str):
        raise TypeError(
            f"client must be a distributed.Client or a scheduler address such as 'tcp://HOST:8786', "
            f"got {type(client).__name__}"
        )
    try:  # a malformed address fails here, before a Client half-exists (its cleanup would hang)
        scheme, location = distributed.comm.parse_address(client)
        if scheme in ("tcp", "tls"):
            distributed.comm.parse_host_port(location)
    except (ValueError, TypeError) as exc:
        raise ValueError(
            f"{client!r} is not a Dask scheduler address ({exc}); give one such as tcp://HOST:8786"
        ) from exc
    try:
        opened = distributed.Client(client, timeout=timeout, set_as_default=False)
    except (OSError, ValueError, TypeError) as exc:
        raise ValueError(
            f"could not reach the Dask scheduler at {client!r} within {timeout:g} s ({exc}); check the address "
            "(e.g. tcp://HOST:8786) and that `dask scheduler` is running there"
        ) from exc
    return opened, True


def worker_resources(client) -> list[tuple[str, int, int]]:
    """``(address, threads, memory limit in bytes or 0 for none)`` of every worker."""
    workers = client.scheduler_info().get("workers", {})
    return [(addr, int(w.get("nthreads", 1)), int(w.get("memory_limit") or 0)) for addr, w in workers.items()]


def ordered_map(client, fn: Callable, shared, specs: Sequence, *, window: int, retries: int = 1,
                on_done: Callable | None = None) -> Iterator:
    """Yield ``fn(shared, spec)`` for every spec, **in the order of** ``specs``, computed as
    Dask tasks with at most ``window`` specs submitted and not yet yielded.

    ``shared`` is scattered to every worker once.  ``on_done(spec)`` is called as each
    task finishes (in the order of completion: for a progress bar).  An exception of a task
    (after its retries) propagates; abandoning the iterator cancels what is still queued."""
    distributed = _distributed()
    specs = list(specs)
    if not specs:
        return
    token = uuid.uuid4().hex[:12]
    shared_future = client.scatter(shared, broadcast=True, hash=False)
    running = distributed.as_completed(loop=client.loop, with_results=True)  # not the default client: ours
    pending: dict = {}  # future -> index of its spec
    ready: dict[int, object] = {}
    submitted = emitted = 0
    try:
        while emitted < len(specs):
            while submitted < len(specs) and submitted - emitted < window:
                fut = client.submit(fn, shared_future, specs[submitted], pure=False, retries=retries,
                                    key=f"monte_carlo-chunk-{token}-{submitted}")
                pending[fut] = submitted
                running.add(fut)
                submitted += 1
            fut, result = next(running)
            i = pending.pop(fut)
            if on_done is not None:
                on_done(specs[i])
            ready[i] = result
            del fut, result  # the result lives only in ``ready`` until it is yielded
            while emitted in ready:
                yield ready.pop(emitted)
                emitted += 1
    finally:
        running.clear()
        if pending:  # an abandoned run (an exception, a KeyboardInterrupt) leaves nothing queued
            client.cancel(list(pending))
        client.cancel([shared_future])
