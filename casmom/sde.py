r"""The stochastic differential equation a user writes, frozen and validated.

An Itô SDE

$$
dx = f(t, x, p)\,dt + g(t, x, p)\,dB, \qquad \mathbb{E}[dB\,dB^\top] = Q(t, p)\,dt .
$$

Everything symbolic is CasADi `SX`; every numeric value a user passes is checked
here, before it reaches CasADi, so a wrong size or a missing parameter is a
`ValueError` that names it.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from functools import cached_property
from types import MappingProxyType

import casadi as ca
import numpy as np

from .algebra.linalg import cholesky_sx
from .checks import check_covariance, check_diffusion_matrix

__all__ = ["Param", "SDE"]


def _shape_of(sym: ca.SX) -> tuple[int, ...]:
    """User-facing shape of a CasADi symbol: (1,1) -> (), (k,1) -> (k,), else (r,c)."""
    r, c = sym.shape
    if (r, c) == (1, 1):
        return ()
    if c == 1:
        return (r,)
    return (r, c)


def _hashes(expr: ca.SX) -> set[int]:
    return {s.element_hash() for s in ca.symvar(expr)}


@dataclass(frozen=True)
class Param:
    r"""A named model parameter: its CasADi symbol and, optionally, a default value.

    Parameters
    ----------
    name : str
        A Python identifier; the key of the parameter in `params=` mappings and results.
    symbol : casadi.SX
        The purely symbolic `SX` (or `MX`) the model's expressions use.
    default : array_like, optional
        Value used when a call does not give one; validated like any other value.
    unit, description : str
        Labels for results, plots and error messages.
    positive : bool
        The parameter must be $> 0$ element-wise (an inertia, a gravitational parameter).
    nonnegative : bool
        The parameter must be $\ge 0$ element-wise (a noise intensity).

    Raises
    ------
    TypeError
        If `symbol` is not purely symbolic.
    ValueError
        If `name` is not an identifier or `default` does not fit.
    """

    name: str
    symbol: ca.SX
    default: np.ndarray | None = None
    unit: str = ""
    description: str = ""
    positive: bool = False
    nonnegative: bool = False

    def __post_init__(self) -> None:
        if not isinstance(self.symbol, (ca.SX, ca.MX)) or not self.symbol.is_valid_input():
            raise TypeError(
                f"Param {self.name!r}: symbol must be a purely symbolic casadi.SX (or MX) "
                f"(e.g. ca.SX.sym({self.name!r}, 3)), got {type(self.symbol).__name__}"
            )
        if not self.name.isidentifier():
            raise ValueError(f"Param name {self.name!r} is not a Python identifier")
        if self.default is not None:
            object.__setattr__(self, "default", self.validate(self.default))

    @property
    def shape(self) -> tuple[int, ...]:
        return _shape_of(self.symbol)

    @property
    def size(self) -> int:
        return int(self.symbol.numel())

    def validate(self, value) -> np.ndarray:
        """`value` as a float array of this parameter's shape.

        Raises
        ------
        ValueError
            If `value` is not numeric, has another shape, is not finite, or breaks
            `positive` / `nonnegative`.
        """
        try:
            arr = np.asarray(value, dtype=float)
        except (TypeError, ValueError) as exc:
            raise ValueError(
                f"parameter {self.name!r}: expected numbers of shape {self.shape}, "
                f"got {value!r} ({type(value).__name__})"
            ) from exc
        if arr.shape != self.shape:
            if arr.size == self.size and arr.squeeze().shape == tuple(
                d for d in self.shape if d != 1
            ):
                arr = arr.reshape(self.shape)
            else:
                raise ValueError(
                    f"parameter {self.name!r}: expected shape {self.shape}, got shape "
                    f"{arr.shape} (value {np.array2string(arr, threshold=12)})"
                )
        if not np.all(np.isfinite(arr)):
            raise ValueError(f"parameter {self.name!r}: value has NaN or inf: {arr}")
        if self.positive and np.any(arr <= 0):
            raise ValueError(
                f"parameter {self.name!r} must be > 0 element-wise ({self.description or 'declared positive'}), "
                f"got {arr}"
            )
        if self.nonnegative and np.any(arr < 0):
            raise ValueError(
                f"parameter {self.name!r} must be >= 0 element-wise "
                f"({self.description or 'declared non-negative'}), got {arr}"
            )
        return arr

    def flat(self, value: np.ndarray) -> np.ndarray:
        """Column-major flattening, matching `ca.vec` of the symbol."""
        return np.asarray(value, dtype=float).reshape(self.symbol.shape, order="F").ravel(order="F")


@dataclass(frozen=True, eq=False)
class SDE:
    r"""An Itô SDE $dx = f(t,x,p)\,dt + g(t,x,p)\,dB$ with $\mathbb{E}[dB\,dB^\top] = Q(t,p)\,dt$,
    or a pure-jump process.

    Written in `casadi.SX`, or entirely in `casadi.MX` (then expanded to `SX` once, here: the
    closures work element-wise; an `MX` operation without an `SX` form is a `TypeError`).

    Parameters
    ----------
    state : casadi.SX (n, 1)
        Purely symbolic state vector $x$.
    drift : casadi.SX (n, 1) or None
        $f(t, x, p)$; for a jump process (`jumps`) it must be `None` (it is then
        $\sum_r a_r s_r$).
    diffusion : casadi.SX (n, m), optional
        $g(t, x, p)$. May be `None` when `diffusion_matrix` is given; the Monte Carlo then
        samples with a Cholesky factor of $D$ evaluated along each path
        ([`cholesky_sx`][casmom.algebra.linalg.cholesky_sx]; `diffusion_source` says which).
    noise_cov : casadi.SX or array (m, m), optional
        $Q(t, p)$, symmetric positive semi-definite; may not depend on $x$.
        Defaults to the identity.
    time : casadi.SX scalar, optional
        The time symbol, if $f$, $g$ or $Q$ depend on time.
    params : sequence of Param
        Every symbol other than $x$ and $t$ must belong to a declared parameter.
    invariants : mapping of str to scalar casadi.SX
        Scalar functions $U(x, p)$, invariants of the noise-free system
        ($U_x^\top f = 0$); their first two moments are propagated.
    state_names : sequence of str, optional
        One label per state for results and plots (default `x0`, `x1`, ...).
    name : str
        The model's name in results and messages.
    units : mapping of str to str
        Units of states, parameters and invariants, by name, for plots.
    derived : sequence of derived outputs, optional
        Objects with `quadratures() -> {name: scalar SX phi(x, p)}` and
        `extras(inputs) -> {invariant: {series: array}}` (e.g. the angular-momentum
        bounds of [`casmom.bounds`][casmom.bounds]): each $\mathbb{E}[\varphi]$ is closed and
        integrated alongside the moments, and `extras` turns them into further series of an
        invariant (`Solution.invariants[U].extra`).
    diffusion_matrix : casadi.SX (n, n), optional
        $D(t, x, p)$, the infinitesimal covariance of the increments, used by every closure.
        Defaults to $g Q g^\top$. Give it when $D$ has a simpler (polynomial) form than
        $g Q g^\top$ -- the chemical Langevin equation's $S \operatorname{diag}(a(x)) S^\top$
        against $g = S \operatorname{diag}(\sqrt{a(x)})$ -- or when no square root is at hand.
        It must be symmetric and positive semi-definite where the process lives (checked at the
        initial mean by [`propagate`][casmom.propagate.propagate]). With both $g$ and $D$,
        $g Q g^\top = D$ is checked at test points, for the default parameters and drawn ones
        (also for parameters without defaults), singular $D$ included: it must hold at one
        point at least for each parameter value.
    sampling_only : str
        Non-empty for a model meant for sampling only, saying why its moments cannot be closed
        (e.g. the Langevin equation's counter of clipped propensities,
        `ReactionNetwork.cle(count_clipped=True)`): `make_system` refuses it with that reason.
    jumps : sequence of (stoichiometry, propensity), optional
        A pure-jump Markov process (a reaction network): each jump $x \to x + s_r$
        (`s_r` of shape (n,), integers) fires at rate $a_r(t, x, p)$ (a scalar `SX`). Its
        generator

        $$
        L\varphi = \sum_r a_r\,\big(\varphi(x + s_r) - \varphi(x)\big)
        $$

        ([`generator`][casmom.generator.generator]) replaces the Itô one, so the moment
        equations are those of the chemical master equation; `drift` and `diffusion_matrix`
        are then $\sum_r a_r s_r$ and $\sum_r a_r s_r s_r^\top$ (the first two moment
        equations of the master equation and of its Langevin approximation coincide; the
        higher ones do not).

    Raises
    ------
    TypeError
        A state, time or parameter that is not purely symbolic; an `MX` model with an
        operation that has no `SX` form.
    ValueError
        Shapes that do not match the state, undeclared free symbols, duplicate names, a $Q$
        that depends on $x$, a $D$ that is not symmetric or differs from $g Q g^\top$.
    """

    state: ca.SX
    drift: ca.SX | None
    diffusion: ca.SX | None = None
    noise_cov: ca.SX | None = None
    time: ca.SX | None = None
    params: tuple[Param, ...] = ()
    invariants: Mapping[str, ca.SX] = field(default_factory=dict)
    state_names: tuple[str, ...] | None = None
    name: str = "sde"
    units: Mapping[str, str] = field(default_factory=dict)
    derived: tuple = ()
    diffusion_matrix: ca.SX | None = None
    jumps: tuple = ()
    sampling_only: str = ""
    #: How the Monte Carlo gets its noise factor: 'g' (given) or 'cholesky(D)' (per path).
    diffusion_source: str = field(default="g", init=False)

    def __post_init__(self) -> None:
        if not isinstance(self.sampling_only, str):
            raise TypeError(f"SDE(sampling_only=...) must be a string (why the model is for sampling only), "
                            f"got {self.sampling_only!r}")
        if isinstance(self.state, ca.MX):
            self._expand_mx()
        x = self.state
        if not isinstance(x, ca.SX) or not x.is_valid_input() or x.shape[1] != 1:
            raise TypeError(
                "SDE state must be a purely symbolic SX column, e.g. ca.SX.sym('x', 3); "
                f"got {type(x).__name__} of shape {getattr(x, 'shape', None)}"
            )
        n = x.shape[0]
        jumps = _jumps(self.jumps, n)
        D_given = None if self.diffusion_matrix is None else ca.SX(self.diffusion_matrix)
        if jumps:
            f_jump = sum((a * ca.DM(s) for s, a in jumps), ca.SX.zeros(n, 1))
            D_jump = sum((a * ca.DM(np.outer(s, s)) for s, a in jumps), ca.SX.zeros(n, n))
            if self.drift is not None or D_given is not None:
                raise ValueError(
                    "SDE with jumps: the drift and diffusion_matrix follow from the jumps (sum_r a_r s_r and "
                    "sum_r a_r s_r s_r^T); pass drift=None and no diffusion_matrix"
                )
            f, D_given = f_jump, D_jump
        elif self.drift is None:
            raise ValueError("SDE drift is required (None only for a jump process given by jumps=...)")
        else:
            f = ca.SX(self.drift)
        if f.shape != (n, 1):
            if f.shape == (1, n):
                f = f.T
            else:
                raise ValueError(f"SDE drift must have shape ({n}, 1) to match the state, got {f.shape}")
        if D_given is not None and D_given.shape != (n, n):
            raise ValueError(f"SDE diffusion_matrix D must be ({n}, {n}), got shape {D_given.shape}")
        source = "g"
        if self.diffusion is None:
            if D_given is None:
                raise ValueError(
                    "SDE needs a diffusion: g (with noise_cov Q) or diffusion_matrix D = g Q g^T; "
                    "for a noise-free model pass g = ca.SX.zeros(n, 1)"
                )
            if self.noise_cov is not None:
                raise ValueError("SDE noise_cov Q goes with a diffusion g; with diffusion_matrix D alone leave it out")
            g = cholesky_sx(D_given)
            source = "cholesky(D)"
        else:
            g = ca.SX(self.diffusion)
        if g.shape[0] != n:
            raise ValueError(
                f"SDE diffusion must have {n} rows (one per state), got shape {g.shape}; "
                f"for scalar noise pass an ({n}, 1) column"
            )
        m = g.shape[1]
        Q = ca.SX.eye(m) if self.noise_cov is None else ca.SX(self.noise_cov)
        if Q.shape != (m, m):
            raise ValueError(
                f"SDE noise_cov Q must be ({m}, {m}) to match the {m} diffusion columns, got {Q.shape}"
            )
        D = ca.mtimes([g, Q, g.T]) if D_given is None else D_given
        t = ca.SX.sym("t") if self.time is None else self.time
        if not isinstance(t, ca.SX) or not t.is_valid_input() or t.numel() != 1:
            raise TypeError("SDE time must be a scalar symbol, e.g. ca.SX.sym('t')")
        if ca.depends_on(Q, x):
            raise ValueError("SDE noise_cov Q(t, p) must not depend on the state x; move that dependence into g")
        params = tuple(self.params.values()) if isinstance(self.params, Mapping) else tuple(self.params)
        for prm in params:
            if not isinstance(prm, Param):
                raise TypeError(f"SDE params must be Param objects, got {type(prm).__name__}")
        names = [p.name for p in params]
        dup = {nm for nm in names if names.count(nm) > 1}
        if dup:
            raise ValueError(f"SDE params: duplicate names {sorted(dup)}")
        inv = {}
        for nm, u in dict(self.invariants).items():
            u = ca.SX(u)
            if u.numel() != 1:
                raise ValueError(f"invariant {nm!r} must be a scalar expression, got shape {u.shape}")
            if not nm.isidentifier():
                raise ValueError(f"invariant name {nm!r} is not a Python identifier")
            if ca.depends_on(u, t):
                raise ValueError(f"invariant {nm!r} must not depend on time t")
            inv[nm] = u
        derived = tuple(self.derived)
        quads: dict[str, ca.SX] = {}
        for item in derived:
            if not (callable(getattr(item, "quadratures", None)) and callable(getattr(item, "extras", None))):
                raise TypeError(
                    f"SDE derived outputs need quadratures() and extras(inputs) methods (see casmom.bounds), "
                    f"got {item!r} ({type(item).__name__})"
                )
            for qn, phi in item.quadratures().items():
                phi = ca.SX(phi)
                if qn in quads or not str(qn).isidentifier() or phi.numel() != 1:
                    raise ValueError(
                        f"derived quadrature {qn!r}: needs a unique identifier name and a scalar integrand"
                    )
                if ca.depends_on(phi, t):
                    raise ValueError(
                        f"derived quadrature {qn!r} must not depend on time t (it is integrated as E[phi(X)])"
                    )
                quads[qn] = phi
        allowed = _hashes(x) | _hashes(t)
        for prm in params:
            allowed |= _hashes(prm.symbol)
        everything = ca.vertcat(ca.vec(f), ca.vec(g), ca.vec(Q), ca.vec(D), *inv.values(), *quads.values())
        free = [s for s in ca.symvar(everything) if s.element_hash() not in allowed]
        if free:
            raise ValueError(
                f"SDE {self.name!r}: undeclared free symbols {[str(s) for s in free]}; declare each "
                f"as a Param (casmom.Param(name, symbol, default)) or make it part of the state"
            )
        if self.state_names is None:
            state_names = tuple(f"x{i}" for i in range(n))
        else:
            state_names = tuple(self.state_names)
            if len(state_names) != n:
                raise ValueError(f"state_names has {len(state_names)} names for {n} states")
        set_ = object.__setattr__
        set_(self, "drift", f)
        set_(self, "diffusion", g)
        set_(self, "noise_cov", Q)
        set_(self, "time", t)
        set_(self, "params", params)
        set_(self, "invariants", MappingProxyType(inv))
        set_(self, "state_names", state_names)
        set_(self, "units", MappingProxyType(dict(self.units)))
        set_(self, "derived", derived)
        set_(self, "diffusion_matrix", D)
        set_(self, "jumps", jumps)
        set_(self, "diffusion_source", source)
        if D_given is not None:
            check_diffusion_matrix(self, g, Q, D_given, given_g=self.diffusion is not None)

    def _expand_mx(self) -> None:
        """An SDE written in casadi.MX: re-express every field in SX (the closures work
        element-wise) by calling an MX Function with SX symbols of the same shapes and names.
        Works for every MX operation that has an SX form; others raise a TypeError."""
        x = self.state
        if not x.is_valid_input() or x.shape[1] != 1:
            raise TypeError(f"SDE state must be a purely symbolic column, e.g. ca.MX.sym('x', 3); got shape {x.shape}")
        t = ca.MX.sym("t") if self.time is None else self.time
        params = tuple(self.params.values()) if isinstance(self.params, Mapping) else tuple(self.params)
        mixed = [nm for nm, v in [("time", t)] + [(f"param {p.name!r}", getattr(p, "symbol", None)) for p in params]
                 if not isinstance(v, ca.MX)]
        if mixed:
            raise TypeError(
                f"SDE: the state is casadi.MX but {', '.join(mixed)} is not; write the whole model in MX or "
                f"in SX (SX is what casmom uses inside)"
            )
        if self.derived or self.jumps or self.diffusion_matrix is not None or self.diffusion is None:
            raise TypeError(
                "SDE: derived outputs, jumps and diffusion_matrix are only supported for models written in SX"
            )
        n_inv = len(self.invariants)
        g = ca.MX(self.diffusion)
        outs = [ca.MX(self.drift), g, ca.MX.eye(g.shape[1]) if self.noise_cov is None else ca.MX(self.noise_cov)]
        outs += [ca.MX(u) for u in self.invariants.values()]
        fun = ca.Function("mx_model", [x, t, *[p.symbol for p in params]], outs)
        xs = ca.SX.sym(x.name() if x.is_symbolic() else "x", *x.shape)
        ts = ca.SX.sym("t")
        ps = [ca.SX.sym(p.name, *p.symbol.shape) for p in params]
        try:
            sx = fun(xs, ts, *ps)
        except RuntimeError as exc:
            raise TypeError(
                f"SDE: this MX model uses an operation without an SX form, so casmom cannot expand it "
                f"({str(exc).strip().splitlines()[-1]}); write the model in casadi.SX"
            ) from None
        sx = list(sx) if isinstance(sx, (list, tuple)) else [sx]
        set_ = object.__setattr__
        set_(self, "state", xs)
        set_(self, "time", ts)
        set_(self, "drift", sx[0])
        set_(self, "diffusion", sx[1])
        set_(self, "noise_cov", sx[2])
        set_(self, "invariants", dict(zip(self.invariants, sx[3:3 + n_inv], strict=True)))
        set_(self, "params", tuple(replace(p, symbol=s_) for p, s_ in zip(params, ps, strict=True)))

    # -- sizes and symbols -------------------------------------------------
    @property
    def n(self) -> int:
        """State dimension."""
        return self.state.shape[0]

    @property
    def m(self) -> int:
        """Noise dimension."""
        return self.diffusion.shape[1]

    @property
    def param_vector(self) -> ca.SX:
        """All parameter symbols, vectorized column-major and stacked in declared order."""
        if not self.params:
            return ca.SX(0, 1)
        return ca.vertcat(*[ca.vec(p.symbol) for p in self.params])

    @property
    def param_names(self) -> tuple[str, ...]:
        return tuple(p.name for p in self.params)

    def param(self, name: str) -> Param:
        for p in self.params:
            if p.name == name:
                return p
        raise KeyError(f"unknown parameter {name!r}; {self.name!r} declares {list(self.param_names)}")

    # -- numeric values ------------------------------------------------------
    def resolve_params(self, values: Mapping[str, object] | None = None) -> dict[str, np.ndarray]:
        """Validated parameter values: defaults overridden by `values`.

        Parameters
        ----------
        values : mapping of str to array_like, optional
            Values by parameter name.

        Returns
        -------
        dict of str to numpy.ndarray
            One validated array per declared parameter.

        Raises
        ------
        ValueError
            Naming any unknown, missing or misshapen parameter.
        """
        values = dict(values or {})
        declared = {p.name: p for p in self.params}
        unknown = sorted(set(values) - set(declared))
        if unknown:
            raise ValueError(
                f"unknown parameter(s) {unknown} for {self.name!r}; declared: {sorted(declared)}"
            )
        out: dict[str, np.ndarray] = {}
        missing = []
        for nm, prm in declared.items():
            if nm in values:
                out[nm] = prm.validate(values[nm])
            elif prm.default is not None:
                out[nm] = prm.default
            else:
                missing.append(f"{nm} (shape {prm.shape})")
        if missing:
            raise ValueError(f"missing value for parameter(s) {missing} of {self.name!r}")
        return out

    def flat_params(self, values: Mapping[str, np.ndarray]) -> np.ndarray:
        """Stack validated parameter values the way `param_vector` stacks symbols."""
        if not self.params:
            return np.zeros(0)
        return np.concatenate([p.flat(values[p.name]) for p in self.params])

    @cached_property
    def _noise_cov_function(self) -> ca.Function:
        # Built once: constructing a casadi.Function costs more than propagate's whole
        # per-solve overhead.
        return ca.Function("Q", [self.time, self.param_vector], [self.noise_cov])

    def noise_cov_at(self, values: Mapping[str, np.ndarray], t: float = 0.0) -> np.ndarray:
        """$Q(t, p)$ at validated parameter values."""
        return self._noise_cov_function(t, self.flat_params(values)).full()

    def initial_state(self, mean0, cov0) -> tuple[np.ndarray, np.ndarray]:
        r"""Validated initial state $X(t_0) \sim \mathcal{N}(m_0, P_0)$.

        Parameters
        ----------
        mean0 : array_like (n,)
            The initial mean $m_0$.
        cov0 : float or array_like (n,) or (n, n)
            The initial covariance $P_0$: a scalar (times $I$), $n$ variances (diagonal) or
            an (n, n) symmetric positive semi-definite matrix.

        Returns
        -------
        mean0 : numpy.ndarray (n,)
        cov0 : numpy.ndarray (n, n)
            Symmetrized.

        Raises
        ------
        ValueError
            Wrong shapes, non-finite entries, or a `cov0` that is not positive semi-definite.
        """
        n = self.n
        mean0 = np.asarray(mean0, dtype=float)
        if mean0.shape != (n,):
            raise ValueError(f"mean0 must have shape ({n},) for {self.name!r}, got shape {mean0.shape}")
        if not np.all(np.isfinite(mean0)):
            raise ValueError(f"mean0 has NaN or inf entries: {mean0}")
        cov0 = np.asarray(cov0, dtype=float)
        if cov0.ndim == 0:
            cov0 = float(cov0) * np.eye(n)
        elif cov0.shape == (n,):
            cov0 = np.diag(cov0)
        if cov0.shape != (n, n):
            raise ValueError(
                f"cov0 must be a scalar (times I), {n} variances (diagonal) or an ({n}, {n}) matrix, "
                f"got shape {cov0.shape}"
            )
        check_covariance(cov0, "initial covariance cov0", fix="pass a symmetric positive semi-definite matrix")
        return mean0, 0.5 * (cov0 + cov0.T)

    def check_noise_cov(self, values: Mapping[str, np.ndarray], t: float = 0.0) -> None:
        """Raise a `ValueError` if $Q(t, p)$ is not symmetric positive semi-definite (or not finite)."""
        Q = self.noise_cov_at(values, t)
        check_covariance(Q, f"noise covariance Q(t={t:g}) of {self.name!r}", fix="check the noise parameters")


def _jumps(jumps, n: int) -> tuple[tuple[np.ndarray, ca.SX], ...]:
    """Validated `(s_r, a_r)` pairs: integer stoichiometry vectors of length `n`, scalar propensities."""
    out = []
    for k, item in enumerate(jumps or ()):
        try:
            s, a = item
        except (TypeError, ValueError):
            raise TypeError(f"SDE jumps[{k}] must be a pair (stoichiometry, propensity), got {item!r}") from None
        s = np.asarray(s, dtype=float).ravel()
        if s.shape != (n,) or not np.all(s == np.round(s)) or not np.any(s):
            raise ValueError(f"SDE jumps[{k}]: stoichiometry must be {n} integers, not all zero; got {s}")
        a = ca.SX(a)
        if a.numel() != 1:
            raise ValueError(f"SDE jumps[{k}]: the propensity must be a scalar expression, got shape {a.shape}")
        out.append((s, a))
    return tuple(out)
