"""propagate's error estimate: |refined - closure| from the closure's refinement, solved alongside."""

import json
import warnings
from math import gamma, sqrt

import casadi as ca
import numpy as np
import pytest

import casmom
from casmom.cli.common import error_line
from casmom.closures import CumulantClosure, GaussianClosure, LinearizedClosure
from casmom.models import ornstein_uhlenbeck, rigid_body
from casmom.models.rigid_body import PAPER_CASE
from casmom.propagate import ClosureErrorWarning


def duffing(eps=1.0, c=0.1, s=0.3):
    """x'' = -x - eps x^3 - c x' + s xi (the calibration's case, benchmarks/calibrate_error.py)."""
    x = ca.SX.sym("x", 2)
    return casmom.SDE(x, ca.vertcat(x[1], -x[0] - eps * x[0] ** 3 - c * x[1]), ca.vertcat(0, s),
                      state_names=("x", "v"), name="duffing")


def pendulum():
    x = ca.SX.sym("x", 2)
    return casmom.SDE(x, ca.vertcat(x[1], -ca.sin(x[0]) - 0.1 * x[1]), ca.vertcat(0, 0.3), state_names=("th", "om"))


@pytest.fixture(scope="module")
def rb():
    return casmom.MomentSystem(rigid_body())


def test_refinement_hooks():
    """The refinements the estimate uses (Closure.refinement): cumulant K -> K+1 for every K; the
    Gaussian and linearized closures -> cumulant:4 on a polynomial model, each other otherwise."""
    poly, nonpoly = rigid_body(), pendulum()
    assert CumulantClosure(3).refinement(poly) == CumulantClosure(4)
    assert CumulantClosure(8).refinement(poly) == CumulantClosure(9)
    assert GaussianClosure().refinement(poly) == CumulantClosure(4)
    assert LinearizedClosure().refinement(poly) == CumulantClosure(4)
    assert GaussianClosure().refinement(nonpoly) == "linearized"
    assert isinstance(LinearizedClosure().refinement(nonpoly), GaussianClosure)
    assert GaussianClosure().estimator(nonpoly) == "heuristic" and GaussianClosure().estimator(poly) == "refinement"


def test_exact_system_has_zero_error_without_a_refinement_solve():
    """A linear SDE with constant noise: every closure is exact (Lyapunov equation), so the
    error is zero by construction and no refinement system is built."""
    system = casmom.MomentSystem(ornstein_uhlenbeck())
    assert system.exact
    t = np.linspace(0, 2, 21)
    sol = casmom.propagate(system, t, mean0=[1.0, -1.0], cov0=0.1)
    assert sol.error.estimator == "exact" and sol.error.refinement is None
    assert not np.any(sol.error.mean) and not np.any(sol.error.cov) and sol.error.worst_relative_variance == 0.0
    assert system.cache.refinement == {}  # never built
    assert sol.meta["error_estimate"]["estimator"] == "exact"


def test_estimate_is_the_difference_to_the_refinement_solved_separately():
    """Second implementation: error = |cumulant:4 - cumulant:3| entrywise, from two separate
    propagate calls without the estimate (same tolerances), except the equations the system
    propagates exactly, whose error is 0 (E[K] = E[K0] + t tr(J^-1 Q)/2 for every closure)."""
    t = np.linspace(0, 20, 41)
    s3 = casmom.make_system(rigid_body(), "cumulant:3")
    kw = dict(mean0=PAPER_CASE["mean0"], cov0=PAPER_CASE["cov0"])
    sol = casmom.propagate(s3, t, **kw)
    a = casmom.propagate(s3, t, error_estimate=False, **kw)
    b = casmom.propagate(rigid_body(), t, closure="cumulant:4", error_estimate=False, **kw)
    assert sol.error.refinement == "cumulant:4" and sol.error.estimator == "refinement"
    np.testing.assert_allclose(sol.error.mean, np.abs(b.mean - a.mean), rtol=1e-9, atol=1e-15)
    np.testing.assert_allclose(sol.error.cov, np.abs(b.cov - a.cov), rtol=1e-9, atol=1e-15)
    np.testing.assert_allclose(sol.error.invariants["H2"].var, np.abs(b.invariants["H2"].var - a.invariants["H2"].var),
                               rtol=1e-9, atol=1e-15)
    assert s3.equations[s3.names.index("K.mean")].value_exact
    assert not np.any(sol.error.invariants["K"].mean)
    assert sol.error is not None and sol.error.cov.shape == sol.cov.shape and sol.error.mean.shape == sol.mean.shape


def test_paper_case_gaussian_error_is_flagged_near_its_monte_carlo_size(rb):
    """The paper's case under the Gaussian closure: Var w2 is 16.6 % off at t = 100 s against a
    4e5-path Monte Carlo (0.14 % s.e.; docs/cumulant.md).  The estimate |cumulant:4 - gaussian|
    must flag it (> 5 %: a ClosureErrorWarning naming the variance) and be within a factor 2."""
    t = np.linspace(0, 100, 101)
    with pytest.warns(ClosureErrorWarning, match=r"'gaussian' closure reaches .* in Var w2"):
        sol = casmom.propagate(rb, t, mean0=PAPER_CASE["mean0"], cov0=PAPER_CASE["cov0"])
    assert sol.success
    assert 0.166 / 2 < sol.error.worst_relative_variance < 2 * 0.166
    # a threshold above it silences the warning (and a bad threshold is refused)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        casmom.propagate(rb, t, mean0=PAPER_CASE["mean0"], cov0=PAPER_CASE["cov0"], error_threshold=0.5)
    with pytest.raises(ValueError, match="error_threshold must be a positive number"):
        casmom.propagate(rb, t, mean0=PAPER_CASE["mean0"], cov0=PAPER_CASE["cov0"], error_threshold=-1)
    with pytest.raises(TypeError, match="error_estimate must be True, False, .refinement., .sampled., or the closure"):
        casmom.propagate(rb, t, mean0=PAPER_CASE["mean0"], cov0=PAPER_CASE["cov0"], error_estimate="yes")


def test_error_estimate_false_skips_it(rb):
    sol = casmom.propagate(rb, np.linspace(0, 1, 11), mean0=PAPER_CASE["mean0"], cov0=PAPER_CASE["cov0"],
                           error_estimate=False)
    assert sol.error is None and "error_estimate" not in sol.meta
    assert "error" not in sol.to_dict()


def test_duffing_gaussian_flagged_and_small_monte_carlo_confirms():
    """Hardening Duffing at large amplitude (x0 = 2): the estimate must flag the Gaussian
    closure, and an independent Monte Carlo (4000 paths, variance s.e. sqrt(2/4000) = 2.2 %)
    confirms a true error well above 5 % (z > 5 at the worst time)."""
    sde = duffing()
    t = np.linspace(0, 10, 51)
    with pytest.warns(ClosureErrorWarning):
        sol = casmom.propagate(sde, t, mean0=[2.0, 0.0], cov0=0.05 * np.eye(2))
    mc = casmom.monte_carlo(sde, t, mean0=[2.0, 0.0], cov0=0.05 * np.eye(2), samples=4000, seed=7, dt=0.0125)
    vmc = np.diagonal(mc.cov, axis1=1, axis2=2)[1:]
    v = np.diagonal(sol.cov, axis1=1, axis2=2)[1:]
    z = (v - vmc) / (vmc * np.sqrt(2 / 4000))
    assert np.max(np.abs(z)) > 5 and np.max(np.abs(v - vmc) / vmc) > 0.05


def test_refinement_that_stops_leaves_nan_and_says_so():
    """On the same Duffing case the refinement cumulant:4 itself stops being realizable at
    t = 1.3 (see test_propagate.py::test_cumulant_closure_not_realizable): valid_until says
    where, the warning says why, and after it only the sampled check estimates the error -- at
    its checkpoints (the other times are NaN): with the refinement alone everything after it is
    NaN."""
    t = np.linspace(0, 3, 31)
    with pytest.warns(ClosureErrorWarning, match=r"could not be estimated after t = 1.2: its refinement 'cumulant:4'"):
        sol = casmom.propagate(duffing(), t, mean0=[2.0, 0.0], cov0=0.05 * np.eye(2))
    assert sol.error.valid_until == pytest.approx(1.2)
    k = int(np.searchsorted(t, 1.2 + 1e-9))
    checkpoints = np.isin(t, sol.error.sampled["checkpoints"])
    assert np.isfinite(sol.error.cov[:k]).all()
    assert np.isfinite(sol.error.cov[k:][checkpoints[k:]]).all() and np.isnan(sol.error.cov[k:][~checkpoints[k:]]).all()
    with pytest.warns(ClosureErrorWarning, match=r"could not be estimated after t = 1.2"):
        ref = casmom.propagate(duffing(), t, mean0=[2.0, 0.0], cov0=0.05 * np.eye(2), error_estimate="refinement")
    assert np.isfinite(ref.error.cov[:k]).all() and np.isnan(ref.error.cov[k:]).all()


def test_non_polynomial_model_gets_a_heuristic_estimate():
    sol = casmom.propagate(pendulum(), np.linspace(0, 2, 21), mean0=[0.5, 0.0], cov0=0.01 * np.eye(2))
    info = sol.meta["error_estimate"]
    assert info["estimator"] == "heuristic" and info["refinement"] == "linearized" and "heuristic" in info["note"]
    assert np.all(np.isfinite(sol.error.cov)) and np.any(sol.error.cov > 0)


def test_cumulant_8_is_refined_by_cumulant_9():
    """cumulant:K is refined by cumulant:K+1 however high K (the estimate used to stop at 8)."""
    x = ca.SX.sym("x")
    sde = casmom.SDE(x, -x - x**3, ca.SX(0.5))
    sol = casmom.propagate(sde, np.linspace(0, 1, 11), mean0=[0.5], cov0=0.1, closure="cumulant:8")
    assert sol.error is not None and sol.error.refinement == "cumulant:9"
    assert sol.meta["error_estimate"]["estimator"] == "refinement"


def test_error_round_trips_through_json_and_npz(tmp_path, rb):
    sol = casmom.propagate(rb, np.linspace(0, 5, 6), mean0=PAPER_CASE["mean0"], cov0=PAPER_CASE["cov0"])
    d = json.loads(sol.to_json(tmp_path / "s.json"))
    assert set(d["error"]) >= {"mean", "cov", "invariants"} and set(d["error"]["invariants"]["K"]) == {"mean", "var"}
    back = casmom.Solution.from_json(tmp_path / "s.json")
    np.testing.assert_array_equal(back.error.cov, sol.error.cov)
    np.testing.assert_array_equal(back.error.invariants["H2"].var, sol.error.invariants["H2"].var)
    assert back.error.estimator == sol.error.estimator and back.error.refinement == "cumulant:4"
    assert back.error.worst_relative_variance == sol.error.worst_relative_variance
    sol.to_npz(tmp_path / "s.npz")
    z = np.load(tmp_path / "s.npz")
    np.testing.assert_array_equal(z["error:cov"], sol.error.cov)
    np.testing.assert_array_equal(z["error:invariants:K:var"], sol.error.invariants["K"].var)


def test_mixture_as_the_refinement_of_a_non_polynomial_gaussian_closure():
    """error_estimate='mixture:...' solves the adaptive Gaussian mixture beside the Gaussian
    closure.  Large-amplitude pendulum (th0 = 2.5): the Gaussian closure's variance error against
    an independent Monte Carlo (3000 paths; relative s.e. of a variance sqrt(2/3000) = 2.6 %) is
    large, and the mixture-based estimate must be within a factor 1.5 of it (the calibration at
    2e5 paths: true 77 %, docs/error_estimate.md)."""
    sde = pendulum()
    t = np.linspace(0, 10, 51)
    kw = dict(mean0=[2.5, 0.0], cov0=0.05 * np.eye(2))
    with pytest.warns(ClosureErrorWarning, match=r"\|mixture(:\S*)? - gaussian\|"):
        sol = casmom.propagate(sde, t, error_estimate="mixture:max_components=16", **kw)
    assert sol.error.estimator == "refinement" and sol.error.refinement == "mixture:max_components=16"
    mc = casmom.monte_carlo(sde, t, samples=3000, seed=11, dt=0.025, **kw)
    vmc = np.diagonal(mc.cov, axis1=1, axis2=2)[1:]
    true = np.max(np.abs(np.diagonal(sol.cov, axis1=1, axis2=2)[1:] - vmc) / vmc)
    assert true > 0.3
    assert true / 1.5 < sol.error.worst_relative_variance < 1.5 * true


def test_a_mixtures_one_off_build_is_not_charged_to_the_budget(monkeypatch):
    """A mixture's compilation of its probes and components (its one-off build, cached on disk)
    counts against no budget, or a first solve in an empty cache would get less done than every
    later one. A stand-in build of 2 s (a sleep in components_solver), four times the 0.5 s this
    cheap Gaussian solve's estimate may spend (a short arc, which the refinement finishes in
    that budget): the mixture refinement still reaches the last output time, and gives the
    estimate it gives without the sleep."""
    import time

    from casmom.mixture import propagate as mixture_propagate

    sde = pendulum()
    t = np.linspace(0, 2, 11)
    kw = dict(mean0=[2.5, 0.0], cov0=0.05 * np.eye(2), error_estimate="mixture:max_components=16")
    with pytest.warns(ClosureErrorWarning) as seen:
        fast = casmom.propagate(sde, t, **kw)
    assert not any("stopped there (budget)" in str(w.message) for w in seen)
    real = mixture_propagate.components_solver

    def slow(system, solver):
        time.sleep(2.0)
        return real(system, solver)

    monkeypatch.setattr(mixture_propagate, "components_solver", slow)
    with pytest.warns(ClosureErrorWarning) as seen:
        sol = casmom.propagate(sde, t, **kw)
    assert not any("stopped there (budget)" in str(w.message) for w in seen)
    assert np.all(np.isfinite(sol.error.cov[-1])) and sol.error.estimator == "refinement"
    assert np.array_equal(sol.error.cov, fast.error.cov)


def test_refinement_system_is_built_once_per_system(rb):
    """The refined system (cumulant:4 for the rigid body's Gaussian closure) is built on the first
    estimate and reused by every later solve on that system, whatever the grid or parameters."""
    kw = dict(mean0=PAPER_CASE["mean0"], cov0=PAPER_CASE["cov0"], error_threshold=10.0)
    casmom.propagate(rb, np.linspace(0, 1, 11), **kw)
    first = rb.cache.refinement["system"]
    casmom.propagate(rb, np.linspace(0, 2, 5), params={"J": [1.0, 2.0, 3.0]}, **kw)
    assert rb.cache.refinement["system"] is first and first.closure == CumulantClosure(4)


def test_worst_relative_variance_is_the_first_largest_over_series_and_times():
    """Second implementation: the vectorized worst relative variance error against a plain
    loop over the series (first series, then first time, wins a tie; NaN errors, zero
    variances and infinite entries skipped; nothing left gives (0, 'no variance'))."""
    from casmom import estimate as pm

    t = np.linspace(0.0, 9.0, 10)

    def loop(series):
        best, where = 0.0, "no variance"
        for label, (v, vr, e) in series.items():
            for k in range(len(t)):
                den = max(abs(v[k]), abs(vr[k]))
                if den > 0 and np.isfinite(e[k]) and e[k] / den > best:
                    best, where = e[k] / den, f"{label} at t = {t[k]:g}"
        return best, where

    rng = np.random.default_rng(3)
    for trial in range(20):
        series = {}
        for name in ("Var x", "Var y", "Var U"):
            v, vr, e = rng.uniform(0, 2, (3, len(t)))
            e[rng.integers(0, len(t), 2)] = np.nan
            v[rng.integers(0, len(t))] = vr[rng.integers(0, len(t))] = 0.0
            if trial % 5 == 0:
                e[:] = np.round(e, 1)  # ties
            series[name] = (v, vr, e)
        got, want = pm.worst_relative_variance(t, series), loop(series)
        assert got[1] == want[1] and got[0] == pytest.approx(want[0], rel=1e-15)
    nothing = {"Var x": (np.zeros(10), np.zeros(10), np.full(10, np.nan))}
    assert pm.worst_relative_variance(t, nothing) == (0.0, "no variance")
    assert pm.worst_relative_variance(t, {}) == (0.0, "no variance")


def test_transformed_coordinates_get_an_estimate_in_x():
    """Solves in coordinates carry the certified estimate in x (it used to be absent): the
    closure's refinement solved in the same coordinates and mapped back by the same rule, and a
    sampled check of the original SDE. The two-body default case in its equinoctial-mean
    elements: one Gaussian there is within 1.4 % of a 10^5-path Monte Carlo on every variance
    (docs/coordinates.md), so the estimate is finite, small and not above 5 %."""
    from casmom.models import MODELS
    from casmom.transform import propagate as propagate_in
    from casmom.transform import transform

    case = MODELS["two-body"]
    sde = case.factory()
    t = np.linspace(0.0, 5.0, 21)
    sol = propagate_in(transform(sde, case.coordinates()), t, mean0=case.mean0, cov0=case.cov0)
    info = sol.meta["error_estimate"]
    assert sol.error is not None and np.isfinite(sol.error.worst_relative_variance)
    assert sol.error.worst_relative_variance < 0.05 and info["coordinates"] == "equinoctial-mean"
    assert sol.error.refinement is not None and sol.error.sampled is not None
    off = propagate_in(transform(sde, case.coordinates()), t, mean0=case.mean0, cov0=case.cov0,
                       error_estimate=False)
    assert off.error is None and off.meta["error_estimate"]["estimator"] == "none"


def test_the_sampled_check_is_a_lower_bound_of_the_true_error_and_decides():
    """Second implementation of the error: a 10^5-path Monte Carlo (seed 3). A Duffing
    oscillator with a double well (dx = v, dv = x - x^3 - 0.5 v + 0.5 dB) started on the
    barrier, x0 ~ N(0, 0.01): its law splits into the two wells, which the Gaussian closure
    cannot follow (Var x about 60 % off at t = 3.6 against the reference). The sampled check's
    worst lower bound is a true lower bound of the error where it is reached (within 3 of the
    reference's standard errors), flags it, and decides the estimate, being larger than the
    refinement's (heuristic) |linearized - gaussian|."""
    x, v = ca.SX.sym("x"), ca.SX.sym("v")
    sde = casmom.SDE(ca.vertcat(x, v), ca.vertcat(v, x - x**3 - 0.5 * v), ca.vertcat(0, 0.5), name="double well")
    t = np.linspace(0.0, 6.0, 31)
    kw = dict(mean0=[0.0, 0.0], cov0=0.01 * np.eye(2))
    with pytest.warns(ClosureErrorWarning, match="sampled check"):
        sol = casmom.propagate(sde, t, **kw, error_estimate="sampled")
    s = sol.error.sampled
    assert s["worst_relative_variance"] > 0.05 and sol.error.decided_by == "sampled"
    ref = casmom.monte_carlo(sde, t, **kw, samples=100_000, seed=3)
    label, _, when = s["where"].partition(" at t = ")
    i, k = sol.state_names.index(label.split()[-1]), int(np.argmin(np.abs(t - float(when))))
    true = abs(sol.cov[k, i, i] - ref.cov[k, i, i]) / max(sol.cov[k, i, i], ref.cov[k, i, i])
    assert s["worst_relative_variance"] <= true + 3 * ref.cov_se[k, i, i] / ref.cov[k, i, i]
    # it compares at every output, and its upper bound |closure - sample| + z s.e. bounds the
    # true error at every output (within 3 of the reference's standard errors)
    assert s["checkpoints"] == t[1:].tolist() and s["upper"] >= s["worst_relative_variance"]
    v, vr = np.diagonal(sol.cov, axis1=1, axis2=2)[1:], np.diagonal(ref.cov, axis1=1, axis2=2)[1:]
    den = np.maximum(v, vr)
    rel_true = np.abs(v - vr) / den - 3 * np.diagonal(ref.cov_se, axis1=1, axis2=2)[1:] / den
    assert rel_true.max() <= s["upper"]


def test_auto_returns_the_cheapest_certified_closure(rb):
    """closure='auto' on the paper's case, t = 0..100 s: the Gaussian closure is 16.6 % off in
    Var w2 at t = 100 s (a 4e5-path Monte Carlo, docs/cumulant.md), so at tol = 0.05 it must not
    be chosen; the choice is the first candidate whose certified estimate is within tol, every
    try is recorded, and an exact model (Ornstein-Uhlenbeck) is solved once."""
    from casmom.models import ornstein_uhlenbeck, rigid_body

    t = np.linspace(0, 100, 201)
    sol = casmom.propagate(rigid_body(), t, mean0=PAPER_CASE["mean0"], cov0=PAPER_CASE["cov0"], closure="auto",
                           tol=0.05)
    auto = sol.meta["auto"]
    assert sol.success and auto["chosen"] not in (None, "gaussian")
    assert sol.error.worst_relative_variance <= 0.05
    assert [r["closure"] for r in auto["tried"]][0] == "gaussian" and auto["tried"][0]["estimate"] > 0.05
    assert auto["tried"][-1]["closure"] == auto["chosen"]
    ou = casmom.propagate(ornstein_uhlenbeck(), np.linspace(0, 1, 11), mean0=[1.0, 1.0], cov0=0.1, closure="auto")
    assert [r["closure"] for r in ou.meta["auto"]["tried"]] == ["gaussian"] and ou.error.estimator == "exact"
    with pytest.raises(ValueError, match="tol"):
        casmom.propagate(rigid_body(), t, mean0=PAPER_CASE["mean0"], cov0=PAPER_CASE["cov0"], closure="auto", tol=2)
    with pytest.raises(ValueError, match="closure='auto'"):
        casmom.propagate(rigid_body(), t, mean0=PAPER_CASE["mean0"], cov0=PAPER_CASE["cov0"], tol=0.01)
    # a tol at the integrator's own error level (default rtol 1e-10) would be "certified" by a
    # refinement difference that is the integrator's noise
    with pytest.raises(ValueError, match="rtol"):
        casmom.propagate(rigid_body(), t, mean0=PAPER_CASE["mean0"], cov0=PAPER_CASE["cov0"], closure="auto",
                         tol=1e-9)


def test_jump_process_exact_leg_sees_every_output_time():
    """The autorepressor (a Hill propensity a/(1 + (P/Kd)^2), a = 6, Kd = 1, decay 0.1 P) from
    P = 0, outputs every 0.5 on t = 0..20: cumulant:3's Var P is +44 % off at t = 0.5 against an
    independent FSP solve (tol 1e-10; docs/reactions.md, Tutorial 2), 18 % at t = 1. The
    estimate's exact leg (its own FSP) compares at every output, so it is at least the true
    (symmetric) relative error at every output, exact to the FSP's tolerance, and says so."""
    from casmom import Param
    from casmom.reactions import Reaction, ReactionNetwork

    hill = ReactionNetwork(
        ["P"], [Reaction({}, {"P": 1}, None, propensity=lambda s, p: p["a"] / (1 + (s["P"] / p["Kd"]) ** 2)),
                Reaction({"P": 1}, {}, "g")],
        params=[Param("a", ca.SX.sym("a"), 6.0), Param("Kd", ca.SX.sym("Kd"), 1.0), Param("g", ca.SX.sym("g"), 0.1)])
    t = np.linspace(0.0, 20.0, 41)
    exact = hill.fsp(t, x0=[0], tol=1e-10).cov[1:, 0, 0]
    with pytest.warns(ClosureErrorWarning, match="exact finite-state-projection"):
        sol = casmom.propagate(hill.cme(), t, mean0=[0], cov0=0.0, closure="cumulant:3")
    c = sol.cov[1:, 0, 0]
    true = np.abs(c - exact) / np.maximum(c, exact)
    assert true[0] > 0.25  # the early transient the checkpoints used to miss
    assert sol.error.sampled["method"] == "fsp" and len(sol.error.sampled["checkpoints"]) == 40
    assert sol.error.worst_relative_variance == pytest.approx(true.max(), rel=1e-4)
    assert sol.error.valid_until == 20.0


def test_auto_certifies_the_mixture_only_when_the_sample_bounds_its_error_by_tol():
    """The mixture's refinement (twice the budget) shares its error on the noisy oscillators
    (calibration: Duffing's refinement says 2.3 % where the mixture is 13.3 % off;
    docs/error_estimate.md), so closure='auto' accepts a mixture only when the sampled check's
    upper confidence bound |closure - sample| + z s.e. is at most tol as well. The solves are
    stubbed (the real ones take minutes): a Gaussian estimated at 50 %, a mixture estimated at
    1 % whose sample bounds its error by 20 % only (not certified), then the same bounded by
    4 % (certified)."""
    from dataclasses import replace as dc_replace

    from casmom.estimate import auto

    x = ca.SX.sym("x")
    sde = casmom.SDE(x, -ca.sin(x), 0.3, name="scalar pendulum")  # non-polynomial: gaussian, then mixture
    t = np.linspace(0.0, 1.0, 3)
    base = casmom.propagate(sde, t, mean0=[1.0], cov0=0.1, error_estimate="refinement")

    def stub(upper):
        def propagate(system, t, **kw):
            w = 0.5 if system.closure.spec == "gaussian" else 0.01
            # a sample this slow per path puts the Monte Carlo fallback out of the search's reach
            sampled = {"detectable": 0.001, "upper": upper, "upper_where": "Var x at t = 1", "seconds_per_path": 1.0}
            meta = {**base.meta, "error_estimate": {"sampled": sampled}}
            return dc_replace(base, error=dc_replace(base.error, worst_relative_variance=w), meta=meta)
        return propagate

    with pytest.warns(ClosureErrorWarning, match="certified no method"):
        sol = auto(sde, t, mean0=[1.0], cov0=0.1, tol=0.05, propagate=stub(0.2))
    assert sol.status == "not_certified" and sol.meta["auto"]["best"].startswith("mixture")
    assert "bounds its error only by 20.0%" in sol.meta["auto"]["tried"][-1]["note"]
    ok = auto(sde, t, mean0=[1.0], cov0=0.1, tol=0.05, propagate=stub(0.04))
    assert ok.meta["auto"]["chosen"].startswith("mixture") and ok.status == "success"


def test_auto_gives_every_try_after_the_first_the_search_deadline():
    """A mixture of a large model can take many minutes: closure='auto' sets the search's limit
    (at most AUTO_MAX_SECONDS from its start) as the deadline of every try after the first
    (casmom.checks.SOLVE_DEADLINE), which the mixture and the estimate's budget honour; the
    first try (the Gaussian closure) runs without one, and the deadline is reset afterwards."""
    import time as _time
    from dataclasses import replace as dc_replace

    from casmom.checks import SOLVE_DEADLINE
    from casmom.estimate import AUTO_MAX_SECONDS, auto

    x = ca.SX.sym("x")
    sde = casmom.SDE(x, -ca.sin(x), 0.3, name="scalar pendulum")
    t = np.linspace(0.0, 1.0, 3)
    base = casmom.propagate(sde, t, mean0=[1.0], cov0=0.1, error_estimate="refinement")
    seen = {}

    def propagate(system, t, **kw):
        seen[system.closure.spec.split(":")[0]] = SOLVE_DEADLINE.get()
        return dc_replace(base, error=dc_replace(base.error, worst_relative_variance=0.5))

    started = _time.perf_counter()
    with pytest.warns(ClosureErrorWarning):
        auto(sde, t, mean0=[1.0], cov0=0.1, tol=0.05, propagate=propagate)
    assert seen["gaussian"] is None
    assert started < seen["mixture"] <= _time.perf_counter() + AUTO_MAX_SECONDS
    assert SOLVE_DEADLINE.get() is None


def test_a_closure_its_refinement_cannot_check_gets_the_larger_sample():
    """Closure.certified_by_refinement False (the mixture: its refinement shares its error) makes
    the sample its only independent check, sized 100 times larger within 10^6 paths
    (SAMPLED_SOLE_SCALE, SAMPLED_SOLE_PATHS); the same closure without the flag gets the
    ordinary sample (2e7 path-steps within 20,000 paths). A cheap stand-in: the Gaussian
    closure with the flag off, on a scalar model of 20 steps a path (dx = -sin x dt + 0.3 dB,
    t = 0..1: the stiffness rule 0.05 / rho, rho = cos(1) = 0.54 at the mean, gives dt = 0.05
    at outputs every 0.1), so that 2e9 path-steps would be 10^8 paths: the cap decides."""
    from dataclasses import dataclass
    from typing import ClassVar

    from casmom.estimate import SAMPLED_PATHS, SAMPLED_SOLE_PATHS
    from casmom.moments import make_system

    @dataclass(frozen=True)
    class Unchecked(GaussianClosure):
        certified_by_refinement: ClassVar[bool] = False

    x = ca.SX.sym("x")
    sde = casmom.SDE(x, -ca.sin(x), 0.3, name="scalar pendulum")
    t = np.linspace(0.0, 1.0, 11)
    kw = dict(mean0=[1.0], cov0=0.1, error_estimate="sampled")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        plain = casmom.propagate(make_system(sde, GaussianClosure()), t, **kw)
        sole = casmom.propagate(make_system(sde, Unchecked()), t, **kw)
    assert plain.error.sampled["paths"] == SAMPLED_PATHS[1] == 20_000
    assert sole.error.sampled["paths"] == SAMPLED_SOLE_PATHS == 1_000_000
    assert sole.error.sampled["detectable"] < plain.error.sampled["detectable"] / 5  # sqrt(50) = 7.1


def test_the_sampled_check_honours_the_solve_deadline():
    """closure='auto' gives each try a deadline (casmom.checks.SOLVE_DEADLINE); the sample, whose
    size is fixed by the model, is skipped when its pilot shows it would end past it, and says so
    (a mixture's sample of up to 10^6 paths would otherwise overrun the search by tens of seconds)."""
    import time

    from casmom.checks import SOLVE_DEADLINE

    t = np.linspace(0, 10, 51)
    token = SOLVE_DEADLINE.set(time.perf_counter() + 0.02)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            sol = casmom.propagate(duffing(), t, mean0=[2.0, 0.0], cov0=0.05 * np.eye(2))
    finally:
        SOLVE_DEADLINE.reset(token)
    assert "past the solve's deadline" in sol.meta["error_estimate"]["sampled"]["note"]
    free = casmom.propagate(duffing(), t, mean0=[2.0, 0.0], cov0=0.05 * np.eye(2), error_estimate="sampled")
    assert free.error.sampled["paths"] > 256  # without a deadline the same sample runs


def test_a_mixture_stops_at_the_solve_deadline():
    """The deadline a solve is given (here one already past) stops the mixture after its first
    output time with status integrator_failed and a message ending in ': budget', the moments up
    to there (what closure='auto' and the estimate's refinement rely on)."""
    import time as _time

    from casmom.checks import SOLVE_DEADLINE
    from casmom.models import ornstein_uhlenbeck

    token = SOLVE_DEADLINE.set(_time.perf_counter() - 1.0)
    try:
        with pytest.warns(RuntimeWarning, match="budget"):
            sol = casmom.propagate(ornstein_uhlenbeck(2), np.linspace(0, 1, 11), mean0=[1.0, 0.0], cov0=0.1,
                                   closure="mixture", raise_on_failure=False, error_estimate=False)
    finally:
        SOLVE_DEADLINE.reset(token)
    assert sol.status == "integrator_failed" and sol.message.endswith(": budget") and len(sol.t) == 2


def test_auto_returns_the_monte_carlo_moments_when_no_closure_is_certified_and_it_is_cheap():
    """The double well of the sampled-check test (the Gaussian closure about 60 % off, tol 0.1):
    no closure is certified within the search's limit, and a Monte Carlo meeting tol costs well
    under AUTO_MAX_SECONDS, so closure='auto' returns its moments, labelled, with 2 standard
    errors as the estimate (within tol), sized by a first run; checked against an independent
    10^5-path Monte Carlo (seed 3): every variance within the estimate plus 3 of the reference's
    standard errors."""
    x, v = ca.SX.sym("x"), ca.SX.sym("v")
    sde = casmom.SDE(ca.vertcat(x, v), ca.vertcat(v, x - x**3 - 0.5 * v), ca.vertcat(0, 0.5), name="double well")
    t = np.linspace(0.0, 6.0, 31)
    kw = dict(mean0=[0.0, 0.0], cov0=0.01 * np.eye(2))
    sol = casmom.propagate(sde, t, **kw, closure="auto", tol=0.1)
    auto = sol.meta["auto"]
    assert auto["chosen"] == "monte_carlo" and sol.success and sol.error.worst_relative_variance <= 0.1
    assert auto["tried"][0]["closure"] == "gaussian" and auto["tried"][-1]["paths"] >= 800
    assert np.shape(sol.meta["monte_carlo"]["cov_se"]) == sol.cov.shape
    ref = casmom.monte_carlo(sde, t, **kw, samples=100_000, seed=3)
    for i in range(2):
        gap = np.abs(sol.cov[1:, i, i] - ref.cov[1:, i, i])
        assert np.all(gap <= sol.error.cov[1:, i, i] * 1.5 + 3 * ref.cov_se[1:, i, i])
    # its estimate is an upper scale of sampling error, not a sampled check's lower bound: the
    # CLI's line once read "sampled check: at least 4.46 %" for a 2-s.e. bound of 4.46 %
    line = error_line(sol)
    assert line.startswith("estimated error of the Monte Carlo answer: at most") and "at least" not in line
    assert f"{sol.meta['monte_carlo']['samples']} paths" in line


def test_a_refinement_the_sample_contradicts_is_no_certificate():
    """dx = -x^3 dt + dB: its stationary law is p ~ exp(-x^4 / 2), so Var x -> 2^(1/2) G(3/4) /
    G(1/4) = 0.4780 (closed form).  cumulant:4 ends 6.4 % below it at t = 40, while its refinement
    cumulant:5 differs from it by at most 1.8 % (benchmarks/stationary_1d.py; the odd cumulant
    it adds is near zero, so it changes almost nothing): the refinement alone would certify a
    6 % error as under 5 %.  The sample finds more error than the refinement does, so the
    estimate is not certified by it
    (meta 'certificate': 'sample'), the solve warns that the sample cannot rule out more than
    error_threshold, and closure='auto' at tol 0.05 does not return cumulant:4."""
    x = ca.SX.sym("x")
    sde = casmom.SDE(x, -x**3, 1.0, name="cubic drift")
    t = np.linspace(0.0, 40.0, 201)
    kw = dict(mean0=[0.5], cov0=0.01)
    exact = sqrt(2.0) * gamma(0.75) / gamma(0.25)
    with pytest.warns(ClosureErrorWarning, match="refinement underestimates"):
        sol = casmom.propagate(sde, t, **kw, closure="cumulant:4")
    assert abs(sol.cov[-1, 0, 0] / exact - 1) > 0.05  # the premise: cumulant:4 is more than 5 % off
    info = sol.meta["error_estimate"]
    assert info["refinement_contradicted"] and info["certificate"] == "sample"
    assert sol.error.decided_by == "sampled" and sol.error.sampled["upper"] > 0.05
    auto = casmom.propagate(sde, t, **kw, closure="auto", tol=0.05)
    assert auto.meta["auto"]["chosen"] != "cumulant:4"
    assert abs(auto.cov[-1, 0, 0] / exact - 1) <= 0.08  # what it returns instead (MC: 2 s.e. ~ 5 %)
    # the paper's case is unchanged: its refinement decides and certifies
    rb_sol = casmom.propagate(rigid_body(), np.linspace(0, 100, 201), mean0=PAPER_CASE["mean0"],
                              cov0=PAPER_CASE["cov0"], closure="cumulant:4")
    assert rb_sol.meta["error_estimate"]["certificate"] == "refinement"
