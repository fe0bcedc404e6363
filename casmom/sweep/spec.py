"""Parsing what a sweep is asked: the swept names (``'J[1]'``, ``'mean0[0]'``,
``'cov0[0,1]'``, a whole ``'Q'``) into grid axes, and the outputs (``'K.var'``,
``'mean@t'``, ``'cov@50'``) into selections of the moment system's output map.

Every mistake is a ``ValueError`` naming what was passed and what is valid, raised
before any work.
"""

from __future__ import annotations

import re
from collections.abc import Mapping

import numpy as np

from ..moments.system import MomentSystem
from ..sde import SDE
from .kernel import Axis, OutputSel

__all__ = ["build_axes", "parse_output", "select_outputs", "target", "variable_info"]

_NAME = re.compile(r"^\s*(?P<base>[A-Za-z_]\w*)\s*(?:\[(?P<idx>[^\]]*)\])?\s*$")


# -- swept names -------------------------------------------------------------------------------
def _indices(text: str | None, shape: tuple[int, ...], what: str) -> tuple[int, ...] | None:
    if text is None:
        return None
    try:
        idx = tuple(int(v) for v in text.split(","))
    except ValueError:
        raise ValueError(f"{what}: index {text!r} must be integers as in Python, e.g. [0] or [0,1]") from None
    if len(idx) != len(shape):
        raise ValueError(
            f"{what}: has shape {shape}, so it takes {len(shape)} index(es), got [{text}]"
            + (" (a scalar: write it without brackets)" if not shape else "")
        )
    out = []
    for i, n in zip(idx, shape, strict=True):
        if not -n <= i < n:
            raise ValueError(f"{what}: index {i} out of range for shape {shape} (valid 0..{n - 1}, or negative)")
        out.append(i % n)
    return tuple(out)


def target(name: str, sde: SDE) -> dict:
    """Where ``name`` writes: target (``'p'``, ``'mean0'``, ``'cov0'``), per element the
    offsets it sets, the shape of one value, its unit and, for a parameter, its Param."""
    m = _NAME.match(name) if isinstance(name, str) else None
    valid = (
        f"declared parameters {list(sde.param_names)} (or components such as 'J[1]'), "
        f"'mean0[i]', 'cov0[i,j]', 'mean0', 'cov0'"
    )
    if m is None:
        raise ValueError(f"swept name {name!r} is not a name like 'J[1]' or 'mean0[0]'; valid: {valid}")
    base, idx_text = m.group("base"), m.group("idx")
    n = sde.n
    state_unit = sde.units.get("state", "")
    if base == "mean0":
        idx = _indices(idx_text, (n,), name)
        offsets = ((idx[0],),) if idx else tuple((i,) for i in range(n))
        return {"target": "mean0", "offsets": offsets, "shape": () if idx else (n,), "unit": state_unit, "param": None}
    if base == "cov0":
        idx = _indices(idx_text, (n, n), name)
        if idx:
            i, j = idx
            offs = (i + n * j,) if i == j else (i + n * j, j + n * i)
            return {
                "target": "cov0",
                "offsets": (offs,),
                "shape": (),
                "param": None,
                "unit": f"({state_unit})^2" if state_unit else "",
            }
        return {
            "target": "cov0",
            "offsets": tuple((k,) for k in range(n * n)),
            "shape": (n, n),
            "param": None,
            "unit": f"({state_unit})^2" if state_unit else "",
        }
    if base not in sde.param_names:
        raise ValueError(f"unknown swept name {name!r}; {sde.name!r} has {valid}")
    start = 0
    for prm in sde.params:
        if prm.name == base:
            break
        start += prm.size
    prm = sde.param(base)
    idx = _indices(idx_text, prm.shape, name)
    if idx is None:
        return {
            "target": "p",
            "offsets": tuple((start + k,) for k in range(prm.size)),
            "shape": prm.shape,
            "unit": prm.unit,
            "param": prm,
        }
    rows = prm.symbol.shape[0]
    off = idx[0] if len(idx) == 1 else idx[0] + rows * idx[1]  # column-major, as ca.vec
    return {"target": "p", "offsets": ((start + off,),), "shape": (), "unit": prm.unit, "param": prm}


def _axis_values(name: str, values, shape: tuple[int, ...], what: str) -> np.ndarray:
    try:
        arr = np.asarray(values, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"{what} {name!r}: values must be numbers, got {values!r}") from None
    if arr.ndim == 0:
        arr = arr[None]
    if arr.shape[1:] != shape:
        if shape and arr.ndim == 1 and arr.size == int(np.prod(shape)):
            arr = arr[None]  # one vector value
        else:
            raise ValueError(
                f"{what} {name!r}: each value must have shape {shape}, got values of shape {arr.shape} "
                f"(pass a list of {'numbers' if not shape else f'{shape} arrays'})"
            )
    if arr.shape[0] == 0:
        raise ValueError(
            f"{what} {name!r} is empty: give at least one value (e.g. np.linspace(a, b, num) with num >= 1)"
        )
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{what} {name!r} has NaN or inf values: {arr.ravel()[:8]}")
    return arr


def build_axes(sde: SDE, grid: Mapping | None, zipped: Mapping | None):
    grid = dict(grid or {})
    zipped = dict(zipped or {})
    for label, mp in (("grid", grid), ("zip", zipped)):
        for key in mp:
            if not isinstance(key, str):
                raise TypeError(f"{label} keys must be names (str) like 'J[1]', got {key!r}")
    both = sorted(set(grid) & set(zipped))
    if both:
        raise ValueError(f"{both} appear in both grid= and zip=; sweep each quantity once")
    axes, dims, shape, coords, coord_dims, info = [], [], [], {}, {}, {}
    for name, values in grid.items():
        tgt = target(name, sde)
        arr = _axis_values(name, values, tgt["shape"], "grid axis")
        dims.append(name)
        shape.append(arr.shape[0])
        axes.append(Axis(name, len(dims) - 1, tgt["target"], tgt["offsets"], arr.reshape(arr.shape[0], -1, order="F")))
        coords[name], coord_dims[name], info[name] = arr, name, tgt
    if zipped:
        lengths = {}
        for name, values in zipped.items():
            tgt = target(name, sde)
            arr = _axis_values(name, values, tgt["shape"], "zipped list")
            lengths[name] = arr.shape[0]
            axes.append(Axis(name, len(dims), tgt["target"], tgt["offsets"], arr.reshape(arr.shape[0], -1, order="F")))
            coords[name], coord_dims[name], info[name] = arr, "zip", tgt
        if len(set(lengths.values())) > 1:
            raise ValueError(
                f"zipped lists must have the same length, got {lengths}; make them equal, or put "
                f"independent quantities in grid= (a product)"
            )
        if "zip" in grid:
            raise ValueError("'zip' is the name of the zipped dimension; it cannot also be a grid axis")
        dims.append("zip")
        shape.append(next(iter(lengths.values())))
    if not axes:
        raise ValueError("nothing to sweep: pass grid={'J[1]': values, ...} and/or zip={...}")
    seen: dict[tuple[str, int], str] = {}
    for ax in axes:
        for offs in ax.offsets:
            for off in offs:
                other = seen.setdefault((ax.target, off), ax.name)
                if other != ax.name:
                    raise ValueError(f"{other!r} and {ax.name!r} set the same value; sweep it once")
    return axes, tuple(dims), tuple(shape), coords, coord_dims, info


# -- outputs ---------------------------------------------------------------------------------
def parse_output(spec: str, system: MomentSystem, t: np.ndarray) -> tuple[str, str, tuple[int, ...], bool]:
    """``'NAME[@WHEN]'`` -> (variable, output of ``system.outputs``, time indices, series).

    NAME: ``mean``, ``cov`` or ``<invariant>.mean`` / ``.var`` / ``.second_moment``
    (also written ``K_mean``); WHEN: ``T`` (the final time; the default), ``t`` (every
    time of the grid, a series) or a number that is one of the grid's times.
    """
    if not isinstance(spec, str):
        raise TypeError(f"an output must be a string such as 'K.var' or 'mean@t', got {spec!r}")
    names = list(system.outputs.name_out())
    shown = [nm.replace("_", ".", 1) if nm not in ("mean", "cov") else nm for nm in names]
    name, _, when = spec.strip().partition("@")
    name = name.strip()
    source = name.replace(".", "_", 1)
    if source not in names:
        raise ValueError(
            f"unknown output {spec!r}; {system.sde.name!r} has {shown}, each optionally followed by "
            f"'@T' (final time, default), '@t' (the whole series) or '@<time>'"
        )
    when = when.strip() or "T"
    if when == "T":
        return source, source, (len(t) - 1,), False
    if when == "t":
        return source, source, tuple(range(len(t))), True
    try:
        tv = float(when)
    except ValueError:
        raise ValueError(f"output {spec!r}: after '@' put T (final time), t (series) or a time, got {when!r}") from None
    hit = np.flatnonzero(np.isclose(t, tv, rtol=1e-12, atol=1e-12 * max(1.0, float(np.abs(t).max()))))
    if hit.size == 0:
        raise ValueError(
            f"output {spec!r}: time {tv:g} is not on the time grid ({len(t)} times, {t[0]:g} .. {t[-1]:g}); "
            f"pass t= including it"
        )
    return source, source, (int(hit[0]),), False


def select_outputs(system: MomentSystem, outputs, t) -> tuple[OutputSel, ...]:
    if outputs is None:
        outputs = ["mean", "cov"] + [f"{u}.{w}" for u in system.invariant_names for w in ("mean", "var")]
    if isinstance(outputs, str):
        outputs = [outputs]
    outputs = list(outputs)
    if not outputs:
        raise ValueError("outputs= is empty: name at least one, e.g. ['K.var'] or ['mean@t']")
    sels, seen = [], {}
    names = list(system.outputs.name_out())
    for spec in outputs:
        var, source, times, series = parse_output(spec, system, t)
        if var in seen:
            raise ValueError(
                f"outputs {seen[var]!r} and {spec!r} are the same variable {var!r}; ask one "
                f"(use '@t' for the whole series)"
            )
        seen[var] = spec
        i = names.index(source)
        r, c = system.outputs.size_out(i)
        shape = () if (r, c) == (1, 1) else (r,) if c == 1 else (r, c)
        if source in ("mean", "cov"):  # keep the state dimensions, also for a one-state model
            shape = (system.n,) if source == "mean" else (system.n, system.n)
        sels.append(OutputSel(var, source, i, times, series, shape))
    return tuple(sels)


def variable_info(system: MomentSystem, sel: OutputSel, t) -> dict:
    units = system.sde.units
    su = units.get("state", "")
    if sel.source == "mean":
        unit, desc = su, "mean of the state, E[x]"
    elif sel.source == "cov":
        unit, desc = (f"({su})^2" if su else ""), "covariance of the state, Cov x"
    else:
        inv, _, what = sel.source.partition("_")
        u = units.get(inv, "")
        unit = {"mean": u, "var": f"({u})^2" if u else "", "second_moment": f"({u})^2" if u else ""}.get(what, "")
        desc = {"mean": f"E[{inv}]", "var": f"Var {inv}", "second_moment": f"E[{inv}^2]"}.get(what, sel.source)
    return {
        "units": unit,
        "description": desc,
        "t": None if sel.series else float(t[sel.times[0]]),
        "source": sel.source,
    }
