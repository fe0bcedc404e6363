r"""The moment hierarchy: multi-indices, moments $\leftrightarrow$ cumulants, polynomials in a multi-index basis.

**Multi-indices.** A moment of $X \in \mathbb{R}^n$ is labelled by $\alpha \in \mathbb{N}^n$:
$\mathbb{E}[X^\alpha] = \mathbb{E}[\prod_i X_i^{\alpha_i}]$, of order $|\alpha| = \sum_i \alpha_i$.
`multi_indices` lists those of one order in a fixed graded order.

**Moments and cumulants (the exponential formula).** The moment generating function is the
exponential of the cumulant generating function, $\mathbb{E}[e^{s \cdot X}] = e^{K(s)}$.
Expanding both sides gives the set-partition formula

$$
\mathbb{E}[X_{i_1} \cdots X_{i_k}] = \sum_{\pi \in \Pi(\{1..k\})}\ \prod_{B \in \pi} \kappa(X_{i_b} : b \in B)
$$

(`moment_by_partitions`, $\mathrm{Bell}(k)$ terms: the definition, used to check the rest).
Differentiating $M = e^K$ once, $\partial_j M = M\,\partial_j K$, groups the partitions by the
block that holds one copy of index $j$ and gives the recursion that this module evaluates:

$$
m_\alpha = \sum_{\gamma \le \alpha - e_j} \binom{\alpha - e_j}{\gamma}\,
\kappa_{\gamma + e_j}\, m_{\alpha - e_j - \gamma},
\qquad \binom{a}{g} = \prod_i \binom{a_i}{g_i},
$$

with $j$ the first index with $\alpha_j > 0$ (`split_terms`, memoized). Read backwards, the
same recursion gives the cumulants from the moments. Because cumulants of order $\ge 2$ do
not depend on the mean, the identical formulas hold for *central* moments
$c_\alpha = \mathbb{E}[(X - \mu)^\alpha]$ with $\kappa_{e_i} = 0$.

**Cumulant neglect of order $K$.** `CumulantNeglect` takes the moments of orders $1..K$ (raw,
or central with the first-order ones zero), computes the cumulants up to $K$ from them, sets
every cumulant above $K$ to zero, and returns every higher moment from the recursion.
Values may be floats or CasADi `SX`: only `+` and `*` are used, and exact zeros are skipped
so that symbolic expressions stay small.

**Polynomials.** `expand` writes a CasADi expression $p(x)$ as a polynomial in
$z = x - \text{centre}$, `{beta: coefficient}`, by walking the expression graph, so that
$\mathbb{E}[p(X)] = \sum_\beta p_\beta\, \mathbb{E}[(X - \text{centre})^\beta]$ can be closed
moment by moment.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping
from functools import cache
from math import comb, prod

import casadi as ca

from .sxgraph import Instruction, evaluate, sx_function

__all__ = [
    "MultiIndex",
    "multi_indices",
    "multi_indices_upto",
    "unit",
    "order",
    "split_terms",
    "set_partitions",
    "moment_by_partitions",
    "moments_from_cumulants",
    "cumulants_from_moments",
    "CumulantNeglect",
    "Poly",
    "expand",
    "poly_mul",
    "poly_add",
    "monomial_label",
    "sx_add",
    "sx_mul",
    "sx_sub",
]

MultiIndex = tuple[int, ...]
Poly = dict[MultiIndex, ca.SX]


# -- multi-index bookkeeping -------------------------------------------------------------
def order(alpha: MultiIndex) -> int:
    """`|alpha| = sum_i alpha_i`."""
    return sum(alpha)


def unit(n: int, i: int) -> MultiIndex:
    """`e_i` in `N^n`."""
    return tuple(1 if k == i else 0 for k in range(n))


@cache
def multi_indices(n: int, k: int) -> tuple[MultiIndex, ...]:
    """All `alpha in N^n` with `|alpha| = k`, in decreasing lexicographic order
    (`(k,0,..), (k-1,1,0,..), ...`); there are `binom(n + k - 1, k)` of them."""
    if n < 1 or k < 0:
        raise ValueError(f"multi_indices needs n >= 1 and k >= 0, got n={n!r}, k={k!r}")
    if n == 1:
        return ((k,),)
    out = []
    for a in range(k, -1, -1):
        out += [(a, *rest) for rest in multi_indices(n - 1, k - a)]
    return tuple(out)


def multi_indices_upto(n: int, kmax: int, kmin: int = 0) -> tuple[MultiIndex, ...]:
    """All multi-indices of orders `kmin..kmax`, graded."""
    return tuple(a for k in range(kmin, kmax + 1) for a in multi_indices(n, k))


@cache
def split_terms(alpha: MultiIndex) -> tuple[tuple[int, MultiIndex, MultiIndex], ...]:
    r"""The terms of the moment/cumulant recursion for $\alpha$:
    $\big(\binom{\alpha - e_j}{\gamma},\ \text{block} = \gamma + e_j,\ \text{rest} = \alpha - e_j - \gamma\big)$.

    See the module docstring; $j$ is the first non-zero index; the term with rest $= 0$ (the
    block is $\alpha$ itself) comes last.

    A pure function of a tuple of ints, memoized: every moment system, every order and every
    state dimension reuses it.
    """
    j = next((i for i, a in enumerate(alpha) if a > 0), None)
    if j is None:
        return ()
    a = list(alpha)
    a[j] -= 1
    terms = []
    for gamma in _below(tuple(a)):
        coef = prod(comb(ai, gi) for ai, gi in zip(a, gamma, strict=True))
        block = list(gamma)
        block[j] += 1
        rest = tuple(ai - gi for ai, gi in zip(a, gamma, strict=True))
        terms.append((coef, tuple(block), rest))
    terms.sort(key=lambda term: -order(term[2]))
    return tuple(terms)


def _below(a: MultiIndex) -> Iterable[MultiIndex]:
    """Every `gamma` with `0 <= gamma <= a` component-wise."""
    if not a:
        yield ()
        return
    for g0 in range(a[0] + 1):
        for rest in _below(a[1:]):
            yield (g0, *rest)


@cache
def set_partitions(k: int) -> tuple[tuple[tuple[int, ...], ...], ...]:
    """All set partitions of `{0, ..., k-1}` (Bell(k) of them), each a tuple of blocks."""
    if k == 0:
        return ((),)
    out = []
    for part in set_partitions(k - 1):
        # Element k-1 joins one of the existing blocks, or starts its own.
        for b in range(len(part)):
            out.append(part[:b] + (part[b] + (k - 1,),) + part[b + 1 :])
        out.append(part + ((k - 1,),))
    return tuple(out)


def moment_by_partitions(kappa: Callable[[MultiIndex], float], alpha: MultiIndex) -> float:
    r"""$\mathbb{E}[X^\alpha]$ straight from the set-partition formula $\sum_\pi \prod_{B \in \pi} \kappa(B)$,
    with `kappa` a function of a multi-index.

    Exponential cost ($\mathrm{Bell}(|\alpha|)$ terms): the definition, kept as an independent
    check of the recursion.
    """
    n = len(alpha)
    labels = [i for i, a in enumerate(alpha) for _ in range(a)]
    total = 0.0
    for part in set_partitions(len(labels)):
        term = 1.0
        for block in part:
            beta = [0] * n
            for b in block:
                beta[labels[b]] += 1
            term *= kappa(tuple(beta))
        total += term
    return total


# -- the recursion, on any values supporting + and * ---------------------------------------
def _is_zero(v) -> bool:
    if isinstance(v, (int, float)):
        return v == 0
    return isinstance(v, ca.SX) and v.is_zero()


# Scalar arithmetic on SX from Python: CasADi's overloaded ``*`` and ``+`` go through SWIG's
# overload dispatch, several times slower than ``SX.binary`` for the same node (the same
# simplifications apply: ``SXElem::binary`` either way).  The hierarchy and the polynomial products make one
# call per term, so every term of every cumulant build goes through these two.
_OP_MUL, _OP_ADD, _OP_SUB = ca.OP_MUL, ca.OP_ADD, ca.OP_SUB


def _as_sx(v):
    return v if type(v) is ca.SX else ca.SX(v)


def sx_mul(a, b):
    """``a * b`` for scalars (SX or numbers): one ``SX.binary`` node when either is SX."""
    if type(a) is ca.SX or type(b) is ca.SX:
        return ca.SX.binary(_OP_MUL, _as_sx(a), _as_sx(b))
    return a * b


def sx_add(a, b):
    """``a + b`` for scalars (SX or numbers): one ``SX.binary`` node when either is SX."""
    if type(a) is ca.SX or type(b) is ca.SX:
        return ca.SX.binary(_OP_ADD, _as_sx(a), _as_sx(b))
    return a + b


def sx_sub(a, b):
    """``a - b`` for scalars (SX or numbers): one ``SX.binary`` node when either is SX."""
    if type(a) is ca.SX or type(b) is ca.SX:
        return ca.SX.binary(_OP_SUB, _as_sx(a), _as_sx(b))
    return a - b


def _term(coef: int, k, m):
    """``coef * k * m`` (no multiplication by a unit coefficient)."""
    return sx_mul(k, m) if coef == 1 else sx_mul(sx_mul(coef, k), m)


def moments_from_cumulants(kappa: Mapping[MultiIndex, object], alpha: MultiIndex, memo: dict | None = None):
    """`E[X^alpha]` from the cumulants `kappa` (a mapping; missing entries are zero) by the
    recursion of the module docstring.  Gives raw moments from all cumulants, or central moments
    when the first-order cumulants are absent or zero.  `memo` (a dict, filled in place)
    shares the intermediate moments between calls on the same cumulants."""
    memo = {} if memo is None else memo
    return _moment(alpha, lambda b: kappa.get(b, 0), memo)


def _moment(alpha: MultiIndex, kap: Callable[[MultiIndex], object], memo: dict):
    if alpha in memo:
        return memo[alpha]
    if order(alpha) == 0:
        return 1
    total = 0
    for coef, block, rest in split_terms(alpha):
        k = kap(block)
        if _is_zero(k):
            continue
        m = _moment(rest, kap, memo)
        if _is_zero(m):
            continue
        total = sx_add(total, _term(coef, k, m))
    memo[alpha] = total
    return total


def cumulants_from_moments(moments: Mapping[MultiIndex, object], alpha: MultiIndex, memo: dict | None = None):
    r"""The cumulant $\kappa_\alpha$ from the moments of orders $1..|\alpha|$, inverting the recursion.

    $$
    \kappa_\alpha = m_\alpha - \sum_{\text{rest} \ne 0} \binom{\alpha - e_j}{\gamma}\,
    \kappa_{\gamma + e_j}\, m_{\text{rest}}
    $$

    The moments are raw, or central (first-order entries zero or absent). `memo` (a dict,
    filled in place) shares the lower cumulants between calls.
    """
    memo = {} if memo is None else memo

    def kap(a: MultiIndex):
        if a in memo:
            return memo[a]
        total = moments.get(a, 0)
        for coef, block, rest in split_terms(a):
            if order(rest) == 0:
                continue
            m = moments.get(rest, 0)
            if _is_zero(m):
                continue
            k = kap(block)
            if _is_zero(k):
                continue
            total = sx_sub(total, _term(coef, k, m))
        memo[a] = total
        return total

    return kap(alpha)


class CumulantNeglect:
    r"""The distribution whose moments up to order $K$ are `tracked` and whose cumulants above $K$ vanish.

    `moment` gives a moment of any order, `cumulant` a cumulant of any order.

    `tracked` maps every multi-index of order $1..K$ to a value (float or SX); absent entries
    count as zero, which is how central moments (first order zero) are passed. Moments up to $K$
    are returned as given; above $K$ they come from the recursion with $\kappa_\beta = 0$ for
    $|\beta| > K$. Every value is computed once (memoized on the object).
    """

    def __init__(self, n: int, K: int, tracked: Mapping[MultiIndex, object]):
        if not (isinstance(K, int) and K >= 1):
            raise ValueError(f"CumulantNeglect needs an integer order K >= 1, got {K!r}")
        bad = [a for a in tracked if len(a) != n or not 1 <= order(a) <= K]
        if bad:
            raise ValueError(
                f"CumulantNeglect(n={n}, K={K}): tracked moments must have multi-indices of length {n} and "
                f"order 1..{K}; got {bad[:3]}"
            )
        self.n = n
        self.K = K
        self._tracked = dict(tracked)
        self._kappa: dict[MultiIndex, object] = {}
        self._moments: dict[MultiIndex, object] = {}

    def cumulant(self, alpha: MultiIndex):
        """`kappa_alpha`: from the tracked moments for `|alpha| <= K`, zero above."""
        if order(alpha) > self.K or order(alpha) == 0:
            return 0
        return cumulants_from_moments(self._tracked, alpha, self._kappa)

    def moment(self, alpha: MultiIndex):
        """`E[X^alpha]` (or the central moment, if central moments were tracked)."""
        k = order(alpha)
        if k == 0:
            return 1
        if k <= self.K:
            return self._tracked.get(alpha, 0)
        memo = self._moments
        if alpha not in memo:
            total = 0
            for coef, block, rest in split_terms(alpha):
                if order(block) > self.K:
                    continue
                kap = self.cumulant(block)
                if _is_zero(kap):
                    continue
                m = self.moment(rest)
                if _is_zero(m):
                    continue
                total = sx_add(total, _term(coef, kap, m))
            memo[alpha] = total
        return memo[alpha]


# -- polynomials in a multi-index basis -----------------------------------------------------
def poly_add(a: Poly, b: Poly, scale: float = 1.0) -> Poly:
    """`a + scale * b`, dropping structural zeros."""
    out = dict(a)
    for k, v in b.items():
        w = v if scale == 1.0 else sx_mul(scale, v)
        out[k] = sx_add(out[k], w) if k in out else w
    return {k: v for k, v in out.items() if not _is_zero(v)}


def poly_mul(a: Poly, b: Poly) -> Poly:
    """The product of two polynomials `{beta: coefficient}`."""
    out: dict[MultiIndex, ca.SX] = {}
    for ka, va in a.items():
        for kb, vb in b.items():
            k = tuple(i + j for i, j in zip(ka, kb, strict=True))
            v = sx_mul(va, vb)
            out[k] = sx_add(out[k], v) if k in out else v
    return {k: v for k, v in out.items() if not _is_zero(v)}


def _poly_pow(a: Poly, e: int) -> Poly:
    n = len(next(iter(a))) if a else 0
    out: Poly = {(0,) * n: ca.SX(1)} if a else {}
    for _ in range(e):
        out = poly_mul(out, a)
    return out


_PASS = {ca.OP_ASSIGN}


def expand(expr: ca.SX, x: ca.SX, centre: ca.SX | None = None) -> list[Poly | None]:
    r"""Each entry of `vec(expr)` as a polynomial in $z = x - \text{centre}$: `{beta: p_beta}`
    with $p(x) = \sum_\beta p_\beta z^\beta$.

    The coefficients are SX in every symbol other than `x` (the centre, parameters, time).
    `None` marks an entry that is not a polynomial in `x`.

    The expression graph is evaluated instruction by instruction with polynomial arithmetic
    ($x_i \to \text{centre}_i + z_i$); any operation on $x$-free operands is applied to the
    coefficients, so $\sin(p)\,x^2$ is a polynomial and $\sin(x)$, $1/x$ are not.
    """
    expr = ca.SX(expr)
    n = x.shape[0]
    centre = ca.SX.zeros(n, 1) if centre is None else ca.SX(centre)
    others = [s for s in ca.symvar(expr) if not ca.depends_on(s, x)]
    osym = ca.vertcat(*others) if others else ca.SX(0, 1)
    fun = sx_function("expand", [x, osym], [expr])
    zero = (0,) * n

    def on_input(ins: Instruction) -> Poly:
        i_in, nz = ins.where
        if i_in != 0:
            return {zero: others[nz]}
        p = {unit(n, nz): ca.SX(1)}
        if not centre[nz].is_zero():
            p[zero] = centre[nz]
        return p

    out = evaluate(
        fun,
        on_input=on_input,
        on_const=lambda ins: {zero: ca.SX(ins.value)} if ins.value != 0 else {},
        on_op=lambda ins, args: _apply(ins.op, args, zero),
        missing={},
    )[0]
    return [dict(p) if p is not None else None for p in out]


def _is_const(p: Poly | None, zero: MultiIndex) -> bool:
    return p is not None and all(k == zero for k in p)


def _cval(p: Poly, zero: MultiIndex) -> ca.SX:
    return p.get(zero, ca.SX(0))


def _apply(op: int, args: list[Poly | None], zero: MultiIndex) -> Poly | None:
    if any(a is None for a in args):
        return None
    if all(_is_const(a, zero) for a in args):
        # x-free operands: apply the operation to the coefficient itself.
        vals = [_cval(a, zero) for a in args]
        v = ca.SX.unary(op, vals[0]) if len(vals) == 1 else ca.SX.binary(op, vals[0], vals[1])
        return {} if v.is_zero() else {zero: v}
    a = args[0]
    if op == ca.OP_ADD:
        return poly_add(a, args[1])
    if op == ca.OP_SUB:
        return poly_add(a, args[1], -1.0)
    if op == ca.OP_NEG:
        return {k: -v for k, v in a.items()}
    if op == ca.OP_TWICE:
        return {k: 2 * v for k, v in a.items()}
    if op in _PASS:
        return dict(a)
    if op == ca.OP_MUL:
        return poly_mul(a, args[1])
    if op == ca.OP_SQ:
        return poly_mul(a, a)
    if op == ca.OP_DIV and _is_const(args[1], zero) and args[1]:
        d = _cval(args[1], zero)
        return {k: v / d for k, v in a.items()}
    if op in (ca.OP_POW, ca.OP_CONSTPOW) and _is_const(args[1], zero):
        e = _cval(args[1], zero)
        if e.is_constant() and float(e) >= 0 and float(e).is_integer():
            return _poly_pow(a, int(float(e)))
    return None


def monomial_label(alpha: MultiIndex, names: Iterable[str]) -> str:
    """`(2, 0, 1)` with names `w1, w2, w3` -> `'w1^2*w3'`."""
    parts = []
    for a, nm in zip(alpha, names, strict=True):
        if a == 1:
            parts.append(nm)
        elif a > 1:
            parts.append(f"{nm}^{a}")
    return "*".join(parts) if parts else "1"
