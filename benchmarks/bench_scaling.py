"""How cost grows: build and solve time against problem size, output times and sweep points.

    python benchmarks/bench_scaling.py [--budget 680] [--case-timeout 120] [--memory-gib 8] [--quick]
    python benchmarks/bench_scaling.py --profile ornstein-uhlenbeck:32:gaussian   # cProfile of one build

Parts (each figure the best of ``--repeat`` runs unless said; times in seconds)
    size     ``make_system(sde, closure)`` (build), the first ``propagate`` (integrator
             creation included) and a repeated one (solve), t = 0..10 with 101 outputs, each
             with ``error_estimate=False`` (the estimate would build and solve the refinement,
             ``cumulant:4`` for a Gaussian closure of Lorenz-96, ``cumulant:K+1`` for
             ``cumulant:K``: another closure's cost, not this one's; OU is exact, no refinement),
             for the closures ``gaussian``, ``cumulant:3``, ``cumulant:4`` and ``mixture``
             on Ornstein-Uhlenbeck (``casmom.models.ornstein_uhlenbeck``, A = -I, n = 2..32)
             and a Lorenz-96-type system (quadratic advection, damping, additive noise,
             n = 4..40). ``mixture`` is ``casmom.Mixture()`` with its defaults (component rule
             ``fifth``, unused here: both models are polynomial, so every component equation
             is the exact Isserlis series; ``max_components=256``, every other decision
             derived from it, test times from the model's rates, docs/mixture.md). On the
             linear OU model the curvature index is zero, so the mixture never splits (one
             component: the Gaussian system plus the tests; components recorded per size).
             A mixture's build is the component system's (the same as ``gaussian`` for these
             models); its solve is the components' CVODES calls plus the flow-probe tests.
             Each (closure, model) series runs in its own process under an address-space
             limit of ``--memory-gib`` and stops at the first size that fails, exceeds
             ``--case-timeout`` or is predicted to (from the growth of the last two sizes,
             with a margin of 1.5), or when its share of the budget runs out (78 % of
             ``--budget`` for all sizes; the Gaussian and mixture series run first).
             Recorded per case: moment equations (``system.size``), CasADi instructions of
             the right-hand side (the cost of one evaluation) and build time per instruction
             (constant if the build does work proportional to the equations it emits).
    outputs  ``propagate`` of the paper's rigid body (Gaussian closure, prebuilt system,
             ``error_estimate=False``) against the number of output times on t = 0..100:
             10 .. 10^5.
    sweep    ``casmom.sweep`` of the rigid body over (J[1], Q[0]) points, outputs K.mean and
             K.var at t = 100: 10^2 .. 10^5 points (default backend), stopped before a size
             predicted to pass the total budget.
Fitted exponents: least squares slope of log(time) against log(size) (size = n, the number
of moment equations, output times or points) over every measured point of a series.

``--profile MODEL:N:CLOSURE`` prints the cProfile top entries of one build (and the share of
``casadi.cse``) instead of running the benchmark; nothing is written.

Writes ``benchmarks/results/scaling.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import queue
import resource
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import machine_info, timeit_best, write_result  # noqa: E402

CLOSURES = ("gaussian", "cumulant:3", "cumulant:4", "mixture")
MODEL_CLOSURES = {"ornstein-uhlenbeck": CLOSURES, "lorenz96": CLOSURES}
#: a size is skipped when this times its predicted time (build + first solve, extrapolated
#: from the last two sizes) exceeds the case timeout: a case killed at the timeout costs the
#: whole timeout and measures nothing (OU cumulant:3 at n = 32, predicted 100 s, ran over 120 s)
PREDICTION_MARGIN = 1.5
#: the share of the budget for the size series (the rest: output times and sweep points)
SIZE_SHARE = 0.78
#: what the JSON and the docs say about the mixture series (see the module docstring)
MIXTURE_NOTE = (
    "casmom.Mixture() defaults (max_components=256, every other decision derived from it; the component rule "
    "is unused: both models are polynomial, so each component is the exact Isserlis Gaussian system). OU is "
    "linear: the curvature index is 0, the mixture never splits, one component (its solve curve is the "
    "Gaussian system plus the curvature tests). Components per size in the table"
)
SIZES = {"ornstein-uhlenbeck": (2, 4, 8, 16, 32), "lorenz96": (4, 6, 8, 12, 16, 20, 24, 32, 40)}
QUICK_SIZES = {"ornstein-uhlenbeck": (2, 4, 8), "lorenz96": (4, 6, 8)}


def lorenz96(n: int):
    """``dx_i = ((x_{i+1} - x_{i-2}) x_{i-1} - x_i + F) dt + s dB_i`` (indices mod n), F = 0.5,
    s = 0.6: quadratic, energy-conserving advection with damping (stable fixed point x = F)."""
    import casadi as ca

    import casmom

    x, F, s = ca.SX.sym("x", n), ca.SX.sym("F"), ca.SX.sym("s")
    f = ca.vertcat(*[(x[(i + 1) % n] - x[(i - 2) % n]) * x[(i - 1) % n] - x[i] + F for i in range(n)])
    return casmom.SDE(
        x, f, s * ca.SX.eye(n),
        params=(casmom.Param("F", F, 0.5), casmom.Param("s", s, 0.6, nonnegative=True)),
        state_names=tuple(f"x{i + 1}" for i in range(n)), name="lorenz96",
    )


def model(name: str, n: int):
    from casmom.models import ornstein_uhlenbeck

    if name == "ornstein-uhlenbeck":
        return ornstein_uhlenbeck(n), np.ones(n)
    return lorenz96(n), 0.5 + 0.1 * (np.arange(n) % 6)


def fit_exponent(x, y) -> float | None:
    """Slope of log y against log x (least squares); None with fewer than two points."""
    x, y = np.asarray(x, float), np.asarray(y, float)
    ok = (x > 0) & (y > 0) & np.isfinite(y)
    if ok.sum() < 2:
        return None
    return float(np.polyfit(np.log(x[ok]), np.log(y[ok]), 1)[0])


# -- the size series: one child process per (closure, model) ---------------------------------
def series_child(closure: str, name: str, sizes: list[int], case_timeout: float, repeat: int) -> None:
    """Print one JSON line per size, ascending; stop before a size predicted to exceed the
    case timeout (the last two sizes' growth extrapolated)."""
    import warnings

    import casmom
    from casmom.moments import make_system

    warnings.simplefilter("ignore")
    t = np.linspace(0.0, 10.0, 101)
    done: list[dict] = []
    for n in sizes:
        if len(done) >= 2:
            a, b = done[-2], done[-1]
            g = np.log(b["total_s"] / a["total_s"]) / np.log(b["n"] / a["n"]) if b["total_s"] > a["total_s"] else 1.0
            predicted = b["total_s"] * (n / b["n"]) ** max(g, 1.0)
            if PREDICTION_MARGIN * predicted > case_timeout:
                print(json.dumps({"n": n, "skipped": f"predicted {predicted:.3g} s (x {PREDICTION_MARGIN:g} > "
                                                     f"{case_timeout:g} s)"}), flush=True)
                return
        sde, mean0 = model(name, n)
        cov0 = 0.01 * np.eye(n)
        t0 = time.perf_counter()
        system = make_system(sde, closure)
        build = time.perf_counter() - t0
        t0 = time.perf_counter()
        sol = casmom.propagate(system, t, mean0=mean0, cov0=cov0, error_estimate=False)
        first = time.perf_counter() - t0
        # a solve over 5 s is timed once more only (the repeats would eat the series' budget)
        solve = timeit_best(
            lambda s=system, m=mean0, c=cov0: casmom.propagate(s, t, mean0=m, cov0=c, error_estimate=False),
            repeat if first < 5.0 else 1,
        )
        row = {
            "n": n, "equations": int(system.size), "rhs_instructions": int(system.rhs.n_instructions()),
            "build_s": build, "first_solve_s": first, "solve_s": solve, "total_s": build + first,
            "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
            "status": str(sol.status),
        }
        mix = sol.meta.get("mixture")
        if mix is not None:
            row.update(components=int(mix["components"]), max_components_reached=int(mix["max_components_reached"]),
                       splits=int(mix["splits"]), largest_index=float(mix["largest_index"]))
        row["build_us_per_instruction"] = 1e6 * build / max(row["rhs_instructions"], 1)
        done.append(row)
        print(json.dumps(row), flush=True)


def run_series(closure: str, name: str, sizes, case_timeout: float, memory_gib: float, repeat: int,
               deadline: float) -> dict:
    """The child for one series, killed when a case overruns its timeout or the global budget."""
    cmd = [sys.executable, str(Path(__file__).resolve()), "--series-child", closure, name,
           ",".join(map(str, sizes)), str(case_timeout), str(repeat)]
    limit = int(memory_gib * 2**30)

    def cap() -> None:  # the child's address space: a closure that does not fit fails there
        resource.setrlimit(resource.RLIMIT_AS, (limit, limit))

    err_file = tempfile.TemporaryFile(mode="w+")
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=err_file, text=True, preexec_fn=cap,
                            env={**os.environ, "PYTHONUNBUFFERED": "1"})
    lines: queue.Queue = queue.Queue()
    threading.Thread(target=lambda: [lines.put(x) for x in proc.stdout] and None, daemon=True).start()
    rows, stop, last, killed = [], None, time.monotonic(), None

    def take(line: str) -> None:
        nonlocal stop, last
        if not line.strip():
            return
        rec = json.loads(line)
        last = time.monotonic()
        if "skipped" in rec:
            stop = f"n = {rec['n']}: {rec['skipped']}"
            return
        rows.append(rec)
        comps = f"  components {rec['components']} (splits {rec['splits']})" if "components" in rec else ""
        print(f"   {closure:11s} {name:18s} n={rec['n']:3d} eq={rec['equations']:6d} "
              f"build {rec['build_s']:8.3f} s  first solve {rec['first_solve_s']:8.3f} s  "
              f"solve {rec['solve_s']:8.4f} s{comps}", flush=True)

    while True:
        try:
            take(lines.get(timeout=0.1))
            continue
        except queue.Empty:
            pass
        if proc.poll() is not None and lines.empty():
            time.sleep(0.2)
            while not lines.empty():
                take(lines.get())
            break
        now = time.monotonic()
        if now - last > case_timeout or now > deadline:
            proc.kill()
            proc.wait()
            killed = (f"over {case_timeout:g} s" if now - last > case_timeout
                      else "its share of the size budget ran out")
            break
    nxt = [n for n in sizes if n not in {r["n"] for r in rows}]
    if killed:
        stop = f"n = {nxt[0] if nxt else '?'}: killed ({killed})"
    elif proc.returncode != 0 and stop is None:
        err_file.seek(0)
        err = err_file.read().strip().splitlines()
        tail = err[-1] if err else f"exit status {proc.returncode}"
        oom = "out of memory: " if "MemoryError" in tail else ""
        stop = f"n = {nxt[0] if nxt else '?'}: failed ({oom}{tail[:200]})"
    err_file.close()
    out = {"closure": closure, "model": name, "rows": rows, "stopped": stop}
    if rows:
        ns, eq = [r["n"] for r in rows], [r["equations"] for r in rows]
        out["exponents"] = {
            "equations_vs_n": fit_exponent(ns, eq),
            "build_vs_n": fit_exponent(ns, [r["build_s"] for r in rows]),
            "build_vs_equations": fit_exponent(eq, [r["build_s"] for r in rows]),
            "build_vs_rhs_instructions": fit_exponent([r["rhs_instructions"] for r in rows],
                                                      [r["build_s"] for r in rows]),
            "rhs_instructions_vs_equations": fit_exponent(eq, [r["rhs_instructions"] for r in rows]),
            "first_solve_vs_equations": fit_exponent(eq, [r["first_solve_s"] for r in rows]),
            "solve_vs_n": fit_exponent(ns, [r["solve_s"] for r in rows]),
            "solve_vs_equations": fit_exponent(eq, [r["solve_s"] for r in rows]),
        }
    return out


def profile_build(name: str, n: int, closure: str, top: int = 12) -> None:
    """cProfile of ``make_system`` for one case: the top entries by cumulative and by own time,
    and the time in ``casadi.cse`` (the right-hand side's common subexpressions, merged once)."""
    import cProfile
    import pstats
    import warnings

    from casmom.moments import make_system

    warnings.simplefilter("ignore")
    sde, _ = model(name, n)
    prof = cProfile.Profile()
    t0 = time.perf_counter()
    prof.enable()
    system = make_system(sde, closure)
    prof.disable()
    wall = time.perf_counter() - t0
    print(f"{closure} {name} n = {n}: build {wall:.3f} s, {system.size} equations, "
          f"{system.rhs.n_instructions()} instructions")
    stats = pstats.Stats(prof)
    cse = sum(v[3] for k, v in stats.stats.items() if k[2] == "<built-in method casadi._casadi.cse>")
    print(f"casadi.cse: {cse:.3f} s ({100 * cse / wall:.0f} % of the build)")
    stats.sort_stats("cumulative").print_stats(top)
    stats.sort_stats("tottime").print_stats(top)


# -- output times and sweep points ------------------------------------------------------------
def outputs_part(counts, repeat: int) -> dict:
    import casmom
    from casmom.models import MODELS, rigid_body

    case = MODELS["rigid-body"]
    system = casmom.make_system(rigid_body(), "gaussian")
    rows = []
    for nt in counts:
        t = np.linspace(0.0, 100.0, nt)
        t0 = time.perf_counter()
        casmom.propagate(system, t, mean0=case.mean0, cov0=case.cov0, error_estimate=False)
        first = time.perf_counter() - t0
        solve = timeit_best(
            lambda t=t: casmom.propagate(system, t, mean0=case.mean0, cov0=case.cov0, error_estimate=False), repeat
        )
        rows.append({"outputs": nt, "first_solve_s": first, "solve_s": solve})
        print(f"   outputs {nt:7d}: first solve {first:8.4f} s  solve {solve:8.4f} s", flush=True)
    return {"model": "rigid-body, gaussian", "error_estimate": False, "rows": rows,
            "exponents": {"solve_vs_outputs": fit_exponent(counts, [r["solve_s"] for r in rows]),
                          "solve_vs_outputs_upper_half": fit_exponent(counts[len(counts) // 2:],
                                                                      [r["solve_s"] for r in rows][len(counts) // 2:])}}


def sweep_part(counts, deadline: float) -> dict:
    import casmom
    from casmom.models import rigid_body
    from casmom.models.rigid_body import PAPER_CASE

    system = casmom.make_system(rigid_body(), "gaussian")
    rows, stop = [], None
    for npts in counts:
        side = int(round(np.sqrt(npts)))
        grid = {"J[1]": np.linspace(11.0, 13.0, side), "Q[0]": np.linspace(0.001, 0.01, npts // side)}
        kw = dict(grid=grid, t=100.0, mean0=PAPER_CASE["mean0"], cov0=PAPER_CASE["cov0"], outputs=["K.mean", "K.var"])
        if rows and time.monotonic() + rows[-1]["seconds"] * npts / rows[-1]["points"] * 1.5 > deadline:
            stop = f"{npts} points: predicted past the benchmark's total budget"
            break
        t0 = time.perf_counter()
        res = casmom.sweep(system, **kw)
        sec = time.perf_counter() - t0
        got = int(np.prod([len(v) for v in grid.values()]))
        ok = int(np.sum(res.success))
        rows.append({"points": got, "seconds": sec, "seconds_per_point": sec / got, "ok_points": ok})
        print(f"   sweep {got:7d} points: {sec:8.3f} s ({1e6 * sec / got:7.1f} us/point)", flush=True)
    return {"model": "rigid-body, gaussian", "rows": rows, "stopped": stop,
            "exponents": {"time_vs_points": fit_exponent([r["points"] for r in rows], [r["seconds"] for r in rows])}}


def main() -> None:
    if sys.argv[1:2] == ["--series-child"]:
        closure, name, sizes, timeout, repeat = sys.argv[2:7]
        series_child(closure, name, [int(v) for v in sizes.split(",")], float(timeout), int(repeat))
        return
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--budget", type=float, default=680.0,
                    help="seconds for the whole benchmark (default 680: within 12 minutes in all)")
    ap.add_argument("--case-timeout", type=float, default=120.0, help="seconds per size case (default 120)")
    ap.add_argument("--memory-gib", type=float, default=8.0, help="address-space limit per series (default 8)")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--quick", action="store_true", help="small sizes only (a smoke run)")
    ap.add_argument("--profile", metavar="MODEL:N:CLOSURE", default=None,
                    help="print the cProfile of one build (e.g. ornstein-uhlenbeck:32:gaussian) and exit")
    args = ap.parse_args()
    if args.profile:
        name, n, closure = args.profile.split(":", 2)
        profile_build(name, int(n), closure)
        return
    t_start = time.monotonic()
    deadline = t_start + args.budget
    sizes = QUICK_SIZES if args.quick else SIZES
    # the size part gets SIZE_SHARE of the budget, shared by its series in turn: the cheap
    # series (Gaussian, mixture) first, so that the cumulant ones inherit what they leave
    size_deadline = t_start + SIZE_SHARE * args.budget
    series = []
    print(f"size scaling (case timeout {args.case_timeout:g} s, {args.memory_gib:g} GiB per series)", flush=True)
    jobs = [(c, m) for m in sizes for c in MODEL_CLOSURES[m] if not c.startswith("cumulant")]
    jobs += [(c, m) for m in sizes for c in MODEL_CLOSURES[m] if c.startswith("cumulant")]
    for i, (closure, name) in enumerate(jobs):
        share = (size_deadline - time.monotonic()) / (len(jobs) - i)
        own = time.monotonic() + max(share, 0.0) + 0.5 * max(size_deadline - time.monotonic() - share, 0.0)
        series.append(run_series(closure, name, list(sizes[name]), args.case_timeout, args.memory_gib, args.repeat,
                                 min(own, size_deadline)))
        if series[-1]["stopped"]:
            print(f"   {closure} {name}: stopped at {series[-1]['stopped']}", flush=True)
    print("output times", flush=True)
    counts = [10, 100, 1000] if args.quick else [10, 100, 1000, 10_000, 100_000]
    outputs = outputs_part(counts, args.repeat)
    print("sweep points", flush=True)
    pts = [100, 1000] if args.quick else [100, 1000, 10_000, 100_000]
    sweeps = sweep_part(pts, deadline)
    print()
    print(f"{'closure':11s} {'model':18s} {'n':>9s} {'eq~n^':>6s} {'build~eq^':>10s} {'build~instr^':>13s} "
          f"{'solve~eq^':>10s}  stopped")
    for s in series:
        e = s.get("exponents", {})
        f = lambda v: f"{v:.2f}" if v is not None else "-"  # noqa: E731
        ns = [r["n"] for r in s["rows"]]
        print(f"{s['closure']:11s} {s['model']:18s} {(str(min(ns)) + '..' + str(max(ns))) if ns else '-':>9s} "
              f"{f(e.get('equations_vs_n')):>6s} {f(e.get('build_vs_equations')):>10s} "
              f"{f(e.get('build_vs_rhs_instructions')):>13s} {f(e.get('solve_vs_equations')):>10s}  "
              f"{s['stopped'] or ''}")
    print(f"solve time ~ outputs^{outputs['exponents']['solve_vs_outputs']:.2f}; "
          f"sweep time ~ points^{sweeps['exponents']['time_vs_points']:.2f}")
    path = write_result("scaling", {
        "size": series, "outputs": outputs, "sweep": sweeps,
        "settings": {"budget_s": args.budget, "case_timeout_s": args.case_timeout, "memory_gib": args.memory_gib,
                     "prediction_margin": PREDICTION_MARGIN, "size_share": SIZE_SHARE,
                     "repeat": args.repeat, "quick": args.quick,
                     "solve_grid": "t = 0..10, 101 outputs, error_estimate=False",
                     "mixture": MIXTURE_NOTE},
        "wall_s": time.monotonic() - t_start,
        "machine": {**machine_info(), "load_average": list(os.getloadavg())},
    })
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
