"""The one version of each input and result check: time grids, covariances (one matrix, a
stack, a trajectory), positive integers, the memory and build-time budgets, and the cause of a
CVODES failure.

Every entry point (`propagate`, `sweep`, `monte_carlo`, the CLI, the C export) calls these,
so a check and its message are written once.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping

import numpy as np

from .algebra.linalg import all_positive, ldl_pivots

__all__ = [
    "MemoryBudgetError",
    "check_time_grid",
    "check_covariance",
    "not_psd",
    "all_positive_definite",
    "first_not_psd",
    "psd_tolerance",
    "positive_int",
    "physical_memory",
    "check_memory",
    "BuildBudgetError",
    "DEFAULT_BUILD_BUDGET",
    "build_budget",
    "check_build_time",
    "cvodes_failure_cause",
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


# -- covariances -----------------------------------------------------------------------------
#: A matrix S is accepted as symmetric when max|S - S^T| <= SYMMETRY_RTOL * max|S|, and as PSD
#: when its smallest eigenvalue is >= -PSD_EPS_FACTOR * eps * max|S| * n (rounding of an
#: eigen-decomposition of a PSD matrix of that scale).
SYMMETRY_RTOL = 1e-10
PSD_EPS_FACTOR = 1e3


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


def not_psd(S: np.ndarray) -> list[int]:
    """Indices of the matrices of a stack that [`check_covariance`][casmom.checks.check_covariance]
    rejects (the same tests, vectorized over the stack).

    Parameters
    ----------
    S : numpy.ndarray (N, m, m)
        The stack of matrices.

    Returns
    -------
    list of int
        The indices of the rejected matrices, in increasing order (empty when all pass).
    """
    S = np.asarray(S, dtype=float)
    if S.shape[0] == 0 or S.shape[1] == 0:
        return []
    finite = np.isfinite(S).all(axis=(1, 2))
    Sf = np.where(finite[:, None, None], S, 0.0)
    scale = np.maximum(np.abs(Sf).max(axis=(1, 2)), np.finfo(float).tiny)
    asym = np.abs(Sf - Sf.transpose(0, 2, 1)).max(axis=(1, 2))
    lam = np.linalg.eigvalsh(0.5 * (Sf + Sf.transpose(0, 2, 1)))[:, 0]
    bad = ~finite | (asym > SYMMETRY_RTOL * scale) | (lam < -PSD_EPS_FACTOR * np.finfo(float).eps * scale * S.shape[1])
    return [int(j) for j in np.flatnonzero(bad)]


def all_positive_definite(a: np.ndarray) -> bool:
    r"""Whether every matrix of a stack is positive definite.

    Parameters
    ----------
    a : numpy.ndarray (nt, n, n)
        The stack (symmetric matrices).

    Returns
    -------
    bool
        `True` iff every Cholesky factorization succeeds.

    Notes
    -----
    Every LDL^T pivot positive (:func:`casmom.algebra.linalg.ldl_pivots`, Sylvester's
    criterion), vectorized over the stack ($n^3/6$ array operations of length $n_t$), which
    for the small $n$ of moment systems beats $n_t$ separate LAPACK calls several times over;
    for $n > 6$ it calls `numpy.linalg.cholesky` on the stack.
    """
    nt, n, _ = a.shape
    if n > 6:
        try:
            np.linalg.cholesky(a)
            return True
        except np.linalg.LinAlgError:
            return False
    with np.errstate(all="ignore"):  # a zero or NaN pivot makes later ones NaN: fails "> 0"
        pivots = ldl_pivots([[a[:, i, j] for j in range(i + 1)] for i in range(n)], n)
        return bool(all_positive(pivots, np.logical_and, True).all())


def psd_tolerance(scale: np.ndarray, atol: float, rtol: float) -> np.ndarray:
    r"""How negative an eigenvalue of an integrated covariance may be before it counts as a
    loss of positive semi-definiteness:

    $$
    \tau = 100\,\mathrm{atol} + 10^3\,\mathrm{rtol}\,|\lambda|_{\max},
    $$

    the integrator's own error at that scale.

    Parameters
    ----------
    scale : numpy.ndarray
        $|\lambda|_{\max}$ (or a bound on it, such as the trace), per matrix.
    atol, rtol : float
        The integrator's tolerances.

    Returns
    -------
    numpy.ndarray
        $\tau$, the shape of `scale`.
    """
    return 100 * atol + 1e3 * rtol * np.maximum(scale, 1e-300)


def first_not_psd(cov: np.ndarray, atol: float, rtol: float) -> tuple[int, float] | None:
    r"""The first covariance of a trajectory that is not positive semi-definite within
    [`psd_tolerance`][casmom.checks.psd_tolerance].

    Parameters
    ----------
    cov : numpy.ndarray (nt, n, n)
        The covariance trajectory.
    atol, rtol : float
        The integrator's tolerances.

    Returns
    -------
    tuple of (int, float) or None
        The first index $k$ with $\lambda_{\min}(P_k) < -\tau_k$ and that eigenvalue (NaN for a
        non-finite matrix); `None` when every one passes.
    """
    n = cov.shape[-1]
    if cov.shape[0] == 0 or n == 0:
        return None
    # Fast path: cov + tol/2 I is positive definite iff no eigenvalue is below -tol/2 (the
    # trace bounds lambda_max of a PSD matrix); eigenvalues only when that fails.
    tol = psd_tolerance(np.abs(np.einsum("tii->t", cov)), atol, rtol)
    if np.all(np.isfinite(cov)) and all_positive_definite(cov + (0.5 * tol)[:, None, None] * np.eye(n)):
        return None
    finite = np.isfinite(cov).all(axis=(1, 2))
    if not finite.all():
        k = int(np.flatnonzero(~finite)[0])
        return k, float("nan")
    lam = np.linalg.eigvalsh(cov)
    tol = psd_tolerance(np.abs(lam).max(axis=1), atol, rtol)
    bad = np.flatnonzero(lam[:, 0] < -tol)
    if bad.size == 0:
        return None
    return int(bad[0]), float(lam[bad[0], 0])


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


# -- integrator failures ---------------------------------------------------------------------
def cvodes_failure_cause(casadi_msg: str, *, rtol: float, atol: float, max_num_steps: int,
                         last: np.ndarray | None = None) -> str:
    """The likely cause of a CVODES failure: the one diagnosis used by
    [`propagate`][casmom.propagate.propagate] and [`sweep`][casmom.sweep.sweep].

    Parameters
    ----------
    casadi_msg : str
        CasADi's error message.
    rtol, atol : float
        The tolerances of the failed solve.
    max_num_steps : int
        Its step limit.
    last : numpy.ndarray, optional
        The last moments reached, when known: non-finite or above $10^{12}$ in magnitude
        means the moments grow without bound.

    Returns
    -------
    str
        One sentence: the cause and the fix.
    """
    if last is not None and (not np.all(np.isfinite(last)) or np.max(np.abs(last)) > 1e12):
        return "the moments grow without bound (finite escape of the closed moment ODE, or a model singularity)"
    said = casadi_msg.lower().replace("_", " ")
    if "max num steps" in said or "mxstep" in said or "too much work" in said:
        return (
            f"max_num_steps={max_num_steps} was reached before the next output time: the moments may be "
            f"growing without bound (finite escape), or the problem is stiff (try Cvodes(method='bdf')); "
            f"otherwise raise Cvodes(max_num_steps=...)"
        )
    if "conv failure" in said or "err failure" in said:
        return "the moment ODE is too stiff or grows without bound at these parameters"
    return (
        f"the tolerances (rtol={rtol:g}, atol={atol:g}) may be too tight for the scale of the moments, "
        f"or the model is singular there"
    )
