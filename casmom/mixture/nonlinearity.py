r"""Per-component nonlinearity tests: when does one Gaussian stop describing a component?

**Curvature test** (`test='curvature'`; in the spirit of Kulik & LeGrand 2024, whose
nonlinearity index measures the flow's departure from its linearization along
directions of the covariance). For a component $N(m, P)$ with $P = \sum_k s_k s_k^\top$,
$s_k = \sqrt{\lambda_k}\,u_k$ (eigenpairs of $P$), propagate the $2n + 1$ points $m$ and
$m \pm s_k$ through the noise-free flow $\phi$ over the horizon $H$ and form

$$
\begin{aligned}
l_k &= \tfrac12\big(\phi(m + s_k) - \phi(m - s_k)\big),\\
d_k &= \tfrac12\big(\phi(m + s_k) + \phi(m - s_k) - 2\,\phi(m)\big)
     = \tfrac12\,\phi''[s_k, s_k] + O(|s|^4)
\end{aligned}
$$

($l_k$ is the linear push of $s_k$) and $\nu_k = \|L^+ d_k\|$ with $L = [l_1 \cdots l_n]$: the
shift of the mean that the curvature along $s_k$ causes over $H$, in units of the
component's linearly propagated standard deviations. A Gaussian fit is good while every
$\nu_k$ is small; the test fails when $\max_k \nu_k$ exceeds the threshold, and the split
direction is the $s_k$ of the largest $\nu_k$ (`direction='curvature'`) or of the largest
eigenvalue (`direction='eigen'`). Splitting along $s_k$ with a split of spread $s$ scales
$\nu_k$ of the pieces by about $s^2$ (0.45 for 3 pieces, 0.20 for 5).

**Entropy test** (`test='entropy'`, DeMars, Bishop & Jah, J. Guid. Control Dyn. 36(4),
2013). The entropy of $N(m, P)$ is $\frac12 \log\det(2\pi e P)$; its rate under the
closed covariance ODE is $\frac12 \operatorname{tr}(P^{-1} \dot P)$, under the linearized one
$\operatorname{tr} A(m) + \frac12 \operatorname{tr}(P^{-1} D(m))$ with $A = \partial f/\partial x$.
By Stein's lemma the closed rate is
$\operatorname{tr} \mathbb{E}[A] + \frac12 \operatorname{tr}(P^{-1} \mathbb{E}[D])$, so the mismatch is

$$
\nu = H\,\Big|\operatorname{tr}\big(\mathbb{E}[A] - A(m)\big)
      + \tfrac12 \operatorname{tr}\big(P^{-1} (\mathbb{E}[D] - D(m))\big)\Big| .
$$

It vanishes whenever $\operatorname{tr} A$ is constant and $D$ is additive -- divergence-free
(Hamiltonian: the two-body problem, the rigid body) and linearly damped oscillators
(Duffing, the pendulum) -- however bent the flow: the instantaneous entropy test is
blind there, and the curvature test is the default.
"""

from __future__ import annotations

from dataclasses import replace

import casadi as ca
import numpy as np

from ..solver import integrator

__all__ = ["principal_directions", "curvature_index", "entropy_index", "FlowProbe", "EntropyProbe"]


def principal_directions(cov: np.ndarray) -> np.ndarray:
    r"""The scaled principal directions of each covariance.

    Parameters
    ----------
    cov : numpy.ndarray
        Covariances $P$, shape `(N, n, n)`.

    Returns
    -------
    numpy.ndarray
        `S`, shape `(N, n, n)`, with columns $s_k = \sqrt{\lambda_k}\,u_k$ (largest
        $\lambda$ first): $P = S S^\top$ and $s_k^\top P^+ s_k = 1$ for $\lambda_k > 0$.

    Examples
    --------
    >>> import numpy as np
    >>> principal_directions(np.diag([1.0, 4.0])[None])[0]
    array([[0., 1.],
           [2., 0.]])
    """
    lam, U = np.linalg.eigh(0.5 * (cov + np.swapaxes(cov, 1, 2)))
    lam = np.clip(lam[:, ::-1], 0.0, None)
    return U[:, :, ::-1] * np.sqrt(lam)[:, None, :]


def curvature_index(phi0: np.ndarray, plus: np.ndarray, minus: np.ndarray) -> np.ndarray:
    r"""The curvature index $\nu_k = \|L^+ d_k\|$ of the module docstring.

    Parameters
    ----------
    phi0 : numpy.ndarray
        Flow images $\phi(m)$ of the means, shape `(N, n)`.
    plus, minus : numpy.ndarray
        Flow images $\phi(m \pm s_k)$, shape `(N, n, n)` (column `k` for $s_k$).

    Returns
    -------
    numpy.ndarray
        $\nu$, shape `(N, n)`: one index per component and principal direction.
    """
    lin = 0.5 * (plus - minus)
    d = 0.5 * (plus + minus) - phi0[:, :, None]
    return np.linalg.norm(np.linalg.pinv(lin, rcond=1e-10) @ d, axis=1)


def entropy_index(rate_closed: np.ndarray, rate_linear: np.ndarray, horizon: float) -> np.ndarray:
    r"""The entropy index $\nu = H\,|\dot h_{\mathrm{closed}} - \dot h_{\mathrm{lin}}|$ (module docstring).

    Parameters
    ----------
    rate_closed, rate_linear : numpy.ndarray
        The closed and linearized entropy rates, shape `(N,)`.
    horizon : float
        The horizon $H$.

    Returns
    -------
    numpy.ndarray
        $\nu$, shape `(N,)`.
    """
    return horizon * np.abs(rate_closed - rate_linear)


class FlowProbe:
    r"""The noise-free flow $\dot x = f(t, x, p)$ of many points at once over $[t_0, t_0 + H]$.

    One CVODES call for all points (the drift mapped over them), cached per point count in
    `system.cache` (so it is built once per system and count).

    Parameters
    ----------
    system : MomentSystem
        The component moment system; its SDE gives the drift $f$.
    solver : Cvodes
        The CVODES settings (the right-hand side in CasADi's virtual machine: the drift is small).
    """

    def __init__(self, system, solver):
        self.system = system
        self.solver = replace(solver, compiled=False)
        sde = system.sde
        self.f = ca.Function("drift", [sde.time, sde.state, sde.param_vector], [sde.drift])

    def _integrator(self, npts: int) -> ca.Function:
        return self.system.cache.integrator(
            ("mixture_flow", npts, self.solver),
            lambda: integrator("mixture_flow", self.f, self.solver, [1.0], t0=0.0, scaled=True, columns=npts),
        )

    def images(self, points: np.ndarray, t0: float, h: float, pvec: np.ndarray) -> np.ndarray:
        r"""The flow map $\phi_{t_0 \to t_0 + h}$ at `points`, shape `(npts, n)`; same shape out."""
        npts, n = points.shape
        F = self._integrator(npts)
        x = F(x0=points.reshape(-1), p=np.concatenate([pvec, [t0, h]]))["xf"]
        return np.asarray(x, float).reshape(npts, n)

    def curvature(self, mean: np.ndarray, cov: np.ndarray, t0: float, h: float, pvec: np.ndarray):
        r"""The curvature index of each component along each principal direction over $[t_0, t_0 + h]$.

        Parameters
        ----------
        mean : numpy.ndarray
            Component means, shape `(N, n)`.
        cov : numpy.ndarray
            Component covariances, shape `(N, n, n)`.
        t0, h : float
            Start and length of the horizon.
        pvec : numpy.ndarray
            The flat parameter vector.

        Returns
        -------
        nu : numpy.ndarray
            Shape `(N, n)` ([`curvature_index`][casmom.mixture.nonlinearity.curvature_index]).
        S : numpy.ndarray
            Shape `(N, n, n)`: the directions `S[:, :, k]`
            ([`principal_directions`][casmom.mixture.nonlinearity.principal_directions]).
        """
        N, n = mean.shape
        S = principal_directions(cov)
        pts = np.concatenate(
            [mean[:, None, :], mean[:, None, :] + np.swapaxes(S, 1, 2), mean[:, None, :] - np.swapaxes(S, 1, 2)],
            axis=1,
        )  # (N, 2n+1, n)
        img = self.images(pts.reshape(-1, n), t0, h, pvec).reshape(N, 2 * n + 1, n)
        phi0 = img[:, 0]
        plus = np.swapaxes(img[:, 1 : n + 1], 1, 2)
        minus = np.swapaxes(img[:, n + 1 :], 1, 2)
        return curvature_index(phi0, plus, minus), S


class EntropyProbe:
    r"""Closed and linearized entropy rates of components from their packed moments.

    One CasADi call for all components: the closed rate
    $\frac12 \operatorname{tr}(P^{-1} \dot P)$ and the linearized rate
    $\operatorname{tr} A(m) + \frac12 \operatorname{tr}(P^{-1} D(m))$ (module docstring).

    Parameters
    ----------
    system : MomentSystem
        The component moment system (its right-hand side gives $\dot P$).
    """

    def __init__(self, system):
        sde = system.sde
        n = system.n
        m = ca.SX.sym("m", system.size)
        t, p = sde.time, sde.param_vector
        dm = system.rhs(t, m, p)
        mu = m[:n]
        P = ca.SX.zeros(n, n)
        dP = ca.SX.zeros(n, n)
        k = n
        for j in range(n):
            for i in range(j + 1):
                P[i, j] = P[j, i] = m[k]
                dP[i, j] = dP[j, i] = dm[k]
                k += 1
        Pinv = ca.inv(P)
        closed = 0.5 * ca.trace(ca.mtimes(Pinv, dP))
        A = ca.substitute(ca.jacobian(sde.drift, sde.state), sde.state, mu)
        D = ca.substitute(sde.diffusion_matrix, sde.state, mu)
        linear = ca.trace(A) + 0.5 * ca.trace(ca.mtimes(Pinv, D))
        self.rates = ca.Function("entropy_rates", [t, m, p], [closed, linear])

    def index(self, t: float, M: np.ndarray, pvec: np.ndarray, horizon: float) -> np.ndarray:
        r"""The entropy index $\nu$, shape `(N,)`, for packed moments `M`, shape `(size, N)`."""
        N = M.shape[1]
        c, lin = self.rates.map(N)(t, M, np.repeat(pvec[:, None], N, axis=1))
        return entropy_index(np.asarray(c, float).ravel(), np.asarray(lin, float).ravel(), horizon)
