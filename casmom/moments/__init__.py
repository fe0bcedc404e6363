r"""Closed moment systems: the packed moment state, its right-hand side, initial and output maps.

[`MomentSystem`][casmom.moments.MomentSystem] tracks $(\mu, \Sigma, \mathbb{E}[U], \operatorname{Var} U)$
(the equations are in `casmom.moments.system`, below);
[`CumulantSystem`][casmom.moments.CumulantSystem] tracks every central moment up to order
$K$. [`make_system`][casmom.moments.make_system] picks the one a closure needs.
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
    r"""Build the moment system of `sde` under `closure`.

    Parameters
    ----------
    sde : SDE
        The Itô SDE.
    closure : Closure or str
        An object or a name such as `'gaussian'`, `'linearized'`, `'cumulant:4'`.

    Returns
    -------
    MomentSystem
        A [`CumulantSystem`][casmom.moments.CumulantSystem] (every central moment up to $K$)
        for a cumulant closure of order $K$; for every other closure the standard
        $(\mu, \Sigma, \mathbb{E}[U], \operatorname{Var} U)$ system.
    """
    closure = resolve_closure(closure)
    if isinstance(closure, CumulantClosure):
        return CumulantSystem(sde, closure)
    return MomentSystem(sde, closure)
