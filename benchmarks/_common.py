"""Tiny shared helpers for the benchmarks: timing, machine description, JSON output.

Kept deliberately small and stable so every benchmark file can import it::

    from _common import timeit_best, machine_info, write_result

(run benchmarks as scripts from the ``benchmarks/`` directory, or with
``python benchmarks/<file>.py`` from the project root: the script's own directory
is then first on ``sys.path``).
"""

from __future__ import annotations

import json
import os
import platform
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

RESULTS_DIR = Path(__file__).resolve().parent / "results"


def timeit_best(fn: Callable[[], Any], repeat: int = 5, number: int = 1) -> float:
    """Best-of-``repeat`` wall time of ``number`` calls to ``fn``, in seconds per call.

    The minimum over repeats is the least noisy estimate of the intrinsic cost on a
    shared machine (other processes only ever add time).
    """
    if repeat < 1 or number < 1:
        raise ValueError(f"repeat and number must be >= 1, got repeat={repeat!r}, number={number!r}")
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        for _ in range(number):
            fn()
        best = min(best, (time.perf_counter() - t0) / number)
    return best


def machine_info() -> dict:
    """Python, platform, CPU count and library versions, for the result files."""
    info: dict[str, Any] = {
        "python": platform.python_version(),
        "platform": platform.platform(),
        "machine": platform.machine(),
        "processor": platform.processor(),
        "cpu_count": os.cpu_count(),
        "time": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    }
    for mod in ("numpy", "scipy", "casadi"):
        try:
            info[mod] = __import__(mod).__version__
        except Exception:  # an absent library is recorded, not fatal
            info[mod] = None
    return info


def write_result(name: str, result: dict) -> Path:
    """Write ``result`` (plus ``machine_info()`` under ``"machine"``) to results/<name>.json."""
    RESULTS_DIR.mkdir(parents=True, exist_ok=True)
    path = RESULTS_DIR / f"{name}.json"
    payload = dict(result)
    payload.setdefault("machine", machine_info())
    path.write_text(json.dumps(payload, indent=2, sort_keys=True, default=float) + "\n")
    return path
