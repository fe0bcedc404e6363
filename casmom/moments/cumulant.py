"""The moment system of a cumulant-neglect closure: every central moment up to order K.

The closure itself (how a moment above K is written in the tracked ones) is
:mod:`casmom.closures.cumulant`; this module builds the packed state, the right-hand side,
the initial and output maps from it.
"""

from __future__ import annotations

from collections.abc import Mapping

import casadi as ca
import numpy as np

from ..algebra.hierarchy import (
    CumulantNeglect,
    MultiIndex,
    Poly,
    expand,
    monomial_label,
    multi_indices,
    order,
    poly_add,
    poly_mul,
)
from ..closures.cumulant import FITS_NON_POLYNOMIAL, CumulantClosure, NeglectCloser, second_order_indices
from ..generator import diffusion_part, drift_part, generator
from ..invariants import check_invariance
from ..sde import SDE
from .system import Equation, MomentSystem, SolveCache

__all__ = ["CumulantSystem"]


class CumulantSystem(MomentSystem):
    """The central-moment system of order K of a polynomial SDE (see the module docstring).

    Same interface as :class:`~casmom.moments.MomentSystem` (``rhs``, ``initial``,
    ``outputs``, ``unpack``, ``equations``, ``exactness()``, ``describe()``), a longer packed
    state, and two more maps: :meth:`extra_outputs` (third and fourth central moments,
    skewness and kurtosis of each invariant) and :meth:`higher_moments`.
    """

    def __init__(self, sde, closure: CumulantClosure, *, check_invariants: bool = True):
        if not isinstance(sde, SDE):
            raise TypeError(f"CumulantSystem needs a casmom.SDE, got {type(sde).__name__}")
        if not isinstance(closure, CumulantClosure):
            raise TypeError(f"CumulantSystem needs a CumulantClosure, got {type(closure).__name__}")
        self.sde = sde
        self.closure = closure
        K = closure.order
        n = sde.n
        x = sde.state
        names = tuple(sde.state_names)
        self.state_names = names
        self.invariant_names = tuple(sde.invariants)
        self.invariance = {}
        self.cache = SolveCache()

        # -- symbols of the packed state ------------------------------------------------
        mu = ca.SX.sym("mu", n)
        second = second_order_indices(n)
        s = ca.SX.sym("S", len(second))
        high = [a for k in range(3, K + 1) for a in multi_indices(n, k)]
        c = ca.SX.sym("c", len(high))
        tracked: dict[MultiIndex, ca.SX] = {a: s[k] for k, (a, _) in enumerate(second)}
        tracked.update({a: c[k] for k, a in enumerate(high)})
        closer = NeglectCloser(CumulantNeglect(n, K, tracked), K)
        self._tracked_index = [a for a, _ in second] + high

        # -- drift and diffusion must be polynomials in x ---------------------------------
        f = sde.drift
        D = sde.diffusion_matrix
        f_polys = expand(f, x, mu)
        _non_polynomial("the drift f", f_polys, [f[i] for i in range(n)], sde, K)
        d_entries = [D[i, j] for j in range(n) for i in range(n)]
        _non_polynomial("the diffusion D = g Q g^T", expand(D, x, mu), d_entries, sde, K)

        # -- d/dt mu = E[f] ---------------------------------------------------------------
        closed = [closer.close(p) for p in f_polys]
        dmu = [v for v, _, _ in closed]

        # -- d/dt c_alpha = E[L z^alpha] - sum_i alpha_i c_{alpha - e_i} d/dt mu_i ----------
        z = x - mu
        alphas = self._tracked_index
        y = ca.vertcat(*[_monomial(z, a) for a in alphas])
        ly_polys = expand(generator(y, sde), x, mu)
        moment_eqs = []
        for a, p in zip(alphas, ly_polys, strict=True):
            value, status, deg = closer.close(p)
            for i in range(n):
                if a[i] == 0 or order(a) == 2:
                    continue  # c_{alpha - e_i} has order 1: zero about the mean
                below = tuple(ai - (k == i) for k, ai in enumerate(a))
                value = value - a[i] * tracked[below] * dmu[i]
            moment_eqs.append((value, status, deg))
        n_second = len(second)

        # -- invariants: E[U] and Var U as in MomentSystem, closed by cumulant neglect -----
        inv_syms, inv_eqs, eq_inv_names = [], [], []
        self._inv_polys: dict[str, Poly] = {}
        for name, u in sde.invariants.items():
            eu = ca.SX.sym(f"E_{name}")
            vu = ca.SX.sym(f"Var_{name}")
            inv_syms += [eu, vu]
            u_poly = expand(u, x, mu)[0]
            _non_polynomial(f"the invariant {name!r}", [u_poly], [u], sde, K)
            self._inv_polys[name] = u_poly
            transport = drift_part(u, sde)
            if check_invariants:
                rep = check_invariance(sde, name, u)
                self.invariance[name] = rep
                if rep.invariant:
                    transport = ca.SX(0)  # U_x^T f == 0 identically: drop it before closing
            lu = transport + diffusion_part(u, sde)
            ux = ca.gradient(u, x)
            var_integrand = 2 * (u - eu) * lu + ca.mtimes([ux.T, D, ux])
            if not ca.depends_on(lu, x):
                # L U free of x (rigid-body K): E[2 (U - E U) L U] = 0 for any distribution,
                # so the closure must not see it (as in MomentSystem).
                var_integrand = ca.mtimes([ux.T, D, ux])
            polys = expand(ca.vertcat(lu, var_integrand), x, mu)
            inv_eqs += [closer.close(p) for p in polys]
            eq_inv_names += [f"{name}.mean", f"{name}.var"]

        # -- derived outputs (SDE.derived): q_k = int E[phi_k] dt, last, as in MomentSystem ----
        q_syms, q_eqs = [], []
        self.quadrature_names = tuple(qn for item in sde.derived for qn in item.quadratures())
        for item in sde.derived:
            for qn, phi in item.quadratures().items():
                q_syms.append(ca.SX.sym(f"q_{qn}"))
                poly = expand(phi, x, mu)[0]
                _non_polynomial(f"the derived quadrature {qn!r}", [poly], [phi], sde, K)
                q_eqs.append(closer.close(poly))

        # -- assemble: mu, cov, invariants, higher central moments, quadratures ---------------
        all_eqs = closed + moment_eqs[:n_second] + inv_eqs + moment_eqs[n_second:] + q_eqs
        eq_names = (
            [f"mean[{nm}]" for nm in names]
            + [f"cov[{names[i]},{names[j]}]" for _, (i, j) in second]
            + eq_inv_names
            + [f"central[{monomial_label(a, names)}]" for a in high]
            + [f"quad[{qn}]" for qn in self.quadrature_names]
        )
        m = ca.vertcat(mu, s, *inv_syms, c, *q_syms)
        rhs = ca.vertcat(*[v for v, _, _ in all_eqs])
        p = sde.param_vector
        self._m_sym = m
        self._p_sym = p
        self._rhs_expr = rhs
        self.size = m.shape[0]
        self.names = tuple(eq_names)
        self._high = tuple(high)
        self._high_offset = n + n_second + len(inv_syms)
        self.rhs = ca.Function("rhs", [sde.time, m, p], [rhs], ["t", "m", "p"], ["dm"])
        self.equations = _equations(eq_names, all_eqs, rhs, m)

        self.initial = self._initial_map(mu, second, high)
        self._build_outputs(mu, s, inv_syms, closer, m)

    # -- construction helpers ---------------------------------------------------------
    def _initial_map(self, mu_sym: ca.SX, second, high) -> ca.Function:
        """``(mean0, cov0, p) -> m0`` for ``X0 ~ N(mean0, cov0)``: Gaussian central moments
        (Isserlis, through the neglect of the cumulants above 2) and the exact Gaussian
        ``E[U]``, ``Var U`` of each polynomial invariant."""
        sde = self.sde
        n = sde.n
        zero = (0,) * n
        mean0 = ca.SX.sym("mean0", n)
        cov0 = ca.SX.sym("cov0", n, n)
        cov0s = 0.5 * (cov0 + cov0.T)
        gauss = CumulantNeglect(n, 2, {a: cov0s[i, j] for a, (i, j) in second})
        init = [mean0, ca.vertcat(*[cov0s[i, j] for _, (i, j) in second])]
        gcloser = NeglectCloser(gauss, 2)
        for name in self.invariant_names:
            u_poly = {b: ca.substitute(v, mu_sym, mean0) for b, v in self._inv_polys[name].items()}
            v_poly = {b: v for b, v in u_poly.items() if b != zero}
            vbar = gcloser.close(v_poly)[0]
            e = u_poly.get(zero, ca.SX(0)) + vbar
            var = gcloser.close(_central_powers(v_poly, vbar, 2, zero)[2])[0]
            init += [e, var]
        init += [gauss.moment(a) for a in high]
        init += [0.0] * len(self.quadrature_names)
        init = [ca.SX(v) if not isinstance(v, ca.SX) else v for v in init]
        return ca.Function(
            "initial", [mean0, cov0, sde.param_vector], [ca.vertcat(*init)], ["mean0", "cov0", "p"], ["m0"]
        )

    def _build_outputs(self, mu, s, inv_syms, closer: NeglectCloser, m) -> None:
        n = self.n
        zero = (0,) * n
        outs = [mu, _mat_from_triu(s, n)]
        onames = ["mean", "cov"]
        extra, extra_names = [], []
        self._invariant_provenance: dict[str, dict[str, str]] = {}
        K = self.closure.order

        def how(need: int) -> str:
            return "tracked moments" if need <= K else f"cumulant neglect above order {K}"

        for k, name in enumerate(self.invariant_names):
            eu, vu = inv_syms[2 * k], inv_syms[2 * k + 1]
            outs += [eu, vu, vu + eu**2]
            onames += [f"{name}_mean", f"{name}_var", f"{name}_second_moment"]
            v_poly = {b: v for b, v in self._inv_polys[name].items() if b != zero}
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
        self.outputs = ca.Function("outputs", [m], outs, ["m"], onames)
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
        """``{U: {'third_central', 'fourth_central', 'skewness', 'kurtosis': (nt,)}}`` from the
        packed moments ``M (size, nt)`` and the parameter values ``params`` (name -> value;
        defaults fill the rest).  ``kurtosis = E[(U - E U)^4] / Var(U)^2`` (3 for a
        Gaussian).  From the tracked moments when ``3 deg U <= K`` (resp. ``4 deg U``),
        through the cumulant neglect otherwise (see :meth:`describe`).

        The series are evaluated on first access (one CasADi call for all of them): their
        expressions need moments up to order ``4 deg U`` and cost more than the solve itself,
        which a user who never looks at them should not pay."""
        # The SDE's derived outputs (bounds), evaluated by MomentSystem from the same layout.
        out: dict[str, Mapping[str, np.ndarray]] = dict(super().extra_outputs(M, params))
        if self._extra is None:
            return out
        M = np.array(M, dtype=float)
        if M.ndim == 1:
            M = M[:, None]
        pvec = self.sde.flat_params(self.sde.resolve_params(params))
        series = _LazySeries(self._extra, M, pvec, self._extra_names)
        for name in self.invariant_names:
            view = _InvariantView(series, name)
            out[name] = {**out[name], **view} if name in out else view
        return out

    def higher_moments(self, M: np.ndarray) -> dict[str, np.ndarray]:
        """The tracked central moments of orders 3..K, ``{'central[w1^2*w3]': (nt,)}``, when the
        closure asked for them (``CumulantClosure(K, higher_moments=True)``); else ``{}``."""
        if not self.closure.higher_moments:
            return {}
        return self.central_moments(M)

    def central_moments(self, M: np.ndarray) -> dict[str, np.ndarray]:
        """Every tracked central moment of order 3..K from ``M (size, nt)``, by name."""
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
    """``fun(M, p)`` evaluated once, on first use, into ``{(invariant, stat): (nt,)}``."""

    def __init__(self, fun: ca.Function, M: np.ndarray, p: np.ndarray, keys):
        self._fun, self._M, self._p, self._keys = fun, M, p, list(keys)
        self._values: dict | None = None

    def values(self) -> dict:
        if self._values is None:
            vals = self._fun(self._M, self._p)
            vals = vals if isinstance(vals, (list, tuple)) else [vals]
            self._values = {k: np.array(v, dtype=float).ravel() for k, v in zip(self._keys, vals, strict=True)}
            self._M = self._p = None
        return self._values


class _InvariantView(Mapping):
    """One invariant's series of a :class:`_LazySeries`, as a read-only mapping."""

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


def _equations(eq_names, eqs, rhs: ca.SX, m: ca.SX) -> tuple[Equation, ...]:
    """Per-equation closure status and the transitive exact flag (exact iff its own closure is
    exact and so is every equation it depends on), through the Jacobian sparsity."""
    size = m.shape[0]
    own = [st for _, st, _ in eqs]
    degs = [d for _, _, d in eqs]
    dep = np.array(ca.DM(ca.jacobian(rhs, m).sparsity(), 1), dtype=bool).reshape(size, size)
    exact = np.array([o == "exact" for o in own])
    changed = True
    while changed:
        new = exact & np.array([exact[dep[i]].all() for i in range(size)])
        changed = bool((new != exact).any())
        exact = new
    rules = ["tracked moments" if o == "exact" else "cumulant neglect" for o in own]
    return tuple(
        Equation(
            eq_names[i], own[i], degs[i], bool(exact[i]), tuple(eq_names[j] for j in np.flatnonzero(dep[i])), rules[i]
        )
        for i in range(size)
    )

def _monomial(z: ca.SX, alpha: MultiIndex) -> ca.SX:
    out = ca.SX(1)
    for i, a in enumerate(alpha):
        for _ in range(a):
            out = out * z[i]
    return out

def _non_polynomial(what: str, polys, exprs, sde, K: int) -> None:
    bad = [i for i, p in enumerate(polys) if p is None]
    if bad:
        raise ValueError(
            f"closure 'cumulant:{K}' needs a drift f and a diffusion D = g Q g^T (and invariants) that are "
            f"polynomial in the state; {what} of {sde.name!r} is not (entry {bad[0]}: {exprs[bad[0]]}). "
            f"Use one of the {FITS_NON_POLYNOMIAL}"
        )

def _mat_from_triu(s: ca.SX, n: int) -> ca.SX:
    S = ca.SX.zeros(n, n)
    for k, (_, (i, j)) in enumerate(second_order_indices(n)):
        S[i, j] = s[k]
        S[j, i] = s[k]
    return S

def _central_powers(v: Poly, vbar: ca.SX, kmax: int, zero: MultiIndex) -> list[Poly]:
    """``(V - vbar)^k`` for ``k = 0..kmax`` as polynomials in ``z``."""
    shifted = poly_add(v, {zero: vbar}, -1.0)
    out = [{zero: ca.SX(1)}]
    for _ in range(kmax):
        out.append(poly_mul(out[-1], shifted))
    return out

