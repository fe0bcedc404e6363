"""The closed moment system: packed moment state, right-hand side, initial and output maps.

Packed state ``m`` (all column vectors, in this order)::

    mu            (n)            E[X]
    triu(Sigma)   (n(n+1)/2)     Cov X, upper triangle, column-major (i <= j)
    per invariant U, in declared order:
        E[U], Var U  (2)

Right-hand side (the generator ``L`` of :mod:`casmom.generator`, closed by the
chosen closure ``E_c``)::

    d/dt mu     = E_c[f]
    d/dt Sigma  = E_c[f (x-mu)^T + (x-mu) f^T + D]
    d/dt E[U]   = E_c[L U]
    d/dt Var U  = E_c[2 (U - E[U]) L U + U_x^T D U_x]

The last line is ``d/dt E[U^2] - 2 E[U] d/dt E[U]`` with ``L(U^2) = 2 U L U + U_x^T D
U_x``; carrying ``Var U`` rather than ``E[U^2]`` avoids the cancellation of
``E[U^2] - E[U]^2`` when the spread is small against the mean.  For a verified
invariant the term ``U_x^T f`` of ``L U`` is identically zero and is dropped before
closing, so that the closure sees the true integrand.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from ..algebra.polynomial import polynomial_degree
from ..closures import Closure, MomentSymbols, resolve_closure
from ..closures.base import Exactness
from ..closures.gaussian import gaussian_series
from ..generator import diffusion_part, drift_part
from ..invariants import InvarianceReport, check_invariance
from ..sde import SDE

__all__ = ["MomentSystem", "Equation", "DerivedInputs", "SolveCache", "triu_indices"]


def triu_indices(n: int) -> list[tuple[int, int]]:
    """Upper-triangle index pairs ``(i, j)``, ``i <= j``, column-major: the packing of Sigma."""
    return [(i, j) for j in range(n) for i in range(j + 1)]


@dataclass(frozen=True)
class Equation:
    """One scalar moment equation: its name, how its right-hand side was closed, the
    integrand's polynomial degree, and whether the propagated value is exact
    (its own closure exact and every moment it depends on, transitively, too)."""

    name: str
    closure: Exactness
    degree: int | None
    exact: bool
    depends_on: tuple[str, ...]
    rule: str = ""  # how the closure evaluated it: 'isserlis', a cubature rule's label, ...


@dataclass
class SolveCache:
    """What the solvers build once per system and reuse: integrators per (time grid, solver
    options) (at most :attr:`MAX_INTEGRATORS`, oldest dropped first), the one-interval
    steppers of the failure search per solver, the start function of
    :func:`casmom.propagate`, the metadata fixed by the system, and the compiled right-hand
    side per cache directory."""

    MAX_INTEGRATORS = 16
    integrators: dict = field(default_factory=dict)
    steppers: dict = field(default_factory=dict)
    compiled: dict = field(default_factory=dict)
    start: object = None
    static_meta: dict | None = None
    refinement: dict = field(default_factory=dict)  # propagate's error estimate: {'system': refined system | why none}

    def integrator(self, key, build):
        """``integrators[key]``, built by ``build()`` on first use."""
        if key not in self.integrators:
            if len(self.integrators) >= self.MAX_INTEGRATORS:
                self.integrators.pop(next(iter(self.integrators)))
            self.integrators[key] = build()
        return self.integrators[key]


@dataclass(frozen=True)
class DerivedInputs:
    """What a derived output (``SDE.derived``) receives at the output times: validated
    ``params``; per quadrature ``phi``: ``rates[name] = E_c[phi]`` and ``integrals[name] =
    int_{t0}^t E_c[phi] ds``; per invariant: the closure's ``mean``, ``second_moment`` and,
    for a time-independent system, their rates ``mean_rate``, ``second_moment_rate``."""

    sde: SDE
    params: dict
    rates: dict
    integrals: dict
    invariants: dict


class MomentSystem:
    """The moment ODE of an :class:`~casmom.sde.SDE` under a closure, built once.

    Attributes
    ----------
    rhs : casadi.Function ``(t, m, p) -> dm/dt``
    initial : casadi.Function ``(mean0 (n), cov0 (n,n), p) -> m0`` (Gaussian initial
        state; invariant moments exact for polynomial ``U``)
    outputs : casadi.Function ``m -> (mean, cov, E[U]..., Var U..., E[U^2]...)``
    equations : tuple of :class:`Equation`, one per entry of ``m``
    """

    def __init__(self, sde: SDE, closure: Closure | str = "gaussian", *, check_invariants: bool = True):
        if not isinstance(sde, SDE):
            raise TypeError(f"MomentSystem needs a casmom.SDE, got {type(sde).__name__}")
        self.sde = sde
        self.closure = resolve_closure(closure)
        n = sde.n
        x = sde.state
        tri = triu_indices(n)
        mu = ca.SX.sym("mu", n)
        s = ca.SX.sym("S", len(tri))
        Sigma = ca.SX.zeros(n, n)
        for k, (i, j) in enumerate(tri):
            Sigma[i, j] = s[k]
            Sigma[j, i] = s[k]
        sym = MomentSymbols(x, mu, Sigma)
        names = list(sde.state_names)
        self.state_names = tuple(names)
        self.invariant_names = tuple(sde.invariants)
        self.invariance: dict[str, InvarianceReport] = {}
        self.cache = SolveCache()

        eq_names = [f"mean[{nm}]" for nm in names] + [f"cov[{names[i]},{names[j]}]" for i, j in tri]
        closed = []
        f = sde.drift
        D = sde.diffusion_matrix
        dx = x - mu
        e_mean = self.closure.expectation(f, sym, what="d/dt mean")
        cov_integrand = ca.mtimes(f, dx.T) + ca.mtimes(dx, f.T) + D
        cov_upper = ca.vertcat(*[cov_integrand[i, j] for i, j in tri])
        e_cov = self.closure.expectation(cov_upper, sym, what="d/dt cov")
        closed += [e_mean, e_cov]

        inv_syms = []
        for name, u in sde.invariants.items():
            eu = ca.SX.sym(f"E_{name}")
            vu = ca.SX.sym(f"Var_{name}")
            inv_syms += [eu, vu]
            transport = drift_part(u, sde)
            if check_invariants:
                rep = check_invariance(sde, name, u)
                self.invariance[name] = rep
                if rep.invariant:
                    transport = ca.SX(0)
            lu = transport + diffusion_part(u, sde)
            ux = ca.gradient(u, x)
            e_lu = self.closure.expectation(lu, sym, what=f"d/dt E[{name}]")
            var_integrand = 2 * (u - eu) * lu + ca.mtimes([ux.T, D, ux])
            if not ca.depends_on(lu, x):
                # L U free of x (rigid-body K, two-body energy): E[2 (U - E U) L U] = 0 for any
                # distribution, so the closure must not see (and approximate) that term.
                var_integrand = ca.mtimes([ux.T, D, ux])
            e_var = self.closure.expectation(var_integrand, sym, what=f"d/dt Var {name}")
            closed += [e_lu, e_var]
            eq_names += [f"{name}.mean", f"{name}.var"]

        # Derived outputs (casmom.bounds): q_k(t) = int_{t0}^t E_c[phi_k] ds, integrated alongside.
        q_syms = []
        self.quadrature_names = tuple(qn for item in sde.derived for qn in item.quadratures())
        for item in sde.derived:
            for qn, phi in item.quadratures().items():
                q_syms.append(ca.SX.sym(f"q_{qn}"))
                closed.append(self.closure.expectation(phi, sym, what=f"quadrature {qn!r}"))
                eq_names.append(f"quad[{qn}]")

        m = ca.vertcat(mu, s, *inv_syms, *q_syms)
        rhs = ca.vertcat(*[c.value for c in closed])
        p = sde.param_vector
        self._m_sym = m
        self._p_sym = p
        self._rhs_expr = rhs
        self.size = m.shape[0]
        self.rhs = ca.Function("rhs", [sde.time, m, p], [rhs], ["t", "m", "p"], ["dm"])

        # Per-equation exactness and its transitive closure through the dependencies.
        own: list[Exactness] = [e for c in closed for e in c.exactness]
        rules = [r for c in closed for r in (c.rules or (c.rule,) * len(c.exactness))]
        degs = [d for c in closed for d in c.degree]
        dep = np.array(ca.DM(ca.jacobian(rhs, m).sparsity(), 1), dtype=bool)
        exact = np.array([o == "exact" for o in own])
        changed = True
        while changed:
            new = exact & np.array([exact[dep[i]].all() for i in range(self.size)])
            changed = bool((new != exact).any())
            exact = new
        self.equations = tuple(
            Equation(
                eq_names[i], own[i], degs[i], bool(exact[i]),
                tuple(eq_names[j] for j in np.flatnonzero(dep[i])), rules[i],
            )
            for i in range(self.size)
        )
        self.names = tuple(eq_names)

        # Initial moments of a Gaussian initial state.
        mean0 = ca.SX.sym("mean0", n)
        cov0 = ca.SX.sym("cov0", n, n)
        cov0s = 0.5 * (cov0 + cov0.T)
        sym0 = MomentSymbols(x, mean0, cov0s)
        init = [mean0, ca.vertcat(*[cov0s[i, j] for i, j in tri])]
        for name, u in sde.invariants.items():
            init += list(self._initial_invariant(name, u, sym0))
        init += [ca.SX.zeros(len(q_syms), 1)]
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

    # -- what a solver needs -------------------------------------------------------
    def dae(self) -> dict:
        """The moment ODE as a CasADi DAE dict ``{'t', 'x', 'p', 'ode'}`` (SX): ``dm/dt = rhs(t, m, p)``."""
        return {"t": self.sde.time, "x": self._m_sym, "p": self._p_sym, "ode": self._rhs_expr}

    def stepper_dae(self) -> dict:
        """One interval ``[t0, t0 + h]`` over ``tau in [0, 1]``: ``dm/dtau = h rhs(t0 + h tau, m, p)``,
        parameters ``(p, t0, h)`` -- the failure search steps with it without one integrator per interval."""
        tau, t0, h = ca.SX.sym("tau"), ca.SX.sym("t0"), ca.SX.sym("h")
        ode = h * ca.substitute(self._rhs_expr, self.sde.time, t0 + h * tau)
        return {"t": tau, "x": self._m_sym, "p": ca.vertcat(self._p_sym, t0, h), "ode": ode}

    def _initial_invariant(self, name: str, u: ca.SX, sym0: MomentSymbols) -> tuple[ca.SX, ca.SX]:
        """``E[U]`` and ``Var U`` under ``X0 ~ N(mean0, cov0)``: exact for polynomial ``U``
        (series), else through this system's closure (with a warning)."""
        deg = polynomial_degree(u, sym0.x)
        centre = ca.substitute(u, sym0.x, sym0.mu)
        if deg is not None:
            e = gaussian_series(u, sym0, deg // 2)
            e2 = gaussian_series((u - centre) ** 2, sym0, deg)
        else:
            ce = self.closure.expectation(u, sym0, what=f"initial E[{name}]")
            warnings.warn(
                f"invariant {name!r} is not a polynomial: its initial moments E[{name}], Var {name} "
                f"come from the {self.closure.name!r} closure ({ce.rule}), not an exact Gaussian expectation",
                stacklevel=3,
            )
            e = ce.value
            e2 = self.closure.expectation((u - centre) ** 2, sym0, what=f"initial Var {name}").value
        var = e2 - (e - centre) ** 2
        return e, var

    # -- conveniences ------------------------------------------------------
    def unpack(self, M: np.ndarray) -> tuple[np.ndarray, np.ndarray, dict[str, tuple[np.ndarray, np.ndarray]]]:
        """Packed moments ``M (size, nt)`` -> ``mean (nt,n)``, symmetric ``cov (nt,n,n)``,
        ``{U: (E[U] (nt,), Var U (nt,))}`` -- the numpy twin of :attr:`outputs`."""
        M = np.asarray(M, dtype=float)
        if M.ndim == 1:
            M = M[:, None]
        n = self.n
        nt = M.shape[1]
        mean = M[:n].T.copy()
        cov = np.empty((nt, n, n))
        for k, (i, j) in enumerate(triu_indices(n)):
            cov[:, i, j] = cov[:, j, i] = M[n + k]
        base = n + n * (n + 1) // 2
        inv = {name: (M[base + 2 * k].copy(), M[base + 2 * k + 1].copy()) for k, name in enumerate(self.invariant_names)}
        return mean, cov, inv

    def extra_outputs(self, M: np.ndarray, params=None) -> dict[str, dict[str, np.ndarray]]:
        """Series of the SDE's derived outputs (``sde.derived``, e.g. the bounds of
        :mod:`casmom.bounds`) from packed moments ``M (size, nt)``: invariant name ->
        {series name -> (nt,)}.  Called by :func:`casmom.propagate` for ``Solution.invariants[U].extra``."""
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
        """Tracked moments beyond ``(mu, Sigma)`` from packed moments ``M (size, nt)``, by name
        (none here; :class:`~casmom.moments.CumulantSystem` returns its central moments of order >= 3)."""
        return {}

    @property
    def n(self) -> int:
        return self.sde.n

    @property
    def exact(self) -> bool:
        """True when every propagated moment is exact (e.g. a linear SDE)."""
        return all(e.exact for e in self.equations)

    def exactness(self) -> dict[str, dict]:
        """Per equation: closure status, integrand degree, exact (transitively)."""
        return {
            e.name: {"closure": e.closure, "degree": e.degree, "exact": e.exact, "rule": e.rule} for e in self.equations
        }

    def describe(self) -> dict:
        return {
            "model": self.sde.name,
            "closure": self.closure.describe(),
            "size": self.size,
            "state_names": list(self.state_names),
            "invariants": list(self.invariant_names),
            "invariance": {
                k: {"invariant": r.invariant, "max_relative_residual": r.max_relative_residual}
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
