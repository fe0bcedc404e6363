r"""Cumulant-neglect closure of order $K$: track every central moment up to order $K$.

Tracked state, with $z = x - \mu$ and $c_\alpha = \mathbb{E}[z^\alpha]$, $2 \le |\alpha| \le K$:

| block | size | equation |
|---|---|---|
| $\mu$ | $n$ | $\dot\mu_i = \mathbb{E}[f_i]$ |
| $c_\alpha$, $\lvert\alpha\rvert = 2$ | $n(n+1)/2$ | the covariance, upper triangle column-major (as `MomentSystem`) |
| per invariant $U$: $\mathbb{E}[U]$, $\operatorname{Var} U$ | 2 | as `MomentSystem` |
| $c_\alpha$, $3 \le \lvert\alpha\rvert \le K$ | | graded, see `casmom.algebra.hierarchy.multi_indices` |

The central-moment equations are the generator applied to $z^\alpha$ with $\mu$ held fixed,
plus the motion of the centre:

$$
\dot c_\alpha = \mathbb{E}[L z^\alpha] - \sum_i \alpha_i\, c_{\alpha - e_i}\, \dot\mu_i
$$

(`casmom.generator` on the monomials, then `casmom.algebra.hierarchy.expand` in $z$). For a
drift of degree $d_f$ and $D = gQg^\top$ of degree $d_D$ the integrand has degree
$|\alpha| + \max(d_f - 1, d_D - 2)$: every moment above $K$ it needs is written in the
tracked ones by setting the cumulants above $K$ to zero
(`casmom.algebra.hierarchy.CumulantNeglect`). An equation that needs no moment above $K$ is
closed exactly; the others are `approximate` (`exact_if_gaussian` for $K = 2$, where the
neglect is the Gaussian closure).

**Non-polynomial models** (a Hill propensity $a/(1 + (x/K_d)^2)$, an exponential drift): the
part of each integrand that passes through a non-polynomial operation is replaced by its
Taylor series about the mean to total degree $q$ (`taylor_order`, default
$q = 2\lceil (K+1)/2 \rceil$, the even order at or above $K + 1$), the polynomial part kept
exact ([`taylor_expand`][casmom.algebra.taylor.taylor_expand]): MomentClosure.jl's
`generate_central_moment_eqs(rn, K, q)` followed by its `"normal"` closure (cumulants of orders
$K+1..q$ set to zero). Those equations are `approximate` (rule `'taylor<q> + cumulant
neglect'`). Why that default: MomentClosure.jl's P53 tutorial finds odd $q$ numerically
unstable and even $q$ stable; Lakatos et al. (2015) and MEANS use $q = K + 1$; in a small-noise
expansion the terms of orders $2j - 1$ and $2j$ are of the same size, so the series is cut after
an even order.

Central rather than raw moments: with a spread small against the mean (the rigid body:
$\sigma/\mu \approx 0.2$) raw moments of order 6 are dominated by $\mu^6$ and their central
information is lost to cancellation; central moments carry it directly, and the cumulants of
order $\ge 2$ are the same for both.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from ..algebra.hierarchy import (
    CumulantNeglect,
    MultiIndex,
    Poly,
    expand,
    order,
    sx_add,
    sx_mul,
)
from ..algebra.taylor import taylor_expand
from .base import ClosedExpectation, Closure, Exactness, MomentSymbols, Realizability

__all__ = [
    "FITS_NON_POLYNOMIAL",
    "CumulantClosure",
    "NeglectCloser",
    "cumulant_from_spec",
    "default_taylor_order",
    "polynomials_of",
    "second_order_indices",
]

FITS_NON_POLYNOMIAL = (
    "closures that do not need a polynomial moment hierarchy: 'linearized' (second-order Taylor "
    "expansion about the mean, any smooth model) and 'gaussian' (expectations under N(mu, Sigma), by "
    "sigma-point rules where the integrand is not a polynomial)"
)


def cumulant_from_spec(arg: str | None) -> CumulantClosure:
    """The factory behind the name `'cumulant:K'`: `arg` is the text after the colon."""
    form = "write 'cumulant:K' with K an integer >= 2, e.g. 'cumulant:4'"
    if arg is None:
        raise ValueError(f"closure 'cumulant' needs its order K: {form}; got 'cumulant'")
    try:
        k = int(arg.strip())
    except ValueError:
        raise ValueError(f"closure 'cumulant:{arg}': the order {arg!r} is not an integer; {form}") from None
    if k < 2:
        raise ValueError(f"closure 'cumulant:{arg}': the order must be >= 2, got {k}; {form}")
    return CumulantClosure(k)


@dataclass(frozen=True)
class CumulantClosure(Closure):
    r"""Track all central moments up to `order` $K$; set the cumulants above $K$ to zero (name `'cumulant:K'`).

    Parameters
    ----------
    order : int
        $K \ge 2$; $K = 2$ is the Gaussian closure again.
    higher_moments : bool
        Also return the tracked central moments of orders $3..K$ as
        `Solution.meta["higher_moments"][name]` `(nt,)`, named like `'central[w1^2*w3]'`.
        Default `False`.
    taylor_order : int, optional
        $q \ge K$: the total degree to which the non-polynomial part of each integrand is
        Taylor-expanded about the mean (module docstring); default
        `default_taylor_order(K)`. Unused on a polynomial model.
    """

    order: int
    higher_moments: bool = False
    taylor_order: int | None = None
    name: str = field(default="cumulant", init=False)

    def __post_init__(self) -> None:
        if isinstance(self.order, bool) or not isinstance(self.order, (int, np.integer)):
            raise TypeError(
                f"CumulantClosure(order=...) must be an integer >= 2, got {self.order!r} "
                f"({type(self.order).__name__}); e.g. CumulantClosure(4)"
            )
        if self.order < 2:
            raise ValueError(f"CumulantClosure(order=...) must be >= 2 (2 is the Gaussian closure), got {self.order}")
        object.__setattr__(self, "order", int(self.order))
        if not isinstance(self.higher_moments, bool):
            raise TypeError(f"CumulantClosure(higher_moments=...) must be True or False, got {self.higher_moments!r}")
        check_taylor_order(self.taylor_order, self.order, f"CumulantClosure({self.order}, taylor_order=...)")

    @property
    def taylor(self) -> int:
        """$q$, the order of the Taylor expansion of non-polynomial integrands."""
        return default_taylor_order(self.order) if self.taylor_order is None else self.taylor_order

    def describe(self) -> dict:
        out = {"name": self.name, "order": self.order, "spec": f"cumulant:{self.order}", "moments": "central"}
        if self.taylor_order is not None:
            out["taylor_order"] = self.taylor_order
        return out

    def solver_settings(self, closure_error: float, var_scale: float) -> dict:
        """``casmom.Cvodes(**settings)`` for which the integration error stays a small fraction
        of this closure's own error ``closure_error`` (a relative variance error, e.g. against
        Monte Carlo or the next order); ``var_scale`` is the largest state variance reached over
        the horizon (the Gaussian closure's solve gives it cheaply).

        The rule: the relative integration error of every state variance, at every output time,
        at most ``closure_error / 10``.  ``rtol = min(1e-4, closure_error / 100)``: CVODES'
        global error on these moment ODEs, against a rtol = 1e-12 solve, was measured at
        <= 3.7 rtol over the whole horizon (rigid body K = 4..6, Lorenz-96-type K = 2..4, rtol
        1e-6..1e-3: ``benchmarks/bench_cumulant.py --cases solver-scan``), so the rule holds
        with a factor 2.7 to spare;
        ``atol = rtol var_scale^(K/2)``, the size the order-K central moments reach, so they
        are controlled to ``rtol`` once they matter and not resolved while negligible (an
        ``atol`` scaled by a small initial variance triples the steps for no accuracy in the
        variances); Adams with functional iteration (no linear solver: the moment ODEs are not
        stiff; BDF with Newton measured 9-56x slower with a dense, csparse, qr or GMRES linear
        solver, in the same scan); the
        right-hand side compiled (4x cheaper per evaluation than CasADi's virtual machine at
        K = 6).  The tolerances matter little for the time: at 1001 outputs the integrator's
        steps cost less than its output handling and the per-output checks."""
        for name, v in (("closure_error", closure_error), ("var_scale", var_scale)):
            if not (isinstance(v, (int, float, np.floating)) and np.isfinite(v) and v > 0):
                raise ValueError(f"CumulantClosure.solver_settings({name}=...) must be a finite number > 0, got {v!r}")
        rtol = float(min(1e-4, 0.01 * closure_error))
        return {"rtol": rtol, "atol": rtol * float(var_scale) ** (self.order / 2), "method": "adams", "compiled": True}

    def refinement(self, sde) -> CumulantClosure | None:
        """``cumulant:K+1`` for every ``K`` (the error estimate of ``cumulant:K`` is
        ``|c_{K+1} - c_K|``); when the order ``K+1`` system is too large to build, the estimate
        says so and rests on its sampled check (`casmom.estimate`). A given ``taylor_order`` q
        refines to ``max(q + 2, default)`` (the series refines too, keeping its parity; at most 24)."""
        if self.taylor_order is None:
            return CumulantClosure(self.order + 1)
        q = min(24, max(self.taylor_order + 2, default_taylor_order(self.order + 1)))
        return CumulantClosure(self.order + 1, taylor_order=q if q >= self.order + 1 else None)

    def realizability(self, system) -> Realizability:
        """Order >= 4: the moment matrix ``E[b b^T]`` of the monomials ``b = (1, z_i, z_i z_j)``
        of degree <= 2 in ``z = x - mu`` (every entry a tracked central moment of order <= 4),
        PSD for every distribution; order 3: the covariance (no fourth moments to test)."""
        if self.order >= 4:
            return Realizability("moment matrix of the monomials of degree <= 2", system.moment_matrix_function())
        m = ca.SX.sym("m", system.size)
        return Realizability("covariance", ca.Function("covariance", [m], [system.outputs(m)[1]]))


    def expectation(self, phi: ca.SX, sym: MomentSymbols, *, what: str) -> ClosedExpectation:
        r"""$\mathbb{E}[\varphi(X)]$ from $(\mu, \Sigma)$ alone: only defined for $K = 2$ (the Gaussian
        closure); higher orders track moments a $(\mu, \Sigma)$ system does not carry."""
        if self.order != 2:
            raise ValueError(
                f"closure 'cumulant:{self.order}' tracks central moments up to order {self.order}, which a "
                f"(mean, covariance) moment system does not carry (needed for {what}); build its own system "
                f"with casmom.moments.make_system(sde, 'cumulant:{self.order}')"
            )
        n = sym.x.shape[0]
        tracked = {a: sym.Sigma[i, j] for a, (i, j) in second_order_indices(n)}
        closer = NeglectCloser(CumulantNeglect(n, 2, tracked), 2)
        rows = [closer.close(p, taylor) for p, taylor in
                polynomials_of(phi, sym.x, sym.mu, self.taylor, what=what, closure="cumulant:2")]
        vals, status, degs, rules = zip(*rows, strict=True) if rows else ((), (), (), ())
        summary = "+".join(dict.fromkeys(rules)) or "cumulant-neglect"
        return ClosedExpectation(ca.vertcat(*vals), tuple(status), tuple(degs), summary, tuple(rules))


def second_order_indices(n: int) -> list[tuple[MultiIndex, tuple[int, int]]]:
    """Order-2 multi-indices in the covariance packing (upper triangle, column-major)."""
    out = []
    for j in range(n):
        for i in range(j + 1):
            a = [0] * n
            a[i] += 1
            a[j] += 1
            out.append((tuple(a), (i, j)))
    return out


class NeglectCloser:
    r"""$\mathbb{E}[p]$ for a polynomial $p = \sum_\beta p_\beta z^\beta$ (a dict `{beta: p_beta}`) in $z$.

    $\mathbb{E}[p] = \sum_\beta p_\beta\, c_\beta$ with $c_\beta$ tracked ($|\beta| \le K$) or from the
    cumulant neglect; also records how it was closed.
    """

    def __init__(self, hier: CumulantNeglect, K: int):
        self.hier = hier
        self.K = K

    def close(self, poly: Poly, taylor: int | None = None) -> tuple[ca.SX, Exactness, int | None, str]:
        """`(E[p], exactness, degree, rule)`; `taylor`: the order of the Taylor series `p`
        truncates (`None`: `p` is the integrand itself), which makes it `approximate` with
        no polynomial degree."""
        total = ca.SX(0)
        deg = 0
        for beta, coef in poly.items():
            deg = max(deg, order(beta))
            m = self.hier.moment(beta)
            if isinstance(m, (int, float)) and m == 0:
                continue
            total = sx_add(total, sx_mul(coef, m))  # SX.binary: 3-5x cheaper from Python than + and *
        if taylor is not None:
            return total, "approximate", None, f"taylor{taylor} + cumulant neglect"
        status: Exactness = "exact" if deg <= self.K else ("exact_if_gaussian" if self.K == 2 else "approximate")
        return total, status, deg, "tracked moments" if status == "exact" else "cumulant neglect"


def default_taylor_order(K: int) -> int:
    r"""$q = 2\lceil (K + 1)/2 \rceil$: the even order at or above $K + 1$ (module docstring)."""
    return K + 1 + (K + 1) % 2


def check_taylor_order(q, K: int, who: str) -> None:
    """A `ValueError` unless `q` is `None` or an integer in `K..24`."""
    if q is None:
        return
    if isinstance(q, bool) or not isinstance(q, (int, np.integer)) or not K <= q <= 24:
        raise ValueError(
            f"{who}: the Taylor order q must be an integer from the closure's order {K} to 24 (below {K} the "
            f"highest moment equations would lose their leading terms), got {q!r}; default "
            f"{default_taylor_order(K)}"
        )


def polynomials_of(phi: ca.SX, x: ca.SX, centre: ca.SX, q: int, *, what: str,
                   closure: str) -> list[tuple[Poly, int | None]]:
    r"""Each entry of `vec(phi)` as a polynomial in $z = x - \text{centre}$ with the order of the
    Taylor series it truncates: `(poly, None)` for a polynomial entry (exact, `expand`),
    `(poly, q)` for a non-polynomial one ([`taylor_expand`][casmom.algebra.taylor.taylor_expand]).

    Raises
    ------
    ValueError
        Naming the closure, the equation `what` and the entry, when an entry applies a
        non-smooth operation (`fabs`, `fmin`, `if_else`, ...) to the state: no Taylor series.
    """
    phi = ca.densify(ca.vec(ca.SX(phi)))
    polys = expand(phi, x, centre)
    bad = [i for i, p in enumerate(polys) if p is None]
    out: list[tuple[Poly, int | None]] = [(p, None) for p in polys]
    if bad:
        for i, res in zip(bad, taylor_expand(phi[bad], x, centre, q), strict=True):
            if res is None:
                raise ValueError(
                    f"closure {closure!r}: the integrand of {what} (entry {i}: {phi[i]}) applies an operation that is "
                    f"not smooth (fabs, fmin/fmax, if_else, floor, a comparison, ...) to the state, so it has no "
                    f"Taylor expansion about the mean; write the model with smooth functions, or use "
                    f"closure='gaussian' (sigma-point rules) or 'linearized'"
                )
            out[i] = (res[0], q if res[1] else None)
    return out







