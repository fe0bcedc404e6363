"""The result of [`monte_carlo`][casmom.montecarlo.monte_carlo]: sample moments with standard errors.

The JSON layout is the one of [`to_dict`][casmom.solution.Solution.to_dict] plus the
standard errors ``mean_se (nt, n)``, ``cov_se (nt, n, n)``,
``invariants.<U>.mean_se``, ``.var_se``, ``.third``, ``.fourth``, the per-time
``count`` of paths used, and ``meta.samples``.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from ..files import check_writable
from ..solution import (
    InvariantMoments,
    MomentHistory,
    ResultFields,
    Solution,
    jsonable,
    npz_arrays,
    read_npz,
    write_npz,
)
from ..status import Status

__all__ = ["InvariantStats", "MonteCarloResult"]


_INV_FIELDS = ("mean", "var", "second_moment", "mean_se", "var_se", "third", "fourth")


@dataclass(frozen=True)
class InvariantStats:
    """Sample statistics of one scalar invariant ``U`` per output time (all ``(nt,)``).

    ``mean`` = sample mean, ``var`` = unbiased sample variance ``s^2``,
    ``second_moment`` = ``(1/N) sum U^2``, ``third``/``fourth`` = central sample moments
    ``m_k = (1/N) sum (U - mean)^k``; ``mean_se = sqrt(s^2 / N)``,
    ``var_se = sqrt((m_4 - (N-3)/(N-1) s^4) / N)``.
    """

    mean: np.ndarray
    var: np.ndarray
    second_moment: np.ndarray
    mean_se: np.ndarray
    var_se: np.ndarray
    third: np.ndarray
    fourth: np.ndarray

    @property
    def std(self) -> np.ndarray:
        return np.sqrt(np.maximum(self.var, 0.0))

    def to_dict(self) -> dict:
        return {k: np.asarray(getattr(self, k)).tolist() for k in _INV_FIELDS}

    @classmethod
    def from_dict(cls, d: Mapping) -> InvariantStats:
        return cls(**{k: np.asarray(d[k], float) for k in _INV_FIELDS})


@dataclass(frozen=True)
class MonteCarloResult(MomentHistory):
    """Monte Carlo sample moments on the output grid ``t (nt,)``.

    ``mean (nt, n)`` and ``cov (nt, n, n)`` (unbiased) with standard errors
    ``mean_se (nt, n)`` and ``cov_se (nt, n, n)``; ``invariants[name]`` an
    `InvariantStats`; ``count (nt,)`` the finite paths used at each time;
    ``samples`` the number of paths simulated; ``paths (nt, samples, n)`` only when
    requested (non-finite entries of blown-up paths included).  ``status`` is
    ``"success"`` or ``"nonfinite_paths"`` (then ``message`` says how many and when).
    """

    t: np.ndarray
    mean: np.ndarray
    cov: np.ndarray
    mean_se: np.ndarray
    cov_se: np.ndarray
    invariants: Mapping[str, InvariantStats]
    state_names: tuple[str, ...]
    samples: int
    count: np.ndarray
    status: Status = Status.SUCCESS
    message: str = ""
    meta: Mapping[str, object] = field(default_factory=dict)
    paths: np.ndarray | None = None

    # -- conversions -------------------------------------------------------
    def to_dict(self) -> dict:
        """JSON-ready dict: the layout of ``Solution.to_dict`` plus the standard errors."""
        meta = dict(self.meta)
        meta["samples"] = int(self.samples)
        return {
            "t": self.t.tolist(),
            "state_names": list(self.state_names),
            "mean": self.mean.tolist(),
            "cov": self.cov.tolist(),
            "mean_se": self.mean_se.tolist(),
            "cov_se": self.cov_se.tolist(),
            "count": self.count.tolist(),
            "invariants": {k: v.to_dict() for k, v in self.invariants.items()},
            "status": self.status,
            "message": self.message,
            "meta": jsonable(meta),
        }

    def to_npz(self, path: str | Path) -> None:
        """Arrays ``t, mean, cov, mean_se, cov_se, count``, ``invariants:<U>:<stat>`` (the
        fields of ``to_dict()`` named by their place in it, as ``Solution.to_npz``: no two share
        a name whatever the invariants are called) and ``paths`` if kept; the rest as JSON
        text under ``meta``. Read back by ``from_npz``."""
        path = check_writable(path, what="MonteCarloResult.to_npz file")
        arrays = {
            "t": self.t, "mean": self.mean, "cov": self.cov,
            "mean_se": self.mean_se, "cov_se": self.cov_se, "count": self.count,
        }
        arrays.update(npz_arrays({"invariants": {name: {k: getattr(inv, k) for k in _INV_FIELDS}
                                                  for name, inv in self.invariants.items()}}))
        if self.paths is not None:
            arrays["paths"] = self.paths
        meta = {"state_names": list(self.state_names), "status": self.status, "message": self.message,
                "meta": jsonable({**self.meta, "samples": int(self.samples)})}
        write_npz(path, arrays, meta)

    @classmethod
    def from_npz(cls, path: str | Path) -> MonteCarloResult:
        """The result `to_npz` wrote (with its ``paths`` when kept).

        Raises
        ------
        FileNotFoundError
            Naming a file that does not exist (or is a directory).
        ValueError
            Naming the file and the field (missing, or of another shape).
        """
        d, source = read_npz(path, cls.__name__)
        paths = d.pop("paths", None)
        out = cls.from_dict(d, source=source)
        if paths is None:
            return out
        if np.shape(paths) != (out.t.size, out.samples, out.mean.shape[1]):
            raise ValueError(f"{source}: field 'paths' has shape {np.shape(paths)}, expected (nt, samples, n) = "
                             f"({out.t.size}, {out.samples}, {out.mean.shape[1]})")
        return replace(out, paths=np.asarray(paths))

    @classmethod
    def from_dict(cls, d: Mapping, *, source: str = "MonteCarloResult.from_dict") -> MonteCarloResult:
        """The result of ``to_dict()``, every array checked against the shapes ``t`` and
        ``mean`` set (a ValueError naming ``source`` and the field otherwise)."""
        f = ResultFields(source)
        t, mean, cov, names = f.history(d)
        nt, n = mean.shape
        meta = dict(f.mapping(d.get("meta", {}), "meta"))
        samples = f.number(meta, "samples", "meta.samples", 0.0)
        if not (samples >= 0 and float(samples).is_integer()):
            raise ValueError(f"{source}: field 'meta.samples' must be a whole number of paths, got {samples!r}")
        return cls(
            t=t,
            mean=mean,
            cov=cov,
            mean_se=f.array(d, "mean_se", "mean_se", (("nt", nt), ("n", n))),
            cov_se=f.array(d, "cov_se", "cov_se", (("nt", nt), ("n", n), ("n", n))),
            invariants={k: InvariantStats(**{q: v[q] for q in _INV_FIELDS})
                        for k, v in f.invariants(d, nt, _INV_FIELDS).items()},
            state_names=names,
            samples=int(samples),
            count=f.array(d, "count", "count", (("nt", nt),)),
            status=f.status(d),
            message=str(d.get("message", "")),
            meta=meta,
        )

    def to_solution(self) -> Solution:
        """The sample moments as a [`Solution`][casmom.Solution] (standard errors and the
        third/fourth moments in each invariant's ``extra``), for plotting and io."""
        invariants = {
            k: InvariantMoments(
                v.mean, v.var, v.second_moment,
                {"mean_se": v.mean_se, "var_se": v.var_se, "third": v.third, "fourth": v.fourth},
            )
            for k, v in self.invariants.items()
        }
        meta = dict(self.meta)
        meta.update(samples=int(self.samples), mean_se=self.mean_se, cov_se=self.cov_se)
        return Solution(self.t, self.mean, self.cov, invariants, self.state_names, self.status, self.message, meta)
