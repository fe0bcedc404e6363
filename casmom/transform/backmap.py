r"""Moments of $x = \phi^{-1}(Y)$ for a Gaussian (or a Gaussian mixture) $Y$, by a stated cubature rule.

For $Y \sim N(m, S)$, $S = L L^\top$, and the rule's nodes $\xi_i$, weights $w_i$ for $N(0, I)$:

$$
\begin{aligned}
x_i &= \phi^{-1}(m + L\xi_i),\\
\mathbb{E}[x] &\approx \sum_i w_i x_i, \qquad
\operatorname{Cov} x \approx \sum_i w_i\,(x_i - \mathbb{E}[x])(x_i - \mathbb{E}[x])^\top,\\
\mathbb{E}[U] &\approx \sum_i w_i\,U(x_i), \qquad
\operatorname{Var} U \approx \sum_i w_i\,\big(U(x_i) - \mathbb{E}[U]\big)^2 .
\end{aligned}
$$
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

#: The default rule of the back-map (and of the initial map through $\phi$): Gauss-Hermite
#: with 4 points per axis (degree 7, $4^n$ points, all weights positive, so the mapped-back
#: covariance is positive semi-definite).  It is evaluated numerically, not in the ODE.
DEFAULT_BACK_RULE: Rule = GaussHermite(order=4)

#: Points per call of the numeric back-map (bounds its temporary memory).
_CHUNK_POINTS = 100_000


class BackMap:
    r"""Moments of $x = \phi^{-1}(Y)$ (and of the invariants $U(x)$) for $Y \sim N(m, S)$,
    by a cubature rule (module docstring); a mixture componentwise
    ([`mixture`][casmom.transform.backmap.BackMap.mixture]).

    Parameters
    ----------
    sde : SDE
        The SDE of $x$ (its invariants are mapped back too).
    coords : Coordinates
        The change of coordinates $y = \phi(x)$.
    rule : Rule
        The cubature rule. It must have non-negative weights for the covariance to be
        positive semi-definite by construction (Gauss-Hermite, sr3, the unscented transform
        with $\kappa \ge 0$); the fifth-degree rule has a negative weight for $n \ge 5$
        (allowed, stated in `describe()`). Default `DEFAULT_BACK_RULE`.

    Raises
    ------
    TypeError
        If `rule` is not a cubature rule.

    Notes
    -----
    Evaluated numerically: the rule's size costs time in this post-processing only, never
    in the moment ODE.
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
        r"""Cubature points $m + L\xi_i$, shape `(nt, N, n)`, for `mean` `(nt, n)` and `cov`
        `(nt, n, n)` (`clip`: see `casmom.transform.backmap.factor`)."""
        L = np.stack([factor(S, clip=clip) for S in np.asarray(cov, float)])
        return np.asarray(mean, float)[:, None, :] + np.einsum("ij,klj->kil", self.xi, L)

    def _evaluate(self, Y: np.ndarray, pvec: np.ndarray) -> np.ndarray:
        """`(x, U...)` at the points `Y` `(P, n)`: shape `(P, n + k)`."""
        out = np.empty((self.sde.n + len(self.invariant_names), Y.shape[0]))
        for s in range(0, Y.shape[0], _CHUNK_POINTS):
            blk = np.ascontiguousarray(Y[s : s + _CHUNK_POINTS].T)
            self._f(out[:, s : s + blk.shape[1]], blk, pvec)
        return out.T

    def moments(self, mean, cov, params: Mapping | None = None, *, clip: bool = False):
        r"""The moments of $x$ (and of the invariants) from the moments of $y$ (module docstring).

        Parameters
        ----------
        mean : array_like
            $m$, shape `(nt, n)` (or `(n,)`: then the results have no time axis).
        cov : array_like
            $S$, shape `(nt, n, n)` (or `(n, n)`).
        params : Mapping, optional
            Parameter values (default: the SDE's defaults).
        clip : bool
            Clip a covariance of $y$ that is not positive semi-definite (used for a solution
            already flagged as failed; see `casmom.transform.backmap.factor`).

        Returns
        -------
        mean_x : numpy.ndarray
            $\mathbb{E}[x]$, shape `(nt, n)`.
        cov_x : numpy.ndarray
            $\operatorname{Cov} x$, shape `(nt, n, n)`.
        invariants : dict
            `{U: (E[U], Var U)}`, each of shape `(nt,)`.

        Raises
        ------
        ValueError
            On a shape mismatch, or (unless `clip`) a covariance of $y$ that is not positive
            semi-definite.
        """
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
        r"""Moments of $x$ for a Gaussian mixture $\sum_c w_c\,N(m_c, S_c)$ in $y$.

        Each component maps back by the rule ([`moments`][casmom.transform.backmap.BackMap.moments]),
        then

        $$
        \begin{aligned}
        \mathbb{E}[x] &= \sum_c w_c\,\mathbb{E}_c[x],\\
        \operatorname{Cov} x &= \sum_c w_c \big(\operatorname{Cov}_c x
            + (\mathbb{E}_c[x] - \mathbb{E}[x])(\mathbb{E}_c[x] - \mathbb{E}[x])^\top\big),\\
        \mathbb{E}[U] &= \sum_c w_c\,\mathbb{E}_c[U],\\
        \operatorname{Var} U &= \sum_c w_c \big(\operatorname{Var}_c U + (\mathbb{E}_c[U] - \mathbb{E}[U])^2\big).
        \end{aligned}
        $$

        Parameters
        ----------
        weights : array_like
            $w_c$, shape `(nc,)` or `(nt, nc)`: non-negative, summing to 1.
        means : array_like
            $m_c$, shape `(nt, nc, n)`, or `(nc, n)` for one time (then the results have no
            time axis).
        covs : array_like
            $S_c$, shape `(nt, nc, n, n)`, or `(nc, n, n)` for one time.
        params : Mapping, optional
            Parameter values (default: the SDE's defaults).

        Returns
        -------
        mean_x : numpy.ndarray
            Shape `(nt, n)`.
        cov_x : numpy.ndarray
            Shape `(nt, n, n)`.
        invariants : dict
            `{U: (E[U], Var U)}`.

        Raises
        ------
        ValueError
            On a shape mismatch or weights that are negative or do not sum to 1.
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
    r"""A factor $L$ with $S = L L^\top$.

    Parameters
    ----------
    S : numpy.ndarray
        A covariance, shape `(n, n)`.
    clip : bool
        For a solution already flagged as failed: clip negative eigenvalues, and return NaNs
        for a non-finite `S`, instead of raising.

    Returns
    -------
    numpy.ndarray
        The Cholesky factor, or for a semidefinite $S$ the scaled eigenvectors
        $V \operatorname{diag}(\sqrt{\lambda})$ of its eigen-decomposition, eigenvalues
        clipped at 0.

    Raises
    ------
    ValueError
        For a non-finite or clearly indefinite `S`, unless `clip`.

    Examples
    --------
    >>> import numpy as np
    >>> S = np.array([[4.0, 2.0], [2.0, 1.0]])  # rank 1: no Cholesky factor
    >>> L = factor(S)
    >>> bool(np.allclose(L @ L.T, S))
    True
    """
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
