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

from .files import ResultFields, atomic_write, check_writable, jsonable, npz_arrays, read_npz, write_npz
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


def leg_label(decided_by: str | None, sampled: Mapping | None = None) -> str:
    """How a report names the leg of an error estimate that decided it (`ErrorEstimate.decided_by`):
    ``'refinement'``, ``'sampled check'``, ``'exact master equation (FSP)'`` for a network's
    sampled leg, ``"Monte Carlo answer's standard errors"`` for ``closure='auto'``'s Monte Carlo
    answer (``sampled['role'] == 'answer'``), or ``decided_by`` itself."""
    s = sampled or {}
    if decided_by == "sampled":
        if s.get("role") == "answer":
            return "Monte Carlo answer's standard errors"
        return "exact master equation (FSP)" if s.get("method") == "fsp" else "sampled check"
    return str(decided_by)


@dataclass(frozen=True)
class ErrorEstimate:
    """An estimate of a closure's error: ``mean (nt, n)``, ``cov (nt, n, n)``, per invariant
    ``mean``, ``var`` (`InvariantError`), entrywise, the larger of two independent legs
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
    and ``detectable``: the smallest relative variance error it could detect) or is None; for
    ``closure='auto'``'s Monte Carlo answer it has ``role='answer'`` and its entries are
    ``z`` standard errors, an upper scale of the sampling error, not a lower bound."""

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
    def from_dict(cls, d: Mapping, *, source: str = "ErrorEstimate.from_dict", nt: int | None = None,
                  n: int | None = None, field: str = "error") -> ErrorEstimate:
        """The estimate from `to_dict()`; `nt`, `n` (the solution's times and states), when
        given, are the shapes its arrays must have (a ValueError naming `source` and the field
        otherwise)."""
        f = ResultFields(source)
        f.mapping(d, field)
        mean = f.array(d, "mean", f"{field}.mean", (("nt", nt), ("n", n)))
        nt, n = mean.shape
        cov = f.array(d, "cov", f"{field}.cov", (("nt", nt), ("n", n), ("n", n)))
        invariants = {}
        for k, v in f.mapping(d.get("invariants", {}), f"{field}.invariants").items():
            f.mapping(v, f"{field}.invariants.{k}")
            invariants[k] = InvariantError(*(f.array(v, q, f"{field}.invariants.{k}.{q}", (("nt", nt),))
                                             for q in ("mean", "var")))
        return cls(mean, cov, invariants, str(d.get("estimator", "refinement")), d.get("refinement"),
                   f.number(d, "valid_until", f"{field}.valid_until"),
                   f.number(d, "worst_relative_variance", f"{field}.worst_relative_variance"),
                   str(d.get("decided_by", "refinement")), d.get("sampled"))


@dataclass(frozen=True)
class MixtureComponents:
    """The components of a Gaussian-mixture solution (``closure='mixture'``), ``k`` in all.

    ``weight (k,)`` (constant in time), ``mean (k, nt, n)``, ``cov (k, nt, n, n)`` (NaN at
    the output times before a component exists and after it was split or merged),
    ``born (k,)`` the time each appeared, ``parent (k,)`` the component it was split from
    (-1: an initial one; -2: a merge), ``split_times`` the times at which splits happened,
    ``live (nt,)`` the number of components alive at each output time.

    A long mixture keeps the components' moments only at some output times
    (``meta["mixture"]["components_kept_at"]``: every 2^j-th and the last, when the dense
    history would exceed `casmom.mixture.history.COMPONENT_HISTORY_BYTES`); elsewhere ``mean``
    and ``cov`` are NaN and `alive` is False, but ``live`` and `count` still hold the true count.
    """

    weight: np.ndarray
    mean: np.ndarray
    cov: np.ndarray
    born: np.ndarray
    parent: np.ndarray
    split_times: np.ndarray
    live: np.ndarray | None = None

    @property
    def alive(self) -> np.ndarray:
        """``(k, nt)`` True where a component exists at an output time whose moments are kept."""
        return np.isfinite(self.mean[:, :, 0])

    @property
    def count(self) -> np.ndarray:
        """Number of components at each output time ``(nt,)``, kept or not (``live``)."""
        return self.alive.sum(axis=0) if self.live is None else np.asarray(self.live)

    def to_dict(self) -> dict:
        d = {
            "weight": self.weight.tolist(), "mean": self.mean.tolist(), "cov": self.cov.tolist(),
            "born": self.born.tolist(), "parent": self.parent.tolist(), "split_times": self.split_times.tolist(),
        }
        if self.live is not None:
            d["live"] = np.asarray(self.live).tolist()
        return d

    @classmethod
    def from_dict(cls, d: Mapping, *, source: str = "MixtureComponents.from_dict", nt: int | None = None,
                  n: int | None = None, field: str = "components") -> MixtureComponents:
        """The components from `to_dict()`; `nt`, `n`, when given, are the solution's times
        and states. Every per-component array must have the length of `weight` (a ValueError
        naming `source` and the field otherwise), and the weights must be finite and >= 0."""
        f = ResultFields(source)
        f.mapping(d, field)
        weight = f.array(d, "weight", f"{field}.weight", (("k", None),))
        k = weight.size
        if not np.all(np.isfinite(weight) & (weight >= 0)):
            raise ValueError(f"{source}: field {field + '.weight'!r} must hold finite weights >= 0, got "
                             f"{np.array2string(weight, threshold=8)}")
        mean = f.array(d, "mean", f"{field}.mean", (("k", k), ("nt", nt), ("n", n)))
        _, nt, n = mean.shape
        # the components alive at a time (finite mean) carry all the mass: their weights sum to 1
        total = np.where(np.isfinite(mean[:, :, 0]), weight[:, None], 0.0).sum(axis=0) if n else np.ones(nt)
        bad = np.flatnonzero((np.abs(total - 1.0) > 1e-6) & (total > 0))
        if bad.size:
            raise ValueError(f"{source}: field {field + '.weight'!r}: the weights of the components alive at "
                             f"output {bad[0]} sum to {total[bad[0]]:.6g}, not 1")
        parent = f.array(d, "parent", f"{field}.parent", (("k", k),))
        if not np.all(parent == np.round(parent)):
            raise ValueError(f"{source}: field {field + '.parent'!r} must hold component indices (integers)")
        live = None if d.get("live") is None else f.array(d, "live", f"{field}.live", (("nt", nt),))
        if live is not None and not np.all(np.isfinite(live) & (live >= 0) & (live == np.round(live))):
            raise ValueError(f"{source}: field {field + '.live'!r} must hold component counts (integers >= 0)")
        return cls(
            weight=weight,
            mean=mean,
            cov=f.array(d, "cov", f"{field}.cov", (("k", k), ("nt", nt), ("n", n), ("n", n))),
            born=f.array(d, "born", f"{field}.born", (("k", k),)),
            parent=parent.astype(int),
            split_times=f.array(d, "split_times", f"{field}.split_times", (("splits", None),)),
            live=None if live is None else live.astype(int),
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
                                      comps.split_times[comps.split_times <= self.t[k - 1]],
                                      None if comps.live is None else comps.live[:k])
        M = None if self.M is None else self.M[:, :k]
        return Run(self.t[:k], self.mean[:k], self.cov[:k], inv, self.status, self.message, M, self.warning,
                   comps, self.meta)


def _multi_index(alpha, names: tuple[str, ...]) -> tuple[int, ...]:
    """`alpha` of `raw_moment` (n powers, or state name -> power) as n non-negative ints; a
    power that is not a whole number is an error, never truncated (`int(1.5)` would be 1)."""
    n = len(names)
    example = (f"raw_moment([{', '.join(['2'] + ['0'] * (n - 1))}]) or raw_moment({{{names[0]!r}: 2}})" if n
               else "raw_moment([])")
    if isinstance(alpha, Mapping):
        unknown = sorted(set(alpha) - set(names), key=str)
        if unknown:
            raise ValueError(f"raw_moment: unknown state names {unknown}; states: {list(names)}")
        items = [(nm, alpha.get(nm, 0)) for nm in names]
    elif isinstance(alpha, (str, bytes)) or not hasattr(alpha, "__len__") or np.ndim(alpha) != 1:
        raise TypeError(
            f"raw_moment: alpha must be {n} powers (one per state {list(names)}) or a mapping state name -> "
            f"power, got {alpha!r} ({type(alpha).__name__}); e.g. {example}"
        )
    else:
        if len(alpha) != n:
            raise ValueError(
                f"raw_moment: alpha must have {n} powers (one per state {list(names)}), got {len(alpha)}: "
                f"{list(alpha)!r}; e.g. {example}"
            )
        items = list(zip(names, alpha, strict=True))
    out = []
    for nm, a in items:
        if isinstance(a, (bool, np.bool_)) or not isinstance(a, (int, float, np.integer, np.floating)):
            raise TypeError(f"raw_moment: the power of {nm!r} must be a whole number >= 0, got {a!r} "
                            f"({type(a).__name__})")
        if not (math.isfinite(a) and float(a).is_integer() and a >= 0):
            raise ValueError(f"raw_moment: the power of {nm!r} must be a whole number >= 0, got {a!r}; "
                             f"E[X^alpha] is a moment of integer order")
        out.append(int(a))
    return tuple(out)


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
        TypeError
            If `alpha` is neither a sequence nor a mapping (a bare number: write `[2]` for
            $\mathbb{E}[X^2]$ of a one-state result), or a power is not a number.
        ValueError
            For unknown state names, a wrong length, negative powers or powers that are not
            whole numbers (`1.5`, `2.7`: never truncated), or a central moment this result
            does not carry (the message names the closure to propagate with).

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
        alpha = _multi_index(alpha, names)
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
        ValueError
            Naming the file and the field: text that is not JSON (a truncated file), a
            missing field (`t`, `mean`, `cov`, an invariant's `var`, ...) or an array of
            the wrong shape (a `mean` with fewer rows than `t` has times, mixture weights of
            another length than the components).
        """
        if isinstance(path_or_text, str) and path_or_text.lstrip().startswith("{"):
            text, source = path_or_text, f"{cls.__name__}.from_json(<JSON text>)"
        else:
            p = Path(path_or_text)
            if not p.is_file():
                what = "is a directory, not a file" if p.is_dir() else "does not exist"
                raise FileNotFoundError(f"{cls.__name__}.from_json: {str(p)!r} {what}; pass the path of a file "
                                        f"written by {cls.__name__}.to_json, or its JSON text")
            source = f"{cls.__name__}.from_json({str(p)!r})"
            try:
                text = p.read_text(encoding="utf-8")
            except UnicodeDecodeError:
                raise ValueError(f"{source}: the file is not UTF-8 text (an .npz file? read it with "
                                 f"{cls.__name__}.from_npz)") from None
        try:
            d = json.loads(text)
        except json.JSONDecodeError as exc:
            cut = "" if text.rstrip().endswith("}") else "; the text ends before the JSON closes: a truncated file?"
            raise ValueError(f"{source}: not valid JSON ({exc.msg}: line {exc.lineno} column {exc.colno}){cut}; "
                             f"pass a file written by {cls.__name__}.to_json") from None
        return cls.from_dict(d, source=source)

    @classmethod
    def from_npz(cls, path: str | Path):
        """A result from the `.npz` file that `to_npz` writes (arrays named by their place in
        `to_dict()`, e.g. `invariants:K:mean`; the rest as JSON text in `meta`).

        Raises
        ------
        FileNotFoundError
            Naming a file that does not exist (or is a directory).
        ValueError
            Naming the file and the field, as `from_json`.
        """
        d, source = read_npz(path, cls.__name__)
        return cls.from_dict(d, source=source)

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
        if path is not None:
            path = check_writable(path, what=f"{type(self).__name__}.to_json file")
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
        """Write an `.npz` file (atomically), read back by `from_npz`: the arrays of `to_dict()`
        named by their place in it, parts joined by `:` -- `t`, `mean`, `cov`,
        `invariants:<U>:mean`, `invariants:<U>:var`, `invariants:<U>:second_moment`,
        `invariants:<U>:<extra>`; the error estimate's `error:mean`, `error:cov`,
        `error:invariants:<U>:mean`, `error:invariants:<U>:var`; the mixture's
        `components:weight`, `components:mean`, ... -- and the rest (labels, status, message,
        meta, the estimate's estimator and scalars) as JSON text in the array `meta`. Since
        no part holds a `:`, no two fields share a name, whatever the invariants are called
        (an invariant `error` is `invariants:error:mean`)."""
        path = check_writable(path, what="Solution.to_npz file")
        d = self.to_dict()
        arrays = {"t": self.t, "mean": self.mean, "cov": self.cov}
        arrays.update(npz_arrays({"invariants": {k: {"mean": v.mean, "var": v.var, "second_moment": v.second_moment,
                                                        **v.extra} for k, v in self.invariants.items()}}))
        meta = {"state_names": d["state_names"], "status": d["status"], "message": d["message"], "meta": d["meta"]}
        if self.error is not None:
            e = self.error
            arrays.update(npz_arrays({"error": {"mean": e.mean, "cov": e.cov, "invariants": {
                k: {"mean": v.mean, "var": v.var} for k, v in e.invariants.items()}}}))
            meta["error"] = {k: v for k, v in d["error"].items() if k not in ("mean", "cov", "invariants")}
        if self.components is not None:
            arrays.update(npz_arrays({"components": {k: v for k, v in self.components.__dict__.items()
                                                     if v is not None}}))
        write_npz(path, arrays, meta)

    @classmethod
    def from_dict(cls, d: Mapping, *, source: str = "Solution.from_dict") -> Solution:
        """The solution of `to_dict()` (a JSON object or the fields of an npz file), every
        array checked against the shapes `t` and `mean` set.

        Raises
        ------
        ValueError
            Naming `source` and the field: a missing one (`t`, `mean`, `cov`, an invariant's
            `var`, ...), an array of another shape, an unknown status.
        """
        f = ResultFields(source)
        t, mean, cov, names = f.history(d)
        nt, n = mean.shape
        invariants = {
            name: InvariantMoments(v.pop("mean"), v.pop("var"), v.pop("second_moment"), v)
            for name, v in f.invariants(d, nt, ("mean", "var", "second_moment")).items()
        }
        error = d.get("error")
        components = d.get("components")
        return cls(
            t=t, mean=mean, cov=cov, invariants=invariants, state_names=names, status=f.status(d),
            message=str(d.get("message", "")),
            meta=f.mapping(d.get("meta", {}), "meta"),
            error=None if error is None else ErrorEstimate.from_dict(error, source=source, nt=nt, n=n),
            components=None if not components else MixtureComponents.from_dict(components, source=source, nt=nt,
                                                                                   n=n),
        )
