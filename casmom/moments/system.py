r"""The closed moment system: packed moment state, right-hand side, initial and output maps.

Packed state `m` (a column vector, in this order):

| block | size | content |
|---|---|---|
| $\mu$ | $n$ | $\mathbb{E}[X]$ |
| $\operatorname{triu}(\Sigma)$ | $n(n+1)/2$ | $\operatorname{Cov} X$, upper triangle, column-major ($i \le j$) |
| per invariant $U$, in declared order | 2 | $\mathbb{E}[U]$, $\operatorname{Var} U$ |

Right-hand side: the generator $L$ of [`casmom.generator`][casmom.generator.generator], closed
by the chosen closure $\mathbb{E}_c$,

$$
\begin{aligned}
\dot\mu &= \mathbb{E}_c[f],\\
\dot\Sigma &= \mathbb{E}_c\big[f\,(x-\mu)^\top + (x-\mu)\,f^\top + D\big],\\
\tfrac{d}{dt}\,\mathbb{E}[U] &= \mathbb{E}_c[LU],\\
\tfrac{d}{dt}\operatorname{Var} U &= \mathbb{E}_c\big[2\,(U - \mathbb{E}[U])\,LU + U_x^\top D\,U_x\big].
\end{aligned}
$$

The last line is $\frac{d}{dt}\mathbb{E}[U^2] - 2\,\mathbb{E}[U]\,\frac{d}{dt}\mathbb{E}[U]$ with
$L(U^2) = 2U\,LU + U_x^\top D\,U_x$; carrying $\operatorname{Var} U$ rather than $\mathbb{E}[U^2]$
avoids the cancellation of $\mathbb{E}[U^2] - \mathbb{E}[U]^2$ when the spread is small against
the mean. For a verified invariant the term $U_x^\top f$ of $LU$ is identically zero and is
dropped before closing, so that the closure sees the true integrand (only when it vanishes for every
parameter value: see `casmom.moments.common`).

This class is the one builder of every moment system: the open equations (mean, covariance,
invariants, derived quadratures) are written here once; a variant changes how $\mathbb{E}[\cdot]$
is closed and may add tracked moments through the hooks `MomentSystem._close`,
`MomentSystem._higher_block` and `MomentSystem._higher_initial` (`CumulantSystem` does).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from ..algebra.polynomial import polynomial_degree
from ..closures import Closure, MomentSymbols, resolve_closure
from ..closures.base import ClosedExpectation
from ..closures.gaussian import gaussian_series
from ..sde import SDE
from .common import (
    Equation,
    equations_of,
    invariant_integrands,
    quadrature_integrands,
    sym_from_triu,
    triu_indices,
    triu_of,
    unpack_triu,
)
from .invariants import InvarianceReport

__all__ = ["MomentSystem", "Equation", "DerivedInputs", "SolveCache", "triu_indices"]


#: Right-hand sides up to this many instructions get their common subexpressions merged at
#: build: ``ca.cse``'s cost grows faster than the expression, while what it saves per evaluation
#: pays back only over many solves (benchmarks/README.md, "Thresholds"); compiled code (sweeps,
#: ``Cvodes(compiled=True)``) gets the C compiler's own elimination either way.
CSE_MAX_INSTRUCTIONS = 50_000

@dataclass
class SolveCache:
    """What the solvers build once per system and reuse: integrators per (time grid, solver
    options) (at most `MAX_INTEGRATORS`, oldest dropped first), the one-interval
    steppers of the failure search per solver, the start function of
    `casmom.propagate`, the metadata fixed by the system, the compiled right-hand
    side per cache directory, the checked grids and the default parameters."""

    MAX_INTEGRATORS = 16
    integrators: dict = field(default_factory=dict)
    steppers: dict = field(default_factory=dict)
    compiled: dict = field(default_factory=dict)  # compiled and Jacobian-free right-hand sides (casmom.solver)
    start: object = None
    static_meta: dict | None = None
    grids: set = field(default_factory=set)  # time grids already checked (their bytes)
    defaults: tuple | None = None  # (values, pvec) of the SDE's default parameters
    refinement: dict = field(default_factory=dict)  # propagate's error estimate: {'system': refined system | why none}

    def integrator(self, key, build):
        """`integrators[key]`, built by `build()` on first use."""
        if key not in self.integrators:
            if len(self.integrators) >= self.MAX_INTEGRATORS:
                self.integrators.pop(next(iter(self.integrators)))
            self.integrators[key] = build()
        return self.integrators[key]


@dataclass(frozen=True)
class DerivedInputs:
    """What a derived output (`SDE.derived`) receives at the output times: validated
    `params`; per quadrature `phi`: `rates[name] = E_c[phi]` and ``integrals[name] =
    int_{t0}^t E_c[phi] ds`; per invariant: the closure's `mean`, `second_moment`` and,
    for a time-independent system, their rates `mean_rate`, `second_moment_rate`."""

    sde: SDE
    params: dict
    rates: dict
    integrals: dict
    invariants: dict


class MomentSystem:
    r"""The moment ODE of an [`SDE`][casmom.sde.SDE] under a closure, built once.

    Parameters
    ----------
    sde : SDE
        The Itô SDE $dx = f\,dt + g\,dB$, $\mathbb{E}[dB\,dB^\top] = Q\,dt$.
    closure : Closure or str
        How $\mathbb{E}[\varphi(X)]$ is written in the tracked moments: an object or a name
        (`'gaussian'`, `'linearized'`, `'gaussian:ut'`, ...). Default `'gaussian'`.
    check_invariants : bool
        Check $U_x^\top f \equiv 0$ for each declared invariant at random points (a `U` that
        fails is warned about and keeps its transport term). Default `True`.

    Attributes
    ----------
    rhs : casadi.Function
        `(t, m, p) -> dm/dt`, the closed right-hand side (module docstring).
    initial : casadi.Function
        `(mean0 (n), cov0 (n, n), p) -> m0` for $X_0 \sim N(\mu_0, \Sigma_0)$; the invariant
        moments are exact for a polynomial $U$.
    outputs : casadi.Function
        `m -> (mean, cov, E[U]..., Var U..., E[U^2]...)`.
    equations : tuple of Equation
        One per entry of `m`: how it was closed, the integrand's degree, and whether the
        propagated value is exact.
    """

    def __init__(self, sde: SDE, closure: Closure | str = "gaussian", *, check_invariants: bool = True):
        if not isinstance(sde, SDE):
            raise TypeError(f"{type(self).__name__} needs a casmom.SDE, got {type(sde).__name__}")
        if sde.sampling_only:
            raise ValueError(f"{sde.name!r} is for sampling only (casmom.monte_carlo): {sde.sampling_only}")
        self.sde = sde
        self.closure = self._accept_closure(closure)
        n = sde.n
        x = sde.state
        tri = triu_indices(n)
        mu = ca.SX.sym("mu", n)
        s = ca.SX.sym("S", len(tri))
        Sigma = sym_from_triu(s, n)
        self._sym = MomentSymbols(x, mu, Sigma)
        names = list(sde.state_names)
        self.state_names = tuple(names)
        self.invariant_names = tuple(sde.invariants)
        self.invariance: dict[str, InvarianceReport] = {}
        self.cache = SolveCache()
        high_sym, high_names = self._higher_symbols(mu, s)

        # Open equations, closed by self._close: mean, covariance (upper triangle), invariants.
        f = sde.drift
        dx = x - mu
        e_mean = self._close(f, "d/dt mean")
        cov_integrand = ca.mtimes(f, dx.T) + ca.mtimes(dx, f.T) + sde.diffusion_matrix
        closed = [e_mean, self._close(triu_of(cov_integrand), "d/dt cov")]
        eq_names = [f"mean[{nm}]" for nm in names] + [f"cov[{names[i]},{names[j]}]" for i, j in tri]
        inv_syms = []
        # Initial state X0 ~ N(mean0, cov0): symbols of the initial map (cov0 symmetrized).
        mean0, cov0 = ca.SX.sym("mean0", n), ca.SX.sym("cov0", n, n)
        sym0 = MomentSymbols(x, mean0, 0.5 * (cov0 + cov0.T))
        init_inv, init_labels = [], []
        for name, u in sde.invariants.items():
            ii = invariant_integrands(sde, name, u, check=check_invariants)
            if ii.invariance is not None:
                self.invariance[name] = ii.invariance
            inv_syms += [ii.mean, ii.var]
            closed += [self._close(ii.lu, f"d/dt E[{name}]"), self._close(ii.var_integrand, f"d/dt Var {name}")]
            eq_names += [f"{name}.mean", f"{name}.var"]
            e0, v0, how0 = self._initial_invariant(name, u, sym0)
            init_inv += [e0, v0]
            init_labels += [how0, how0]

        # Tracked moments beyond (mu, Sigma, invariants): none here (CumulantSystem: central moments).
        if high_names:
            closed.append(self._higher_block(e_mean.value))
            eq_names += list(high_names)

        # Derived outputs (casmom.bounds): q_k(t) = int_{t0}^t E_c[phi_k] ds, integrated alongside, last.
        quads = quadrature_integrands(sde)
        self.quadrature_names = tuple(qn for qn, _, _ in quads)
        q_syms = [q for _, q, _ in quads]
        closed += [self._close(phi, f"quadrature {qn!r}") for qn, _, phi in quads]
        eq_names += [f"quad[{qn}]" for qn in self.quadrature_names]

        m = ca.vertcat(mu, s, *inv_syms, high_sym, *q_syms)
        p = sde.param_vector
        rhs = ca.vertcat(*[c.value for c in closed])
        self.rhs = ca.Function("rhs", [sde.time, m, p], [rhs], ["t", "m", "p"], ["dm"])
        if self.rhs.n_instructions() <= CSE_MAX_INSTRUCTIONS:
            # Identical subexpressions merged (same operations, so the same numbers): each
            # evaluation runs 10-25 % fewer instructions (rigid body, Gaussian: 305 -> 227)
            rhs = ca.cse(rhs)
            self.rhs = ca.Function("rhs", [sde.time, m, p], [rhs], ["t", "m", "p"], ["dm"])
        self._m_sym = m
        self._p_sym = p
        self._rhs_expr = rhs
        self.size = m.shape[0]
        self.names = tuple(eq_names)

        # Per-equation exactness and its transitive closure through the dependencies.
        own = [e for c in closed for e in c.exactness]
        rules = [r for c in closed for r in (c.rules or (c.rule,) * len(c.exactness))]
        degs = [d for c in closed for d in c.degree]
        initial = ["exact"] * (n + len(tri)) + init_labels + ["exact"] * (high_sym.numel() + len(q_syms))
        self.equations = equations_of(eq_names, own, degs, rules, rhs, m, initial)

        # Initial moments of a Gaussian initial state.
        cov0s = sym0.Sigma
        init = [mean0, triu_of(cov0s), *init_inv, *self._higher_initial(cov0s), ca.SX.zeros(len(q_syms), 1)]
        self.initial = ca.Function(
            "initial", [mean0, cov0, p], [ca.vertcat(*init)], ["mean0", "cov0", "p"], ["m0"]
        )

        # Output map m -> (mean, cov, E[U], Var U, E[U^2]).
        outs = [mu, Sigma]
        onames = ["mean", "cov"]
        for k, name in enumerate(self.invariant_names):
            eu, vu = inv_syms[2 * k], inv_syms[2 * k + 1]
            outs += [eu, vu, vu + eu**2]
            onames += [f"{name}_mean", f"{name}_var", f"{name}_second_moment"]
        self.outputs = ca.Function("outputs", [m], outs, ["m"], onames)

    # -- the builder's hooks (a variant overrides them; see CumulantSystem) -----------------
    def _accept_closure(self, closure: Closure | str) -> Closure:
        """The closure this system is built with (checked for the pairing)."""
        return resolve_closure(closure)

    def _close(self, phi: ca.SX, what: str) -> ClosedExpectation:
        """``E_c[vec(phi)]`` in the tracked moments, with per-entry exactness, degree and rule."""
        return self.closure.expectation(phi, self._sym, what=what)

    def _higher_symbols(self, mu: ca.SX, s: ca.SX) -> tuple[ca.SX, tuple[str, ...]]:
        """Symbols and equation names of tracked moments beyond ``(mu, Sigma)`` and the
        invariants, packed after the invariants (none here)."""
        return ca.SX(0, 1), ()

    def _higher_block(self, dmu: ca.SX) -> ClosedExpectation:
        """The closed right-hand sides of the moments of `_higher_symbols` (``dmu``:
        the closed ``d/dt mu``)."""
        raise NotImplementedError(f"{type(self).__name__} tracks no higher moments")

    def _higher_initial(self, cov0: ca.SX) -> list:
        """Initial values of the moments of `_higher_symbols` for ``X0 ~ N(mean0, cov0)``."""
        return []

    # -- what a solver needs -------------------------------------------------------
    def dae(self) -> dict:
        """The moment ODE as a CasADi DAE dict `{'t', 'x', 'p', 'ode'}`: `dm/dt = rhs(t, m, p)`, the SX
        expressions themselves (casmom's own integrators come from `casmom.solver.integrator`)."""
        return {"t": self.sde.time, "x": self._m_sym, "p": self._p_sym, "ode": self._rhs_expr}

    def _initial_invariant(self, name: str, u: ca.SX, sym0: MomentSymbols) -> tuple[ca.SX, ca.SX, str]:
        """``E[U]``, ``Var U`` under ``X0 ~ N(mean0, cov0)`` and how they were computed:
        ``'exact'`` for polynomial ``U`` (the Gaussian series), else through this system's
        closure (with a warning), labelled by the closure's rule -- then neither value is exact."""
        deg = polynomial_degree(u, sym0.x)
        centre = ca.substitute(u, sym0.x, sym0.mu)
        if deg is not None:
            e = gaussian_series(u, sym0, deg // 2)
            e2 = gaussian_series((u - centre) ** 2, sym0, deg)
            how = "exact"
        else:
            ce = self.closure.expectation(u, sym0, what=f"initial E[{name}]")
            warnings.warn(
                f"invariant {name!r} is not a polynomial: its initial moments E[{name}], Var {name} "
                f"come from the {self.closure.name!r} closure ({ce.rule}), not an exact Gaussian expectation",
                stacklevel=3,
            )
            e = ce.value
            e2 = self.closure.expectation((u - centre) ** 2, sym0, what=f"initial Var {name}").value
            how = f"{self.closure.name} closure ({ce.rule})"
        var = e2 - (e - centre) ** 2
        return e, var, how

    # -- conveniences ------------------------------------------------------
    def unpack(self, M: np.ndarray) -> tuple[np.ndarray, np.ndarray, dict[str, tuple[np.ndarray, np.ndarray]]]:
        """Packed moments `M (size, nt)` -> `mean (nt,n)`, symmetric `cov (nt,n,n)`,
        `{U: (E[U] (nt,), Var U (nt,))}` -- the numpy twin of `outputs`."""
        M = np.asarray(M, dtype=float)
        if M.ndim == 1:
            M = M[:, None]
        n = self.n
        mean = M[:n].T.copy()
        base = n + n * (n + 1) // 2
        cov = unpack_triu(M[n:base], n)
        inv = {
            name: (M[base + 2 * k].copy(), M[base + 2 * k + 1].copy()) for k, name in enumerate(self.invariant_names)
        }
        return mean, cov, inv

    def extra_outputs(self, M: np.ndarray, params=None) -> dict[str, dict[str, np.ndarray]]:
        """Series of the SDE's derived outputs (`sde.derived`, e.g. the bounds of
        `casmom.bounds`) from packed moments `M (size, nt)`: invariant name ->
        {series name -> (nt,)}.  Called by `casmom.propagate` for `Solution.invariants[U].extra`."""
        if not self.sde.derived:
            return {}
        M = np.asarray(M, dtype=float)
        M = M[:, None] if M.ndim == 1 else M
        values = self.sde.resolve_params(params)
        pvec = self.sde.flat_params(values)
        nt = M.shape[1]
        # Quadrature integrands do not depend on t (checked by the SDE), so t = 0 is exact for them.
        R = np.array(self.rhs.map(nt)(0.0, M, np.repeat(pvec[:, None], nt, axis=1)), dtype=float).reshape(self.size, nt)
        base = self.size - len(self.quadrature_names)
        rates = {qn: R[base + k] for k, qn in enumerate(self.quadrature_names)}
        integrals = {qn: M[base + k] for k, qn in enumerate(self.quadrature_names)}
        timeless = not ca.depends_on(self._rhs_expr, self.sde.time)
        inv = {}
        off = self.n + self.n * (self.n + 1) // 2
        for k, name in enumerate(self.invariant_names):
            e, v = M[off + 2 * k], M[off + 2 * k + 1]
            series = {"mean": e, "second_moment": v + e**2}
            if timeless:  # the closure's own rates (d/dt E[U^2] = d/dt Var U + 2 E[U] d/dt E[U])
                series["mean_rate"] = R[off + 2 * k]
                series["second_moment_rate"] = R[off + 2 * k + 1] + 2 * e * R[off + 2 * k]
            inv[name] = series
        inputs = DerivedInputs(self.sde, values, rates, integrals, inv)
        out: dict[str, dict[str, np.ndarray]] = {}
        for item in self.sde.derived:
            for name, series in item.extras(inputs).items():
                if name not in self.invariant_names:
                    raise ValueError(
                        f"derived output {item!r} names invariant {name!r}; declared: {self.invariant_names}"
                    )
                out.setdefault(name, {}).update(series)
        return out

    def higher_moments(self, M: np.ndarray) -> dict[str, np.ndarray]:
        """Tracked moments beyond `(mu, Sigma)` from packed moments `M (size, nt)`, by name
        (none here; `CumulantSystem` returns its central moments of order >= 3)."""
        return {}

    @property
    def n(self) -> int:
        return self.sde.n

    @property
    def exact(self) -> bool:
        """True when every propagated moment is exact (e.g. a linear SDE)."""
        return all(e.value_exact for e in self.equations)

    def exactness(self) -> dict[str, dict]:
        """Per equation (see `Equation`): ``rhs_closure`` -- how its own right-hand side
        was closed; ``value_exact`` -- whether the propagated value is exact (own closure,
        initial value and every dependency, transitively); ``degree``, ``rule``, ``initial``."""
        return {e.name: e.report() for e in self.equations}

    def entry_degrees(self) -> np.ndarray:
        """Per entry of the packed state, its order as a moment of ``x`` (mean 1, covariance 2,
        a tracked central moment its order), ``-1``/``-2`` for an invariant's ``E[U]``/``Var U``,
        ``0`` for a derived quadrature: the scale a growth bound of the entry is measured in
        (``casmom.propagate``'s growth guard)."""
        out = []
        for name in self.names:
            if name.startswith("mean["):
                out.append(1)
            elif name.startswith("cov["):
                out.append(2)
            elif name.startswith("central["):  # 'central[w1^2*w3]': the exponents add up
                out.append(sum(int(f.partition("^")[2] or 1) for f in name[8:-1].split("*")))
            elif name.endswith(".mean") and name[:-5] in self.invariant_names:
                out.append(-1)
            elif name.endswith(".var") and name[:-4] in self.invariant_names:
                out.append(-2)
            else:
                out.append(0)
        return np.array(out, dtype=int)

    @property
    def static_meta(self) -> dict:
        """The part of every solution's metadata fixed by the system (built once)."""
        cache = self.cache
        if cache.static_meta is None:
            cache.static_meta = {
                "model": self.sde.name,
                "closure": self.closure.describe(),
                "exact": self.exact,
                "equations": self.exactness(),
                "invariance": self.describe()["invariance"],
                "units": dict(self.sde.units),
            }
        return cache.static_meta

    def describe(self) -> dict:
        return {
            "model": self.sde.name,
            "closure": self.closure.describe(),
            "size": self.size,
            "state_names": list(self.state_names),
            "invariants": list(self.invariant_names),
            "invariance": {
                k: {"invariant": r.invariant, "max_relative_residual": r.max_relative_residual, "basis": r.basis}
                for k, r in self.invariance.items()
            },
            "exact": self.exact,
            "equations": self.exactness(),
        }

    def __repr__(self) -> str:
        return (
            f"MomentSystem({self.sde.name!r}, closure={self.closure.name!r}, size={self.size}, "
            f"exact={self.exact})"
        )
