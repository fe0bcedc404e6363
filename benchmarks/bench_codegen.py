"""Compiled C against CasADi's virtual machine, for the moment right-hand side.

Measures, per model:

1. ns per right-hand-side evaluation
   - ``c_loop``: a C driver (compiled here, same -O2 flags as the in-process library)
     calls the exported ``<prefix>_rhs`` N times in a loop; the function lives in
     another translation unit, so the call cannot be hoisted; timed with
     ``clock_gettime`` inside C;
   - ``vm_map``: ``system.rhs.map(N, reduce_in=[True]*3, reduce_out=[True])`` called once
     on DM inputs: N evaluations on the same inputs, summed, in CasADi's SX virtual
     machine, with one Python call for all of them;
   - ``external_map``: the same map over the compiled ``casadi.external`` that
     ``Cvodes(compiled=True)`` uses (what CVODES pays per evaluation, call overhead
     included);
   - ``python_call``: one ``system.rhs(t, m, p)`` from Python with numpy inputs, for scale.
2. ``propagate`` over the model's case, best of 5 after a warm-up (integrator built),
   with ``Cvodes()`` and ``Cvodes(compiled=True)``, plus the one-time costs: building
   the integrator; generating + compiling + loading the library (cold disk cache); and
   loading it from the warm disk cache for a fresh system.
3. the exported C fixed-step RK4 propagator over the same case (``main.c``'s loop),
   timed in C: a different algorithm from CVODES, listed for scale.

Ratios are against the virtual machine timed in the same run.  Run from the project root::

    python benchmarks/bench_codegen.py           # writes benchmarks/results/codegen.json
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import casadi as ca
import numpy as np
from _common import timeit_best, write_result

import casmom
from casmom.codegen import export_c
from casmom.codegen.compiler import compile_c, compiled_rhs
from casmom.models import MODELS, ornstein_uhlenbeck, rigid_body

N_C = 1_000_000  # evaluations in the C loop
N_VM = 20_000  # evaluations in one mapped call

DRIVER = r"""
#define _POSIX_C_SOURCE 199309L
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>
#include "{prefix}.h"
#include "{prefix}_layout.h"
#define MAX2(a, b) ((a) > (b) ? (a) : (b))

static const casadi_real m0[{P}_NM] = {{{m0}}};
static const casadi_real p[MAX2({P}_NP, 1)] = {{{p}}};

static double now(void) {{
  struct timespec ts;
  clock_gettime(CLOCK_MONOTONIC, &ts);
  return ts.tv_sec + 1e-9 * ts.tv_nsec;
}}

int main(int argc, char** argv) {{
  const casadi_real* arg[MAX2({prefix}_rhs_SZ_ARG, {prefix}_step_SZ_ARG)];
  casadi_real* res[MAX2({prefix}_rhs_SZ_RES, {prefix}_step_SZ_RES)];
  casadi_int iw[MAX2(MAX2({prefix}_rhs_SZ_IW, {prefix}_step_SZ_IW), 1)];
  static casadi_real w[MAX2(MAX2({prefix}_rhs_SZ_W, {prefix}_step_SZ_W), 1)];
  casadi_real m[{P}_NM], dm[{P}_NM], t, h = {dt};
  double sink = 0, t0;
  long i, k, n = atol(argv[2]);
  int j, mem;
  memcpy(m, m0, sizeof m);
  if (argc > 1 && strcmp(argv[1], "rhs") == 0) {{
    mem = {prefix}_rhs_checkout();
    t0 = now();
    for (i = 0; i < n; ++i) {{
      t = 1e-9 * (casadi_real)i;  /* a changing input */
      arg[0] = &t; arg[1] = m; arg[2] = p; res[0] = dm;
      {prefix}_rhs(arg, res, iw, w, mem);
      sink += dm[0];
    }}
    printf("%.6e %.17g\n", (now() - t0) / n, sink);
    {prefix}_rhs_release(mem);
  }} else {{
    /* n full propagations of the case: {n_out} calls of the step function */
    mem = {prefix}_step_checkout();
    t0 = now();
    for (i = 0; i < n; ++i) {{
      memcpy(m, m0, sizeof m);
      for (k = 0; k < {n_out}; ++k) {{
        t = (casadi_real)k * h;
        arg[0] = &t; arg[1] = &h; arg[2] = m; arg[3] = p; res[0] = dm;
        {prefix}_step(arg, res, iw, w, mem);
        for (j = 0; j < {P}_NM; ++j) m[j] = dm[j];
      }}
      sink += m[0];
    }}
    printf("%.6e %.17g\n", (now() - t0) / n, sink);
    {prefix}_step_release(mem);
  }}
  return 0;
}}
"""


def c_timings(system, case_args, t_grid, tmp: Path) -> dict:
    res = export_c(system, tmp / "export", **case_args)
    m0 = casmom.initial_moments(system, case_args["mean0"], case_args["cov0"])
    pvec = system.sde.flat_params(system.sde.resolve_params())
    src = DRIVER.format(
        prefix=res.prefix,
        P=res.prefix.upper(),
        m0=", ".join(repr(float(v)) for v in m0),
        p=", ".join(repr(float(v)) for v in pvec) or "0.0",
        dt=repr(float(t_grid[1] - t_grid[0])),
        n_out=len(t_grid) - 1,
    )
    driver = tmp / "driver.c"
    driver.write_text(src)
    # Separate objects, no LTO: the rhs stays an opaque call, as from user code.
    obj = compile_c([res.source], tmp / "model.o", flags=["-std=c99", "-O2", "-c"], libs=())
    exe = compile_c([driver, obj], tmp / "driver", flags=["-std=c99", "-O2", f"-I{res.directory}"])
    rhs_s = min(
        float(subprocess.run([exe, "rhs", str(N_C)], capture_output=True, text=True, check=True).stdout.split()[0])
        for _ in range(3)
    )
    prop_s = min(
        float(subprocess.run([exe, "prop", "20"], capture_output=True, text=True, check=True).stdout.split()[0])
        for _ in range(3)
    )
    return {"rhs_ns": 1e9 * rhs_s, "rk4_propagation_s": prop_s, "rk4_steps_per_output": res.steps_per_output}


def vm_timings(system, m0, pvec) -> dict:
    # Every input shared by the N evaluations and the outputs summed (reduce_in/reduce_out):
    # the data stay in cache as in the C loop, and the sum adds one vector add per evaluation.
    args = [ca.DM(0.0), ca.DM(m0), ca.DM(pvec)]
    vm = system.rhs.map(N_VM, [True, True, True], [True])
    ext = compiled_rhs(system.rhs, system.cache.compiled).map(N_VM, [True, True, True], [True])
    want = N_VM * np.array(system.rhs(*args)).ravel()
    for f in (vm, ext):  # warm-up, and a check that the map computes what it should
        np.testing.assert_allclose(np.array(f(*args)).ravel(), want, rtol=1e-9, atol=1e-300)
    return {
        "vm_map_ns": 1e9 * timeit_best(lambda: vm(*args), repeat=5) / N_VM,
        "external_map_ns": 1e9 * timeit_best(lambda: ext(*args), repeat=5) / N_VM,
        "python_call_ns": 1e9 * timeit_best(lambda: system.rhs(0.0, m0, pvec), repeat=5, number=200),
    }


def propagate_timings(make_system, t, case_args) -> dict:
    # no error estimate: it solves a second (refined) system in the VM either way, which would
    # dilute the comparison of the two ways of evaluating this system's right-hand side
    kw = {"mean0": case_args["mean0"], "cov0": case_args["cov0"], "error_estimate": False}
    out = {}
    for label, solver in (("vm", casmom.Cvodes()), ("compiled", casmom.Cvodes(compiled=True))):
        system = make_system()
        t0 = time.perf_counter()
        casmom.propagate(system, t, **kw, solver=solver)  # builds (and for 'compiled' compiles)
        out[f"{label}_first_call_s"] = time.perf_counter() - t0
        out[f"{label}_s"] = timeit_best(lambda s=system, sv=solver: casmom.propagate(s, t, **kw, solver=sv), repeat=5)
        integ = system.cache.integrators[(np.asarray(t, float).tobytes(), solver)].integrator  # propagate's plan
        # propagate evaluates the integrator through a numpy buffer, which keeps no stats:
        # one direct call for the evaluation count.
        pvec = system.sde.flat_params(system.sde.resolve_params())
        integ(x0=casmom.initial_moments(system, case_args["mean0"], case_args["cov0"]), p=pvec)
        out[f"{label}_nfevals"] = int(integ.stats().get("nfevals", -1))
    system = make_system()  # fresh system: the library comes from the warm disk cache
    t0 = time.perf_counter()
    casmom.propagate(system, t, **kw, solver=casmom.Cvodes(compiled=True))
    out["compiled_first_call_warm_cache_s"] = time.perf_counter() - t0
    return out


def main() -> None:
    cases = {
        "rigid-body (paper case), gaussian": (
            lambda: casmom.MomentSystem(rigid_body(), "gaussian"),
            {"mean0": MODELS["rigid-body"].mean0, "cov0": MODELS["rigid-body"].cov0},
            100.0,
            0.1,
        ),
        "ornstein-uhlenbeck n=8, gaussian": (
            lambda: casmom.MomentSystem(ornstein_uhlenbeck(8), "gaussian"),
            {"mean0": np.ones(8), "cov0": 0.1 * np.eye(8)},
            5.0,
            0.05,
        ),
    }
    results = {}
    with tempfile.TemporaryDirectory(prefix="casmom-bench-") as tmpdir:
        for k, (name, (make, case, t_final, dt)) in enumerate(cases.items()):
            tmp = Path(tmpdir) / f"case{k}"
            tmp.mkdir()
            os.environ["CASMOM_CACHE_DIR"] = str(tmp / "cache")  # cold for the first compiled call
            system = make()
            t = dt * np.arange(round(t_final / dt) + 1)
            case_args = {**case, "t_final": t_final, "dt_out": dt}
            m0 = casmom.initial_moments(system, case["mean0"], case["cov0"])
            pvec = system.sde.flat_params(system.sde.resolve_params())
            r = {"size": system.size, "n_outputs": len(t) - 1}
            r.update(propagate_timings(make, t, case))
            r.update(c_timings(system, case_args, t, tmp))
            r.update(vm_timings(system, m0, pvec))
            r["vm_over_c_loop"] = r["vm_map_ns"] / r["rhs_ns"]
            r["vm_over_external_map"] = r["vm_map_ns"] / r["external_map_ns"]
            r["propagate_vm_over_compiled"] = r["vm_s"] / r["compiled_s"]
            r["propagate_vm_over_c_rk4"] = r["vm_s"] / r["rk4_propagation_s"]
            results[name] = r
    print(f"{'model':38s} {'size':>4s} {'C loop':>8s} {'ext map':>8s} {'VM map':>8s} {'py call':>8s}  (ns/rhs)")
    for name, r in results.items():
        print(
            f"{name:38s} {r['size']:4d} {r['rhs_ns']:8.1f} {r['external_map_ns']:8.1f} {r['vm_map_ns']:8.1f} "
            f"{r['python_call_ns']:8.0f}   VM/C = {r['vm_over_c_loop']:.1f}x"
        )
    print(
        f"\n{'model':38s} {'VM':>9s} {'compiled':>9s} {'ratio':>6s} {'nfev':>5s} {'C RK4':>9s} "
        f"{'compile':>8s} {'cached':>8s}  (s)"
    )
    for name, r in results.items():
        print(
            f"{name:38s} {r['vm_s']:9.2e} {r['compiled_s']:9.2e} {r['propagate_vm_over_compiled']:6.2f} "
            f"{r['vm_nfevals']:5d} {r['rk4_propagation_s']:9.2e} {r['compiled_first_call_s']:8.3f} "
            f"{r['compiled_first_call_warm_cache_s']:8.3f}"
        )
    path = write_result(
        "codegen",
        {
            "description": __doc__.split("\n\n")[0],
            "command": "python benchmarks/bench_codegen.py",
            "n_c_loop": N_C,
            "n_vm_map": N_VM,
            "c_flags": "-std=c99 -O2",
            "cases": results,
        },
    )
    print(f"\nwrote {path}", file=sys.stderr)


if __name__ == "__main__":
    main()
