"""The one version of each input check: time grids, a solve's inputs parsed once (`Inputs`),
covariance inputs, positive integers, the memory and build-time budgets (the PSD and
realizability tests of results live in `casmom.realizability`, the diagnosis of a failed solve
in `casmom.failure`).

Every entry point (`propagate`, `sweep`, `monte_carlo`, the CLI, the C export) calls these,
so a check and its message are written once.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping
from contextvars import ContextVar
from dataclasses import dataclass, replace

import casadi as ca
import numpy as np

from .mixture.state import GaussianMixture
from .realizability import SYMMETRY_RTOL, not_psd

__all__ = [
    "MemoryBudgetError",
    "check_time_grid",
    "check_covariance",
    "check_diffusion_matrix",
    "state_shapes",
    "Inputs",
    "parse_inputs",
    "positive_int",
    "physical_memory",
    "check_memory",
    "BuildBudgetError",
    "DEFAULT_BUILD_BUDGET",
    "build_budget",
    "check_build_time",
]


class MemoryBudgetError(MemoryError, ValueError):
    """A run that would not fit its memory budget, raised before any work.

    A `MemoryError` (what it is) and a `ValueError` (it is bad input: too many points,
    samples or output times for the machine)."""


# -- time grids ------------------------------------------------------------------------------
def check_time_grid(t) -> np.ndarray:
    """A time grid checked: 1-D, at least 2 finite, strictly increasing times.

    Parameters
    ----------
    t : array_like
        The output times.

    Returns
    -------
    numpy.ndarray
        `t` as a float array.

    Raises
    ------
    TypeError
        If `t` is not numeric.
    ValueError
        If `t` is not 1-D, has fewer than 2 entries, a NaN or inf, or is not strictly
        increasing (the message names the first offending pair).
    """
    try:
        t = np.asarray(t, dtype=float)
    except (TypeError, ValueError) as exc:
        raise TypeError(f"time grid t must be a 1-D array of output times, got {t!r}") from exc
    if t.ndim != 1 or t.size < 2:
        raise ValueError(f"time grid t must be a 1-D array of at least 2 times, got shape {t.shape}")
    if not np.all(np.isfinite(t)):
        raise ValueError(f"time grid t has NaN or inf entries: {t}")
    if not np.all(np.diff(t) > 0):
        i = int(np.flatnonzero(np.diff(t) <= 0)[0])
        raise ValueError(f"time grid t must be strictly increasing; t[{i}] = {t[i]} >= t[{i + 1}] = {t[i + 1]}")
    return t


# -- the initial state -----------------------------------------------------------------------
def state_shapes(n: int, mean0, cov0) -> tuple[np.ndarray, np.ndarray] | None:
    """``mean0 (n,)``, ``cov0 (n, n)`` as float arrays when their shapes are right (``cov0`` a
    scalar times I, ``n`` variances or a matrix), else None; the values are not checked (a
    solve checks them inside its first CasADi call, exactly by `SDE.initial_state` on failure)."""
    try:
        mean0 = np.asarray(mean0, dtype=float)
        cov0 = np.asarray(cov0, dtype=float)
    except (TypeError, ValueError):
        return None
    if cov0.ndim == 0:
        cov0 = float(cov0) * np.eye(n)
    elif cov0.shape == (n,):
        cov0 = np.diag(cov0)
    if mean0.shape != (n,) or cov0.shape != (n, n):
        return None
    return mean0, cov0


# -- a solve's inputs, parsed once -----------------------------------------------------------------
#: A wall-clock deadline (``time.perf_counter()``) for every solve started while it is set: what
#: ``closure='auto'`` gives each method it tries, so that one expensive try (a mixture of a large
#: model) cannot exceed the whole search's budget. A solve that reaches it stops there, as an
#: estimate's budgeted refinement does.
SOLVE_DEADLINE: ContextVar[float | None] = ContextVar("casmom_solve_deadline", default=None)


@dataclass(frozen=True)
class Inputs:
    """A solve's inputs, parsed once at the entry and passed down (to the propagator, the
    refinement, the failure search).

    ``t``: the checked output grid; ``mean0 (n,)``, ``cov0 (n, n)``: float arrays of the right
    shapes (their values -- finite, PSD -- are checked inside the solve's first call, exactly
    when that fails), or ``None`` with a mixture initial state ``mixture0``; ``values``: the
    parameter values by name, ``pvec`` their flat vector in the SDE's order."""

    t: np.ndarray
    mean0: np.ndarray | None
    cov0: np.ndarray | None
    mixture0: GaussianMixture | None
    values: dict
    pvec: np.ndarray
    #: A budgeted solve (the error estimate's): stop at this ``time.perf_counter()``, checked
    #: between output times when ``stepped`` (else only in the failure search).
    deadline: float | None = None
    stepped: bool = False
    #: Whether a propagator keeps what only the user reads (the mixture's component history):
    #: not for the error estimate's refinement, which is compared and dropped.
    history: bool = True

    def on(self, t: np.ndarray, *, deadline: float | None = None, stepped: bool = False) -> Inputs:
        """The same inputs on the grid ``t`` (a prefix of this one, already checked), with a
        budget: the error estimate's refinement (no history kept)."""
        return replace(self, t=t, deadline=deadline, stepped=stepped, history=False)

    @property
    def mean_start(self) -> np.ndarray:
        """The initial mean (of the mixture, for a mixture initial state)."""
        return self.mixture0.moments()[0] if self.mixture0 is not None else self.mean0

    def mixture(self, sde) -> GaussianMixture:
        """The initial state as a mixture (one component for a Gaussian one, validated)."""
        if self.mixture0 is not None:
            return self.mixture0
        return GaussianMixture.gaussian(*sde.initial_state(self.mean0, self.cov0))


def parse_inputs(system, t, mean0, cov0, params) -> Inputs:
    """[`Inputs`][casmom.checks.Inputs] from what a user passed: the grid checked (once per
    distinct grid of a system), the shapes of ``mean0``/``cov0`` checked (a
    [`GaussianMixture`][casmom.mixture.GaussianMixture] ``mean0`` with ``cov0=None``), the
    parameters resolved (the defaults once per system)."""
    sde, cache = system.sde, system.cache
    try:
        ta = np.asarray(t, dtype=float)
        key = ta.tobytes() if ta.ndim == 1 else None
    except (TypeError, ValueError):
        key = None
    if key is None or key not in cache.grids:
        ta = check_time_grid(t)
        key = ta.tobytes()
        if len(cache.grids) >= 64:
            cache.grids.clear()
        cache.grids.add(key)
    if params is None and cache.defaults is not None:
        values, pvec = cache.defaults
    else:
        values = sde.resolve_params(params)
        pvec = sde.flat_params(values)
        if params is None:
            cache.defaults = (values, pvec)
    if isinstance(mean0, GaussianMixture):
        if cov0 is not None:
            raise ValueError("propagate: with mean0=GaussianMixture(...) pass cov0=None (the mixture has its "
                             "covariances)")
        if mean0.n != system.n:
            raise ValueError(f"GaussianMixture has n = {mean0.n} states; {sde.name!r} has {system.n}")
        return Inputs(ta, None, None, mean0, values, pvec, deadline=SOLVE_DEADLINE.get())
    state = state_shapes(system.n, mean0, cov0)
    if state is None:  # the exact check raises the message (or takes a shape the fast one does not)
        state = sde.initial_state(mean0, cov0)
    return Inputs(ta, state[0], state[1], None, values, pvec, deadline=SOLVE_DEADLINE.get())


# -- a model's diffusion matrix ---------------------------------------------------------------
def check_diffusion_matrix(sde, g: ca.SX, Q: ca.SX, D: ca.SX, *, given_g: bool) -> None:
    """Of an SDE being built (`sde`, its state, time and parameters set): a given `D` is symmetric at test points and, with a given `g`, equals `g Q g^T` at one
    test point at least for each of several parameter values (the defaults, and values
    drawn for the parameters: scaled defaults, or `c I` / `c` where a parameter has no
    default), wherever both are finite -- singular or not (noise on one state gives a
    singular `D`, the common case). Only "at least one point" per parameter value: a `g`
    that clips a negative propensity to zero (the chemical Langevin equation) differs from
    `D` where the propensity is negative, while a wrong formula (a factor 2, noise on the
    wrong state, a power of a parameter) differs at every point for some parameter value."""
    rng = np.random.default_rng(12345)  # a fixed test set: the check must not flake
    fun = ca.Function("dcheck", [sde.time, sde.state, sde.param_vector], [D, ca.mtimes([g, Q, g.T])])
    points = [rng.uniform(-1.0, 1.0, sde.n) for _ in range(4)] + [rng.uniform(3.0, 30.0, sde.n) for _ in range(4)]
    for values in _test_parameter_values(sde.params, rng):
        pvec = np.concatenate([p.flat(values[p.name]) for p in sde.params]) if sde.params else np.zeros(0)
        compared, agreed, worst = 0, False, (0.0, None, None, None)
        for k, x in enumerate(points):
            Dn, Gn = (v.full() for v in fun(0.37 * (k % 2), x, pvec))
            if not np.all(np.isfinite(Dn)):
                continue
            scale = max(np.abs(Dn).max(), 1e-300)
            if np.abs(Dn - Dn.T).max() > 1e-9 * scale:
                raise ValueError(f"SDE diffusion_matrix D of {sde.name!r} is not symmetric (at x = {x.round(3)})")
            if not (given_g and np.all(np.isfinite(Gn))):
                continue
            err = np.abs(Dn - Gn).max() / max(scale, np.abs(Gn).max())
            compared += 1
            if err <= 1e-8:
                agreed = True
                break
            if err > worst[0]:
                worst = (err, x, Dn, Gn)
        if compared and not agreed:
            err, x, Dn, Gn = worst
            at = ", ".join(f"{nm} = {_one_line(v)}" for nm, v in values.items())
            raise ValueError(
                f"SDE {sde.name!r}: diffusion_matrix D differs from g Q g^T at every test point "
                f"{'for the parameters ' + at + ' ' if values else ''}(relative difference up to {err:.3g}; at "
                f"x = {_one_line(x)}: D = {_one_line(Dn)}, g Q g^T = {_one_line(Gn)}); give one of them, or "
                f"both consistent"
            )


def _test_parameter_values(params: tuple, rng: np.random.Generator, draws: int = 3) -> list[dict]:
    """Parameter values to test a model at: the defaults (when every parameter has one), then
    `draws` sets in which each parameter is its default times a factor in [0.5, 2] (which
    keeps its sign, zeros and symmetry) or, without a default, that factor times the identity
    (a square matrix) or times ones (a factor is > 0: it respects `positive` and
    `nonnegative`)."""
    out = [{p.name: p.default for p in params}] if all(p.default is not None for p in params) else []
    for _ in range(draws):
        values = {}
        for p in params:
            c = rng.uniform(0.5, 2.0)
            if p.default is not None:
                values[p.name] = c * p.default
            elif len(p.shape) == 2 and p.shape[0] == p.shape[1]:
                values[p.name] = c * np.eye(p.shape[0])
            else:
                values[p.name] = c * np.ones(p.shape)
        out.append(values)
    return out


def _one_line(a) -> str:
    """A small array on one line, 4 significant digits (for messages)."""
    return np.array2string(np.asarray(a, float), precision=4, separator=", ", threshold=12).replace("\n", "")


# -- covariances -----------------------------------------------------------------------------
def check_covariance(S: np.ndarray, what: str, *, fix: str) -> None:
    r"""Raise a `ValueError` unless `S` is a finite, symmetric, positive semi-definite matrix.

    Parameters
    ----------
    S : array_like (m, m)
        The matrix.
    what : str
        What `S` is, for the message (e.g. `"initial covariance cov0"`).
    fix : str
        The fix the message proposes.

    Raises
    ------
    ValueError
        If `S` is not square, not finite, not symmetric or not positive semi-definite.

    Notes
    -----
    $S$ is symmetric when $\max|S - S^\top| \le \mathtt{SYMMETRY\_RTOL}\,\max|S|$ and positive
    semi-definite when $\lambda_{\min}(S) \ge -\mathtt{PSD\_EPS\_FACTOR}\;\varepsilon\,\max|S|\,m$
    ($\varepsilon$ the machine epsilon: the rounding of an eigen-decomposition at that
    scale), with `SYMMETRY_RTOL = 1e-10`, `PSD_EPS_FACTOR = 1e3`.
    """
    S = np.asarray(S, dtype=float)
    if S.ndim != 2 or S.shape[0] != S.shape[1]:
        raise ValueError(f"{what} must be a square matrix, got shape {S.shape}")
    bad = not_psd(S[None])
    if not bad:
        return
    if not np.all(np.isfinite(S)):
        raise ValueError(f"{what} has NaN or inf entries: {S}; {fix}")
    scale = max(np.max(np.abs(S)), np.finfo(float).tiny)
    asym = np.max(np.abs(S - S.T))
    if asym > SYMMETRY_RTOL * scale:
        raise ValueError(f"{what} is not symmetric (max |S - S^T| = {asym:.3g}); {fix}")
    lam = np.linalg.eigvalsh(0.5 * (S + S.T))
    raise ValueError(f"{what} is not positive semi-definite (smallest eigenvalue {lam[0]:.3g}); {fix}")


# -- sizes -----------------------------------------------------------------------------------
def positive_int(name: str, value, *, minimum: int = 1, fix: str = "") -> int:
    """A count checked: an `int` at least `minimum`.

    Parameters
    ----------
    name : str
        The argument's name, for the message.
    value : int
        The value passed. Bools and floats are refused: `samples=1e4` is a float, not a count.
    minimum : int
        The smallest value accepted.
    fix : str
        Appended to the message.

    Returns
    -------
    int

    Raises
    ------
    TypeError
        If `value` is not an integer (or is a bool).
    ValueError
        If `value < minimum`.
    """
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise TypeError(f"{name} must be an int >= {minimum}, got {value!r} ({type(value).__name__}){'; ' + fix if fix else ''}")
    if value < minimum:
        raise ValueError(f"{name} must be >= {minimum}, got {value}{'; ' + fix if fix else ''}")
    return int(value)


# -- memory ----------------------------------------------------------------------------------
def physical_memory() -> int | None:
    """Bytes of physical memory, or `None` where the platform does not say."""
    try:
        return int(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES"))
    except (ValueError, OSError, AttributeError):
        return None


#: The share of physical memory a run may plan to use when the caller sets no limit.
DEFAULT_MEMORY_FRACTION = 0.5


def check_memory(parts: Mapping[str, int], memory_limit, *, who: str, fix: str) -> None:
    """Raise a [`MemoryBudgetError`][casmom.checks.MemoryBudgetError] when a run's planned
    arrays exceed the memory limit.

    Parameters
    ----------
    parts : mapping of str to int
        Bytes per labelled part of the run (the message lists them).
    memory_limit : float or None
        Bytes; `None` means `DEFAULT_MEMORY_FRACTION` (one half) of physical memory (8 GiB
        assumed where the platform does not say).
    who : str
        The run, for the message.
    fix : str
        The fix the message proposes.

    Raises
    ------
    MemoryBudgetError
        If the sum of `parts` exceeds the limit.
    ValueError
        If `memory_limit` is not a positive number.
    """
    limit = memory_limit
    if limit is None:
        phys = physical_memory()
        limit = int(DEFAULT_MEMORY_FRACTION * (phys if phys is not None else 8 * 2**30))
    elif isinstance(limit, bool) or not isinstance(limit, (int, float, np.integer, np.floating)) or not limit > 0:
        raise ValueError(f"memory_limit must be a positive number of bytes, got {memory_limit!r}")
    total = sum(int(v) for v in parts.values())
    if total > limit:
        detail = ", ".join(f"{k}: {_size(v)}" for k, v in parts.items())
        raise MemoryBudgetError(
            f"{who} needs about {_size(total)} ({detail}) but memory_limit is {_size(limit)}; {fix}"
        )


class BuildBudgetError(ValueError):
    """A moment system whose estimated build time exceeds the build budget, raised before
    building it (a `ValueError`: the closure's order is too high for the model)."""


#: Seconds a moment system's build may be estimated to take when neither `build_budget=` nor
#: the environment variable `CASMOM_BUILD_BUDGET` says otherwise.
DEFAULT_BUILD_BUDGET = 60.0


def build_budget(value=None) -> float:
    """The build budget in seconds: `value` when given, else the environment variable
    `CASMOM_BUILD_BUDGET` (a number of seconds, or `inf` for no limit), else
    `DEFAULT_BUILD_BUDGET`.

    Raises
    ------
    ValueError
        If the value (or the variable) is not a number > 0.
    """
    if value is None:
        text = os.environ.get("CASMOM_BUILD_BUDGET")
        if text is None or not text.strip():
            return DEFAULT_BUILD_BUDGET
        try:
            value = float(text)
        except ValueError:
            value = math.nan
        if not value > 0:
            raise ValueError(f"the environment variable CASMOM_BUILD_BUDGET={text!r} must be a number of seconds > 0 "
                             f"(or inf: no limit)")
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)) or not value > 0:
        raise ValueError(f"build_budget must be a number of seconds > 0 (or math.inf: no limit), got {value!r}")
    return float(value)


def check_build_time(seconds: float, budget: float, *, who: str, fix: str) -> None:
    """Raise a [`BuildBudgetError`][casmom.checks.BuildBudgetError] when a build estimated at
    `seconds` exceeds `budget` (from [`build_budget`][casmom.checks.build_budget]).

    Parameters
    ----------
    seconds : float
        The estimated build time.
    budget : float
        The budget in seconds.
    who : str
        The build, for the message.
    fix : str
        The fix the message proposes (the largest order that fits).
    """
    if seconds > budget:
        raise BuildBudgetError(
            f"{who}: building it is estimated to take {seconds:.3g} s, more than the build budget of {budget:.3g} s; "
            f"{fix}; or raise the budget with make_system(..., build_budget=SECONDS) or the environment variable "
            f"CASMOM_BUILD_BUDGET=SECONDS (inf: no limit)"
        )


def _size(nbytes: float) -> str:
    return f"{nbytes / 2**30:.2f} GiB" if nbytes >= 2**30 else f"{nbytes / 2**20:.1f} MiB"
