"""Hostile inputs of the newer surface (issue 24), one test per class: the bad input refused
(or answered right), its valid twin beside it as the control.

Provenance of the expected numbers:
- Ornstein-Uhlenbeck moments: tests/exact.py (expm and the continuous Lyapunov equation);
- the rotation dx = (-x2, x1) dt + s dB: U = x1^2 + x2^2 has L U = tr(D) = 2 s^2, so
  E[U](t) = E[U](0) + 2 s^2 t exactly (Ito's formula; the rotation terms cancel);
- E[X^2] = Var X + (E X)^2 (definition), with the OU values above.
No number comes from a previous run of the code under test.
"""

from __future__ import annotations

import json
import math

import casadi as ca
import numpy as np
import pytest
from exact import linear_moments

import casmom
from casmom import SDE, Param, Solution
from casmom.checks import BuildBudgetError
from casmom.cli import main
from casmom.closures.mixture import mixture_from_spec
from casmom.codegen import export_c
from casmom.models import ornstein_uhlenbeck, rigid_body
from casmom.moments import CumulantSystem, make_system
from casmom.moments.cost import cumulant_build_cost
from casmom.montecarlo import InvariantStats, MonteCarloResult
from casmom.reactions import Reaction, ReactionNetwork
from casmom.transform import Coordinates, propagate, transform
from casmom.validate import MIN_VALIDATION_SAMPLES, validate

T = np.linspace(0.0, 1.0, 5)


def _ou_exact(n, mean0, cov0, t=T):
    """Exact OU moments for the default A = -I, B = Q = I."""
    eye = np.eye(n)
    return linear_moments(-eye, eye, eye, np.asarray(mean0, float), np.asarray(cov0, float) * eye, t)


# -- transform: the round trip at the cubature points, jumps, messages in the user's mean0 ------
def _scaled(name, inverse_factor):
    x, y = ca.SX.sym("x", 2), ca.SX.sym("y", 2)
    return Coordinates(name, x, 2 * x, y, inverse_factor * y, ("y1", "y2"))


@pytest.mark.parametrize("cov0", [0.1, 0.0])
def test_an_inverse_right_only_at_the_mean_is_refused_and_the_true_inverse_is_exact(cov0):
    sde = ornstein_uhlenbeck(2)
    # phi = 2x, "phi^-1" = y: right at mean0 = 0 (the only point the old check looked at), wrong elsewhere
    with pytest.raises(ValueError, match="not inverses at 16 of the gh4|is not the identity at x = \\[0.0, 0.0\\]"):
        propagate(transform(sde, _scaled("bad", 1.0)), T, mean0=[0.0, 0.0], cov0=cov0)
    # the twin phi^-1 = y / 2: a linear change of coordinates, exact
    sol = propagate(transform(sde, _scaled("good", 0.5)), T, mean0=[0.0, 0.0], cov0=cov0)
    _, cov = _ou_exact(2, [0.0, 0.0], cov0)
    np.testing.assert_allclose(sol.cov, cov, rtol=1e-8, atol=1e-12)


def test_a_singular_map_with_a_pseudo_inverse_is_refused():
    x, y = ca.SX.sym("x", 2), ca.SX.sym("y", 2)
    s = x[0] + x[1]
    singular = Coordinates("sum", x, ca.vertcat(s, s), y, ca.vertcat(y[0] + y[1], y[0] + y[1]) / 4, ("a", "b"))
    for cov0 in (0.1, 0.0):  # the pseudo-inverse is right at x = 0, and only on the line x1 = x2
        with pytest.raises(ValueError, match="not inverses|is not the identity"):
            transform(ornstein_uhlenbeck(2), singular).initial([0.0, 0.0], cov0)


def test_a_jump_process_is_refused_and_its_langevin_approximation_transforms():
    k, g = ca.SX.sym("k"), ca.SX.sym("g")
    net = ReactionNetwork(["X"], [Reaction({}, {"X": 1}, "k"), Reaction({"X": 1}, {}, "g")],
                          params=(Param("k", k, 6.0), Param("g", g, 1.0)))
    x, y = ca.SX.sym("x"), ca.SX.sym("y")
    log = Coordinates("log", x, ca.log(x), y, ca.exp(y), ("log_x",))
    with pytest.raises(ValueError, match="jump process .* would silently drop the jumps.*network.cle"):
        transform(net.cme(), log)
    assert transform(net.cle(), log).sde.n == 1


def test_a_singular_sde_in_y_is_reported_with_the_users_mean0():
    x, y = ca.SX.sym("x"), ca.SX.sym("y")
    sqrt = transform(ornstein_uhlenbeck(1), Coordinates("sqrt", x, ca.sqrt(x), y, y**2, ("r",)))
    # dy = (-y/2 - 1/(8 y^3)) dt + dB/(2y): infinite at y = sqrt(1e-300) = 1e-150; the message must
    # quote mean0 = 1e-300 (what the user passed), not the mean of y
    with pytest.raises(ValueError, match=r"SDE of y is singular .* mean0 = \[1e-300\]"):
        propagate(sqrt, T, mean0=[1e-300], cov0=0.0)
    # the twin far from 0: E[x] = 4 e^{-t} for the OU process; the Gaussian closure in sqrt(x) is an
    # approximation, so only the right order is asserted (within 1 %: the spread stays small against 2)
    sol = propagate(sqrt, T, mean0=[4.0], cov0=0.0)
    np.testing.assert_allclose(sol.mean[:, 0], 4.0 * np.exp(-T), rtol=1e-2)


# -- SDE(x, f, g, diffusion_matrix=D): compared at several points and parameter values ---------
@pytest.mark.parametrize("D", [ca.diag(ca.vertcat(0, 2)), ca.diag(ca.vertcat(1, 0))])
def test_a_singular_d_that_differs_from_g_q_gt_is_refused(D):
    x = ca.SX.sym("x", 2)
    with pytest.raises(ValueError, match="differs from g Q g\\^T at every test point"):
        SDE(x, -x, ca.vertcat(0, 1), diffusion_matrix=D)


def test_a_singular_d_equal_to_g_q_gt_gives_the_exact_variance():
    x = ca.SX.sym("x", 2)
    sde = SDE(x, -x, ca.vertcat(0, 1), diffusion_matrix=ca.diag(ca.vertcat(0, 1)))
    sol = casmom.propagate(sde, T, mean0=[1.0, 1.0], cov0=0.1)
    # dv = -v dt + dB from Var 0.1: Var v = 0.1 e^{-2t} + (1 - e^{-2t}) / 2; x1 is noise-free
    np.testing.assert_allclose(sol.cov[:, 1, 1], 0.1 * np.exp(-2 * T) + (1 - np.exp(-2 * T)) / 2, rtol=1e-9)
    np.testing.assert_allclose(sol.cov[:, 0, 0], 0.1 * np.exp(-2 * T), rtol=1e-9)


def test_parameters_without_defaults_are_drawn_for_the_d_check():
    y, s = ca.SX.sym("y"), ca.SX.sym("s")
    prm = (Param("s", s),)  # no default: the old check skipped the comparison
    with pytest.raises(ValueError, match="for the parameters s = "):
        SDE(y, -y, s, params=prm, diffusion_matrix=s)  # g Q g^T = s^2, not s (equal only at s = 1)
    assert SDE(y, -y, s, params=prm, diffusion_matrix=s**2).n == 1


# -- Solution.raw_moment --------------------------------------------------------------------
@pytest.fixture(scope="module")
def ou_solution():
    return casmom.propagate(ornstein_uhlenbeck(2), T, mean0=[1.0, -0.5], cov0=0.2)


@pytest.mark.parametrize("alpha, error", [([1.5, 0], ValueError), ({"x1": 2.7}, ValueError), (2, TypeError),
                                          ([True, 0], TypeError), ([2, 0, 0], ValueError)])
def test_raw_moment_refuses_powers_that_are_not_whole_numbers(ou_solution, alpha, error):
    with pytest.raises(error, match="raw_moment"):
        ou_solution.raw_moment(alpha)


def test_raw_moment_of_whole_powers_is_var_plus_mean_squared(ou_solution):
    mean, cov = _ou_exact(2, [1.0, -0.5], 0.2)
    expected = cov[:, 0, 0] + mean[:, 0] ** 2
    for alpha in ([2, 0], (2.0, 0), {"x1": 2}, np.array([2, 0])):
        np.testing.assert_allclose(ou_solution.raw_moment(alpha), expected, rtol=1e-9)


# -- from_json / from_npz: every field checked, the file named -----------------------------
def _rotation(invariants):
    """dx = (-x2, x1) dt + s dB: U = x1^2 + x2^2 is invariant without noise."""
    x, s = ca.SX.sym("x", 2), ca.SX.sym("s")
    u = x[0] ** 2 + x[1] ** 2
    return SDE(x, ca.vertcat(-x[1], x[0]), s * ca.SX.eye(2), params=(Param("s", s, 0.3),),
               invariants={nm: u + c for nm, c in invariants.items()}, name="rotation")


@pytest.fixture(scope="module")
def rotation_solution():
    # invariants named like the error estimate's and the mixture's fields: 'error', 'component'
    return casmom.propagate(_rotation({"error": 0.0, "component": 1.0}), T, mean0=[1.0, 0.0], cov0=0.01)


def _mutated(sol, path, change) -> str:
    d = json.loads(sol.to_json())
    change(d)
    path.write_text(json.dumps(d))
    return str(path)


@pytest.mark.parametrize("change, field", [
    (lambda d: d.update(mean=d["mean"][:2]), "field 'mean' has shape \\(2, 2\\), expected \\(nt, n\\) = \\(5, 2\\)"),
    (lambda d: d.pop("t"), "missing field 't'"),
    (lambda d: d.pop("cov"), "missing field 'cov'"),
    (lambda d: d["invariants"]["error"].pop("var"), "missing field 'invariants.error.var'"),
    (lambda d: d["error"].update(cov=d["error"]["cov"][1:]), "field 'error.cov' has shape"),
    (lambda d: d.update(status="fine"), "field 'status' is 'fine'"),
])
def test_from_json_names_the_file_and_the_field(rotation_solution, tmp_path, change, field):
    path = _mutated(rotation_solution, tmp_path / "bad.json", change)
    with pytest.raises(ValueError, match=f"Solution.from_json\\('.*bad.json'\\): {field}"):
        Solution.from_json(path)
    back = Solution.from_json(_mutated(rotation_solution, tmp_path / "good.json", lambda d: None))  # the twin
    np.testing.assert_array_equal(back.cov, rotation_solution.cov)


def test_a_truncated_json_file_is_named(rotation_solution, tmp_path):
    text = rotation_solution.to_json()
    (tmp_path / "cut.json").write_text(text[: len(text) // 2])
    with pytest.raises(ValueError, match="from_json\\('.*cut.json'\\): not valid JSON .*truncated"):
        Solution.from_json(tmp_path / "cut.json")


def test_mixture_weights_must_match_the_components(rotation_solution):
    d = json.loads(rotation_solution.to_json())
    nt, n = len(d["t"]), 2
    mean = np.tile(np.asarray(d["mean"])[None], (2, 1, 1))
    cov = np.tile(np.asarray(d["cov"])[None], (2, 1, 1, 1))
    comps = {"weight": [0.5, 0.5], "mean": mean.tolist(), "cov": cov.tolist(), "born": [0.0, 0.0],
             "parent": [-1, -1], "split_times": []}
    back = Solution.from_dict({**d, "components": comps})  # the twin: two live halves
    assert back.components.mean.shape == (2, nt, n)
    with pytest.raises(ValueError, match="field 'components.mean' has shape \\(2, 5, 2\\), expected \\(k, nt, n\\) "
                                         "= \\(3, 5, 2\\)"):
        Solution.from_dict({**d, "components": {**comps, "weight": [0.5, 0.3, 0.2]}})
    with pytest.raises(ValueError, match="sum to 0.8, not 1"):
        Solution.from_dict({**d, "components": {**comps, "weight": [0.5, 0.3]}})


def test_npz_keeps_invariants_named_like_the_error_estimate(rotation_solution, tmp_path):
    sol = rotation_solution
    assert sol.error is not None  # the estimate's arrays are written beside the invariant 'error'
    sol.to_npz(tmp_path / "s.npz")
    back = Solution.from_npz(tmp_path / "s.npz")
    # E[U] = E[U](0) + 2 s^2 t, E[U](0) = 1 + 2 * 0.01 (mean0 = (1, 0), cov0 = 0.01 I)
    exact = 1.02 + 2 * 0.3**2 * T
    np.testing.assert_allclose(back.invariants["error"].mean, exact, rtol=1e-9)
    np.testing.assert_allclose(back.invariants["component"].mean, exact + 1.0, rtol=1e-9)
    np.testing.assert_array_equal(back.error.mean, sol.error.mean)
    np.testing.assert_array_equal(back.error.invariants["error"].var, sol.error.invariants["error"].var)
    assert back.error.estimator == sol.error.estimator and back.status == sol.status


def test_monte_carlo_npz_round_trips_with_an_invariant_named_mean(tmp_path):
    rng = np.random.default_rng(0)
    nt, n = T.size, 2
    stats = InvariantStats(*(rng.normal(size=nt) for _ in range(7)))
    mc = MonteCarloResult(T, rng.normal(size=(nt, n)), rng.normal(size=(nt, n, n)), rng.normal(size=(nt, n)),
                          rng.normal(size=(nt, n, n)), {"mean": stats}, ("a", "b"), samples=3, count=3.0 * np.ones(nt),
                          paths=rng.normal(size=(nt, 3, n)))
    mc.to_npz(tmp_path / "mc.npz")
    back = MonteCarloResult.from_npz(tmp_path / "mc.npz")
    for field in ("mean", "var", "second_moment", "mean_se", "var_se", "third", "fourth"):
        np.testing.assert_array_equal(getattr(back.invariants["mean"], field), getattr(stats, field))
    np.testing.assert_array_equal(back.mean_se, mc.mean_se)
    np.testing.assert_array_equal(back.paths, mc.paths)
    assert back.samples == 3 and back.state_names == ("a", "b")


@pytest.mark.parametrize("target, message", [
    (".", "'.' is a directory"),
    ("no/such/dir/x.npz", "directory 'no/such/dir' does not exist"),
])
def test_to_npz_names_the_users_path(rotation_solution, tmp_path, monkeypatch, target, message):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(ValueError, match=message):
        rotation_solution.to_npz(target)
    rotation_solution.to_npz("x.npz")  # the twin
    assert Solution.from_npz("x.npz").t.size == T.size


def test_out_under_an_existing_file_says_the_parent_is_a_file(tmp_path, capsys):
    (tmp_path / "f").write_text("")
    argv = ["run", "ornstein-uhlenbeck", "--t-final", "0.1", "--out"]
    assert main(argv + [str(tmp_path / "f" / "x.json")]) == 2
    assert "is a file, not a directory" in capsys.readouterr().err
    assert main(argv + [str(tmp_path / "x.json")]) == 0


# -- export of a mixture ------------------------------------------------------------------------
def test_export_refuses_a_mixture_and_names_the_component_closure(tmp_path, capsys):
    assert main(["export", "ornstein-uhlenbeck", "--closure", "mixture:rule=sr3", "--out", str(tmp_path / "m")]) == 2
    assert "--closure gaussian:sr3" in capsys.readouterr().err and not (tmp_path / "m").exists()
    with pytest.raises(ValueError, match="closure='gaussian:fifth'"):
        export_c(make_system(ornstein_uhlenbeck(2), "mixture"), tmp_path / "api")
    res = export_c(make_system(ornstein_uhlenbeck(2), "gaussian"), tmp_path / "g")  # the twin
    assert res.readme.read_text().count("mixture") == 0


# -- too few Monte Carlo paths for a validation ---------------------------------------------
def _flat_pair(samples):
    one = np.ones(T.size)
    sol = Solution(T, one[:, None], one[:, None, None], {}, ("x",))
    mc = MonteCarloResult(T, one[:, None], one[:, None, None], 0.1 * one[:, None], 0.1 * one[:, None, None], {},
                          ("x",), samples=samples, count=samples * one)
    return sol, mc


def test_validate_refuses_fewer_paths_than_the_minimum():
    with pytest.raises(ValueError, match=f"too few .* at least {MIN_VALIDATION_SAMPLES}"):
        validate(*_flat_pair(MIN_VALIDATION_SAMPLES - 1))
    assert validate(*_flat_pair(MIN_VALIDATION_SAMPLES)).passed  # equal values: z = 0


@pytest.mark.parametrize("argv, target", [
    (["validate", "ornstein-uhlenbeck", "--samples", "2"], "casmom.cli.run.monte_carlo"),
    (["study", "two-body", "--samples", "2"], "casmom.cli.study.two_body_study"),
    (["paper", "--two-body-samples", "50"], "casmom.cli.study.paper"),
])
def test_the_cli_judges_the_sample_count_before_any_work(argv, target, monkeypatch, capsys, tmp_path):
    def never(*a, **k):
        raise AssertionError("the work started")

    monkeypatch.setattr(target, never)
    monkeypatch.chdir(tmp_path)
    assert main(argv) == 2
    assert f"at least {MIN_VALIDATION_SAMPLES}" in capsys.readouterr().err


# -- the build-time guard -------------------------------------------------------------------
def test_a_cumulant_build_over_budget_is_refused_before_building(monkeypatch):
    def never(*a, **k):
        raise AssertionError("the build started")

    monkeypatch.setattr(CumulantSystem, "__init__", never)
    # 12,344 moments: the estimate is far above the 60 s default
    with pytest.raises(BuildBudgetError, match="12,344 moments.*estimated to take .* use cumulant:\\d+ or lower"):
        make_system(rigid_body(), "cumulant:40")
    with pytest.raises(BuildBudgetError, match="build budget of 0.001 s.*no cumulant order fits"):
        make_system(ornstein_uhlenbeck(1), "cumulant:3", build_budget=1e-3)
    monkeypatch.setenv("CASMOM_BUILD_BUDGET", "1e-3")
    with pytest.raises(BuildBudgetError):
        casmom.propagate(ornstein_uhlenbeck(1), T, mean0=[1.0], cov0=0.1, closure="cumulant:4")


def test_the_largest_order_named_fits_and_the_override_builds(monkeypatch):
    sde = rigid_body()
    budget = cumulant_build_cost(sde, 6).seconds  # a budget that cumulant:6 just fits
    with pytest.raises(BuildBudgetError, match="use cumulant:6 or lower"):
        make_system(sde, "cumulant:7", build_budget=budget)
    assert make_system(sde, "cumulant:6", build_budget=budget).closure.order == 6
    monkeypatch.setenv("CASMOM_BUILD_BUDGET", "inf")  # the documented override
    assert make_system(sde, "cumulant:7", build_budget=None).closure.order == 7
    monkeypatch.setenv("CASMOM_BUILD_BUDGET", "soon")
    with pytest.raises(ValueError, match="CASMOM_BUILD_BUDGET='soon' must be a number"):
        make_system(sde, "cumulant:3")


def test_the_build_cost_counts_the_moments_of_the_system():
    # the moment count is C(n + K, n) - 1 + 2 (invariants): the system's own size
    for K in (2, 3, 5):
        assert cumulant_build_cost(rigid_body(), K).moments == make_system(rigid_body(), f"cumulant:{K}").size
    assert cumulant_build_cost(rigid_body(), 40).moments == math.comb(43, 3) - 1 + 4


def test_the_cli_refuses_a_build_over_budget_before_any_work(capsys, monkeypatch):
    def never(*a, **k):
        raise AssertionError("the build started")

    monkeypatch.setattr(CumulantSystem, "__init__", never)
    # 289 moments, under the command line's cap of 1000; the estimate (~1 s) is over this budget
    monkeypatch.setenv("CASMOM_BUILD_BUDGET", str(cumulant_build_cost(rigid_body(), 10).seconds / 2))
    assert main(["run", "rigid-body", "--closure", "cumulant:10"]) == 2
    err = capsys.readouterr().err
    assert "289 moments: building it is estimated to take" in err and "use cumulant:" in err


# -- CLI parsing --------------------------------------------------------------------------------
def test_mixture_options_take_none_only_where_the_type_does():
    assert mixture_from_spec("test=none").test == "none"  # a documented value, not None
    with pytest.raises(ValueError, match="max_components='none' must be an integer"):
        mixture_from_spec("max_components=none")


def test_mixture_options_split_at_top_level_commas_only():
    m = mixture_from_spec("rule=ut(alpha=1,beta=2),max_components=5")
    assert m.rule == "ut(alpha=1,beta=2)" and m.max_components == 5
    with pytest.raises(ValueError, match="unbalanced parentheses"):
        mixture_from_spec("rule=ut(alpha=1,beta=2")


def test_a_negative_mean0_is_read_as_a_value(tmp_path):
    out = tmp_path / "o.json"
    assert main(["run", "ornstein-uhlenbeck", "--mean0", "-1,-1", "--t-final", "1", "--out", str(out)]) == 0
    # dx = -x dt + dB: mean = m0 e^{-t}
    np.testing.assert_allclose(Solution.from_json(out).mean[-1], [-np.exp(-1.0)] * 2, rtol=1e-9)
    assert main(["run", "ornstein-uhlenbeck", "--mean0=-1,-1", "--t-final", "1", "--out", str(out)]) == 0


def test_cumulant_orders_beyond_double_precision_are_refused_at_once(monkeypatch):
    """On the linear OU process every cumulant order is exact in theory: cumulant:24 matches the
    exact variance to ~1e-9 (the valid twin), while cumulant:28 and above ended in a CVODES
    failure after about a minute and cumulant:200 after 70 s (the trial's hangs,
    benchmarks/hostile_trial_24.py). Above MAX_CUMULANT_ORDER they are refused before any work,
    naming the largest order and the override."""
    import time

    from casmom.moments import MAX_CUMULANT_ORDER

    t = np.linspace(0.0, 5.0, 51)
    ok = casmom.propagate(ornstein_uhlenbeck(1), t, mean0=[1.0], cov0=[[0.1]], closure=f"cumulant:{MAX_CUMULANT_ORDER}",
                          error_estimate=False)
    exact = 0.5 + (0.1 - 0.5) * np.exp(-2 * t)  # Var of dx = -x dt + dB from Var 0.1
    assert np.allclose(ok.cov[:, 0, 0], exact, rtol=1e-8)
    for K in (MAX_CUMULANT_ORDER + 1, 40, 200):
        started = time.perf_counter()
        with pytest.raises(BuildBudgetError, match=f"cumulant:{K}'.*use cumulant:{MAX_CUMULANT_ORDER} or lower.*"
                                                   "CASMOM_MAX_CUMULANT_ORDER"):
            casmom.propagate(ornstein_uhlenbeck(1), t, mean0=[1.0], cov0=[[0.1]], closure=f"cumulant:{K}")
        assert time.perf_counter() - started < 5.0
    monkeypatch.setenv("CASMOM_MAX_CUMULANT_ORDER", "26")
    casmom.make_system(ornstein_uhlenbeck(1), "cumulant:25")  # the override lets it build
