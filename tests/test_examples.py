"""Every example runs (reduced sizes), so the examples cannot rot."""

import os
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
}


def test_every_example_is_listed():
    assert sorted(p.name for p in EXAMPLES.glob("*.py")) == sorted(REDUCED)


@pytest.mark.parametrize("name", sorted(REDUCED))
def test_example_runs(name, tmp_path):
    args = [a.replace("{out}", str(tmp_path)) for a in REDUCED[name]]
    proc = subprocess.run([sys.executable, str(EXAMPLES / name), *args], capture_output=True, text=True,
                          timeout=300, cwd=tmp_path, env={**os.environ, "MPLBACKEND": "Agg"})
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert proc.stdout.strip()
