"""The documentation cannot rot: every ``python`` block of docs/*.md and README.md runs, and
the site builds in MkDocs' strict mode (when MkDocs is installed: the ``docs`` extra).

A block is exempt only when its first line says why, as ``# not run: <reason>``.
Blocks of one file run in order in one fresh namespace (a page's later blocks may use its
earlier ones), in a temporary working directory, with matplotlib's Agg backend.
"""

from __future__ import annotations

import importlib.util
import json
import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PAGES = sorted(ROOT.glob("docs/*.md")) + [ROOT / "README.md"]
NOT_RUN = re.compile(r"^\s*#\s*not run:\s*(?P<reason>\S.*)$")
FENCE_OPEN = re.compile(r"^(?P<indent> {0,3})(?P<fence>`{3,}|~{3,})\s*(?P<info>[^`]*)$")

#: page -> why its blocks are known not to run yet; the test is a strict xfail, so it fails
#: (and the entry must go) as soon as the page's blocks all run.
KNOWN_BROKEN: dict[str, str] = {}


def python_blocks(path: Path) -> list[tuple[int, str]]:
    """``(line of the first code line, code)`` of every fenced block whose info string is
    ``python`` (or ``py``), in order. Fences follow CommonMark: up to 3 spaces of indent, 3+
    backticks or tildes, closed by a fence of the same character at least as long."""
    lines = path.read_text(encoding="utf-8").splitlines()
    blocks, i = [], 0
    while i < len(lines):
        m = FENCE_OPEN.match(lines[i])
        if not m:
            i += 1
            continue
        fence, lang = m["fence"], (m["info"].split() or [""])[0].lower()
        close = re.compile(rf"^ {{0,3}}{re.escape(fence[0])}{{{len(fence)},}}\s*$")
        j = i + 1
        while j < len(lines) and not close.match(lines[j]):
            j += 1
        if j == len(lines):
            raise ValueError(f"{path.name}:{i + 1}: code fence {fence!r} is never closed")
        if lang in ("python", "py"):
            indent = len(m["indent"])
            body = [ln[indent:] if ln[:indent].strip() == "" else ln for ln in lines[i + 1 : j]]
            blocks.append((i + 2, "\n".join(body)))
        i = j + 1
    return blocks


def exemption(code: str) -> str | None:
    first = next((ln for ln in code.splitlines() if ln.strip()), "")
    m = NOT_RUN.match(first)
    return m["reason"] if m else None


def test_block_extraction_finds_every_python_fence(tmp_path):
    """The extractor is what the other tests stand on: it must see every block (a missed
    block would be a snippet nobody runs), in order, with the right line numbers."""
    page = tmp_path / "page.md"
    page.write_text(
        "text\n```python\na = 1\n```\n\n```bash\nnot python\n```\n"
        "````python\nb = a + 1\n```\nstill b's block\n````\n"
        "  ```py\n  c = b\n  ```\n```python\n# not run: needs a cluster\nd = 1\n```\n"
    )
    blocks = python_blocks(page)
    assert [ln for ln, _ in blocks] == [3, 10, 15, 18]
    assert blocks[0][1] == "a = 1"
    assert blocks[1][1] == "b = a + 1\n```\nstill b's block"
    assert blocks[2][1] == "c = b"
    assert [exemption(code) for _, code in blocks] == [None, None, None, "needs a cluster"]
    # and on the real pages: as many blocks as opening ```python fences
    for path in PAGES:
        text = path.read_text(encoding="utf-8")
        n = len(re.findall(r"^ {0,3}(?:`{3,}|~{3,})\s*(?:python|py)\s*$", text, flags=re.M))
        assert len(python_blocks(path)) == n, path.name


def test_exemptions_are_rare_and_give_a_reason():
    exempt = [(p.name, ln) for p in PAGES for ln, code in python_blocks(p) if exemption(code) is not None]
    total = sum(len(python_blocks(p)) for p in PAGES)
    marked = [
        (p.name, ln)
        for p in PAGES
        for ln, code in python_blocks(p)
        if re.match(r"^\s*#\s*not run\b", code.lstrip("\n")) and exemption(code) is None
    ]
    assert not marked, f"'# not run' without a reason after the colon: {marked}"
    assert len(exempt) <= max(1, total // 10), f"{len(exempt)} of {total} blocks exempt: {exempt}"


def _run_page(path: Path, tmp_path: Path, monkeypatch) -> None:
    import matplotlib

    matplotlib.use("Agg")
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("MPLBACKEND", "Agg")
    namespace: dict = {"__name__": "__main__"}
    blocks = python_blocks(path)
    for line, code in blocks:
        if exemption(code) is not None:
            continue
        # pad so that tracebacks give the line number in the Markdown file
        compiled = compile("\n" * (line - 1) + code, str(path), "exec")
        exec(compiled, namespace)
    import matplotlib.pyplot as plt

    plt.close("all")


@pytest.mark.parametrize("page", [p.name for p in PAGES if python_blocks(p)])
def test_snippets_run(page, tmp_path, monkeypatch):
    path = ROOT / ("README.md" if page == "README.md" else f"docs/{page}")
    if page in KNOWN_BROKEN:
        try:
            _run_page(path, tmp_path, monkeypatch)
        except Exception as exc:  # the known breakage: record it, fail if it ever goes away
            pytest.xfail(f"{KNOWN_BROKEN[page]} ({type(exc).__name__}: {exc})")
        pytest.fail(f"{page} runs now: remove it from KNOWN_BROKEN in tests/test_docs.py")
    _run_page(path, tmp_path, monkeypatch)


def test_getting_started_has_the_readme_commands():
    """The site's first page repeats the README's two set-up commands word for word."""
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    commands = re.findall(r"^```bash\n(.*?)\n```$", readme, flags=re.M | re.S)
    assert len(commands) >= 2, "the README's two ```bash commands were not found"
    page = (ROOT / "docs" / "getting_started.md").read_text(encoding="utf-8")
    for cmd in commands[:2]:
        assert f"```bash\n{cmd}\n```" in page, cmd


def test_api_reference_lists_every_public_name():
    """Every name that ``import casmom`` exposes (not modules) is linked from the API index;
    the strict build then checks each link resolves to a documented object."""
    import types

    import casmom

    index = (ROOT / "docs" / "api" / "index.md").read_text(encoding="utf-8")
    public = [
        n
        for n in vars(casmom)
        if not n.startswith("_") and n != "annotations" and not isinstance(getattr(casmom, n), types.ModuleType)
    ]
    missing = [n for n in public if f"[`casmom.{n}`]" not in index]
    assert public and not missing, f"not in docs/api/index.md: {missing}"


def test_benchmarks_page_shows_the_summary():
    """docs/benchmarks.md holds exactly the table benchmarks/run.py renders from
    benchmarks/results/summary.json (so the page is the latest generated table)."""
    summary_path = ROOT / "benchmarks" / "results" / "summary.json"
    if not summary_path.exists():
        pytest.skip("benchmarks/results/summary.json not generated yet (python benchmarks/run.py --quick)")
    spec = importlib.util.spec_from_file_location("bench_run", ROOT / "benchmarks" / "run.py")
    run = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(run)
    page = (ROOT / "docs" / "benchmarks.md").read_text(encoding="utf-8")
    inside = page.split(run.BEGIN, 1)[1].split(run.END, 1)[0].strip()
    summary = json.loads(summary_path.read_text())
    assert inside == run.markdown(summary).strip()
    assert {r["benchmark"] for r in summary["rows"]} == set(run.BENCHMARKS)
    assert {p.stem.removeprefix("bench_") for p in (ROOT / "benchmarks").glob("bench_*.py")} == set(run.BENCHMARKS)


def _have(*modules: str) -> str | None:
    for mod in modules:
        try:
            if importlib.util.find_spec(mod) is None:
                return mod
        except ModuleNotFoundError:  # a dotted name whose parent package is absent
            return mod
    return None


def test_mkdocs_build_strict(tmp_path):
    """``mkdocs build --strict`` (a warning fails it): broken links between pages, pages
    missing from the navigation, docstrings mkdocstrings cannot parse, unresolved API links."""
    absent = _have("mkdocs", "material", "mkdocstrings", "mkdocstrings_handlers.python")
    if absent:
        pytest.skip(
            f"{absent} is not installed: the docs build needs the docs extra (python -m pip install -e '.[docs]')"
        )
    site = tmp_path / "site"
    t0 = time.perf_counter()
    proc = subprocess.run(
        [sys.executable, "-m", "mkdocs", "build", "--strict", "-f", str(ROOT / "mkdocs.yml"), "-d", str(site)],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=300,
        env={**os.environ, "NO_MKDOCS_2_WARNING": "1", "MPLBACKEND": "Agg"},
    )
    took = time.perf_counter() - t0
    log = proc.stdout + proc.stderr
    assert proc.returncode == 0, f"mkdocs build --strict failed after {took:.1f} s:\n{log[-5000:]}"
    for page in ["index.html", "getting_started/index.html", "api/propagate/index.html", "benchmarks/index.html"]:
        assert (site / page).is_file(), page
    # the API pages really were generated from the docstrings
    html = (site / "api" / "propagate" / "index.html").read_text(encoding="utf-8")
    assert 'id="casmom.propagate.propagate"' in html and "Integrate the moment ODE" in html
    shutil.rmtree(site, ignore_errors=True)
