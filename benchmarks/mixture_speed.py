"""The Gaussian mixture's wall time with its defaults, against the 10^5-path Monte Carlo of the
same case in the same run (issue 22's speed target), and what its compiled probes buy.

Cases: the noisy oscillators and the rigid body at 10x Q of ``mixture_accuracy.py`` (same
parameters, grids and Monte Carlo steps). For each case and mode, a fresh model (no shared
caches between modes), a warm-up solve on the first output interval (the one-off compilation
and loading, timed and reported apart), then the timed solve over the whole grid:

* ``default``: ``closure=casmom.Mixture()`` with ``propagate``'s default ``Cvodes()``: the
  probes compiled where a C compiler is found, the components' right-hand side too up to
  ``COMPONENTS_COMPILED_MAX_INSTRUCTIONS`` (``casmom.mixture.compiled``: ``worth_compiling``,
  ``components_solver``);
* ``vm``: the same with no compiler visible to the mixture (everything in CasADi's virtual
  machine, what a machine without a compiler gets).

The baseline is ``casmom.monte_carlo`` with 10^5 paths at the case's ``dt`` (its own compiled
kernel: the fastest way this library offers to get the same moments), timed in the same
run. Each mode records its tests, split times and merges and its variances at the report
times, so that the modes can be compared: the same operations in C give the same numbers. It
also records the seconds spent inside CVODES (the components' integration between tests and
the flow probe of each test): the mixture's floor with the tests' Python and numpy at no cost.

    python benchmarks/mixture_speed.py
    python benchmarks/mixture_speed.py duffing --modes default
    python benchmarks/mixture_speed.py --casmom-from /path/to/old/checkout --modes default --tag old

``--casmom-from DIR`` imports casmom from another checkout (the ``default`` mode only: an older
tree has no switch to turn off): the before/after comparison of a change, in one run.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
import warnings
from unittest import mock

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))


def _args(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("cases", nargs="*", default=["duffing", "pendulum", "vanderpol", "rigid-body-q10"])
    ap.add_argument("--modes", nargs="*", default=["default", "vm"], choices=["default", "vm"])
    ap.add_argument("--samples", type=int, default=100_000)
    ap.add_argument("--seed", type=int, default=2026)
    ap.add_argument("--casmom-from", default=None, help="import casmom from this checkout instead")
    ap.add_argument("--tag", default="", help="appended to the result file's name")
    return ap.parse_args(argv)


def main(argv=None):
    a = _args(argv)
    if a.casmom_from:
        sys.path.insert(0, os.path.abspath(a.casmom_from))
    sys.path.insert(1 if a.casmom_from else 0, HERE)
    # a fresh compile cache: the warm-up's time is what a first solve of the model costs
    os.environ["CASMOM_CACHE_DIR"] = tempfile.mkdtemp(prefix="casmom-speed-")
    from _common import machine_info, write_result
    from mixture_accuracy import cases

    import casmom

    print(f"casmom from {os.path.dirname(casmom.__file__)}")
    specs = cases()
    results = []
    for name in a.cases:
        spec = specs[name]
        t = spec["t"]
        kw = dict(mean0=spec["mean0"], cov0=spec["cov0"])
        row = dict(case=name, modes={})
        for mode in a.modes:
            sde = spec["sde"]()  # a fresh model: nothing compiled or built by another mode
            with warnings.catch_warnings(), _mode(mode):
                warnings.simplefilter("ignore")
                t0 = time.perf_counter()
                casmom.propagate(sde, t[:2], **kw, closure=casmom.Mixture(), error_estimate=False)
                warm = time.perf_counter() - t0
                load0 = os.getloadavg()[0]
                with _Split() as split:
                    t0 = time.perf_counter()
                    m = casmom.propagate(sde, t, **kw, closure=casmom.Mixture(), error_estimate=False)
                    seconds = time.perf_counter() - t0
            mx = m.meta["mixture"]
            ks = [int(np.argmin(np.abs(t - tr))) for tr in spec["report"]]
            row["modes"][mode] = dict(
                seconds=seconds, warm_up_seconds=warm, tests=mx.get("tests"), splits=mx["splits"],
                merges=mx.get("merges"), variances=[np.diag(m.cov[k]).tolist() for k in ks],
                load=[load0, os.getloadavg()[0]], cvodes_seconds=split.seconds,
            )
        sde = spec["sde"]()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            casmom.monte_carlo(sde, t[:2], **kw, samples=1000, seed=a.seed, dt=spec["dt"])  # its compile
            t0 = time.perf_counter()
            casmom.monte_carlo(sde, t, **kw, samples=a.samples, seed=a.seed, dt=spec["dt"])
            row["mc_seconds"] = time.perf_counter() - t0
        _report(row)
        results.append(row)
    tag = "_".join(a.cases) + (f"_{a.tag}" if a.tag else "")
    write_result("mixture_speed_" + tag, {"results": results, "samples": a.samples, "machine": machine_info()})


class _Split:
    """The timed solve's seconds inside its CVODES calls: the components' (``_Mixture._advance``,
    one call per interval between tests and output times) and the flow probe's
    (``FlowProbe.images``, one call per test): the part of the mixture's time that stays however
    fast its Python and numpy become. Wrapped where a checkout has them (a wrapper costs about a
    microsecond a call)."""

    def __init__(self):
        self.seconds = {}
        self.patches = []

    def _timed(self, key, fn):
        seconds = self.seconds

        def timed(*args, **kwargs):
            t0 = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                seconds[key] = seconds.get(key, 0.0) + time.perf_counter() - t0

        return timed

    def __enter__(self):
        import casmom.mixture.nonlinearity as nl
        import casmom.mixture.propagate as mp

        for key, owner, name in (("components", getattr(mp, "_Mixture", None), "_advance"),
                                 ("flow_probe", getattr(nl, "FlowProbe", None), "images")):
            if owner is not None and hasattr(owner, name):
                p = mock.patch.object(owner, name, self._timed(key, getattr(owner, name)))
                p.start()
                self.patches.append(p)
        return self

    def __exit__(self, *exc):
        for p in self.patches:
            p.stop()


class _mode:
    """``vm``: the mixture finds no C compiler (its probes and components in the virtual machine)."""

    def __init__(self, mode: str):
        self.patch = None
        if mode == "vm":
            from casmom.codegen.compiler import CompilerNotFoundError

            def none():
                raise CompilerNotFoundError("benchmark: the virtual-machine mode")

            self.patch = mock.patch("casmom.mixture.compiled.find_compiler", none)

    def __enter__(self):
        if self.patch is not None:
            self.patch.start()

    def __exit__(self, *exc):
        if self.patch is not None:
            self.patch.stop()


def _report(row):
    mc = row["mc_seconds"]
    print(f"\n{row['case']}: Monte Carlo {mc:.2f} s")
    base = None
    for mode, r in row["modes"].items():
        same = ""
        if base is None:
            base = r
        else:
            v0, v1 = np.array(base["variances"]), np.array(r["variances"])
            diff = float(np.max(np.abs(v1 / v0 - 1)))
            counts = (r["tests"], r["splits"], r["merges"]) == (base["tests"], base["splits"], base["merges"])
            same = f"; same tests/splits/merges as the first mode: {counts}, variances within {diff:.1e}"
        cv = r.get("cvodes_seconds", {})
        if cv:
            inside = sum(cv.values())
            print(f"  {mode:8s} inside CVODES: components {cv.get('components', 0):.2f} s, flow probe "
                  f"{cv.get('flow_probe', 0):.2f} s: {inside / mc:.1f}x the Monte Carlo with nothing else")
        print(f"  {mode:8s} {r['seconds']:6.2f} s  ({r['seconds'] / mc:5.1f}x the Monte Carlo; warm-up "
              f"{r['warm_up_seconds']:.2f} s; {r['tests']} tests, {r['splits']} split times, {r['merges']} merges; "
              f"load {r['load'][0]:.2f} -> {r['load'][1]:.2f}){same}")


if __name__ == "__main__":
    main()
