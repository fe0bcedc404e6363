"""Every example runs (reduced sizes), so the examples cannot rot."""

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"

# example file -> arguments that keep it to a few seconds ("{out}" is a temporary folder)
REDUCED = {
    "rigid_body_paper.py": ["--samples", "2000", "--t-final", "10", "--out", "{out}"],
    "custom_sde.py": ["--t-final", "5"],
    "two_body_study.py": ["--samples", "2000", "--t-final", "1", "--dt", "0.0125", "--no-halving", "--out", "{out}"],
    "closure_convergence.py": ["--samples", "2000", "--t-final", "10", "--out", "{out}"],
    "robust_design.py": ["--quick"],
}


def test_every_example_is_listed():
    assert sorted(p.name for p in EXAMPLES.glob("*.py")) == sorted(REDUCED)


@pytest.mark.parametrize("name", sorted(REDUCED))
def test_example_runs(name, tmp_path):
    args = [a.replace("{out}", str(tmp_path)) for a in REDUCED[name]]
    proc = subprocess.run([sys.executable, str(EXAMPLES / name), *args], capture_output=True, text=True,
                          timeout=300, cwd=tmp_path, env={**os.environ, "MPLBACKEND": "Agg"})
    assert proc.returncode == 0, proc.stderr[-3000:]
    CHECKS[name](proc.stdout, tmp_path)


def _rigid_body_paper(out, folder):
    # E[K] is exact for the Gaussian closure (d/dt E[K] = tr(J^-1 Q)/2): the agreement table must
    # mark it exact and in agreement (|z| <= 4) with the example's own Monte Carlo.
    assert re.search(r"^K\.mean\s+yes\s.*\bok$", out, re.M), out
    assert (folder / "kinetic_energy.png").stat().st_size > 0


def _custom_sde(out, folder):
    # Undamped: d/dt E[E] = s^2/2 exactly (L E = s^2/2), so the two printed numbers must agree.
    got, want = map(float, re.search(r"E\[E\]\(T\) = ([\d.eE+-]+), exact rate s\^2/2 gives ([\d.eE+-]+)", out).groups())
    assert got == pytest.approx(want, rel=1e-6)


def _two_body_study(out, folder):
    # E[h] against the example's own Monte Carlo: a z-score bound.
    rep = json.loads((folder / "two_body_study.json").read_text())
    row = next(r for r in rep["table"] if r["quantity"] == "E[h]")
    assert max(abs(z) for z in row["z"]) <= 4


def _closure_convergence(out, folder):
    # E[K] is exact for every closure: each one's z-score against the reference stays within 4.
    rep = json.loads((folder / "closure_convergence.json").read_text())
    for res in rep["results"]:
        for closure, err in res["errors"].items():
            assert max(abs(z) for z in err["K_mean"]["z"]) <= 4, closure


def _robust_design(out, folder):
    # The IPOPT optimum against the example's own sweep of the same feasible set (propagate's
    # moments at every grid point): no grid point is better, and the best one is within a step.
    diff, gap, step = map(float, re.search(
        r"sweep best - optimum = ([\d.eE+-]+) J\^2 \(>= 0\), max \|J_best - J_opt\| = ([\d.]+) kg m\^2 "
        r"\(grid step ([\d.]+)\)", out).groups())
    assert diff >= -1e-10 and gap <= step, out
    # the gradient against central differences of propagate (h = 1e-3: truncation ~4e-6 on the
    # smallest entry, 1e-3 of the others)
    rel = re.search(r"relative difference\s+\[([^\]]+)\]", out).group(1).split()
    assert max(map(float, rel)) < 1e-5, out
    # the chance constraint holds at the optimum and is active (Cantelli's bound at alpha = 0.05)
    bound = float(re.search(r"largest Cantelli bound ([\d.]+)", out).group(1))
    assert bound == pytest.approx(0.05, abs=1e-4), out
    assert out.count("Solve_Succeeded") == 2, out


CHECKS = {
    "rigid_body_paper.py": _rigid_body_paper,
    "custom_sde.py": _custom_sde,
    "two_body_study.py": _two_body_study,
    "closure_convergence.py": _closure_convergence,
    "robust_design.py": _robust_design,
}
