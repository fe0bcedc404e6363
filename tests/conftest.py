import os
import sys
from pathlib import Path

import matplotlib
import pytest
from hypothesis import settings

# Figures in tests are written to files, never shown.
matplotlib.use("Agg")

# Shared reference solutions (tests/exact.py) import under any pytest import mode.
sys.path.insert(0, str(Path(__file__).resolve().parent))

# Property tests draw the same examples on every CI run, and keep no database there.
settings.register_profile("ci", derandomize=True, database=None, deadline=None)
if os.environ.get("CI"):
    settings.load_profile("ci")


@pytest.fixture(scope="session", autouse=True)
def _private_compile_cache(tmp_path_factory):
    """Compiled kernels go to a per-session folder, not the user's ~/.cache (subprocesses
    started by the tests inherit it through the environment)."""
    old = os.environ.get("CASMOM_CACHE_DIR")
    os.environ["CASMOM_CACHE_DIR"] = str(tmp_path_factory.mktemp("casmom-cache"))
    yield
    if old is None:
        os.environ.pop("CASMOM_CACHE_DIR", None)
    else:
        os.environ["CASMOM_CACHE_DIR"] = old


#: The slow part of the suite -- what compiles C, runs a Monte Carlo or an SSA, or starts a
#: subprocess, a process pool, a Dask cluster or a browser -- marked `slow` here in one place, so
#: that `python -m pytest -m "not slow"` is the quick run (README).  Whole modules, then test names
#: containing one of the words.
SLOW_MODULES = {
    "test_browser.py", "test_examples.py", "test_docs.py", "test_montecarlo.py", "test_codegen.py",
    "test_paper_rigid_body.py", "test_validate.py",
}
SLOW_WORDS = (
    "monte_carlo", "montecarlo", "dask", "process", "compiled", "compile", "paper_runs", "ssa", "cle_", "killed",
    "subprocess", "scheduler", "study", "against_mc", "sampled", "mixture_runs", "validate_prints",
    "mixture_in_coordinates",  # a mixture test on the two-body elements: seconds per test (docs/mixture.md)
)


def pytest_collection_modifyitems(config, items):
    for item in items:
        name = item.nodeid.split("::", 1)[-1].lower()
        if item.path.name in SLOW_MODULES or any(w in name for w in SLOW_WORDS):
            item.add_marker(pytest.mark.slow)
