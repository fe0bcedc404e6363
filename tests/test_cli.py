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
    # issue 12: the studies show casmom's best answer beside the paper's
    for f in ["rigid-body/variances.png", "rigid-body/moments_recommended.json", "two-body/two_body_best.png"]:
        assert (out / f).stat().st_size > 0, f
    acc = s["rigid_body"]["accuracy"]
    assert [a["closure"] for a in acc] == ["gaussian", "cumulant:6"]
    # the estimates need no Monte Carlo: |cumulant:4 - gaussian| 14.2 %, |cumulant:7 - cumulant:6| 0.9 %
    # (docs/rigid_body.md), so the recommended closure must estimate itself an order smaller
    assert acc[1]["estimated_worst_relative_variance"] < 0.1 * acc[0]["estimated_worst_relative_variance"]
    best = s["two_body"]["best"]
    se = max(best["mc_var_rel_se"][-1])  # relative s.e. of a variance at t = 10, ~5 % at 2000 paths
    worst = {name: a["worst_var_rel_err"][-1] for name, a in best["answers"].items()}
    # at t = 10 the Cartesian Gaussian is 63 % off (docs/two_body.md §5.1), the elements 1.8 %:
    # at 2000 paths the first is beyond 4 s.e., the second within it
    assert worst["gaussian (Cartesian, the paper's)"] > 4 * se
    assert worst["gaussian:sr3 in equinoctial-mean"] <= 4 * se


def test_mc_uses_the_models_validated_step(tmp_path):
    # two-body: the step of docs/two_body.md's step study (0.05/32), not the coarse default rule
    out = tmp_path / "tb.json"
    assert main(["mc", "two-body", "--samples", "200", "--t-final", "0.1", "--out", str(out), "--quiet"]) == 0
    assert json.loads(out.read_text())["meta"]["dt"] == pytest.approx(0.05 / 32)


# -- issue 13: hostile input, checked before any work --------------------------------------------
import argparse  # noqa: E402
import os  # noqa: E402
import sys  # noqa: E402

import casmom.cli.common as cli_common  # noqa: E402
import casmom.cli.run as cli_run  # noqa: E402
import casmom.cli.study as cli_study  # noqa: E402
import casmom.cli.sweep as cli_sweep  # noqa: E402


@pytest.fixture
def no_work(monkeypatch):
    """Every entry point that computes raises: an error must come before any of them."""

    def work(*_a, **_k):
        raise AssertionError("work was started before the input was checked")

    for mod, names in ((cli_run, ("propagate", "monte_carlo", "validate")), (cli_sweep, ("sweep",)),
                       (cli_study, ("rigid_body_study", "two_body_study", "paper")), (cli_common, ("make_system",))):
        for name in names:
            monkeypatch.setattr(mod, name, work)


_NUMBER_CASES = [
    # (argv, fragment of the one-line message); 0, inf, nan, negatives in every subcommand
    (["run", "rigid-body", "--t-final", "0"], "argument --t-final: expected a number > 0, got '0'"),
    (["run", "rigid-body", "--dt-out", "0"], "argument --dt-out: expected a number > 0"),
    (["run", "rigid-body", "--t-final", "inf"], "expected a finite number, got 'inf'"),
    (["run", "rigid-body", "--t-final", "nan"], "expected a finite number, got 'nan'"),
    (["run", "rigid-body", "--dt-out", "-0.1"], "expected a number > 0, got '-0.1'"),
    (["run", "rigid-body", "--t-final", "1e9"], "use a larger --dt-out or a smaller --t-final"),
    (["run", "rigid-body", "--closure", "cumulant:100"], "tracks 176,850 moments of 3 states"),
    (["run", "rigid-body", "--mean0", "1,,0"], "--mean0 '1,,0': entry 2 is empty"),
    (["run", "rigid-body", "--cov0", "inf"], "--cov0 'inf': entry 1 is inf"),
    (["run", "ornstein-uhlenbeck", "--set", "A=nan,0,0,-1"], "--set A 'nan,0,0,-1': entry 1 is nan"),
    (["mc", "rigid-body", "--t-final", "0"], "argument --t-final: expected a number > 0"),
    (["mc", "rigid-body", "--samples", "1e12"], "argument --samples: expected a whole number <= 1e+09"),
    (["mc", "rigid-body", "--samples", "1000000000000"], "expected a whole number <= 1e+09"),
    (["mc", "rigid-body", "--samples", "2.5"], "argument --samples: expected a whole number, got '2.5'"),
    (["mc", "rigid-body", "--samples", "1"], "expected a whole number >= 2"),
    (["mc", "rigid-body", "--seed", "-1"], "argument --seed: expected a whole number >= 0"),
    (["mc", "rigid-body", "--dt", "nan"], "argument --dt: expected a finite number"),
    (["mc", "rigid-body", "--dt", "1e-9", "--t-final", "1"], "is 1,000,000,000 steps per path, more than the 1e+07"),
    (["mc", "rigid-body", "--dt", "1e-5", "--samples", "1e9"], "path-steps, more than the 1e+12"),
    (["mc", "rigid-body", "--t-final", "1e9"], "use a larger --dt-out or a smaller --t-final"),
    (["validate", "rigid-body", "--dt-out", "0"], "argument --dt-out: expected a number > 0"),
    (["validate", "rigid-body", "--samples", "1e12"], "expected a whole number <= 1e+09"),
    (["validate", "rigid-body", "--closure", "cumulant:100"], "use cumulant:K with K <= 16"),
    (["validate", "rigid-body", "--level", "nan"], "argument --level: expected a finite number"),
    (["sweep", "rigid-body", "--grid", "J[1]=10:14:3", "--t-final", "0", "--out", "s.npz"], "expected a number > 0"),
    (["sweep", "rigid-body", "--grid", "J[1]=10:14:3", "--dt-out", "nan", "--out", "s.npz"], "finite number"),
    (["sweep", "rigid-body", "--grid", "J[1]=10:14:3", "--threads", "0", "--out", "s.npz"], "argument --threads"),
    (["sweep", "rigid-body", "--grid", "J[1]=10:14:3", "--t-final", "1e9", "--dt-out", "0.1", "--out", "s.npz"],
     "use a larger --dt-out"),
    (["sweep", "rigid-body", "--grid", "J[1]=10:14:1e12", "--out", "s.npz"], "num an integer"),
    (["sweep", "rigid-body", "--grid", "J[1]=10:14:1000000000000", "--out", "s.npz"], "values per axis"),
    (["sweep", "rigid-body", "--grid", "J[1]=10:14:3", "--closure", "cumulant:100", "--out", "s.npz"],
     "tracks 176,850 moments"),
    (["sweep", "rigid-body", "--grid", "J=10:14:3", "--out", "s.npz"],
     "name a component, e.g. --grid J[1]=start:stop:num"),
    (["sweep", "rigid-body", "--zip", "Q=1,2,3", "--out", "s.npz"], "name a component, e.g. --zip Q[1]=v1,v2,..."),
    (["sweep", "rigid-body", "--grid", "J[1]=10:14:3", "--backend", "dask", "--threads", "2", "--out", "s.npz"],
     "drop --threads"),
    (["study", "rigid-body", "--samples", "1e12"], "argument --samples: expected a whole number <= 1e+09"),
    (["study", "rigid-body", "--samples", "0"], "expected a whole number >= 2"),
    (["study", "rigid-body", "--t-final", "0"], "argument --t-final: expected a number > 0"),
    (["study", "rigid-body", "--t-final", "1.05"], "is not a whole number of --dt-out 0.1 steps"),
    (["study", "rigid-body", "--t-final", "1e9"], "use a larger --dt-out"),
    (["study", "rigid-body", "--closure", "cumulant:100"], "tracks 176,850 moments"),
    (["study", "rigid-body", "--no-halving"], "--no-halving applies to the two-body study only"),
    (["study", "two-body", "--closure", "linearized"], "--closure applies to the rigid-body study only"),
    (["paper", "--rigid-body-samples", "0"], "argument --rigid-body-samples: expected a whole number >= 2"),
    (["paper", "--two-body-samples", "1e12"], "expected a whole number <= 1e+09"),
    (["paper", "--two-body-samples", "1e9"], "path-steps, more than the 1e+12"),
    (["export", "rigid-body", "--out", "e", "--steps-per-output", "0"], "argument --steps-per-output"),
]


@pytest.mark.parametrize("argv, msg", _NUMBER_CASES, ids=[" ".join(a) for a, _ in _NUMBER_CASES])
def test_bad_numbers_are_one_line_errors_before_any_work(argv, msg, tmp_path, monkeypatch, capsys, no_work):
    monkeypatch.chdir(tmp_path)  # relative --out names land here, and nothing may be written
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert msg in err and err.count("\n") == 1, err
    assert "Traceback" not in err and list(tmp_path.iterdir()) == []


def test_count_and_float_types():
    # the parse functions every subcommand shares
    c = cli_common.count(2, 10**9)
    assert c("10000") == 10_000 and c("1e4") == 10_000
    for bad in ("1", "2.5", "nan", "inf", "1e10", "x", ""):
        with pytest.raises(argparse.ArgumentTypeError):
            c(bad)
    assert cli_common.positive_float("0.05") == 0.05
    for bad in ("0", "-1", "nan", "inf", "-inf", "x"):
        with pytest.raises(argparse.ArgumentTypeError):
            cli_common.positive_float(bad)
    assert cli_common.finite_float("-3") == -3.0


def _writes(mod, monkeypatch, calls):
    def fake(*a, **k):
        calls.append(a)
        raise AssertionError("computation started before the output path was checked")

    monkeypatch.setattr(mod, "propagate", fake)


@pytest.mark.parametrize(
    "make_argv, msg",
    [
        (lambda d: ["run", "rigid-body", "--out", str(d / "missing" / "x.json")], "does not exist; create it first"),
        (lambda d: ["run", "rigid-body", "--out", str(d / "adir.json")], "is a directory; give a file name"),
        (lambda d: ["run", "rigid-body", "--plot", str(d)], "--plot"),
        (lambda d: ["run", "rigid-body", "--plot", str(d / "missing" / "x.png")], "does not exist"),
        (lambda d: ["mc", "rigid-body", "--out", str(d / "missing" / "x.npz")], "does not exist"),
        (lambda d: ["sweep", "rigid-body", "--grid", "J[1]=10:14:3", "--out", str(d / "missing" / "s.npz")],
         "does not exist"),
        (lambda d: ["sweep", "rigid-body", "--grid", "J[1]=10:14:3", "--out", str(d / "adir.json")], "--out"),
        (lambda d: ["study", "rigid-body", "--out", str(d / "afile.txt")], "exists and is not a folder"),
        (lambda d: ["paper", "--out", str(d / "afile.txt" / "sub")], "cannot be created"),
    ],
)
def test_output_paths_fail_before_the_computation(make_argv, msg, tmp_path, capsys, no_work):
    (tmp_path / "adir.json").mkdir()
    (tmp_path / "afile.txt").write_text("x")
    assert main(make_argv(tmp_path)) == 2
    err = capsys.readouterr().err
    assert msg in err and err.count("\n") == 1, err


@pytest.mark.skipif(not os.path.isdir("/proc/self"), reason="needs a file system that refuses new files (/proc)")
def test_unwritable_place_fails_before_the_computation(capsys, no_work):
    # /proc refuses new files and folders even to root, for whom os.access says yes: the checks probe
    assert main(["run", "rigid-body", "--out", "/proc/casmom.json"]) == 2
    assert "cannot create a file in '/proc'" in capsys.readouterr().err
    assert main(["study", "rigid-body", "--out", "/proc/casmom-study"]) == 2
    assert "--out /proc/casmom-study: the folder cannot be created in '/proc'" in capsys.readouterr().err


class _Killed(BaseException):
    """Stands for a kill: not an Exception, so nothing on the way may swallow it."""


def _torn_text(self, data, *args, **kwargs):
    with open(self, "w") as fh:
        fh.write(data[: len(data) // 2])
    raise _Killed


def _torn_savez(file, *args, **kwargs):
    file.write(b"PK\x03\x04 torn")
    raise _Killed


def _torn_savefig(self, fname, *args, **kwargs):
    with open(fname, "wb") as fh:
        fh.write(b"\x89PNG torn")
    raise _Killed


@pytest.mark.parametrize("suffix", [".json", ".npz", ".png"])
def test_a_write_killed_midway_leaves_the_old_file(suffix, tmp_path, monkeypatch):
    # The writer dies after writing part of the new bytes: the file on disk must stay the old one,
    # and no temporary file may be left beside it.
    import matplotlib.figure

    out = tmp_path / f"r{suffix}"
    opt = "--plot" if suffix == ".png" else "--out"
    assert main(["run", "ornstein-uhlenbeck", "--t-final", "0.1", opt, str(out)]) == 0
    old = out.read_bytes()
    target, name, torn = {".json": (type(out), "write_text", _torn_text), ".npz": (np, "savez", _torn_savez),
                          ".png": (matplotlib.figure.Figure, "savefig", _torn_savefig)}[suffix]
    monkeypatch.setattr(target, name, torn)
    with pytest.raises(_Killed):
        main(["run", "ornstein-uhlenbeck", "--t-final", "0.2", opt, str(out)])
    assert out.read_bytes() == old
    assert [p.name for p in tmp_path.iterdir()] == [out.name]


def test_a_sigkill_during_a_write_leaves_an_old_or_a_complete_file(tmp_path):
    # A real kill: a child process rewrites a 40 MB result in a loop and is SIGKILLed mid-write;
    # the file must load and be one of the two complete versions (all zeros or all ones).
    import signal
    import subprocess
    import time

    out = tmp_path / "big.npz"
    code = (
        "import numpy as np, sys\n"
        "from casmom.solution import Solution\n"
        "n = 5_000_000\n"
        "for k in range(1000):\n"
        "    s = Solution(np.zeros(2), np.full((n, 1), float(k % 2)), np.zeros((2, 1, 1)), {}, ('x',))\n"
        "    s.to_npz(sys.argv[1])\n"
        "    print(k, flush=True)\n"
    )
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([os.getcwd(), *sys.path]))
    p = subprocess.Popen([sys.executable, "-c", code, str(out)], stdout=subprocess.PIPE, text=True, env=env)
    assert p.stdout.readline().strip() == "0"  # one complete write done
    deadline = time.monotonic() + 30
    while not any(q.name.startswith(".big.npz.") for q in tmp_path.iterdir()):  # a later write has begun
        assert time.monotonic() < deadline and p.poll() is None
        time.sleep(0.001)
    p.send_signal(signal.SIGKILL)
    p.wait()
    z = np.load(out)
    m = z["mean"]
    assert m.shape == (5_000_000, 1) and (np.all(m == 0) or np.all(m == 1))
    leftovers = [q.name for q in tmp_path.iterdir() if q.name != out.name]
    assert all(q.startswith(".big.npz.") for q in leftovers)  # a kill can leave only a hidden temporary


# -- messages ------------------------------------------------------------------------------------
def test_from_json_on_a_missing_file_says_it_is_missing(tmp_path):
    with pytest.raises(FileNotFoundError, match=r"Solution.from_json: '.*nope.json' does not exist"):
        casmom.Solution.from_json(tmp_path / "nope.json")
    with pytest.raises(FileNotFoundError, match="is a directory"):
        casmom.Solution.from_json(str(tmp_path))


def test_multi_line_messages_print_on_one_line(monkeypatch, capsys):
    # whatever a library message holds (a matrix of non-finite values), the CLI prints one line
    def fails(*_a, **_k):
        raise ValueError("parameter 'A' has NaN or inf:\n[[nan 0.]\n [0. -1.]]")

    monkeypatch.setattr(cli_run, "propagate", fails)
    assert main(["run", "ornstein-uhlenbeck", "--t-final", "0.1"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "[[nan 0.] [0. -1.]]" in err


def test_help_lists_every_accepted_rule_and_only_those(capsys):
    from casmom.closures import closure_names, resolve_closure
    from casmom.closures.sigma_points import _ALIASES, _RULES

    assert main(["run", "--help"]) == 0
    text = " ".join(capsys.readouterr().out.split())
    for name in closure_names():
        assert name in text
    rules = cli_common.rule_names()
    assert set(_RULES) - {"gh"} <= set(rules) and "gh<p>" in rules and set(_ALIASES) <= set(rules)
    for r in rules:  # every rule listed is accepted (gh<p> as gh5, the one the trial named)
        assert r in text
        resolve_closure("gaussian:" + r.replace("<p>", "5"))
    with pytest.raises(ValueError):  # and a rule not listed is not
        resolve_closure("gaussian:gauss")


def test_a_closure_registered_later_is_accepted_and_listed(monkeypatch, capsys):
    # `--closure mixture` (issue 13.5): the option resolves names through resolve_closure, so a name
    # registered after import works without touching the CLI; here a stand-in registered as 'mixture'.
    from casmom.closures import _BY_NAME, LinearizedClosure

    monkeypatch.setitem(_BY_NAME, "mixture", lambda arg: LinearizedClosure())
    assert main(["run", "--help"]) == 0
    assert "mixture" in capsys.readouterr().out
    assert main(["run", "ornstein-uhlenbeck", "--closure", "mixture", "--t-final", "0.1"]) == 0
    monkeypatch.delitem(_BY_NAME, "mixture")
    assert main(["run", "ornstein-uhlenbeck", "--closure", "mixture", "--t-final", "0.1"]) == 2
    assert "unknown closure 'mixture'" in capsys.readouterr().err


def test_mc_prints_dt_as_given(capsys):
    # dt 0.05 on a 0.05 output grid: monte_carlo stores interval / steps = 0.050000000000000044
    assert main(["mc", "ornstein-uhlenbeck", "--samples", "100", "--t-final", "0.2", "--dt", "0.05", "--quiet"]) == 0
    out = capsys.readouterr().out
    assert " dt 0.05 " in out and "0.0500000" not in out
    assert cli_common.format_dt(0.03, 0.025) == "0.025 (asked 0.03; a whole number of steps per output)"
    assert cli_common.format_dt(0.05, [0.05, 0.049999999999999996]) == "0.05"
    # dt 0.05 on a 0.15 grid: 0.15 / 3 = 0.049999999999999996 in floating point
    assert main(["mc", "ornstein-uhlenbeck", "--samples", "50", "--t-final", "0.3", "--dt-out", "0.15", "--dt", "0.05",
                 "--quiet"]) == 0
    out = capsys.readouterr().out
    assert " dt 0.05 " in out and "0.04999" not in out


# -- plots ---------------------------------------------------------------------------------------
def test_plot_labels_units_and_non_negative_bands(tmp_path, capsys):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from casmom.models import get_case
    from casmom.plot import moment_band, nonnegative_invariants, plot_invariant, plot_states

    rb, tb = get_case("rigid-body").factory(), get_case("two-body").factory()
    # K = 1/2 sum J w^2, H2 = |J w|^2, h = |r x v|^2 are sums of squares; E = v^2/2 - mu/|r| is not
    assert nonnegative_invariants(rb) == {"K", "H2"} and nonnegative_invariants(tb) == {"h"}
    # moment-matched log-normal (closed form): its mean and variance are the quantity's, its band is > 0
    m, v = np.array([1.0, 2.0]), np.array([4.0, 0.5])
    lo, hi = moment_band(m, v, 3.0, nonnegative=True)
    s2 = np.log1p(v / m**2)
    mu = np.log(m) - s2 / 2
    np.testing.assert_allclose(np.exp(mu + s2 / 2), m, rtol=1e-12)
    np.testing.assert_allclose((np.exp(s2) - 1) * np.exp(2 * mu + s2), v, rtol=1e-12)
    np.testing.assert_allclose([lo, hi], [np.exp(mu - 3 * np.sqrt(s2)), np.exp(mu + 3 * np.sqrt(s2))], rtol=1e-12)
    assert np.all(lo > 0) and np.all(moment_band(m, v, 3.0)[0] < 0)  # the Gaussian band would cross 0

    # a wide initial spread: E[K] - 3 sd(K) < 0, so the Gaussian band would go below zero
    t = np.linspace(0.0, 1.0, 11)
    sol = casmom.propagate(rb, t, mean0=[0.0, 0.0, 0.0], cov0=0.1)
    fig, axes = plt.subplots(5, 1)
    plot_states(sol, axes=axes[:3])
    arts = plot_invariant(sol, "K", ax=axes[3], nonnegative=True)
    band = arts[1]
    assert band.get_paths()[0].vertices[:, 1].min() >= 0 and "log-normal" in band.get_label()
    gauss = plot_invariant(sol, "K", ax=axes[4])[1]
    assert gauss.get_paths()[0].vertices[:, 1].min() < 0 and "crosses 0" in gauss.get_label()
    assert axes[3].get_ylabel() == "E[K] [J]" and axes[0].get_ylabel() == "w1 [rad/s]"
    assert axes[2].get_xlabel() == "t [s]"
    plt.close(fig)

    # the CLI figure: states with units, bands of K and H2 that stay >= 0
    png = tmp_path / "rb.png"
    assert main(["run", "rigid-body", "--mean0", "0,0,0", "--cov0", "0.1", "--t-final", "1", "--plot", str(png)]) == 0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_two_body_state_units_are_split_by_block():
    from casmom.plot import state_units

    sol = casmom.Solution(np.zeros(2), np.zeros((2, 6)), np.zeros((2, 6, 6)), {},
                          ("rx", "ry", "rz", "vx", "vy", "vz"), meta={"units": {"state": "DU, DU/TU"}})
    assert state_units(sol) == ["DU"] * 3 + ["DU/TU"] * 3
    odd = casmom.Solution(np.zeros(2), np.zeros((2, 3)), np.zeros((2, 3, 3)), {}, ("a", "b", "c"),
                          meta={"units": {"state": "m, m/s"}})
    assert state_units(odd) == ["", "", ""]  # 2 units over 3 states: not guessed


@pytest.mark.parametrize("suffix", [".json", ".npz"])
def test_a_monte_carlo_write_killed_midway_leaves_the_old_file(suffix, tmp_path, monkeypatch):
    # MonteCarloResult.to_json / to_npz go through the same atomic writer as Solution's
    out = tmp_path / f"mc{suffix}"
    argv = ["mc", "ornstein-uhlenbeck", "--samples", "50", "--t-final", "0.1", "--quiet", "--out", str(out)]
    assert main(argv) == 0
    old = out.read_bytes()
    target, name, torn = {".json": (type(out), "write_text", _torn_text), ".npz": (np, "savez", _torn_savez)}[suffix]
    monkeypatch.setattr(target, name, torn)
    with pytest.raises(_Killed):
        main(argv[:-2] + ["--seed", "1", "--out", str(out)])
    assert out.read_bytes() == old and [p.name for p in tmp_path.iterdir()] == [out.name]


# -- issue 12: the estimated closure error on every run ---------------------------------------
def test_run_prints_the_estimated_error_and_warns_above_threshold(capsys):
    # rigid body, t <= 100, gaussian: |cumulant:4 - gaussian| reaches 14.2 % in Var w2 (the
    # estimate propagate computes; docs/error_estimate.md), above the 5 % default threshold.
    assert main(["run", "rigid-body"]) == 0
    cap = capsys.readouterr()
    line = [s for s in cap.out.splitlines() if s.startswith("estimated closure error:")]
    assert len(line) == 1 and "against cumulant:4" in line[0]
    worst = float(line[0].split("error ")[-1].split(" %")[0])
    assert 5.0 < worst < 50.0
    assert "ClosureErrorWarning" in cap.err and "error_threshold = 0.05" in cap.err


def test_run_says_exact_when_no_closure_error(capsys):
    # Ornstein-Uhlenbeck is linear: every moment equation is exact, nothing to estimate.
    assert main(["run", "ornstein-uhlenbeck", "--t-final", "1"]) == 0
    cap = capsys.readouterr()
    assert "estimated closure error: 0 (every moment is propagated exactly)" in cap.out
    assert "ClosureErrorWarning" not in cap.err


def test_warnings_are_exported():
    import casmom
    from casmom.propagate import ClosureErrorWarning, NotRealizableWarning

    assert casmom.ClosureErrorWarning is ClosureErrorWarning and casmom.NotRealizableWarning is NotRealizableWarning


def test_two_body_mixture_runs_in_the_models_coordinates(tmp_path, capsys):
    # `casmom run two-body --closure mixture` propagates the mixture in the equinoctial-mean
    # elements the model declares (Case.coordinates) and maps it back: a Cartesian solution with
    # components. Its tests on the elements' heavy right-hand side take ~2.4 s each in the virtual
    # machine (docs/mixture.md, Limits), so this checks the routing over a short arc only, against
    # the Gaussian closure in the same elements (one component there: the mixture is that Gaussian).
    from casmom.models import MODELS
    from casmom.transform import propagate as propagate_in, transform

    out = tmp_path / "mix.json"
    assert main(["run", "two-body", "--closure", "mixture:max_components=2", "--t-final", "0.02", "--dt-out", "0.01",
                 "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "coordinates 'equinoctial-mean'" in text and "component rule sr3" in text
    d = json.loads(out.read_text())
    assert d["meta"]["coordinates"]["name"] == "equinoctial-mean" and d["components"]["weight"]
    case = MODELS["two-body"]
    one = propagate_in(transform(case.factory(), case.coordinates()), np.array(d["t"]), mean0=case.mean0,
                       cov0=case.cov0, closure="gaussian:sr3", error_estimate=False)
    if len(d["components"]["weight"]) == 1:
        # the same Gaussian up to the two solves' tolerances (the CLI's solver, its grid restarts)
        np.testing.assert_allclose(np.array(d["cov"]), one.cov, rtol=1e-3, atol=1e-3 * np.abs(one.cov).max())
