"""Tests of casmom.validate: z-scores, verdicts and the likely-cause flags.

Expected z-scores are plain arithmetic on hand-made inputs; the end-to-end cases use
systems whose moment equations are exact (Ornstein-Uhlenbeck, Gaussian closure) or
known to be badly closed (the cubic drift under the linearized closure, whose variance
grows without bound while the true one settles).
"""

from __future__ import annotations

import json

import casadi as ca
import numpy as np
import pytest

import casmom
from casmom import SDE, InvariantMoments, Param, Solution
from casmom.models import MODELS, ornstein_uhlenbeck, rigid_body
from casmom.montecarlo import InvariantStats, MonteCarloResult, monte_carlo
from casmom.validate import ValidationReport, format_table, validate


def _pair(mc_mean, mc_se, *, exact=True, var_se=0.1):
    """A 1-state Solution with mean 1, variance 1 and invariant U (mean 2, var 3), and a
    MonteCarloResult with the given means / standard errors and otherwise equal values."""
    t = np.array([0.0, 1.0, 2.0])
    one = np.ones(3)
    sol = Solution(
        t, one[:, None], one[:, None, None], {"U": InvariantMoments(2 * one, 3 * one, 7 * one)}, ("x",),
        meta={"model": "toy", "closure": {"name": "gaussian"},
              "equations": {k: {"value_exact": exact} for k in ("mean[x]", "cov[x,x]", "U.mean", "U.var")}},
    )
    inv = InvariantStats(2 * one, 3 * one, 7 * one, 0.1 * one, var_se * one, 0 * one, 27 * one)
    mc = MonteCarloResult(
        t, np.asarray(mc_mean, float)[:, None], one[:, None, None], np.asarray(mc_se, float)[:, None],
        0.1 * one[:, None, None], {"U": inv}, ("x",), samples=100, count=100 * one,
        meta={"scheme": "heun", "dt": 0.1},
    )
    return sol, mc


def test_z_scores_worst_and_verdict_by_hand():
    # z = (1 - mc) / se: (1-1)/0.1 = 0, (1-0.9)/0.05 = 2, (1-1.3)/0.1 = -3.
    sol, mc = _pair([1.0, 0.9, 1.3], [0.1, 0.05, 0.1])
    rep = validate(sol, mc, level=4.0)
    np.testing.assert_allclose(rep["mean[x]"].z, [0.0, 2.0, -3.0], rtol=1e-12, atol=1e-12)
    assert rep.passed and rep.verdict == "agree"
    assert rep.worst == pytest.approx(3.0) and rep.worst_name == "mean[x]" and rep.worst_time == 2.0
    assert [c.name for c in rep.comparisons] == ["mean[x]", "cov[x,x]", "U.mean", "U.var"]
    assert rep.n_tests == 4 * 2
    strict = validate(sol, mc, level=2.5)
    assert strict.verdict == "disagree" and [c.name for c in strict.failures] == ["mean[x]"]
    # the equation is marked exact, so the closure is cleared and the sampler suspected
    assert strict["mean[x]"].cause == "sampler" and "exact" in strict["mean[x]"].note


def test_a_huge_z_is_never_blamed_on_sampling():
    # z = (1 - 0.9) / 0.01 = 10 at one time only, no trend: the chance of |z| >= 10 among 3 Gaussian
    # comparisons is 3 erfc(10 / sqrt 2) ~ 5e-23, so a non-exact equation's closure is blamed.
    sol, mc = _pair([1.0, 0.9, 1.0], [0.1, 0.01, 0.1], exact=False)
    rep = validate(sol, mc)
    assert rep["mean[x]"].cause == "closure" and "beyond sampling noise" in rep["mean[x]"].note
    # a moderate excess (|z| = 5, chance 3 erfc(5 / sqrt 2) ~ 2e-6 > 1e-6) stays "sampling"
    sol, mc = _pair([1.0, 0.95, 1.0], [0.1, 0.01, 0.1], exact=False)
    assert validate(sol, mc)["mean[x]"].cause == "sampling"


def test_zero_standard_error():
    # se = 0 with equal values is agreement (z = 0); with different values it is not (|z| = inf).
    sol, mc = _pair([1.0, 1.0, 1.0], [0.0, 0.0, 0.1])
    assert validate(sol, mc)["mean[x]"].z.tolist() == [0.0, 0.0, 0.0]
    sol, mc = _pair([1.0, 1.5, 1.0], [0.0, 0.0, 0.1])
    rep = validate(sol, mc)
    assert rep["mean[x]"].z[1] == -np.inf and not rep.passed


def test_ou_gaussian_closure_agrees_with_monte_carlo():
    sde, t = ornstein_uhlenbeck(2), np.linspace(0.0, 2.0, 11)
    sol = casmom.propagate(sde, t, mean0=np.ones(2), cov0=0.1)
    mc = monte_carlo(sde, t, mean0=np.ones(2), cov0=0.1, samples=5000, seed=3, dt=0.01)
    rep = validate(sol, mc)
    assert rep.passed, rep.format()
    assert all(c.exact for c in rep.comparisons)
    assert rep.meta["samples"] == 5000 and rep.meta["scheme"] == "heun"


def test_coarse_euler_maruyama_is_blamed_not_the_exact_closure():
    # EM with dt = 0.2 on dx = -x dt + dB: the discrete variance solves v' = (1-h)^2 v + h,
    # stationary h / (1 - (1-h)^2) = 0.556 vs the exact 0.5 -- an 11% bias, ~25 standard
    # errors at 20,000 paths.  The moment equations are exact, so the sampler is flagged.
    sde, t = ornstein_uhlenbeck(1), np.linspace(0.0, 4.0, 21)
    sol = casmom.propagate(sde, t, mean0=[1.0], cov0=0.1)
    mc = monte_carlo(sde, t, mean0=[1.0], cov0=0.1, samples=20_000, seed=4, dt=0.2, scheme="em")
    rep = validate(sol, mc)
    assert not rep.passed
    assert rep["cov[x1,x1]"].cause == "sampler"
    assert "smaller dt" in rep["cov[x1,x1]"].note


# a closure this test expects to be inadequate: its warning is expected


@pytest.mark.filterwarnings("ignore:the estimated error of the:casmom.ClosureErrorWarning")
def test_badly_closed_variance_is_flagged_as_the_closure():
    # dx = -x^3 dt + dB: the linearized closure at the mean 0 gives d/dt Var = 1 (unbounded),
    # while the true variance settles near sqrt(2) Gamma(3/4)/Gamma(1/4) = 0.478.
    x, s = ca.SX.sym("x"), ca.SX.sym("s")
    sde = SDE(state=x, drift=-x**3, diffusion=s, params=(Param("s", s, 1.0),), name="cubic")
    t = np.linspace(0.0, 3.0, 31)
    sol = casmom.propagate(sde, t, mean0=[0.0], cov0=0.01, closure="linearized")
    mc = monte_carlo(sde, t, mean0=[0.0], cov0=0.01, samples=4000, seed=2, dt=0.01)
    rep = validate(sol, mc)
    c = rep["cov[x0,x0]"]
    assert not c.passed and c.exact is False and c.cause == "closure" and "grows with time" in c.note
    assert rep["mean[x0]"].passed  # the mean stays 0 by symmetry in both


def test_rigid_body_report_and_table():
    case = MODELS["rigid-body"]
    t = np.linspace(0.0, 20.0, 11)
    sol = casmom.propagate(rigid_body(), t, mean0=case.mean0, cov0=case.cov0)
    mc = monte_carlo(rigid_body(), t, mean0=case.mean0, cov0=case.cov0, samples=4096, seed=5, dt=0.1)
    rep = validate(sol, mc)
    assert isinstance(rep, ValidationReport)
    # d/dt E[K] = 1/2 tr(J^-1 Q) needs no closure: the report must know it is exact
    assert rep["K.mean"].exact is True and rep["K.mean"].passed
    text = rep.format(times=[0.0, 10.0, 20.0])
    assert "z(t=10)" in text and "K.mean" in text and "verdict:" in text and "rigid-body" in text
    json.dumps(rep.to_dict())  # JSON-ready


def test_format_table_aligns_columns():
    out = format_table(["name", "z"], [["a", "1.00"], ["longer", "-12.50"]]).splitlines()
    assert out[0] == "name         z" and out[2] == "a         1.00" and out[3] == "longer  -12.50"


def test_bad_inputs():
    sol, mc = _pair([1.0, 1.0, 1.0], [0.1, 0.1, 0.1])
    with pytest.raises(ValueError, match=r"level must be a positive number .* got -1"):
        validate(sol, mc, level=-1)
    with pytest.raises(TypeError, match=r"solution must be a casmom.Solution .* got MonteCarloResult"):
        validate(mc, mc)
    with pytest.raises(TypeError, match=r"mc must be a MonteCarloResult .* got Solution"):
        validate(sol, sol)
    other = Solution(np.array([0.0, 1.0]), sol.mean[:2], sol.cov[:2], {}, ("x",))
    with pytest.raises(ValueError, match=r"time grid \(2 times, 0..1\) differs from the Monte Carlo grid \(3 times"):
        validate(other, mc)
    renamed = Solution(sol.t, sol.mean, sol.cov, {}, ("y",))
    with pytest.raises(ValueError, match=r"state names differ: solution \['y'\] vs Monte Carlo \['x'\]"):
        validate(renamed, mc)


def _series(z, exact=False):
    """A 1-state pair whose mean[x] comparison has the given z (se 1, moment 0, mc = -z)."""
    z = np.asarray(z, float)
    t = np.arange(z.size, dtype=float)
    one = np.ones(z.size)
    sol = Solution(t, np.zeros((z.size, 1)), one[:, None, None], {}, ("x",),
                   meta={"equations": {"mean[x]": {"exact": exact}}})
    mc = MonteCarloResult(t, -z[:, None], one[:, None, None], one[:, None], 0.1 * one[:, None, None], {}, ("x",),
                          samples=100, count=100 * one)
    return sol, mc


def test_a_trend_is_never_called_no_systematic_trend():
    # |z| rises steadily (rank correlation 1 by construction) but the large z change sign, so the
    # closure's signature (one sign) is missing: the note must say there is a trend, not "no trend".
    # Worst |z| = 3.6 over 10 comparisons: chance 10 erfc(3.6 / sqrt 2) = 3e-3, not beyond sampling.
    z = [0.0, 0.3, -0.6, 0.9, -1.2, 1.5, -1.8, 2.1, -3.5, 3.6]
    sol, mc = _series(z)
    c = validate(sol, mc, level=3.0)["mean[x]"]
    np.testing.assert_allclose(c.z, z, atol=1e-12)
    assert c.cause == "sampling" and "no systematic trend" not in c.note
    assert "trends with time (rank correlation 1.00)" in c.note and "change sign" in c.note
    # |z| falling with time (rank correlation -1) is a trend too
    c = validate(*_series(z[::-1]), level=3.0)["mean[x]"]
    assert "no systematic trend" not in c.note and "rank correlation -1.00" in c.note
    # and a flat, sign-changing series is the case the phrase is for
    flat = [0.0, 3.5, -0.2, 0.1, -3.4, 0.3, 0.2, -3.6, 0.1, 0.2]
    c = validate(*_series(flat), level=3.0)["mean[x]"]
    assert "no systematic trend" in c.note


def test_format_prints_dt_to_six_digits():
    # monte_carlo stores the step as interval / steps: 0.1 / 2 = 0.05 exactly, but 0.15 / 3 is not
    sol, mc = _series([0.0, 0.1, 0.2])
    mc = MonteCarloResult(mc.t, mc.mean, mc.cov, mc.mean_se, mc.cov_se, {}, ("x",), samples=100, count=mc.count,
                          meta={"dt": 0.15 / 3})
    assert 0.15 / 3 != 0.05 and " dt 0.05)" in validate(sol, mc).format()
