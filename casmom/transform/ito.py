r"""The SDE of $y = \phi(x)$ by Itô's lemma, applied symbolically with
[`casmom.generator`][casmom.generator]:

$$
\begin{aligned}
dy &= (L\phi)(x)\,dt + \phi_x(x)\,g(x)\,dB, \qquad x = \phi^{-1}(y), \quad \text{same } Q,\\
(L\phi)_k &= (\phi_k)_x^\top f + \tfrac12 \operatorname{tr}\big((\phi_k)_{xx} D\big).
\end{aligned}
$$
"""

from __future__ import annotations

import warnings
from collections.abc import Mapping
from dataclasses import replace

import casadi as ca
import numpy as np

from ..closures import Closure, GaussianClosure, resolve_closure
from ..closures.sigma_points import Rule
from ..generator import diffusion_part, drift_part
from ..moments import MomentSystem, make_system
from ..sde import SDE
from .backmap import DEFAULT_BACK_RULE, BackMap, factor
from .coordinates import Coordinates, param_substitution

__all__ = ["Transformed", "transform", "ROUND_TRIP_RTOL"]

#: Relative tolerance of the round-trip check $\phi^{-1}(\phi(x)) = x$ at the initial mean and at each
#: point of the initial cubature rule.
ROUND_TRIP_RTOL = 1e-9


class Transformed:
    r"""An SDE carried into coordinates $y = \phi(x)$ by Itô's lemma
    ([`transform`][casmom.transform.ito.transform]).

    Attributes
    ----------
    original : SDE
        The SDE of $x$.
    coords : Coordinates
        The change of coordinates.
    sde : SDE
        The SDE of $y$: drift $(L\phi)(\phi^{-1}(y))$, diffusion $\phi_x g$ at
        $\phi^{-1}(y)$, the same $Q$, invariants $U(\phi^{-1}(y))$ (or the coordinates'
        simpler declared forms).
    """

    def __init__(self, original: SDE, coords: Coordinates, sde: SDE, transport_check: ca.Function | None = None):
        self.original = original
        self._transport_check = transport_check
        self.coords = coords
        self.sde = sde
        old, new = param_substitution(original, coords)
        fwd = ca.substitute([coords.forward], [coords.x, *old], [original.state, *new])[0]
        inv = ca.substitute([coords.inverse], old, new)[0] if old else coords.inverse
        self._forward = ca.Function("phi", [original.state, original.param_vector], [fwd])
        self._inverse = ca.Function("phi_inv", [coords.y, original.param_vector], [inv])
        # (phi^-1)_y(phi(x)) phi_x(x): the identity for a true inverse, at every x; a wrong
        # inverse that happens to agree at one point (2x against y at x = 0) or a singular
        # phi with a pseudo-inverse is not
        jac_inv = ca.substitute([ca.jacobian(inv, coords.y)], [coords.y], [fwd])[0]
        self._chain = ca.Function("chain", [original.state, original.param_vector],
                                  [ca.mtimes(jac_inv, ca.jacobian(fwd, original.state))])
        # the SDE of y where the initial cloud lands: a singularity there (sqrt coordinates at 0)
        # is reported in terms of the user's mean0, not the moments of y
        self._y_rates = ca.Function("y_rates", [coords.y, sde.time, original.param_vector],
                                    [ca.vertcat(sde.drift, ca.vec(sde.diffusion))])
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
        r"""$y = \phi(x)$ numerically, for `x` of shape `(n,)`."""
        p = self.original.flat_params(self.original.resolve_params(params))
        return np.asarray(self._forward(np.asarray(x, float), p)).ravel()

    def phi_inv(self, y, params: Mapping | None = None) -> np.ndarray:
        r"""$x = \phi^{-1}(y)$ numerically, for `y` of shape `(n,)`."""
        p = self.original.flat_params(self.original.resolve_params(params))
        return np.asarray(self._inverse(np.asarray(y, float), p)).ravel()

    def check(self, x0, params: Mapping | None = None, *, rtol: float = ROUND_TRIP_RTOL) -> np.ndarray:
        r"""Check the coordinates at `x0` and return $y_0 = \phi(x_0)$.

        Parameters
        ----------
        x0 : array_like
            A state, shape `(n,)` (the initial mean).
        params : Mapping, optional
            Parameter values (default: the SDE's defaults).
        rtol : float
            Tolerance of the round trip, relative to $\max(|x_0|_\infty, 1)$.

        Returns
        -------
        numpy.ndarray
            $y_0$, shape `(n,)`.

        Raises
        ------
        ValueError
            Unless $\phi^{-1}(\phi(x_0)) = x_0$ to `rtol`, the declared invariant forms equal
            $U(\phi^{-1}(y_0))$ and a declared transport equals $(\phi_x f)(\phi^{-1}(y_0))$.
        """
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

    def initial(self, mean0, cov0, params: Mapping | None = None, rule: Rule = DEFAULT_BACK_RULE, *,
                rtol: float = ROUND_TRIP_RTOL):
        r"""Moments of $Y_0 = \phi(X_0)$, $X_0 \sim N(\mu_0, \Sigma_0)$, by a cubature rule.

        Parameters
        ----------
        mean0, cov0 : array_like
            $\mu_0$, shape `(n,)`, and $\Sigma_0$, shape `(n, n)`.
        params : Mapping, optional
            Parameter values (default: the SDE's defaults).
        rule : Rule
            The cubature rule; angles are unwrapped to within $\pi$ of $\phi(\mu_0)$.
        rtol : float
            Tolerance of the round trip at each point $x_i$, relative to $\max(|x_i|_\infty, 1)$.

        Returns
        -------
        mean_y : numpy.ndarray
            Shape `(n,)`.
        cov_y : numpy.ndarray
            Shape `(n, n)`.

        Raises
        ------
        ValueError
            If the checks at $\mu_0$ fail ([`check`][casmom.transform.ito.Transformed.check]);
            if at one of the rule's points $x_i$ (the cloud the back-map will see) $\phi$ is not
            finite, $\phi^{-1}(\phi(x_i)) \ne x_i$, the chain rule
            $(\phi^{-1})_y(\phi(x_i))\,\phi_x(x_i) = I$ fails (an inverse right at
            $\mu_0$ only, a singular $\phi$ with a pseudo-inverse), or the SDE of $y$ is not
            finite at $\phi(x_i)$ (the message names `mean0`, not the moments of $y$).
        """
        mean0, cov0 = self.original.initial_state(mean0, cov0)
        y0 = self.check(mean0, params)
        xi, w = rule.nodes(self.original.n)
        X = mean0[None, :] + xi @ factor(cov0).T
        p = self.original.flat_params(self.original.resolve_params(params))
        Y = np.asarray(self._forward.map(X.shape[0])(X.T, p)).T
        for i in self.coords.angles:
            Y[:, i] = y0[i] + np.mod(Y[:, i] - y0[i] + np.pi, 2 * np.pi) - np.pi
        label = f"{rule.label(self.original.n)} points of N(mean0, cov0)"
        bad = np.flatnonzero(~np.all(np.isfinite(Y), axis=1))
        if bad.size:
            raise ValueError(
                f"coordinates {self.coords.name!r}: phi is not finite at {bad.size} of the {label} (e.g. x = "
                f"{X[bad[0]].tolist()}, mean0 = {mean0.tolist()}): the initial cloud reaches where the coordinates "
                f"are undefined; start farther from there or with a smaller cov0"
            )
        self._check_points(X, Y, p, mean0, label, rtol)
        m = w @ Y
        d = Y - m
        return m, (w[:, None] * d).T @ d

    def _check_points(self, X: np.ndarray, Y: np.ndarray, p: np.ndarray, mean0: np.ndarray, label: str,
                      rtol: float) -> None:
        """The round trip and the chain rule at the points `X` `(N, n)` of the initial rule
        (`Y = phi(X)`), and the SDE of y finite there (see `initial`)."""
        N, n = X.shape
        name = self.coords.name
        back = np.asarray(self._inverse.map(N)(Y.T, p)).T
        scale = np.maximum(np.max(np.abs(X), axis=1), 1.0)
        err = np.where(np.all(np.isfinite(back), axis=1), np.max(np.abs(back - X), axis=1), np.inf) / scale
        k = int(np.argmax(err))
        if err[k] > rtol:
            raise ValueError(
                f"coordinates {name!r}: phi and phi^-1 are not inverses at {int(np.sum(err > rtol))} of the {label} "
                f"(mean0 = {mean0.tolist()}): at x = {X[k].tolist()}, phi^-1(phi(x)) = {back[k].tolist()} (relative "
                f"error {err[k]:.3g} > {rtol:g}); check the two expressions (phi^-1 must undo phi everywhere the "
                f"cloud goes, not only at mean0)"
            )
        # map(N) puts the N matrices side by side, (n, N n): block k is columns k n .. k n + n - 1
        chain = np.asarray(self._chain.map(N)(X.T, p)).reshape(n, N, n).transpose(1, 0, 2)
        off = np.max(np.abs(chain - np.eye(n)), axis=(1, 2))
        off = np.where(np.isfinite(off), off, np.inf)
        k = int(np.argmax(off))
        if off[k] > 1e-6:
            raise ValueError(
                f"coordinates {name!r}: (phi^-1)_y(phi(x)) phi_x(x) is not the identity at x = {X[k].tolist()} "
                f"(largest deviation {off[k]:.3g}; one of the {label}, mean0 = {mean0.tolist()}): phi^-1 is not "
                f"the inverse of phi near there, or phi is singular (a pseudo-inverse is not an inverse); a change "
                f"of coordinates needs a one-to-one smooth phi"
            )
        if ca.depends_on(self.sde.drift, self.sde.time) or ca.depends_on(self.sde.diffusion, self.sde.time):
            return  # the start time is not known here; propagate checks the rates at t[0]
        rates = np.asarray(self._y_rates.map(N)(Y.T, 0.0, p)).T
        bad = np.flatnonzero(~np.all(np.isfinite(rates), axis=1))
        if bad.size:
            raise ValueError(
                f"coordinates {name!r}: the SDE of y is singular (NaN or inf drift or diffusion) at {bad.size} of "
                f"the {label} mapped by phi, for mean0 = {mean0.tolist()}: at x = {X[bad[0]].tolist()} (y = "
                f"{Y[bad[0]].tolist()}); Ito's lemma there needs derivatives of phi that do not exist (e.g. "
                f"sqrt coordinates at 0): start farther from it, or use other coordinates"
            )

    def system(self, closure: Closure | str = "gaussian", *, invariants: bool = False) -> MomentSystem:
        r"""The moment system of `sde` under `closure`, built once per closure.

        Parameters
        ----------
        closure : Closure or str
            The closure, an object or a name. Default `'gaussian'`.
        invariants : bool
            `False` (default) tracks the mean and covariance of $y$ only: the invariants'
            moments then come from the back-map ([`BackMap`][casmom.transform.backmap.BackMap]),
            which for an invariant affine in $y$ (the two-body $h = \mu p$ in
            equinoctial elements) is the same number, and the ODE is much smaller. `True`
            also propagates $\mathbb{E}[U]$, $\operatorname{Var} U$.

        Returns
        -------
        MomentSystem

        Notes
        -----
        The invariance check is skipped: in $y$ the drift carries the Itô correction
        $\frac12 \operatorname{tr}(\phi_{xx} D)$, so $U_y^\top f_y$ is not zero even for an
        invariant $U$ of the noise-free $x$ system, and
        $\frac{d}{dt}\mathbb{E}[U] = \mathbb{E}[L_y U]$ keeps that term, which is exact
        ($L_y (U \circ \phi^{-1}) = (L_x U) \circ \phi^{-1}$).
        """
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
        """The [`BackMap`][casmom.transform.backmap.BackMap] of $y$ moments to $x$ moments by
        `rule`, built once per rule."""
        if rule not in self._backmaps:
            self._backmaps[rule] = BackMap(self.original, self.coords, rule)
        return self._backmaps[rule]

    def __repr__(self) -> str:
        return f"Transformed({self.original.name!r} in {self.coords.name!r})"


def transform(sde: SDE, coords: Coordinates) -> Transformed:
    r"""The SDE of $y = \phi(x)$ by Itô's lemma (module docstring).

    Parameters
    ----------
    sde : SDE
        The Itô SDE $dx = f\,dt + g\,dB$ of $x$.
    coords : Coordinates
        The change of coordinates, of the same dimension.

    Returns
    -------
    Transformed
        With $f_y = (L\phi)(\phi^{-1}(y))$, $L$ the generator of `sde`
        ([`casmom.generator`][casmom.generator.generator]): the transport $\phi_x f$ (or the
        coordinates' declared closed form `coords.transport`) plus the Itô correction
        $\frac12 \operatorname{tr}(\phi_{xx} D)$; $g_y = \phi_x g$ at $\phi^{-1}(y)$; $Q$, time
        and parameters unchanged; each invariant $U$ becomes `coords.invariants[U]` when
        declared, else $U(\phi^{-1}(y))$.

    Raises
    ------
    TypeError
        If `sde` is not an `SDE` or `coords` not a `Coordinates`.
    ValueError
        On a dimension mismatch, declared invariants the SDE lacks, a declared transport with a
        time-dependent drift, parameters that do not match the SDE's, or a jump process
        (`SDE(jumps=...)`: Itô's lemma does not transform its generator).

    Notes
    -----
    Drift and diffusion share one common-subexpression-eliminated graph (`casadi.cse`),
    since every node is copied once per cubature point by the closure. Derived outputs
    (`sde.derived`, e.g. the angular-momentum bounds) are not carried over.
    """
    if not isinstance(sde, SDE):
        raise TypeError(f"transform needs a casmom.SDE, got {type(sde).__name__}")
    if not isinstance(coords, Coordinates):
        raise TypeError(f"transform needs casmom.coordinates.Coordinates, got {type(coords).__name__}")
    if sde.jumps:
        raise ValueError(
            f"transform: {sde.name!r} is a jump process (SDE(jumps=...), e.g. a reaction network's cme()); Ito's "
            f"lemma changes the coordinates of a diffusion only, and applying it here would silently drop the "
            f"jumps. Propagate the jump process in its own coordinates (casmom.propagate(sde, ...)), or transform "
            f"its Langevin approximation (network.cle())"
        )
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
    old, new = param_substitution(sde, coords)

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
