"""casmom: moment equations of stochastic differential equations, from CasADi expressions.

An Ito SDE ``dx = f dt + g dB`` (``E[dB dB^T] = Q dt``) -> closed ODEs for the mean,
the covariance and the first two moments of scalar invariants -> CVODES.
"""

from __future__ import annotations

from .closures import Closure as Closure
from .closures import GaussianClosure as GaussianClosure
from .closures import LinearizedClosure as LinearizedClosure
from .closures import Mixture as Mixture
from .codegen.export import export_c as export_c
from .design import moment_function as moment_function
from .generator import generator as generator
from .moments.invariants import NotInvariantWarning as NotInvariantWarning
from .moments.invariants import check_invariance as check_invariance
from .mixture import GaussianMixture as GaussianMixture
from .moments import make_system as make_system
from .moments.system import MomentSystem as MomentSystem
from .montecarlo.sampler import MonteCarloResult as MonteCarloResult
from .montecarlo.sampler import monte_carlo as monte_carlo
from .propagate import initial_moments as initial_moments
from .propagate import propagate as propagate
from .sde import SDE as SDE
from .sde import Param as Param
from .solution import InvariantMoments as InvariantMoments
from .solution import Solution as Solution
from .solver import Cvodes as Cvodes
from .status import ClosureErrorWarning as ClosureErrorWarning
from .status import CovarianceNotPSDWarning as CovarianceNotPSDWarning
from .status import IntegrationError as IntegrationError
from .status import NotRealizableWarning as NotRealizableWarning
from .sweep.driver import SweepResult as SweepResult
from .sweep.driver import sweep as sweep
from .validate import ValidationReport as ValidationReport
from .validate import validate as validate
from .versions import __version__ as __version__
