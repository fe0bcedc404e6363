"""Matplotlib figures of moment histories.

Every function takes ``ax=`` (or ``axes=``), draws, and returns the artists; none
calls ``show()``.  Monte Carlo results (anything with ``t``, ``mean``, ``cov`` and
``invariants[name].mean / .var``, optionally ``mean_se`` / ``var_se``) are drawn
beside the moment solution with their confidence bands.
"""

from __future__ import annotations

import numpy as np

__all__ = ["plot_invariant", "plot_states"]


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
