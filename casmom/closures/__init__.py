"""Moment closures: how ``E[phi(X)]`` is written in terms of the tracked moments."""

from __future__ import annotations

from .base import ClosedExpectation as ClosedExpectation
from .base import Closure as Closure
from .base import Exactness as Exactness
from .base import MomentSymbols as MomentSymbols
from .gaussian import GaussianClosure as GaussianClosure
from .linearized import LinearizedClosure as LinearizedClosure

_BY_NAME = {"gaussian": GaussianClosure, "linearized": LinearizedClosure}


def closure_names() -> list[str]:
    return sorted(_BY_NAME)


def resolve_closure(closure: "Closure | str") -> Closure:
    """A closure object from an object or a name (``'gaussian'``, ``'linearized'``)."""
    if isinstance(closure, Closure):
        return closure
    if isinstance(closure, str):
        try:
            return _BY_NAME[closure]()
        except KeyError:
            raise ValueError(
                f"unknown closure {closure!r}; valid names: {closure_names()}"
            ) from None
    raise TypeError(f"closure must be a Closure or one of {closure_names()}, got {type(closure).__name__}")
