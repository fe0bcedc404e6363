"""The command line: `casmom run` end to end, and one-line errors with exit status 2."""

import json

import numpy as np
import pytest

import casmom
from casmom.cli import main
from casmom.models.rigid_body import PAPER_CASE


def test_run_rigid_body_defaults_are_the_paper_case(tmp_path, capsys):
    out = tmp_path / "rb.json"
    assert main(["run", "rigid-body", "--t-final", "10", "--out", str(out), "--plot", str(tmp_path / "rb.png")]) == 0
    d = json.loads(out.read_text())
    # The paper's case ("Numerical Verification": J = diag(10,12,14) kg m^2, Q = diag(0.005,0.002,0.003))
    assert d["meta"]["params"] == {"J": [10.0, 12.0, 14.0], "Q": [0.005, 0.002, 0.003]}
    assert len(d["t"]) == 101 and d["t"][1] == pytest.approx(0.1)
    # E[K](t) = E[K](0) + t/2 tr(J^-1 Q), E[K](0) = 1/2 sum J_i (mu_i^2 + S_ii) (closed form)
    J, Q = PAPER_CASE["J"], PAPER_CASE["Q"]
    ek0 = 0.5 * np.sum(J * (PAPER_CASE["mean0"] ** 2 + np.diag(PAPER_CASE["cov0"])))
    assert d["invariants"]["K"]["mean"][-1] == pytest.approx(ek0 + 5.0 * np.sum(Q / J), rel=1e-10)
    assert (tmp_path / "rb.png").stat().st_size > 0
    # The JSON is the library's own layout: it loads back into a Solution.
    assert casmom.Solution.from_json(out).mean.shape == (101, 3)


def test_run_options_set_mean0_cov0(tmp_path):
    out = tmp_path / "o.npz"
    argv = ["run", "ornstein-uhlenbeck", "--closure", "linearized", "--set", "A=-2,0,0,-2", "--mean0", "1,2",
            "--cov0", "0.5", "--t-final", "1", "--dt-out", "0.5", "--out", str(out)]
    assert main(argv) == 0
    z = np.load(out)
    # dx = -2 x dt + dB: mean = m0 e^{-2t}, var = 0.5 e^{-4t} + (1 - e^{-4t})/4 (closed form)
    np.testing.assert_allclose(z["mean"][-1], np.array([1, 2]) * np.exp(-2), rtol=1e-9)
    np.testing.assert_allclose(z["cov"][-1, 0, 0], 0.5 * np.exp(-4) + (1 - np.exp(-4)) / 4, rtol=1e-9)


@pytest.mark.parametrize(
    "argv, msg",
    [
        (["run", "rigid-bod"], "unknown model 'rigid-bod'; available:"),
        (["run", "rigid-body", "--set", "J=1,2"], "--set J: expected 3 values (shape (3,)), got 2"),
        (["run", "rigid-body", "--set", "K=1"], "--set K: unknown parameter"),
        (["run", "rigid-body", "--set", "J=1,-2,3"], "'J' must be > 0"),
        (["run", "rigid-body", "--cov0", "1,2"], "--cov0: expected 1 (times I), 3 (diagonal) or 9"),
        (["run", "rigid-body", "--closure", "gausian"], "unknown closure 'gausian'"),
        (["run", "rigid-body", "--t-final", "1", "--dt-out", "0.3"], "not a whole number of --dt-out"),
        (["run", "rigid-body", "--out", "x.csv"], "use a .json or .npz"),
    ],
)
def test_errors_are_one_line_with_exit_2(argv, msg, capsys):
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert msg in err and err.count("\n") == 1


def test_models_lists_rigid_body(capsys):
    assert main(["models"]) == 0
    assert "rigid-body" in capsys.readouterr().out


def test_export_writes_sources_and_refuses_to_overwrite(tmp_path, capsys):
    out = tmp_path / "exp"
    assert main(["export", "rigid-body", "--out", str(out)]) == 0
    assert {"rigid_body.c", "rigid_body.h", "main.c", "Makefile", "README.md"} <= {p.name for p in out.iterdir()}
    (out / "notes.txt").write_text("user file")
    assert main(["export", "rigid-body", "--out", str(out)]) == 2
    assert "already exists" in capsys.readouterr().err
    assert (out / "notes.txt").read_text() == "user file"


def test_mc_json_layout_and_exact_mean(tmp_path):
    out = tmp_path / "mc.json"
    argv = ["mc", "rigid-body", "--samples", "4000", "--seed", "3", "--t-final", "5", "--out", str(out), "--quiet"]
    assert main(argv) == 0
    d = json.loads(out.read_text())
    assert {"t", "mean", "cov", "mean_se", "cov_se", "invariants", "meta"} <= set(d)
    assert {"mean", "var", "mean_se", "var_se"} <= set(d["invariants"]["K"]) and d["meta"]["samples"] == 4000
    # E[K](5) closed form (see test_run_rigid_body_defaults_are_the_paper_case), z-score bound 4
    J, Q = PAPER_CASE["J"], PAPER_CASE["Q"]
    ek = 0.5 * np.sum(J * (PAPER_CASE["mean0"] ** 2 + np.diag(PAPER_CASE["cov0"]))) + 2.5 * np.sum(Q / J)
    k = d["invariants"]["K"]
    assert abs(k["mean"][-1] - ek) <= 4 * k["mean_se"][-1]


def test_validate_prints_table_and_verdict(capsys):
    assert main(["validate", "ornstein-uhlenbeck", "--samples", "3000", "--t-final", "1", "--quiet"]) == 0  # linear: exact, so it must agree (seed 0)
    text = capsys.readouterr().out
    assert "verdict:" in text and "cov[x1,x2]" in text


def test_paper_runs_end_to_end(tmp_path, capsys):
    out = tmp_path / "paper"
    argv = ["paper", "--out", str(out), "--rigid-body-samples", "2000", "--two-body-samples", "2000"]
    assert main(argv) == 0
    for f in ["summary.md", "summary.json", "rigid-body/kinetic_energy.png", "rigid-body/angular_velocity.png",
              "rigid-body/agreement.md", "two-body/two_body_study.png", "two-body/two_body_study.json",
              "report.html", "rigid-body/report.html", "two-body/report.html"]:
        assert (out / f).stat().st_size > 0, f
    s = json.loads((out / "summary.json").read_text())
    assert {"rigid_body", "two_body"} == set(s)
    # E[K] is exact: the moment ODE must sit within 4 Monte Carlo standard errors of the samples.
    ek = s["rigid_body"]["E[K]"]
    assert abs(ek["moment"] - ek["mc"]) <= 4 * ek["se"]
    eh = s["two_body"]["E[h]"]
    assert eh["lower_bound"] <= eh["closure"] <= eh["upper_bound"]
    assert {"ratio", "z_vs_8", "z_vs_24"} <= set(s["two_body"]["isotropic_rate_over_p_E[h|r|^2]"])


def test_mc_uses_the_models_validated_step(tmp_path):
    # two-body: the step of docs/two_body.md's step study (0.05/32), not the coarse default rule
    out = tmp_path / "tb.json"
    assert main(["mc", "two-body", "--samples", "200", "--t-final", "0.1", "--out", str(out), "--quiet"]) == 0
    assert json.loads(out.read_text())["meta"]["dt"] == pytest.approx(0.05 / 32)
