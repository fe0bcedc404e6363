"""The moment function (casmom.moment_function) against propagate + finite differences, and
the measurements behind casmom.solver.compiled_when_it_pays.

What an optimizer pays per iteration, on the paper's rigid body (J = diag(10, 12, 14),
Q = diag(0.005, 0.002, 0.003), mean0 = 0.02 (1, 1, 1), cov0 = 2e-5 I, t = 0..100 s), for the
objective Var K(100 s):

1. per evaluation: one numeric call of the moment function, against one ``propagate`` call
   (``error_estimate=False``: the value an optimizer needs, no second solve);
2. per gradient with respect to the k = 3 inertias and to all k = 6 parameters: the moment
   function's reverse-mode gradient (CVODES' adjoint, one backward solve), against central
   differences of ``propagate`` (2 k solves: the baseline an optimizer without derivatives
   pays, and the accuracy reference);

each for the ``gaussian`` closure (13 moments, 230 instructions) and ``cumulant:6`` (87 moments,
3341 instructions), in CasADi's virtual machine and compiled (the same Cvodes() tolerances).
Ratios are baseline / moment function in the same run, interleaved best of ``--repeat``.

3. the compile-when-it-pays rule: per solve on the paper's grid (1001 outputs; ``solve_ode``,
   ``propagate`` without its Solution; CPU time), VM against the compiled right-hand side, for
   the closures ``gaussian``, ``cumulant:3``, ``cumulant:4``, ``cumulant:6``; the one-time
   costs of compiling (rhs and Jacobian, from a cold cache) and of finding a cached library
   (its C source generated from the symbolic Jacobian, hashed, loaded); and the break-even
   solve counts, cost / saving per solve.

    python benchmarks/design_speed.py [--repeat 7]   # writes results/design.json
    python benchmarks/design_speed.py --quick        # gaussian only: results/quick/design.json
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time

import casadi as ca
import numpy as np
from _common import timeit_best, write_result

import casmom
from casmom.codegen.compiler import compiled_rhs
from casmom.design import param_vector
from casmom.models import rigid_body
from casmom.models.rigid_body import PAPER_CASE as PC
from casmom.propagate import parse_inputs, solve_ode

T = 100.0
P0 = np.concatenate([PC["J"], PC["Q"]])
KW = {"mean0": PC["mean0"], "cov0": PC["cov0"], "error_estimate": False}


def _var_K(system, p, solver):
    sol = casmom.propagate(system, [0.0, T], params={"J": p[:3], "Q": p[3:]}, solver=solver, **KW)
    return sol.invariants["K"].var[-1]


STEPS = (1e-3,) * 3 + (1e-6,) * 3  # tests/test_sensitivity.py's steps for J and Q


def _fd_gradient(system, k, solver, steps=STEPS):
    """Central differences of propagate: 2 k solves, the baseline."""
    g = np.empty(k)
    for i in range(k):
        e = np.zeros(6)
        e[i] = steps[i]
        g[i] = (_var_K(system, P0 + e, solver) - _var_K(system, P0 - e, solver)) / (2 * steps[i])
    return g


def _richardson_gradient(system, solver):
    """The accuracy reference (not timed): central differences at h and h/2, extrapolated
    (4 D(h/2) - D(h)) / 3, truncation O(h^4) (tests/test_design.py)."""
    d = [_fd_gradient(system, 6, solver, np.array(STEPS) / s) for s in (1, 2)]
    return (4 * d[1] - d[0]) / 3


def moment_function_case(closure: str, compiled: bool, repeat: int) -> dict:
    system = casmom.make_system(rigid_body(), closure)
    solver = casmom.Cvodes(compiled=compiled, reuse_compiled=False)
    F = casmom.moment_function(system, [0.0, T], outputs=["K_var"], solver=solver)
    J, Q = ca.MX.sym("J", 3), ca.MX.sym("Q", 3)
    y = F(PC["mean0"], PC["cov0"], param_vector(system, {"J": J, "Q": Q}))[-1]
    P = ca.vertcat(J, Q)
    value = ca.Function("value", [J, Q], [y])
    grad3 = ca.Function("grad3", [J, Q], [ca.jacobian(y, J)])  # reverse mode: 1 output, 3 inputs
    fwd3 = ca.Function("fwd3", [J, Q], [ca.jtimes(y, J, ca.DM.eye(3))])  # forward: 3 sensitivity directions
    grad6 = ca.Function("grad6", [J, Q], [ca.jacobian(y, P)])
    out = {"closure": closure, "compiled": compiled, "size": system.size, "instructions": system.rhs.n_instructions()}
    J0, Q0 = P0[:3], P0[3:]
    v, g3, g6 = float(value(J0, Q0)), np.array(grad3(J0, Q0)).ravel(), np.array(grad6(J0, Q0)).ravel()  # warm-up
    fd6 = _fd_gradient(system, 6, solver)
    ref = _richardson_gradient(system, casmom.Cvodes(rtol=1e-12, atol=1e-18, compiled=compiled, reuse_compiled=False))
    out["var_K"] = v
    out["var_K_propagate"] = float(_var_K(system, P0, solver))
    out["gradient"] = g6.tolist()
    out["gradient_fd"] = fd6.tolist()
    out["gradient_fd_richardson_rtol_1e-12"] = ref.tolist()
    out["gradient_rel_err"] = (np.abs(g6 / ref - 1)).tolist()  # against the Richardson reference
    out["fd_rel_err"] = (np.abs(fd6 / ref - 1)).tolist()
    np.testing.assert_allclose(g3, g6[:3], rtol=1e-9)
    np.testing.assert_allclose(np.array(fwd3(J0, Q0)).ravel(), g3, rtol=1e-6)
    times = {k: float("inf") for k in ("eval", "propagate", "grad3", "fwd3", "fd3", "grad6", "fd6")}
    for _ in range(repeat):  # interleaved: load on the shared machine hits every entry alike
        for name, fn in (("eval", lambda: value(J0, Q0)), ("propagate", lambda: _var_K(system, P0, solver)),
                         ("grad3", lambda: grad3(J0, Q0)), ("fwd3", lambda: fwd3(J0, Q0)),
                         ("fd3", lambda: _fd_gradient(system, 3, solver)),
                         ("grad6", lambda: grad6(J0, Q0)), ("fd6", lambda: _fd_gradient(system, 6, solver))):
            times[name] = min(times[name], timeit_best(fn, repeat=1, number=1 if name.startswith("fd") else 3))
    out["times_s"] = times
    out["eval_ratio"] = times["propagate"] / times["eval"]
    out["grad3_ratio"] = times["fd3"] / times["grad3"]
    out["fwd3_ratio"] = times["fd3"] / times["fwd3"]
    out["grad6_ratio"] = times["fd6"] / times["grad6"]
    return out


def _cpu_per_call(fn, number: int) -> float:
    """CPU seconds per call of ``number`` calls: on a loaded machine a single-threaded solve's
    CPU time moves far less than its wall time (the compile, a child process, is timed by wall)."""
    t0 = time.process_time()
    for _ in range(number):
        fn()
    return (time.process_time() - t0) / number


def compile_rule_case(closure: str, repeat: int, cold_compile: bool) -> dict:
    """Per-solve times VM / compiled and the one-time costs behind the rule."""
    t = np.linspace(0.0, T, 1001)
    out = {"closure": closure}
    system = casmom.make_system(rigid_body(), closure)
    out["instructions"] = system.rhs.n_instructions()
    if cold_compile:
        with tempfile.TemporaryDirectory(prefix="casmom-cold-") as cold:
            t0 = time.perf_counter()
            compiled_rhs(system.rhs, {}, cache_dir=cold)
            out["compile_cold_s"] = time.perf_counter() - t0
    compiled_rhs(system.rhs, {})  # make sure the default disk cache has it (compiles at most once)
    fresh = casmom.make_system(rigid_body(), closure)
    t0 = time.perf_counter()
    compiled_rhs(fresh.rhs, fresh.cache.compiled)  # source from the symbolic Jacobian, key, hash check, load
    out["lookup_and_load_s"] = time.perf_counter() - t0
    vm, cc = casmom.Cvodes(reuse_compiled=False), casmom.Cvodes(compiled=True)
    # The solve itself (solve_ode: start checks, integration, per-output checks), what the rule
    # changes; propagate adds the Solution, the same either way (for a cumulant closure its
    # higher-moment series dominate: timed apart, for scale).
    inputs = parse_inputs(fresh, t, PC["mean0"], PC["cov0"], None)
    for s in (vm, cc):
        solve_ode(fresh, inputs, s)
    best = {"vm": float("inf"), "compiled": float("inf"), "propagate": float("inf")}
    for _ in range(repeat):
        for name, s in (("vm", vm), ("compiled", cc)):
            best[name] = min(best[name], _cpu_per_call(lambda s=s: solve_ode(fresh, inputs, s), 10))
        best["propagate"] = min(best["propagate"],
                                _cpu_per_call(lambda: casmom.propagate(fresh, t, solver=vm, **KW), 3))
    out["solve_vm_s"], out["solve_compiled_s"], out["propagate_vm_s"] = best["vm"], best["compiled"], best["propagate"]
    saving = best["vm"] - best["compiled"]
    out["saving_per_solve_s"] = saving
    out["solves_to_pay_lookup"] = out["lookup_and_load_s"] / saving if saving > 0 else None
    if "compile_cold_s" in out:
        out["solves_to_pay_compile"] = out["compile_cold_s"] / saving if saving > 0 else None
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=7)
    ap.add_argument("--quick", action="store_true", help="gaussian only, no cold compile of the cumulant closures")
    args = ap.parse_args()
    load0 = os.getloadavg()[0]
    closures = ["gaussian"] if args.quick else ["gaussian", "cumulant:6"]
    rows = [moment_function_case(c, compiled, args.repeat) for c in closures for compiled in (False, True)]
    ms = "{:8.2f}".format
    print("per call [ms], and the ratio baseline / moment function (x): eval against one propagate; the gradient "
          "of Var K(100) w.r.t. J (k = 3) and (J, Q) (k = 6) against central differences of propagate (2 k solves)")
    print(f"{'closure':<11} {'rhs':>8} | {'eval':>8} {'propagate':>9} {'x':>5} | {'J: adj.':>8} {'J: fwd':>8} "
          f"{'FD (6)':>8} {'x adj':>6} {'x fwd':>6} | {'J,Q: adj':>8} {'FD (12)':>8} {'x':>5} | rel. err. grad, FD")
    for r in rows:
        tm = {k: 1e3 * v for k, v in r["times_s"].items()}
        how = "compiled" if r["compiled"] else "VM"
        print(f"{r['closure']:<11} {how:>8} | {ms(tm['eval'])} {ms(tm['propagate']):>9} {r['eval_ratio']:5.2f}"
              f" | {ms(tm['grad3'])} {ms(tm['fwd3'])} {ms(tm['fd3'])} {r['grad3_ratio']:6.2f} "
              f"{r['fwd3_ratio']:6.2f} | {ms(tm['grad6'])} {ms(tm['fd6'])} {r['grad6_ratio']:5.2f} | "
              f"{max(r['gradient_rel_err']):.1e}, {max(r['fd_rel_err']):.1e}")
    rule_closures = ["gaussian", "cumulant:3"] if args.quick else ["gaussian", "cumulant:3", "cumulant:4", "cumulant:6"]
    rule = [compile_rule_case(c, args.repeat, cold_compile=not args.quick or c == "gaussian") for c in rule_closures]
    print("\ncompile when it pays: one solve (1001 outputs, no Solution) VM / compiled [ms CPU]; compile [s wall]; "
          "k = one-time cost / saving")
    print(f"{'closure':<11} {'instr.':>7} {'VM [ms]':>8} {'compiled':>8} {'saving':>8} {'compile':>9} {'lookup':>8} "
          f"{'k compile':>9} {'k lookup':>8} {'propagate':>9}")

    def fmt(v, spec):
        return "-" if v is None else format(v, spec)

    for r in rule:
        print(f"{r['closure']:<11} {r['instructions']:7d} {ms(1e3 * r['solve_vm_s'])} "
              f"{ms(1e3 * r['solve_compiled_s'])} {ms(1e3 * r['saving_per_solve_s'])} "
              f"{fmt(r.get('compile_cold_s'), '8.1f') + 's':>9} "
              f"{1e3 * r['lookup_and_load_s']:6.0f}ms {fmt(r.get('solves_to_pay_compile'), '.0f'):>9} "
              f"{fmt(r['solves_to_pay_lookup'], '.0f'):>8} {ms(1e3 * r['propagate_vm_s'])}")
    load1 = os.getloadavg()[0]
    print(f"\nload average (1 min): {load0:.2f} at the start, {load1:.2f} at the end")
    path = write_result("design" if not args.quick else "quick/design", {
        "benchmark": "design",
        "command": "python benchmarks/design_speed.py" + (" --quick" if args.quick else "")
        + f" --repeat {args.repeat}",
        "objective": "Var K(100 s), paper's rigid body",
        "moment_function": rows,
        "compile_rule": rule,
        "load_average_1min": {"start": load0, "end": load1},
    })
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
