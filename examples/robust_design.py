"""Robust design with the moment solution inside an optimizer (docs/robust_design.md).

The paper's rigid body (J = diag(10, 12, 14) kg m^2, Q = diag(0.005, 0.002, 0.003) N^2 m^2 s,
omega0 ~ N(0.02 (1, 1, 1) rad/s, 2e-5 I)), its Gaussian-closed moment ODE as a differentiable
CasADi Function (casmom.moment_function), and IPOPT:

1. the inertias: minimise Var K(100 s) over J with J1 + J2 + J3 = 36 kg m^2 and 6 <= J_i <= 20;
   the optimum against a sweep of the same feasible set (casmom.sweep), the gradient against
   central differences of propagate, the times of both; the closure-free bounds on Var K
   (casmom.design.energy_variance_bounds) and Cantelli's bound on P(K > K_max) at the optimum;
2. a feedback gain: rate damping tau = -k * omega (three gains) on the same body; minimise the
   mean actuator effort (1/T) int E|tau|^2 dt subject to Cantelli's bound
   P(K(t) >= K_max) <= alpha at every output time (casmom.design.cantelli_margin as the
   constraint), and the bound against a Monte Carlo estimate of the probability.

    python examples/robust_design.py            # the docs page's numbers
    python examples/robust_design.py --quick    # coarse, no Monte Carlo, no compilation (the tests)
"""

from __future__ import annotations

import argparse
import time

import casadi as ca
import numpy as np

import casmom
from casmom.codegen.compiler import CompilerNotFoundError, find_compiler
from casmom.design import cantelli_margin, cantelli_upper, energy_variance_bounds, param_vector
from casmom.models import rigid_body
from casmom.models.rigid_body import PAPER_CASE as PC

T = 100.0
J_TOTAL, J_MIN, J_MAX = 36.0, 6.0, 20.0
K_MAX, ALPHA = 0.03, 0.05  # J; the allowed probability of exceeding it (the feedback design)
K_HIGH = 0.2  # J: the threshold of the open-loop body's Cantelli bound (part 1)
IPOPT = {"ipopt.print_level": 0, "ipopt.sb": "yes", "print_time": False, "ipopt.tol": 1e-9,
         "ipopt.hessian_approximation": "limited-memory"}


def feasible_inertias(step: float) -> np.ndarray:
    """Every (J1, J2, 36 - J1 - J2) on a grid of spacing `step` within the bounds."""
    axis = np.arange(J_MIN, J_MAX + 1e-9, step)
    J1, J2 = (a.ravel() for a in np.meshgrid(axis, axis, indexing="ij"))
    J3 = J_TOTAL - J1 - J2
    keep = (J3 >= J_MIN - 1e-9) & (J3 <= J_MAX + 1e-9)
    return np.column_stack([J1[keep], J2[keep], J3[keep]])


def inertia_design(system, step: float) -> dict:
    F = casmom.moment_function(system, [0.0, T], outputs=["K_mean", "K_var"])
    J = ca.MX.sym("J", 3)
    K_mean, K_var = F(PC["mean0"], PC["cov0"], param_vector(system, {"J": J}))
    paper = float(F(PC["mean0"], PC["cov0"], param_vector(system))[1][-1])
    # The gradient at the paper's J against central differences of propagate (h = 1e-3 kg m^2).
    grad = np.array(ca.Function("grad", [J], [ca.gradient(K_var[-1], J)])(PC["J"])).ravel()
    fd = np.empty(3)
    for i in range(3):
        Jp, Jm = PC["J"].copy(), PC["J"].copy()
        Jp[i] += 1e-3
        Jm[i] -= 1e-3
        fd[i] = np.diff([casmom.propagate(system, [0.0, T], mean0=PC["mean0"], cov0=PC["cov0"], params={"J": Jx},
                                          error_estimate=False).invariants["K"].var[-1] for Jx in (Jm, Jp)])[0] / 2e-3
    # IPOPT; the objective scaled to 1 at the paper's J (IPOPT's tolerances are absolute).
    tic = time.perf_counter()
    solver = ca.nlpsol("inertia", "ipopt", {"x": J, "f": K_var[-1] / paper, "g": ca.sum1(J)}, IPOPT)
    res = solver(x0=PC["J"], lbx=J_MIN, ubx=J_MAX, lbg=J_TOTAL, ubg=J_TOTAL)
    ipopt_s = time.perf_counter() - tic
    J_opt = np.array(res["x"]).ravel()
    # The sweep over the same feasible set.
    points = feasible_inertias(step)
    tic = time.perf_counter()
    swept = casmom.sweep(system, zip={"J": points}, t=T, mean0=PC["mean0"], cov0=PC["cov0"], outputs=["K.var"])
    sweep_s = time.perf_counter() - tic
    best = int(np.nanargmin(swept["K_var"]))
    opt = casmom.propagate(system, [0.0, T], mean0=PC["mean0"], cov0=PC["cov0"], params={"J": J_opt},
                           error_estimate=False)
    K = opt.invariants["K"]
    lo, hi = energy_variance_bounds(K.mean, K.var, opt.t, J_opt, PC["Q"])
    return {
        "paper": paper, "grad": grad, "fd": fd, "J_opt": J_opt, "opt": float(res["f"]) * paper,
        "status": solver.stats()["return_status"], "iterations": solver.stats()["iter_count"], "ipopt_s": ipopt_s,
        "points": len(points), "sweep_s": sweep_s, "J_best": points[best], "best": float(swept["K_var"][best]),
        "step": step, "K_mean": float(K.mean[-1]), "K_var": float(K.var[-1]), "bounds": (float(lo[-1]), float(hi[-1])),
    }


def closed_loop_sde() -> casmom.SDE:
    r"""J dw = -(w x J w + k * w) dt + dB: the rigid body under rate feedback with gains k (3,)."""
    w, Js, Qs, ks = ca.SX.sym("w", 3), ca.SX.sym("J", 3), ca.SX.sym("Q", 3), ca.SX.sym("k", 3)
    Jinv = ca.diag(1 / Js)
    drift = -ca.mtimes(Jinv, ca.cross(w, Js * w) + ks * w)
    return casmom.SDE(
        state=w, drift=drift, diffusion=Jinv, noise_cov=ca.diag(Qs),
        params=(casmom.Param("J", Js, PC["J"], unit="kg m^2", positive=True),
                casmom.Param("Q", Qs, PC["Q"], unit="N^2 m^2 s", nonnegative=True),
                casmom.Param("k", ks, [0.1, 0.1, 0.1], unit="N m s", description="rate-feedback gains")),
        # no longer invariant under the feedback: its moments are still tracked, transport term kept
        invariants={"K": 0.5 * ca.dot(w, Js * w)}, state_names=("w1", "w2", "w3"), name="rigid-body-feedback",
    )


def gain_design(nt: int, samples: int, compiled: bool) -> dict:
    system = casmom.MomentSystem(closed_loop_sde(), "gaussian", check_invariants=False)
    t = np.linspace(0.0, T, nt)
    # 1895 instructions (the energy's transport term under feedback): compiled C pays here, once
    # its library is built (or loaded from the disk cache) -- timed apart from the optimization
    tic = time.perf_counter()
    F = casmom.moment_function(system, t, outputs=["mean", "cov", "K_mean", "K_var"],
                               solver=casmom.Cvodes(compiled=compiled))
    build_s = time.perf_counter() - tic
    k = ca.MX.sym("k", 3)
    mean, cov, K_mean, K_var = F(PC["mean0"], PC["cov0"], param_vector(system, {"k": k}))
    second = mean**2 + cov[[0, 4, 8], :]  # E[w_i^2](t), 3 x nt
    effort_t = ca.mtimes((k**2).T, second)  # E|tau|^2(t) = sum_i k_i^2 E[w_i^2]
    dt = np.diff(t)
    effort = ca.sum2(0.5 * (effort_t[:, 1:] + effort_t[:, :-1]) * ca.DM(dt).T) / T  # trapezoid
    margin = cantelli_margin(K_mean, K_var, K_MAX, ALPHA)  # <= 0: P(K(t) >= K_max) <= alpha, every t
    tic = time.perf_counter()
    solver = ca.nlpsol("gain", "ipopt", {"x": k, "f": 1e4 * effort, "g": margin.T}, IPOPT)
    res = solver(x0=[0.5, 0.5, 0.5], lbx=1e-3, ubx=10.0, ubg=0.0)
    ipopt_s = time.perf_counter() - tic
    k_opt = np.array(res["x"]).ravel()
    values = F(PC["mean0"], PC["cov0"], param_vector(system, {"k": k_opt}))
    at_opt = dict(zip(F.name_out(), (np.array(v) for v in values), strict=True))
    bound = cantelli_upper(at_opt["K_mean"].ravel(), at_opt["K_var"].ravel(), K_MAX)
    out = {"k_opt": k_opt, "effort": float(res["f"]) / 1e4, "status": solver.stats()["return_status"],
           "iterations": solver.stats()["iter_count"], "ipopt_s": ipopt_s, "bound": bound, "t": t,
           "worst": int(np.argmax(bound)), "compiled": compiled, "build_s": build_s,
           "instructions": system.rhs.n_instructions()}
    if samples:
        mc = casmom.monte_carlo(system.sde, t, mean0=PC["mean0"], cov0=PC["cov0"], samples=samples, seed=1,
                                params={"k": k_opt}, keep_paths=True, dt=0.5)
        w = mc.paths  # (nt, samples, 3)
        K = 0.5 * np.einsum("tsi,i,tsi->ts", w, PC["J"], w)
        out["mc_probability"] = (K >= K_MAX).mean(axis=1)
        out["samples"] = samples
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true",
                    help="a coarse sweep (step 2 kg m^2), 6 output times, no Monte Carlo, no compilation")
    ap.add_argument("--samples", type=int, default=None, help="Monte Carlo paths for the gain design (default 20000)")
    args = ap.parse_args()
    step, nt = (2.0, 6) if args.quick else (0.25, 51)
    samples = args.samples if args.samples is not None else (0 if args.quick else 20000)

    system = casmom.MomentSystem(rigid_body(), "gaussian")
    d = inertia_design(system, step)
    print("1. inertias: minimise Var K(100 s), J1 + J2 + J3 = 36 kg m^2, 6 <= J_i <= 20")
    print(f"   gradient at the paper's J  d Var K / dJ = {np.array2string(d['grad'], precision=6)} J^2/(kg m^2)")
    print(f"   central differences        {'':14}{np.array2string(d['fd'], precision=6)}")
    print(f"   relative difference        {'':14}{np.array2string(np.abs(d['grad'] / d['fd'] - 1), precision=1)}")
    print(f"   paper's J (10, 12, 14):     Var K(100) = {d['paper']:.6f} J^2")
    print(f"   IPOPT optimum J = {np.array2string(d['J_opt'], precision=4)}: Var K(100) = {d['opt']:.6f} J^2 "
          f"({100 * (d['opt'] / d['paper'] - 1):+.1f} %), {d['status']}, {d['iterations']} iterations, "
          f"{d['ipopt_s']:.2f} s")
    print(f"   sweep best of {d['points']} points (step {d['step']:g}) J = "
          f"{np.array2string(d['J_best'], precision=4)}: Var K(100) = {d['best']:.6f} J^2, {d['sweep_s']:.2f} s")
    gap = np.abs(d["J_best"] - d["J_opt"]).max()
    print(f"   agreement: sweep best - optimum = {d['best'] - d['opt']:.2e} J^2 (>= 0), "
          f"max |J_best - J_opt| = {gap:.3f} kg m^2 (grid step {d['step']:g})")
    lo, hi = d["bounds"]
    print(f"   closure-free bounds at the optimum: {lo:.6f} <= Var K(100) <= {hi:.6f} J^2 (closure: {d['K_var']:.6f})")
    for label, var in (("the closure's Var K", d["K_var"]), ("the closure-free bound", hi)):
        print(f"   Cantelli P(K(100) >= {K_HIGH:g} J) <= {float(cantelli_upper(d['K_mean'], var, K_HIGH)):.4f}"
              f" (E[K] = {d['K_mean']:.5f} J, {label})")

    compiled = not args.quick
    if compiled:
        try:
            find_compiler()
        except CompilerNotFoundError:
            compiled = False
    g = gain_design(nt, samples, compiled)
    print(f"\n2. rate feedback tau = -k w: minimise (1/T) int E|tau|^2 dt s.t. Cantelli P(K(t) >= {K_MAX:g} J) <= "
          f"{ALPHA:g} at {nt} output times")
    how = "compiled C" if g["compiled"] else "CasADi's virtual machine"
    print(f"   right-hand side ({g['instructions']} instructions): {how}; moment function built in "
          f"{g['build_s']:.2f} s")
    print(f"   IPOPT optimum k = {np.array2string(g['k_opt'], precision=4)} N m s: effort {g['effort']:.4e} N^2 m^2, "
          f"{g['status']}, {g['iterations']} iterations, {g['ipopt_s']:.2f} s")
    w = g["worst"]
    print(f"   largest Cantelli bound {g['bound'][w]:.4f} at t = {g['t'][w]:g} s (the constraint is active)")
    if "mc_probability" in g:
        p = g["mc_probability"]
        print(f"   Monte Carlo ({g['samples']} paths, dt = 0.5 s) P(K(t) >= {K_MAX:g} J): at most {p.max():.4f} over "
              f"the grid (at t = {g['t'][np.argmax(p)]:g} s); at t = {g['t'][w]:g} s {p[w]:.4f} <= bound "
              f"{g['bound'][w]:.4f}")


if __name__ == "__main__":
    main()
