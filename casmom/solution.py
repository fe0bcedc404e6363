"""Result types: a propagated (or sampled) moment history, labelled, with conversions.

Shapes put time first: ``mean (nt, n)``, ``cov (nt, n, n)``,
``invariants[name].mean (nt,)``.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .status import Status

__all__ = [
    "ErrorEstimate",
    "InvariantError",
    "InvariantMoments",
    "MixtureComponents",
    "MomentHistory",
    "Solution",
    "Status",
    "jsonable",
]



@dataclass(frozen=True)
class InvariantMoments:
    """Moments of one scalar invariant ``U`` over time: ``mean = E[U]``, ``var = Var U``,
    ``second_moment = E[U^2]``; ``extra`` holds further named series (bounds, standard errors)."""

    mean: np.ndarray
    var: np.ndarray
    second_moment: np.ndarray
    extra: Mapping[str, np.ndarray] = field(default_factory=dict)

    @property
    def std(self) -> np.ndarray:
        return np.sqrt(np.maximum(self.var, 0.0))

    def to_dict(self) -> dict:
        out = {"mean": self.mean.tolist(), "var": self.var.tolist(), "second_moment": self.second_moment.tolist()}
        out.update({k: np.asarray(v).tolist() for k, v in self.extra.items()})
        return out


@dataclass(frozen=True)
class InvariantError:
    """Estimated error of one invariant's ``E[U]`` (``mean``) and ``Var U`` (``var``), ``(nt,)``."""

    mean: np.ndarray
    var: np.ndarray


@dataclass(frozen=True)
class ErrorEstimate:
    """An estimate of a closure's error: ``mean (nt, n)``, ``cov (nt, n, n)``, per invariant
    ``mean``, ``var`` (:class:`InvariantError`), each the entrywise ``|refined - closure|``
    against the solution of the closure's refinement on the same grid (zero for a moment the
    system propagates exactly; NaN after ``valid_until`` when the refinement stopped early).

    ``estimator``: ``'exact'`` (no closure error), ``'refinement'`` (a strictly higher-order
    closure: the difference is the leading error term) or ``'heuristic'`` (a closure of similar
    order: a scale, not a bound); ``refinement`` names the closure solved alongside;
    ``worst_relative_variance`` is ``max_k error(Var) / max(|Var|, |Var_refined|)`` over the
    state variances and every ``Var U``."""

    mean: np.ndarray
    cov: np.ndarray
    invariants: Mapping[str, InvariantError]
    estimator: str
    refinement: str | None
    valid_until: float
    worst_relative_variance: float

    def to_dict(self) -> dict:
        return {
            "mean": self.mean.tolist(),
            "cov": self.cov.tolist(),
            "invariants": {k: {"mean": v.mean.tolist(), "var": v.var.tolist()} for k, v in self.invariants.items()},
            "estimator": self.estimator,
            "refinement": self.refinement,
            "valid_until": self.valid_until,
            "worst_relative_variance": self.worst_relative_variance,
        }

    @classmethod
    def from_dict(cls, d: Mapping) -> ErrorEstimate:
        return cls(
            np.asarray(d["mean"], float),
            np.asarray(d["cov"], float),
            {k: InvariantError(np.asarray(v["mean"], float), np.asarray(v["var"], float))
             for k, v in d.get("invariants", {}).items()},
            str(d.get("estimator", "refinement")),
            d.get("refinement"),
            float(d.get("valid_until", np.nan)),
            float(d.get("worst_relative_variance", np.nan)),
        )


@dataclass(frozen=True)
class MixtureComponents:
    """The components of a Gaussian-mixture solution (``closure='mixture'``), ``k`` in all.

    ``weight (k,)`` (constant in time), ``mean (k, nt, n)``, ``cov (k, nt, n, n)`` (NaN at
    the output times before a component exists and after it was split or merged),
    ``born (k,)`` the time each appeared, ``parent (k,)`` the component it was split from
    (-1: an initial one; -2: a merge), ``split_times`` the times at which splits happened.
    """

    weight: np.ndarray
    mean: np.ndarray
    cov: np.ndarray
    born: np.ndarray
    parent: np.ndarray
    split_times: np.ndarray

    @property
    def alive(self) -> np.ndarray:
        """``(k, nt)`` True where component exists at an output time."""
        return np.isfinite(self.mean[:, :, 0])

    @property
    def count(self) -> np.ndarray:
        """Number of components at each output time ``(nt,)``."""
        return self.alive.sum(axis=0)

    def to_dict(self) -> dict:
        return {
            "weight": self.weight.tolist(), "mean": self.mean.tolist(), "cov": self.cov.tolist(),
            "born": self.born.tolist(), "parent": self.parent.tolist(), "split_times": self.split_times.tolist(),
        }

    def arrays(self) -> dict[str, np.ndarray]:
        """The arrays under the npz names ``component_<field>``."""
        return {f"component_{k}": np.asarray(v) for k, v in self.__dict__.items()}

    @classmethod
    def from_dict(cls, d: Mapping) -> MixtureComponents:
        return cls(
            weight=np.asarray(d["weight"], float),
            mean=np.asarray(d["mean"], float),
            cov=np.asarray(d["cov"], float),
            born=np.asarray(d["born"], float),
            parent=np.asarray(d["parent"], int),
            split_times=np.asarray(d["split_times"], float),
        )


class MomentHistory:
    """What every moment history (propagated or sampled) derives from ``status`` and ``cov``."""

    @property
    def success(self) -> bool:
        return self.status == Status.SUCCESS

    @property
    def std(self) -> np.ndarray:
        """Standard deviations of the states, ``(nt, n)``."""
        return np.sqrt(np.maximum(np.diagonal(self.cov, axis1=1, axis2=2), 0.0))


@dataclass(frozen=True)
class Solution(MomentHistory):
    """Moment history ``t (nt,)``, ``mean (nt,n)``, ``cov (nt,n,n)``, ``invariants``.

    ``status`` is ``"success"`` or names what went wrong; ``message`` says more
    (the time reached, the likely cause); ``meta`` records how it was obtained
    (closure, exactness per equation, parameters, tolerances, versions; under
    ``"error_estimate"`` which estimator gave ``error``); ``error`` is the
    :class:`ErrorEstimate` of the closure (None when not computed).
    """

    t: np.ndarray
    mean: np.ndarray
    cov: np.ndarray
    invariants: Mapping[str, InvariantMoments]
    state_names: tuple[str, ...]
    status: Status = Status.SUCCESS
    message: str = ""
    meta: Mapping[str, object] = field(default_factory=dict)
    #: the components of a Gaussian-mixture solution (``closure='mixture'``), else None
    components: MixtureComponents | None = None
    error: ErrorEstimate | None = None

    # -- conversions -------------------------------------------------------
    def to_dict(self) -> dict:
        out = {
            "t": self.t.tolist(),
            "state_names": list(self.state_names),
            "mean": self.mean.tolist(),
            "cov": self.cov.tolist(),
            "invariants": {k: v.to_dict() for k, v in self.invariants.items()},
            "status": self.status,
            "message": self.message,
            "meta": jsonable(dict(self.meta)),
            **({"error": self.error.to_dict()} if self.error is not None else {}),
        }
        if self.components is not None:
            out["components"] = self.components.to_dict()
        return out

    def to_json(self, path: str | Path | None = None, *, indent: int | None = None) -> str:
        """The JSON layout of ``casmom run``; written to ``path`` if given."""
        text = json.dumps(self.to_dict(), indent=indent, allow_nan=True)
        if path is not None:
            Path(path).write_text(text)
        return text

    def to_npz(self, path: str | Path) -> None:
        """Arrays as ``t``, ``mean``, ``cov``, ``<U>_mean``, ``<U>_var``, ..., the error estimate as
        ``error_mean``, ``error_cov``, ``error_<U>_mean``, ``error_<U>_var``; meta as JSON text."""
        arrays = {"t": self.t, "mean": self.mean, "cov": self.cov}
        for name, inv in self.invariants.items():
            arrays[f"{name}_mean"] = inv.mean
            arrays[f"{name}_var"] = inv.var
            arrays[f"{name}_second_moment"] = inv.second_moment
            for k, v in inv.extra.items():
                arrays[f"{name}_{k}"] = np.asarray(v)
        if self.error is not None:
            arrays["error_mean"] = self.error.mean
            arrays["error_cov"] = self.error.cov
            for name, e in self.error.invariants.items():
                arrays[f"error_{name}_mean"] = e.mean
                arrays[f"error_{name}_var"] = e.var
        meta = {"state_names": list(self.state_names), "status": self.status, "message": self.message}
        meta["meta"] = jsonable(dict(self.meta))
        if self.components is not None:
            arrays.update(self.components.arrays())
        np.savez(path, **arrays, meta=np.array(json.dumps(meta)))

    @classmethod
    def from_dict(cls, d: Mapping) -> Solution:
        invariants = {}
        for name, v in d.get("invariants", {}).items():
            extra = {k: np.asarray(val, float) for k, val in v.items() if k not in ("mean", "var", "second_moment")}
            invariants[name] = InvariantMoments(
                np.asarray(v["mean"], float), np.asarray(v["var"], float), np.asarray(v["second_moment"], float), extra
            )
        return cls(
            t=np.asarray(d["t"], float),
            mean=np.asarray(d["mean"], float),
            cov=np.asarray(d["cov"], float),
            invariants=invariants,
            state_names=tuple(d.get("state_names", ())),
            status=Status(d.get("status", "success")),
            message=d.get("message", ""),
            meta=d.get("meta", {}),
            error=ErrorEstimate.from_dict(d["error"]) if d.get("error") is not None else None,
            components=MixtureComponents.from_dict(d["components"]) if d.get("components") else None,
        )

    @classmethod
    def from_json(cls, path_or_text: str | Path) -> Solution:
        p = Path(path_or_text)
        text = p.read_text() if p.suffix == ".json" and p.exists() else str(path_or_text)
        return cls.from_dict(json.loads(text))


def jsonable(obj):
    """``obj`` with numpy arrays and scalars turned into lists and Python numbers, recursively
    (mappings get string keys): what ``json.dumps`` accepts."""
    if isinstance(obj, Mapping):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, (np.floating, np.integer, np.bool_)):
        return obj.item()
    return obj
