r"""Moment closures: how $\mathbb{E}[\varphi(X)]$ is written in terms of the tracked moments.

| closure | assumes | exact for |
|---|---|---|
| `LinearizedClosure` | $\mathbb{E}[\varphi] \approx \varphi(\mu) + \frac12\Sigma:\varphi_{xx}(\mu)$ | degree $\le 2$ |
| `GaussianClosure` | $X \sim N(\mu, \Sigma)$ | polynomial integrands under that law |
| `CumulantClosure` | cumulants above order $K$ vanish | equations that need no moment above $K$ |
"""

from __future__ import annotations

from .base import ClosedExpectation as ClosedExpectation
from .base import Closure as Closure
from .base import Exactness as Exactness
from .base import MomentSymbols as MomentSymbols
from .cumulant import CumulantClosure as CumulantClosure
from .cumulant import cumulant_from_spec
from .gaussian import GaussianClosure as GaussianClosure
from .linearized import LinearizedClosure as LinearizedClosure
from .mixture import Mixture as Mixture
from .mixture import mixture_from_spec
from .positive import GammaClosure as GammaClosure
from .positive import LogNormalClosure as LogNormalClosure

#: name -> factory taking the text after ``:`` (or None), e.g. ``'cumulant:4'`` -> ``'4'``.
#: Closure modules register themselves here.
_BY_NAME = {
    "gaussian": GaussianClosure.from_name,  # 'gaussian', 'gaussian:sr3', 'gaussian:gh3', 'gaussian:isserlis', ...
    "linearized": LinearizedClosure.from_name,  # 'linearized', 'linearized:q' (Taylor order q)
    "lognormal": lambda arg: _no_argument("lognormal", arg, LogNormalClosure),
    "gamma": lambda arg: _no_argument("gamma", arg, GammaClosure),
}


def _no_argument(name: str, arg, cls):
    if arg:
        raise ValueError(f"closure {name!r} takes no ':' argument, got {name}:{arg}")
    return cls()


def register_closure(name: str, factory) -> None:
    """Make `name` (and `name:ARG`) resolvable; `factory(arg_or_None) -> Closure`."""
    _BY_NAME[name] = factory


register_closure("cumulant", cumulant_from_spec)
register_closure("mixture", mixture_from_spec)  # 'mixture', 'mixture:max_components=1024,rule=sr3'


def closure_names() -> list[str]:
    return sorted(_BY_NAME)


def resolve_closure(closure: Closure | str) -> Closure:
    """A closure object from an object or a name (`'gaussian'`, `'linearized'`, `'mixture'`, ...)."""
    if isinstance(closure, Closure):
        return closure
    if isinstance(closure, str):
        name, _, arg = closure.partition(":")
        if name not in _BY_NAME:
            raise ValueError(f"unknown closure {closure!r}; valid names: {closure_names()}")
        return _BY_NAME[name](arg or None)
    raise TypeError(f"closure must be a Closure or one of {closure_names()}, got {type(closure).__name__}")
