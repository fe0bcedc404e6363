r"""Built-in models, each a function returning a [`casmom.SDE`][casmom.sde.SDE], and the
registry that the command line uses (`MODELS`: model name $\to$ factory and default case)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from ..sde import SDE
from ..transform.coordinates import Coordinates
from .ornstein_uhlenbeck import ornstein_uhlenbeck as ornstein_uhlenbeck
from .rigid_body import PAPER_CASE as _RB
from .rigid_body import rigid_body as rigid_body
from .two_body import COORDINATES as _TB_COORDINATES
from .two_body import DEFAULT_CASE as _TB
from .two_body import DEFAULT_COORDINATES as _TB_DEFAULT_COORDINATES
from .two_body import J2_CASE as _J2
from .two_body import two_body as two_body
from .two_body import two_body_j2 as two_body_j2


@dataclass(frozen=True)
class Case:
    """A model with the default initial state and time settings of its study.

    Parameters
    ----------
    factory : callable
        Returns the [`SDE`][casmom.sde.SDE] (with its default parameters).
    mean0, cov0 : numpy.ndarray
        The initial mean (n,) and covariance (n, n).
    t_final, dt_out : float
        The horizon and the output step.
    description : str
        One line for `casmom models`.
    closure : str
        The default closure spec.
    extra : dict
        Further settings of the study.
    mc_dt : float or None
        Monte Carlo step whose discretization bias is below the statistical error of the
        study's sample size (`None`: `monte_carlo`'s default rule); `casmom mc` and
        `casmom validate` use it.
    coordinates : callable or None
        Returns the model's better [`Coordinates`][casmom.transform.coordinates.Coordinates]
        (`None`: none declared). `casmom run/validate MODEL --coordinates model` propagates
        in them and maps back (`casmom.transform.propagate`).
    coordinates_for : tuple of str
        The closures (by name) that `casmom run/validate` propagate in `coordinates` by
        default (`--coordinates auto`).
    """

    factory: Callable[[], SDE]
    mean0: np.ndarray
    cov0: np.ndarray
    t_final: float
    dt_out: float
    description: str = ""
    closure: str = "gaussian"
    extra: dict = field(default_factory=dict)
    #: Monte Carlo step whose discretization bias is below the statistical error of the
    #: study's sample size (None: monte_carlo's default rule); `casmom mc/validate` use it.
    mc_dt: float | None = None
    #: The model's better coordinates (a factory of casmom.transform.Coordinates), or None.
    coordinates: Callable[[], Coordinates] | None = None
    #: The closures propagated in those coordinates by default on the command line.
    coordinates_for: tuple[str, ...] = ()


#: name on the command line -> Case.  Other modules add their models here at import.
MODELS: dict[str, Case] = {
    "rigid-body": Case(
        rigid_body, _RB["mean0"], _RB["cov0"], _RB["t_final"], _RB["dt_out"],
        "rigid body under random torques (the paper's case: J = diag(10,12,14) kg m^2, Q = diag(0.005,0.002,0.003))",
    ),
    "ornstein-uhlenbeck": Case(
        ornstein_uhlenbeck, np.ones(2), 0.1 * np.eye(2), 5.0, 0.05,
        "2-state linear SDE dx = A x dt + B dB (A = -I, B = I, Q = I): the exact reference",
    ),
    "two-body": Case(
        two_body, _TB["mean0"], _TB["cov0"], _TB["t_final"], _TB["dt_out"],
        "perturbed two-body problem, canonical units (mu = 1, Q = diag(1e-5, 2e-5, 4e-5), white-noise "
        "accelerations); invariants h = |r x v|^2 and E, with the paper's bounds on E[h], E[h^2]",
        "gaussian",
        # the step study of docs/two_body.md: at 0.05/32 the noise-free orbit's error is 0.29
        # Monte Carlo standard errors of the mean at 10^5 paths (1.14 at 0.05/16)
        mc_dt=0.0015625,
        # one Gaussian in these maps back within 1.4 % on every variance (docs/coordinates.md)
        coordinates=_TB_COORDINATES[_TB_DEFAULT_COORDINATES],
        # the mixture's components are nearly Gaussian in the elements (docs/coordinates.md); the
        # Gaussian default stays Cartesian, the paper's setting
        coordinates_for=("mixture",),
    ),
    "two-body-j2": Case(
        two_body_j2, _J2["mean0"], _J2["cov0"], _J2["t_final"], _J2["dt_out"],
        "two-body problem with the J2 perturbation, canonical units (R = 0.8, J2 = 1e-3, Q = 1e-6 I); "
        "invariant h_z, and h2 = |r x v|^2 (not invariant under J2)",
        "gaussian",
    ),
}


def get_case(name: str) -> Case:
    try:
        return MODELS[name]
    except KeyError:
        raise ValueError(f"unknown model {name!r}; available: {sorted(MODELS)}") from None
