"""Bad inputs to the reaction-network API (issue 23), before and after: what each one does.

    cd /tmp && python /work/main/benchmarks/reaction_inputs_23.py \\
        [--old /tmp/old] [--old-label ad26dfa] [--new /work/main] [--timeout 60] [--json FILE]

Run it from a directory that holds no ``casmom/`` (Python puts the working directory first on
the path). ``--old`` is a checkout of the code before the fixes (e.g. ``git archive ad26dfa | tar
-x -C /tmp/old``), ``--new`` the current one; each case runs in its own Python process with
``PYTHONPATH`` set to one of them (the child checks ``casmom.__file__`` is under it), from a
temporary directory, killed after ``--timeout`` seconds (recorded as ``hang``). Writes
``benchmarks/results/reaction_inputs_23.json`` (default) and prints the table
``| input | before | after |``.

Every case is judged in the child:

- **clean error**: an exception raised by casmom's own code (ValueError, TypeError,
  MemoryBudgetError, IntegrationError) whose message holds the case's key words (the problem
  named, e.g. the reaction or the line, and a fix);
- **traceback**: any other exception (raised in numpy, CasADi, the lowered propensities, an
  AttributeError ...) or casmom's own exception without those key words (an unclear message);
- **silent wrong**: a bad input that returns an answer (described in one line);
- **works**: a valid input (a new feature, a closure that used to be refused) whose answer is
  checked against an exact reference: the master equation solved on a box by this script's own
  small finite state projection (scipy's expm_multiply; no casmom code);
- **missing**: the API (``from_text``, ``fsp``) does not exist;
- **hang**: over the timeout.

The wall time is the case's call, from building the network to the answer or the exception (the
import of casmom excluded; in case 7 only the ``seed=None`` call); the process time is in the
JSON too. Details (a message's first 200 characters) are printed whole.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
import time
import traceback
from pathlib import Path

HERE = Path(__file__).resolve()
CASES: dict[str, dict] = {}
NOTES: dict[str, str] = {}  # extra facts a case records for its detail (child only)


def case(cid: str, label: str, *keywords: str, feature: str | None = None):
    """Register a case: `keywords` (regexes, all required, case-insensitive) make a refusal
    clean; `feature` is the attribute whose absence means `missing`. The function returns
    `(correct, one-line description)` when it does not raise."""

    def deco(fn):
        CASES[cid] = {"label": label, "fn": fn, "keywords": keywords, "feature": feature}
        return fn

    return deco


# -- the exact reference (independent of casmom) ----------------------------------------------
def reference_fsp(species_bounds, reactions, x0, t):
    """Mean and covariance at `t` of the master equation on the box 0 <= x_i <= b_i:
    `reactions` is a list of (stoichiometry, propensity(x) -> array over the states)."""
    import numpy as np
    import scipy.sparse as sp
    from scipy.sparse.linalg import expm_multiply

    shape = tuple(b + 1 for b in species_bounds)
    grid = np.indices(shape).reshape(len(shape), -1)  # (n, N)
    N = grid.shape[1]
    rows, cols, vals = [], [], []
    for nu, prop in reactions:
        a = np.maximum(prop(grid.astype(float)), 0.0)
        y = grid + np.asarray(nu)[:, None]
        inside = np.all((y >= 0) & (y < np.array(shape)[:, None]), axis=0)
        rows += [np.ravel_multi_index(y[:, inside], shape), np.arange(N)]
        cols += [np.arange(N)[inside], np.arange(N)]
        vals += [a[inside], -a]
    A = sp.csc_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(N, N))
    p = np.zeros(N)
    p[np.ravel_multi_index(tuple(int(v) for v in x0), shape)] = 1.0
    out, t_prev = [], 0.0
    for tk in t:
        if tk > t_prev:
            p = expm_multiply(A * (tk - t_prev), p)
            t_prev = tk
        mass = p.sum()
        mean = grid @ p / mass
        d = grid - mean[:, None]
        out.append((mean, (d * p) @ d.T / mass, 1.0 - mass))
    return out


DIMER = {"k1": 0.05, "k2": 0.2, "k3": 4.0, "k4": 0.1}


def dimer_reference(x0, t_end=10.0):
    k = DIMER
    reactions = [((-2, 1), lambda x: k["k1"] * x[0] * (x[0] - 1)), ((2, -1), lambda x: k["k2"] * x[1]),
                 ((1, 0), lambda x: k["k3"] + 0 * x[0]), ((-1, 0), lambda x: k["k4"] * x[0])]
    mean, cov, lost = reference_fsp((70, 70), reactions, x0, [t_end])[0]
    assert lost < 1e-9, lost
    return mean, cov


def hill_reference(t):
    reactions = [((1,), lambda x: 6.0 / (1 + x[0] ** 2)), ((-1,), lambda x: 0.1 * x[0])]
    res = reference_fsp((80,), reactions, (0,), t)
    assert all(r[2] < 1e-9 for r in res)
    return [r[1][0, 0] for r in res]


# -- networks (child only) --------------------------------------------------------------------
def _decay():
    from casmom.reactions import Reaction

    return Reaction({"A": 1}, {}, 1.0)


def _network(first, **kw):
    """A one-species network: `first` and the decay A -> 0 at rate 1."""
    from casmom.reactions import ReactionNetwork

    return ReactionNetwork(["A"], [first, _decay()], **kw)


def _dimer():
    import casadi as ca

    from casmom import Param
    from casmom.reactions import Reaction, ReactionNetwork

    return ReactionNetwork(
        ["A", "B"],
        [Reaction({"A": 2}, {"B": 1}, "k1"), Reaction({"B": 1}, {"A": 2}, "k2"),
         Reaction({}, {"A": 1}, "k3"), Reaction({"A": 1}, {}, "k4")],
        params=[Param(n, ca.SX.sym(n), v) for n, v in DIMER.items()], name="dimerization")


def _hill():
    import casadi as ca

    from casmom import Param
    from casmom.reactions import Reaction, ReactionNetwork

    return ReactionNetwork(
        ["P"],
        [Reaction({}, {"P": 1}, None, propensity=lambda s, p: p["a"] / (1 + (s["P"] / p["Kd"]) ** 2),
                  name="repressed birth"),
         Reaction({"P": 1}, {}, "g")],
        params=[Param("a", ca.SX.sym("a"), 6.0), Param("Kd", ca.SX.sym("Kd"), 1.0), Param("g", ca.SX.sym("g"), 0.1)],
        name="autorepressor")


T3 = [0.0, 1.0, 2.0]


def _ssa_answer(res):
    """What an SSA of 'something -> A' + 'A -> 0 (rate 1)' from A = 5 returned, against pure decay."""
    import numpy as np

    mean = res.mean[:, 0]
    decay = 5 * np.exp(-np.asarray(T3))
    as_decay = bool(np.all(np.abs(mean - decay) <= 4 * res.mean_se[:, 0] + 1e-12))
    what = "the same as the pure decay 5 e^-t (the bad reaction never fires)" if as_decay else "not the pure decay"
    if np.allclose(mean, 5.0):
        what = "A stays 5 (no reaction fires at all)"
    return False, f"returned E[A](t = 0, 1, 2) = {np.round(mean, 2).tolist()}: {what}"


# -- the cases --------------------------------------------------------------------------------
@case("1", "`Reaction({}, {'A': 1}, -1.0)` in a network, then SSA", r"rate -1", r"reverse")
def _c1():
    from casmom.reactions import Reaction

    return _ssa_answer(_network(Reaction({}, {"A": 1}, -1.0)).ssa(T3, x0=[5], samples=400, seed=0))


@case("2", "`omega=-10`, then SSA", r"omega", r"-10", r"> 0")
def _c2():
    from casmom.reactions import Reaction

    return _ssa_answer(_network(Reaction({}, {"A": 1}, 5.0), omega=-10).ssa(T3, x0=[5], samples=400, seed=0))


@case("3a", "propensity `s['A'] * float('nan')`, then SSA", r"0 -> A", r"propensity is nan", r"check")
def _c3a():
    from casmom.reactions import Reaction

    net = _network(Reaction({}, {"A": 1}, None, propensity=lambda s, p: s["A"] * float("nan")))
    return _ssa_answer(net.ssa(T3, x0=[5], samples=400, seed=0))


@case("3b", "propensity `ca.SX(nan)`, then SSA", r"0 -> A", r"propensity is nan", r"check")
def _c3b():
    import casadi as ca
    import numpy as np

    from casmom.reactions import Reaction

    net = _network(Reaction({}, {"A": 1}, None, propensity=lambda s, p: ca.SX(np.nan)))
    return _ssa_answer(net.ssa(T3, x0=[5], samples=400, seed=0))


def _vector_network():
    import casadi as ca

    from casmom.reactions import Reaction

    return _network(Reaction({}, {"A": 1}, None, propensity=lambda s, p: ca.vertcat(s["A"], 1)))


@case("4a", "propensity returning a 2-vector, then SSA", r"0 -> A", r"one scalar", r"shape \(2, 1\)")
def _c4a():
    return _ssa_answer(_vector_network().ssa(T3, x0=[5], samples=400, seed=0))


@case("4b", "propensity returning a 2-vector, then `propagate(cme(), closure='gaussian')`",
      r"0 -> A", r"one scalar", r"shape \(2, 1\)")
def _c4b():
    import numpy as np

    import casmom

    sol = casmom.propagate(_vector_network().cme(), T3, mean0=[5], cov0=0.0, closure="gaussian")
    return False, (f"returned E[A](t = 0, 1, 2) = {np.round(sol.mean[:, 0], 2).tolist()} (status {sol.status.value}): "
                   f"the vector's 2nd entry (1) taken as the decay's propensity, dA/dt = A - 1")


@case("5", "no-op `Reaction({'A': 1}, {'A': 1}, 1.0)`: does the message name it?",
      r"'A -> A'", r"changes no species count", r"remove it")
def _c5():
    return _ssa_answer(_network(_noop()).ssa(T3, x0=[5], samples=400, seed=0))


def _noop():
    from casmom.reactions import Reaction

    return Reaction({"A": 1}, {"A": 1}, 1.0)


@case("6", "`cle(count_clipped=True)` in `propagate(..., closure='gaussian')`",
      r"sampling only", r"count_clipped", r"monte_carlo")
def _c6():
    import numpy as np

    import casmom
    from casmom.reactions import Reaction

    net = _network(Reaction({}, {"A": 1}, 2.0))
    sol = casmom.propagate(net.cle(count_clipped=True), T3, mean0=[2.0, 0.0], cov0=0.0, closure="gaussian")
    return False, f"returned a solution (status {sol.status.value}), E = {np.round(sol.mean[-1], 3).tolist()} at t = 2"


@case("7", "`ssa(..., seed=None)`: does it simulate, then fail?", r"seed must be", r"None", r"seed=0")
def _c7():
    import numpy as np

    from casmom.reactions import Reaction

    net = _network(Reaction({}, {"A": 1}, 5.0))
    t = np.linspace(0.0, 10.0, 11)
    t0 = time.perf_counter()
    net.ssa(t, x0=[0], samples=20000, seed=0)
    NOTES["7"] = f"the same call with seed=0 (20,000 paths) takes {time.perf_counter() - t0:.2f} s"
    NOTES["start"] = time.perf_counter()  # the timed call is the seed=None one
    res = net.ssa(t, x0=[0], samples=20000, seed=None)
    return False, f"returned E[A](10) = {res.mean[-1, 0]:.3f} with meta seed {res.meta.get('seed')!r}"


def _closure_case(closure, x0):
    import warnings

    import numpy as np

    import casmom

    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        NOTES["start"] = time.perf_counter()
        sol = casmom.propagate(_dimer().cme(), np.linspace(0.0, 10.0, 11), mean0=x0, cov0=0.0, closure=closure)
        NOTES["elapsed"] = time.perf_counter() - NOTES["start"]
    _, cov = dimer_reference(x0)
    err = np.diag(sol.cov[-1]) / np.diag(cov) - 1
    warned = [str(m.message) for m in w if "estimated error" in str(m.message)]
    ok = sol.status.value == "success" and bool(np.all(np.abs(err) < 0.10))
    return ok, (f"runs (status {sol.status.value}); Var A, Var B at t = 10 off the exact by "
                f"{np.round(100 * err, 2).tolist()} %" + ("; its error estimate warns" if warned else ""))


@case("8a", "`gamma` closure from `cov0=0`, dimerization (2 A <-> B, 0 <-> A) at A = B = 5",
      r"gamma", r"cov0|variance|point mass")
def _c8a():
    return _closure_case("gamma", [5, 5])


@case("8b", "`gamma` closure from a zero count (A = B = 0, cov0=0)", r"gamma", r"zero count|cov0|variance")
def _c8b():
    return _closure_case("gamma", [0, 0])


@case("8c", "`lognormal` closure from a zero count (A = B = 0, cov0=0)",
      r"lognormal", r"zero count|mu -> 0", r"start from positive counts|use 'gamma'")
def _c8c():
    return _closure_case("lognormal", [0, 0])


@case("9", "`cumulant:3` on the Hill propensity a/(1+(P/Kd)^2) (a=6, Kd=1, g=0.1, from P = 0)",
      r"polynomial", r"linearized|gaussian")
def _c9():
    import warnings

    import numpy as np

    import casmom

    t = np.linspace(0.0, 20.0, 41)
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        NOTES["start"] = time.perf_counter()
        sol = casmom.propagate(_hill().cme(), t, mean0=[0], cov0=0.0, closure="cumulant:3")
        NOTES["elapsed"] = time.perf_counter() - NOTES["start"]
    idx = [1, 10, 20, 40]  # t = 0.5, 5, 10, 20
    exact = np.array(hill_reference(t[idx]))
    err = sol.cov[idx, 0, 0] / exact - 1
    warned = [str(m.message) for m in w if "estimated error" in str(m.message)]
    ok = sol.status.value == "success" and bool(np.all(np.abs(err[1:]) < 0.02))
    return ok, (f"runs; Var P at t = 0.5, 5, 10, 20 off the exact by {np.round(100 * err, 2).tolist()} %"
                + ("; its error estimate warns: " + warned[0][:90] if warned else "; no warning"))


@case("10a", "`from_text('2 A -> B, k1\\nB -> 2 A, k2', params={'k1': 0.05, 'k2': 0.1})`", feature="from_text")
def _c10a():
    import casadi as ca
    import numpy as np

    from casmom.reactions import ReactionNetwork

    net = ReactionNetwork.from_text("2 A -> B, k1\nB -> 2 A, k2", params={"k1": 0.05, "k2": 0.1})
    f = ca.Function("a", [net.state, ca.vertcat(*[p.symbol for p in net.params])], [net.propensities()])
    a = np.array(f([10, 3], [p.default for p in net.params])).ravel()
    ok = (net.species == ("A", "B") and net.stoichiometry.tolist() == [[-2, 2], [1, -1]]
          and np.allclose(a, [0.05 * 10 * 9, 0.1 * 3]))
    return ok, (f"species {list(net.species)}, S = {net.stoichiometry.tolist()}, a(10, 3) = {a.round(3).tolist()}, "
                f"labels {[r.label for r in net.reactions]}")


@case("10b", "`from_text('2 A -> , k1')` (an empty product side)", r"line 1", feature="from_text")
def _c10b():
    from casmom.reactions import ReactionNetwork

    net = ReactionNetwork.from_text("2 A -> , k1", params={"k1": 0.05})
    return False, (f"accepted as {[r.label for r in net.reactions]}: an empty side is read as '0' "
                   f"(no species; the grammar in text.py's docstring lists only '0')")


@case("10c", "`from_text('2 A -> B, k1\\nB -> 2 A k2')` (a line without its comma)",
      r"line 2", r"'B -> 2 A k2'", r"no rate", r"comma", feature="from_text")
def _c10c():
    from casmom.reactions import ReactionNetwork

    net = ReactionNetwork.from_text("2 A -> B, k1\nB -> 2 A k2", params={"k1": 0.05})
    return False, f"accepted as {[r.label for r in net.reactions]}"


@case("11a", "`dimerization.fsp(t, x0=[5, 5])` (automatic box)", feature="fsp")
def _c11a():
    import numpy as np

    res = _dimer().fsp(np.linspace(0.0, 10.0, 11), x0=[5, 5])
    _, cov = dimer_reference([5, 5])
    err = np.diag(res.cov[-1]) / np.diag(cov) - 1
    ok = bool(np.all(np.abs(err) < 1e-5)) and res.lost_mass[-1] < 1e-6
    return ok, (f"{res.states} states {list(res.bounds)}, lost mass {res.lost_mass[-1]:.1e}, Var A, Var B at t = 10 "
                f"off the exact by {np.abs(err).max():.1e} (relative)")


@case("11b", "`dimerization.fsp(t, x0=[5, 5], bounds=[100000, 100000])` (over the memory budget)",
      r"10,000,200,001 states", r"memory_limit", r"bounds", feature="fsp")
def _c11b():
    import numpy as np

    res = _dimer().fsp(np.linspace(0.0, 10.0, 11), x0=[5, 5], bounds=[100000, 100000])
    return False, f"returned {res.states} states"


# -- the child: one case, one JSON line ---------------------------------------------------------
def child(cid: str, root: str) -> None:
    import casmom

    record = {"casmom": casmom.__file__}
    if not Path(casmom.__file__).resolve().is_relative_to(Path(root).resolve()):
        record.update(outcome="error", detail=f"imported {casmom.__file__}, not from {root}")
        print(json.dumps(record))
        return
    pkg = Path(casmom.__file__).resolve().parent
    spec = CASES[cid]
    start = time.perf_counter()
    try:
        ok, what = spec["fn"]()
        record.update(outcome="works" if ok else "silent wrong", detail=what)
    except Exception as exc:  # noqa: BLE001 - every exception is the measurement
        msg = " ".join(str(exc).split())
        frames = traceback.extract_tb(exc.__traceback__)
        last = frames[-1]
        in_pkg = Path(last.filename).resolve().is_relative_to(pkg) if os.path.exists(last.filename) else False
        record["raised"] = {"type": type(exc).__name__, "file": last.filename, "line": last.lineno,
                            "source": (last.line or "").strip(), "in_casmom": in_pkg}
        if spec["feature"] and isinstance(exc, AttributeError) and spec["feature"] in msg:
            record["outcome"] = "missing"
        elif (in_pkg and type(exc).__name__ in ("ValueError", "TypeError", "MemoryBudgetError", "IntegrationError")
              and all(re.search(k, msg, re.IGNORECASE) for k in spec["keywords"]) and spec["keywords"]):
            record["outcome"] = "clean error"
        else:
            record["outcome"] = "traceback"
            if in_pkg and spec["keywords"]:
                record["lacks"] = [k for k in spec["keywords"] if not re.search(k, msg, re.IGNORECASE)]
        where = Path(last.filename).name if in_pkg or "lowered" in last.filename else last.filename
        record["detail"] = f"{type(exc).__name__}: {msg}"[:200]
        record["raised_at"] = f"{where}:{last.lineno}"
    end = time.perf_counter()
    record["seconds"] = round(NOTES.get("elapsed", end - NOTES.get("start", start)), 3)
    if cid in NOTES:
        record["note"] = NOTES[cid]
    print(json.dumps(record))


def run_case(cid: str, root: str, timeout: float) -> dict:
    env = dict(os.environ, PYTHONPATH=root, PYTHONWARNINGS="ignore")
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as cwd:
        try:
            p = subprocess.run([sys.executable, str(HERE), "--child", cid, "--root", root], cwd=cwd, env=env,
                               capture_output=True, text=True, timeout=timeout)
        except subprocess.TimeoutExpired:
            return {"outcome": "hang", "detail": f"killed after {timeout:g} s", "seconds": timeout,
                    "process_seconds": timeout}
    lines = [ln for ln in p.stdout.splitlines() if ln.startswith("{")]
    if not lines:
        rec = {"outcome": "traceback", "detail": f"the process died (exit {p.returncode}): {p.stderr[-200:]}"}
    else:
        rec = json.loads(lines[-1])
    rec["process_seconds"] = round(time.perf_counter() - t0, 2)
    return rec


def cell(rec: dict) -> str:
    text = f"**{rec['outcome']}** ({rec['seconds']:.2f} s): {rec['detail']}"
    if rec["outcome"] == "traceback" and rec.get("raised_at"):
        src = rec["raised"]["source"][:60]
        text += f" [raised at {rec['raised_at']}" + (f": `{src}`]" if src else "]")
    if rec.get("lacks"):
        text += f" [raised in casmom's code; the message lacks {rec['lacks']}]"
    if rec.get("note"):
        text += f" [{rec['note']}]"
    return text.replace("|", "\\|").replace("\n", " ")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--old", default="/tmp/old")
    ap.add_argument("--old-label", default="ad26dfa")
    ap.add_argument("--new", default=str(HERE.parents[1]))
    ap.add_argument("--timeout", type=float, default=60.0)
    ap.add_argument("--json", default=str(HERE.parent / "results" / "reaction_inputs_23.json"))
    ap.add_argument("--child")
    ap.add_argument("--root")
    args = ap.parse_args()
    if args.child:
        child(args.child, args.root)
        return
    new_commit = subprocess.run(["git", "-C", args.new, "rev-parse", "--short", "HEAD"], capture_output=True,
                                text=True).stdout.strip()
    def dirty():  # uncommitted changes of the package measured as "after"
        return subprocess.run(["git", "-C", args.new, "status", "--porcelain", "--", "casmom"], capture_output=True,
                              text=True).stdout.split("\n")

    dirty_start = [ln for ln in dirty() if ln.strip()]
    results = []
    for cid, spec in CASES.items():
        before = run_case(cid, args.old, args.timeout)
        after = run_case(cid, args.new, args.timeout)
        results.append({"case": cid, "input": spec["label"], "before": before, "after": after})
        print(f"{cid}: {before['outcome']} -> {after['outcome']}", file=sys.stderr)
    out = {
        "what": "bad inputs to the reaction-network API (issue 23), before and after",
        "command": "cd /tmp && python " + str(HERE) + f" --old {args.old} --new {args.new}",
        "before": {"commit": args.old_label, "root": args.old},
        "after": {"commit": new_commit, "root": args.new, "uncommitted_in_casmom_at_start": dirty_start,
                  "uncommitted_in_casmom_at_end": [ln for ln in dirty() if ln.strip()]},
        "python": sys.version.split()[0],
        "timeout_seconds": args.timeout,
        "cases": results,
    }
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(out, indent=1) + "\n")
    print(f"| input | before ({args.old_label}) | after ({new_commit}) |")
    print("|---|---|---|")
    for r in results:
        print(f"| {r['case']}. {r['input'].replace('|', chr(92) + '|')} | {cell(r['before'])} | {cell(r['after'])} |")
    print(f"\nwrote {args.json}", file=sys.stderr)


if __name__ == "__main__":
    main()
