r"""Chance constraints from moments: bounds on $P(U \ge u)$ that hold for every distribution
with the given mean and variance, as expressions of a moment function's outputs.

Cantelli's (one-sided Chebyshev) inequality: for any random variable $U$ with mean $\mu$ and
variance $\sigma^2$ and any $\lambda > 0$,

$$
P(U - \mu \ge \lambda) \le \frac{\sigma^2}{\sigma^2 + \lambda^2},
$$

sharp (a two-point law attains it). So $P(U \ge u) \le \sigma^2 / (\sigma^2 + (u-\mu)^2)$ for a
threshold $u > \mu$ ([`cantelli_upper`][casmom.design.chance.cantelli_upper]), and a designer's
requirement $P(U \ge u) \le \alpha$ is guaranteed by the smooth constraint

$$
g = \mu + \kappa_\alpha\,\sigma - u \le 0, \qquad \kappa_\alpha = \sqrt{(1-\alpha)/\alpha}
$$

([`cantelli_margin`][casmom.design.chance.cantelli_margin]): $g \le 0$ if and only if the bound is
at most $\alpha$. The bound increases with $\mu$ (below $u$) and with $\sigma^2$, so upper bounds
on both give a valid bound too: the rate bounds of `casmom.bounds` (the paper's eigenvalue bounds
on the two-body $\mathbb{E}[h]$, $\mathbb{E}[h^2]$: [`rate_bound`][casmom.design.chance.rate_bound])
and the rigid body's closure-free bounds on $\operatorname{Var} K$
([`energy_variance_bounds`][casmom.design.chance.energy_variance_bounds]).

Every function takes numbers (numpy) or CasADi expressions (SX, MX, DM) and returns the same
kind, elementwise over rows of output times.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

__all__ = ["cantelli_upper", "cantelli_lower", "cantelli_margin", "rate_bound", "energy_variance_bounds"]


def _symbolic(*xs) -> bool:
    return any(isinstance(x, (ca.SX, ca.MX, ca.DM)) for x in xs)


def _tail(var, gap):
    """``var / (var + gap^2)`` where ``gap > 0``, else 1 (the trivial bound)."""
    if _symbolic(var, gap):
        return ca.if_else(gap > 0, var / (var + gap**2), 1)
    var, gap = np.asarray(var, float), np.asarray(gap, float)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(gap > 0, var / (var + gap**2), 1.0)


def cantelli_upper(mean, var, threshold):
    r"""Cantelli's bound on the upper tail, $P(U \ge u) \le \sigma^2 / (\sigma^2 + (u - \mu)^2)$
    for $u > \mu$, and 1 for $u \le \mu$ (module docstring).

    Parameters
    ----------
    mean, var : array_like or casadi expression
        $\mathbb{E}[U]$ and $\operatorname{Var} U$ (e.g. a moment function's `K_mean`, `K_var`),
        or upper bounds on them.
    threshold : float or casadi expression
        $u$.

    Examples
    --------
    >>> float(cantelli_upper(1.0, 0.25, 2.0))  # 0.25 / (0.25 + 1)
    0.2
    """
    return _tail(var, threshold - mean)


def cantelli_lower(mean, var, threshold):
    r"""Cantelli's bound on the lower tail, $P(U \le u) \le \sigma^2 / (\sigma^2 + (\mu - u)^2)$
    for $u < \mu$, and 1 for $u \ge \mu$."""
    return _tail(var, mean - threshold)


def cantelli_margin(mean, var, threshold, alpha: float):
    r"""The smooth form of $P(U \ge u) \le \alpha$ for an optimizer's constraint:
    $g = \mu + \sqrt{\sigma^2 (1-\alpha)/\alpha} - u$, with $g \le 0$ exactly when
    [`cantelli_upper`][casmom.design.chance.cantelli_upper] is at most $\alpha$.

    Proof: $g \le 0$ gives $u - \mu \ge \kappa_\alpha \sigma \ge 0$, so (for $\sigma > 0$) the bound is
    $\sigma^2/(\sigma^2 + (u-\mu)^2) \le 1/(1 + \kappa_\alpha^2) = \alpha$; conversely a bound
    $\le \alpha < 1$ needs $u > \mu$ and $(u - \mu)^2 \ge \kappa_\alpha^2 \sigma^2$.

    Parameters
    ----------
    mean, var : array_like or casadi expression
        $\mathbb{E}[U]$ and $\operatorname{Var} U$, or upper bounds on them.
    threshold : float or casadi expression
        $u$.
    alpha : float
        The allowed probability, in $(0, 1)$.
    """
    if isinstance(alpha, bool) or not isinstance(alpha, (int, float, np.floating)) or not 0 < alpha < 1:
        raise ValueError(f"cantelli_margin(alpha=...) must be a probability in (0, 1), e.g. 0.05, got {alpha!r}")
    kappa2 = (1.0 - float(alpha)) / float(alpha)
    if _symbolic(mean, var, threshold):
        return mean + ca.sqrt(kappa2 * var) - threshold
    return np.asarray(mean, float) + np.sqrt(kappa2 * np.asarray(var, float)) - threshold


def rate_bound(start, integral, coefficient):
    r"""A bound of `casmom.bounds.RateBound` as an expression:
    $\mathbb{E}[U^k](t) \lessgtr \mathbb{E}[U^k](t_0) + c \int_{t_0}^t \mathbb{E}[\varphi]\,ds$.

    `start` is the moment at $t_0$ (a moment function's `U_mean[0]` or `U_second_moment[0]`),
    `integral` the quadrature output of $\varphi$ (e.g. the two-body `h_bound_r2`, a row over
    the output times) and `coefficient` $c_{\mathrm{lo}}$ or $c_{\mathrm{hi}}$ (for the paper's
    two-body bounds `casmom.bounds.h_rate_coefficients(Q)`, from the eigenvalues of $Q$).
    """
    return start + coefficient * integral


def energy_variance_bounds(K_mean, K_var, t, J, Q):
    r"""Bounds on the rigid body's $\operatorname{Var} K(t)$ that hold for every distribution
    of $\omega$ (no closure), from its initial moments.

    With $f = -J^{-1}(\omega \times J\omega)$, $g = J^{-1}$, $K = \frac12 \omega^\top J \omega$:
    $LK = \frac12 \operatorname{tr}(J^{-1}Q) =: c$ and $L(K^2) = 2cK + \omega^\top Q \omega$, so
    $\frac{d}{dt}\operatorname{Var} K = \mathbb{E}[\omega^\top Q \omega]$ exactly. With $y = J^{1/2}\omega$,
    $\omega^\top Q\omega = y^\top (J^{-1/2} Q J^{-1/2}) y$ and $y^\top y = 2K$, so
    $2\lambda_{\min} K \le \omega^\top Q\omega \le 2\lambda_{\max} K$ pointwise ($\lambda$: the
    eigenvalues of $J^{-1}Q$, here $Q_i/J_i$), and with the exact $\mathbb{E}[K](s) =
    \mathbb{E}[K](t_0) + c\,(s - t_0)$:

    $$
    \operatorname{Var} K(t_0) + 2\lambda_{\min} I(t) \le \operatorname{Var} K(t) \le
    \operatorname{Var} K(t_0) + 2\lambda_{\max} I(t), \quad
    I(t) = \mathbb{E}[K](t_0)\,(t - t_0) + \tfrac{c}{2}(t - t_0)^2 .
    $$

    Both sides coincide when all $Q_i/J_i$ are equal (then they are $\operatorname{Var} K$ itself).

    Parameters
    ----------
    K_mean, K_var : row over the output times (numbers or a casadi expression)
        A moment function's `K_mean`, `K_var` (only their first entries, the exact initial
        values, are used).
    t : array_like
        The output times.
    J, Q : array_like (3,) or casadi expression (3, 1)
        Principal inertias and torque-noise intensities (numbers or design variables).

    Returns
    -------
    lower, upper
        Rows over the output times, of the kind of the inputs.
    """
    t = np.asarray(t, dtype=float).ravel()
    dt = t - t[0]
    if _symbolic(K_mean, K_var, J, Q):
        J, Q = ca.vec(ca.DM(J) if not _symbolic(J) else J), ca.vec(ca.DM(Q) if not _symbolic(Q) else Q)
        lam = Q / J
        c = 0.5 * ca.sum1(lam)
        integral = K_mean[0] * ca.DM(dt).T + c / 2 * ca.DM(dt**2).T
        return K_var[0] + 2 * ca.mmin(lam) * integral, K_var[0] + 2 * ca.mmax(lam) * integral
    lam = np.asarray(Q, float).ravel() / np.asarray(J, float).ravel()
    c = 0.5 * lam.sum()
    K_mean, K_var = np.asarray(K_mean, float).ravel(), np.asarray(K_var, float).ravel()
    integral = K_mean[0] * dt + c / 2 * dt**2
    return K_var[0] + 2 * lam.min() * integral, K_var[0] + 2 * lam.max() * integral
