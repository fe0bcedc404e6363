"""The result of a sweep: labelled arrays over the swept dimensions, with conversions
(``xarray.Dataset``, NetCDF, npz) and the two plots of a parameter study.

Shapes put the swept dimensions first, in the order of ``dims``, then (for a time
series) ``t``, then the output's own shape: ``values['mean'] (*shape, n)``,
``values['cov'] (*shape, n, n)``, ``values['K_mean'] (*shape)`` at one time or
``(*shape, nt)`` over the grid.  Sensitivities add a ``wrt`` dimension after the swept
ones: ``sensitivities['K_var'] (*shape, k)`` is ``d Var K / d wrt[j]``.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..files import atomic_path, check_writable
from ..solution import jsonable

__all__ = ["SweepResult", "plot_heatmap", "plot_line"]


@dataclass(frozen=True)
class SweepResult:
    """Outputs of every point of a sweep, with each point's status and message.

    Attributes
    ----------
    dims : names of the swept dimensions, as given (``'J[1]'``, ``'Q[0]'``, ``'zip'``)
    coords : per name (dimension or zipped quantity), its values along its dimension
    values : output variable -> array (see the module docstring)
    status : ``(*shape)`` strings: ``'success'``, ``'integrator_failed'``,
        ``'covariance_not_psd'`` (values kept, as [`propagate`][casmom.propagate]),
        ``'invalid_input'`` (never integrated; the message says which check failed)
    message : ``(*shape)`` strings, ``''`` for a clean point
    t : the time grid of the integration; ``variables[var]['t']`` is the output time
        of a variable at one time (``None`` for a series over ``t``)
    sensitivities : output variable -> derivative array; ``wrt`` their quantities
    variables : per variable: ``units``, ``description``, ``t``
    meta : model, closure, solver, backend, chunking, timings
    error : output variable -> ``|refined - closure|`` per point, with
        ``sweep(error_estimate=True)`` (else empty)
    """

    dims: tuple[str, ...]
    coords: Mapping[str, np.ndarray]
    coord_dims: Mapping[str, str]
    values: Mapping[str, np.ndarray]
    status: np.ndarray
    message: np.ndarray
    t: np.ndarray
    variables: Mapping[str, dict]
    sensitivities: Mapping[str, np.ndarray] = field(default_factory=dict)
    wrt: tuple[str, ...] = ()
    meta: Mapping[str, object] = field(default_factory=dict)
    error: Mapping[str, np.ndarray] = field(default_factory=dict)

    @property
    def shape(self) -> tuple[int, ...]:
        return tuple(self.status.shape)

    @property
    def success(self) -> np.ndarray:
        """Boolean ``(*shape)``: points whose status is ``'success'``."""
        return self.status == "success"

    def failures(self) -> list[tuple[tuple[int, ...], str, str]]:
        """``(index, status, message)`` of every point that is not a success."""
        idx = np.argwhere(~self.success)
        return [(tuple(int(i) for i in ix), str(self.status[tuple(ix)]), str(self.message[tuple(ix)])) for ix in idx]

    def point(self, index: tuple[int, ...]) -> dict[str, float | list]:
        """The swept values at grid ``index``, by name (what to pass back to a single
        [`propagate`][casmom.propagate] call to reproduce that point)."""
        index = tuple(index)
        out = {}
        for name, dim in self.coord_dims.items():
            out[name] = np.asarray(self.coords[name])[index[self.dims.index(dim)]].tolist()
        return out

    def __getitem__(self, var: str) -> np.ndarray:
        try:
            return self.values[var]
        except KeyError:
            raise KeyError(f"no output {var!r} in this sweep; it has {sorted(self.values)}") from None

    # -- conversions -----------------------------------------------------------------
    def to_xarray(self):
        """An ``xarray.Dataset``: dimensions ``dims`` (+ ``t``, ``state``, ``state2``,
        ``wrt``), variables as in `values` with ``units``/``description``/``t``
        attributes, ``<var>_sensitivity`` for derivatives, ``status`` and ``message``."""
        try:
            import xarray as xr
        except ImportError as exc:
            raise ImportError(
                "SweepResult.to_xarray needs xarray, which is not installed; install the extra with "
                "`pip install casmom[xarray]` (or `pip install xarray`), or use to_npz()"
            ) from exc
        states = list(self.meta.get("state_names", []))
        coords = {}
        axis_units = dict(self.meta.get("axis_units", {}))
        for name, dim in self.coord_dims.items():
            vals = np.asarray(self.coords[name])
            attrs = {"units": axis_units.get(name, "")}
            if vals.ndim == 1:
                coords[name] = (dim, vals, attrs)
            else:  # a whole vector swept at once: label by index, keep the vectors
                coords[name] = ((dim,) + tuple(f"{name}_{i}" for i in range(1, vals.ndim)), vals, attrs)
        for dim in self.dims:
            if dim not in coords:
                coords[dim] = (dim, np.arange(self.shape[self.dims.index(dim)]))
        data = {}
        series = any(info.get("t") is None for info in self.variables.values())
        if series:
            coords["t"] = ("t", np.asarray(self.t), {"units": dict(self.meta.get("units", {})).get("t", "")})
        ndim_own = [a.ndim - len(self.dims) - (self.variables[v].get("t") is None) for v, a in self.values.items()]
        if states and max(ndim_own, default=0) >= 1:
            coords["state"] = ("state", states)
        if states and max(ndim_own, default=0) >= 2:
            coords["state2"] = ("state2", states)
        for var, arr in self.values.items():
            data[var] = (self._var_dims(var, arr.ndim - len(self.dims)), arr, self._attrs(var))
        for var, arr in self.sensitivities.items():
            dims = self.dims + ("wrt",) + self._var_dims(var, arr.ndim - len(self.dims) - 1)[len(self.dims) :]
            attrs = self._attrs(var)
            attrs = {
                **attrs,
                "description": f"d({var})/d(wrt): sensitivity from CVODES ({self.meta.get('sensitivity_mode')})",
                "units": f"({attrs.get('units') or '1'}) / (unit of wrt)",
                "wrt_units": json.dumps(list(self.meta.get("wrt_units", []))),
            }
            data[f"{var}_sensitivity"] = (dims, arr, attrs)
        if self.wrt:
            coords["wrt"] = ("wrt", list(self.wrt))
        data["status"] = (
            self.dims,
            self.status.astype(str),
            {"description": "success, integrator_failed, covariance_not_psd or invalid_input"},
        )
        data["message"] = (self.dims, self.message.astype(str), {"description": "why a point is not a success"})
        attrs = {
            k: json.dumps(jsonable(v)) if not isinstance(v, (str, int, float)) else v for k, v in self.meta.items()
        }
        return xr.Dataset(data, coords=coords, attrs=attrs)

    def _var_dims(self, var: str, extra: int) -> tuple[str, ...]:
        info = self.variables[var]
        tail: tuple[str, ...] = ("t",) if info.get("t") is None else ()
        own = {0: (), 1: ("state",), 2: ("state", "state2")}[extra - len(tail)]
        return self.dims + tail + own

    def _attrs(self, var: str) -> dict:
        info = self.variables[var]
        attrs = {"units": info.get("units", ""), "description": info.get("description", "")}
        if info.get("t") is not None:
            attrs["t"] = float(info["t"])
        return attrs

    def to_netcdf(self, path: str | Path) -> Path:
        """Write `to_xarray` as NetCDF (needs xarray and netCDF4 or h5netcdf)."""
        ds = self.to_xarray()
        path = check_writable(path, what="sweep result", suffixes=(".nc",))
        try:
            with atomic_path(path) as tmp:
                ds.to_netcdf(tmp)
        except (ImportError, ValueError) as exc:
            if "engine" in str(exc) or isinstance(exc, ImportError):
                raise ImportError(
                    f"writing {path} needs a NetCDF engine: `pip install netCDF4` (or h5netcdf), or write .npz"
                ) from exc
            raise
        return path

    def to_npz(self, path: str | Path) -> Path:
        """Arrays ``<var>``, ``<var>_sensitivity``, ``status``, ``message``, ``t`` and
        ``coord:<name>``; the rest (dims, variables, wrt, meta) as JSON in ``meta``."""
        path = check_writable(path, what="sweep result", suffixes=(".npz",))
        arrays = {var: a for var, a in self.values.items()}
        arrays.update({f"{var}_sensitivity": a for var, a in self.sensitivities.items()})
        arrays.update({f"coord:{name}": np.asarray(v) for name, v in self.coords.items()})
        arrays["status"] = self.status.astype(str)
        arrays["message"] = self.message.astype(str)
        arrays["t"] = self.t
        meta = {
            "dims": list(self.dims),
            "coord_dims": dict(self.coord_dims),
            "variables": jsonable(dict(self.variables)),
            "wrt": list(self.wrt),
            "meta": jsonable(dict(self.meta)),
        }
        with atomic_path(path) as tmp:  # its name ends in .npz: numpy adds no suffix
            np.savez(tmp, **arrays, meta=np.array(json.dumps(meta)))
        return path

    @classmethod
    def from_npz(cls, path: str | Path) -> SweepResult:
        """Read back what `to_npz` wrote."""
        with np.load(path, allow_pickle=False) as data:
            meta = json.loads(str(data["meta"]))
            variables = meta["variables"]
            values = {v: data[v] for v in variables}
            sens = {v: data[f"{v}_sensitivity"] for v in variables if f"{v}_sensitivity" in data.files}
            coords = {k[len("coord:") :]: data[k] for k in data.files if k.startswith("coord:")}
            return cls(
                tuple(meta["dims"]),
                coords,
                meta["coord_dims"],
                values,
                data["status"],
                data["message"],
                data["t"],
                variables,
                sens,
                tuple(meta["wrt"]),
                meta["meta"],
            )

    def save(self, path: str | Path) -> Path:
        """``.nc`` -> `to_netcdf`, ``.npz`` -> `to_npz`."""
        suffix = Path(path).suffix
        if suffix == ".nc":
            return self.to_netcdf(path)
        if suffix == ".npz":
            return self.to_npz(path)
        raise ValueError(f"sweep results are written as .nc (NetCDF) or .npz, got {str(path)!r}; rename the file")


# -- plots -----------------------------------------------------------------------------
def _select(result: SweepResult, var: str, keep: tuple[str, ...], select: Mapping[str, int], component) -> np.ndarray:
    arr = result[var]
    info = result.variables[var]
    if info.get("t") is None:
        raise ValueError(f"{var!r} is a time series; plot one time by sweeping an output like '{var}@T'")
    missing = [d for d in result.dims if d not in keep and d not in select]
    if missing:
        raise ValueError(
            f"plotting {var!r} over {list(keep)}: fix the other swept dimensions {missing} "
            f"by index, e.g. select={{{missing[0]!r}: 0}}"
        )
    index = []
    for d in result.dims:
        index.append(slice(None) if d in keep else int(select[d]))
    out = arr[tuple(index)]
    if component is not None:
        out = out[(Ellipsis, *np.atleast_1d(component))]
    if out.ndim != len(keep):
        raise ValueError(f"{var!r} has shape {arr.shape[len(result.dims) :]} per point; pick a scalar with component=")
    # keep the axes in the order asked
    order = [d for d in result.dims if d in keep]
    return np.moveaxis(out, [order.index(k) for k in keep], range(len(keep)))


def _axis_values(result: SweepResult, dim: str) -> np.ndarray:
    for name, d in result.coord_dims.items():
        if d == dim and name == dim:
            return np.asarray(result.coords[name], float)
    return np.arange(result.shape[result.dims.index(dim)], dtype=float)


def plot_heatmap(
    result: SweepResult,
    var: str,
    *,
    x: str,
    y: str,
    ax=None,
    select: Mapping[str, int] | None = None,
    component=None,
    colorbar: bool = True,
    **kwargs,
):
    """Heat map of the scalar output ``var`` over the swept dimensions ``x`` and ``y``
    (others fixed by index through ``select``); points that are not a success are
    blank.  Returns ``[QuadMesh, Colorbar]`` (or ``[QuadMesh]``)."""
    import matplotlib.pyplot as plt

    ax = plt.subplots()[1] if ax is None else ax
    z = _select(result, var, (y, x), select or {}, component)
    ok = _select_status(result, (y, x), select or {})
    z = np.where(ok, z, np.nan)
    mesh = ax.pcolormesh(_axis_values(result, x), _axis_values(result, y), z, shading="auto", **kwargs)
    ax.set_xlabel(x)
    ax.set_ylabel(y)
    unit = result.variables[var].get("units", "")
    ax.set_title(var + (f" [{unit}]" if unit else ""))
    arts = [mesh]
    if colorbar:
        arts.append(ax.figure.colorbar(mesh, ax=ax))
    return arts


def plot_line(
    result: SweepResult, var: str, *, x: str, ax=None, select: Mapping[str, int] | None = None, component=None, **kwargs
):
    """Line plot of the scalar output ``var`` against the swept dimension ``x`` (others
    fixed by index through ``select``); failed points are gaps.  Returns the lines."""
    import matplotlib.pyplot as plt

    ax = plt.subplots()[1] if ax is None else ax
    yv = _select(result, var, (x,), select or {}, component)
    ok = _select_status(result, (x,), select or {})
    lines = ax.plot(_axis_values(result, x), np.where(ok, yv, np.nan), **kwargs)
    ax.set_xlabel(x)
    unit = result.variables[var].get("units", "")
    ax.set_ylabel(var + (f" [{unit}]" if unit else ""))
    return lines


def _select_status(result: SweepResult, keep, select) -> np.ndarray:
    index = tuple(slice(None) if d in keep else int(select[d]) for d in result.dims)
    ok = result.success[index]
    order = [d for d in result.dims if d in keep]
    return np.moveaxis(ok, [order.index(k) for k in keep], range(len(keep)))


