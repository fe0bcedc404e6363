r"""A change of coordinates $y = \phi(x, p)$, $x = \phi^{-1}(y, p)$, as CasADi `SX` expressions."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from types import MappingProxyType

import casadi as ca

from ..closures import resolve_closure
from ..sde import SDE

__all__ = ["Coordinates", "param_substitution"]


def _symbols(expr: ca.SX) -> set[int]:
    return {s.element_hash() for s in ca.symvar(ca.SX(expr))}


@dataclass(frozen=True, eq=False)

class Coordinates:
    r"""A change of coordinates $y = \phi(x, p)$, $x = \phi^{-1}(y, p)$.

    Parameters
    ----------
    name : str
        Short name (metadata, messages), e.g. `'equinoctial'`.
    x : casadi.SX
        The symbol of the original state used in `forward`, shape `(n, 1)`.
    forward : casadi.SX
        $\phi(x, p)$, shape `(n, 1)`.
    y : casadi.SX
        The symbol of the new state used in `inverse`, shape `(n, 1)`.
    inverse : casadi.SX
        $\phi^{-1}(y, p)$, shape `(n, 1)`.
    names : tuple of str
        The names of the components of $y$.
    params : Mapping
        Parameter name to the symbol used in `forward` / `inverse`; matched by name to the
        SDE's parameters by [`transform`][casmom.transform.ito.transform].
    angles : tuple of int
        Indices of components of $y$ that are angles: when $\phi$ is evaluated at cubature
        points (the initial map) they are unwrapped to within $\pi$ of the value at the
        mean, so a branch cut of `atan2` between two points does not tear the cloud.
    invariants : Mapping
        Optional: invariant name to a simpler `SX` form of $U(\phi^{-1}(y))$ in $y$ (and
        `params`); checked numerically against $U(\phi^{-1}(y))$ at the initial mean by
        `casmom.transform.propagate` (and by
        [`Transformed.check`][casmom.transform.ito.Transformed.check]).
    transport : casadi.SX or None
        Optional, shape `(n, 1)` in $y$ (and `params`): a closed form of the noise-free
        rates $(\phi_x f)(\phi^{-1}(y))$ of the SDE these coordinates are for (e.g. the
        Kepler rates of orbital elements, all zero but one), used in place of the generic
        expression, which is large; checked numerically against it at the initial mean. The
        Itô correction $\frac12 \operatorname{tr}(\phi_{xx} D)$ and $\phi_x g$ are always
        derived.
    closure : str
        The closure `casmom.transform.propagate` uses in these coordinates when none is
        given (a name, e.g. `'gaussian:sr3'`): the coordinates' measured recommendation.
    description : str
        What the coordinates are and why they are chosen.

    Raises
    ------
    TypeError
        If `x`, `y` or a parameter is not a purely symbolic `SX`.
    ValueError
        On a shape mismatch, an expression that depends on undeclared symbols, an angle
        index out of range, or an unknown closure name.

    Examples
    --------
    >>> import casadi as ca
    >>> x, y = ca.SX.sym("x"), ca.SX.sym("y")
    >>> Coordinates("log", x, ca.log(x), y, ca.exp(y), ("log_x",)).n
    1
    """

    name: str
    x: ca.SX
    forward: ca.SX
    y: ca.SX
    inverse: ca.SX
    names: tuple[str, ...]
    params: Mapping[str, ca.SX] = field(default_factory=dict)
    angles: tuple[int, ...] = ()
    invariants: Mapping[str, ca.SX] = field(default_factory=dict)
    transport: ca.SX | None = None
    closure: str = "gaussian"
    description: str = ""

    def __post_init__(self) -> None:
        for label in ("x", "y"):
            s = getattr(self, label)
            if not isinstance(s, ca.SX) or not s.is_valid_input() or s.shape[1] != 1:
                raise TypeError(
                    f"Coordinates({self.name!r}): {label} must be a purely symbolic SX column, e.g. "
                    f"ca.SX.sym({label!r}, n); got {type(s).__name__} of shape {getattr(s, 'shape', None)}"
                )
        n = self.x.shape[0]
        if self.y.shape[0] != n:
            raise ValueError(
                f"Coordinates({self.name!r}): y has {self.y.shape[0]} components for {n} states; a change of "
                f"coordinates keeps the dimension"
            )
        fwd, inv = ca.SX(self.forward), ca.SX(self.inverse)
        for label, e in (("forward", fwd), ("inverse", inv)):
            if e.shape not in ((n, 1), (1, n)):
                raise ValueError(f"Coordinates({self.name!r}): {label} must have shape ({n}, 1), got {e.shape}")
        fwd, inv = ca.vec(fwd), ca.vec(inv)
        params = dict(self.params)
        for nm, s in params.items():
            if not isinstance(s, ca.SX) or not s.is_valid_input():
                raise TypeError(f"Coordinates({self.name!r}): params[{nm!r}] must be a purely symbolic SX")
        psyms = set().union(*(_symbols(s) for s in params.values())) if params else set()
        for label, e, own in (("forward", fwd, self.x), ("inverse", inv, self.y)):
            free = [s for s in ca.symvar(e) if s.element_hash() not in (_symbols(own) | psyms)]
            if free:
                raise ValueError(
                    f"Coordinates({self.name!r}): {label} depends on undeclared symbols {[str(s) for s in free]}; "
                    f"it may use only {'x' if label == 'forward' else 'y'} and the declared params "
                    f"{sorted(params)} (a time-dependent change of coordinates is not supported)"
                )
        names = tuple(self.names)
        if len(names) != n:
            raise ValueError(f"Coordinates({self.name!r}): {len(names)} names for {n} components: {names}")
        angles = tuple(int(i) for i in self.angles)
        if any(not 0 <= i < n for i in angles):
            raise ValueError(f"Coordinates({self.name!r}): angles {angles} must be indices in [0, {n})")
        invs = {}
        for nm, u in dict(self.invariants).items():
            u = ca.SX(u)
            if u.numel() != 1:
                raise ValueError(f"Coordinates({self.name!r}): invariant {nm!r} must be a scalar, got {u.shape}")
            free = [s for s in ca.symvar(u) if s.element_hash() not in (_symbols(self.y) | psyms)]
            if free:
                raise ValueError(
                    f"Coordinates({self.name!r}): invariant {nm!r} depends on {[str(s) for s in free]}, "
                    f"not only on y and the declared params"
                )
            invs[nm] = u
        resolve_closure(self.closure)  # a typo is an error here, not at the first propagate
        if self.transport is not None:
            tp = ca.SX(self.transport)
            if tp.shape not in ((n, 1), (1, n)):
                raise ValueError(f"Coordinates({self.name!r}): transport must have shape ({n}, 1), got {tp.shape}")
            tp = ca.vec(tp)
            free = [s for s in ca.symvar(tp) if s.element_hash() not in (_symbols(self.y) | psyms)]
            if free:
                raise ValueError(
                    f"Coordinates({self.name!r}): transport depends on {[str(s) for s in free]}, not only on y and "
                    f"the declared params"
                )
            object.__setattr__(self, "transport", tp)
        set_ = object.__setattr__
        set_(self, "forward", fwd)
        set_(self, "inverse", inv)
        set_(self, "names", names)
        set_(self, "params", MappingProxyType(params))
        set_(self, "angles", angles)
        set_(self, "invariants", MappingProxyType(invs))

    @property
    def n(self) -> int:
        """The state dimension $n$."""
        return self.x.shape[0]

    def describe(self) -> dict:
        return {"name": self.name, "names": list(self.names), "angles": list(self.angles),
                "recommended_closure": self.closure, "description": self.description}


def param_substitution(sde: SDE, coords: Coordinates) -> tuple[list[ca.SX], list[ca.SX]]:
    """The substitution that carries `coords` onto `sde`'s parameters.

    Parameters
    ----------
    sde : SDE
        The SDE whose parameter symbols are used.
    coords : Coordinates
        The coordinates whose parameters are matched by name.

    Returns
    -------
    old, new : list of casadi.SX
        The coordinates' parameter symbols and the SDE's symbols of the same names: what
        `casadi.substitute` needs.

    Raises
    ------
    ValueError
        For a parameter the SDE lacks, or of another shape.
    """
    old, new = [], []
    declared = set(sde.param_names)
    for nm, s in coords.params.items():
        if nm not in declared:
            raise ValueError(
                f"coordinates {coords.name!r} use parameter {nm!r}, which the SDE {sde.name!r} does not declare "
                f"(it declares {sorted(declared)}); declare it in the SDE or rename it in the coordinates"
            )
        target = sde.param(nm).symbol
        if target.shape != s.shape:
            raise ValueError(
                f"coordinates {coords.name!r}: parameter {nm!r} has shape {s.shape} there but {target.shape} in "
                f"the SDE {sde.name!r}"
            )
        old.append(s)
        new.append(target)
    return old, new
