"""Run every benchmark and print one table: what is compared, the baseline, both figures,
the ratio, the machine.

    python benchmarks/run.py                 # every bench_*.py at its own defaults
    python benchmarks/run.py --quick         # the smallest sizes each benchmark offers
    python benchmarks/run.py --no-run        # only rebuild the table from the JSON files
    python benchmarks/run.py --only rigid_body two_body

Each ``bench_*.py`` runs in its own process (so one benchmark's threads, compiled
libraries or Dask cluster never slow the next), is left unchanged, and writes its own
``<name>.json`` through ``_common.write_result``; this script reads those files and picks
the headline comparisons of each (``ROWS`` below). Ratios are always *baseline time /
casmom time*, so > 1 means casmom is faster, and both figures of a row come from the same
run of the same process.

Where the files go. A full run writes ``benchmarks/results/<name>.json`` (the files the
docs cite). ``--quick`` writes to ``benchmarks/results/quick/`` instead, so a smoke run never
overwrites the full figures; ``--results-dir`` chooses another folder. The table is written
as ``benchmarks/results/summary.json`` (``--summary``) and, between the markers
``<!-- benchmarks:begin -->`` / ``<!-- benchmarks:end -->``, into ``docs/benchmarks.md``
(``--docs``; ``--no-docs`` to leave the page alone).

Quick sizes: rigid_body ``--repeat 2``; codegen (no options: its full size); cumulant
``--mc-samples 2000 --repeat 2`` (its own ``--quick`` skips writing the JSON, so the same
sizes are passed explicitly, with every order K); montecarlo ``--repeat 2 --paths 2000
--steps 200 --big 100000``; sweep ``--repeat 1 --subset 5 --no-dask``; two_body
``--quick --repeat 1`` (no Gauss-Hermite reference, 10^4 Monte Carlo paths).

Exit status: 0 when every benchmark ran and every row could be read, 1 otherwise (the
table is still printed and written, with the failures in it).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import runpy
import subprocess
import sys
import threading
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
RESULTS = HERE / "results"
SUMMARY = RESULTS / "summary.json"
DOCS_PAGE = ROOT / "docs" / "benchmarks.md"
BEGIN, END = "<!-- benchmarks:begin -->", "<!-- benchmarks:end -->"
SCALING_BEGIN, SCALING_END = "<!-- scaling:begin -->", "<!-- scaling:end -->"
SCALING_FIGURE = ROOT / "docs" / "figures" / "scaling.png"

#: benchmark name -> (script, arguments of a full run, arguments of a --quick run)
BENCHMARKS: dict[str, tuple[str, list[str], list[str]]] = {
    # 30 repeats: a solve is a quarter of a millisecond, and the best of few is noise-bound
    "rigid_body": ("bench_rigid_body.py", ["--repeat", "30", "--profile"], ["--repeat", "2"]),
    "codegen": ("bench_codegen.py", [], []),
    # 4e5 paths: issue 14's second count is against a reference of that size
    "cumulant": (
        "bench_cumulant.py",
        ["--mc-samples", "400000", "--repeat", "7"],
        ["--mc-samples", "2000", "--repeat", "2"],
    ),
    "montecarlo": (
        "bench_montecarlo.py",
        [],
        ["--repeat", "2", "--paths", "2000", "--steps", "200", "--big", "100000"],
    ),
    "sweep": ("bench_sweep.py", [], ["--repeat", "1", "--subset", "5", "--no-dask"]),
    "two_body": ("bench_two_body.py", [], ["--quick", "--repeat", "1"]),
    "scaling": ("bench_scaling.py", [], ["--quick", "--budget", "150", "--repeat", "1"]),
}


# -- the rows: which figures of each benchmark's JSON are the headline ---------------------
def _row(
    compared: str,
    baseline: str,
    casmom_s: float,
    baseline_s: float,
    unit: str = "s",
    note: str = "",
    aim: tuple | None = None,
) -> dict:
    """One comparison; figures in seconds (or ``unit`` per item), ratio = baseline / casmom.

    ``aim``: issue 14's target for this row, ``("ratio>=", x)`` (the ratio at least ``x``) or
    ``("casmom<=", seconds)`` (casmom's figure at most that), with an optional third item, the
    aim as the issue words it; the row then says whether it was met, and the aims table
    (:func:`aims_markdown`) lists it."""
    casmom_s, baseline_s = float(casmom_s), float(baseline_s)
    row = {
        "compared": compared,
        "baseline": baseline,
        "casmom": casmom_s,
        "baseline_value": baseline_s,
        "unit": unit,
        "ratio": baseline_s / casmom_s,
        "note": note,
    }
    if aim is not None:
        kind, x, *words = aim
        if kind == "ratio>=":
            row["aim"], row["met"] = f"ratio >= {x:.4g}", bool(row["ratio"] >= x)
        elif kind == "casmom<=":
            row["aim"], row["met"] = f"casmom <= {fmt_value(x, unit)}", bool(casmom_s <= x)
        else:
            raise ValueError(f"unknown aim kind {kind!r}")
        if words:
            row["aim"] = f"{words[0]} ({row['aim']})"
    return row


def _fastest(seconds: dict, prefix: str) -> tuple[str, float]:
    """The fastest baseline among the keys starting with ``prefix`` (e.g. every scipy method)."""
    keys = [k for k in seconds if k.startswith(prefix) and not k.endswith("_subset")]
    best = min(keys, key=seconds.get)
    return best, seconds[best]


def rows_rigid_body(d: dict) -> list[dict]:
    s = d["seconds"]
    fast, base_s = _fastest(s, "scipy_")
    methods = ", ".join(k[len("scipy_"):].upper() for k in s if k.startswith("scipy_"))
    base = f"scipy solve_ivp {fast[len('scipy_'):].upper()} (fastest of {methods}), numpy rhs, same tolerances"
    acc = d["max_relative_difference"].get("casmom_fair_vs_scipy_rk45")
    out = [
        _row(
            "casmom.propagate, rigid body, 1001 outputs, rtol 1e-8 / atol 1e-10, prebuilt system"
            + (", error_estimate=False" if "casmom_fair_error_estimate" in s else ""),
            base,
            s["casmom_fair"],
            base_s,
            note=f"max rel. diff. {acc:.1e}" if acc is not None else "",
            aim=("ratio>=", 10.0),
        )
    ]
    if "casmom_fair_error_estimate" in s:
        out.append(_row("the same with the error estimate on", base, s["casmom_fair_error_estimate"], base_s))
    if "casmom_fair_compiled" in s:
        out.append(_row("the same, Cvodes(compiled=True)", base, s["casmom_fair_compiled"], base_s))
    if "cvodes_buffer_fair" in s:
        # propagate calls CVODES through a preallocated buffer (casmom/propagate.py _Plan): that
        # call, not CasADi's slower dict call, is the one its overhead is counted against
        over = s["casmom_fair"] / s["cvodes_buffer_fair"] - 1
        out.append(
            _row(
                "casmom.propagate (same case) against the bare CVODES call it makes",
                "bare CVODES buffer call (CasADi integrator, preallocated buffers)",
                s["casmom_fair"],
                s["cvodes_buffer_fair"],
                note=f"overhead {over:+.0%} (aim <= 30 %)",
                aim=("ratio>=", 1 / 1.3, "overhead <= 30 %"),
            )
        )
        out.append(
            _row(
                "the bare CVODES buffer call alone (the ceiling of the first row)",
                base,
                s["cvodes_buffer_fair"],
                base_s,
            )
        )
    over = s["casmom_fair"] / s["cvodes_call_fair"] - 1
    out.append(
        _row(
            "casmom.propagate (same case) against CasADi's dict call of the same integrator",
            "bare CVODES dict call (integrator(x0=, p=))",
            s["casmom_fair"],
            s["cvodes_call_fair"],
            note=f"overhead {over:+.0%}",
        )
    )
    return out


def rows_codegen(d: dict) -> list[dict]:
    out = []
    for name, c in d["cases"].items():
        model = name.split(",")[0]
        out.append(
            _row(
                f"rhs evaluation compiled to C (C loop), {model}",
                "CasADi SX virtual machine (map)",
                c["rhs_ns"] * 1e-9,
                c["vm_map_ns"] * 1e-9,
                unit="s/eval",
            )
        )
        out.append(
            _row(
                f"propagate, Cvodes(compiled=True), {model}",
                "propagate, Cvodes() (virtual machine)",
                c["compiled_s"],
                c["vm_s"],
            )
        )
    return out


def rows_cumulant(d: dict) -> list[dict]:
    """The top order's solve against the Gaussian closure's, and against the Monte Carlo of the
    same accuracy, run and timed at the paths it needs (bench_cumulant.py): by wall time and,
    the figure load cannot move (both sides run on one thread), by CPU time; one pair of rows
    per accuracy count (against the recorded large reference; against the run's own)."""
    out = []
    for key, label in (("rigid_body", "rigid body"), ("lorenz96_6", "Lorenz-96, n = 6")):
        case = d[key]
        top = case["orders"][-1]
        out.append(
            _row(
                f"cumulant:{top['K']} solve, {label} ({top['size']} moments)",
                "gaussian closure solve",
                top["solve_s"],
                case["gaussian_solve_s"],
                note=f"max variance error {top['max_rel_err_var']:.2%}",
            )
        )
        counts = top.get("counts") or {"": top}
        for which, c in counts.items():
            bound = ">= " if c.get("mc_time_is_lower_bound", not c.get("error_resolved", True)) else ""
            against = {"recorded": ", error against the recorded large reference",
                       "this_run": ", error against this run's Monte Carlo"}.get(which, "")
            base = f"Monte Carlo of the same accuracy ({bound}{c['mc_paths_same_accuracy']:.3g} paths{against})"
            note = f"variance error {c['max_rel_err_var']:.2%}; Monte Carlo run at those paths on the solve's grid"
            if bound:
                note += "; a lower bound (error unresolved)"
            aim = ("ratio>=", 1000.0) if key == "rigid_body" else None
            out.append(_row(f"cumulant:{top['K']} solve, {label}, wall time", base, top["solve_s"],
                            c["mc_time_same_accuracy_s"], note=note, aim=aim))
            if "mc_time_same_accuracy_cpu_s" in c and "solve_cpu_s" in top:
                out.append(_row(f"cumulant:{top['K']} solve, {label}, CPU time", base, top["solve_cpu_s"],
                                c["mc_time_same_accuracy_cpu_s"], note="both on one thread: load cannot move it",
                                aim=aim))
    return out


def rows_montecarlo(d: dict) -> list[dict]:
    s = d["seconds"]
    c = d["case"]
    cpu = d.get("cpu_seconds", {})

    def cpu_note(mine: str, base: str) -> str:
        return f"; CPU-time ratio {cpu[base] / cpu[mine]:.2f}x" if mine in cpu and base in cpu else ""

    size = f"{c['paths']} paths x {c['steps']} steps, mean/cov at every step"
    out = []
    # (scheme, baseline key, its description, issue 14's aim)
    for scheme, base, what, aim in (
        ("em", "baseline numpy EM + mean/cov", "vectorized numpy Euler-Maruyama + mean/cov", 4.0),
        ("heun", "baseline numpy Heun + mean/cov", "vectorized numpy stochastic Heun + mean/cov", 3.0),
    ):
        mine = f"casmom monte_carlo C, {scheme}"
        if base in s:
            out.append(_row(f"casmom.monte_carlo, C, {scheme}, end to end ({size})", what, s[mine], s[base],
                            note=cpu_note(mine, base).lstrip("; "), aim=("ratio>=", aim)))
    normals = next((k for k in s if k.startswith("C ") and "normals alone" in k), None)
    if normals:
        ps = c["paths"] * c["steps"]
        out.append(
            _row(
                "the kernel's normals alone (3 per path-step)",
                "numpy Generator.standard_normal, same count",
                s[normals],
                s["numpy normals alone (3 per path-step)"],
                note=f"{s[normals] / ps * 1e9:.1f} ns per path-step",
            )
        )
    out.append(
        _row(
            f"casmom C sampler, em, no statistics ({c['paths']} paths x {c['steps']} steps)",
            "vectorized numpy Euler-Maruyama, paths only",
            s["casmom C sampler, em (no statistics)"],
            s["baseline numpy EM"],
        )
    )
    return out


def rows_sweep(d: dict) -> list[dict]:
    """Issue 14's sweep: 10^4 (J, Q) points, K.mean/K.var at the end, ``t`` a 101-point grid,
    default backend (the aims are on that grid), against a Python loop over the fastest scipy
    method (timed on a subset of the points, per point); the same with ``t = 100.0``; the
    grid's cost against it; the best variant; Dask."""
    pp = d["seconds_per_point"]
    cpu = d.get("cpu_seconds_per_point", {})
    sweeps = {k: v for k, v in pp.items() if k.startswith("sweep_")}
    best = min(sweeps, key=sweeps.get)
    n = d["points"]
    fast, base_pp = _fastest(pp, "scipy_")
    name = fast[len("scipy_"):].upper()
    base = f"Python loop over the fastest scipy solve_ivp ({name}), {d['baseline_subset_points']} points"
    grid = "sweep_grid101_all_threads" if "sweep_grid101_all_threads" in pp else "sweep_all_threads"
    where = "t a 101-point grid" if grid != "sweep_all_threads" else "t = 100.0"
    cpu_note = ""
    if grid in cpu and fast in cpu:
        cpu_note = f"CPU-time ratio {cpu[fast] / cpu[grid]:.3g}x"
    out = [
        _row(
            f"casmom.sweep, {n} points, K.mean/K.var at the end, {where}, default backend, per point",
            base,
            pp[grid],
            base_pp,
            unit="s/point",
            note=cpu_note,
            aim=("ratio>=", 40.0),
        ),
        _row(
            f"casmom.sweep, the whole {n}-point sweep ({where}), default backend",
            f"{n} x the per-point time of the loop over the fastest scipy solve_ivp ({name})",
            pp[grid] * n,
            base_pp * n,
            aim=("casmom<=", 2.0),
        ),
    ]
    if grid != "sweep_all_threads":
        out.append(
            _row(
                "the same default sweep with t = 100.0, per point",
                base,
                pp["sweep_all_threads"],
                base_pp,
                unit="s/point",
            )
        )
        out.append(
            _row(
                "the default sweep with t a 101-point grid (outputs still at the end)",
                "the same sweep with t = 100.0",
                pp[grid],
                pp["sweep_all_threads"],
                unit="s/point",
                note="independent of the grid: ratio 1 within the run's noise",
                aim=("ratio>=", 0.9, "cost independent of the grid, within 10 %"),
            )
        )
    out.append(
        _row(
            f"casmom.sweep, {n} points, best variant ({best[len('sweep_') :]}), per point",
            base,
            sweeps[best],
            base_pp,
            unit="s/point",
        )
    )
    sec = d["seconds"]
    if "dask_2_workers" in sec:
        out.append(
            _row(
                "casmom.sweep on Dask, 2 workers", "the same on 1 worker", sec["dask_2_workers"], sec["dask_1_workers"]
            )
        )
    return out


def rows_two_body(d: dict) -> list[dict]:
    fifth = next(r for r in d["closures"] if r["closure"] == "gaussian:fifth")
    mc = d["monte_carlo"]
    base = f"casmom.monte_carlo, {mc['samples']} paths, dt {mc['dt']}"
    return [
        _row("two-body moment ODE, gaussian:fifth, one solve", base, fifth["solve_ms"] * 1e-3, mc["seconds"]),
        _row("the same, build + first solve", base, fifth["build_s"] + fifth["first_solve_s"], mc["seconds"]),
    ]


def rows_scaling(d: dict) -> list[dict]:
    """Two economies of scale as ratios (the full scaling table is its own, :func:`scaling_markdown`):
    cost per point of the largest sweep against the smallest, and per output time of the
    longest grid against the shortest."""
    sw, o = d["sweep"]["rows"], d["outputs"]["rows"]
    return [
        _row(
            f"casmom.sweep, rigid body, {sw[-1]['points']} points, per point",
            f"the same sweep with {sw[0]['points']} points, per point",
            sw[-1]["seconds_per_point"],
            sw[0]["seconds_per_point"],
            unit="s/point",
            note=f"time ~ points^{_exp(d['sweep']['exponents']['time_vs_points'])}; scaling table below",
        ),
        _row(
            f"casmom.propagate, rigid body, {o[-1]['outputs']} output times, per output",
            f"the same with {o[0]['outputs']} output times, per output",
            o[-1]["solve_s"] / o[-1]["outputs"],
            o[0]["solve_s"] / o[0]["outputs"],
            unit="s/output",
            note=f"solve ~ outputs^{_exp(d['outputs']['exponents']['solve_vs_outputs'])}",
        ),
    ]


def _exp(v) -> str:
    return "–" if v is None else f"{v:.2f}"


def scaling_cells(d: dict) -> tuple[list[str], list[list[str]]]:
    """The size table: one row per (closure, model) series; ``components`` is the mixture's
    component count at each measured size (final, and the most at once when larger), "–" for
    the other closures."""
    head = ["closure", "model", "n measured", "equations (largest)", "build (largest)", "first solve (largest)",
            "solve (largest)", "eq ~ n^", "build ~ eq^", "build ~ instructions^", "first solve ~ eq^", "solve ~ eq^",
            "components", "stopped at"]
    rows = []
    for srs in d["size"]:
        r = srs["rows"]
        e = srs.get("exponents", {})
        if not r:
            rows.append([srs["closure"], srs["model"], *["–"] * 11, srs["stopped"] or ""])
            continue
        big = r[-1]
        comps = "–"
        if "components" in big:
            comps = ", ".join(
                str(x["components"]) + (f" (max {x['max_components_reached']})"
                                        if x.get("max_components_reached", 0) > x["components"] else "")
                for x in r
            )
        first = e.get("first_solve_vs_equations")
        if first is None and len(r) >= 2:  # JSON written before the exponent was recorded: fit it here
            import numpy as np  # here, not at the top: a benchmark child must set its BLAS threads first

            eq, fs = [x["equations"] for x in r], [x["first_solve_s"] for x in r]
            first = float(np.polyfit(np.log(eq), np.log(fs), 1)[0])
        rows.append([
            srs["closure"], srs["model"], ", ".join(str(x["n"]) for x in r), str(big["equations"]),
            fmt_value(big["build_s"], "s"), fmt_value(big["first_solve_s"], "s"), fmt_value(big["solve_s"], "s"),
            _exp(e.get("equations_vs_n")), _exp(e.get("build_vs_equations")), _exp(e.get("build_vs_rhs_instructions")),
            _exp(first), _exp(e.get("solve_vs_equations")), comps, srs["stopped"] or "",
        ])
    return head, rows


def scaling_markdown(d: dict, source: str) -> str:
    head, rows = scaling_cells(d)
    out = [
        f"From `{source}` (measured {d.get('machine', {}).get('time', '?')}; "
        f"{d['settings']['solve_grid']}; exponents fitted over every measured size).",
        "",
        "| " + " | ".join(head) + " |",
        "|" + "---|" * len(head),
    ]
    out += ["| " + " | ".join(c.replace("|", "\\|") for c in r) + " |" for r in rows]
    o, sw = d["outputs"], d["sweep"]
    out += [
        "",
        "| against | sizes | times | fitted exponent |",
        "|---|---|---|---|",
        "| output times, rigid body gaussian propagate (prebuilt) | "
        + ", ".join(str(r["outputs"]) for r in o["rows"]) + " | "
        + ", ".join(fmt_value(r["solve_s"], "s") for r in o["rows"]) + " | "
        + f"{_exp(o['exponents']['solve_vs_outputs'])} "
        + f"(upper half {_exp(o['exponents'].get('solve_vs_outputs_upper_half'))}) |",
        "| sweep points, rigid body gaussian, K.mean/K.var at t = 100 | "
        + ", ".join(str(r["points"]) for r in sw["rows"]) + " | "
        + ", ".join(fmt_value(r["seconds"], "s") for r in sw["rows"]) + " | "
        + f"{_exp(sw['exponents']['time_vs_points'])}"
        + (f" (stopped: {sw['stopped']})" if sw.get("stopped") else "") + " |",
        "",
        f"`mixture`: {d['settings'].get('mixture', '')}.",
    ]
    return "\n".join(out)


def scaling_plot(d: dict, path: Path) -> Path:
    """One log-log figure: build and solve time against the number of moment equations."""
    import matplotlib
    import numpy as np  # here, not at the top: a benchmark child must set its BLAS threads first

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(11.0, 5.5))
    colors = {"gaussian": "C0", "cumulant:3": "C1", "cumulant:4": "C2", "mixture": "C3"}
    marks = {"ornstein-uhlenbeck": "o", "lorenz96": "s"}
    for srs in d["size"]:
        r = srs["rows"]
        if not r:
            continue
        eq = [x["equations"] for x in r]
        c = colors.get(srs["closure"], "C4" if srs["closure"].startswith("mixture") else "k")
        m = marks.get(srs["model"], "^")
        e = srs.get("exponents", {})
        comps = f", {r[-1]['components']} comp." if "components" in r[-1] else ""
        ax.loglog(eq, [x["build_s"] for x in r], "-", color=c, marker=m,
                  label=f"build, {srs['closure']}, {srs['model']} (~eq^{_exp(e.get('build_vs_equations'))})")
        ax.loglog(eq, [x["solve_s"] for x in r], ":", color=c, marker=m, mfc="none",
                  label=f"solve, {srs['closure']}, {srs['model']} (~eq^{_exp(e.get('solve_vs_equations'))}{comps})")
    x = np.array([5.0, 5000.0])
    ax.loglog(x, 2e-3 * x / x[0], color="0.6", lw=0.8)
    ax.text(x[1], 2e-3 * x[1] / x[0], " slope 1", color="0.4", va="center", fontsize=8)
    ax.set_xlabel("moment equations")
    ax.set_ylabel("time [s]  (solid: build, dotted: solve, t = 0..10, 101 outputs)")
    ax.set_title("casmom: cost against problem size (mixture: components at the largest n in the legend)", fontsize=9)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=6.5, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


ROWS = {
    "rigid_body": rows_rigid_body,
    "codegen": rows_codegen,
    "cumulant": rows_cumulant,
    "montecarlo": rows_montecarlo,
    "sweep": rows_sweep,
    "two_body": rows_two_body,
    "scaling": rows_scaling,
}


# -- running -------------------------------------------------------------------------------
def run_one(name: str, args: list[str], results_dir: Path, timeout: float) -> dict:
    """Run ``BENCHMARKS[name]`` in a fresh interpreter, its JSON going to ``results_dir``."""
    script = HERE / BENCHMARKS[name][0]
    cmd = [sys.executable, str(Path(__file__).resolve()), "--child", str(script), str(results_dir), "--", *args]
    t0 = time.perf_counter()
    command = f"python benchmarks/{script.name} {' '.join(args)}".rstrip()
    print(f"== {name}: {command}", flush=True)
    tail: list[str] = []  # the child's output is shown as it comes, and its end kept for the table
    proc = subprocess.Popen(
        cmd,
        cwd=ROOT,
        env={**os.environ, "MPLBACKEND": "Agg", "PYTHONUNBUFFERED": "1"},
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        errors="replace",
    )
    killed = threading.Event()

    def kill() -> None:
        killed.set()
        proc.kill()

    timer = threading.Timer(timeout, kill)
    timer.start()
    try:
        for line in proc.stdout:
            sys.stdout.write(line)
            if line.strip():
                tail = [*tail[-19:], line.rstrip()]
        rc = proc.wait()
    finally:
        timer.cancel()
    wall = time.perf_counter() - t0
    if rc == 0:
        err = ""
    elif killed.is_set():
        err = f"killed after the {timeout:g} s timeout"
    else:
        err = f"exit status {rc}: {tail[-1] if tail else 'no output'}"
    print(f"== {name}: {'done' if rc == 0 else 'FAILED (' + err + ')'} in {wall:.1f} s", flush=True)
    return {"wall_s": wall, "ok": rc == 0, "error": err, "command": command, "output_tail": tail}


def _child(script: str, results_dir: str, args: list[str]) -> None:
    """Run one benchmark script as ``__main__`` with ``_common.RESULTS_DIR`` redirected."""
    sys.path.insert(0, str(HERE))
    import _common

    _common.RESULTS_DIR = Path(results_dir)
    sys.argv = [script, *args]
    runpy.run_path(script, run_name="__main__")


# -- the table -----------------------------------------------------------------------------
def collect(names: list[str], results_dir: Path, runs: dict[str, dict]) -> list[dict]:
    rows = []
    for name in names:
        path = results_dir / f"{name}.json"
        run = runs.get(name, {})
        head = {"benchmark": name, "source": _rel(path), "command": run.get("command")}
        if run and not run["ok"]:
            rows.append({**head, "status": "failed", "error": run["error"]})
            continue
        if not path.exists():
            rows.append({**head, "status": "missing", "error": f"{_rel(path)} does not exist"})
            continue
        data = json.loads(path.read_text())
        try:
            got = ROWS[name](data)
        except (KeyError, StopIteration, TypeError, ValueError, ZeroDivisionError) as exc:
            rows.append({**head, "status": "unreadable", "error": f"{type(exc).__name__}: {exc}"})
            continue
        machine = data.get("machine", {})
        for r in got:
            rows.append({**head, "status": "ok", **r, "measured": machine.get("time"), "machine": machine})
    return rows


def _rel(path: Path) -> str:
    try:
        return str(path.resolve().relative_to(ROOT))
    except ValueError:
        return str(path)


def fmt_value(v: float, unit: str) -> str:
    per = unit[1:] if unit.startswith("s/") else ""
    a = abs(v)
    if a >= 1:
        text = f"{v:.3g} s"
    elif a >= 1e-3:
        text = f"{v * 1e3:.3g} ms"
    elif a >= 1e-6:
        text = f"{v * 1e6:.3g} µs"
    else:
        text = f"{v * 1e9:.3g} ns"
    return text + per


def fmt_ratio(r: float) -> str:
    return f"{r:.3g}×"


def machine_line(rows: list[dict]) -> str:
    ms = [r["machine"] for r in rows if r.get("status") == "ok" and r.get("machine")]
    if not ms:
        return "machine: unknown (no results)"
    m = ms[0]
    same = all(
        (x.get("platform"), x.get("cpu_count"), x.get("python"))
        == (m.get("platform"), m.get("cpu_count"), m.get("python"))
        for x in ms
    )
    text = (
        f"{m.get('cpu_count')} CPUs, {m.get('machine')}, {m.get('platform')}; Python {m.get('python')}, "
        f"numpy {m.get('numpy')}, scipy {m.get('scipy')}, casadi {m.get('casadi')}"
    )
    return text if same else text + " (rows were measured on different machines: see summary.json)"


TABLE_HEAD = ["benchmark", "what is timed (casmom)", "baseline", "casmom time", "baseline time", "ratio", "note"]


def table_cells(rows: list[dict]) -> list[list[str]]:
    out = []
    for r in rows:
        if r["status"] != "ok":
            what = f"**{r['status']}**: {r['error']}" + (f" (`{r['command']}`)" if r.get("command") else "")
            out.append([r["benchmark"], what, "", "", "", "", ""])
            continue
        out.append(
            [
                r["benchmark"],
                r["compared"],
                r["baseline"],
                fmt_value(r["casmom"], r["unit"]),
                fmt_value(r["baseline_value"], r["unit"]),
                fmt_ratio(r["ratio"]),
                r["note"],
            ]
        )
    return out


def text_table(rows: list[dict]) -> str:
    cells = table_cells(rows)
    ok = [TABLE_HEAD] + [c for c, r in zip(cells, rows, strict=True) if r["status"] == "ok"]
    widths = [max(len(c[i]) for c in ok) for i in range(len(TABLE_HEAD))]
    lines = []
    for c in [TABLE_HEAD, *cells]:
        if not any(c[2:]):  # a failure: its message runs across the columns
            lines.append(f"{c[0].ljust(widths[0])}  {c[1]}")
        else:
            lines.append("  ".join(c[i].ljust(widths[i]) for i in range(len(c))).rstrip())
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)


def markdown(summary: dict) -> str:
    """The docs page's table (what ``docs/benchmarks.md`` holds between the markers)."""
    rows = summary["rows"]
    out = [
        f"Generated by `{summary['command']}` on {summary['created']} ({summary['mode']} mode); "
        f"ratio = baseline time / casmom time (> 1: casmom is faster).",
        "",
        f"Machine: {summary['machine']}.",
        "",
        "| " + " | ".join(TABLE_HEAD) + " |",
        "|" + "---|" * len(TABLE_HEAD),
    ]
    for c in table_cells(rows):
        out.append("| " + " | ".join(x.replace("|", "\\|") for x in c) + " |")
    sources = dict.fromkeys(r["source"] for r in rows if r["status"] == "ok")
    out += ["", "Sources: " + ", ".join(f"`{s}`" for s in sources) + "."]
    if any("aim" in r for r in rows if r["status"] == "ok"):
        out += ["", "The speed aims (the targets set for casmom's defaults), from the same run:", "",
                aims_markdown(rows)]
    return "\n".join(out)


AIMS_HEAD = ["measure", "casmom", "baseline", "ratio", "aim", "met"]


def aims_markdown(rows: list[dict]) -> str:
    """Issue 14's table: every row with an aim, its two figures, the ratio and whether it was met."""
    out = ["| " + " | ".join(AIMS_HEAD) + " |", "|" + "---|" * len(AIMS_HEAD)]
    for r in rows:
        if r.get("status") != "ok" or "aim" not in r:
            continue
        cells = [
            f"{r['benchmark']}: {r['compared']}",
            fmt_value(r["casmom"], r["unit"]),
            f"{fmt_value(r['baseline_value'], r['unit'])} ({r['baseline']})",
            fmt_ratio(r["ratio"]),
            r["aim"],
            "yes" if r["met"] else "**no**",
        ]
        out.append("| " + " | ".join(c.replace("|", "\\|") for c in cells) + " |")
    return "\n".join(out)


def write_docs(page: Path, text: str, begin: str = BEGIN, end: str = END) -> None:
    src = page.read_text()
    if begin not in src or end not in src or src.index(begin) > src.index(end):
        raise SystemExit(f"{page}: needs the markers {begin} and {end} (in that order) around the table")
    head, rest = src.split(begin, 1)
    _, tail = rest.split(end, 1)
    page.write_text(f"{head}{begin}\n{text}\n{end}{tail}")


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["--child"]:
        script, results_dir, sep, *rest = argv[1:]
        _child(script, results_dir, rest)
        return 0
    ap = argparse.ArgumentParser(
        description=" ".join(__doc__.split("\n\n", 1)[0].split()),
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=__doc__.split("\n\n", 1)[1],
    )
    ap.add_argument("--quick", action="store_true", help="smallest sizes each benchmark offers (a smoke run)")
    ap.add_argument(
        "--only",
        nargs="+",
        choices=sorted(BENCHMARKS),
        metavar="NAME",
        help=f"run only these ({', '.join(BENCHMARKS)})",
    )
    ap.add_argument("--no-run", action="store_true", help="run nothing: rebuild the table from the JSON files")
    ap.add_argument(
        "--results-dir",
        type=Path,
        default=None,
        help="where the benchmarks' JSON go (default benchmarks/results; --quick: .../results/quick)",
    )
    ap.add_argument(
        "--summary", type=Path, default=SUMMARY, help="summary JSON (default benchmarks/results/summary.json)"
    )
    ap.add_argument("--docs", type=Path, default=DOCS_PAGE, help="page for the table (default docs/benchmarks.md)")
    ap.add_argument("--no-docs", action="store_true", help="do not touch the docs page")
    ap.add_argument("--timeout", type=float, default=3600.0, help="seconds allowed per benchmark (default 3600)")
    a = ap.parse_args(argv)
    results_dir = a.results_dir or (RESULTS / "quick" if a.quick else RESULTS)
    results_dir.mkdir(parents=True, exist_ok=True)
    names = a.only or list(BENCHMARKS)
    missing = sorted(set(BENCHMARKS) - {p.stem[len("bench_") :] for p in HERE.glob("bench_*.py")})
    unknown = sorted({p.stem[len("bench_") :] for p in HERE.glob("bench_*.py")} - set(BENCHMARKS))
    if missing:
        raise SystemExit(f"run.py is out of date with benchmarks/: listed but absent {missing}")
    if unknown:  # a new benchmark without headline rows yet: said in the table, not fatal
        print(f"note: {unknown} not listed in run.py (no headline rows): add them to BENCHMARKS and ROWS", flush=True)
    runs = {}
    t0 = time.perf_counter()
    if not a.no_run:
        for name in names:
            runs[name] = run_one(name, BENCHMARKS[name][2 if a.quick else 1], results_dir, a.timeout)
    rows = collect(names, results_dir, runs)
    for name in unknown:
        rows.append({"benchmark": name, "source": f"benchmarks/bench_{name}.py", "command": None,
                     "status": "unlisted", "error": "run.py has no headline rows for it yet"})
    command = "python benchmarks/run.py" + (" --quick" if a.quick else "") + (" --no-run" if a.no_run else "")
    if a.only:
        command += " --only " + " ".join(a.only)
    summary = {
        "command": command,
        "mode": "quick" if a.quick else "full",
        "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "wall_s": time.perf_counter() - t0,
        "results_dir": _rel(results_dir),
        "runs": runs,
        "machine": machine_line(rows),
        "host": {
            "python": platform.python_version(),
            "platform": platform.platform(),
            "cpu_count": os.cpu_count(),
            "load_average": list(os.getloadavg()) if hasattr(os, "getloadavg") else None,
        },
        "ratio": "baseline / casmom (> 1: casmom faster)",
        "rows": rows,
    }
    print()
    print(f"benchmarks ({summary['mode']} mode), ratio = baseline / casmom; machine: {summary['machine']}")
    print(text_table(rows))
    aimed = [r for r in rows if r.get("status") == "ok" and "aim" in r]
    if aimed:
        print("\naims: " + "; ".join(f"{r['benchmark']} {fmt_ratio(r['ratio'])} ({r['aim']}: "
                                      f"{'met' if r['met'] else 'MISSED'})" for r in aimed))
    a.summary.parent.mkdir(parents=True, exist_ok=True)
    a.summary.write_text(json.dumps(summary, indent=2, default=float) + "\n")
    print(f"\nwrote {_rel(a.summary)}")
    scaling_json = results_dir / "scaling.json"
    scaling = json.loads(scaling_json.read_text()) if "scaling" in names and scaling_json.exists() else None
    if scaling is not None:
        head, cells = scaling_cells(scaling)
        print("\nscaling (exponents: least-squares slopes of log time against log size)")
        for c in [head, *cells]:
            print("  " + " | ".join(c))
        print(f"  solve ~ outputs^{_exp(scaling['outputs']['exponents']['solve_vs_outputs'])}, "
              f"sweep ~ points^{_exp(scaling['sweep']['exponents']['time_vs_points'])}")
        summary["scaling"] = {"source": _rel(scaling_json), "table": [head, *cells]}
        a.summary.write_text(json.dumps(summary, indent=2, default=float) + "\n")
    if not a.no_docs:
        write_docs(a.docs, markdown(summary))
        print(f"wrote the table into {_rel(a.docs)}")
        if scaling is not None:
            write_docs(a.docs, scaling_markdown(scaling, _rel(scaling_json)), SCALING_BEGIN, SCALING_END)
            fig = scaling_plot(scaling, SCALING_FIGURE)
            print(f"wrote the scaling table into {_rel(a.docs)} and the plot {_rel(fig)}")
    return 0 if all(r["status"] == "ok" for r in rows) else 1


if __name__ == "__main__":
    raise SystemExit(main())
