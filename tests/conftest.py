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
