r"""The finite state projection (Munsky & Khammash, J. Chem. Phys. 124, 044104 (2006)): the
master equation solved exactly on a box of molecule numbers.

The master equation $\dot p = A p$ on all states is restricted to the box
$B = \{x : 0 \le x_i \le b_i\}$ of $N = \prod_i (b_i + 1)$ states: $A_B$ keeps every
transition between two states of $B$ and every outflow from a state of $B$, so mass that
leaves $B$ is lost. Munsky & Khammash's theorem: with $p_B(t) = e^{A_B (t - t_0)} p_B(t_0)$,

$$
0 \le p_B(t) \le p(t)|_B, \qquad \lVert p(t)|_B - p_B(t)\rVert_1 = 1 - \textstyle\sum p_B(t) =: \varepsilon(t),
$$

so the *lost mass* $\varepsilon(t)$, which grows with $t$, bounds the error of every
probability, and $\varepsilon \to 0$ as the box grows. The outflow is collected per species
(one absorbing sink for each upper face $x_i > b_i$), which tells the automatic bounds where
to grow.

$e^{A_B \Delta t} p$ is `scipy.linalg.expm` of the dense generator for a box of up to
`DENSE_MAX_STATES` states, `scipy.sparse.linalg.expm_multiply` (Al-Mohy & Higham 2011: a
truncated Taylor series with scaling, error below double precision in the 1-norm) above, or
scipy's BDF on the sparse generator when that series would need too many products (a stiff
box); see `method`. the moments are those of the distribution on $B$ renormalized by its mass
$1 - \varepsilon$ (they differ from the true ones by the mass outside $B$, weighted by its
distance).
"""

from __future__ import annotations

import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from math import prod

import numpy as np

from ..checks import MemoryBudgetError, check_memory, check_time_grid
from ..montecarlo.lower import lower
from ..solution import MomentHistory
from ..status import Status
from ..versions import versions
from .ssa import check_counts, check_propensities

__all__ = ["FSPResult", "fsp", "FSP_TOL", "METHODS"]

#: Default bound on the lost mass at the last output time (the L1 error of the distribution).
FSP_TOL = 1e-6

#: The automatic box starts at max(2 x0_i, x0_i + 20) per species and grows a species' bound by
#: half while more than its share of `tol` leaves through that face, at most this many times.
MAX_GROWTH = 40

#: How `method="auto"` integrates: `"dense"` (scipy.linalg.expm of A h, one per distinct output
#: step, then a product per output: exact to rounding; O(N^3)) up to this many states; above,
#: `"expm_multiply"` (sparse, Al-Mohy & Higham: exact to rounding, but its cost grows like
#: ||A||_1 (t_end - t_0) matrix-vector products; the timings: benchmarks/README.md, "Thresholds") while
#: ||A||_1 (t_end - t_0) <= `STIFF_NORM`, else `"bdf"` (scipy's BDF on the sparse generator at
#: rtol `BDF_RTOL`, atol `BDF_ATOL`: an integration error of about 1e-9 in the 1-norm on the
#: Schloegl box, not covered by the lost-mass bound).
DENSE_MAX_STATES = 1000
STIFF_NORM = 1e5
BDF_RTOL, BDF_ATOL = 1e-10, 1e-16

#: The integration methods of `fsp` (`method=`).
METHODS = ("auto", "dense", "expm_multiply", "bdf")


@dataclass(frozen=True)
class FSPResult(MomentHistory):
    r"""The master equation's distribution on a box, at the output times.

    Attributes
    ----------
    t : numpy.ndarray (nt,)
        Output times.
    mean, cov : numpy.ndarray (nt, n), (nt, n, n)
        Moments of the box distribution renormalized by its mass.
    lost_mass : numpy.ndarray (nt,)
        $\varepsilon(t) = 1 - \sum_{x \in B} p_B(x, t)$: the 1-norm error of the
        distribution on the box, a bound on the error of every probability.
    lost_through : dict of str to numpy.ndarray (nt,)
        The part of `lost_mass` that left through each species' upper bound.
    bounds : tuple of int
        $b_i$, the box's upper bound per species (the box is $0 \le x_i \le b_i$).
    probabilities : numpy.ndarray (nt, N)
        $p_B$ at each output time, states in C order of the box (`distribution(k)` reshapes
        it to `(b_1 + 1, ..., b_n + 1)`).
    state_names : tuple of str
        The species.
    status, message
        `'success'`; the message says when the lost mass exceeds the tolerance (given bounds).
    meta : dict
        Method, tolerance, states, attempts of the automatic bounds, parameters, versions.
    """

    t: np.ndarray
    mean: np.ndarray
    cov: np.ndarray
    lost_mass: np.ndarray
    lost_through: Mapping[str, np.ndarray]
    bounds: tuple[int, ...]
    probabilities: np.ndarray
    state_names: tuple[str, ...]
    status: Status = Status.SUCCESS
    message: str = ""
    meta: Mapping[str, object] = field(default_factory=dict)

    @property
    def states(self) -> int:
        """$N$, the number of states of the box."""
        return int(self.probabilities.shape[1])

    def distribution(self, k: int) -> np.ndarray:
        """$p_B$ at output `k` as an array of shape `(b_1 + 1, ..., b_n + 1)`: entry `x` is
        the probability of the molecule numbers `x`."""
        return self.probabilities[k].reshape(tuple(b + 1 for b in self.bounds))

    def marginal(self, species: str) -> np.ndarray:
        """The marginal distribution of one species, `(nt, b_i + 1)`: entry `[k, m]` is
        $P(X_i(t_k) = m)$ (on the box)."""
        if species not in self.state_names:
            raise ValueError(f"marginal: unknown species {species!r}; species: {list(self.state_names)}")
        i = self.state_names.index(species)
        shape = tuple(b + 1 for b in self.bounds)
        p = self.probabilities.reshape((len(self.t), *shape))
        return p.sum(axis=tuple(1 + j for j in range(len(shape)) if j != i))

    def _central(self, beta, names, higher) -> np.ndarray:
        """`E[(X - mu)^beta]` of any order, from the distribution (what `raw_moment` sums: any
        `alpha`, no closure needed)."""
        x = _box_states(self.bounds)
        out = np.empty(len(self.t))
        for k in range(len(self.t)):
            mono = np.prod([(x[i] - self.mean[k, i]) ** b for i, b in enumerate(beta)], axis=0)
            out[k] = self.probabilities[k] @ mono / (1.0 - self.lost_mass[k])
        return out


def fsp(network, t, *, x0, bounds: Sequence[int] | None = None, params: Mapping[str, object] | None = None,
        tol: float = FSP_TOL, method: str = "auto", memory_limit: float | None = None) -> FSPResult:
    r"""The master equation's distribution on a box of molecule numbers (the module docstring).

    Parameters
    ----------
    network : ReactionNetwork
        The network.
    t : array_like (nt,)
        Output times, strictly increasing; the process starts at `t[0]`.
    x0 : array_like (n,)
        Initial molecule numbers (a deterministic start).
    bounds : sequence of int, optional
        $b_i \ge x_{0,i}$, the box's upper bound per species. Default: chosen automatically,
        starting from $\max(2 x_{0,i}, x_{0,i} + 20)$ and growing by half the bound of each
        species through whose face more than `tol / n` is lost, until the lost mass at the
        last time is at most `tol`.
    params : mapping, optional
        Parameter values (default: the network's defaults).
    tol : float
        Bound on the lost mass at the last output time, in (0, 0.1]. With given `bounds` a lost
        mass above it is warned about (and in `message`).
    method : str
        How $e^{A_B \Delta t} p$ is computed: `'dense'` (`scipy.linalg.expm`), `'expm_multiply'`
        (sparse), `'bdf'` (scipy's BDF on the sparse generator: for large stiff boxes; its
        integration error adds to the lost mass), or `'auto'` (see `DENSE_MAX_STATES`).
    memory_limit : float, optional
        Bytes the generator and the probabilities may take (default: half the physical memory).

    Returns
    -------
    FSPResult

    Raises
    ------
    ValueError
        A bad time grid, `x0`, bound or tolerance; a parameter value that breaks its
        declaration; a propensity that is negative or not finite at a state of the box, or
        that fires a reaction where it would make a count negative.
    MemoryBudgetError
        If the box (given, or grown automatically) would exceed `memory_limit`; the message
        gives its number of states.
    ImportError
        Without scipy (the `fsp` extra).
    """
    try:
        import scipy.integrate
        import scipy.linalg
        import scipy.sparse
        import scipy.sparse.linalg
    except ImportError as exc:  # pragma: no cover - scipy is in the test extras
        raise ImportError("network.fsp needs scipy: pip install 'casmom[fsp]' (or scipy itself)") from exc
    if method not in METHODS:
        raise ValueError(f"fsp: method must be one of {list(METHODS)}, got {method!r}")
    t = check_time_grid(t)
    n = network.n
    x0 = check_counts(x0, n)
    if isinstance(tol, bool) or not isinstance(tol, (int, float, np.floating)) or not 0 < tol <= 0.1:
        raise ValueError(f"fsp: tol (the lost mass allowed) must be a number in (0, 0.1], got {tol!r}")
    sde = network.cme()
    values = sde.resolve_params(params)
    pvec = sde.flat_params(values)
    prop = lower("propensities", [network.state, sde.param_vector], [network.propensities()])
    check_propensities(network, prop, x0[:, None], pvec, "at the initial state")
    auto = bounds is None
    box = _initial_bounds(x0) if auto else _check_bounds(bounds, x0, network.species)
    attempts = []
    for _ in range(MAX_GROWTH):
        dense_fits = _check_box_memory(box, len(network.reactions), len(t), memory_limit, auto, method)
        A, index0 = _generator(network, prop, pvec, box, x0, scipy.sparse)
        P, lost, through, used = _propagate(A, index0, t, n, method, scipy, dense_fits)
        attempts.append({"bounds": list(box), "states": prod(b + 1 for b in box), "lost_mass": float(lost.max()),
                         "method": used})
        if not auto or lost[-1] <= tol:
            break
        grow = [i for i in range(n) if through[i].max() > tol / n] or [int(np.argmax([v.max() for v in through]))]
        box = tuple(b + b // 2 + 1 if i in grow else b for i, b in enumerate(box))
    else:
        raise RuntimeError(f"fsp: the lost mass stayed above tol = {tol:g} after {MAX_GROWTH} doublings of the box "
                           f"(last {attempts[-1]}); the network may be explosive: pass bounds= or shorten t")
    message = ""
    if lost[-1] > tol:
        message = (f"the lost mass reaches {lost[-1]:.3g} at t = {t[-1]:g}, above tol = {tol:g}: the box {list(box)} "
                   f"is too small; raise the bounds of {[network.species[i] for i in range(n) if through[i][-1] > 0]} "
                   f"or pass bounds=None to grow them automatically")
        warnings.warn(f"fsp: {message}", stacklevel=3)
    mean, cov = _moments(P, box, lost)
    meta = {"method": f"finite state projection ({used})", "tol": float(tol), "states": P.shape[1],
            "bounds": list(box), "automatic_bounds": auto, "attempts": attempts, "x0": x0.tolist(),
            "params": {k: np.asarray(v).tolist() for k, v in values.items()}, "model": network.name,
            "versions": versions()}
    return FSPResult(t, mean, cov, lost, {sp_: through[i] for i, sp_ in enumerate(network.species)}, tuple(box), P,
                     tuple(network.species), message=message, meta=meta)


def _initial_bounds(x0: np.ndarray) -> tuple[int, ...]:
    return tuple(int(max(2 * v, v + 20)) for v in x0)


def _check_bounds(bounds, x0: np.ndarray, species) -> tuple[int, ...]:
    arr = np.asarray(bounds)
    if arr.shape != x0.shape or not np.issubdtype(arr.dtype, np.integer) or np.any(arr < x0):
        raise ValueError(f"fsp: bounds must be {len(x0)} integers b_i >= x0_i (the box 0 <= x_i <= b_i of species "
                         f"{list(species)}), got {bounds!r} for x0 = {x0.astype(int).tolist()}")
    return tuple(int(b) for b in arr)


def _box_states(box: Sequence[int]) -> np.ndarray:
    """`(n, N)` molecule numbers of the box's states, C order."""
    return np.indices(tuple(b + 1 for b in box)).reshape(len(box), -1).astype(float)


def _check_box_memory(box, R: int, nt: int, memory_limit, auto: bool, method: str) -> bool:
    """Raise `MemoryBudgetError` when the box's arrays exceed the budget; returns whether the
    dense method fits too (`method='auto'` uses it only then)."""
    N = prod(b + 1 for b in box)
    n = len(box)
    parts = {f"generator of the {N:,} states of the box {list(box)} ({R + 1} entries a state, built twice)":
                 2 * 16 * N * (R + 1),
             f"propensities and states ({R + n} x {N:,})": 8 * N * (R + n),
             f"probabilities at {nt} output times": 8 * nt * N,
             "work vectors": 8 * 6 * N}
    dense = {f"the dense generator and scipy.linalg.expm's work ({N + n:,}^2 x 8)": 8 * 8 * (N + n) ** 2}
    fix = (("the lost mass needs a larger box than the budget allows: pass tighter bounds=, a larger tol, a "
            "shorter t, or raise memory_limit") if auto else
           "pass smaller bounds= (or bounds=None to size the box to tol), fewer output times, or raise memory_limit")
    if method == "dense":
        check_memory(parts | dense, memory_limit, who="fsp", fix=fix + ", or method='expm_multiply'")
        return True
    check_memory(parts, memory_limit, who="fsp", fix=fix)
    if method != "auto" or N + n > DENSE_MAX_STATES:
        return False
    try:
        check_memory(parts | dense, memory_limit, who="fsp", fix=fix)
    except MemoryBudgetError:
        return False
    return True


def _generator(network, prop, pvec, box, x0, sp):
    r"""The sparse $(N + n) \times (N + n)$ generator of the box plus one absorbing sink per
    species' upper face, and the index of `x0`."""
    n, R = network.n, len(network.reactions)
    shape = tuple(b + 1 for b in box)
    N = prod(shape)
    x = _box_states(box)
    a = check_propensities(network, prop, x, pvec, "at a state of the FSP box")
    S = network.stoichiometry
    upper = np.asarray(box, dtype=float)[:, None]
    rows, cols, vals = [np.arange(N)], [np.arange(N)], [-a.sum(axis=0)]
    for r in range(R):
        fires = a[r] > 0
        y = x + S[:, r : r + 1]
        below = (y < 0).any(axis=0) & fires
        if below.any():
            j = int(np.flatnonzero(below)[0])
            state = dict(zip(network.species, x[:, j].astype(int).tolist(), strict=True))
            raise ValueError(
                f"reaction {network.reactions[r].label!r} fires at the state {state} (propensity {a[r, j]:g}) where "
                f"it would make a molecule number negative; its propensity must vanish there (mass action does)"
            )
        over = y > upper  # (n, N)
        inside = fires & ~over.any(axis=0)
        rows.append(np.ravel_multi_index(y[:, inside].astype(np.intp), shape))
        cols.append(np.flatnonzero(inside))
        vals.append(a[r, inside])
        out = fires & ~inside
        if out.any():  # to the sink of each face it crosses, shared equally
            share = a[r, out] / over[:, out].sum(axis=0)
            for i in range(n):
                hit = over[i, out]
                rows.append(np.full(int(hit.sum()), N + i))
                cols.append(np.flatnonzero(out)[hit])
                vals.append(share[hit])
    A = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(N + n, N + n))
    return A, int(np.ravel_multi_index(tuple(int(v) for v in x0), shape))


def _propagate(A, index0: int, t: np.ndarray, n: int, method: str, scipy, dense_fits: bool):
    """`p_B` at the output times `(nt, N)`, the lost mass `(nt,)`, the mass in each sink
    `[(nt,)] * n` and the method used (see `METHODS`)."""
    N = A.shape[0] - n
    v = np.zeros(N + n)
    v[index0] = 1.0
    steps = np.diff(t)
    uniform = bool(np.allclose(steps, steps[0], rtol=1e-12, atol=0.0))
    norm_t = float(abs(A).sum(axis=0).max()) * float(t[-1] - t[0])  # ||A||_1 (t_end - t_0)
    if method == "auto":
        distinct = 1 if uniform else len(np.unique(np.round(steps, 12)))
        if dense_fits and distinct <= 4:
            method = "dense"
        else:
            method = "expm_multiply" if norm_t <= STIFF_NORM else "bdf"
    V = np.empty((len(t), N + n))
    V[0] = v
    if method == "dense":
        cache: dict = {}
        dense = A.toarray()
        for k, h in enumerate(steps, start=1):
            key = round(float(h), 12)
            if key not in cache:
                cache[key] = scipy.linalg.expm(dense * float(h))
            V[k] = cache[key] @ V[k - 1]
    elif method == "expm_multiply":
        expm_multiply = scipy.sparse.linalg.expm_multiply
        trace = float(A.diagonal().sum())
        if uniform:  # its interval mode reuses the scaling and the norm estimates (2x on the dimer box)
            V = expm_multiply(A, v, start=float(t[0]), stop=float(t[-1]), num=len(t), endpoint=True, traceA=trace)
        else:
            for k, h in enumerate(steps, start=1):
                V[k] = expm_multiply(A * float(h), V[k - 1], traceA=trace * float(h))
    else:
        sol = scipy.integrate.solve_ivp(lambda _t, y: A @ y, (float(t[0]), float(t[-1])), v, method="BDF",
                                        jac=A.tocsc(), t_eval=t, rtol=BDF_RTOL, atol=BDF_ATOL)
        if not sol.success:
            raise RuntimeError(f"fsp: the BDF integration of the {N:,}-state master equation failed: {sol.message}")
        V = sol.y.T
    sinks = V[:, N:]
    lost = sinks.sum(axis=1)  # = 1 - sum(P) but without its cancellation: a lost mass of 1e-12 is resolved
    return V[:, :N], lost, [sinks[:, i].copy() for i in range(n)], method


def _moments(P: np.ndarray, box, lost: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    x = _box_states(box)  # (n, N)
    w = P / np.maximum(1.0 - lost, 1e-300)[:, None]
    mean = w @ x.T
    cov = np.empty((len(P), len(box), len(box)))
    for k in range(len(P)):  # about the mean: E[x x^T] - mu mu^T would cancel digits at large counts
        d = x - mean[k][:, None]
        cov[k] = (d * w[k]) @ d.T
    return mean, 0.5 * (cov + cov.transpose(0, 2, 1))

