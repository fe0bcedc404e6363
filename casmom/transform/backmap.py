"""Moments of ``x = phi^-1(Y)`` for a Gaussian (or a Gaussian mixture) ``Y``, by a stated cubature rule.

For ``Y ~ N(m, S)``, ``S = L L^T``, and the rule's nodes ``xi_i``, weights ``w_i`` for ``N(0, I)``::

    x_i = phi^-1(m + L xi_i),  E[x] ~= sum_i w_i x_i,  Cov x ~= sum_i w_i (x_i - E[x]) (x_i - E[x])^T,
    E[U] ~= sum_i w_i U(x_i),  Var U ~= sum_i w_i (U(x_i) - E[U])^2.
"""

from __future__ import annotations

from collections.abc import Mapping

import casadi as ca
import numpy as np

from ..closures.sigma_points import GaussHermite, Rule
from ..montecarlo.lower import lower
from ..sde import SDE
from .coordinates import Coordinates, param_substitution

__all__ = ["BackMap", "DEFAULT_BACK_RULE", "factor"]

#: The default rule of the back-map (and of the initial map through ``phi``): Gauss-Hermite
#: with 4 points per axis (degree 7, 4^n points, all weights positive, so the mapped-back
#: covariance is positive semi-definite).  It is evaluated numerically, not in the ODE.
DEFAULT_BACK_RULE: Rule = GaussHermite(order=4)

#: Points per call of the numeric back-map (bounds its temporary memory).
_CHUNK_POINTS = 100_000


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
        old, new = param_substitution(sde, coords)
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

    def points(self, mean, cov, *, clip: bool = False) -> np.ndarray:
        """Cubature points ``m + L xi_i``: ``(nt, N, n)`` for ``mean (nt, n)``, ``cov (nt, n, n)``
        (``clip``: see :func:`factor`)."""
        L = np.stack([factor(S, clip=clip) for S in np.asarray(cov, float)])
        return np.asarray(mean, float)[:, None, :] + np.einsum("ij,klj->kil", self.xi, L)

    def _evaluate(self, Y: np.ndarray, pvec: np.ndarray) -> np.ndarray:
        """``(x, U...)`` at the points ``Y (P, n)``: ``(P, n + k)``."""
        out = np.empty((self.sde.n + len(self.invariant_names), Y.shape[0]))
        for s in range(0, Y.shape[0], _CHUNK_POINTS):
            blk = np.ascontiguousarray(Y[s : s + _CHUNK_POINTS].T)
            self._f(out[:, s : s + blk.shape[1]], blk, pvec)
        return out.T

    def moments(self, mean, cov, params: Mapping | None = None, *, clip: bool = False):
        """``(mean_x (nt, n), cov_x (nt, n, n), {U: (E[U] (nt,), Var U (nt,))})`` from the
        moments of ``y``: ``mean (nt, n)`` (or ``(n,)``) and ``cov (nt, n, n)`` (or ``(n, n)``).
        A covariance of ``y`` that is not positive semi-definite is a ValueError, unless
        ``clip=True`` (used for a solution already flagged as failed; see :func:`factor`)."""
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
        V = self._evaluate(self.points(mean, cov, clip=clip).reshape(nt * N, n), pvec).reshape(nt, N, -1)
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


def factor(S: np.ndarray, *, clip: bool = False) -> np.ndarray:
    """A factor ``L`` with ``S = L L^T``: Cholesky, or for a semidefinite ``S`` the symmetric
    square root of its eigen-decomposition with eigenvalues clipped at 0.  A non-finite or
    clearly indefinite ``S`` is a ValueError, unless ``clip`` (a solution already flagged as
    failed): then its negative eigenvalues are clipped and a non-finite ``S`` gives NaNs."""
    if not np.all(np.isfinite(S)):
        if clip:
            return np.full(S.shape, np.nan)
        raise ValueError(f"back-map: the covariance of y has NaN or inf entries: {S}")
    S = 0.5 * (S + S.T)
    try:
        return np.linalg.cholesky(S)
    except np.linalg.LinAlgError:
        lam, V = np.linalg.eigh(S)
        if not clip and lam[0] < -1e-8 * max(abs(lam[-1]), 1e-300):
            raise ValueError(
                f"back-map: the covariance of y is not positive semi-definite (smallest eigenvalue {lam[0]:.3g}, "
                f"largest {lam[-1]:.3g}); the closure in these coordinates failed"
            ) from None
        return V * np.sqrt(np.maximum(lam, 0.0))
