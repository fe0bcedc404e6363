r"""The one home of every positive-semi-definiteness and realizability test: of one matrix
(an input), of a covariance trajectory (a solve's result, a sweep point), and of a closure's
moment matrix -- in numpy, as CasADi expressions inside a solve's call, and compiled.

All the fast tests are one recursion, the LDL^T pivots of
[`casmom.algebra.linalg.ldl_pivots`][casmom.algebra.linalg.ldl_pivots] on the lower entries of
a symmetric matrix, shifted by the integrator's own error:

| test | passes when | used by |
|---|---|---|
| `covariance_passes` | $S + \frac{\tau}{2} I \succ 0$, $\tau$ = `psd_tolerance`$(\lvert\operatorname{tr} S\rvert)$ | every output; sweeps |
| `first_not_psd` | $\lambda_{\min}(S) \ge -\tau$ (eigenvalues: the exact test) | where the fast test fails |
| `moment_matrix_passes` | $R + \operatorname{diag}(100\,\mathrm{atol} + 10^3\,\mathrm{rtol}\,N\,R_{ii}) \succ 0$ | a closure's `Realizability` |
| `realizable_np` | the same on $D^{-1/2} R D^{-1/2}$, by eigenvalues (the message's number) | the failure search |
| `not_psd`, `covariance_ok_sx` | finite, symmetric, $\lambda_{\min} \ge -10^3 \varepsilon \max\lvert S\rvert m$ | inputs ($\Sigma_0$, $Q$) |
| `first_outside_domain` | the closure's own `check_moments` (e.g. a positive mean) | every solve output |

The fast covariance test is sufficient for the exact one: rounding can flip it only where
$S + \frac\tau2 I$ is within rounding of singular, i.e. $\lambda_{\min} \approx -\tau/2$, which
the exact test ($< -\tau$) passes.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import casadi as ca
import numpy as np

from .algebra.linalg import all_positive, ldl_pivots

__all__ = [
    "SYMMETRY_RTOL", "PSD_EPS_FACTOR", "PSD_MAX_N", "NUMPY", "CASADI",
    "psd_tolerance", "not_psd", "all_positive_definite", "first_not_psd", "psd_failures",
    "lower_entries", "covariance_entries", "covariance_passes", "psd_fast", "covariance_ok_sx", "finite_sx",
    "selection_index", "moment_matrix_entries", "moment_matrix_passes", "realizable_sx", "realizable_np",
    "first_outside_domain",
]

#: A matrix S is accepted as symmetric when max|S - S^T| <= SYMMETRY_RTOL * max|S|, and as PSD
#: when its smallest eigenvalue is >= -PSD_EPS_FACTOR * eps * max|S| * n (rounding of an
#: eigen-decomposition of a PSD matrix of that scale).
SYMMETRY_RTOL = 1e-10
PSD_EPS_FACTOR = 1e3

#: Largest state dimension whose covariance test runs as an elementwise LDL^T inside a solve
#: (n^3/6 vector operations); larger ones go to the exact eigenvalue check.
PSD_MAX_N = 8


@dataclass(frozen=True)
class Ops:
    """The elementwise operations a test is written in: numpy arrays (a stack's entries, the
    rows of a packed trajectory) or CasADi MX/SX (inside a solve's Function)."""

    fmax: Callable
    fabs: Callable
    land: Callable
    one: object


NUMPY = Ops(np.maximum, np.abs, np.logical_and, True)
CASADI = Ops(ca.fmax, ca.fabs, ca.logic_and, 1)


def psd_tolerance(scale, atol: float, rtol: float, ops: Ops = NUMPY):
    r"""How negative an eigenvalue of an integrated covariance may be before it counts as a
    loss of positive semi-definiteness:

    $$
    \tau = 100\,\mathrm{atol} + 10^3\,\mathrm{rtol}\,|\lambda|_{\max},
    $$

    the integrator's own error at that scale.

    Parameters
    ----------
    scale : array_like
        $|\lambda|_{\max}$ (or a bound on it, such as the trace), per matrix.
    atol, rtol : float
        The integrator's tolerances.
    ops : Ops
        `NUMPY` (default) or `CASADI`.

    Returns
    -------
    $\tau$, the shape of `scale`.
    """
    return 100 * atol + 1e3 * rtol * ops.fmax(scale, 1e-300)


# -- inputs: one matrix or a stack, exact -----------------------------------------------------
def not_psd(S: np.ndarray) -> list[int]:
    """Indices of the matrices of a stack that are not finite, symmetric (within
    `SYMMETRY_RTOL`) and positive semi-definite (within `PSD_EPS_FACTOR` rounding): the test
    of [`casmom.checks.check_covariance`][casmom.checks.check_covariance], vectorized.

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


def finite_sx(v: ca.SX) -> ca.SX:
    """1 where every entry of ``v`` is finite (``x - x == 0`` fails for NaN and inf)."""
    v = ca.vec(v)
    ok = ca.SX(1)
    for i in range(v.numel()):
        ok = ca.logic_and(ok, (v[i] - v[i]) == 0)
    return ok


def lower_entries(S) -> list:
    """The lower entries ``a[i][j]`` (``i >= j``) of a square matrix (SX, DM, numpy)."""
    n = S.shape[0]
    return [[S[i, j] for j in range(i + 1)] for i in range(n)]


def covariance_ok_sx(S: ca.SX) -> ca.SX:
    """Sufficient, as an SX expression, for [`not_psd`][casmom.realizability.not_psd] to accept
    ``S`` (finite, symmetric within ``SYMMETRY_RTOL``, ``S + tol I`` positive definite with its
    rounding ``tol``): the start check of a solve (``Q(t0)``, ``cov0``) inside its one call."""
    n = S.shape[0]
    scale = ca.fmax(ca.mmax(ca.fabs(S)), np.finfo(float).tiny)
    asym = ca.mmax(ca.fabs(S - S.T))
    tol = PSD_EPS_FACTOR * np.finfo(float).eps * scale * n
    sym = 0.5 * (S + S.T) + tol * ca.SX.eye(n)
    pd = all_positive(ldl_pivots(lower_entries(sym), n), ca.logic_and, ca.SX(1))
    return ca.logic_and(ca.logic_and(finite_sx(S), asym <= SYMMETRY_RTOL * scale), pd)


# -- covariance trajectories ------------------------------------------------------------------
def all_positive_definite(a: np.ndarray) -> bool:
    r"""Whether every matrix of a stack `a (nt, n, n)` (symmetric) is positive definite: every
    LDL^T pivot positive (Sylvester's criterion), vectorized over the stack ($n^3/6$ array
    operations of length $n_t$, which for the small $n$ of moment systems beats $n_t$ LAPACK
    calls); `numpy.linalg.cholesky` on the stack for $n > 6$."""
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


def first_not_psd(cov: np.ndarray, atol: float, rtol: float) -> tuple[int, float] | None:
    r"""The first covariance of a trajectory that is not positive semi-definite within
    [`psd_tolerance`][casmom.realizability.psd_tolerance]: the exact test.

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
    # the fast test first (cov + tol/2 I positive definite; the trace bounds lambda_max of a
    # PSD matrix); eigenvalues only when that fails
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


def psd_failures(C: np.ndarray, atol: float, rtol: float) -> dict[int, tuple[int, float]]:
    """``{g: first_not_psd(C[g])}`` for the trajectories of a stack ``C (G, nt, n, n)`` that
    fail: the fast test once over the whole stack, each trajectory alone only when it fails."""
    G, nt, n, _ = C.shape
    if G == 0 or nt == 0 or n == 0:
        return {}
    flat = C.reshape(G * nt, n, n)
    tol = psd_tolerance(np.abs(np.einsum("tii->t", flat)), atol, rtol)
    if all_positive_definite(flat + (0.5 * tol)[:, None, None] * np.eye(n)):
        return {}
    return {g: bad for g in range(G) if (bad := first_not_psd(C[g], atol, rtol)) is not None}


def covariance_entries(M, cov_index: np.ndarray) -> list:
    """The lower entries ``a[i][j]`` (``i >= j``) of the covariance whose packed positions
    ``cov_index (n, n)`` selects from the rows of ``M (size, nt)`` (numpy, MX or SX): one
    matrix per column, no matrix built."""
    n = cov_index.shape[0]
    return [[M[int(cov_index[i, j]), :] for j in range(i + 1)] for i in range(n)]


def covariance_passes(a: list, n: int, atol: float, rtol: float, ops: Ops = NUMPY):
    r"""Per matrix (per element of the entries), 1 when $S + \frac{\tau}{2} I$ is positive
    definite with $\tau$ = [`psd_tolerance`][casmom.realizability.psd_tolerance] of
    $\lvert\operatorname{tr} S\rvert$, else 0 (NaN fails): the fast test, sufficient for
    [`first_not_psd`][casmom.realizability.first_not_psd] (module docstring).

    `a` holds the lower entries (`a[i][j]`, `i >= j`: [`covariance_entries`][casmom.realizability.covariance_entries]
    of a packed trajectory, or the entries of one SX matrix); `ops` the elementwise operations.
    """
    trace = a[0][0]
    for i in range(1, n):
        trace = trace + a[i][i]
    half = 0.5 * psd_tolerance(ops.fabs(trace), atol, rtol, ops)
    shifted = [[a[i][j] + half if i == j else a[i][j] for j in range(i + 1)] for i in range(n)]
    return all_positive(ldl_pivots(shifted, n), ops.land, ops.one)


def psd_fast(M: np.ndarray, cov_index: np.ndarray, atol: float, rtol: float) -> bool:
    """True when every covariance of the packed trajectory ``M (size, nt)`` passes
    [`covariance_passes`][casmom.realizability.covariance_passes] in numpy (False means "check
    exactly", also for ``n > PSD_MAX_N``)."""
    n = cov_index.shape[0]
    if n > PSD_MAX_N:
        return False
    with np.errstate(all="ignore"):  # a zero or NaN pivot makes later ones NaN: fails "> 0"
        return bool(np.all(covariance_passes(covariance_entries(M, cov_index), n, atol, rtol)))


# -- a closure's moment matrix ----------------------------------------------------------------
def realizability_shift(d, atol: float, rtol: float, N: int):
    """The diagonal shift of the normalized moment matrix below which a negative eigenvalue
    is the integrator's error, not the closure's: ``100 atol / d_i + 1e3 rtol N``."""
    return 100 * atol / d + 1e3 * rtol * N


def selection_index(fun: ca.Function, size: int) -> np.ndarray | None:
    """``index[i, j] = k`` when entry ``(i, j)`` of the moment matrix ``fun(m)`` is the packed
    moment ``m[k]``, ``-1`` for the constant 0 and ``-2`` for the constant 1; ``None`` when some
    entry is anything else (then the test runs on the matrix: [`realizable_sx`][casmom.realizability.realizable_sx])."""
    m = ca.SX.sym("m", size)
    R = fun(m)
    N = R.shape[0]
    where = {m[k].element_hash(): k for k in range(size)}
    index = np.empty((N, N), dtype=np.intp)
    for i in range(N):
        for j in range(N):
            e = R[i, j]
            if e.is_constant():
                v = float(ca.DM(e))
                if v not in (0.0, 1.0):
                    return None
                index[i, j] = -1 if v == 0.0 else -2
                continue
            k = where.get(e.element_hash()) if e.is_symbolic() else None
            if k is None:
                return None
            index[i, j] = k
    return index


def moment_matrix_entries(M, index: np.ndarray) -> list:
    """The lower entries of the moment matrix that ``index`` ([`selection_index`][casmom.realizability.selection_index])
    selects from the rows of ``M (size, nt)`` (numpy or MX), one matrix per column."""
    N = index.shape[0]

    def entry(i, j):
        k = index[i, j]
        return M[int(k), :] if k >= 0 else (0.0 if k == -1 else 1.0)

    return [[entry(i, j) for j in range(i + 1)] for i in range(N)]


def moment_matrix_passes(a: list, N: int, atol: float, rtol: float, ops: Ops = NUMPY):
    """Per matrix, 1 when every LDL^T pivot of ``R + diag(100 atol + 1e3 rtol N max(R_ii, tiny))``
    is positive: ``D^1/2 (S + shift) D^1/2`` of the normalized test of
    [`realizable_np`][casmom.realizability.realizable_np], the same criterion without dividing
    by the diagonal (the finiteness of every moment is the caller's)."""
    a = [list(row) for row in a]
    for j in range(N):
        a[j][j] = a[j][j] + (100 * atol + 1e3 * rtol * N * ops.fmax(a[j][j], 1e-300))
    return all_positive(ldl_pivots(a, N), ops.land, ops.one)


def realizable_rows(M: np.ndarray, index: np.ndarray, atol: float, rtol: float) -> np.ndarray:
    """Per output time of ``M (size, nt)`` (numpy): [`moment_matrix_passes`][casmom.realizability.moment_matrix_passes]
    and every moment finite."""
    N = index.shape[0]
    with np.errstate(all="ignore"):  # a zero or NaN pivot makes later ones NaN: caught by "> 0"
        ok = moment_matrix_passes(moment_matrix_entries(M, index), N, atol, rtol)
        ok = np.logical_and(ok, np.ones(M.shape[1], dtype=bool))
    return ok & np.isfinite(M).all(axis=0)


def realizable_sx(R: ca.SX, atol: float, rtol: float) -> ca.SX:
    """1 where the moment matrix ``R`` (SX) is PSD within the integrator's error: its diagonal
    not negative beyond it and ``D^-1/2 R D^-1/2 + shift`` positive definite (for moment
    matrices that are not a selection of tracked moments)."""
    N = R.shape[0]
    d = ca.diag(R)
    dp = ca.fmax(d, 1e-300)
    ok = finite_sx(R)
    for i in range(N):
        ok = ca.logic_and(ok, d[i] >= -(100 * atol + 1e3 * rtol * ca.fabs(d[i])))
    s = 1 / ca.sqrt(dp)
    S = R * ca.mtimes(s, s.T) + ca.diag(realizability_shift(dp, atol, rtol, N))
    return ca.logic_and(ok, all_positive(ldl_pivots(lower_entries(S), N), ca.logic_and, ca.SX(1)))


def realizable_np(R: np.ndarray, atol: float, rtol: float) -> tuple[np.ndarray, np.ndarray]:
    """Numpy twin of [`realizable_sx`][casmom.realizability.realizable_sx] over a stack
    ``R (k, N, N)``, by eigenvalues: per matrix whether it passes, and the smallest eigenvalue
    of ``D^-1/2 R D^-1/2`` (for the message)."""
    N = R.shape[-1]
    d = np.diagonal(R, axis1=1, axis2=2)
    finite = np.isfinite(R).all(axis=(1, 2))
    R = np.where(finite[:, None, None], R, 0.0)
    dp = np.maximum(d, 1e-300)
    s = 1 / np.sqrt(dp)
    S = R * s[:, :, None] * s[:, None, :]
    lam = np.linalg.eigvalsh(S)[:, 0]
    shifted = np.linalg.eigvalsh(S + np.einsum("ki,ij->kij", realizability_shift(dp, atol, rtol, N), np.eye(N)))[:, 0]
    ok = finite & (d >= -(100 * atol + 1e3 * rtol * np.abs(d))).all(axis=1) & (shifted > 0)
    return ok, np.where(finite, lam, np.nan)


# -- a closure's domain -------------------------------------------------------------------------
def first_outside_domain(closure, t, mean, cov) -> tuple[int, str] | None:
    """``(k, message)`` of the first output where the moments ``mean (nt, n)``, ``cov (nt, n, n)``
    leave the closure's domain (`Closure.check_moments`: a log-normal or gamma law needs a
    positive mean), or None.  The hook names the first such time for whole prefixes only, so
    its first failure is found by bisection (a dozen numpy calls)."""
    msg = closure.check_moments(t, mean, cov)
    if msg is None:
        return None
    lo, hi = 0, len(t)  # check_moments passes on t[:lo] and fails on t[:hi]
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if closure.check_moments(t[:mid], mean[:mid], cov[:mid]) is None:
            lo = mid
        else:
            hi = mid
    return hi - 1, closure.check_moments(t[:hi], mean[:hi], cov[:hi]) or msg
