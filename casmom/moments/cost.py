r"""What building a moment system will cost, estimated before it is built.

Building a cumulant-neglect system ([`CumulantSystem`][casmom.moments.CumulantSystem]) does
two kinds of work, both counted here from the drift $f$ and $D = g Q g^\top$ alone:

1. The equation of the mean and of every tracked central moment $c_\alpha$,
   $2 \le |\alpha| \le K$: the generator applied to $z^\alpha$ ($z = x - \mu$), expanded in
   $z$ node by node of its expression graph, which holds a product chain of $|\alpha|$ factors
   per term of $z^{\alpha - e_i} f_i(\mu + z)$ and of $z^{\alpha - e_i - e_j} D_{ij}(\mu + z)$.
   With $S(p) = \sum_{x^\beta \in p} \prod_k (\beta_k + 1)$ the monomials of $p(\mu + z)$ in
   $z$ and $N_k = \binom{n + k - 1}{n - 1}$ the multi-indices of order $k$ (those with
   $\alpha_i \ge 1$ number $N_{k-1}$; with $\alpha - e_i - e_j \ge 0$, $N_{k-2}$):
   $T_{\text{eq}} = \sum_i S(f_i) + \sum_{k=2}^{K} k \big( N_{k-1} \sum_i S(f_i) + N_{k-2} \sum_{i,j}
   S(D_{ij}) \big)$, and, whatever the model, the generator's derivatives of the chain itself, one per factor
   and equation: $T_{\text{chain}} = \sum_{k=1}^{K} k N_k$.

2. Where the hierarchy does not close by itself (a drift of degree $d_f \ge 2$ or a $D$ of
   degree $d_D \ge 3$, or an invariant's fourth moment above $K$), the moments above $K$ the
   equations need, written in the tracked ones by the cumulant recursion, which for an index
   $\beta$ sums over the $\prod_k (\beta_k + 1)$ indices below it; over every $|\beta| \le K'$
   that is the number of pairs $\gamma + \delta = \beta$, i.e. of multi-indices of length
   $2n$ and order $\le K'$: $T_{\text{neglect}} = \binom{2n + K'}{2n}$ with
   $K' = \max\big(K + \max(d_f - 1, d_D - 2),\ 4 \deg U\big)$.

The estimate is $t = c_0 + c_{\text{chain}} T_{\text{chain}} + c_{\text{eq}} T_{\text{eq}}
+ c_{\text{neglect}} T_{\text{neglect}}$ seconds, the coefficients
`BUILD_COST` fitted to measured builds by
`benchmarks/calibrate_build_cost.py` (results in `benchmarks/results/build_cost.json`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import casadi as ca

from ..algebra.hierarchy import expand

__all__ = ["BUILD_COST", "BuildCost", "cumulant_build_cost", "largest_order_within"]

#: Seconds of a cumulant system's build: `(c0, c_chain, c_eq, c_neglect)`, per build and per
#: unit of `T_chain`, `T_eq` and `T_neglect` (module docstring), in CPU seconds of one core.
#: Fitted by `benchmarks/calibrate_build_cost.py` (non-negative least squares on the relative
#: error) to 66 builds of 12 models (Ornstein-Uhlenbeck n = 1, 2, 3 up to K = 240, 48, 20 and
#: n = 8, 16 at K <= 6; the rigid body up to K = 18; cubic, Duffing; Lorenz-96-type n = 4 .. 24),
#: 0.02 s .. 26 s CPU on the project's shared 2-core x86_64 machine. In the run recorded in
#: `benchmarks/results/build_cost.json` every build of a second or more took 0.7 .. 2.4 times
#: this estimate but one (n = 16 at K = 2: 1.3 s for 0.2 s, the base system's own cost); the
#: same build's CPU time varies up to 2x between runs there (other jobs share the caches), so
#: read the estimate as good to a factor 2. A loaded machine's wall time is longer still.
BUILD_COST = (0.011, 2.8e-4, 7.2e-6, 1.1e-5)


@dataclass(frozen=True)
class BuildCost:
    """The counts of a cumulant system's build (module docstring) and the estimated seconds.

    Attributes
    ----------
    order : int
        The cumulant order $K$.
    moments : int
        The size of the moment state (mean, covariance, invariants, central moments 3..K).
    chain_terms : int
        $T_{\\text{chain}}$.
    equation_terms : int
        $T_{\\text{eq}}$.
    neglect_terms : int
        $T_{\\text{neglect}}$ (0 when the hierarchy closes by itself).
    seconds : float
        The estimated build time.
    """

    order: int
    moments: int
    chain_terms: int
    equation_terms: int
    neglect_terms: int
    seconds: float


def _shifted_monomials(poly) -> int:
    """$S(p)$: the monomials of $p(\\mu + z)$ in $z$ (an upper bound: none cancel)."""
    return sum(math.prod(b + 1 for b in beta) for beta in poly)


def _degree(poly) -> int:
    return max((sum(beta) for beta in poly), default=0)


def _polynomials(sde):
    """`(S(f) summed, S(D) summed, degree of f, degree of D, largest invariant degree)`, or
    None when a part is not a polynomial in the state (the cumulant closure then refuses
    the model with its own message, or expands it first: nothing to estimate here)."""
    x = sde.state
    f = expand(sde.drift, x)
    D = expand(ca.vec(sde.diffusion_matrix), x)
    U = [expand(u, x)[0] for u in sde.invariants.values()]
    if any(p is None for p in (*f, *D, *U)):
        return None
    return (sum(_shifted_monomials(p) for p in f), sum(_shifted_monomials(p) for p in D),
            max((_degree(p) for p in f), default=0), max((_degree(p) for p in D), default=0),
            max((_degree(p) for p in U), default=0))


def cumulant_build_cost(sde, order: int, *, coefficients: tuple[float, ...] = BUILD_COST,
                        _parts=None) -> BuildCost | None:
    r"""The estimated cost of building the cumulant system of `order` $K$ for `sde`, counted
    from its drift and diffusion before anything is built (module docstring).

    Parameters
    ----------
    sde : SDE
        The model.
    order : int
        $K \ge 2$.
    coefficients : tuple of float
        $(c_0, c_{\text{chain}}, c_{\text{eq}}, c_{\text{neglect}})$, default
        `BUILD_COST`.

    Returns
    -------
    BuildCost or None
        None for a model that is not polynomial in the state (or has derived outputs):
        no estimate.

    Examples
    --------
    >>> from casmom.models import ornstein_uhlenbeck
    >>> c = cumulant_build_cost(ornstein_uhlenbeck(2), 4)
    >>> c.moments, c.neglect_terms  # a linear model: the hierarchy closes by itself
    (14, 0)
    """
    parts = _polynomials(sde) if _parts is None else _parts
    if parts is None or sde.derived:
        return None
    s_f, s_d, d_f, d_d, d_u = parts
    n, K = sde.n, int(order)

    # closed forms of the sums over k (module docstring), so that a huge K costs no loop:
    # sum_{k<=K} N_k = C(n+K, n) - 1 and sum_{k<=K} k N_k = n C(n+K, n+1)
    def upto(k: int) -> int:  # sum of N_j, j = 0..k
        return math.comb(n + k, n) if k >= 0 else 0

    def weighted(k: int) -> int:  # sum of j N_j, j = 0..k
        return n * math.comb(n + k, n + 1) if k >= 0 else 0

    chain = weighted(K)
    eq = s_f + (weighted(K - 1) + upto(K - 1) - 1) * s_f + (weighted(K - 2) + 2 * upto(K - 2)) * s_d
    above = max(K + max(d_f - 1, d_d - 2), 4 * d_u)
    neglect = math.comb(2 * n + above, 2 * n) if above > K else 0
    moments = upto(K) - 1 + 2 * len(sde.invariants)
    c0, c_chain, c_eq, c_neg = coefficients
    try:
        seconds = c0 + c_chain * chain + c_eq * eq + c_neg * neglect
    except OverflowError:  # counts beyond a float: no build of that size ever ends
        seconds = math.inf
    return BuildCost(K, moments, chain, eq, neglect, seconds)


def largest_order_within(sde, seconds: float, *, coefficients: tuple[float, ...] = BUILD_COST,
                         upto: int | None = None) -> int | None:
    """The largest cumulant order $K \\ge 2$ whose estimated build fits in `seconds` (below
    `upto` when given), or None when not even $K = 2$ does (or the model is not polynomial).

    Examples
    --------
    >>> from casmom.models import rigid_body
    >>> largest_order_within(rigid_body(), 1e9, upto=12)
    11
    """
    parts = _polynomials(sde)
    best = None
    K = 2
    while upto is None or K < upto:
        cost = cumulant_build_cost(sde, K, coefficients=coefficients, _parts=parts)
        if cost is None or cost.seconds > seconds:
            break
        best, K = K, K + 1
    return best
