"""A network's inputs: the one-line-per-reaction text form, and every bad rate, propensity,
system size, seed and reaction refused before any work, with a message naming it.

Provenance: the text form is checked against the same network built reaction by reaction
(the dimerization network of docs/reactions.md): same species, stoichiometry and
propensities at random states. The rest are refusals: each test passes the bad value and
checks the message names the reaction (or the line) and the value.
"""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

import casmom
from casmom import Param
from casmom.checks import MemoryBudgetError
from casmom.reactions import Reaction, ReactionNetwork

DIMER_TEXT = "2 A -> B, k1\nB -> 2 A, k2\n0 -> A, k3\nA -> 0, k4"
DIMER_PARAMS = {"k1": 0.05, "k2": 0.2, "k3": 4.0, "k4": 0.1}


def _dimer_by_hand(omega=None):
    k = {n: ca.SX.sym(n) for n in DIMER_PARAMS}
    return ReactionNetwork(
        ["A", "B"],
        [Reaction({"A": 2}, {"B": 1}, "k1"), Reaction({"B": 1}, {"A": 2}, "k2"),
         Reaction({}, {"A": 1}, "k3"), Reaction({"A": 1}, {}, "k4")],
        params=[Param(n, k[n], v) for n, v in DIMER_PARAMS.items()], omega=omega, name="dimerization",
    )


def _propensity_values(net, states):
    f = ca.Function("a", [net.state, ca.vertcat(*[p.symbol for p in net.params])], [net.propensities()])
    pv = [float(p.default) for p in net.params]
    return np.array([np.array(f(x, pv)).ravel() for x in states])


def test_text_form_is_the_network_built_by_hand():
    net = ReactionNetwork.from_text(DIMER_TEXT, params=DIMER_PARAMS, name="dimerization")
    hand = _dimer_by_hand()
    assert net.species == hand.species == ("A", "B")
    np.testing.assert_array_equal(net.stoichiometry, hand.stoichiometry)
    states = np.random.default_rng(0).integers(0, 40, size=(6, 2))
    np.testing.assert_allclose(_propensity_values(net, states), _propensity_values(hand, states), rtol=1e-15)
    assert [r.label for r in net.reactions][0] == "2 A -> B (line 1)"
    # a reversible pair is two reactions, forward rate first; numbers are rates too; comments and blank lines skip
    pair = ReactionNetwork.from_text("# a comment\n2A <-> B, k1, k2   # dimerization\n\n0 -> A, 4.0\nA -> 0, 0.1",
                                     params={"k1": 0.05, "k2": 0.2})
    np.testing.assert_array_equal(pair.stoichiometry, hand.stoichiometry)
    np.testing.assert_allclose(_propensity_values(pair, states), _propensity_values(hand, states), rtol=1e-15)
    # omega by name: mass action k Omega^(1 - order); the order given by species=
    om = ReactionNetwork.from_text("2 A -> B, k1\nB -> 2 A, k2\n0 -> A, k3\nA -> 0, k4", omega="V",
                                   params=DIMER_PARAMS | {"V": 10.0}, species=["B", "A"])
    assert om.species == ("B", "A")
    want = _propensity_values(_dimer_by_hand(omega=10.0), states)
    np.testing.assert_allclose(_propensity_values(om, states[:, ::-1]), want, rtol=1e-15)


@pytest.mark.parametrize("text, params, match", [
    ("2 A -> B, k1\nB -> 2 A k2", {"k1": 1.0}, r"line 2 \('B -> 2 A k2'\): no rate"),
    ("A => B, 1", {}, r"line 1 \('A => B, 1'\): no arrow"),
    ("A -> B -> C, 1", {}, r"line 1 .*more than one arrow"),
    ("A <-> B, 1", {}, r"line 1 .*'<->' takes 2 rates, got 1"),
    ("A -> B, 1, 2", {}, r"line 1 .*'->' takes 1 rate, got 2"),
    ("A + 0.5 B -> C, 1", {}, r"line 1 .*cannot read the term '0.5 B'"),
    ("0 A -> B, 1", {}, r"line 1 .*count 0"),
    ("2 A -> , k1", {"k1": 1.0}, r"line 1 .*a side of the arrow is empty: write '0'"),  # the trial's case 10b
    ("A -> B, k1 k2", {}, r"line 1 .*the rate 'k1 k2' is neither a parameter name nor a number"),
    ("A -> B, -1", {}, r"line 1 .*rate -1.0 must be a finite number >= 0"),
    ("\nA -> B, k", {}, r"line 2 \('A -> B, k'\) names the parameter 'k', which params= does not give"),
    ("A -> B, 1", {"k": 1.0}, r"params= gives \['k'\], which no line"),
    ("A -> B, k", {"k": -2.0}, r"parameter 'k' must be >= 0 .*the rate of reaction 'A -> B \(line 1\)'"),
    ("A -> A, 1", {}, r"reaction 'A -> A \(line 1\)' changes no species count"),
    ("# only a comment", {}, r"found no reactions"),
])
def test_text_errors_name_the_line(text, params, match):
    with pytest.raises(ValueError, match=match):
        ReactionNetwork.from_text(text, params=params)


def test_text_form_refuses_a_bad_omega_and_species_order():
    with pytest.raises(ValueError, match=r"omega must be a finite number > 0.*got -1"):
        ReactionNetwork.from_text("A -> B, 1", omega=-1)
    with pytest.raises(ValueError, match=r"parameter 'V' must be > 0 .*system size"):
        ReactionNetwork.from_text("A -> B, 1", omega="V", params={"V": 0.0})
    with pytest.raises(ValueError, match=r"omega names the parameter 'V'"):
        ReactionNetwork.from_text("A -> B, 1", omega="V")
    with pytest.raises(ValueError, match=r"species=\['A'\] must be exactly"):
        ReactionNetwork.from_text("A -> B, 1", species=["A"])
    with pytest.raises(TypeError, match="as a string"):
        ReactionNetwork.from_text(["A -> B, 1"])


def test_bad_rates_and_system_sizes_name_the_reaction():
    with pytest.raises(ValueError, match=r"reaction '0 -> A': rate -1.0 must be a finite number >= 0"):
        Reaction({}, {"A": 1}, -1.0)
    with pytest.raises(ValueError, match=r"reaction 'birth': rate nan"):
        Reaction({}, {"A": 1}, float("nan"), name="birth")
    with pytest.raises(ValueError, match=r"reaction '0 -> A': rate inf"):
        Reaction({}, {"A": 1}, np.inf)
    with pytest.raises(TypeError, match=r"rate must be a number, a parameter name"):
        Reaction({}, {"A": 1}, True)
    with pytest.raises(ValueError, match=r"neither a rate nor a propensity"):
        Reaction({}, {"A": 1})
    with pytest.raises(ValueError, match=r"a rate \(mass action\) or a propensity, not both"):
        Reaction({}, {"A": 1}, 1.0, propensity=lambda s, p: s["A"])
    with pytest.raises(TypeError, match=r"propensity must be a function"):
        Reaction({}, {"A": 1}, None, propensity=3.0)
    decay = Reaction({"A": 1}, {}, 1.0)
    for omega in (-10, 0, float("nan")):
        with pytest.raises(ValueError, match=rf"omega must be a finite number > 0 .*got {omega}"):
            ReactionNetwork(["A"], [decay], omega=omega)
    k = Param("k", ca.SX.sym("k"), -1.0)
    with pytest.raises(ValueError, match=r"parameter 'k' must be >= 0 .*the rate of reaction '0 -> A'"):
        ReactionNetwork(["A"], [Reaction({}, {"A": 1}, "k"), decay], params=[k])
    # a rate parameter stays non-negative wherever a value is given later: a solve's params= too
    ok = ReactionNetwork(["A"], [Reaction({}, {"A": 1}, "k"), decay], params=[Param("k", ca.SX.sym("k"), 1.0)])
    with pytest.raises(ValueError, match=r"parameter 'k' must be >= 0 .*the rate of reaction '0 -> A'"):
        casmom.propagate(ok.cme(), [0.0, 1.0], mean0=[1.0], cov0=0.0, params={"k": -3.0})
    with pytest.raises(ValueError, match=r"parameter 'k' must be >= 0"):
        ok.ssa([0.0, 1.0], x0=[0], samples=10, seed=0, params={"k": -3.0})
    # an expression rate is checked at the defaults
    kk = Param("kk", ca.SX.sym("kk"), 2.0)
    with pytest.raises(ValueError, match=r"reaction 'A -> 0': its rate is -2.0 at the parameters' defaults"):
        ReactionNetwork(["A"], [Reaction({"A": 1}, {}, -kk.symbol)], params=[kk])
    with pytest.raises(ValueError, match=r"the rate of reaction '0 -> A' names the unknown parameter 'q'"):
        ReactionNetwork(["A"], [Reaction({}, {"A": 1}, "q"), decay])


def test_bad_propensities_and_reactions_name_the_reaction():
    decay = Reaction({"A": 1}, {}, 1.0)
    vec = Reaction({}, {"A": 1}, None, propensity=lambda s, p: ca.vertcat(s["A"], 1), name="burst")
    with pytest.raises(ValueError, match=r"reaction 'burst': the propensity must be one scalar, got shape \(2, 1\)"):
        ReactionNetwork(["A"], [vec, decay])
    nan = Reaction({}, {"A": 1}, None, propensity=lambda s, p: ca.SX(np.nan))
    with pytest.raises(ValueError, match=r"reaction '0 -> A': its propensity is nan at the parameters' defaults"):
        ReactionNetwork(["A"], [nan, decay])
    free = Reaction({}, {"A": 1}, None, propensity=lambda s, p: ca.SX.sym("c") * s["A"])
    with pytest.raises(ValueError, match=r"reaction '0 -> A': its propensity uses undeclared symbols \['c'\]"):
        ReactionNetwork(["A"], [free, decay])
    unknown = Reaction({}, {"A": 1}, None, propensity=lambda s, p: p["k"] * s["A"])
    with pytest.raises(ValueError, match=r"propensity asked for 'k', which is neither a species"):
        ReactionNetwork(["A"], [unknown, decay])
    with pytest.raises(ValueError, match=r"reaction 'idle' changes no species count"):
        ReactionNetwork(["A"], [Reaction({"A": 1}, {"A": 1}, 1.0, name="idle"), decay])
    with pytest.raises(ValueError, match=r"reaction 'A -> A' changes no species count"):
        ReactionNetwork(["A"], [Reaction({"A": 1}, {"A": 1}, 1.0), decay])
    with pytest.raises(TypeError, match=r"reactions\[1\] must be a Reaction"):
        ReactionNetwork(["A"], [decay, ({}, {"A": 1}, 1.0)])


def test_ssa_checks_its_propensities_seed_and_memory_before_any_work():
    t = [0.0, 1.0, 2.0]
    decay = Reaction({"A": 1}, {}, 1.0)
    log0 = ReactionNetwork(["A"], [Reaction({}, {"A": 1}, None, propensity=lambda s, p: ca.log(s["A"])), decay])
    with pytest.raises(ValueError, match=r"reaction '0 -> A': its propensity is -inf at the initial state, at the "
                                         r"state \{'A': 0\}"):
        log0.ssa(t, x0=[0], samples=10, seed=0)
    # defined at the start, not finite at a state the paths reach later: the SSA names the state and time
    pole = ReactionNetwork(["A"], [Reaction({"A": 1}, {}, None, propensity=lambda s, p: 5 / (s["A"] - 1),
                                            name="odd decay")])
    with pytest.raises(ValueError, match=r"reaction 'odd decay': its propensity is inf at a state a path reached "
                                         r"\(t = .*\), at the state \{'A': 1\}"):
        pole.ssa(t, x0=[3], samples=10, seed=0)
    bd = ReactionNetwork(["A"], [Reaction({}, {"A": 1}, 5.0), decay])
    for seed, err in ((None, TypeError), (1.5, TypeError), (-1, ValueError), ("7", TypeError)):
        with pytest.raises(err, match=rf"seed must be a non-negative integer .*got {seed!r}"):
            bd.ssa(t, x0=[0], samples=10, seed=seed)
    with pytest.raises(MemoryBudgetError, match=r"ssa needs about .* \(paths at 3 output times \(3 x 1000000000 x 1\)"):
        bd.ssa(t, x0=[0], samples=10**9, seed=0)
    with pytest.raises(ValueError, match=r"x0 must be 1 non-negative integers"):
        bd.ssa(t, x0=[-1], samples=10, seed=0)
    # a SeedSequence is a seed too: the same entropy gives the same paths as the integer
    a = bd.ssa(t, x0=[0], samples=50, seed=11)
    b = bd.ssa(t, x0=[0], samples=50, seed=np.random.SeedSequence(11))
    np.testing.assert_array_equal(a.paths, b.paths)
    assert a.meta["seed"] == 11 and b.meta["seed"]["entropy"] == 11


def test_cle_with_the_clipped_counter_is_for_sampling_only():
    """cle(count_clipped=True) adds a counter of negative propensities, a step function: every
    closure is refused at build, naming the counter and the fix (it used to build, and end in a
    CVODES pivot failure or a 'not smooth' message naming no counter); the valid twin (without
    the counter) builds, and the Monte Carlo still samples the counter."""
    import numpy as np

    import casmom
    from casmom.reactions import ReactionNetwork

    net = ReactionNetwork.from_text("0 -> A, k1\nA -> 0, k2", params={"k1": 2.0, "k2": 1.0})
    for closure in ("gaussian", "cumulant:3", "gamma"):
        with pytest.raises(ValueError, match="for sampling only.*'clipped' counter.*count_clipped=True"):
            casmom.make_system(net.cle(count_clipped=True), closure)
        casmom.make_system(net.cle(), closure)
    mc = casmom.monte_carlo(net.cle(count_clipped=True), np.linspace(0, 1, 3), mean0=[2.0, 0.0], cov0=0.0,
                            samples=200, seed=1)
    assert mc.mean.shape == (3, 2)
