r"""Sigma-point and cubature rules for Gaussian expectations of non-polynomial integrands.

A rule is a set of nodes $\xi_i$ and weights $w_i$ for the standard normal $N(0, I_n)$; for
$X \sim N(\mu, \Sigma)$ with $\Sigma = LL^\top$,

$$
\mathbb{E}[\varphi(X)] \approx \sum_i w_i\, \varphi(\mu + L\xi_i).
$$

The rule has *degree* $d$ when this is exact for every polynomial $\varphi$ of total degree
$\le d$ (for every $\mu$, $\Sigma$: the affine map $\mu + L\xi$ keeps the degree). $L$ is a
Cholesky factor of the covariance built symbolically inside the CasADi graph
(`cholesky_sx`), so the closed moment ODE stays one expression.

Rules (frozen, comparable option objects):

| rule | degree | points | weights |
|---|---|---|---|
| `UnscentedTransform` | 3 | $2n + 1$ | $\frac{\lambda}{n+\lambda}$, $\frac{1}{2(n+\lambda)}$ |
| `SphericalRadial3` | 3 | $2n$ | $\frac{1}{2n}$, all positive |
| `FifthDegree` | 5 | $2n^2 + 1$ | negative off-centre weight for $n \ge 5$ |
| `GaussHermite(p)` | $2p - 1$ | $p^n$ | products of 1-D Gauss–Hermite weights |
"""

from __future__ import annotations

import itertools
from abc import ABC, abstractmethod
from dataclasses import dataclass

import casadi as ca
import numpy as np

from ..algebra.linalg import PIVOT_RTOL, cholesky_sx

__all__ = [
    "Rule",
    "UnscentedTransform",
    "SphericalRadial3",
    "FifthDegree",
    "GaussHermite",
    "cholesky_sx",
    "sigma_points",
    "rule_expectation",
    "parse_rule",
    "relative_pivots",
]

#: A Cholesky pivot ``d_j`` with ``|d_j| <= PIVOT_RTOL * |Sigma_jj|`` is a semidefinite
#: direction (e.g. a state known exactly at t0): its column of ``L`` is set to zero.
#: Below ``-PIVOT_RTOL * |Sigma_jj|`` the covariance is not positive semi-definite.


class Rule(ABC):
    """A cubature rule for $N(0, I_n)$; subclasses are small frozen dataclasses."""

    #: Short name used in closure strings ('gaussian:sr3') and in the exactness report.
    key: str = ""

    @property
    @abstractmethod
    def degree(self) -> int:
        """Highest total polynomial degree integrated exactly."""

    @abstractmethod
    def num_points(self, n: int) -> int:
        """Number of nodes in dimension `n` (raises if the rule is not defined there)."""

    @abstractmethod
    def _nodes(self, n: int) -> tuple[np.ndarray, np.ndarray]:
        """Nodes `(N, n)` and weights `(N,)` for dimension `n` (already validated)."""

    def check_dimension(self, n: int) -> None:
        """Raise `ValueError` if the rule is not defined in dimension `n`."""
        if not isinstance(n, (int, np.integer)) or n < 1:
            raise ValueError(f"{self!r}: the state dimension must be a positive integer, got {n!r}")

    def nodes(self, n: int) -> tuple[np.ndarray, np.ndarray]:
        """Nodes `xi (N, n)` and weights `w (N,)` with `sum_i w_i p(xi_i) = E[p(Z)]`,
        `Z ~ N(0, I_n)`, for every polynomial `p` of degree <= `degree`."""
        self.check_dimension(n)
        return self._nodes(int(n))

    def label(self, n: int) -> str:
        """`'<key> (degree d, N points)'`: what the exactness report prints per equation."""
        return f"{self.key} (degree {self.degree}, {self.num_points(n)} points)"

    @property
    def spec(self) -> str:
        """The rule's name as [`parse_rule`][casmom.closures.sigma_points.parse_rule] reads it
        back: the key, with the options that differ from the defaults (`'ut(alpha=1)'`)."""
        fields = getattr(self, "__dataclass_fields__", {})
        changed = [f"{k}={getattr(self, k)!r}" for k, f in fields.items() if getattr(self, k) != f.default]
        return f"{self.key}({','.join(changed)})" if changed else self.key

    def describe(self) -> dict:
        out = {"rule": self.key, "degree": self.degree}
        out.update({k: v for k, v in self.__dict__.items()})
        return out


@dataclass(frozen=True)
class UnscentedTransform(Rule):
    r"""The unscented transform (Julier & Uhlmann; scaled form of Wan & van der Merwe).

    With $\lambda = \alpha^2(n + \kappa) - n$ and $c = n + \lambda = \alpha^2(n + \kappa)$ the nodes
    are $0$ and $\pm\sqrt{c}\,e_i$, the mean weights $W_0 = \lambda/c$ and $W_i = 1/(2c)$.
    Degree 3 (odd moments vanish by symmetry, $\mathbb{E}[Z_i^2] = 2cW_i = 1$). $\kappa = 3 - n$
    also matches $\mathbb{E}[Z_i^4] = 3$ (Julier's choice) but not the mixed fourth moments, so
    the degree stays 3.

    Every expectation in a moment ODE is of the form $\mathbb{E}[\varphi(X)]$ and uses the mean
    weights; `beta` only enters the UT estimate of a *transformed* covariance (`transform`),
    through the centre weight $W_0^c = W_0 + 1 - \alpha^2 + \beta$. The defaults $\alpha = 1$,
    $\beta = 2$, $\kappa = 0$ keep every weight $\ge 0$ ($W_0 = 0$); the popular
    $\alpha = 10^{-3}$ gives $W_0 \approx -10^6$ and cancellation in the moment ODE.
    """

    alpha: float = 1.0
    beta: float = 2.0
    kappa: float = 0.0
    key = "ut"

    def __post_init__(self) -> None:
        for name in ("alpha", "beta", "kappa"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float, np.floating, np.integer)) or not np.isfinite(v):
                raise TypeError(f"UnscentedTransform({name}=...) must be a finite number, got {v!r}")
        if self.alpha <= 0:
            raise ValueError(
                f"UnscentedTransform(alpha=...) must be > 0 (the spread of the points), got {self.alpha!r}"
            )

    @property
    def degree(self) -> int:
        return 3

    def check_dimension(self, n: int) -> None:
        super().check_dimension(n)
        if n + self.kappa <= 0:
            raise ValueError(
                f"UnscentedTransform(kappa={self.kappa!r}) is not defined for n = {n} states: it needs "
                f"n + kappa > 0 (the points sit at +-sqrt(alpha^2 (n + kappa))); pass kappa > {-n}, e.g. kappa=0"
            )

    def num_points(self, n: int) -> int:
        self.check_dimension(n)
        return 2 * n + 1

    def _scale(self, n: int) -> float:
        return self.alpha**2 * (n + self.kappa)

    def _nodes(self, n: int) -> tuple[np.ndarray, np.ndarray]:
        c = self._scale(n)
        eye = np.eye(n)
        xi = np.vstack([np.zeros((1, n)), np.sqrt(c) * eye, -np.sqrt(c) * eye])
        w = np.full(2 * n + 1, 1.0 / (2.0 * c))
        w[0] = (c - n) / c
        return xi, w

    def covariance_weights(self, n: int) -> np.ndarray:
        """Weights `W^c` of the transformed covariance: the mean weights with
        `W0c = W0 + 1 - alpha^2 + beta` at the centre."""
        _, w = self.nodes(n)
        wc = w.copy()
        wc[0] += 1.0 - self.alpha**2 + self.beta
        return wc

    def transform(self, fun, mean, cov) -> tuple[np.ndarray, np.ndarray]:
        """The classical UT of `y = fun(x)` (numpy): `(E_ut[y], Cov_ut[y])` with
        `Cov_ut = sum_i W^c_i (y_i - ybar)(y_i - ybar)^T`.  `fun` maps an `(n,)` array
        to an `(m,)` array."""
        mean = np.asarray(mean, dtype=float)
        cov = np.asarray(cov, dtype=float)
        xi, w = self.nodes(mean.size)
        L = np.linalg.cholesky(cov)
        ys = np.array([np.atleast_1d(fun(mean + L @ z)) for z in xi], dtype=float)
        ybar = w @ ys
        d = ys - ybar
        return ybar, (self.covariance_weights(mean.size)[:, None] * d).T @ d


@dataclass(frozen=True)
class SphericalRadial3(Rule):
    r"""Third-degree spherical-radial cubature (Arasaratnam & Haykin's CKF rule).

    Nodes $\pm\sqrt{n}\,e_i$, weights $1/(2n)$: $2n$ points, all weights positive, so the closed
    expectation is a positive functional (an inequality that holds pointwise survives it).
    Degree 3.
    """

    key = "sr3"

    @property
    def degree(self) -> int:
        return 3

    def num_points(self, n: int) -> int:
        self.check_dimension(n)
        return 2 * n

    def _nodes(self, n: int) -> tuple[np.ndarray, np.ndarray]:
        eye = np.sqrt(n) * np.eye(n)
        return np.vstack([eye, -eye]), np.full(2 * n, 1.0 / (2 * n))


@dataclass(frozen=True)
class FifthDegree(Rule):
    r"""Fully symmetric fifth-degree rule with $2n^2 + 1$ points (McNamee & Stenger 1967; the point
    set of the fifth-degree cubature Kalman filter).

    With $u = \sqrt3$: the centre, weight $1 + (n^2 - 7n)/18$; $\pm u\,e_i$ ($2n$ points), weight
    $(4 - n)/18$; $\pm u\,e_i \pm u\,e_j$, $i < j$ ($2n(n-1)$ points), weight $1/36$. Moment
    conditions (all verified in the tests): the weights sum to 1,

    $$
    \mathbb{E}[Z_i^2] = \tfrac{6(4-n)}{18} + \tfrac{12(n-1)}{36} = 1, \quad
    \mathbb{E}[Z_i^4] = \tfrac{18(4-n)}{18} + \tfrac{36(n-1)}{36} = 3, \quad
    \mathbb{E}[Z_i^2 Z_j^2] = 4 \cdot \tfrac{9}{36} = 1;
    $$

    odd moments vanish by symmetry. For $n = 1$ it is the 3-point Gauss–Hermite rule. For
    $n \ge 5$ the axis weight is negative.
    """

    key = "fifth"

    @property
    def degree(self) -> int:
        return 5

    def num_points(self, n: int) -> int:
        self.check_dimension(n)
        return 2 * n * n + 1

    def _nodes(self, n: int) -> tuple[np.ndarray, np.ndarray]:
        u = np.sqrt(3.0)
        pts = [np.zeros(n)]
        wts = [1.0 + (n * n - 7 * n) / 18.0]
        for i in range(n):
            for s in (1.0, -1.0):
                p = np.zeros(n)
                p[i] = s * u
                pts.append(p)
                wts.append((4.0 - n) / 18.0)
        for i, j in itertools.combinations(range(n), 2):
            for si, sj in itertools.product((1.0, -1.0), repeat=2):
                p = np.zeros(n)
                p[i], p[j] = si * u, sj * u
                pts.append(p)
                wts.append(1.0 / 36.0)
        return np.array(pts), np.array(wts)


@dataclass(frozen=True)
class GaussHermite(Rule):
    r"""Tensor-product Gauss–Hermite rule of `order` $p$ points per axis ($p^n$ points).

    1-D nodes and weights of `hermegauss` (weight $e^{-z^2/2}$) divided by $\sqrt{2\pi}$; exact
    for every polynomial of degree $\le 2p - 1$ in each variable, hence of total degree
    $2p - 1$. `max_points` guards against the $p^n$ growth (each point is a copy of the
    integrand in the CasADi graph).
    """

    order: int = 3
    max_points: int = 20_000
    key = "gh"

    def __post_init__(self) -> None:
        for name in ("order", "max_points"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
                raise ValueError(f"GaussHermite({name}=...) must be a positive integer, got {v!r}")

    @property
    def degree(self) -> int:
        return 2 * self.order - 1

    def check_dimension(self, n: int) -> None:
        super().check_dimension(n)
        if self.order**n > self.max_points:
            raise ValueError(
                f"GaussHermite(order={self.order}) needs {self.order}^{n} = {self.order**n} points for n = {n} "
                f"states, more than max_points={self.max_points}; use a lower order, FifthDegree() "
                f"({2 * n * n + 1} points, degree 5), or raise max_points"
            )

    def label(self, n: int) -> str:
        return f"gh{self.order} (degree {self.degree}, {self.num_points(n)} points)"

    def num_points(self, n: int) -> int:
        self.check_dimension(n)
        return self.order**n

    def _nodes(self, n: int) -> tuple[np.ndarray, np.ndarray]:
        z, w = np.polynomial.hermite_e.hermegauss(self.order)
        w = w / np.sqrt(2.0 * np.pi)
        pts = np.array(list(itertools.product(z, repeat=n)))
        wts = np.prod(np.array(list(itertools.product(w, repeat=n))), axis=1)
        return pts, wts


# -- symbolic factor and expectation -----------------------------------------------




def relative_pivots(S: np.ndarray) -> np.ndarray:
    """Numeric Cholesky pivots `d_j / |S_jj|` of the same recurrence as `cholesky_sx`
    (`nan` where `S_jj = 0`); a value below `-PIVOT_RTOL` means not positive semi-definite."""
    S = np.asarray(S, dtype=float)
    n = S.shape[0]
    L = np.zeros((n, n))
    out = np.empty(n)
    for j in range(n):
        d = S[j, j] - L[j, :j] @ L[j, :j]
        out[j] = d / abs(S[j, j]) if S[j, j] != 0 else (0.0 if d == 0 else np.sign(d) * np.inf)
        ljj = 0.0 if abs(d) <= PIVOT_RTOL * abs(S[j, j]) or d < 0 else np.sqrt(d)
        L[j, j] = ljj
        if ljj > 0:
            L[j + 1 :, j] = (S[j, j + 1 :] - L[j + 1 :, :j] @ L[j, :j]) / ljj
    return out


def sigma_points(mu: ca.SX, Sigma: ca.SX, rule: Rule) -> tuple[ca.SX, np.ndarray]:
    """Sigma points `X (n, N)` with columns `mu + L xi_i` and the rule's weights `(N,)`."""
    n = mu.shape[0]
    xi, w = rule.nodes(n)
    L = cholesky_sx(Sigma)
    X = ca.repmat(mu, 1, xi.shape[0]) + ca.mtimes(L, ca.DM(xi.T))
    return X, w


def rule_expectation(phi: ca.SX, x: ca.SX, mu: ca.SX, Sigma: ca.SX, rule: Rule) -> ca.SX:
    r"""The rule's approximation $\sum_i w_i \operatorname{vec}(\varphi)(\mu + L\xi_i)$ of
    $\mathbb{E}[\operatorname{vec}(\varphi(X))]$, $X \sim N(\mu, \Sigma)$, as an SX column.

    Symbols of `phi` other than `x` (parameters, tracked moments) are passed through unchanged.
    """
    v = ca.densify(ca.vec(ca.SX(phi)))
    others = [s for s in ca.symvar(v) if not ca.depends_on(s, x)]
    extra = ca.vertcat(*others) if others else ca.SX(0, 1)
    X, w = sigma_points(mu, Sigma, rule)
    F = ca.Function("integrand", [x, extra], [v])
    vals = F.map(X.shape[1])(X, extra)  # (k, N); `extra` is broadcast to every point
    return ca.mtimes(vals, ca.DM(w))


# -- names ------------------------------------------------------------------------------

_RULES = {"ut": UnscentedTransform, "sr3": SphericalRadial3, "fifth": FifthDegree, "gh": GaussHermite}
_ALIASES = {"unscented": "ut", "cubature": "sr3", "ckf": "sr3", "spherical-radial": "sr3", "5": "fifth"}


def _number(text: str, what: str):
    try:
        v = float(text)
    except ValueError:
        raise ValueError(f"rule option {what}: expected a number, got {text!r}") from None
    return int(v) if v.is_integer() and what in ("order", "max_points") else v


def parse_rule(text: str) -> Rule:
    """A rule from its name: `'ut'`, `'ut(alpha=1,beta=2,kappa=0)'`, `'sr3'`
    (alias `'cubature'`), `'fifth'`, `'gh3'` / `'gh(order=3)'`."""
    if not isinstance(text, str):
        raise TypeError(f"a rule name must be a string, got {type(text).__name__}")
    s = text.strip().lower().replace(" ", "")
    name, _, rest = s.partition("(")
    kwargs = {}
    if rest:
        if not rest.endswith(")"):
            raise ValueError(f"rule {text!r}: unbalanced parentheses; write e.g. 'ut(alpha=1,kappa=0)'")
        for item in filter(None, rest[:-1].split(",")):
            key, eq, val = item.partition("=")
            if not eq:
                raise ValueError(f"rule {text!r}: option {item!r} must be written key=value")
            kwargs[key] = _number(val, key)
    if name.startswith("gh") and name[2:].isdigit():
        kwargs.setdefault("order", int(name[2:]))
        name = "gh"
    name = _ALIASES.get(name, name)
    if name not in _RULES:
        raise ValueError(
            f"unknown sigma-point rule {text!r}; valid: 'ut', 'ut(alpha=..,beta=..,kappa=..)', 'sr3' "
            f"(alias 'cubature'), 'fifth', 'gh<p>' (e.g. 'gh3'), or 'isserlis' for no rule"
        )
    cls = _RULES[name]
    valid = set(cls.__dataclass_fields__)
    bad = sorted(set(kwargs) - valid)
    if bad:
        raise ValueError(f"rule {text!r}: unknown option(s) {bad} for {cls.__name__}; valid: {sorted(valid)}")
    return cls(**kwargs)
