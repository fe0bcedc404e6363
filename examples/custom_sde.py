"""Your own SDE in 20 lines: a stochastically forced Duffing oscillator.

    dq = p dt,   dp = (-c p - k q - eps q^3) dt + s dB,   E[dB^2] = dt

Invariant of the undamped, unforced system: the energy E = p^2/2 + k q^2/2 + eps q^4/4
(with c > 0 it is not invariant: casmom warns and still propagates its moments).
"""

import argparse

import casadi as ca
import numpy as np

import casmom

ap = argparse.ArgumentParser()
ap.add_argument("--t-final", type=float, default=20.0)
ap.add_argument("--damping", type=float, default=0.0)
args = ap.parse_args()

x = ca.SX.sym("x", 2)  # (q, p)
k, eps, s = ca.SX.sym("k"), ca.SX.sym("eps"), ca.SX.sym("s")
q, p = x[0], x[1]
sde = casmom.SDE(
    state=x,
    drift=ca.vertcat(p, -args.damping * p - k * q - eps * q**3),
    diffusion=ca.vertcat(0, s),
    params=[casmom.Param("k", k, 1.0, positive=True), casmom.Param("eps", eps, 0.1), casmom.Param("s", s, 0.05)],
    invariants={"E": p**2 / 2 + k * q**2 / 2 + eps * q**4 / 4},
    state_names=("q", "p"),
    name="duffing",
)
system = casmom.MomentSystem(sde, "gaussian")
t = np.linspace(0.0, args.t_final, 201)
sol = casmom.propagate(system, t, mean0=[1.0, 0.0], cov0=[1e-3, 1e-3])
print(system)
print(f"E[E](T) = {sol.invariants['E'].mean[-1]:.6f}, exact rate s^2/2 gives "
      f"{sol.invariants['E'].mean[0] + 0.05**2 / 2 * args.t_final:.6f} (undamped)")
print(f"std q(T) = {sol.std[-1, 0]:.4f}, std p(T) = {sol.std[-1, 1]:.4f}")
