r"""Agreement of a moment solution with Monte Carlo: z-scores, verdict, likely cause.

For every propagated output $q$ (state means, the upper triangle of the covariance,
each invariant's mean and variance) and every output time,

$$
z(t) = \frac{q_{\text{moment}}(t) - q_{\text{MC}}(t)}{\operatorname{se}_{\text{MC}}(t)}
$$

with $\operatorname{se}_{\text{MC}}$ the Monte Carlo standard error
([`casmom.montecarlo`][casmom.montecarlo]). If the moment solution were exact and the sampler
unbiased, each $z$ would be close to $\mathcal{N}(0, 1)$; the verdict at `level` is
`"agree"` when every $|z| \le$ `level`.

Where an output disagrees, the report names the likely cause:

- `"sampler"` -- the moment equation is exact
  (`solution.meta["equations"][q]["value_exact"]`), so the closure is not to blame: the
  time step's weak bias, too few paths, or a sampler bug;
- `"closure"` -- $|z|$ grows systematically with time with one sign (the closure's
  error accumulates along the trajectory);
- `"sampling"` -- excursions without that signature: chance, given how many
  comparisons are made (see `p_worst`), or a closure error too small to show a trend.
  The note says which: "no systematic trend" only when the rank correlation of $|z|$
  with time is at most `TREND_RHO` (0.5) in size; otherwise it names the trend and what
  of the closure's signature is missing (one sign, growth).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from .montecarlo.result import MonteCarloResult
from .solution import Solution

__all__ = ["validate", "ValidationReport", "Comparison", "format_table", "check_validation_samples",
           "MIN_VALIDATION_SAMPLES"]

Cause = Literal["sampler", "closure", "sampling"]

#: A rank correlation of |z| with time above this (in absolute value) is a trend: the report
#: never calls it "no systematic trend".
TREND_RHO = 0.5

#: The fewest Monte Carlo paths a comparison by z-scores accepts. A z-score divides by a
#: standard error estimated from the same N paths, so it follows Student's t with N - 1
#: degrees of freedom rather than N(0, 1): P(|z| > 4) is 1.9x the normal tail at N = 100,
#: 49x at N = 10 and 900x at N = 3 (a variance's standard error, from the fourth moment,
#: is worse: with 2 paths it can be ~0 and |z| reach 1e8). Below this, a disagreement would
#: blame the closure for the sampling.
MIN_VALIDATION_SAMPLES = 100


def check_validation_samples(samples: int, who: str) -> None:
    """Raise a `ValueError` naming `who` when `samples` Monte Carlo paths are fewer than
    `MIN_VALIDATION_SAMPLES`: z-scores from so few paths are not comparable to a
    normal level (see the constant). Called before any work by `validate`, the studies and
    the command line."""
    if isinstance(samples, bool) or not isinstance(samples, (int, np.integer)) or samples < MIN_VALIDATION_SAMPLES:
        raise ValueError(
            f"{who}: {samples!r} Monte Carlo paths are too few to validate moments against; use at least "
            f"{MIN_VALIDATION_SAMPLES} (e.g. 10000): each z-score divides by a standard error estimated from the "
            f"same paths, and below {MIN_VALIDATION_SAMPLES} that estimate is so uncertain that |z| > 4 is common "
            f"by chance (a Student t with N - 1 degrees of freedom, not a normal) and would be blamed on the closure"
        )


@dataclass(frozen=True)
class Comparison:
    r"""One output over time, moment solution against Monte Carlo.

    Parameters
    ----------
    name : str
        The output, as in `solution.meta["equations"]`: `mean[x]`, `cov[x,y]`, `U.mean`,
        `U.var`.
    moment, mc, se : numpy.ndarray (nt,)
        The moment value, the Monte Carlo estimate and its standard error.
    z : numpy.ndarray (nt,)
        $(\text{moment} - \text{mc}) / \text{se}$.
    worst : float
        $\max_t |z|$ ...
    worst_time : float
        ... reached at this time.
    passed : bool
        Every $|z| \le$ `level`.
    exact : bool or None
        Whether the moment equation is exact, from the solution's equation report (`None`
        if it has none).
    cause : {"sampler", "closure", "sampling"} or None
        The likely cause when it fails.
    note : str
        Why that cause.
    """

    name: str
    moment: np.ndarray
    mc: np.ndarray
    se: np.ndarray
    z: np.ndarray
    worst: float
    worst_time: float
    passed: bool
    exact: bool | None
    cause: Cause | None
    note: str = ""

    def to_dict(self) -> dict:
        return {
            "name": self.name, "z": self.z.tolist(), "moment": self.moment.tolist(), "mc": self.mc.tolist(),
            "se": self.se.tolist(), "worst": self.worst, "worst_time": self.worst_time, "passed": self.passed,
            "exact": self.exact, "cause": self.cause, "note": self.note,
        }


@dataclass(frozen=True)
class ValidationReport:
    r"""All comparisons of [`validate`][casmom.validate.validate].

    Parameters
    ----------
    t : numpy.ndarray (nt,)
        The common time grid.
    level : float
        The $|z|$ an agreement may reach.
    comparisons : tuple of Comparison
        One per output.
    verdict : {"agree", "disagree"}
    worst, worst_name, worst_time
        The largest $|z|$, of which output, when.
    n_tests : int
        The (output, time) pairs compared after `t[0]`.
    p_worst : float
        The Bonferroni bound $\min\big(1,\ n_{\text{tests}}\,P(|\mathcal{N}(0,1)| \ge
        \text{worst})\big)$ on the chance of a $|z|$ this large under perfect agreement (the
        $z$ are correlated in time, so it is conservative).
    meta : mapping
        Model, closure, samples, scheme, step, backend, seed.
    """

    t: np.ndarray
    level: float
    comparisons: tuple[Comparison, ...]
    verdict: Literal["agree", "disagree"]
    worst: float
    worst_name: str
    worst_time: float
    n_tests: int
    p_worst: float
    meta: Mapping[str, object] = field(default_factory=dict)

    @property
    def passed(self) -> bool:
        return self.verdict == "agree"

    @property
    def failures(self) -> tuple[Comparison, ...]:
        return tuple(c for c in self.comparisons if not c.passed)

    def __getitem__(self, name: str) -> Comparison:
        for c in self.comparisons:
            if c.name == name:
                return c
        raise KeyError(f"no comparison named {name!r}; have {[c.name for c in self.comparisons]}")

    def to_dict(self) -> dict:
        return {
            "t": self.t.tolist(), "level": self.level, "verdict": self.verdict, "worst": self.worst,
            "worst_name": self.worst_name, "worst_time": self.worst_time, "n_tests": self.n_tests,
            "p_worst": self.p_worst, "comparisons": [c.to_dict() for c in self.comparisons],
            "meta": dict(self.meta),
        }

    def format(self, times: Sequence[float] | None = None, *, n_times: int = 4) -> str:
        """A readable table: $z$ at a few times, the worst $|z|$ and when, exactness and the
        verdict per output, then the overall verdict and the notes of the failures.

        Parameters
        ----------
        times : sequence of float, optional
            The times to show (each the nearest grid time); default `n_times` spread over
            the grid.
        n_times : int
            How many times when `times` is not given.

        Returns
        -------
        str
        """
        idx = _chosen(self.t, times, n_times)
        headers = ["output", "exact"] + [f"z(t={self.t[k]:g})" for k in idx] + ["worst |z|", "at t", "verdict"]
        rows = []
        for c in self.comparisons:
            ex = "-" if c.exact is None else ("yes" if c.exact else "no")
            verdict = "ok" if c.passed else f"FAIL ({c.cause})"
            rows.append([c.name, ex] + [f"{c.z[k]:+.2f}" for k in idx] + [f"{c.worst:.2f}", f"{c.worst_time:g}", verdict])
        head = (
            f"{self.meta.get('model', 'model')}: closure {self.meta.get('closure', '?')} vs Monte Carlo "
            f"({self.meta.get('samples', '?')} paths, scheme {self.meta.get('scheme', '?')}, "
            f"dt {_number(self.meta.get('dt', '?'))}); level |z| <= {self.level:g}"
        )
        tail = (
            f"verdict: {self.verdict.upper()} -- worst |z| = {self.worst:.2f} ({self.worst_name} at t = "
            f"{self.worst_time:g}); {self.n_tests} comparisons, Bonferroni p = {self.p_worst:.2g}"
        )
        notes = [f"  {c.name}: {c.note}" for c in self.failures if c.note]
        return "\n".join([head, format_table(headers, rows), tail] + notes)


def format_table(headers: Sequence[str], rows: Sequence[Sequence[object]]) -> str:
    """Plain-text table with left-aligned first column and right-aligned others."""
    cells = [[str(h) for h in headers]] + [[str(v) for v in r] for r in rows]
    widths = [max(len(r[j]) for r in cells) for j in range(len(headers))]

    def line(r):
        return "  ".join(v.ljust(widths[j]) if j == 0 else v.rjust(widths[j]) for j, v in enumerate(r))

    sep = "  ".join("-" * w for w in widths)
    return "\n".join([line(cells[0]), sep] + [line(r) for r in cells[1:]])


def validate(solution: Solution, mc: MonteCarloResult, *, level: float = 4.0) -> ValidationReport:
    r"""Compare a moment solution with a Monte Carlo result on the same time grid:
    $z = (\text{moment} - \text{mc}) / \text{se}$ per output and time.

    Parameters
    ----------
    solution : Solution
        From [`propagate`][casmom.propagate.propagate].
    mc : MonteCarloResult
        From [`monte_carlo`][casmom.montecarlo.monte_carlo], on the same grid and states.
    level : float
        The verdict is `"agree"` when every $|z| \le$ `level`.

    Returns
    -------
    ValidationReport
        Outputs `mean[x]`, `cov[x,y]` (upper triangle), and `U.mean`, `U.var` for every
        invariant both carry: the equation names of `solution.meta["equations"]`.

    Raises
    ------
    TypeError
        If `solution` or `mc` is of another type.
    ValueError
        If the grids, the states or `level` do not fit, or `mc` has fewer than
        `MIN_VALIDATION_SAMPLES` paths (at some time).
    """
    if not isinstance(solution, Solution):
        raise TypeError(f"validate: solution must be a casmom.Solution (from casmom.propagate), got {type(solution).__name__}")
    if not isinstance(mc, MonteCarloResult):
        raise TypeError(f"validate: mc must be a MonteCarloResult (from casmom.monte_carlo), got {type(mc).__name__}")
    if isinstance(level, bool) or not isinstance(level, (int, float)) or not np.isfinite(level) or level <= 0:
        raise ValueError(f"validate: level must be a positive number of standard errors (e.g. 4.0), got {level!r}")
    # the paths that reach every output time: those the standard errors come from
    used = int(np.min(mc.count)) if np.size(mc.count) else mc.samples
    check_validation_samples(min(int(mc.samples), used), "validate")
    t = np.asarray(solution.t, float)
    if t.shape != mc.t.shape or not np.allclose(t, mc.t, rtol=1e-9, atol=1e-12 * max(1.0, float(np.abs(t).max()))):
        raise ValueError(
            f"validate: the solution's time grid ({t.size} times, {t[0]:g}..{t[-1]:g}) differs from the Monte "
            f"Carlo grid ({mc.t.size} times, {mc.t[0]:g}..{mc.t[-1]:g}); run both on the same t"
        )
    if tuple(solution.state_names) != tuple(mc.state_names):
        raise ValueError(
            f"validate: state names differ: solution {list(solution.state_names)} vs Monte Carlo "
            f"{list(mc.state_names)}; compare runs of the same model"
        )
    eqs = dict(solution.meta.get("equations", {}) or {})
    names = list(solution.state_names)
    n = len(names)
    series = [(f"mean[{names[i]}]", solution.mean[:, i], mc.mean[:, i], mc.mean_se[:, i]) for i in range(n)]
    series += [
        (f"cov[{names[i]},{names[j]}]", solution.cov[:, i, j], mc.cov[:, i, j], mc.cov_se[:, i, j])
        for j in range(n) for i in range(j + 1)
    ]
    for u, inv in solution.invariants.items():
        if u in mc.invariants:
            s = mc.invariants[u]
            series += [(f"{u}.mean", inv.mean, s.mean, s.mean_se), (f"{u}.var", inv.var, s.var, s.var_se)]
    comps = tuple(_compare(nm, q, e, se, t, level, eqs.get(nm, {}).get("value_exact")) for nm, q, e, se in series)
    worst = max(comps, key=lambda c: c.worst)
    n_tests = len(comps) * max(t.size - 1, 1)
    p_worst = float(min(1.0, n_tests * math.erfc(worst.worst / math.sqrt(2.0)))) if np.isfinite(worst.worst) else 0.0
    meta = {
        "model": solution.meta.get("model", mc.meta.get("model")),
        "closure": _closure_name(solution.meta.get("closure")),
        "samples": mc.samples, "scheme": mc.meta.get("scheme"), "dt": mc.meta.get("dt"),
        "backend": mc.meta.get("backend"), "seed": mc.meta.get("seed"),
        "missing_invariants": sorted(set(solution.invariants) ^ set(mc.invariants)),
    }
    verdict = "agree" if all(c.passed for c in comps) else "disagree"
    return ValidationReport(t, float(level), comps, verdict, worst.worst, worst.name, worst.worst_time,
                            n_tests, p_worst, meta)


def _closure_name(c) -> str:
    if isinstance(c, Mapping):
        return str(c.get("spec", c.get("name", c)))
    return "?" if c is None else str(c)


def _compare(name, q, e, se, t, level, exact) -> Comparison:
    q, e, se = (np.asarray(a, float) for a in (q, e, se))
    diff = q - e
    scale = np.maximum(np.abs(q), np.abs(e))
    with np.errstate(divide="ignore", invalid="ignore"):
        z = diff / se
    # A zero standard error (a deterministic entry): equal values agree, others are infinitely off.
    zero = ~(se > 0)
    dz = diff[zero]
    zz = np.where(dz < 0, -np.inf, np.inf)
    zz[np.abs(dz) <= 1e-12 * np.maximum(scale[zero], 1e-300)] = 0.0
    z[zero] = zz
    z[~np.isfinite(q) | ~np.isfinite(e)] = np.inf
    az = np.abs(z)
    k = int(np.argmax(az))
    passed = bool(np.all(az <= level))
    cause, note = (None, "") if passed else _cause(z, t, level, exact)
    return Comparison(name, q, e, se, z, float(az[k]), float(t[k]), passed,
                      None if exact is None else bool(exact), cause, note)


def _cause(z, t, level, exact) -> tuple[Cause, str]:
    if exact:
        return "sampler", (
            "the moment equation is exact, so the closure is not the cause: suspect the Monte Carlo "
            "(weak bias of the time step -- try a smaller dt --, too few paths, or a sampler bug)"
        )
    finite = np.isfinite(z)
    zz = np.where(finite, z, np.sign(z) * 1e6)
    third = max(1, zz.size // 3)
    early, late = np.abs(zz[:third]).mean(), np.abs(zz[-third:]).mean()
    bad = np.abs(zz) > level
    same_sign = bad.any() and abs(np.sign(zz[bad]).mean()) >= 0.8
    rho = _rank_correlation(t, np.abs(zz))
    zmax = float(np.max(np.abs(zz)))
    # Chance of so large a |z| among this output's comparisons if only sampling were at work
    # (Bonferroni): below 1e-6 no trend is needed to clear the sampling.
    p_chance = min(1.0, zz.size * math.erfc(min(zmax, 38.0) / math.sqrt(2.0)))
    if p_chance < 1e-6 and not (same_sign and late > 2.0 * max(early, 0.5) and rho > TREND_RHO):
        return "closure", (
            f"|z| reaches {zmax:.1f}, beyond sampling noise for {zz.size} comparisons "
            f"(chance {'p < 1e-300' if p_chance < 1e-300 else f'p = {p_chance:.1g}'}), "
            f"and the equation is not exact: the closure is the likely cause (or a biased sampler: check dt)"
        )
    if same_sign and late > 2.0 * max(early, 0.5) and rho > TREND_RHO:
        return "closure", (
            f"|z| grows with time (rank correlation {rho:.2f}, mean |z| {early:.1f} -> {late:.1f}) with one "
            f"sign: the closure's error accumulates"
        )
    if abs(rho) <= TREND_RHO:
        return "sampling", (
            f"no systematic trend (rank correlation {rho:.2f}): likely sampling fluctuation across many "
            f"comparisons, or a small closure error; rerun with more paths to tell"
        )
    # A trend in |z| without the rest of the closure signature: say what is seen, not "no trend".
    missing = [why for ok, why in ((rho > 0, "|z| falls with time"),
                                   (same_sign, "the large z change sign"),
                                   (late > 2.0 * max(early, 0.5), f"mean |z| only goes {early:.1f} -> {late:.1f}"))
               if not ok]
    return "sampling", (
        f"|z| trends with time (rank correlation {rho:.2f}) but {', '.join(missing)}: not the signature of an "
        f"accumulating closure error; likely sampling fluctuation or a small closure error; rerun with more "
        f"paths to tell"
    )


def _rank_correlation(a: np.ndarray, b: np.ndarray) -> float:
    """Spearman's rho without ties correction (enough for a trend flag)."""
    if a.size < 3:
        return 0.0
    ra = np.argsort(np.argsort(a)).astype(float)
    rb = np.argsort(np.argsort(b)).astype(float)
    ra -= ra.mean()
    rb -= rb.mean()
    den = np.sqrt((ra**2).sum() * (rb**2).sum())
    return float((ra * rb).sum() / den) if den > 0 else 0.0


def _number(v) -> str:
    """A float as 6 significant digits (`0.05`, not the `0.050000000000000044` of
    interval / steps); anything else as it is."""
    return f"{v:.6g}" if isinstance(v, (float, np.floating)) else str(v)


def _chosen(t: np.ndarray, times, n_times: int) -> list[int]:
    if times is None:
        return sorted({int(round(v)) for v in np.linspace(0, t.size - 1, min(n_times, t.size))})
    return [int(np.argmin(np.abs(t - float(v)))) for v in times]
