r"""The moment system of a cumulant-neglect closure: every central moment up to order $K$.

The closure itself (how a moment above $K$ is written in the tracked ones) is
`casmom.closures.cumulant`. The system is built by `MomentSystem`'s one builder (the same open
equations for the mean, covariance, invariants and quadratures, from `casmom.moments.common`);
this module supplies its hooks -- each integrand expanded in $z = x - \mu$ and closed by
cumulant neglect, the central moments of orders $3..K$ and their equations
$\dot c_\alpha = \mathbb{E}[L z^\alpha] - \sum_i \alpha_i c_{\alpha - e_i} \dot\mu_i$, their
Gaussian initial values -- and the invariants' higher moments.
"""

from __future__ import annotations

import copy
from collections.abc import Mapping
from functools import cached_property

import casadi as ca
import numpy as np

from ..algebra.hierarchy import (
    CumulantNeglect,
    MultiIndex,
    Poly,
    expand,
    moments_from_cumulants,
    monomial_label,
    multi_indices,
    order,
    poly_add,
    poly_mul,
)
from ..closures.base import ClosedExpectation
from ..closures.cumulant import (
    FITS_NON_POLYNOMIAL,
    CumulantClosure,
    NeglectCloser,
    polynomials_of,
    second_order_indices,
)
from ..generator import generator
from .system import MomentSystem, SolveCache

__all__ = ["CumulantSystem"]


class CumulantSystem(MomentSystem):
    """The central-moment system of order K of a polynomial SDE (see the module docstring).

    Built by [`MomentSystem`][casmom.moments.MomentSystem]'s one builder (same open equations for the
    mean, covariance, invariants and quadratures), closed by cumulant neglect instead of the
    closure's ``expectation``, with the central moments of orders 3..K packed after the
    invariants.  Same interface (``rhs``, ``initial``, ``outputs``, ``unpack``,
    ``equations``, ``exactness()``, ``describe()``), and two more maps:
    `extra_outputs` (third and fourth central moments, skewness and kurtosis of each
    invariant) and `higher_moments`.
    """

    #: The non-Gaussian initial moments given to `with_initial_moments` (None: Gaussian start).
    initial_state_note: dict | None = None

    def __init__(self, sde, closure: CumulantClosure, *, check_invariants: bool = True):
        super().__init__(sde, closure, check_invariants=check_invariants)
        self._build_outputs(self._inv_syms(), self._closer, self._m_sym)

    # -- the builder's hooks -------------------------------------------------------------
    def _accept_closure(self, closure) -> CumulantClosure:
        if not isinstance(closure, CumulantClosure):
            raise TypeError(f"CumulantSystem needs a CumulantClosure, got {type(closure).__name__}")
        sde, K = self.sde, closure.order
        x = sde.state
        # Drift and diffusion: polynomials, or smooth enough for a Taylor expansion (refused
        # here, naming the model's own expression, before any closing). Invariants: polynomials.
        polynomials_of(sde.drift, x, ca.SX.zeros(sde.n), closure.taylor, what=f"the drift f of {sde.name!r}",
                       closure=f"cumulant:{K}")
        polynomials_of(sde.diffusion_matrix, x, ca.SX.zeros(sde.n), closure.taylor,
                       what=f"the diffusion D = g Q g^T of {sde.name!r}", closure=f"cumulant:{K}")
        for name, u in sde.invariants.items():
            _non_polynomial(f"the invariant {name!r}", expand(u, x), [u], sde, K)
        for item in sde.derived:
            for qn, phi in item.quadratures().items():
                _non_polynomial(f"the derived quadrature {qn!r}", expand(phi, x), [phi], sde, K)
        return closure

    def _higher_symbols(self, mu: ca.SX, s: ca.SX) -> tuple[ca.SX, tuple[str, ...]]:
        """The central moments ``c_alpha``, ``3 <= |alpha| <= K``, and the neglect closer over
        all tracked ones (the covariance entries ``s`` are the order-2 moments)."""
        K, n = self.closure.order, self.sde.n
        second = second_order_indices(n)
        high = [a for k in range(3, K + 1) for a in multi_indices(n, k)]
        c = ca.SX.sym("c", len(high))
        tracked: dict[MultiIndex, ca.SX] = {a: s[k] for k, (a, _) in enumerate(second)}
        tracked.update({a: c[k] for k, a in enumerate(high)})
        self._tracked = tracked
        self._closer = NeglectCloser(CumulantNeglect(n, K, tracked), K)
        self._tracked_index = [a for a, _ in second] + high
        self._high = tuple(high)
        self._high_offset = n + len(second) + 2 * len(self.sde.invariants)
        return c, tuple(f"central[{monomial_label(a, self.sde.state_names)}]" for a in high)

    def _close(self, phi: ca.SX, what: str) -> ClosedExpectation:
        """``E[vec(phi)]``: each entry expanded in ``z = x - mu`` (Taylor-expanded where it is
        not a polynomial) and closed moment by moment."""
        polys = polynomials_of(phi, self.sde.state, self._sym.mu, self.closure.taylor, what=what,
                               closure=f"cumulant:{self.closure.order}")
        return _closed([self._closer.close(p, q) for p, q in polys])

    def _higher_block(self, dmu: ca.SX) -> ClosedExpectation:
        """``d/dt c_alpha = E[L z^alpha] - sum_i alpha_i c_{alpha - e_i} d/dt mu_i`` for ``|alpha| >= 3``."""
        sde, n = self.sde, self.sde.n
        z = sde.state - self._sym.mu
        y = ca.vertcat(*[_monomial(z, a) for a in self._high])
        rows = []
        polys = polynomials_of(generator(y, sde), sde.state, self._sym.mu, self.closure.taylor,
                               what="d/dt of the central moments", closure=f"cumulant:{self.closure.order}")
        for a, (p, q) in zip(self._high, polys, strict=True):
            value, status, deg, rule = self._closer.close(p, q)
            for i in range(n):
                if a[i] == 0:
                    continue
                below = tuple(ai - (k == i) for k, ai in enumerate(a))
                if order(below) >= 2:  # c_{alpha - e_i} of order 1 is zero about the mean
                    value = value - a[i] * self._tracked[below] * dmu[i]
            rows.append((value, status, deg, rule))
        return _closed(rows)

    def _higher_initial(self, cov0: ca.SX) -> list:
        """Gaussian central moments of ``N(mean0, cov0)`` (Isserlis, via the neglect above order 2)."""
        gauss = CumulantNeglect(self.sde.n, 2, {a: cov0[i, j] for a, (i, j) in second_order_indices(self.sde.n)})
        return [ca.SX(gauss.moment(a)) for a in self._high]

    def _inv_syms(self) -> list[ca.SX]:
        n = self.n
        base = n + n * (n + 1) // 2
        return [self._m_sym[base + k] for k in range(2 * len(self.invariant_names))]

    # -- outputs beyond MomentSystem's ---------------------------------------------------------
    def _build_outputs(self, inv_syms, closer: NeglectCloser, m) -> None:
        n = self.n
        zero = (0,) * n
        extra, extra_names = [], []
        self._invariant_provenance: dict[str, dict[str, str]] = {}
        K = self.closure.order

        def how(need: int) -> str:
            return "tracked moments" if need <= K else f"cumulant neglect above order {K}"

        for k, (name, u) in enumerate(self.sde.invariants.items()):
            vu = inv_syms[2 * k + 1]
            v_poly = {b: v for b, v in expand(u, self.sde.state, self._sym.mu)[0].items() if b != zero}
            deg = max((order(b) for b in v_poly), default=0)
            vbar = closer.close(v_poly)[0]
            powers = _central_powers(v_poly, vbar, 4, zero)
            third = closer.close(powers[3])[0]
            fourth = closer.close(powers[4])[0]
            extra += [third, fourth, third / vu**1.5, fourth / vu**2]
            extra_names += [(name, q) for q in _INVARIANT_STATS]
            self._invariant_provenance[name] = {
                "degree": deg,
                "mean_and_var": f"own equations {name}.mean, {name}.var (closure status in exactness())",
                "third_central": how(3 * deg),
                "fourth_central": how(4 * deg),
            }
        # The invariants' coefficients may hold parameters (the rigid body's K holds J), so the
        # higher invariant moments are a function of (m, p), unlike the outputs above.
        self._extra = (
            ca.Function(
                "extra_outputs", [m, self.sde.param_vector], extra, ["m", "p"], [f"{u}_{q}" for u, q in extra_names]
            )
            if extra
            else None
        )
        self._extra_names = extra_names

    # -- the additive interface propagate uses ------------------------------------------------
    def extra_outputs(self, M: np.ndarray, params=None) -> dict[str, Mapping[str, np.ndarray]]:
        r"""Third and fourth central moments, skewness and kurtosis of each invariant.

        Parameters
        ----------
        M : numpy.ndarray
            Packed moments, shape `(size, nt)`.
        params : Mapping, optional
            Parameter values by name; defaults fill the rest.

        Returns
        -------
        dict
            `{U: {'third_central', 'fourth_central', 'skewness', 'kurtosis': (nt,)}}` with
            $\mathrm{kurtosis} = \mathbb{E}[(U - \mathbb{E}U)^4] / \operatorname{Var}(U)^2$ (3 for a
            Gaussian). From the tracked moments when $3 \deg U \le K$ (resp. $4 \deg U \le K$),
            through the cumulant neglect otherwise (see `describe`).

        Notes
        -----
        The series are evaluated on first access (one CasADi call for all of them): their
        expressions need moments up to order $4 \deg U$ and cost more than the solve itself, which
        a user who never looks at them should not pay.
        """
        # The SDE's derived outputs (bounds), evaluated by MomentSystem from the same layout.
        out: dict[str, Mapping[str, np.ndarray]] = dict(super().extra_outputs(M, params))
        if self._extra is None:
            return out
        M = np.asarray(M, dtype=float)  # not copied: the Solution owns it and never writes to it
        if M.ndim == 1:
            M = M[:, None]
        # the parameters resolved on first access too: validating them is most of this call
        series = _LazySeries(self._extra, M, lambda: self.sde.flat_params(self.sde.resolve_params(params)),
                             self._extra_names)
        for name in self.invariant_names:
            view = _InvariantView(series, name)
            out[name] = {**out[name], **view} if name in out else view
        return out

    def with_initial_moments(self, *, central=None, cumulants=None) -> CumulantSystem:
        r"""This system, started from a non-Gaussian initial state: the mean and covariance
        still come from `mean0`, `cov0` (of `casmom.propagate`), the central moments of orders
        $3..K$ from `central` or `cumulants`.

        Parameters
        ----------
        central, cumulants
            Mappings from a monomial -- a multi-index tuple, or a label such as `'X^2*Y'` or
            `'central[X^2*Y]'` -- to its central moment $\mathbb{E}[(X-\mu)^\alpha]$ or its
            cumulant $\kappa_\alpha$, $3 \le |\alpha| \le K$ (one of the two). A central moment
            not given is the Gaussian one (Isserlis); a cumulant not given is zero (so the
            central moments are $\mathbb{E}[(X-\mu)^\alpha] = \sum_\pi \prod_{B\in\pi} \kappa_B$
            with $\kappa_2 = \Sigma_0$).

        Returns
        -------
        CumulantSystem
            A system sharing this one's equations, whose `initial` map returns the given
            moments; each invariant's initial $\mathbb{E}[U]$, $\operatorname{Var} U$ is closed
            by this system's own neglect from them. Use it as any system:
            `casmom.propagate(system.with_initial_moments(cumulants={'X^3': 5.0}), t, mean0=..., cov0=...)`.
        """
        if (central is None) == (cumulants is None):
            raise ValueError("with_initial_moments: give central moments or cumulants (one of the two)")
        given = self._by_index(central if central is not None else cumulants)
        mean0, cov0 = ca.SX.sym("mean0", self.n), ca.SX.sym("cov0", self.n, self.n)
        p = self.sde.param_vector
        cov0s = 0.5 * (cov0 + cov0.T)
        m = self.initial(mean0, cov0, p)
        if cumulants is not None:
            kappa = {a: cov0s[i, j] for a, (i, j) in second_order_indices(self.n)} | given
            memo: dict = {}
            given = {a: moments_from_cumulants(kappa, a, memo) for a in self._high}
        off = self._high_offset
        entries = [m[k] for k in range(self.size)]
        for k, a in enumerate(self._high):
            if a in given:
                entries[off + k] = ca.SX(given[a])
        m = ca.vertcat(*entries)
        if self.invariant_names:  # E[U], Var U from the moments just set, by this system's neglect
            inv = self._invariant_map(m, p)
            entries = [m[k] for k in range(self.size)]
            base = off - 2 * len(self.invariant_names)
            for k in range(2 * len(self.invariant_names)):
                entries[base + k] = inv[k]
            m = ca.vertcat(*entries)
        new = copy.copy(self)
        new.initial = ca.Function("initial", [mean0, cov0, p], [m], ["mean0", "cov0", "p"], ["m0"])
        new.cache = SolveCache()  # integrators and the start function are built from `initial`
        new.initial_state_note = {"central" if central is not None else "cumulants":
                                  {monomial_label(a, self.sde.state_names): float(v) for a, v in
                                   self._by_index(central if central is not None else cumulants).items()}}
        return new

    def _by_index(self, moments) -> dict[MultiIndex, float]:
        """``{multi-index: value}`` from keys that are multi-indices or monomial labels."""
        labels = {monomial_label(a, self.sde.state_names): a for a in self._high}
        out = {}
        for key, v in dict(moments).items():
            if isinstance(key, str):
                lab = key.removeprefix("central[").removesuffix("]")
                if lab not in labels:
                    raise ValueError(
                        f"initial_moments: {key!r} is not a tracked moment of order 3..{self.closure.order}; "
                        f"tracked: {sorted(labels)[:8]}{' ...' if len(labels) > 8 else ''}"
                    )
                key = labels[lab]
            key = tuple(int(a) for a in key)
            if key not in self._high:
                raise ValueError(
                    f"initial_moments: {key} is not a tracked multi-index of order 3..{self.closure.order}"
                )
            v = float(v)
            if not np.isfinite(v):
                raise ValueError(f"initial_moments: the moment {key} is {v}")
            out[key] = v
        return out

    @cached_property
    def _invariant_map(self) -> ca.Function:
        """``(m, p) -> [E[U], Var U]`` per invariant, closed by the neglect from the tracked moments."""
        zero = (0,) * self.n
        outs = []
        for u in self.sde.invariants.values():
            u_poly = expand(u, self.sde.state, self._sym.mu)[0]
            v_poly = {b: v for b, v in u_poly.items() if b != zero}
            vbar = self._closer.close(v_poly)[0]
            var = self._closer.close(_central_powers(v_poly, vbar, 2, zero)[2])[0]
            outs += [u_poly.get(zero, ca.SX(0)) + vbar, var]
        return ca.Function("invariants0", [self._m_sym, self.sde.param_vector], [ca.vertcat(*outs)])

    def higher_moments(self, M: np.ndarray) -> dict[str, np.ndarray]:
        """The tracked central moments of orders 3..K, `{'central[w1^2*w3]': (nt,)}`, when the
        closure asked for them (`CumulantClosure(K, higher_moments=True)`); else `{}`."""
        if not self.closure.higher_moments:
            return {}
        return self.central_moments(M)

    def central_moments(self, M: np.ndarray) -> dict[str, np.ndarray]:
        """Every tracked central moment of order 3..K from `M (size, nt)`, by name."""
        M = np.asarray(M, dtype=float)
        if M.ndim == 1:
            M = M[:, None]
        off = self._high_offset
        return {self.names[off + k]: M[off + k].copy() for k in range(len(self._high))}

    def describe(self) -> dict:
        out = super().describe()
        out["order"] = self.closure.order
        out["tracked"] = "central moments of orders 2..K about the tracked mean"
        out["invariant_outputs"] = self._invariant_provenance
        if self.initial_state_note is not None:
            out["initial_higher_moments"] = self.initial_state_note
        return out

    def __repr__(self) -> str:
        return f"CumulantSystem({self.sde.name!r}, order={self.closure.order}, size={self.size}, exact={self.exact})"

    def moment_matrix_function(self) -> ca.Function:
        """``m -> E[b b^T]`` (N x N, ``N = 1 + n + n(n+1)/2``) for the monomials
        ``b = (1, z_1..z_n, z_i z_j (i <= j))`` of degree <= 2 in ``z = x - mu``: entry
        ``E[z^(alpha + beta)]`` read from the packed moments (order 1 is zero about the mean;
        orders 2..4 are tracked for K >= 4).  PSD for every distribution, so a negative
        eigenvalue proves the tracked moments unrealizable (added for propagate's guard)."""
        if self.closure.order < 4:
            raise ValueError(
                f"the moment matrix of degree-2 monomials needs moments up to order 4; this system has "
                f"K = {self.closure.order}"
            )
        n = self.n
        m = self._m_sym
        where = {a: m[n + k] for k, (a, _) in enumerate(second_order_indices(n))}
        where.update({a: m[self._high_offset + k] for k, a in enumerate(self._high)})
        zero = (0,) * n
        firsts = [tuple(int(k == i) for k in range(n)) for i in range(n)]
        basis = [zero, *firsts, *(a for a, _ in second_order_indices(n))]

        def entry(a, b):
            s_ = tuple(x + y for x, y in zip(a, b, strict=True))
            k = order(s_)
            return ca.SX(1) if k == 0 else (ca.SX(0) if k == 1 else where[s_])

        N = len(basis)
        mat = ca.SX.zeros(N, N)
        for i in range(N):
            for j in range(i, N):
                mat[i, j] = mat[j, i] = entry(basis[i], basis[j])
        return ca.Function("moment_matrix", [m], [mat], ["m"], ["moment_matrix"])


_INVARIANT_STATS = ("third_central", "fourth_central", "skewness", "kurtosis")


class _LazySeries:
    """`fun(M, p())` evaluated once, on first use, into `{(invariant, stat): (nt,)}`."""

    def __init__(self, fun: ca.Function, M: np.ndarray, p, keys):
        self._fun, self._M, self._p, self._keys = fun, M, p, list(keys)
        self._values: dict | None = None

    def values(self) -> dict:
        if self._values is None:
            vals = self._fun(self._M, self._p())
            vals = vals if isinstance(vals, (list, tuple)) else [vals]
            self._values = {k: np.array(v, dtype=float).ravel() for k, v in zip(self._keys, vals, strict=True)}
            self._M = self._p = None
        return self._values


class _InvariantView(Mapping):
    """One invariant's series of a `_LazySeries`, as a read-only mapping."""

    def __init__(self, series: _LazySeries, name: str):
        self._series, self._name = series, name

    def __getitem__(self, stat: str) -> np.ndarray:
        if stat not in _INVARIANT_STATS:
            raise KeyError(stat)
        return self._series.values()[(self._name, stat)]

    def __iter__(self):
        return iter(_INVARIANT_STATS)

    def __len__(self) -> int:
        return len(_INVARIANT_STATS)

    def __repr__(self) -> str:
        return f"<{self._name}: {', '.join(_INVARIANT_STATS)} (evaluated on first access)>"


def _monomial(z: ca.SX, alpha: MultiIndex) -> ca.SX:
    out = ca.SX(1)
    for i, a in enumerate(alpha):
        for _ in range(a):
            out = out * z[i]
    return out

def _closed(rows) -> ClosedExpectation:
    """Closed rows ``(value, status, degree, rule)`` as one block (rules of
    `NeglectCloser.close`: ``'tracked moments'``, ``'cumulant neglect'``,
    ``'taylor<q> + cumulant neglect'``)."""
    vals, status, degs, rules = zip(*rows, strict=True) if rows else ((), (), (), ())
    value = ca.vertcat(*vals) if vals else ca.SX(0, 1)
    return ClosedExpectation(value, tuple(status), tuple(degs), "cumulant-neglect", tuple(rules))


def _non_polynomial(what: str, polys, exprs, sde, K: int) -> None:
    bad = [i for i, p in enumerate(polys) if p is None]
    if bad:
        raise ValueError(
            f"closure 'cumulant:{K}' needs invariants and derived quadratures that are polynomial in the "
            f"state (a non-polynomial drift or diffusion is Taylor-expanded about the mean; their higher moments "
            f"are not); {what} of {sde.name!r} is not (entry {bad[0]}: {exprs[bad[0]]}). "
            f"Use one of the {FITS_NON_POLYNOMIAL}"
        )

def _central_powers(v: Poly, vbar: ca.SX, kmax: int, zero: MultiIndex) -> list[Poly]:
    """`(V - vbar)^k` for `k = 0..kmax` as polynomials in `z`."""
    shifted = poly_add(v, {zero: vbar}, -1.0)
    out = [{zero: ca.SX(1)}]
    for _ in range(kmax):
        out.append(poly_mul(out[-1], shifted))
    return out

