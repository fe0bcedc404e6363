"""Bad input never reaches CasADi unexplained: each check raises an error that names it."""

import casadi as ca
import numpy as np
import pytest

import casmom
from casmom.models import ornstein_uhlenbeck, rigid_body
from casmom.models.rigid_body import PAPER_CASE

X = ca.SX.sym("x", 2)


def test_undeclared_free_symbol():
    k = ca.SX.sym("k")
    with pytest.raises(ValueError, match=r"undeclared free symbols \['k'\].*Param"):
        casmom.SDE(X, -k * X, ca.SX.eye(2))


def test_drift_shape():
    with pytest.raises(ValueError, match=r"drift must have shape \(2, 1\).*got \(3, 1\)"):
        casmom.SDE(X, ca.vertcat(X, 1), ca.SX.eye(2))


def test_diffusion_rows():
    with pytest.raises(ValueError, match="diffusion must have 2 rows"):
        casmom.SDE(X, -X, ca.SX.eye(3))


def test_noise_cov_shape_and_state_dependence():
    with pytest.raises(ValueError, match=r"Q must be \(2, 2\)"):
        casmom.SDE(X, -X, ca.SX.eye(2), noise_cov=np.eye(3))
    with pytest.raises(ValueError, match="must not depend on the state"):
        casmom.SDE(X, -X, ca.SX.eye(2), noise_cov=ca.diag(X))


def test_state_must_be_symbolic_sx():
    with pytest.raises(TypeError, match="purely symbolic SX"):
        casmom.SDE(2 * X, -X, ca.SX.eye(2))
    xm = ca.MX.sym("x", 2)
    k = ca.SX.sym("k")
    with pytest.raises(TypeError, match=r"the state is casadi.MX but param 'k' is not"):
        casmom.SDE(xm, -xm, ca.MX.eye(2), params=[casmom.Param("k", k, 1.0)])


# a closure this test expects to be inadequate: its warning is expected


@pytest.mark.filterwarnings("ignore:the estimated error of the:casmom.ClosureErrorWarning")
def test_mx_model_is_expanded_to_sx_and_equals_the_sx_model():
    """The rigid body written in MX gives the moments of the built-in SX model (second
    implementation), to rounding: MX is expanded to SX once, at construction."""
    w, J, Q = ca.MX.sym("w", 3), ca.MX.sym("J", 3), ca.MX.sym("Q", 3)
    Jm = ca.diag(J)
    sde = casmom.SDE(
        w, -ca.mtimes(ca.diag(1 / J), ca.cross(w, ca.mtimes(Jm, w))), ca.diag(1 / J), noise_cov=ca.diag(Q),
        params=[casmom.Param("J", J, PAPER_CASE["J"], positive=True), casmom.Param("Q", Q, PAPER_CASE["Q"])],
        invariants={"K": 0.5 * ca.dot(w, ca.mtimes(Jm, w))},
    )
    assert isinstance(sde.state, ca.SX) and isinstance(sde.param("J").symbol, ca.SX)
    t = np.linspace(0, 100, 11)
    a = casmom.propagate(sde, t, mean0=PAPER_CASE["mean0"], cov0=PAPER_CASE["cov0"])
    b = casmom.propagate(rigid_body(), t, mean0=PAPER_CASE["mean0"], cov0=PAPER_CASE["cov0"])
    # equal up to the solver tolerance (rtol 1e-10): the two expression graphs round differently
    np.testing.assert_allclose(a.cov, b.cov, rtol=1e-8, atol=1e-9 * np.abs(b.cov).max())
    np.testing.assert_allclose(a.invariants["K"].var, b.invariants["K"].var, rtol=1e-9)


def test_invariant_must_be_scalar():
    with pytest.raises(ValueError, match="invariant 'U' must be a scalar"):
        casmom.SDE(X, -X, ca.SX.eye(2), invariants={"U": X})


def test_params_unknown_missing_misshapen():
    sde = rigid_body()
    with pytest.raises(ValueError, match=r"unknown parameter\(s\) \['JJ'\].*declared: \['J', 'Q'\]"):
        sde.resolve_params({"JJ": [1, 2, 3]})
    with pytest.raises(ValueError, match=r"parameter 'J': expected shape \(3,\), got shape \(2,\)"):
        sde.resolve_params({"J": [1, 2]})
    s = ca.SX.sym("s")
    nodef = casmom.SDE(X, -X, s * ca.SX.eye(2), params=[casmom.Param("s", s)])
    with pytest.raises(ValueError, match=r"missing value for parameter\(s\) \['s \(shape \(\)\)'\]"):
        nodef.resolve_params({})


def test_nonpositive_inertia_and_nan():
    sde = rigid_body()
    with pytest.raises(ValueError, match=r"'J' must be > 0.*principal moments of inertia"):
        sde.resolve_params({"J": [10, 0, 14]})
    with pytest.raises(ValueError, match="'Q' must be >= 0"):
        sde.resolve_params({"Q": [-1, 0, 0]})
    with pytest.raises(ValueError, match="NaN or inf"):
        sde.resolve_params({"J": [10, np.nan, 14]})


@pytest.mark.parametrize(
    "Q, msg",
    [
        (np.array([[1.0, 0.5], [0.0, 1.0]]), "not symmetric"),
        (np.array([[1.0, 0.0], [0.0, -1.0]]), "not positive semi-definite"),
    ],
)
def test_noise_covariance_checked_at_values(Q, msg):
    sde = ornstein_uhlenbeck(2)
    with pytest.raises(ValueError, match=f"noise covariance Q.*{msg}"):
        casmom.propagate(sde, [0, 1], mean0=[0, 0], cov0=1.0, params={"Q": Q})


def test_initial_state_checked():
    system = casmom.MomentSystem(rigid_body())
    t = [0.0, 1.0]
    with pytest.raises(ValueError, match=r"mean0 must have shape \(3,\).*got shape \(2,\)"):
        casmom.propagate(system, t, mean0=[0, 0], cov0=PAPER_CASE["cov0"])
    with pytest.raises(ValueError, match="cov0 is not positive semi-definite"):
        casmom.propagate(system, t, mean0=PAPER_CASE["mean0"], cov0=np.diag([1.0, -1.0, 1.0]))
    with pytest.raises(ValueError, match="cov0 is not symmetric"):
        casmom.propagate(system, t, mean0=PAPER_CASE["mean0"], cov0=np.triu(np.ones((3, 3))))
    with pytest.raises(ValueError, match="mean0 has NaN"):
        casmom.propagate(system, t, mean0=[0, np.nan, 0], cov0=1e-5)


def test_time_grid_checked():
    system = casmom.MomentSystem(ornstein_uhlenbeck(1))
    with pytest.raises(ValueError, match=r"strictly increasing; t\[1\] = 1.0 >= t\[2\] = 1.0"):
        casmom.propagate(system, [0, 1, 1], mean0=[0], cov0=1)
    with pytest.raises(ValueError, match="at least 2 times"):
        casmom.propagate(system, [0], mean0=[0], cov0=1)


def test_unknown_closure_lists_valid_names():
    with pytest.raises(ValueError, match=r"unknown closure 'gausian'; valid names: \[.*'gaussian'.*'linearized'"):
        casmom.MomentSystem(rigid_body(), "gausian")


def test_solver_options_checked():
    with pytest.raises(ValueError, match=r"Cvodes\(rtol=...\) must be a number in \(0, 1\)"):
        casmom.Cvodes(rtol=0)
    with pytest.raises(ValueError, match="'adams' or 'bdf'"):
        casmom.Cvodes(method="rk4")
