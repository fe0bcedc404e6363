"""Matplotlib figures of moment histories.

Every function takes ``ax=`` (or ``axes=``), draws, and returns the artists; none
calls ``show()``.  Monte Carlo results (anything with ``t``, ``mean``, ``cov`` and
``invariants[name].mean / .var``, optionally ``mean_se`` / ``var_se``) are drawn
beside the moment solution with their confidence bands.
"""

from __future__ import annotations

import numpy as np

__all__ = ["plot_invariant", "plot_mixture_density", "plot_states"]


def _axes(ax, n=1):
    import matplotlib.pyplot as plt

    if ax is not None:
        return ax
    fig, axs = plt.subplots(n, 1, figsize=(7, 2.6 * n), sharex=True, squeeze=False)
    return axs[:, 0] if n > 1 else axs[0, 0]


def plot_invariant(sol, name: str, *, ax=None, mc=None, band: float = 3.0, which: str = "mean"):
    """``which='mean'``: E[U] with a +-``band`` sigma band (sigma = sqrt(Var U));
    ``which='var'``: Var U.  With ``mc``: the Monte Carlo estimate and its
    +-``band`` standard-error band.  Returns the list of artists."""
    ax = _axes(ax)
    inv = sol.invariants[name]
    arts = []
    if which == "mean":
        arts += ax.plot(sol.t, inv.mean, "C0", label=f"E[{name}] (moment ODE)")
        arts.append(
            ax.fill_between(sol.t, inv.mean - band * inv.std, inv.mean + band * inv.std, color="C0", alpha=0.15,
                            label=f"E[{name}] ± {band:g}σ (moment ODE)")
        )
    elif which == "var":
        arts += ax.plot(sol.t, inv.var, "C0", label=f"Var {name} (moment ODE)")
    else:
        raise ValueError(f"plot_invariant: which must be 'mean' or 'var', got {which!r}")
    if mc is not None:
        m = mc.invariants[name]
        y = m.mean if which == "mean" else m.var
        se = getattr(m, "mean_se" if which == "mean" else "var_se", None)
        arts += ax.plot(mc.t, y, "C1--", label=f"Monte Carlo ({getattr(mc, 'samples', '?')} paths)")
        if se is not None:
            arts.append(ax.fill_between(mc.t, y - band * se, y + band * se, color="C1", alpha=0.3,
                                        label=f"MC ± {band:g} s.e."))
        if which == "mean":
            s = np.sqrt(np.maximum(m.var, 0))
            arts += ax.plot(mc.t, m.mean + band * s, "C1:", label=f"MC ± {band:g}σ (sample)")
            arts += ax.plot(mc.t, m.mean - band * s, "C1:")
    unit = sol.meta.get("units", {}).get(name, "") if hasattr(sol, "meta") else ""
    ax.set_ylabel(f"{'E' if which == 'mean' else 'Var'} {name}" + (f" [{unit}]" if unit else ""))
    ax.legend(fontsize=8)
    return arts


def plot_states(sol, *, axes=None, mc=None, band: float = 3.0):
    """One panel per state: mean +- ``band`` sigma from the moment ODE, and the Monte Carlo
    mean and +- ``band`` sample-sigma lines.  Returns the list of artists."""
    n = sol.mean.shape[1]
    axes = _axes(axes, n)
    axes = np.atleast_1d(axes)
    arts = []
    std = sol.std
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
        ax.set_ylabel(nm)
        if i == 0:
            ax.legend(fontsize=8, ncol=2)
    axes[-1].set_xlabel("t")
    return arts


def plot_mixture_density(sol, i: int, j: int, t: float, *, ax=None, mc=None, grid: int = 120, levels: int = 8,
                         max_points: int = 4000):
    """The marginal density of states ``(i, j)`` of a mixture solution at the output time nearest
    ``t``: ``p(x_i, x_j) = sum_k w_k N((x_i, x_j); (mu_k)_{ij}, (P_k)_{ij,ij})`` (the marginal of a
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
    k = int(np.argmin(np.abs(sol.t - t)))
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
