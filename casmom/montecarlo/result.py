"""The result of :func:`casmom.montecarlo.monte_carlo`: sample moments with standard errors.

The JSON layout is the one of :meth:`casmom.solution.Solution.to_dict` plus the
standard errors ``mean_se (nt, n)``, ``cov_se (nt, n, n)``,
``invariants.<U>.mean_se``, ``.var_se``, ``.third``, ``.fourth``, the per-time
``count`` of paths used, and ``meta.samples``.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..solution import InvariantMoments, MomentHistory, Solution, jsonable, write_npz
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
    :class:`InvariantStats`; ``count (nt,)`` the finite paths used at each time;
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
        """Arrays ``t, mean, cov, mean_se, cov_se, count, <U>_<stat>`` (and ``paths`` if
        kept); the rest as JSON text under ``meta``."""
        arrays = {
            "t": self.t, "mean": self.mean, "cov": self.cov,
            "mean_se": self.mean_se, "cov_se": self.cov_se, "count": self.count,
        }
        for name, inv in self.invariants.items():
            for k in _INV_FIELDS:
                arrays[f"{name}_{k}"] = np.asarray(getattr(inv, k))
        if self.paths is not None:
            arrays["paths"] = self.paths
        meta = {"state_names": list(self.state_names), "status": self.status, "message": self.message,
                "samples": int(self.samples), "meta": jsonable(dict(self.meta))}
        write_npz(path, arrays, meta)

    @classmethod
    def from_dict(cls, d: Mapping) -> MonteCarloResult:
        meta = dict(d.get("meta", {}))
        return cls(
            t=np.asarray(d["t"], float),
            mean=np.asarray(d["mean"], float),
            cov=np.asarray(d["cov"], float),
            mean_se=np.asarray(d["mean_se"], float),
            cov_se=np.asarray(d["cov_se"], float),
            invariants={k: InvariantStats.from_dict(v) for k, v in d.get("invariants", {}).items()},
            state_names=tuple(d.get("state_names", ())),
            samples=int(meta.get("samples", 0)),
            count=np.asarray(d.get("count", []), float),
            status=Status(d.get("status", "success")),
            message=d.get("message", ""),
            meta=meta,
        )

    def to_solution(self) -> Solution:
        """The sample moments as a :class:`casmom.Solution` (standard errors and the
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
