"""Monte Carlo engine: the paper's rigid-body case against a plain numpy Euler-Maruyama.

    python benchmarks/bench_montecarlo.py [--repeat 3] [--paths 10000] [--steps 1000] [--big 1000000]

Case
    Rigid body, the paper's parameters (J = diag(10, 12, 14), Q = diag(0.005, 0.002, 0.003),
    mean0 = 0.02 (1,1,1), cov0 = 2e-5 I), ``--paths`` paths x ``--steps`` steps of
    dt = 0.1 s, an output time every step (t = 0..100 s, 1001 outputs).

Timed in the same process, round robin (each candidate once per repeat, best of ``--repeat``),
with one BLAS thread (``--blas-threads default`` to leave it to numpy; see below)
    baseline numpy EM      : a hand-written vectorized Euler-Maruyama (below), paths only
    baseline numpy EM+stats: the same plus ``mean`` and ``np.cov`` at every output time
    baseline numpy Heun+stats: a hand-written vectorized stochastic Heun, the same statistics
    numpy normals alone    : ``Generator.standard_normal((3, N))`` per step, nothing else
    C normals alone        : the kernel's ziggurat (xoshiro256++ lanes) for the same number of variates
    casmom sampler (em/heun/platen, C): the compiled kernel advancing the paths, no statistics
    casmom monte_carlo(...): the public call end to end (initial draw, steps, per-output
        mean/cov/invariant moments with standard errors, merge, result), C and numpy backends
Reported: seconds, ns per path-step, ratio baseline / casmom.

Memory
    Peak traced allocation (``tracemalloc``: numpy buffers; the C kernel's own scratch is
    a few 10 kB per call) of ``monte_carlo`` with ``--big`` paths over 10 steps
    (memory does not grow with the number of steps), and of the baseline at the same size.

Writes ``benchmarks/results/montecarlo.json``.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
import tracemalloc
from pathlib import Path

# One BLAS thread unless told otherwise (set before numpy is imported): after each np.cov of
# the baseline, OpenBLAS's idle worker threads keep spinning for a while and would compete
# with the candidate that runs next in the round robin; a 3 x 10^4 covariance is
# memory-bound and gains nothing from them on this 2-core machine.
_BLAS = "default" if "--blas-threads=default" in sys.argv or any(
    a == "--blas-threads" and b == "default" for a, b in zip(sys.argv, sys.argv[1:], strict=False)) else "1"
if _BLAS == "1":
    for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(_var, "1")

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import machine_info, write_result  # noqa: E402

from casmom.models import MODELS, rigid_body  # noqa: E402
from casmom.montecarlo import BLOCK_SIZE, monte_carlo  # noqa: E402
from casmom.montecarlo.engines import CEngine, block_sequence  # noqa: E402
from casmom.montecarlo.rng import xoshiro_words  # noqa: E402

J = np.array([10.0, 12.0, 14.0])
Q = np.array([0.005, 0.002, 0.003])


def numpy_heun(N: int, steps: int, h: float, seed: int, stats: bool):
    """Plain vectorized stochastic Heun (additive noise, weak order 2) of the same SDE:
    xbar = w + h f(w) + s dW,  w' = w + h (f(w) + f(xbar)) / 2 + s dW."""
    case = MODELS["rigid-body"]
    rng = np.random.default_rng(seed)
    w = case.mean0[:, None] + np.sqrt(np.diag(case.cov0))[:, None] * rng.standard_normal((3, N))
    c = np.array([(J[1] - J[2]) / J[0], (J[2] - J[0]) / J[1], (J[0] - J[1]) / J[2]])
    s = (np.sqrt(Q * h) / J)[:, None]

    def f(w):
        return np.stack([c[0] * w[1] * w[2], c[1] * w[2] * w[0], c[2] * w[0] * w[1]])

    means, covs = [], []
    for _ in range(steps):
        dW = s * rng.standard_normal((3, N))
        fw = f(w)
        w = w + 0.5 * h * (fw + f(w + h * fw + dW)) + dW
        if stats:
            means.append(w.mean(axis=1))
            covs.append(np.cov(w))
    return w, means, covs


def numpy_em(N: int, steps: int, h: float, seed: int, stats: bool):
    """Plain vectorized Euler-Maruyama of J dw = -w x (J w) dt + dB, E[dB dB^T] = diag(Q) dt."""
    case = MODELS["rigid-body"]
    rng = np.random.default_rng(seed)
    w = case.mean0[:, None] + np.sqrt(np.diag(case.cov0))[:, None] * rng.standard_normal((3, N))
    c = np.array([(J[1] - J[2]) / J[0], (J[2] - J[0]) / J[1], (J[0] - J[1]) / J[2]])
    s = (np.sqrt(Q * h) / J)[:, None]
    means, covs = [], []
    for _ in range(steps):
        dW = rng.standard_normal((3, N))
        f = np.stack([c[0] * w[1] * w[2], c[1] * w[2] * w[0], c[2] * w[0] * w[1]])
        w = w + h * f + s * dW
        if stats:
            means.append(w.mean(axis=1))
            covs.append(np.cov(w))
    return w, means, covs


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--paths", type=int, default=10_000)
    ap.add_argument("--steps", type=int, default=1000)
    ap.add_argument("--big", type=int, default=1_000_000)
    ap.add_argument("--blas-threads", choices=("1", "default"), default="1",
                    help="BLAS threads of the numpy baselines (default 1: see the note at the top of the file)")
    args = ap.parse_args()
    N, steps, h, R = args.paths, args.steps, 0.1, args.repeat
    case = MODELS["rigid-body"]
    t = np.linspace(0.0, steps * h, steps + 1)
    sde = rigid_body()
    values = sde.resolve_params(None)
    ps = N * steps
    cands: dict[str, object] = {}
    cands["baseline numpy EM"] = lambda: numpy_em(N, steps, h, 0, False)
    cands["baseline numpy EM + mean/cov"] = lambda: numpy_em(N, steps, h, 0, True)
    cands["baseline numpy Heun + mean/cov"] = lambda: numpy_heun(N, steps, h, 0, True)
    rng, nbuf = np.random.default_rng(1), np.empty((3, N))
    cands["numpy normals alone (3 per path-step)"] = lambda: [rng.standard_normal(out=nbuf) for _ in range(steps)]
    engines = {s: CEngine(sde, s, values) for s in ("em", "heun", "platen")}
    kern = engines["em"].kernel
    zstate = xoshiro_words(np.random.SeedSequence(1))
    # one step's worth per call (as the kernel draws them), not one 240 MB array whose page
    # faults would dominate
    zbuf = np.empty(3 * N)
    cands["C normals alone (3 per path-step)"] = lambda: [kern.normals(zstate, 3 * N, zbuf) for _ in range(steps)]
    nb = -(-N // BLOCK_SIZE)
    for name, eng in engines.items():
        def run(eng=eng):
            states = np.concatenate([xoshiro_words(block_sequence(np.random.SeedSequence(0), b)) for b in range(nb)])
            X = np.empty((3, nb, BLOCK_SIZE))
            eng.kernel.init(X, states, case.mean0, np.sqrt(case.cov0))
            eng.kernel.advance(X, states, steps, 0.0, h)
        cands[f"casmom C sampler, {name} (no statistics)"] = run
    kw = dict(mean0=case.mean0, cov0=case.cov0, samples=N, seed=0, dt=h)
    monte_carlo(sde, t, scheme="em", **kw)  # compile (cached on disk) before timing
    for scheme in ("em", "heun"):
        cands[f"casmom monte_carlo C, {scheme}"] = lambda s=scheme: monte_carlo(sde, t, scheme=s, backend="c", **kw)
    cands["casmom monte_carlo numpy backend, heun"] = lambda: monte_carlo(sde, t, scheme="heun", backend="numpy", **kw)
    # Round robin: every candidate once per repeat, best of the repeats each -- on a shared
    # machine the load drifts, and timing the candidates back to back would bias the ratios.
    # Wall time (the convention) and this process's CPU time (every candidate is one thread:
    # BLAS limited to one, workers=1), best of the repeats each: under a load average of
    # several the process gets a fraction of a core, and CPU time is the steadier figure.
    rows = {k: float("inf") for k in cands}
    cpu = {k: float("inf") for k in cands}
    for _ in range(R):
        for k, fn in cands.items():
            w0, c0 = time.perf_counter(), time.process_time()
            fn()
            rows[k] = min(rows[k], time.perf_counter() - w0)
            cpu[k] = min(cpu[k], time.process_time() - c0)

    # Agreement: both estimate E[K](t_end) = E[K](0) + t/2 sum(Q/J) (exact); EM's bias is O(dt).
    mc = monte_carlo(sde, t, **kw)
    EK = 0.5 * np.sum(J * (case.mean0**2 + np.diag(case.cov0))) + t[-1] * 0.5 * np.sum(Q / J)
    w_end, _, _ = numpy_em(N, steps, h, 0, False)
    K_np = 0.5 * np.sum(J[:, None] * w_end**2, axis=0)
    agreement = {
        "E[K](t_end) exact": EK,
        "casmom heun": float(mc.invariants["K"].mean[-1]),
        "casmom heun z": float((mc.invariants["K"].mean[-1] - EK) / mc.invariants["K"].mean_se[-1]),
        "baseline EM": float(K_np.mean()),
        "baseline EM z": float((K_np.mean() - EK) / (K_np.std(ddof=1) / np.sqrt(N))),
    }

    # Peak memory at --big paths (10 steps; statistics at 11 output times).
    tb = np.linspace(0.0, 10 * h, 11)
    tracemalloc.start()
    monte_carlo(sde, tb, mean0=case.mean0, cov0=case.cov0, samples=args.big, seed=0, dt=h)
    _, peak_mc = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    tracemalloc.start()
    numpy_em(args.big, 10, h, 0, True)
    _, peak_np = tracemalloc.get_traced_memory()
    tracemalloc.stop()

    base = rows["baseline numpy EM"]
    base_stats = rows["baseline numpy EM + mean/cov"]
    print(f"rigid body, {N} paths x {steps} steps (dt = {h}), best of {R}")
    print(f"{'':52s} {'seconds':>9s} {'ns/path-step':>13s} {'EM / this':>10s} {'EM+stats / this':>16s} "
          f"{'CPU s':>7s} {'CPU: EM+stats / this':>21s}")
    cpu_stats = cpu["baseline numpy EM + mean/cov"]
    for name, sec in rows.items():
        print(f"{name:52s} {sec:9.3f} {sec / ps * 1e9:13.1f} {base / sec:10.2f} {base_stats / sec:16.2f} "
              f"{cpu[name]:7.3f} {cpu_stats / cpu[name]:21.2f}")
    print(f"peak traced memory, {args.big} paths: monte_carlo {peak_mc / 2**20:.1f} MiB, "
          f"baseline EM {peak_np / 2**20:.1f} MiB")
    print("agreement:", {k: round(v, 6) for k, v in agreement.items()})
    path = write_result("montecarlo", {
        "case": {"model": "rigid-body", "paths": N, "steps": steps, "dt": h, "outputs": int(t.size)},
        "seconds": rows,
        "cpu_seconds": cpu,
        "ratio_cpu_baseline_em_stats_over": {k: cpu_stats / v for k, v in cpu.items()},
        "ns_per_path_step": {k: v / ps * 1e9 for k, v in rows.items()},
        "ratio_baseline_em_over": {k: base / v for k, v in rows.items()},
        "ratio_baseline_em_stats_over": {k: base_stats / v for k, v in rows.items()},
        "peak_memory_bytes": {"paths": args.big, "monte_carlo": peak_mc, "baseline_em_with_stats": peak_np},
        "agreement": agreement,
        "repeat": R,
        "blas_threads": os.environ.get("OPENBLAS_NUM_THREADS", "default"),
        "machine": {**machine_info(), "load_average": list(_loadavg())},
        "when": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    })
    print(f"wrote {path}")


def _loadavg():
    try:
        import os

        return os.getloadavg()
    except OSError:
        return ()


if __name__ == "__main__":
    main()
