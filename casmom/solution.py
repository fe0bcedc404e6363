"""Result types: a propagated (or sampled) moment history, labelled, with conversions.

Shapes put time first: `mean (nt, n)`, `cov (nt, n, n)`, `invariants[name].mean (nt,)`.
"""

from __future__ import annotations

import itertools
import json
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .files import atomic_write
from .status import Status

__all__ = [
    "ErrorEstimate",
    "InvariantError",
    "InvariantMoments",
    "MixtureComponents",
    "MomentHistory",
    "Run",
    "Solution",
    "Status",
    "jsonable",
]



@dataclass(frozen=True)
class InvariantMoments:
    r"""Moments of one scalar invariant $U$ over time.

    Parameters
    ----------
    mean : numpy.ndarray (nt,)
        $\mathbb{E}[U]$.
    var : numpy.ndarray (nt,)
        $\operatorname{Var} U$.
    second_moment : numpy.ndarray (nt,)
        $\mathbb{E}[U^2]$.
    extra : mapping of str to numpy.ndarray
        Further named series (bounds, standard errors).
    """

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
    ``mean``, ``var`` (:class:`InvariantError`), entrywise, the larger of two independent legs
    (docs/error_estimate.md): ``|refined - closure|`` against the closure's refinement solved on
    the same grid (NaN after ``valid_until`` when it stopped early), and the sampled check's
    lower confidence bound ``max(|closure - sample| - z s.e., 0)`` at its checkpoint times (NaN
    at the others); zero for a moment the system propagates exactly.

    ``estimator``: ``'exact'`` (no closure error), ``'refinement'`` (a strictly higher-order
    closure: the difference is the leading error term), ``'heuristic'`` (a closure of similar
    order: a scale, not a bound) or ``'sampled'`` (no refinement: the sample alone);
    ``refinement`` names the closure solved alongside; ``worst_relative_variance`` is the
    largest relative error of a state variance or a ``Var U`` over both legs, and
    ``decided_by`` the leg that gave it (``'refinement'``, ``'sampled'``, ``'exact'``);
    ``sampled`` summarizes the sampled check (paths, seed, ``z``, its own worst lower bound,
    and ``detectable``: the smallest relative variance error it could detect) or is None."""

    mean: np.ndarray
    cov: np.ndarray
    invariants: Mapping[str, InvariantError]
    estimator: str
    refinement: str | None
    valid_until: float
    worst_relative_variance: float
    decided_by: str = "refinement"
    sampled: Mapping | None = None

    def to_dict(self) -> dict:
        return {
            "mean": self.mean.tolist(),
            "cov": self.cov.tolist(),
            "invariants": {k: {"mean": v.mean.tolist(), "var": v.var.tolist()} for k, v in self.invariants.items()},
            "estimator": self.estimator,
            "refinement": self.refinement,
            "valid_until": self.valid_until,
            "worst_relative_variance": self.worst_relative_variance,
            "decided_by": self.decided_by,
            "sampled": jsonable(self.sampled) if self.sampled is not None else None,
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
            str(d.get("decided_by", "refinement")),
            d.get("sampled"),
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


@dataclass
class Run:
    """The outcome of one propagation before it becomes a [`Solution`][casmom.solution.Solution]:
    what every propagator returns (the moment ODE's one solve, the mixture's), so that
    `casmom.propagate` builds every solution, and applies every warning, in one place.

    ``t (nt,)``, ``mean (nt, n)``, ``cov (nt, n, n)``, ``invariants`` (name ->
    [`InvariantMoments`][casmom.solution.InvariantMoments]), ``status`` and ``message``;
    ``M (size, nt)`` the packed moments of a single moment system (for its output hooks:
    derived series, higher moments; ``None`` for a mixture), ``warning`` the warning class of
    a completed solve with a problem, ``components`` a mixture's, ``meta`` what the
    propagator adds to the solution's metadata."""

    t: np.ndarray
    mean: np.ndarray
    cov: np.ndarray
    invariants: dict
    status: Status
    message: str = ""
    M: np.ndarray | None = None
    warning: type | None = None
    components: MixtureComponents | None = None
    meta: dict = field(default_factory=dict)

    def head(self, k: int) -> Run:
        """The first ``k`` output times (at least one)."""
        k = max(int(k), 1)
        inv = {u: InvariantMoments(m.mean[:k], m.var[:k], m.second_moment[:k], m.extra)
               for u, m in self.invariants.items()}
        comps = self.components
        if comps is not None:
            comps = MixtureComponents(comps.weight, comps.mean[:, :k], comps.cov[:, :k], comps.born, comps.parent,
                                      comps.split_times[comps.split_times <= self.t[k - 1]])
        M = None if self.M is None else self.M[:, :k]
        return Run(self.t[:k], self.mean[:k], self.cov[:k], inv, self.status, self.message, M, self.warning,
                   comps, self.meta)


class MomentHistory:
    """What every moment history (propagated or sampled) derives from `status`, `mean` and `cov`."""

    @property
    def success(self) -> bool:
        return self.status == Status.SUCCESS

    @property
    def std(self) -> np.ndarray:
        """Standard deviations of the states, `(nt, n)`."""
        return np.sqrt(np.maximum(np.diagonal(self.cov, axis1=1, axis2=2), 0.0))

    def raw_moment(self, alpha) -> np.ndarray:
        r"""The raw moment $\mathbb{E}[X^\alpha]$ of a multi-index $\alpha$, over time.

        Parameters
        ----------
        alpha : sequence of int or mapping of str to int
            $n$ non-negative ints, or a mapping state name $\to$ power (absent names: 0).

        Returns
        -------
        numpy.ndarray (nt,)

        Raises
        ------
        ValueError
            For unknown state names, a wrong length or negative powers, or a central moment
            this result does not carry (the message names the closure to propagate with).

        Notes
        -----
        The binomial expansion about the mean $\mu$:

        $$
        \mathbb{E}[X^\alpha] = \sum_{\beta \le \alpha} \prod_i \binom{\alpha_i}{\beta_i}
        \mu_i^{\alpha_i - \beta_i}\; \mathbb{E}[(X - \mu)^\beta] .
        $$

        Central moments of order 2 come from `cov`; of order $\ge 3$ from the tracked ones in
        `meta["higher_moments"]` (a cumulant closure built with `higher_moments=True`).
        """
        names = tuple(self.state_names)
        if isinstance(alpha, Mapping):
            unknown = sorted(set(alpha) - set(names))
            if unknown:
                raise ValueError(f"raw_moment: unknown state names {unknown}; states: {list(names)}")
            alpha = tuple(int(alpha.get(nm, 0)) for nm in names)
        alpha = tuple(int(a) for a in alpha)
        if len(alpha) != len(names) or any(a < 0 for a in alpha):
            raise ValueError(f"raw_moment: alpha must be {len(names)} non-negative ints, got {alpha}")
        higher = dict(self.meta.get("higher_moments", {})) if isinstance(self.meta, Mapping) else {}
        nt = len(self.t)
        total = np.zeros(nt)
        for beta in itertools.product(*[range(a + 1) for a in alpha]):
            coef = np.prod([math.comb(a, b) for a, b in zip(alpha, beta, strict=True)])
            centre = np.prod([self.mean[:, i] ** (a - b) for i, (a, b) in enumerate(zip(alpha, beta, strict=True))],
                             axis=0)
            total += coef * centre * self._central(beta, names, higher)
        return total

    def _central(self, beta, names, higher) -> np.ndarray:
        order = sum(beta)
        nt = len(self.t)
        if order == 0:
            return np.ones(nt)
        if order == 1:
            return np.zeros(nt)
        if order == 2:
            i, j = [k for k, b in enumerate(beta) for _ in range(b)]
            return self.cov[:, i, j]
        parts = [nm if b == 1 else f"{nm}^{b}" for nm, b in zip(names, beta, strict=True) if b]
        label = "central[" + "*".join(parts) + "]"
        if label not in higher:
            raise ValueError(
                f"raw_moment needs the central moment {label}, which this result does not carry; propagate with "
                f"casmom.closures.CumulantClosure({order}, higher_moments=True) (or a higher order)"
            )
        return np.asarray(higher[label], dtype=float)

    @classmethod
    def from_json(cls, path_or_text: str | Path):
        """A result from the JSON that `to_json` writes.

        Parameters
        ----------
        path_or_text : str or pathlib.Path
            The JSON text (a string starting with `{`) or the file that holds it.

        Raises
        ------
        FileNotFoundError
            Naming a file that does not exist (or is a directory).
        """
        if isinstance(path_or_text, str) and path_or_text.lstrip().startswith("{"):
            return cls.from_dict(json.loads(path_or_text))
        p = Path(path_or_text)
        if not p.is_file():
            what = "is a directory, not a file" if p.is_dir() else "does not exist"
            raise FileNotFoundError(f"{cls.__name__}.from_json: {str(p)!r} {what}; pass the path of a file "
                                    f"written by {cls.__name__}.to_json, or its JSON text")
        return cls.from_dict(json.loads(p.read_text()))

    def to_json(self, path: str | Path | None = None, *, indent: int | None = None) -> str:
        """The JSON text of `to_dict()` (the layout of `casmom run` / `casmom mc`).

        Parameters
        ----------
        path : str or pathlib.Path, optional
            If given, the text is also written there, atomically.
        indent : int, optional
            Passed to `json.dumps`.

        Returns
        -------
        str
        """
        text = json.dumps(self.to_dict(), indent=indent, allow_nan=True)
        if path is not None:
            atomic_write(path, text)
        return text


@dataclass(frozen=True)
class Solution(MomentHistory):
    r"""A propagated moment history.

    Parameters
    ----------
    t : numpy.ndarray (nt,)
        Output times.
    mean : numpy.ndarray (nt, n)
        $\mathbb{E}[X(t)]$.
    cov : numpy.ndarray (nt, n, n)
        $\operatorname{Cov} X(t)$.
    invariants : mapping of str to InvariantMoments
        Moments of each invariant $U$ of the model.
    state_names : tuple of str
        Labels of the states.
    status : Status
        `"success"` or what went wrong.
    message : str
        More on the status: the time reached, the likely cause.
    meta : mapping
        How it was obtained: closure, exactness per equation, parameters, tolerances,
        versions.
    error : ErrorEstimate or None
        The closure's estimated error (`meta["error_estimate"]` names the estimator); None
        when not computed.
    components : mixture components or None
        For a Gaussian-mixture solution: the split times and each component over time.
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
    @classmethod
    def from_run(cls, run: Run, system, values: Mapping, meta: Mapping, error: ErrorEstimate | None = None) -> Solution:
        """The one builder of a solution from any propagator's [`Run`][casmom.solution.Run]:
        views into the run's arrays, no copies; a single moment system's output hooks
        (`system.extra_outputs`: derived series per invariant; `system.higher_moments`) from
        its packed moments, with the parameter `values` of the solve."""
        invariants = run.invariants
        if run.M is not None:
            extra = system.extra_outputs(run.M, values)
            if extra:
                # a lazy mapping stays lazy (a cumulant system's series cost more than the solve:
                # they are evaluated on first access), unless the run has extra series of its own
                invariants = {u: InvariantMoments(m.mean, m.var, m.second_moment,
                                                  ({**m.extra, **extra[u]} if m.extra else extra[u]) if u in extra
                                                  else m.extra)
                              for u, m in invariants.items()}
            higher = system.higher_moments(run.M)
            if higher:
                meta = {**meta, "higher_moments": higher}
        return cls(run.t, run.mean, run.cov, invariants, system.state_names, run.status, run.message, meta,
                   error=error, components=run.components)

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

    def to_npz(self, path: str | Path) -> None:
        """Write an `.npz` file (atomically): arrays `t`, `mean`, `cov`, `<U>_mean`, `<U>_var`,
        `<U>_second_moment`, `<U>_<extra>` per invariant $U$; the error estimate as `error_mean`,
        `error_cov`, `error_<U>_mean`, `error_<U>_var`; mixture components; labels, status and
        meta as JSON text in `meta`."""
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
        write_npz(path, arrays, meta)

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


def write_npz(path: str | Path, arrays: Mapping[str, np.ndarray], meta: Mapping) -> None:
    """``arrays`` and the JSON text of ``meta`` (as the array ``meta``) into the ``.npz`` file
    ``path``, atomically: the one writer of every result's ``to_npz``."""

    def write(tmp: Path) -> None:  # into an open file, so numpy adds no ".npz" to the temporary name
        with open(tmp, "wb") as fh:
            np.savez(fh, **arrays, meta=np.array(json.dumps(meta)))

    atomic_write(path, write)


def jsonable(obj):
    """`obj` with numpy arrays and scalars turned into lists and Python numbers, recursively
    (mappings get string keys): what `json.dumps` accepts.

    Examples
    --------
    >>> import numpy as np
    >>> jsonable({1: np.arange(2), "x": np.float64(0.5)})
    {'1': [0, 1], 'x': 0.5}
    """
    if isinstance(obj, Mapping):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, (np.floating, np.integer, np.bool_)):
        return obj.item()
    return obj
