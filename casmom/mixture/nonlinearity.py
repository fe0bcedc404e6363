r"""Per-component tests: when does one Gaussian stop describing a component, and over what time?

**Time scale.** A component's own time scale is the inverse of the fastest local rate of the
flow it sits in: $\rho_i = \max |\lambda(A)|$, $A = \partial f / \partial x$, over its mean
and its $2n$ points $m_i \pm s_k$ ([`LinearProbe.linearize`][casmom.mixture.nonlinearity.LinearProbe.linearize]).
The propagator looks ahead over $H = \beta / \rho$ ($\rho = \max_i \rho_i$) and tests every
$H / m$: times chosen from the model and the state, never from the output grid.

**Noise over the look-ahead.** Over $[t, t + H]$ the noise adds to a component's covariance
the Lyapunov integral of its linearization $\dot x = A x$ (frozen at the mean). Pulled back to
$t$ through $e^{-As}$ it is

$$
W = \int_0^H e^{-As} D\, e^{-A^\top s}\, ds, \qquad
e^{AH} (P + W) e^{A^\top H} = e^{AH} P e^{A^\top H} + \int_0^H e^{A(H-s)} D\, e^{A^\top (H-s)} ds,
$$

the linearly propagated covariance at $t + H$, expressed at $t$
([`LinearProbe.noise`][casmom.mixture.nonlinearity.LinearProbe.noise], Van Loan's block
exponential, all components at once). The curvature test runs on $P_{\text{eff}} = P + W$:
the spread the component will have, so that a narrow component in a strongly diffusing
region is seen before the noise makes it wide.

**Curvature test** (`test='curvature'`; in the spirit of Kulik & LeGrand 2024, whose
nonlinearity index measures the flow's departure from its linearization along
directions of the covariance). For $N(m, P_{\text{eff}})$ with
$P_{\text{eff}} = \sum_k s_k s_k^\top$, $s_k = \sqrt{\lambda_k}\,u_k$ (eigenpairs), propagate the
$4n + 1$ points $m$, $m \pm s_k$ and $m \pm s_k/2$ through the noise-free flow $\phi$ over $H$
and form

$$
\begin{aligned}
l_k &= \tfrac12\big(\phi(m + s_k) - \phi(m - s_k)\big),\\
d_k &= \tfrac12\big(\phi(m + s_k) + \phi(m - s_k) - 2\,\phi(m)\big)
     = \tfrac12\,\phi''[s_k, s_k] + O(|s|^4),\\
c_k &= \tfrac43\Big(l_k - \big(\phi(m + \tfrac12 s_k) - \phi(m - \tfrac12 s_k)\big)\Big)
     = \tfrac16\,\phi'''[s_k, s_k, s_k] + O(|s|^5)
\end{aligned}
$$

($l_k$ is the push of $s_k$, $d_k$ and $c_k$ the even and odd parts of the departure of
$\phi(m \pm s_k)$ from the linearization $\phi(m) \pm \phi'[s_k]$) and

$$
\nu_k = \max\big(\|L^+ (d_k + c_k)\|,\ \|L^+ (d_k - c_k)\|\big), \qquad L = [l_1 \cdots l_n]:
$$

the departure of the flow from its linearization at the one-sigma points, in units of the
component's propagated standard deviations. A Gaussian fit is good while every $\nu_k$ is
small; the split direction is the $s_k$ of the largest $\nu_k$. In one dimension,
$\phi(x) = a x + b x^2$ gives $\nu = (b/a)\,\sigma$ (the mean shift the bend causes) and
$\phi(x) = a x + c x^3$ gives $\nu = c\sigma^2 / (a + c\sigma^2)$ (the tails the odd bend
stretches or squeezes). The odd part is what a component at a symmetry point of the flow has
alone -- Duffing's or the pendulum's at rest at the origin, a double well at its barrier --
where $d_k$ vanishes however strongly the flow bends the distribution (issue 22: before the
odd part was measured, the mixture left Duffing from $N(0, I)$ as one component, the Gaussian
closure's 49 % off). The index is linear in the spread along its own direction for the even
part, quadratic for the odd part and for a bend across it, so a split that leaves the
fraction $s^2$ of the variance along $s_k$ scales $\nu_k$ by $s$ to $s^2$.

**Entropy test** (`test='entropy'`, DeMars, Bishop & Jah, J. Guid. Control Dyn. 36(4),
2013). The entropy of $N(m, P)$ is $\frac12 \log\det(2\pi e P)$; its rate under the
closed covariance ODE is $\frac12 \operatorname{tr}(P^{-1} \dot P)$, under the linearized one
$\operatorname{tr} A(m) + \frac12 \operatorname{tr}(P^{-1} D(m))$. By Stein's lemma the closed
rate is $\operatorname{tr} \mathbb{E}[A] + \frac12 \operatorname{tr}(P^{-1} \mathbb{E}[D])$, so the
mismatch is

$$
\nu = H\,\Big|\operatorname{tr}\big(\mathbb{E}[A] - A(m)\big)
      + \tfrac12 \operatorname{tr}\big(P^{-1} (\mathbb{E}[D] - D(m))\big)\Big| .
$$

It vanishes whenever $\operatorname{tr} A$ is constant and $D$ is additive -- divergence-free
(Hamiltonian: the two-body problem, the rigid body) and linearly damped oscillators
(Duffing, the pendulum) -- however bent the flow: the instantaneous entropy test is
blind there, and the curvature test is the default.

Every probe integrates all its points in one CVODES call whose column count is rounded up
to a bucket ([`bucket`][casmom.mixture.nonlinearity.bucket]; the extra columns repeat the
first), so that a handful of integrators serves every component count.
"""

from __future__ import annotations

import threading
from dataclasses import replace

import casadi as ca
import numpy as np

from ..codegen.compiler import compiled_function
from ..solver import BufferedCall, integrator
from . import compiled as policy  # read at call time: the bounds can be changed (and are, in tests)

__all__ = [
    "principal_directions", "curvature_index", "entropy_index", "bucket", "expm", "spectral_radius",
    "LinearProbe", "FlowProbe", "EntropyProbe", "PROBE_RTOL", "flow_points",
]

#: The probes' relative tolerance at the loosest: an index is compared with a threshold, and
#: a few significant digits decide as well as ten.
PROBE_RTOL = 1e-6


def flow_points(n: int) -> int:
    """The flow probe's points per component of an `n`-state model: the mean, $\\pm s_k$ and $\\pm s_k/2$."""
    return 4 * n + 1


def bucket(k: int) -> int:
    r"""The column count an integrator is built for when `k` columns are needed: `k` rounded
    up to a multiple of $\max(4, 2^{\lfloor \log_2 k \rfloor} / 8)$ (at most 12.5 % more
    columns, a few dozen distinct counts up to $10^4$).

    Examples
    --------
    >>> [bucket(k) for k in (1, 5, 9, 100, 300, 1000)]
    [4, 8, 12, 104, 320, 1024]
    """
    k = max(int(k), 1)
    step = max(4, (1 << (k.bit_length() - 1)) // 8)
    return -(-k // step) * step


def _padded(cols: np.ndarray, k: int) -> np.ndarray:
    """`cols (size, c)` with columns repeated from the first up to `k` columns."""
    c = cols.shape[1]
    if c == k:
        return cols
    return np.hstack([cols, np.repeat(cols[:, :1], k - c, axis=1)])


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


def curvature_index(phi0: np.ndarray, plus: np.ndarray, minus: np.ndarray, half_plus: np.ndarray,
                    half_minus: np.ndarray) -> np.ndarray:
    r"""The curvature index $\nu_k = \max_\pm \|L^+ (d_k \pm c_k)\|$ of the module docstring.

    Parameters
    ----------
    phi0 : numpy.ndarray
        Flow images $\phi(m)$ of the means, shape `(N, n)`.
    plus, minus : numpy.ndarray
        Flow images $\phi(m \pm s_k)$, shape `(N, n, n)` (column `k` for $s_k$).
    half_plus, half_minus : numpy.ndarray
        Flow images $\phi(m \pm s_k / 2)$, shape `(N, n, n)`.

    Returns
    -------
    numpy.ndarray
        $\nu$, shape `(N, n)`: one index per component and principal direction.

    Examples
    --------
    The odd map $\phi(x) = x + 0.1 x^3$ at $m = 0$, $s = 1$: no even part, $\nu = 0.1 / 1.1$.

    >>> import numpy as np
    >>> phi = lambda x: np.array([[[x + 0.1 * x**3]]])
    >>> round(float(curvature_index(np.zeros((1, 1)), phi(1.0), phi(-1.0), phi(0.5), phi(-0.5))[0, 0]), 12)
    0.090909090909
    """
    lin = 0.5 * (plus - minus)
    d = 0.5 * (plus + minus) - phi0[:, :, None]
    c = (4.0 / 3.0) * (lin - (half_plus - half_minus))
    Li = np.linalg.pinv(lin, rcond=1e-10)
    return np.maximum(np.linalg.norm(Li @ (d + c), axis=1), np.linalg.norm(Li @ (d - c), axis=1))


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


def _sigma_points(mean: np.ndarray, S: np.ndarray) -> np.ndarray:
    """`(N, 2n+1, n)`: each mean, then mean + s_k, then mean - s_k (columns of `S (N, n, n)`)."""
    St = np.swapaxes(S, 1, 2)
    return np.concatenate([mean[:, None, :], mean[:, None, :] + St, mean[:, None, :] - St], axis=1)


def _probe_points(mean: np.ndarray, S: np.ndarray) -> np.ndarray:
    """`(N, 4n+1, n)`: the `_sigma_points`, then mean + s_k/2, then mean - s_k/2: the flow probe's points."""
    St = 0.5 * np.swapaxes(S, 1, 2)
    return np.concatenate([_sigma_points(mean, S), mean[:, None, :] + St, mean[:, None, :] - St], axis=1)


def spectral_radius(A: np.ndarray) -> np.ndarray:
    r"""$\max |\lambda|$ of each matrix of a stack `(K, n, n)`, `(K,)`: for $n = 2$ from the
    trace and determinant, $\lambda = \tau/2 \pm \sqrt{\tau^2/4 - \delta}$, else by `eigvals`;
    `inf` for a matrix with a NaN or inf entry.

    Examples
    --------
    >>> import numpy as np
    >>> float(spectral_radius(np.array([[[0.0, 1.0], [-4.0, 0.0]]]))[0])
    2.0
    """
    finite = np.isfinite(A).all(axis=(-2, -1))
    if not finite.all():  # a point outside the model's domain: no rate there (inf)
        out = np.full(A.shape[0], np.inf)
        out[finite] = spectral_radius(A[finite])
        return out
    if A.shape[-1] == 2:
        tr = A[:, 0, 0] + A[:, 1, 1]
        det = A[:, 0, 0] * A[:, 1, 1] - A[:, 0, 1] * A[:, 1, 0]
        disc = 0.25 * tr**2 - det
        root = np.sqrt(np.abs(disc))
        real = np.maximum(np.abs(0.5 * tr + root), np.abs(0.5 * tr - root))
        return np.where(disc >= 0, real, np.sqrt(np.maximum(det, 0.0)))
    return np.abs(np.linalg.eigvals(A)).max(axis=-1)


def expm(M: np.ndarray) -> np.ndarray:
    r"""The matrix exponential of each of a stack of matrices `(..., k, k)`: scaling and squaring
    of the Taylor series (degree 12 after scaling to $\|M\|_1 \le 1/2$: the truncation error is
    below $2^{-13}/13! \approx 2 \cdot 10^{-14}$ relative), all matrices at once. The degree-12
    polynomial is evaluated by Paterson and Stockmeyer's scheme, $\sum_k c_k X^k = B_0 + X^4(B_1
    + X^4 B_2)$ with $B_j = \sum_{i<4} c_{4j+i} X^i$ (and $c_{12} X^4$ in $B_2$): five matrix
    products instead of twelve.

    Examples
    --------
    >>> import numpy as np
    >>> bool(np.allclose(expm(np.array([[0.0, 1.0], [-1.0, 0.0]])), [[np.cos(1), np.sin(1)], [-np.sin(1), np.cos(1)]]))
    True
    """
    M = np.asarray(M, float)
    norm = np.abs(M).sum(axis=-2).max(axis=-1)
    finite = np.isfinite(norm)
    s = np.where(finite & (norm > 0.5), np.ceil(np.log2(np.where(norm > 0.5, norm, 1.0) / 0.5)), 0).astype(int)
    smax = int(s.max()) if s.size else 0
    X = M / (2.0 ** s)[..., None, None]
    eye = np.broadcast_to(np.eye(M.shape[-1]), M.shape)
    X2 = X @ X
    X3 = X2 @ X
    X4 = X2 @ X2
    c = 1.0 / np.cumprod(np.r_[1.0, np.arange(1.0, 13.0)])  # c_k = 1/k!, k = 0..12
    B = [c[4 * j] * eye + c[4 * j + 1] * X + c[4 * j + 2] * X2 + c[4 * j + 3] * X3 for j in range(3)]
    E = B[0] + X4 @ (B[1] + X4 @ (B[2] + c[12] * X4))
    for r in range(smax):
        sq = E @ E
        E = np.where((s > r)[..., None, None], sq, E)
    return np.where(finite[..., None, None], E, np.nan)


def chunk_count(points: int, chunk: int) -> int:
    r"""The chunks of `chunk` points a probe is called on for `points` points: exactly as many
    as hold them up to 4 (a few components' probe points: a [`bucket`][casmom.mixture.nonlinearity.bucket]
    would pad one component's 13 points of a 6-state model to 128), else a bucket.

    Examples
    --------
    >>> [chunk_count(k, 32) for k in (13, 33, 129, 1000)]
    [1, 2, 8, 32]
    """
    k = -(-max(int(points), 1) // chunk)
    return k if k <= 4 else bucket(k)


class LinearProbe:
    r"""The local rates $\rho$ and the noise $W$ a component gathers over a look-ahead (module
    docstring), from the drift's Jacobian and the diffusion at the components' points.

    The Jacobian and $D$ of `CHUNK` points at a time are one expanded SX function (compiled C
    where [`worth_compiling`][casmom.mixture.compiled.worth_compiling]: no virtual-machine
    dispatch per point), called on chunks of points.

    Parameters
    ----------
    system : MomentSystem
        The component moment system; its SDE gives $A = \partial f/\partial x$ and $D$.
    solver : Cvodes
        The solver's settings: whether the chunk function is compiled (`worth_compiling`); the
        virtual machine where it cannot be.
    """

    #: Points per chunk: small, because the last chunk is padded (one component's 13 points
    #: of a 6-state model in 16, not 64: the two-body problem in elements, t = 0..1, 16.4 ->
    #: 11.1 s), and large enough that the map's dispatch per chunk is nothing (Duffing's 1285
    #: points: the same time at 16 as at 64, benchmarks/mixture_speed.py's machine).
    CHUNK = 16

    def __init__(self, system, solver):
        sde = system.sde
        self.n = n = system.n
        t, x, p = sde.time, sde.state, sde.param_vector
        point = ca.Function("jacobian", [t, x, p], [ca.jacobian(sde.drift, x), sde.diffusion_matrix])
        X = ca.SX.sym("X", n, self.CHUNK)
        ts, ps = ca.SX.sym("t"), ca.SX.sym("p", p.shape[0])
        J, D = point.map(self.CHUNK)(ts, X, ca.repmat(ps, 1, self.CHUNK))
        chunk = ca.Function("mixture_jacobians", [ts, X, ps], [J, D]).expand()
        compiled = policy.worth_compiling(chunk, solver, policy.PROBES_COMPILED_MAX_INSTRUCTIONS)
        self.chunk = compiled_function(chunk, "casmom_mixture_jacobians") if compiled else chunk
        self._mapped: dict = {}
        # the probe is shared through the system's cache; a buffered call holds one memory of
        # its Function: each thread keeps its own
        self._local = threading.local()

    def at(self, t: float, points: np.ndarray, pvec: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        r"""$A$ and $D$ at `points (K, n)`, shape `(K, n, n)` each: one call of the chunk
        function mapped over a bucket of chunks."""
        K, n = points.shape
        if K == 0:
            return np.zeros((0, n, n)), np.zeros((0, n, n))
        c = self.CHUNK
        chunks = chunk_count(K, c)
        calls = self._local.__dict__.setdefault("calls", {})
        if chunks not in calls:
            if chunks not in self._mapped:
                # t and p shared by every chunk (not repeated inputs)
                self._mapped[chunks] = self.chunk.map(chunks, [True, False, True], [False, False])
            calls[chunks] = BufferedCall(self._mapped[chunks], [0, 1, 2], [0, 1])
        X = _padded(points.T, chunks * c)
        J, G = calls[chunks]([t], X, pvec)
        # J = [A_1 ... A_K] (n x nK): point k's block in columns k n .. k n + n
        A = J.reshape(n, -1, n).transpose(1, 0, 2)[:K]
        D = G.reshape(n, -1, n).transpose(1, 0, 2)[:K]
        return A, D

    def linearize(self, t: float, mean: np.ndarray, cov: np.ndarray, pvec: np.ndarray):
        r"""At each component: $\rho_i = \max |\lambda(A)|$ over its mean and points $m_i \pm s_k$
        of `cov` `(N,)`, and $A$, $D$ at its mean `(N, n, n)` each."""
        N, n = mean.shape
        A, D = self.at(t, _sigma_points(mean, principal_directions(cov)).reshape(-1, n), pvec)
        rho = spectral_radius(A).reshape(N, 2 * n + 1).max(axis=1)
        at_mean = np.arange(N) * (2 * n + 1)
        return rho, A[at_mean], D[at_mean]

    @staticmethod
    def noise(A: np.ndarray, D: np.ndarray, h: float) -> np.ndarray:
        r"""$W = \int_0^h e^{-As} D e^{-A^\top s} ds$, `(N, n, n)`: the noise gathered over $h$ at
        the linearization frozen at the mean, pulled back to the start (module docstring).
        Van Loan's block exponential: $\exp\big(h \begin{bmatrix} A & D \\ 0 & -A^\top
        \end{bmatrix}\big) = \begin{bmatrix} \cdot & F_{12} \\ 0 & F_{22} \end{bmatrix}$,
        $W = F_{22}^\top F_{12}$."""
        N, n, _ = A.shape
        C = np.zeros((N, 2 * n, 2 * n))
        C[:, :n, :n] = A
        C[:, :n, n:] = D
        C[:, n:, n:] = -np.swapaxes(A, 1, 2)
        F = expm(h * C)
        W = np.swapaxes(F[:, n:, n:], 1, 2) @ F[:, :n, n:]
        return 0.5 * (W + np.swapaxes(W, 1, 2))


class FlowProbe:
    r"""The noise-free flow $\dot x = f(t, x, p)$ of many points at once over $[t_0, t_0 + H]$.

    One CVODES call for all points: the drift of `CHUNK` points is one expanded SX function
    (compiled where [`worth_compiling`][casmom.mixture.compiled.worth_compiling]), mapped
    over the chunks; the chunk count is
    rounded up by [`chunk_count`][casmom.mixture.nonlinearity.chunk_count] (the extra points repeat the
    first) so that a handful of integrators serves every component count, kept in one entry
    of `system.cache`.

    Parameters
    ----------
    system : MomentSystem
        The component moment system; its SDE gives the drift $f$.
    solver : Cvodes
        The CVODES settings (the relative tolerance at most `PROBE_RTOL`).
    """

    CHUNK = 16  #: points per chunk (as LinearProbe's, for the same reasons)

    def __init__(self, system, solver):
        sde = system.sde
        self.n = n = system.n
        solver = replace(solver, rtol=max(solver.rtol, PROBE_RTOL))
        f = ca.Function("drift", [sde.time, sde.state, sde.param_vector], [sde.drift])
        t, p = ca.SX.sym("t"), ca.SX.sym("p", sde.param_vector.shape[0])
        x = ca.SX.sym("x", n * self.CHUNK)
        X = ca.reshape(x, n, self.CHUNK)
        out = ca.vec(f.map(self.CHUNK)(t, X, ca.repmat(p, 1, self.CHUNK)))
        self.rhs = ca.Function("mixture_flow", [t, x, p], [out]).expand()
        self._compiled = system.cache.integrator(("mixture_flow", "compiled"), dict)
        if (not solver.compiled and policy.worth_compiling(self.rhs, solver, policy.PROBES_COMPILED_MAX_INSTRUCTIONS)
                and policy.compile_quietly(self.rhs, self._compiled)):
            solver = replace(solver, compiled=True)
        self.solver = solver
        self._built = system.cache.integrator(("mixture_flow", solver), dict)
        self._calls: dict = {}  # this probe's buffered calls of the shared integrators

    def _integrator(self, columns: int) -> BufferedCall:
        """`(x0, p) -> xf` for `columns` chunks: the integrator is the system's (shared), its
        buffered call this probe's (one probe per propagation)."""
        if columns not in self._calls:
            if columns not in self._built:
                self._built[columns] = integrator("mixture_flow", self.rhs, self.solver, [1.0], t0=0.0, scaled=True,
                                                  columns=columns, cache=self._compiled, fallback=True)
            self._calls[columns] = BufferedCall(self._built[columns], ["x0", "p"], ["xf"])
        return self._calls[columns]

    def images(self, points: np.ndarray, t0: float, h: float, pvec: np.ndarray) -> np.ndarray:
        r"""The flow map $\phi_{t_0 \to t_0 + h}$ at `points`, shape `(npts, n)`; same shape out."""
        K, n = points.shape
        columns = chunk_count(K, self.CHUNK)
        cols = _padded(points.T, columns * self.CHUNK)
        x, = self._integrator(columns)(cols, np.concatenate([pvec, [t0, h]]))
        return x.reshape(n, -1, order="F")[:, :K].T

    def curvature(self, mean: np.ndarray, S: np.ndarray, t0: float, h: float, pvec: np.ndarray) -> np.ndarray:
        r"""The curvature index of each component along each of its directions over $[t_0, t_0 + h]$.

        Parameters
        ----------
        mean : numpy.ndarray
            Component means, shape `(N, n)`.
        S : numpy.ndarray
            Shape `(N, n, n)`: the directions `S[:, :, k]` (the scaled principal directions of
            the covariance tested, [`principal_directions`][casmom.mixture.nonlinearity.principal_directions]).
        t0, h : float
            Start and length of the horizon.
        pvec : numpy.ndarray
            The flat parameter vector.

        Returns
        -------
        numpy.ndarray
            $\nu$, shape `(N, n)` ([`curvature_index`][casmom.mixture.nonlinearity.curvature_index]).
        """
        N, n = mean.shape
        pts = _probe_points(mean, S)
        img = self.images(pts.reshape(-1, n), t0, h, pvec).reshape(N, flow_points(n), n)
        plus, minus, half_plus, half_minus = (np.swapaxes(img[:, 1 + j * n : 1 + (j + 1) * n], 1, 2) for j in range(4))
        return curvature_index(img[:, 0], plus, minus, half_plus, half_minus)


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
