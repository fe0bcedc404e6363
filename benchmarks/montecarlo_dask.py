"""The Monte Carlo on a Dask cluster: scaling on a 2-worker LocalCluster against the local run.

    python benchmarks/montecarlo_dask.py [--paths 200000] [--repeat 3]

Case
    The paper's rigid body (``casmom.models.get_case('rigid-body')``): ``--paths`` paths over
    t = 0..100 s, 1001 output times, dt = 0.1 s, seed 0, default chunking.

Timed in the same run, round robin (each entry once per repeat, best of ``--repeat``):
    local, 1 thread       the baseline: ``monte_carlo(...)``
    local, 2 threads      ``monte_carlo(..., workers=2)``
    Dask, 1 worker        ``monte_carlo(..., client=c1)``, a LocalCluster of 1 worker process x 1 thread
    Dask, 2 workers       ``monte_carlo(..., client=c2)``, a LocalCluster of 2 worker processes x 1 thread
Each cluster runs the call once before the timing (the engine's first trip to the workers
and the kernel's load there are one-time costs, reported apart).  Worker processes, not
threads of this process: what a real cluster is.

Reported: seconds, paths per second, the speed-up over the local baseline and the 2-worker
cluster over the 1-worker one (the scaling), and whether every statistic is bitwise the
local run's.  On a 2-core machine the ideal is 2x, if both cores are free: the local run on
2 threads against 1, in the same run, says how much parallelism the machine had to give
(other jobs take cores).  For the clusters also the workers' compute time (the task stream:
the chunks' compute intervals, summed) and the parallelism it implies, compute / wall; the
chunks' results travel back to this process, which merges them (per 1024-path block and
output time: 38 numbers for this case).

Writes ``benchmarks/results/montecarlo_dask.json``.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import sys
import time
from pathlib import Path

import distributed
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import write_result  # noqa: E402

from casmom.models import get_case  # noqa: E402
from casmom.montecarlo import monte_carlo  # noqa: E402


def _same(a, b) -> bool:
    fields = ("mean", "cov", "mean_se", "cov_se", "count")
    return all(np.array_equal(getattr(a, f), getattr(b, f)) for f in fields) and all(
        np.array_equal(a.invariants[u].var, b.invariants[u].var) for u in a.invariants)


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--paths", type=int, default=200_000)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args(argv)
    case = get_case("rigid-body")
    sde = case.factory()
    t = np.linspace(0.0, 100.0, 1001)
    load_before = os.getloadavg()
    kw = dict(mean0=case.mean0, cov0=case.cov0, samples=args.paths, seed=0, dt=0.1, progress=False)

    def cluster(n):
        lc = distributed.LocalCluster(n_workers=n, threads_per_worker=1, processes=True, host="127.0.0.1",
                                      dashboard_address=":0")
        return lc, distributed.Client(lc)

    clusters = {"Dask, 1 worker": cluster(1), "Dask, 2 workers": cluster(2)}
    try:
        entries = {
            "local, 1 thread": lambda: monte_carlo(sde, t, **kw),
            "local, 2 threads": lambda: monte_carlo(sde, t, workers=2, **kw),
            **{name: (lambda c=c: monte_carlo(sde, t, client=c, **kw)) for name, (_, c) in clusters.items()},
        }
        first = {}
        for name, (_, c) in clusters.items():
            c.wait_for_workers(len(c.scheduler_info()["workers"]) or 1)
            tic = time.perf_counter()
            entries[name]()
            first[name] = time.perf_counter() - tic
        best = dict.fromkeys(entries, float("inf"))
        compute = {}
        results = {}
        for _ in range(args.repeat):
            for name, fn in entries.items():
                with (distributed.get_task_stream(clusters[name][1]) if name in clusters
                      else contextlib.nullcontext()) as stream:
                    tic = time.perf_counter()
                    results[name] = fn()
                    wall = time.perf_counter() - tic
                if wall < best[name]:
                    best[name] = wall
                    if stream is not None:
                        compute[name] = sum(ss["stop"] - ss["start"] for task in stream.data
                                            for ss in task["startstops"] if ss["action"] == "compute")
    finally:
        for lc, c in clusters.values():
            c.close()
            lc.close()
    base = best["local, 1 thread"]
    ref = results["local, 1 thread"]
    rows = {name: {"seconds": s, "paths_per_s": args.paths / s, "speedup_vs_local_1_thread": base / s,
                   "bitwise_equal_to_local": _same(results[name], ref),
                   **({"worker_compute_s": compute[name], "parallelism": compute[name] / s} if name in compute else {})}
            for name, s in best.items()}
    out = {"paths": args.paths, "output_times": len(t), "repeat": args.repeat, "rows": rows,
           "first_call_s": first,
           "scaling_2_workers_over_1": best["Dask, 1 worker"] / best["Dask, 2 workers"],
           "local_2_threads_over_1": best["local, 1 thread"] / best["local, 2 threads"],
           "load_average_before_after": [load_before, os.getloadavg()],
           "backend": ref.meta["backend"], "chunk_size": ref.meta["chunk_size"]}
    print(f"rigid body, {args.paths} paths x 1000 steps, 1001 outputs; backend {ref.meta['backend']}, "
          f"chunks of {ref.meta['chunk_size']} paths; best of {args.repeat}")
    print(f"{'':18} {'seconds':>8} {'paths/s':>10} {'vs local 1 thread':>18} {'bitwise = local':>16} "
          f"{'worker compute':>15} {'parallelism':>12}")
    for name, r in rows.items():
        extra = (f" {r['worker_compute_s']:14.3f}s {r['parallelism']:12.2f}" if "parallelism" in r else "")
        print(f"{name:18} {r['seconds']:8.3f} {r['paths_per_s']:10.4g} {r['speedup_vs_local_1_thread']:17.2f}x "
              f"{str(r['bitwise_equal_to_local']):>16}{extra}")
    print(f"scaling, 2 workers over 1: {out['scaling_2_workers_over_1']:.2f}x (local 2 threads over 1 in the same run: "
          f"{out['local_2_threads_over_1']:.2f}x); load average {load_before[0]:.2f} before; first call (engine to "
          "the workers): " + ", ".join(f"{k} {v:.2f} s" for k, v in first.items()))
    print(f"wrote {write_result('montecarlo_dask', out)}")
    return out


if __name__ == "__main__":
    main()
