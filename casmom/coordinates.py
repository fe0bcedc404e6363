"""Propagate moments in other coordinates, where the distribution stays closer to Gaussian.

A change of coordinates ``y = phi(x)`` with inverse ``x = phi^-1(y)`` (both CasADi ``SX``)
turns the Ito SDE ``dx = f dt + g dB`` (``E[dB dB^T] = Q dt``, ``D = g Q g^T``) into the
SDE of ``y`` by Ito's lemma, applied symbolically with :func:`casmom.generator`::

    dy = (L phi)(x) dt + phi_x(x) g(x) dB,   x = phi^-1(y),   same Q,
    (L phi)_k = (phi_k)_x^T f + 1/2 tr((phi_k)_xx D)          (the generator, per component)

and every invariant ``U(x)`` becomes ``U(phi^-1(y))`` (or a simpler form declared by the
coordinates, checked numerically against it).  The moments of ``y`` are closed and
propagated there like those of any SDE; the moments of ``x`` are then recovered by a
stated cubature rule (:class:`BackMap`): for ``Y ~ N(m, S)``, ``S = L L^T``, and the
rule's nodes ``xi_i`` and weights ``w_i`` (:mod:`casmom.closures.sigma_points`)::

    x_i = phi^-1(m + L xi_i),  E[x] ~= sum_i w_i x_i,
    Cov x ~= sum_i w_i (x_i - E[x]) (x_i - E[x])^T,
    E[U] ~= sum_i w_i U(x_i),  Var U ~= sum_i w_i (U(x_i) - E[U])^2.

The initial moments of ``y`` come from ``X0 ~ N(mean0, cov0)`` the same way, through
``phi``.  A Gaussian mixture in ``y`` maps back componentwise, then by the laws of total
expectation and covariance (:meth:`BackMap.mixture`).
"""

from __future__ import annotations

import warnings
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from types import MappingProxyType

import casadi as ca
import numpy as np

from .closures import Closure, GaussianClosure, resolve_closure
from .closures.sigma_points import GaussHermite, Rule
from .generator import diffusion_part, drift_part
from .moments import MomentSystem, make_system
from .montecarlo.lower import lower
from .propagate import Cvodes
from .propagate import propagate as propagate_moments
from .sde import SDE
from .solution import InvariantMoments, Solution

__all__ = ["Coordinates", "Transformed", "BackMap", "transform", "propagate", "DEFAULT_BACK_RULE"]

#: The default rule of the back-map (and of the initial map through ``phi``): Gauss-Hermite
#: with 4 points per axis (degree 7, 4^n points, all weights positive, so the mapped-back
#: covariance is positive semi-definite).  It is evaluated numerically, not in the ODE.
DEFAULT_BACK_RULE: Rule = GaussHermite(order=4)

#: Relative tolerance of the round-trip check ``phi^-1(phi(x0)) = x0`` at the initial mean.
ROUND_TRIP_RTOL = 1e-9

#: Points per CasADi call of the numeric back-map (bounds its temporary memory).
_CHUNK_POINTS = 100_000


def _symbols(expr: ca.SX) -> set[int]:
    return {s.element_hash() for s in ca.symvar(ca.SX(expr))}


@dataclass(frozen=True, eq=False)
class Coordinates:
    """A change of coordinates ``y = phi(x, p)``, ``x = phi^-1(y, p)``.

    Parameters
    ----------
    name : short name (metadata, messages), e.g. ``'equinoctial'``.
    x : SX (n, 1), the symbol of the original state used in ``forward``.
    forward : SX (n, 1), ``phi(x, p)``.
    y : SX (n, 1), the symbol of the new state used in ``inverse``.
    inverse : SX (n, 1), ``phi^-1(y, p)``.
    names : the names of the components of ``y``.
    params : mapping parameter name -> symbol used in ``forward`` / ``inverse``; matched by
        name to the SDE's parameters by :func:`transform`.
    angles : indices of components of ``y`` that are angles: when ``phi`` is evaluated at
        cubature points (the initial map) they are unwrapped to within ``pi`` of the value
        at the mean, so a branch cut of ``atan2`` between two points does not tear the cloud.
    invariants : optional mapping invariant name -> a simpler SX form of ``U(phi^-1(y))`` in
        ``y`` (and ``params``); checked numerically against ``U(phi^-1(y))`` at the initial
        mean by :func:`propagate` (and by :meth:`Transformed.check`).
    transport : optional SX (n, 1) in ``y`` (and ``params``): a closed form of the noise-free
        rates ``(phi_x f)(phi^-1(y))`` of the SDE these coordinates are for (e.g. the Kepler
        rates of orbital elements, all zero but one), used in place of the generic expression,
        which is large; checked numerically against it at the initial mean.  The Ito
        correction ``1/2 tr(phi_xx D)`` and ``phi_x g`` are always derived.
    closure : the closure :func:`propagate` uses in these coordinates when none is given
        (a name, e.g. ``'gaussian:sr3'``): the coordinates' measured recommendation.
    description : what the coordinates are and why they are chosen.
    """

    name: str
    x: ca.SX
    forward: ca.SX
    y: ca.SX
    inverse: ca.SX
    names: tuple[str, ...]
    params: Mapping[str, ca.SX] = field(default_factory=dict)
    angles: tuple[int, ...] = ()
    invariants: Mapping[str, ca.SX] = field(default_factory=dict)
    transport: ca.SX | None = None
    closure: str = "gaussian"
    description: str = ""

    def __post_init__(self) -> None:
        for label in ("x", "y"):
            s = getattr(self, label)
            if not isinstance(s, ca.SX) or not s.is_valid_input() or s.shape[1] != 1:
                raise TypeError(
                    f"Coordinates({self.name!r}): {label} must be a purely symbolic SX column, e.g. "
                    f"ca.SX.sym({label!r}, n); got {type(s).__name__} of shape {getattr(s, 'shape', None)}"
                )
        n = self.x.shape[0]
        if self.y.shape[0] != n:
            raise ValueError(
                f"Coordinates({self.name!r}): y has {self.y.shape[0]} components for {n} states; a change of "
                f"coordinates keeps the dimension"
            )
        fwd, inv = ca.SX(self.forward), ca.SX(self.inverse)
        for label, e in (("forward", fwd), ("inverse", inv)):
            if e.shape not in ((n, 1), (1, n)):
                raise ValueError(f"Coordinates({self.name!r}): {label} must have shape ({n}, 1), got {e.shape}")
        fwd, inv = ca.vec(fwd), ca.vec(inv)
        params = dict(self.params)
        for nm, s in params.items():
            if not isinstance(s, ca.SX) or not s.is_valid_input():
                raise TypeError(f"Coordinates({self.name!r}): params[{nm!r}] must be a purely symbolic SX")
        psyms = set().union(*(_symbols(s) for s in params.values())) if params else set()
        for label, e, own in (("forward", fwd, self.x), ("inverse", inv, self.y)):
            free = [s for s in ca.symvar(e) if s.element_hash() not in (_symbols(own) | psyms)]
            if free:
                raise ValueError(
                    f"Coordinates({self.name!r}): {label} depends on undeclared symbols {[str(s) for s in free]}; "
                    f"it may use only {'x' if label == 'forward' else 'y'} and the declared params "
                    f"{sorted(params)} (a time-dependent change of coordinates is not supported)"
                )
        names = tuple(self.names)
        if len(names) != n:
            raise ValueError(f"Coordinates({self.name!r}): {len(names)} names for {n} components: {names}")
        angles = tuple(int(i) for i in self.angles)
        if any(not 0 <= i < n for i in angles):
            raise ValueError(f"Coordinates({self.name!r}): angles {angles} must be indices in [0, {n})")
        invs = {}
        for nm, u in dict(self.invariants).items():
            u = ca.SX(u)
            if u.numel() != 1:
                raise ValueError(f"Coordinates({self.name!r}): invariant {nm!r} must be a scalar, got {u.shape}")
            free = [s for s in ca.symvar(u) if s.element_hash() not in (_symbols(self.y) | psyms)]
            if free:
                raise ValueError(
                    f"Coordinates({self.name!r}): invariant {nm!r} depends on {[str(s) for s in free]}, "
                    f"not only on y and the declared params"
                )
            invs[nm] = u
        resolve_closure(self.closure)  # a typo is an error here, not at the first propagate
        if self.transport is not None:
            tp = ca.SX(self.transport)
            if tp.shape not in ((n, 1), (1, n)):
                raise ValueError(f"Coordinates({self.name!r}): transport must have shape ({n}, 1), got {tp.shape}")
            tp = ca.vec(tp)
            free = [s for s in ca.symvar(tp) if s.element_hash() not in (_symbols(self.y) | psyms)]
            if free:
                raise ValueError(
                    f"Coordinates({self.name!r}): transport depends on {[str(s) for s in free]}, not only on y and "
                    f"the declared params"
                )
            object.__setattr__(self, "transport", tp)
        set_ = object.__setattr__
        set_(self, "forward", fwd)
        set_(self, "inverse", inv)
        set_(self, "names", names)
        set_(self, "params", MappingProxyType(params))
        set_(self, "angles", angles)
        set_(self, "invariants", MappingProxyType(invs))

    @property
    def n(self) -> int:
        return self.x.shape[0]

    def describe(self) -> dict:
        return {"name": self.name, "names": list(self.names), "angles": list(self.angles),
                "recommended_closure": self.closure, "description": self.description}


def _param_substitution(sde: SDE, coords: Coordinates) -> tuple[list[ca.SX], list[ca.SX]]:
    """``(coordinate param symbols, the SDE's symbols of the same names)``, checked."""
    old, new = [], []
    declared = set(sde.param_names)
    for nm, s in coords.params.items():
        if nm not in declared:
            raise ValueError(
                f"coordinates {coords.name!r} use parameter {nm!r}, which the SDE {sde.name!r} does not declare "
                f"(it declares {sorted(declared)}); declare it in the SDE or rename it in the coordinates"
            )
        target = sde.param(nm).symbol
        if target.shape != s.shape:
            raise ValueError(
                f"coordinates {coords.name!r}: parameter {nm!r} has shape {s.shape} there but {target.shape} in "
                f"the SDE {sde.name!r}"
            )
        old.append(s)
        new.append(target)
    return old, new


class BackMap:
    """Moments of ``x = phi^-1(Y)`` (and of the invariants ``U(x)``) for ``Y ~ N(m, S)``,
    by a cubature ``rule`` (module docstring); a mixture componentwise (:meth:`mixture`).

    ``rule`` must have non-negative weights for the covariance to be positive
    semi-definite by construction (Gauss-Hermite, sr3, the unscented transform with
    ``kappa >= 0``); the fifth-degree rule has a negative weight for ``n >= 5`` (allowed,
    stated in :meth:`describe`).  Evaluated numerically: the rule's size costs time in
    this post-processing only, never in the moment ODE.
    """

    def __init__(self, sde: SDE, coords: Coordinates, rule: Rule = DEFAULT_BACK_RULE):
        if not isinstance(rule, Rule):
            raise TypeError(
                f"back_rule must be a cubature rule such as casmom.closures.sigma_points.GaussHermite(5) or "
                f"FifthDegree(), got {rule!r} ({type(rule).__name__})"
            )
        self.rule = rule
        self.sde = sde
        self.coords = coords
        n = sde.n
        self.xi, self.w = rule.nodes(n)
        old, new = _param_substitution(sde, coords)
        y = coords.y
        inv = ca.substitute([coords.inverse], old, new)[0] if old else coords.inverse
        x_to_u = [ca.substitute([u], [sde.state], [inv])[0] for u in sde.invariants.values()]
        self.invariant_names = tuple(sde.invariants)
        # Lowered to vectorized numpy (the Monte Carlo's evaluator): ~100x faster than a
        # casadi map over 10^6 points, which converts every value to DM and back.
        self._f = lower("back_map", [y, sde.param_vector], [ca.vertcat(inv, *x_to_u)])

    def describe(self) -> dict:
        return {"rule": self.rule.label(self.sde.n), **self.rule.describe(),
                "negative_weights": bool(np.any(self.w < 0))}

    def points(self, mean, cov) -> np.ndarray:
        """Cubature points ``m + L xi_i``: ``(nt, N, n)`` for ``mean (nt, n)``, ``cov (nt, n, n)``."""
        L = np.stack([_factor(S) for S in np.asarray(cov, float)])
        return np.asarray(mean, float)[:, None, :] + np.einsum("ij,klj->kil", self.xi, L)

    def _evaluate(self, Y: np.ndarray, pvec: np.ndarray) -> np.ndarray:
        """``(x, U...)`` at the points ``Y (P, n)``: ``(P, n + k)``."""
        out = np.empty((self.sde.n + len(self.invariant_names), Y.shape[0]))
        for s in range(0, Y.shape[0], _CHUNK_POINTS):
            blk = np.ascontiguousarray(Y[s : s + _CHUNK_POINTS].T)
            self._f(out[:, s : s + blk.shape[1]], blk, pvec)
        return out.T

    def moments(self, mean, cov, params: Mapping | None = None):
        """``(mean_x (nt, n), cov_x (nt, n, n), {U: (E[U] (nt,), Var U (nt,))})`` from the
        moments of ``y``: ``mean (nt, n)`` (or ``(n,)``) and ``cov (nt, n, n)`` (or ``(n, n)``)."""
        mean = np.asarray(mean, float)
        cov = np.asarray(cov, float)
        single = mean.ndim == 1
        mean, cov = np.atleast_2d(mean), cov[None] if cov.ndim == 2 else cov
        n = self.sde.n
        if mean.shape[1:] != (n,) or cov.shape != (mean.shape[0], n, n):
            raise ValueError(
                f"BackMap.moments: expected mean (nt, {n}) and cov (nt, {n}, {n}), got {mean.shape} and {cov.shape}"
            )
        pvec = self.sde.flat_params(self.sde.resolve_params(params))
        nt, N = mean.shape[0], self.xi.shape[0]
        V = self._evaluate(self.points(mean, cov).reshape(nt * N, n), pvec).reshape(nt, N, -1)
        ev = np.einsum("i,kij->kj", self.w, V)
        d = V - ev[:, None, :]
        cv = np.matmul(np.swapaxes(d * self.w[None, :, None], 1, 2), d)
        mx, cx = ev[:, :n], 0.5 * (cv[:, :n, :n] + np.swapaxes(cv[:, :n, :n], 1, 2))
        inv = {u: (ev[:, n + j], cv[:, n + j, n + j]) for j, u in enumerate(self.invariant_names)}
        if single:
            return mx[0], cx[0], {u: (e[0], v[0]) for u, (e, v) in inv.items()}
        return mx, cx, inv

    def mixture(self, weights, means, covs, params: Mapping | None = None):
        """Moments of ``x`` for a Gaussian mixture ``sum_c w_c N(m_c, S_c)`` in ``y``.

        ``weights (nc,)`` or ``(nt, nc)`` (non-negative, summing to 1), ``means (nt, nc, n)``,
        ``covs (nt, nc, n, n)``; or one time: ``means (nc, n)``, ``covs (nc, n, n)`` (then
        the results have no time axis).  Each component maps back by the rule, then::

            E[x]   = sum_c w_c E_c[x]
            Cov x  = sum_c w_c (Cov_c x + (E_c[x] - E[x]) (E_c[x] - E[x])^T)
            E[U]   = sum_c w_c E_c[U],   Var U = sum_c w_c (Var_c U + (E_c[U] - E[U])^2)

        Returns ``(mean_x (nt, n), cov_x (nt, n, n), {U: (E[U], Var U)})``.
        """
        means = np.asarray(means, float)
        covs = np.asarray(covs, float)
        if means.ndim == 2 and covs.ndim == 3:
            mean, cov, inv = self.mixture(np.asarray(weights, float).reshape(1, -1), means[None], covs[None], params)
            return mean[0], cov[0], {u: (e[0], v[0]) for u, (e, v) in inv.items()}
        if means.ndim != 3 or covs.shape != means.shape + (means.shape[-1],):
            raise ValueError(
                f"BackMap.mixture: expected means (nt, nc, n) and covs (nt, nc, n, n), got {means.shape} and "
                f"{covs.shape}"
            )
        nt, nc, n = means.shape
        w = np.asarray(weights, float)
        w = np.broadcast_to(w, (nt, nc)) if w.ndim == 1 else w
        if w.shape != (nt, nc) or np.any(w < 0) or np.max(np.abs(w.sum(axis=1) - 1.0)) > 1e-9:
            raise ValueError(
                f"BackMap.mixture: weights must be (nc,) or (nt, nc) = ({nt}, {nc}), non-negative, summing to 1; "
                f"got shape {np.shape(weights)}"
            )
        mx, cx, inv = self.moments(means.reshape(nt * nc, n), covs.reshape(nt * nc, n, n), params)
        mx, cx = mx.reshape(nt, nc, n), cx.reshape(nt, nc, n, n)
        mean = np.einsum("kc,kcj->kj", w, mx)
        d = mx - mean[:, None, :]
        cov = np.einsum("kc,kcjl->kjl", w, cx) + np.einsum("kc,kcj,kcl->kjl", w, d, d)
        out = {}
        for u, (e, v) in inv.items():
            e, v = e.reshape(nt, nc), v.reshape(nt, nc)
            eu = np.sum(w * e, axis=1)
            out[u] = (eu, np.sum(w * (v + (e - eu[:, None]) ** 2), axis=1))
        return mean, cov, out


def _factor(S: np.ndarray) -> np.ndarray:
    """A factor ``L`` with ``S = L L^T``: Cholesky, or for a semidefinite ``S`` the symmetric
    square root of its eigen-decomposition with eigenvalues clipped at 0 (a non-finite or
    clearly indefinite ``S`` is a ValueError)."""
    if not np.all(np.isfinite(S)):
        raise ValueError(f"back-map: the covariance of y has NaN or inf entries: {S}")
    S = 0.5 * (S + S.T)
    try:
        return np.linalg.cholesky(S)
    except np.linalg.LinAlgError:
        lam, V = np.linalg.eigh(S)
        if lam[0] < -1e-8 * max(abs(lam[-1]), 1e-300):
            raise ValueError(
                f"back-map: the covariance of y is not positive semi-definite (smallest eigenvalue {lam[0]:.3g}, "
                f"largest {lam[-1]:.3g}); the closure in these coordinates failed"
            ) from None
        return V * np.sqrt(np.maximum(lam, 0.0))


class Transformed:
    """An SDE carried into coordinates ``y = phi(x)`` by Ito's lemma (:func:`transform`).

    Attributes
    ----------
    original : the SDE of ``x``
    coords : the :class:`Coordinates`
    sde : the SDE of ``y``: drift ``(L phi)(phi^-1(y))``, diffusion ``phi_x g`` at
        ``phi^-1(y)``, the same ``Q``, invariants ``U(phi^-1(y))`` (or the coordinates'
        simpler declared forms)
    """

    def __init__(self, original: SDE, coords: Coordinates, sde: SDE, transport_check: ca.Function | None = None):
        self.original = original
        self._transport_check = transport_check
        self.coords = coords
        self.sde = sde
        old, new = _param_substitution(original, coords)
        fwd = ca.substitute([coords.forward], [coords.x, *old], [original.state, *new])[0]
        inv = ca.substitute([coords.inverse], old, new)[0] if old else coords.inverse
        self._forward = ca.Function("phi", [original.state, original.param_vector], [fwd])
        self._inverse = ca.Function("phi_inv", [coords.y, original.param_vector], [inv])
        checks = []
        for nm, u in sde.invariants.items():
            if nm in coords.invariants:
                full = ca.substitute([original.invariants[nm]], [original.state], [inv])[0]
                checks.append(ca.vertcat(u, full))
        self._inv_check = ca.Function("inv_check", [coords.y, original.param_vector],
                                      [ca.horzcat(*checks) if checks else ca.SX(2, 0)])
        self._systems: dict = {}
        self._backmaps: dict = {}

    def phi(self, x, params: Mapping | None = None) -> np.ndarray:
        """``y = phi(x)`` numerically, ``x (n,)``."""
        p = self.original.flat_params(self.original.resolve_params(params))
        return np.asarray(self._forward(np.asarray(x, float), p)).ravel()

    def phi_inv(self, y, params: Mapping | None = None) -> np.ndarray:
        """``x = phi^-1(y)`` numerically, ``y (n,)``."""
        p = self.original.flat_params(self.original.resolve_params(params))
        return np.asarray(self._inverse(np.asarray(y, float), p)).ravel()

    def check(self, x0, params: Mapping | None = None, *, rtol: float = ROUND_TRIP_RTOL) -> np.ndarray:
        """Raise ``ValueError`` unless ``phi^-1(phi(x0)) = x0`` to ``rtol`` (relative to
        ``max(|x0|, 1)``) and the declared invariant forms equal ``U(phi^-1(y0))``; return ``y0``."""
        x0 = np.asarray(x0, float)
        y0 = self.phi(x0, params)
        back = self.phi_inv(y0, params)
        scale = max(float(np.max(np.abs(x0))), 1.0)
        err = float(np.max(np.abs(back - x0))) if np.all(np.isfinite(back)) else np.inf
        if not np.all(np.isfinite(y0)) or err > rtol * scale:
            raise ValueError(
                f"coordinates {self.coords.name!r}: phi and phi^-1 are not inverses at x0 = {x0.tolist()}: "
                f"phi(x0) = {y0.tolist()}, phi^-1(phi(x0)) = {back.tolist()} (max error {err:.3g} > "
                f"{rtol:g} * {scale:g}); check the two expressions, or start where the coordinates are defined "
                f"(e.g. the equinoctial elements need a bound orbit, not a retrograde equatorial one)"
            )
        p = self.original.flat_params(self.original.resolve_params(params))
        pairs = np.asarray(self._inv_check(y0, p)).reshape(2, -1)
        names = [nm for nm in self.sde.invariants if nm in self.coords.invariants]
        for j, nm in enumerate(names):
            a, b = pairs[:, j]
            if not abs(a - b) <= 1e-9 * max(abs(b), 1e-300) + 1e-14:
                raise ValueError(
                    f"coordinates {self.coords.name!r}: the declared form of invariant {nm!r} gives {a!r} at "
                    f"y0 = {y0.tolist()}, but U(phi^-1(y0)) = {b!r}; fix the declared form"
                )
        if self._transport_check is not None:
            ab = np.asarray(self._transport_check(y0, 0.0, p))
            scale = max(float(np.max(np.abs(ab[:, 1]))), 1e-300)
            err = float(np.max(np.abs(ab[:, 0] - ab[:, 1])))
            if not err <= 1e-9 * scale:
                raise ValueError(
                    f"coordinates {self.coords.name!r}: the declared transport gives {ab[:, 0].tolist()} at y0 = "
                    f"{y0.tolist()}, but (phi_x f)(phi^-1(y0)) = {ab[:, 1].tolist()}; fix coords.transport or drop it"
                )
        return y0

    def initial(self, mean0, cov0, params: Mapping | None = None, rule: Rule = DEFAULT_BACK_RULE):
        """Moments of ``Y0 = phi(X0)``, ``X0 ~ N(mean0, cov0)``, by ``rule`` (angles unwrapped
        to within pi of ``phi(mean0)``): ``(mean_y (n,), cov_y (n, n))``."""
        mean0, cov0 = self.original.initial_state(mean0, cov0)
        y0 = self.check(mean0, params)
        xi, w = rule.nodes(self.original.n)
        X = mean0[None, :] + xi @ _factor(cov0).T
        p = self.original.flat_params(self.original.resolve_params(params))
        Y = np.asarray(self._forward.map(X.shape[0])(X.T, p)).T
        for i in self.coords.angles:
            Y[:, i] = y0[i] + np.mod(Y[:, i] - y0[i] + np.pi, 2 * np.pi) - np.pi
        if not np.all(np.isfinite(Y)):
            raise ValueError(
                f"coordinates {self.coords.name!r}: phi is not finite at some of the {rule.label(self.original.n)} "
                f"points of N(mean0, cov0): the initial cloud reaches where the coordinates are undefined"
            )
        m = w @ Y
        d = Y - m
        return m, (w[:, None] * d).T @ d

    def system(self, closure: Closure | str = "gaussian", *, invariants: bool = False) -> MomentSystem:
        """The moment system of :attr:`sde` under ``closure``, built once per closure.

        ``invariants=False`` (default) tracks the mean and covariance of ``y`` only: the
        invariants' moments then come from the back-map (:class:`BackMap`), which for an
        invariant affine in ``y`` (the two-body ``h = mu p``) is the same number, and the
        ODE is much smaller.  ``invariants=True`` also propagates ``E[U]``, ``Var U``.

        The invariance check is skipped: in ``y`` the drift carries the Ito correction
        ``1/2 tr(phi_xx D)``, so ``U_y^T f_y`` is not zero even for an invariant ``U`` of the
        noise-free ``x`` system, and ``d/dt E[U] = E[L_y U]`` keeps that term, which is exact
        (``L_y (U o phi^-1) = (L_x U) o phi^-1``)."""
        closure = resolve_closure(closure)
        key = (closure, bool(invariants))
        if key not in self._systems:
            sde = self.sde if invariants else replace(self.sde, invariants={})
            with warnings.catch_warnings():
                # Initial E[U], Var U of a non-polynomial U come from the closure's rule under the
                # Gaussian in y (stated in the metadata, not worth a warning per build).
                warnings.filterwarnings("ignore", message=r"invariant .* is not a polynomial")
                if type(closure) is GaussianClosure:
                    self._systems[key] = MomentSystem(sde, closure, check_invariants=False)
                else:
                    self._systems[key] = make_system(sde, closure)
        return self._systems[key]

    def backmap(self, rule: Rule = DEFAULT_BACK_RULE) -> BackMap:
        """The :class:`BackMap` of ``y`` moments to ``x`` moments by ``rule``, built once per rule."""
        if rule not in self._backmaps:
            self._backmaps[rule] = BackMap(self.original, self.coords, rule)
        return self._backmaps[rule]

    def __repr__(self) -> str:
        return f"Transformed({self.original.name!r} in {self.coords.name!r})"


def transform(sde: SDE, coords: Coordinates) -> Transformed:
    """The SDE of ``y = phi(x)`` by Ito's lemma (module docstring), as a :class:`Transformed`.

    ``drift_y = (L phi)(phi^-1(y))`` with ``L`` the generator of ``sde``
    (:func:`casmom.generator`): the transport ``phi_x f`` (or the coordinates' declared
    closed form ``coords.transport``) plus the Ito correction ``1/2 tr(phi_xx D)``;
    ``g_y = phi_x g`` at ``phi^-1(y)``; ``Q``, time and parameters unchanged; each invariant
    ``U`` becomes ``coords.invariants[U]`` when declared, else ``U(phi^-1(y))``.  Drift and
    diffusion share one common-subexpression-eliminated graph (``casadi.cse``), since every
    node is copied once per cubature point by the closure.  Derived outputs
    (``sde.derived``, e.g. the angular-momentum bounds) are not carried over.
    """
    if not isinstance(sde, SDE):
        raise TypeError(f"transform needs a casmom.SDE, got {type(sde).__name__}")
    if not isinstance(coords, Coordinates):
        raise TypeError(f"transform needs casmom.coordinates.Coordinates, got {type(coords).__name__}")
    if coords.n != sde.n:
        raise ValueError(
            f"coordinates {coords.name!r} are for {coords.n} states, the SDE {sde.name!r} has {sde.n} states; "
            f"pass coordinates of the same dimension as the state"
        )
    unknown = sorted(set(coords.invariants) - set(sde.invariants))
    if unknown:
        raise ValueError(
            f"coordinates {coords.name!r} declare forms of invariants {unknown} that the SDE {sde.name!r} does not "
            f"have (it has {sorted(sde.invariants)})"
        )
    if coords.transport is not None and ca.depends_on(sde.drift, sde.time):
        raise ValueError(
            f"coordinates {coords.name!r} declare a time-independent transport, but the drift of {sde.name!r} "
            f"depends on time; drop coords.transport (the generic form is then used)"
        )
    old, new = _param_substitution(sde, coords)

    def sub(e):
        return ca.substitute([e], old, new)[0] if old else e

    phi = ca.substitute([coords.forward], [coords.x, *old], [sde.state, *new])[0]
    inv = sub(coords.inverse)
    transport_x = drift_part(phi, sde)
    ito_x = diffusion_part(phi, sde)
    g_x = ca.mtimes(ca.jacobian(phi, sde.state), sde.diffusion)
    transport_y, ito_y, g_y = ca.substitute([transport_x, ito_x, g_x], [sde.state], [inv])
    declared = None if coords.transport is None else sub(coords.transport)
    drift_y = (transport_y if declared is None else declared) + ito_y
    m = g_y.shape[1]
    both = ca.cse(ca.vertcat(drift_y, ca.vec(g_y)))
    drift_y, g_y = both[: sde.n], ca.reshape(both[sde.n :], sde.n, m)
    invariants = {}
    for nm, u in sde.invariants.items():
        if nm in coords.invariants:
            invariants[nm] = sub(coords.invariants[nm])
        else:
            invariants[nm] = ca.substitute([u], [sde.state], [inv])[0]
    ysde = SDE(
        state=coords.y,
        drift=drift_y,
        diffusion=g_y,
        noise_cov=sde.noise_cov,
        time=sde.time,
        params=sde.params,
        invariants=invariants,
        state_names=coords.names,
        name=f"{sde.name} in {coords.name}",
        units=dict(sde.units),
    )
    generic = ca.Function("transport_check", [coords.y, sde.time, sde.param_vector],
                          [transport_y if declared is None else ca.horzcat(declared, transport_y)])
    return Transformed(sde, coords, ysde, generic if declared is not None else None)


def propagate(
    transformed: Transformed,
    t,
    *,
    mean0,
    cov0,
    params: Mapping[str, object] | None = None,
    closure: Closure | str | None = None,
    back_rule: Rule = DEFAULT_BACK_RULE,
    invariants: bool = False,
    solver: Cvodes | None = None,
    raise_on_failure: bool = True,
) -> Solution:
    """Propagate ``X(t[0]) ~ N(mean0, cov0)`` in the coordinates ``y`` and map the moments back.

    1. ``Y0 = phi(X0)``: its mean and covariance by ``back_rule`` (after the round-trip
       check ``phi^-1(phi(mean0)) = mean0``, a ValueError otherwise).
    2. The moment ODE of ``y`` under ``closure`` (default: the coordinates' recommended
       ``coords.closure``; :meth:`Transformed.system`), integrated by :func:`casmom.propagate`
       with ``solver``.
    3. ``E[x]``, ``Cov x`` at every output time by ``back_rule`` from ``N(mean_y, cov_y)``
       (:class:`BackMap`).

    Returns a :class:`casmom.Solution` in ``x`` (``state_names`` of the original SDE).
    ``invariants[U]``: with ``invariants=False`` (default) the back-mapped ``E[U(X)]``,
    ``Var U(X)`` (``second_moment = var + mean^2``); with ``invariants=True`` the moments the
    ODE in ``y`` propagates (``d/dt E[U] = E[L_y U]``), the back-mapped values then in
    ``invariants[U].extra['backmap_mean']`` / ``['backmap_var']``.  ``meta['coordinates']``
    names the coordinates and the rules, and holds the moments of ``y`` (``mean``, ``cov``).
    """
    if not isinstance(transformed, Transformed):
        raise TypeError(
            f"casmom.coordinates.propagate needs a Transformed (from casmom.coordinates.transform(sde, coords)), "
            f"got {type(transformed).__name__}"
        )
    if not isinstance(back_rule, Rule):
        raise TypeError(
            f"back_rule must be a cubature rule such as GaussHermite(5) or FifthDegree(), got {back_rule!r}"
        )
    my0, Sy0 = transformed.initial(mean0, cov0, params, back_rule)
    system = transformed.system(transformed.coords.closure if closure is None else closure, invariants=invariants)
    sol_y = propagate_moments(system, t, mean0=my0, cov0=Sy0, params=params, solver=solver,
                              raise_on_failure=raise_on_failure)
    bm = transformed.backmap(back_rule)
    mean_x, cov_x, inv_b = bm.moments(sol_y.mean, sol_y.cov, params)
    inv_out = {}
    if invariants:
        for nm, im in sol_y.invariants.items():
            extra = dict(im.extra)
            extra["backmap_mean"], extra["backmap_var"] = inv_b[nm]
            inv_out[nm] = InvariantMoments(im.mean, im.var, im.second_moment, extra)
    else:
        inv_out = {nm: InvariantMoments(e, v, v + e**2) for nm, (e, v) in inv_b.items()}
    meta = dict(sol_y.meta)
    meta["model"] = transformed.original.name
    meta["mean0"] = np.asarray(mean0, float).tolist()
    meta["coordinates"] = {
        **transformed.coords.describe(),
        "propagated_model": transformed.sde.name,
        "closure_in_coordinates": system.closure.describe(),
        "back_rule": bm.describe(),
        "initial_rule": back_rule.label(transformed.original.n),
        "invariants": ("propagated in y by the closure (d/dt E[U] = E[L_y U]); back-mapped values in extra"
                       if invariants else "back-mapped from N(mean_y, cov_y) by the back rule"),
        "mean": sol_y.mean,
        "cov": sol_y.cov,
    }
    return Solution(sol_y.t, mean_x, cov_x, inv_out, transformed.original.state_names, sol_y.status,
                    sol_y.message, meta)
