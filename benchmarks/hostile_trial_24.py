"""The hostile trial of issue 24: bad inputs of the newer surface beside their valid twins.

    python benchmarks/hostile_trial_24.py [--timeout 30] [--only CLASS] [--json FILE]

The same trial on other code (e.g. the commit before the fixes), from a directory that holds
no ``casmom/`` (Python puts the working directory first on the path)::

    git archive BASE | tar -x -C /tmp/base
    cd /tmp && PYTHONPATH=/tmp/base python /path/to/benchmarks/hostile_trial_24.py

Every case runs in its own Python process (a hang is a case over ``--timeout`` seconds, killed),
and is judged there:

- a **bad** input must be refused with a ValueError / TypeError / OSError (the command line:
  exit status 2, one line) whose message holds the case's key words: **clean**; refused but
  without them: **unclear**; refused by another exception (KeyError, JSONDecodeError, a CasADi
  RuntimeError, ...) or a traceback out of the command line: **traceback**; accepted (a
  result returned, exit status 0 or 1): **silent wrong**;
- a **twin** (a valid input) or an input that should be **accepted** (``--mean0 -1,-1``) must
  give the right answer, checked against a closed form or an exact solution: **clean**; a
  wrong answer: **silent wrong**; refused: **unclear** (or **traceback** by a raw exception).

Prints the table class -> clean / silent wrong / traceback / hang / unclear, then every case
that is not clean. Needs scipy (the exact Ornstein-Uhlenbeck moments).
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import os
import subprocess
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

OUTCOMES = ("clean", "silent wrong", "traceback", "hang", "unclear")
CASES: list[tuple] = []


def case(cls: str, label: str, kind: str, *keywords: str, timeout: float | None = None):
    """Register a case: `kind` 'bad' (must be refused with `keywords` in the message), 'twin'
    or 'accept' (must return True: the right answer)."""

    def deco(fn):
        CASES.append((cls, label, kind, fn, keywords, timeout))
        return fn

    return deco


# -- helpers (imported in the child only) -----------------------------------------------------
def cli(argv: list[str], check=None):
    """Run `casmom.cli.main(argv)`; a refusal raises `Refused(stderr)`; else returns
    `check()` (True when the effect is right) or False for a bad input that ran."""
    from casmom.cli import main

    err, out = io.StringIO(), io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(out):
        rc = main(argv)
    if rc == 2:
        raise Refused(err.getvalue().strip())
    return check() if check is not None else False


class Refused(ValueError):
    """The command line's one-line refusal (exit status 2)."""


def ou_exact(n, mean0, cov0, t):
    import numpy as np
    import scipy.linalg as sl

    eye = np.eye(n)
    S_inf = 0.5 * eye  # A = -I, D = I: A S + S A^T + D = 0
    means, covs = [], []
    for tk in t:
        P = sl.expm(-eye * tk)
        means.append(P @ np.asarray(mean0, float))
        covs.append(P @ (np.asarray(cov0, float) * eye - S_inf) @ P.T + S_inf)
    return np.array(means), np.array(covs)


def coords(name, fwd, inv, n=2):
    import casadi as ca

    from casmom.transform import Coordinates

    x, y = ca.SX.sym("x", n), ca.SX.sym("y", n)
    return Coordinates(name, x, fwd(x), y, inv(y), tuple(f"y{i}" for i in range(n)))


def tprop(sde, c, mean0, cov0, t=None):
    import numpy as np

    from casmom.transform import propagate, transform

    t = np.linspace(0, 1, 5) if t is None else t
    return propagate(transform(sde, c), t, mean0=mean0, cov0=cov0)


def network():
    import casadi as ca

    import casmom
    from casmom.reactions import Reaction, ReactionNetwork

    k, g = ca.SX.sym("k"), ca.SX.sym("g")
    return ReactionNetwork(["X"], [Reaction({}, {"X": 1}, "k"), Reaction({"X": 1}, {}, "g")],
                           params=(casmom.Param("k", k, 6.0), casmom.Param("g", g, 1.0)))


def ou_solution():
    import numpy as np

    import casmom
    from casmom.models import ornstein_uhlenbeck

    return casmom.propagate(ornstein_uhlenbeck(2), np.linspace(0, 1, 5), mean0=[1.0, -0.5], cov0=0.2)


def rotation(names, closure="gaussian"):
    """dx = (-x2, x1) dt + 0.3 dB, invariants x1^2 + x2^2 (+ 1 each next name): E[U] = 1.02 + 0.18 t."""
    import casadi as ca
    import numpy as np

    import casmom

    x, s = ca.SX.sym("x", 2), ca.SX.sym("s")
    u = x[0] ** 2 + x[1] ** 2
    sde = casmom.SDE(x, ca.vertcat(-x[1], x[0]), s * ca.SX.eye(2), params=(casmom.Param("s", s, 0.3),),
                     invariants={nm: u + k for k, nm in enumerate(names)}, name="rotation")
    return casmom.propagate(sde, np.linspace(0, 1, 5), mean0=[1.0, 0.0], cov0=0.01, closure=closure)


def npz_keeps(sol, path, name) -> bool:
    """The invariant `name`'s mean as read back from the npz file equals the solution's."""
    import numpy as np

    from casmom import Solution

    sol.to_npz(path)
    if hasattr(Solution, "from_npz"):
        back = Solution.from_npz(path).invariants[name].mean
    else:  # the old layout: <U>_mean
        back = np.load(path)[f"{name}_mean"]
    return bool(np.array_equal(back, sol.invariants[name].mean))


def json_mutated(change) -> str:
    import numpy as np

    from casmom import Solution

    sol = ou_solution()
    d = json.loads(sol.to_json())
    change(d, np)
    path = Path(tempfile.mkdtemp()) / "bad.json"
    path.write_text(json.dumps(d))
    Solution.from_json(path)
    return False


# -- A. transform: the round trip beyond the mean ------------------------------------------------
@case("transform round trip", "phi=2x, phi^-1=y (wrong by 2), OU from mean0=[0,0], cov0=0.1", "bad", "invers")
def _a1():
    from casmom.models import ornstein_uhlenbeck
    tprop(ornstein_uhlenbeck(2), coords("bad", lambda x: 2 * x, lambda y: y), [0.0, 0.0], 0.1)


@case("transform round trip", "phi=2x, phi^-1=y, cov0=0 (the cloud is the mean)", "bad", "identity")
def _a2():
    from casmom.models import ornstein_uhlenbeck
    tprop(ornstein_uhlenbeck(2), coords("bad", lambda x: 2 * x, lambda y: y), [0.0, 0.0], 0.0)


@case("transform round trip", "singular map (x1+x2, x1+x2) with its pseudo-inverse, cov0=0.1", "bad", "invers")
def _a3():
    import casadi as ca

    from casmom.models import ornstein_uhlenbeck
    c = coords("sum", lambda x: ca.vertcat(x[0] + x[1], x[0] + x[1]),
               lambda y: ca.vertcat(y[0] + y[1], y[0] + y[1]) / 4)
    tprop(ornstein_uhlenbeck(2), c, [0.0, 0.0], 0.1)


@case("transform round trip", "singular map with pseudo-inverse, cov0=0", "bad", "singular")
def _a4():
    import casadi as ca

    from casmom.models import ornstein_uhlenbeck
    c = coords("sum", lambda x: ca.vertcat(x[0] + x[1], x[0] + x[1]),
               lambda y: ca.vertcat(y[0] + y[1], y[0] + y[1]) / 4)
    tprop(ornstein_uhlenbeck(2), c, [0.0, 0.0], 0.0)


@case("transform round trip", "phi = x + x^3 with inverse y (right at 0 only), 1 state", "bad", "invers")
def _a5():
    from casmom.models import ornstein_uhlenbeck
    tprop(ornstein_uhlenbeck(1), coords("cubic", lambda x: x + x**3, lambda y: y, n=1), [0.0], 0.1)


@case("transform round trip", "phi=2x, phi^-1=y/2: Var x1 = exact OU", "twin")
def _a6():
    import numpy as np

    from casmom.models import ornstein_uhlenbeck
    sol = tprop(ornstein_uhlenbeck(2), coords("good", lambda x: 2 * x, lambda y: y / 2), [0.0, 0.0], 0.1)
    return bool(np.allclose(sol.cov, ou_exact(2, [0, 0], 0.1, sol.t)[1], rtol=1e-8, atol=1e-12))


@case("transform round trip", "linear map M x + c (invertible): mean and cov exact", "twin")
def _a7():
    import casadi as ca
    import numpy as np

    from casmom.models import ornstein_uhlenbeck
    M = np.array([[2.0, 1.0], [0.5, 1.0]])
    c = coords("lin", lambda x: ca.mtimes(ca.DM(M), x) + 1, lambda y: ca.mtimes(ca.DM(np.linalg.inv(M)), y - 1))
    sol = tprop(ornstein_uhlenbeck(2), c, [1.0, -0.5], 0.2)
    m, S = ou_exact(2, [1.0, -0.5], 0.2, sol.t)
    return bool(np.allclose(sol.mean, m, rtol=1e-8) and np.allclose(sol.cov, S, rtol=1e-8, atol=1e-12))


@case("transform round trip", "log coordinates of GBM: E X = x0 e^{a t} (log-normal)", "twin")
def _a8():
    import casadi as ca
    import numpy as np

    import casmom
    x, a, s = ca.SX.sym("x"), ca.SX.sym("a"), ca.SX.sym("s")
    sde = casmom.SDE(x, a * x, s * x, params=(casmom.Param("a", a, 0.3), casmom.Param("s", s, 0.4)))
    sol = tprop(sde, coords("log", ca.log, ca.exp, n=1), [1.0], 1e-4)
    return bool(np.allclose(sol.mean[:, 0], np.exp(0.3 * sol.t) * np.exp(0.5e-4), rtol=1e-3))


# -- B. transform of a jump process ------------------------------------------------------------
@case("transform of jumps", "transform(network.cme(), log coordinates)", "bad", "jump")
def _b1():
    import casadi as ca

    from casmom.transform import transform
    transform(network().cme(), coords("log", ca.log, ca.exp, n=1))
    return False


@case("transform of jumps", "transform(cme(), identity coordinates)", "bad", "jump")
def _b2():
    from casmom.transform import transform
    transform(network().cme(), coords("id", lambda x: x, lambda y: y, n=1))
    return False


@case("transform of jumps", "propagate the cme through transform, E[X(1)] from 0 (exact 6 (1 - e^-1))", "bad", "jump")
def _b3():
    tprop(network().cme(), coords("id", lambda x: x, lambda y: y, n=1), [3.0], 0.0)


@case("transform of jumps", "transform(network.cle(), identity): E[X] = 6 + (3 - 6) e^-t", "twin")
def _b4():
    import numpy as np
    sol = tprop(network().cle(), coords("id", lambda x: x, lambda y: y, n=1), [3.0], 0.0)
    return bool(np.allclose(sol.mean[:, 0], 6 - 3 * np.exp(-sol.t), rtol=1e-8))


# -- C. messages in the user's mean0 ------------------------------------------------------------
def _sqrt(mean0, cov0):
    import casadi as ca

    from casmom.models import ornstein_uhlenbeck
    return tprop(ornstein_uhlenbeck(1), coords("sqrt", ca.sqrt, lambda y: y**2, n=1), mean0, cov0)


@case("coordinates messages", "sqrt coordinates, mean0=[1e-300], cov0=0 (y = 1e-150)", "bad", "mean0 = [1e-300]")
def _c1():
    _sqrt([1e-300], 0.0)


@case("coordinates messages", "sqrt coordinates, mean0=[0], cov0=0", "bad", "mean0 = [0.0]")
def _c2():
    _sqrt([0.0], 0.0)


@case("coordinates messages", "sqrt coordinates, mean0=[0.05], cov0=0.01 (cloud below 0)", "bad", "mean0", "finite")
def _c3():
    _sqrt([0.05], 0.01)


@case("coordinates messages", "sqrt coordinates, mean0=[4]: E x within 1 % of 4 e^-t", "twin")
def _c4():
    import numpy as np
    sol = _sqrt([4.0], 0.0)
    return bool(np.allclose(sol.mean[:, 0], 4 * np.exp(-sol.t), rtol=1e-2))


# -- D. SDE(x, f, g, diffusion_matrix=D) ---------------------------------------------------------
def _sde(g, D, params=()):
    import casadi as ca

    import casmom
    x = ca.SX.sym("x", 2)
    return casmom.SDE(x, -x, g(x) if callable(g) else g, params=params, diffusion_matrix=D)


@case("diffusion matrix", "g = [0,1]^T, D = diag(0, 2)", "bad", "differs")
def _d1():
    import casadi as ca
    _sde(ca.vertcat(0, 1), ca.diag(ca.vertcat(0, 2)))
    return False


@case("diffusion matrix", "g = [0,1]^T, D = diag(1, 0) (noise on the wrong state)", "bad", "differs")
def _d2():
    import casadi as ca
    _sde(ca.vertcat(0, 1), ca.diag(ca.vertcat(1, 0)))
    return False


@case("diffusion matrix", "g = s (no default), D = s (g Q g^T = s^2)", "bad", "differs", "s =")
def _d3():
    import casadi as ca

    import casmom
    y, s = ca.SX.sym("y"), ca.SX.sym("s")
    casmom.SDE(y, -y, s, params=(casmom.Param("s", s),), diffusion_matrix=s)
    return False


@case("diffusion matrix", "g = [1,1]^T, D = [[1,-1],[-1,1]] (rank 1, wrong sign)", "bad", "differs")
def _d4():
    import casadi as ca
    _sde(ca.vertcat(1, 1), ca.SX(ca.DM([[1, -1], [-1, 1]])))
    return False


@case("diffusion matrix", "g = s e2, Q = q (no defaults), D = 2 s^2 q e2 e2^T", "bad", "differs")
def _d5():
    import casadi as ca

    import casmom
    x, s, q = ca.SX.sym("x", 2), ca.SX.sym("s"), ca.SX.sym("q")
    casmom.SDE(x, -x, ca.vertcat(0, s), noise_cov=q, params=(casmom.Param("s", s), casmom.Param("q", q)),
               diffusion_matrix=ca.diag(ca.vertcat(0, 2 * s**2 * q)))
    return False


@case("diffusion matrix", "g = [0,1]^T, D = diag(0, 1): Var v = exact", "twin")
def _d6():
    import casadi as ca
    import numpy as np

    import casmom
    sol = casmom.propagate(_sde(ca.vertcat(0, 1), ca.diag(ca.vertcat(0, 1))), np.linspace(0, 1, 5),
                           mean0=[1.0, 1.0], cov0=0.1)
    e = np.exp(-2 * sol.t)
    return bool(np.allclose(sol.cov[:, 1, 1], 0.1 * e + (1 - e) / 2, rtol=1e-9))


@case("diffusion matrix", "the chemical Langevin equation (g clips sqrt(a), D = S diag(a) S^T)", "twin")
def _d7():
    return network().cle().n == 1


@case("diffusion matrix", "g = s (no default), D = s^2", "twin")
def _d8():
    import casadi as ca

    import casmom
    y, s = ca.SX.sym("y"), ca.SX.sym("s")
    return casmom.SDE(y, -y, s, params=(casmom.Param("s", s),), diffusion_matrix=s**2).n == 1


# -- E. raw_moment ------------------------------------------------------------------------------
@case("raw_moment", "raw_moment([1.5, 0])", "bad", "whole number")
def _e1():
    ou_solution().raw_moment([1.5, 0])


@case("raw_moment", "raw_moment({'x1': 2.7})", "bad", "whole number")
def _e2():
    ou_solution().raw_moment({"x1": 2.7})


@case("raw_moment", "raw_moment(2)", "bad", "powers", "raw_moment([2, 0])")
def _e3():
    ou_solution().raw_moment(2)


@case("raw_moment", "raw_moment('x1')", "bad", "powers")
def _e4():
    ou_solution().raw_moment("x1")


@case("raw_moment", "raw_moment([2, 0, 0]) on 2 states", "bad", "2")
def _e5():
    ou_solution().raw_moment([2, 0, 0])


@case("raw_moment", "raw_moment([-1, 0])", "bad", "-1")
def _e6():
    ou_solution().raw_moment([-1, 0])


@case("raw_moment", "raw_moment([2, 0]) = Var + mean^2 (exact OU)", "twin")
def _e7():
    import numpy as np
    sol = ou_solution()
    m, S = ou_exact(2, [1.0, -0.5], 0.2, sol.t)
    return bool(np.allclose(sol.raw_moment([2, 0]), S[:, 0, 0] + m[:, 0] ** 2, rtol=1e-9))


@case("raw_moment", "raw_moment({'x2': 1}) = E x2 (exact OU)", "twin")
def _e8():
    import numpy as np
    sol = ou_solution()
    return bool(np.allclose(sol.raw_moment({"x2": 1}), ou_exact(2, [1.0, -0.5], 0.2, sol.t)[0][:, 1], rtol=1e-9))


# -- F. JSON / npz --------------------------------------------------------------------------------
@case("json/npz", "from_json: mean with 2 of 5 rows", "bad", "mean", "bad.json")
def _f1():
    json_mutated(lambda d, np: d.update(mean=d["mean"][:2]))


@case("json/npz", "from_json: no 't'", "bad", "'t'", "bad.json")
def _f2():
    json_mutated(lambda d, np: d.pop("t"))


@case("json/npz", "from_json: no 'cov'", "bad", "'cov'", "bad.json")
def _f3():
    json_mutated(lambda d, np: d.pop("cov"))


@case("json/npz", "from_json: cov of 3 states for 2", "bad", "cov", "bad.json")
def _f4():
    json_mutated(lambda d, np: d.update(cov=np.zeros((5, 3, 3)).tolist()))


@case("json/npz", "from_json: a truncated file", "bad", "cut.json", "JSON")
def _f5():
    from casmom import Solution
    text = ou_solution().to_json()
    p = Path(tempfile.mkdtemp()) / "cut.json"
    p.write_text(text[: len(text) // 2])
    Solution.from_json(p)


@case("json/npz", "from_json: an invariant without 'var'", "bad", "var", "bad.json")
def _f6():
    from casmom import Solution
    d = json.loads(rotation(["K"]).to_json())
    d["invariants"]["K"].pop("var")
    p = Path(tempfile.mkdtemp()) / "bad.json"
    p.write_text(json.dumps(d))
    Solution.from_json(p)


@case("json/npz", "from_json: mixture weights of 3 for 2 components", "bad", "weight")
def _f7():
    import numpy as np

    from casmom import Solution
    d = json.loads(ou_solution().to_json())
    d["components"] = {"weight": [0.5, 0.3, 0.2], "mean": np.tile(np.array(d["mean"])[None], (2, 1, 1)).tolist(),
                       "cov": np.tile(np.array(d["cov"])[None], (2, 1, 1, 1)).tolist(), "born": [0.0, 0.0],
                       "parent": [-1, -1], "split_times": []}
    Solution.from_json(json.dumps(d))


@case("json/npz", "from_json: status 'fine'", "bad", "status")
def _f8():
    json_mutated(lambda d, np: d.update(status="fine"))


@case("json/npz", "JSON round trip of a solution", "twin")
def _f9():
    import numpy as np

    from casmom import Solution
    sol = rotation(["K"])
    back = Solution.from_json(sol.to_json())
    return bool(np.array_equal(back.cov, sol.cov) and np.array_equal(back.invariants["K"].var, sol.invariants["K"].var))


@case("json/npz", "npz of an invariant named 'error' (error estimate on)", "accept")
def _f10():
    return npz_keeps(rotation(["error"]), Path(tempfile.mkdtemp()) / "s.npz", "error")


@case("json/npz", "npz of an invariant named 'component' (mixture)", "accept")
def _f11():
    return npz_keeps(rotation(["component"], closure="mixture:max_components=3"), Path(tempfile.mkdtemp()) / "s.npz",
                     "component")


@case("json/npz", "npz of an invariant named 'K': E[K] = 1.02 + 0.18 t", "twin")
def _f12():
    import numpy as np
    sol = rotation(["K"])
    return npz_keeps(sol, Path(tempfile.mkdtemp()) / "s.npz", "K") and bool(
        np.allclose(sol.invariants["K"].mean, 1.02 + 0.18 * sol.t, rtol=1e-9))


@case("json/npz", "to_npz('.')", "bad", "'.'", "directory")
def _f13():
    os.chdir(tempfile.mkdtemp())
    ou_solution().to_npz(".")


@case("json/npz", "to_npz('no/such/dir/x.npz')", "bad", "'no/such/dir/x.npz'")
def _f14():
    os.chdir(tempfile.mkdtemp())
    ou_solution().to_npz("no/such/dir/x.npz")


@case("json/npz", "to_json('no/such/dir/x.json')", "bad", "'no/such/dir/x.json'")
def _f15():
    os.chdir(tempfile.mkdtemp())
    ou_solution().to_json("no/such/dir/x.json")


@case("json/npz", "casmom run --out existing-file/x.json", "bad", "is a file")
def _f16():
    d = Path(tempfile.mkdtemp())
    (d / "f").write_text("")
    return cli(["run", "ornstein-uhlenbeck", "--t-final", "0.1", "--out", str(d / "f" / "x.json")])


@case("json/npz", "to_npz('x.npz') in the working directory", "twin")
def _f17():
    import numpy as np
    os.chdir(tempfile.mkdtemp())
    sol = ou_solution()
    sol.to_npz("x.npz")
    return bool(np.array_equal(np.load("x.npz")["cov"], sol.cov))


# -- G. export of a mixture ---------------------------------------------------------------------
@case("export mixture", "casmom export ornstein-uhlenbeck --closure mixture", "bad", "mixture", "gaussian")
def _g1():
    return cli(["export", "ornstein-uhlenbeck", "--closure", "mixture", "--out", tempfile.mkdtemp() + "/m"])


@case("export mixture", "casmom export two-body --closure mixture:rule=sr3", "bad", "mixture", "gaussian:sr3")
def _g2():
    return cli(["export", "two-body", "--closure", "mixture:rule=sr3", "--out", tempfile.mkdtemp() + "/m"])


@case("export mixture", "export_c(make_system(ou, 'mixture'))", "bad", "mixture", "gaussian")
def _g3():
    from casmom.codegen import export_c
    from casmom.models import ornstein_uhlenbeck
    from casmom.moments import make_system
    export_c(make_system(ornstein_uhlenbeck(2), "mixture"), tempfile.mkdtemp() + "/m")
    return False


@case("export mixture", "casmom export ornstein-uhlenbeck --closure gaussian", "twin")
def _g4():
    out = tempfile.mkdtemp() + "/g"
    return cli(["export", "ornstein-uhlenbeck", "--closure", "gaussian", "--out", out],
               lambda: (Path(out) / "main.c").exists() and "mixture" not in (Path(out) / "README.md").read_text())


# -- H. too few Monte Carlo paths ----------------------------------------------------------------
@case("validate samples", "casmom validate ornstein-uhlenbeck --samples 2", "bad", "samples", "100")
def _h1():
    return cli(["validate", "ornstein-uhlenbeck", "--samples", "2", "--quiet"])


@case("validate samples", "casmom validate rigid-body --samples 10 --t-final 5", "bad", "samples", "100")
def _h2():
    return cli(["validate", "rigid-body", "--samples", "10", "--t-final", "5", "--quiet"])


@case("validate samples", "validate(sol, monte_carlo(..., samples=5))", "bad", "100")
def _h3():
    import numpy as np

    import casmom
    from casmom.models import ornstein_uhlenbeck
    from casmom.validate import validate
    t = np.linspace(0, 1, 5)
    sol = casmom.propagate(ornstein_uhlenbeck(2), t, mean0=[1.0, 1.0], cov0=0.1)
    mc = casmom.monte_carlo(ornstein_uhlenbeck(2), t, mean0=[1.0, 1.0], cov0=0.1, samples=5, seed=0, dt=0.05)
    validate(sol, mc)
    return False


@case("validate samples", "casmom study two-body --samples 2", "bad", "samples", "100", timeout=90)
def _h4():
    return cli(["study", "two-body", "--samples", "2", "--t-final", "1", "--out", tempfile.mkdtemp()])


@case("validate samples", "casmom paper --rigid-body-samples 2 --two-body-samples 2", "bad", "samples", "100",
      timeout=90)
def _h5():
    return cli(["paper", "--rigid-body-samples", "2", "--two-body-samples", "2", "--out", tempfile.mkdtemp()])


@case("validate samples", "casmom validate ornstein-uhlenbeck --samples 400 --t-final 0.5 (exact: agrees)", "twin")
def _h6():
    from casmom.cli import main
    err, out = io.StringIO(), io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(out):
        rc = main(["validate", "ornstein-uhlenbeck", "--samples", "400", "--t-final", "0.5", "--quiet"])
    if rc == 2:
        raise Refused(err.getvalue().strip())
    return rc == 0 and "AGREE" in out.getvalue()


# -- I. hangs: the build budget --------------------------------------------------------------------
@case("size guards", "make_system(rigid_body(), 'cumulant:40') (12,340 moments)", "bad", "cumulant:", "estimated")
def _i1():
    from casmom.models import rigid_body
    from casmom.moments import make_system
    make_system(rigid_body(), "cumulant:40")
    return False


@case("size guards", "make_system(ornstein_uhlenbeck(3), 'cumulant:60') (39,710 moments)", "bad", "estimated")
def _i2():
    from casmom.models import ornstein_uhlenbeck
    from casmom.moments import make_system
    make_system(ornstein_uhlenbeck(3), "cumulant:60")
    return False


@case("size guards", "casmom run rigid-body --closure cumulant:30", "bad", "cumulant")
def _i3():
    return cli(["run", "rigid-body", "--closure", "cumulant:30"])


@case("size guards", "casmom run ornstein-uhlenbeck --closure cumulant:40 (860 moments)", "bad", "cumulant", "or lower")
def _i4():
    return cli(["run", "ornstein-uhlenbeck", "--closure", "cumulant:40"])


@case("size guards", "propagate(1-state OU, closure='cumulant:200')", "bad", "cumulant", "or lower")
def _i5():
    import numpy as np

    import casmom
    from casmom.models import ornstein_uhlenbeck
    casmom.propagate(ornstein_uhlenbeck(1), np.linspace(0, 1, 11), mean0=[1.0], cov0=0.1, closure="cumulant:200")
    return False


@case("size guards", "propagate(1-state OU, closure='cumulant:24') (twin: exact)", "twin")
def _i5_twin():
    import numpy as np

    import casmom
    from casmom.models import ornstein_uhlenbeck
    t = np.linspace(0, 1, 11)
    sol = casmom.propagate(ornstein_uhlenbeck(1), t, mean0=[1.0], cov0=0.1, closure="cumulant:24", error_estimate=False)
    return bool(np.allclose(sol.cov[:, 0, 0], 0.5 - 0.4 * np.exp(-2 * t), rtol=1e-8))


@case("size guards", "propagate(dx = (-x - x^3) dt + 0.5 dB, closure='cumulant:200')", "bad", "cumulant", "or lower")
def _i6():
    import casadi as ca
    import numpy as np

    import casmom
    x = ca.SX.sym("x")
    casmom.propagate(casmom.SDE(x, -x - x**3, ca.SX(0.5)), np.linspace(0, 1, 11), mean0=[0.5], cov0=0.1,
                     closure="cumulant:200")
    return False


@case("size guards", "make_system(rigid_body(), 'cumulant:6') builds (87 moments)", "twin")
def _i7():
    from casmom.models import rigid_body
    from casmom.moments import make_system
    return make_system(rigid_body(), "cumulant:6").size == 87


@case("size guards", "casmom run ornstein-uhlenbeck --closure cumulant:6: exact OU mean", "twin")
def _i8():
    import numpy as np
    out = Path(tempfile.mkdtemp()) / "o.json"

    def check():
        d = json.loads(out.read_text())
        return bool(np.allclose(d["mean"][-1], np.exp(-1.0) * np.ones(2), rtol=1e-8))

    return cli(["run", "ornstein-uhlenbeck", "--closure", "cumulant:6", "--t-final", "1", "--out", str(out)], check)


# -- J. command-line parsing -----------------------------------------------------------------------
def _run_json(argv, check):
    out = Path(tempfile.mkdtemp()) / "o.json"
    return cli(argv + ["--out", str(out)], lambda: check(json.loads(out.read_text())))


@case("cli parsing", "--closure mixture:test=none (a documented value)", "accept")
def _j1():
    return _run_json(["run", "ornstein-uhlenbeck", "--closure", "mixture:test=none", "--t-final", "0.2"],
                     lambda d: d["meta"]["closure"]["test"] == "none")


@case("cli parsing", "--closure 'mixture:rule=ut(alpha=1,beta=2)'", "accept")
def _j2():
    return _run_json(["run", "ornstein-uhlenbeck", "--closure", "mixture:rule=ut(alpha=1,beta=2)", "--t-final", "0.2"],
                     lambda d: d["meta"]["closure"]["rule"] == "ut(alpha=1,beta=2)")


@case("cli parsing", "--mean0 -1,-1: mean = -e^{-t}", "accept")
def _j3():
    import numpy as np
    return _run_json(["run", "ornstein-uhlenbeck", "--mean0", "-1,-1", "--t-final", "1"],
                     lambda d: bool(np.allclose(d["mean"][-1], -np.exp(-1.0) * np.ones(2), rtol=1e-9)))


@case("cli parsing", "--mean0=-1,-1: mean = -e^{-t}", "twin")
def _j4():
    import numpy as np
    return _run_json(["run", "ornstein-uhlenbeck", "--mean0=-1,-1", "--t-final", "1"],
                     lambda d: bool(np.allclose(d["mean"][-1], -np.exp(-1.0) * np.ones(2), rtol=1e-9)))


@case("cli parsing", "--closure mixture:max_components=none", "bad", "max_components")
def _j5():
    return cli(["run", "ornstein-uhlenbeck", "--closure", "mixture:max_components=none", "--t-final", "0.2"])


@case("cli parsing", "--closure mixture:max_components=3,max_components=5 (given twice)", "bad", "twice")
def _j6():
    return cli(["run", "ornstein-uhlenbeck", "--closure", "mixture:max_components=3,max_components=5", "--t-final", "0.2"])


@case("cli parsing", "--t-final -1", "bad", "> 0")
def _j7():
    return cli(["run", "ornstein-uhlenbeck", "--t-final", "-1"])


@case("cli parsing", "--cov0 -1 (a negative variance)", "bad", "cov0")
def _j8():
    return cli(["run", "ornstein-uhlenbeck", "--cov0", "-1", "--t-final", "0.2"])


@case("cli parsing", "mc --mean0 -0.5,.5 --samples 2000: sample mean within 5 s.e. of -0.5 e^{-t}", "accept")
def _j9():
    import numpy as np
    out = Path(tempfile.mkdtemp()) / "mc.json"

    def check():
        d = json.loads(out.read_text())
        z = (np.array(d["mean"][-1]) - np.array([-0.5, 0.5]) * np.exp(-0.5)) / np.array(d["mean_se"][-1])
        return bool(np.all(np.abs(z) < 5))

    return cli(["mc", "ornstein-uhlenbeck", "--mean0", "-0.5,.5", "--samples", "2000", "--t-final", "0.5",
                "--quiet", "--out", str(out)], check)


# -- the runner ---------------------------------------------------------------------------------
def judge(kind: str, keywords, fn) -> tuple[str, str]:
    """The outcome of one case, in this process."""
    try:
        result = fn()
    except Exception as exc:  # the point: classify whatever comes out
        msg = " ".join(str(exc).split())
        raw = isinstance(exc, (KeyError, IndexError, AttributeError, json.JSONDecodeError)) or not isinstance(
            exc, (ValueError, TypeError, OSError))
        if "Traceback" in msg or raw:
            return "traceback", f"{type(exc).__name__}: {msg[:300]}"
        if kind != "bad":
            return "unclear", f"a valid input refused: {msg[:300]}"
        missing = [k for k in keywords if k.lower() not in msg.lower()]
        return ("unclear", f"{msg[:300]} (lacks {missing})") if missing else ("clean", msg[:160])
    if kind == "bad":
        return "silent wrong", f"accepted (returned {result!r:.80})"
    return ("clean", "right answer") if result is True else ("silent wrong", f"wrong answer ({result!r:.80})")


def child(index: int) -> None:
    import warnings

    warnings.simplefilter("ignore")
    cls, label, kind, fn, keywords, _ = CASES[index]
    outcome, detail = judge(kind, keywords, fn)
    print("RESULT " + json.dumps({"outcome": outcome, "detail": detail}), flush=True)


def run(index: int, timeout: float) -> tuple[str, str, float]:
    cmd = [sys.executable, str(Path(__file__).resolve()), "--child", str(index)]
    t0 = time.perf_counter()
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        return "hang", f"still running after {timeout:g} s (killed)", time.perf_counter() - t0
    dt = time.perf_counter() - t0
    for line in proc.stdout.splitlines():
        if line.startswith("RESULT "):
            r = json.loads(line[len("RESULT "):])
            return r["outcome"], r["detail"], dt
    return "traceback", (proc.stderr.strip().splitlines() or ["no output"])[-1][:300], dt


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--timeout", type=float, default=30.0, help="seconds after which a case is a hang")
    p.add_argument("--only", default=None, help="run the cases of this class only")
    p.add_argument("--json", default=None, help="also write the results to this JSON file")
    p.add_argument("--child", type=int, default=None, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.child is not None:
        child(args.child)
        return 0
    import casmom

    print(f"casmom from {Path(casmom.__file__).parent} ({len(CASES)} cases, hang = over {args.timeout:g} s)")
    rows = []
    for i, (cls, label, kind, _, _, timeout) in enumerate(CASES):
        if args.only and cls != args.only:
            continue
        outcome, detail, dt = run(i, timeout or args.timeout)
        rows.append({"class": cls, "case": label, "kind": kind, "outcome": outcome, "detail": detail, "seconds": dt})
        print(f"  [{outcome:12s}] {dt:5.1f} s  {cls}: {label}", flush=True)
    classes = list(dict.fromkeys(r["class"] for r in rows))
    print(f"\n{'class':22s} {'cases':>5s} " + " ".join(f"{o:>12s}" for o in OUTCOMES))
    total = Counter()
    for c in classes:
        n = Counter(r["outcome"] for r in rows if r["class"] == c)
        total.update(n)
        print(f"{c:22s} {sum(n.values()):5d} " + " ".join(f"{n[o]:12d}" for o in OUTCOMES))
    print(f"{'all':22s} {sum(total.values()):5d} " + " ".join(f"{total[o]:12d}" for o in OUTCOMES))
    bad = [r for r in rows if r["outcome"] != "clean"]
    if bad:
        print("\nnot clean:")
        for r in bad:
            print(f"  [{r['outcome']}] {r['class']}: {r['case']}\n      {r['detail']}")
    if args.json:
        Path(args.json).write_text(json.dumps({"casmom": str(Path(casmom.__file__).parent), "rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
