"""Closed moment systems: the packed moment state, its right-hand side, initial and output maps.

:class:`MomentSystem` tracks ``(mu, Sigma, E[U], Var U)``; :class:`CumulantSystem` tracks
every central moment up to order K. :func:`make_system` picks the one a closure needs.
"""

from __future__ import annotations

from ..closures import Closure, resolve_closure
from ..closures.cumulant import CumulantClosure
from ..sde import SDE
from .common import Equation as Equation
from .common import triu_indices as triu_indices
from .cumulant import CumulantSystem as CumulantSystem
from .system import DerivedInputs as DerivedInputs
from .system import MomentSystem as MomentSystem

__all__ = ["MomentSystem", "CumulantSystem", "Equation", "DerivedInputs", "make_system", "triu_indices"]


def make_system(sde: SDE, closure: Closure | str = "gaussian") -> MomentSystem:
    """Build the moment system of ``sde`` under ``closure`` (an object or a name such as
    ``'gaussian'``, ``'linearized'``, ``'cumulant:4'``).

    The system class follows the closure's type: a cumulant closure of order K tracks the
    central moments up to K (:class:`CumulantSystem`); every other closure closes the
    standard ``(mu, Sigma, E[U], Var U)`` system (:class:`MomentSystem`).
    """
    closure = resolve_closure(closure)
    if isinstance(closure, CumulantClosure):
        return CumulantSystem(sde, closure)
    return MomentSystem(sde, closure)
