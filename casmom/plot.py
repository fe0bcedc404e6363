r"""Matplotlib figures of moment histories.

Every function takes `ax=` (or `axes=`), draws, and returns the artists; none
calls `show()`. Monte Carlo results (anything with `t`, `mean`, `cov` and
`invariants[name].mean / .var`, optionally `mean_se` / `var_se`) are drawn
beside the moment solution with their confidence bands.

**Bands.** A quantity of mean $m$ and variance $v$ gets the band $m \pm b\sqrt{v}$
($b$ = `band`), the central $2\Phi(b) - 1$ of a Gaussian of those moments. For a
quantity known to be non-negative (`nonnegative=True`;
[`nonnegative_invariants`][casmom.plot.nonnegative_invariants] proves it from the SDE) that
band can reach below zero, where the quantity never goes, so the band is instead the same
central probability of the log-normal with the same mean and variance:

$$
s^2 = \ln\Big(1 + \frac{v}{m^2}\Big), \qquad \mu = \ln m - \frac{s^2}{2}, \qquad
\big[e^{\mu - b s},\ e^{\mu + b s}\big]
$$

This band is positive, and wider above the mean than below, as a skewed non-negative quantity is. A
Gaussian band of a quantity not known to be non-negative that crosses zero below a
non-negative mean says so in its legend.

Labels read `E[K] [J]`, `Var K [(J)^2]`, `w1 [rad/s]`, `t [s]`: the units are the
SDE's (`sde.units`, carried in `Solution.meta["units"]`).
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import casadi as ca
import numpy as np

__all__ = ["plot_invariant", "plot_mixture_density", "plot_states", "nonnegative_invariants", "moment_band",
           "state_units", "time_label"]


def _axes(ax, n=1):
    import matplotlib.pyplot as plt

    if ax is not None:
        return ax
    fig, axs = plt.subplots(n, 1, figsize=(7, 2.6 * n), sharex=True, squeeze=False)
    return axs[:, 0] if n > 1 else axs[0, 0]


# -- units -------------------------------------------------------------------------------------
def _units(sol) -> Mapping[str, str]:
    meta = getattr(sol, "meta", None) or {}
    return dict(meta.get("units", {}) or {})


def state_units(sol) -> list[str]:
    """The unit of each state of a result, from `meta["units"]`.

    Parameters
    ----------
    sol : Solution or MonteCarloResult
        A result with `state_names`, `mean` and `meta`.

    Returns
    -------
    list of str
        Per state: `units[state name]` if given, else `units["state"]` split at commas into
        equal blocks over the states (`"DU, DU/TU"` over 6 states: 3 in DU, 3 in DU/TU),
        else `""`. A `"state"` entry whose parts do not divide the states evenly is not
        guessed at: those states get no unit.
    """
    units = _units(sol)
    names = list(sol.state_names) if sol.state_names else [f"x{i}" for i in range(sol.mean.shape[1])]
    parts = [p.strip() for p in str(units.get("state", "")).split(",") if p.strip()]
    n = len(names)
    block = n // len(parts) if parts and n % len(parts) == 0 else None
    return [units.get(nm) or (parts[i // block] if block else "") for i, nm in enumerate(names)]


def time_label(sol) -> str:
    """The time axis label: `"t [s]"` from `units["t"]`, else `"t"`."""
    unit = _units(sol).get("t", "")
    return f"t [{unit}]" if unit else "t"


def _with_unit(label: str, unit: str, power: int = 1) -> str:
    if not unit:
        return label
    return f"{label} [{unit}]" if power == 1 else f"{label} [({unit})^{power}]"


# -- which invariants are non-negative -----------------------------------------------------------
def nonnegative_invariants(sde, params: Mapping | None = None) -> frozenset[str]:
    r"""The invariants of an SDE that are provably $\ge 0$ for every state.

    Parameters
    ----------
    sde : SDE
        The model.
    params : mapping, optional
        Parameter values (default: the SDE's defaults).

    Returns
    -------
    frozenset of str
        The names of the invariants proved non-negative.

    Notes
    -----
    The proof walks the expression after substituting the parameter values: constants
    $\ge 0$, `sq`, `sqrt`, `exp`, `fabs` and sums of non-negative terms are non-negative, and
    so is a product (or quotient) whose factors that occur an odd number of times are all
    non-negative ($w^\top J w$ with $J \ge 0$; $a \cdot a$). It never claims what it cannot
    show: an invariant it cannot prove ($E = \frac12 |v|^2 - \mu/|r|$) is left out.
    """
    values = sde.resolve_params(params or None)
    syms = [ca.vec(p.symbol) for p in sde.params]
    vals = [ca.DM(np.asarray(values[p.name], float).reshape(-1, order="F")) for p in sde.params]
    out = set()
    for name, u in sde.invariants.items():
        e = ca.substitute(ca.SX(u), ca.vertcat(*syms), ca.vertcat(*vals)) if syms else ca.SX(u)
        if e.numel() == 1 and _nonneg(e[0], {}):
            out.add(name)
    return frozenset(out)


_ALWAYS_NONNEG = (ca.OP_SQ, ca.OP_SQRT, ca.OP_EXP, ca.OP_FABS)


def _nonneg(e, memo: dict) -> bool:
    key = e.element_hash()
    if key in memo:
        return memo[key]
    memo[key] = False  # a cycle cannot occur in an SX graph; this only guards re-entry
    if e.is_constant():
        res = float(e) >= 0
    elif e.is_symbolic():
        res = False
    elif any(e.is_op(op) for op in _ALWAYS_NONNEG):
        res = True
    elif e.is_op(ca.OP_ADD):
        res = _nonneg(e.dep(0), memo) and _nonneg(e.dep(1), memo)
    elif e.is_op(ca.OP_TWICE):
        res = _nonneg(e.dep(0), memo)
    elif e.is_op(ca.OP_MUL) or e.is_op(ca.OP_DIV):
        factors: dict[int, list] = {}
        for f in _factors(e):
            factors.setdefault(f.element_hash(), []).append(f)
        res = all(len(fs) % 2 == 0 or _nonneg(fs[0], memo) for fs in factors.values())
    elif e.is_op(ca.OP_CONSTPOW) and e.dep(1).is_constant():
        p = float(e.dep(1))
        res = (p.is_integer() and int(p) % 2 == 0) or _nonneg(e.dep(0), memo)
    else:
        res = False
    memo[key] = res
    return res


def _factors(e) -> list:
    """The factors of a chain of products and quotients (the sign of `1/b` is that of `b`)."""
    if e.is_op(ca.OP_MUL) or e.is_op(ca.OP_DIV):
        return _factors(e.dep(0)) + _factors(e.dep(1))
    return [e]


# -- bands -------------------------------------------------------------------------------------
def moment_band(mean, var, band: float, nonnegative: bool = False) -> tuple[np.ndarray, np.ndarray]:
    r"""Lower and upper edges of the central $2\Phi(b) - 1$ probability band ($b$ = `band`)
    of a quantity of moments $m$ = `mean`, $v$ = `var`.

    Parameters
    ----------
    mean, var : array_like
        The quantity's mean and variance.
    band : float
        $b$, in standard deviations.
    nonnegative : bool
        Use the moment-matched log-normal instead of the Gaussian.

    Returns
    -------
    lo, hi : numpy.ndarray
        Gaussian: $m \pm b\sqrt{v}$. Log-normal: $e^{\mu \pm b s}$ with
        $s^2 = \ln(1 + v/m^2)$, $\mu = \ln m - s^2/2$ (a zero mean gives the band $[0, 0]$).

    Examples
    --------
    >>> lo, hi = moment_band([1.0], [0.25], 2.0)
    >>> float(lo[0]), float(hi[0])
    (0.0, 2.0)
    """
    mean = np.asarray(mean, float)
    sd = np.sqrt(np.maximum(np.asarray(var, float), 0.0))
    if not nonnegative:
        return mean - band * sd, mean + band * sd
    with np.errstate(divide="ignore", invalid="ignore"):
        pos = mean > 0
        m = np.where(pos, mean, 1.0)
        s2 = np.log1p((sd / m) ** 2)
        mu = np.log(m) - 0.5 * s2
        lo = np.where(pos, np.exp(mu - band * np.sqrt(s2)), 0.0)
        hi = np.where(pos, np.exp(mu + band * np.sqrt(s2)), 0.0)
    return lo, hi


def _coverage(band: float) -> str:
    return f"{100 * math.erf(band / math.sqrt(2)):.3g}%"


def _band_label(what: str, band: float, nonnegative: bool, mean: np.ndarray, lo: np.ndarray) -> str:
    if nonnegative:
        return f"{what}: central {_coverage(band)} of the moment-matched log-normal (≥ 0)"
    note = "; it crosses 0 below the mean" if np.any((lo < 0) & (np.asarray(mean) >= 0)) else ""
    return f"{what} ± {band:g}σ{note}"


# -- figures -----------------------------------------------------------------------------------
def plot_invariant(sol, name: str, *, ax=None, mc=None, band: float = 3.0, which: str = "mean",
                   nonnegative: bool = False):
    r"""Plot the mean (with its band) or the variance of one invariant $U$.

    Parameters
    ----------
    sol : Solution
        The moment solution.
    name : str
        The invariant.
    ax : matplotlib.axes.Axes, optional
        Where to draw (a new figure if `None`).
    mc : MonteCarloResult, optional
        Also draw the Monte Carlo estimate, its $\pm b$ standard-error band and the sample
        band.
    band : float
        $b$: the band is $\mathbb{E}[U] \pm b\,\sigma$, $\sigma = \sqrt{\operatorname{Var} U}$
        (see the module docstring and [`moment_band`][casmom.plot.moment_band]).
    which : {"mean", "var"}
        $\mathbb{E}[U]$ with its band, or $\operatorname{Var} U$.
    nonnegative : bool
        The moment-matched log-normal's band of the same probability.

    Returns
    -------
    list
        The matplotlib artists.
    """
    if which not in ("mean", "var"):
        raise ValueError(f"plot_invariant: which must be 'mean' or 'var', got {which!r}")
    ax = _axes(ax)
    inv = sol.invariants[name]
    arts = []
    if which == "mean":
        arts += ax.plot(sol.t, inv.mean, "C0", label=f"E[{name}] (moment ODE)")
        lo, hi = moment_band(inv.mean, inv.var, band, nonnegative)
        arts.append(ax.fill_between(sol.t, lo, hi, color="C0", alpha=0.15,
                                    label=_band_label(f"{name} (moment ODE)", band, nonnegative, inv.mean, lo)))
    else:
        arts += ax.plot(sol.t, inv.var, "C0", label=f"Var {name} (moment ODE)")
    if mc is not None:
        m = mc.invariants[name]
        y = m.mean if which == "mean" else m.var
        se = getattr(m, "mean_se" if which == "mean" else "var_se", None)
        arts += ax.plot(mc.t, y, "C1--", label=f"Monte Carlo ({getattr(mc, 'samples', '?')} paths)")
        if se is not None:
            arts.append(ax.fill_between(mc.t, y - band * se, y + band * se, color="C1", alpha=0.3,
                                        label=f"MC ± {band:g} s.e."))
        if which == "mean":
            lo, hi = moment_band(m.mean, m.var, band, nonnegative)
            arts += ax.plot(mc.t, hi, "C1:", label=_band_label(f"{name} (MC sample)", band, nonnegative, m.mean, lo))
            arts += ax.plot(mc.t, lo, "C1:")
    unit = _units(sol).get(name, "")
    ax.set_ylabel(_with_unit(f"E[{name}]", unit) if which == "mean" else _with_unit(f"Var {name}", unit, 2))
    ax.legend(fontsize=8)
    return arts


def plot_states(sol, *, axes=None, mc=None, band: float = 3.0):
    r"""One panel per state: mean $\pm b\sigma$ from the moment ODE, and the Monte Carlo mean
    and $\pm b\sigma$ sample lines; y labels carry the state's unit
    ([`state_units`][casmom.plot.state_units]).

    Parameters
    ----------
    sol : Solution
        The moment solution.
    axes : sequence of matplotlib.axes.Axes, optional
        One per state (a new figure if `None`).
    mc : MonteCarloResult, optional
        The Monte Carlo lines.
    band : float
        $b$, in standard deviations.

    Returns
    -------
    list
        The matplotlib artists.
    """
    n = sol.mean.shape[1]
    axes = _axes(axes, n)
    axes = np.atleast_1d(axes)
    arts = []
    std = sol.std
    units = state_units(sol)
    for i, ax in enumerate(axes):
        nm = sol.state_names[i] if sol.state_names else f"x{i}"
        arts += ax.plot(sol.t, sol.mean[:, i], "C0", label=f"E[{nm}] (moment ODE)")
        arts.append(ax.fill_between(sol.t, sol.mean[:, i] - band * std[:, i], sol.mean[:, i] + band * std[:, i],
                                    color="C0", alpha=0.15, label=f"± {band:g}σ (moment ODE)"))
        if mc is not None:
            s = np.sqrt(np.maximum(mc.cov[:, i, i], 0))
            arts += ax.plot(mc.t, mc.mean[:, i], "C1--", label="Monte Carlo mean")
            arts += ax.plot(mc.t, mc.mean[:, i] + band * s, "C1:", label=f"MC ± {band:g}σ (sample)")
            arts += ax.plot(mc.t, mc.mean[:, i] - band * s, "C1:")
        ax.set_ylabel(_with_unit(nm, units[i]))
        if i == 0:
            ax.legend(fontsize=8, ncol=2)
    axes[-1].set_xlabel(time_label(sol))
    return arts


def plot_mixture_density(sol, i: int, j: int, t: float, *, ax=None, mc=None, grid: int = 120, levels: int = 8,
                         max_points: int = 4000):
    """The marginal density of states ``(i, j)`` of a mixture solution at the output time nearest
    ``t`` among those the components are kept at: ``p(x_i, x_j) = sum_k w_k N((x_i, x_j); (mu_k)_{ij}, (P_k)_{ij,ij})`` (the marginal of a
    Gaussian mixture is the mixture of the marginals), as filled contours, with the component
    means as dots and, with ``mc`` (a Monte Carlo result with ``keep_paths=True``), up to
    ``max_points`` sampled states as a scatter beneath; ``levels`` contours equally spaced
    between 0 and the density's maximum (both excluded).  Returns the list of artists."""
    comps = sol.components
    if comps is None:
        raise ValueError("plot_mixture_density needs a mixture solution (closure='mixture'); sol.components is None")
    n = sol.mean.shape[1]
    for name, v in (("i", i), ("j", j)):
        if not (isinstance(v, (int, np.integer)) and 0 <= v < n):
            raise ValueError(f"plot_mixture_density: {name} must be a state index in [0, {n}), got {v!r}")
    ax = _axes(ax)
    kept = np.flatnonzero(comps.alive.any(axis=0))  # a long history keeps every 2^j-th output time
    k = int(kept[np.argmin(np.abs(sol.t[kept] - t))])
    alive = comps.alive[:, k]
    w = comps.weight[alive]
    mu = comps.mean[alive, k][:, [i, j]]
    P = comps.cov[alive, k][:, [i, j]][:, :, [i, j]]
    sdk = np.sqrt(np.maximum(np.diagonal(P, axis1=1, axis2=2), 0.0))
    lo = (mu - 3.0 * sdk).min(axis=0)
    hi = (mu + 3.0 * sdk).max(axis=0)
    xs, ys = np.linspace(lo[0], hi[0], grid), np.linspace(lo[1], hi[1], grid)
    X, Y = np.meshgrid(xs, ys)
    pts = np.stack([X.ravel(), Y.ravel()], axis=1)
    dens = np.zeros(pts.shape[0])
    scale = np.maximum(hi - lo, 1e-300)
    for wk, mk, Pk in zip(w, mu, P, strict=True):
        # Cholesky of the marginal covariance in the plot's scaled coordinates: the quadratic
        # form is a sum of squares (never negative by rounding), the determinant its diagonal
        Lk = np.linalg.cholesky(Pk / np.outer(scale, scale) + 1e-12 * np.eye(2))
        z = np.linalg.solve(Lk, ((pts - mk) / scale).T)
        dens += wk * np.exp(-0.5 * np.sum(z**2, axis=0)) / (2 * np.pi * np.prod(np.diag(Lk)) * np.prod(scale))
    arts = []
    names = sol.state_names or tuple(f"x{q}" for q in range(n))
    if mc is not None:
        paths = mc.paths
        if paths is None:
            raise ValueError("plot_mixture_density: mc must be a Monte Carlo result run with keep_paths=True")
        km = int(np.argmin(np.abs(mc.t - sol.t[k])))
        s = paths[km][:max_points]
        arts.append(ax.scatter(s[:, i], s[:, j], s=2, c="0.45", alpha=0.35, label=f"Monte Carlo ({len(s)} paths)"))
    # levels strictly above 0: a level at 0 would trace where the density underflows
    top = float(dens.max())
    arts.append(ax.contour(X, Y, dens.reshape(X.shape), levels=top * np.linspace(0, 1, levels + 1)[1:-1]
                           if top > 0 else levels, cmap="viridis"))
    arts.append(ax.scatter(mu[:, 0], mu[:, 1], s=6, c="C3", label=f"{len(w)} component means"))
    ax.set_xlabel(names[i])
    ax.set_ylabel(names[j])
    ax.set_title(f"mixture density at t = {sol.t[k]:g}", fontsize=9)
    ax.legend(fontsize=7, loc="best")
    return arts
