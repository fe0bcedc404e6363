"""The documentation cannot rot: every ``python`` block of docs/*.md and README.md runs, what
it prints is what the page shows under it, and the site builds in MkDocs' strict mode (when
MkDocs is installed: the ``docs`` extra).

A block is exempt only when its first line says why, as ``# not run: <reason>``.
Blocks of one file run in order in one fresh namespace (a page's later blocks may use its
earlier ones), in a temporary working directory, with matplotlib's Agg backend.

Expected output.  A block that prints is followed by its output, in a fence whose info string
is ``text title="Output"`` (the site shows it under the code, captioned "Output"), and the
printed text must match it (:func:`output_mismatch`): words and integers exactly, decimals to
two units of their last printed digit (a rounding flip, not a changed result), runs of spaces
as one, and ``...`` standing for any text (a timing, lines left out).
"""

from __future__ import annotations

import contextlib
import importlib.util
import io
import json
import os
import re
import shlex
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

from casmom import ClosureErrorWarning

ROOT = Path(__file__).resolve().parents[1]
PAGES = sorted(ROOT.glob("docs/*.md")) + [ROOT / "README.md"]
NOT_RUN = re.compile(r"^\s*#\s*not run:\s*(?P<reason>\S.*)$")
FENCE_OPEN = re.compile(r"^(?P<indent> {0,3})(?P<fence>`{3,}|~{3,})\s*(?P<info>[^`]*)$")
OUTPUT_INFO = re.compile(r'^text\s+title="Output"\s*$')

#: pages whose printing blocks need not show their output yet, and why (their blocks still
#: run, and an output they do show is still compared)
OUTPUT_NOT_REQUIRED: dict[str, str] = {}

#: pages whose example is a closure casmom warns about (its estimate above the threshold): the
#: warning is part of what the page shows, so it must come, and nothing else is silenced
EXPECTED_WARNINGS: dict[str, str] = {
    "README.md": "the estimated error of the 'gaussian' closure",
    "montecarlo.md": "the estimated error of the 'gaussian' closure",
    "rigid_body.md": "the estimated error of the 'gaussian' closure",
    "mixture.md": "the estimated error of the 'gaussian' closure",
}

#: page -> why its blocks are known not to run yet; the test is a strict xfail, so it fails
#: (and the entry must go) as soon as the page's blocks all run.
KNOWN_BROKEN: dict[str, str] = {}


def python_blocks(path: Path) -> list[tuple[int, str]]:
    """``(line of the first code line, code)`` of every fenced block whose info string is
    ``python`` (or ``py``), in order. Fences follow CommonMark: up to 3 spaces of indent, 3+
    backticks or tildes, closed by a fence of the same character at least as long."""
    return [(line, code) for line, info, code in fenced_blocks(path) if (info.split() or [""])[0].lower() in
            ("python", "py")]


def output_blocks(path: Path) -> dict[int, tuple[int, str]]:
    """For each fenced block directly followed (blank lines aside) by an ``Output`` block: its
    first code line -> ``(first line of the output, expected output)``."""
    lines = path.read_text(encoding="utf-8").splitlines()
    blocks = fenced_blocks(path)
    out = {}
    for (line, _, code), (nline, ninfo, ncode) in zip(blocks, blocks[1:], strict=False):
        end = line + len(code.splitlines())  # the closing fence of the first block (1-based)
        between = lines[end : nline - 2]
        if OUTPUT_INFO.match(ninfo.strip()) and not any(ln.strip() for ln in between):
            out[line] = (nline, ncode)
    return out


def fenced_blocks(path: Path) -> list[tuple[int, str, str]]:
    """``(line of the first code line, info string, code)`` of every fenced block, in order."""
    lines = path.read_text(encoding="utf-8").splitlines()
    blocks, i = [], 0
    while i < len(lines):
        m = FENCE_OPEN.match(lines[i])
        if not m:
            i += 1
            continue
        fence = m["fence"]
        close = re.compile(rf"^ {{0,3}}{re.escape(fence[0])}{{{len(fence)},}}\s*$")
        j = i + 1
        while j < len(lines) and not close.match(lines[j]):
            j += 1
        if j == len(lines):
            raise ValueError(f"{path.name}:{i + 1}: code fence {fence!r} is never closed")
        indent = len(m["indent"])
        body = [ln[indent:] if ln[:indent].strip() == "" else ln for ln in lines[i + 1 : j]]
        blocks.append((i + 2, m["info"].strip(), "\n".join(body)))
        i = j + 1
    return blocks


_NUMBER = re.compile(r"[-+]?(?:\d+\.\d*|\.\d+|\d+)(?:[eE][-+]?\d+)?")


def output_mismatch(expected: str, actual: str) -> str | None:
    """``None`` when ``actual`` (printed) matches ``expected`` (shown), else what differs.

    Words and integers must be equal; a decimal number (a point or an exponent) may differ by
    two units of its last shown digit; a run of spaces or tabs matches any other; ``...``
    matches any text, across lines.  Blank lines at either end and trailing spaces are ignored.
    """

    def clean(text: str) -> str:
        return "\n".join(ln.rstrip() for ln in text.strip("\n").splitlines()).strip("\n")

    expected, actual = clean(expected), clean(actual)
    pattern, numbers = [], []
    for piece in re.split(r"(\.\.\.)", expected):
        if piece == "...":
            pattern.append(r"[\s\S]*?")
            continue
        pos = 0
        for m in _NUMBER.finditer(piece):
            pattern.append(_text_pattern(piece[pos : m.start()]))
            pattern.append(f"({_NUMBER.pattern})")
            numbers.append(m.group())
            pos = m.end()
        pattern.append(_text_pattern(piece[pos:]))
    match = re.fullmatch("".join(pattern), actual)
    if match is None:
        return f"the printed text does not read as the page shows:\n--- shown\n{expected}\n--- printed\n{actual}"
    for shown, got in zip(numbers, match.groups(), strict=True):
        if not _close(shown, got):
            return f"{got} printed where the page shows {shown}:\n--- printed\n{actual}"
    return None


def _text_pattern(text: str) -> str:
    return "".join(r"[ \t]+" if part.isspace() and "\n" not in part else re.escape(part)
                   for part in re.split(r"([ \t]+)", text) if part)


def _close(shown: str, got: str) -> bool:
    if not re.search(r"[.eE]", shown):  # an integer: a count, a seed, an index
        return shown.lstrip("+") == got.lstrip("+")
    mantissa, _, exponent = shown.lower().partition("e")
    decimals = len(mantissa.split(".")[1]) if "." in mantissa else 0
    unit = 10.0 ** (int(exponent or 0) - decimals)
    return abs(float(shown) - float(got)) <= 2 * unit + 1e-12 * abs(float(shown))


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
    assert output_blocks(page) == {}
    page.write_text("```python\nprint(1)\n```\n\n```text title=\"Output\"\n1\n```\n```python\nx = 1\n```\n")
    assert output_blocks(page) == {2: (6, "1")}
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


def test_output_comparison_can_fail():
    """The comparison of printed text with the page (what the snippet tests stand on)."""
    shown = "K.mean exact: True  0.0250\nworst 18.6 % (cov[w2,w2] at t = 99.9); 13000 comparisons\n..."
    assert output_mismatch(shown, "K.mean exact:   True  0.0251\nworst 18.6 % (cov[w2,w2] at t = 99.9); "
                                  "13000 comparisons\nwrote x\nwrote y\n") is None
    assert "0.0253 printed where the page shows 0.0250" in output_mismatch(shown, shown.replace("0.0250", "0.0253"))
    assert output_mismatch(shown, shown.replace("13000", "13001")) is not None  # integers exactly
    assert output_mismatch(shown, shown.replace("True", "False")) is not None  # words exactly
    assert output_mismatch(shown, shown.replace("w2,w2", "w2,w3")) is not None  # digits inside names too
    assert output_mismatch("1.5e-31", "1.6e-31") is None and output_mismatch("1.5e-31", "1.9e-31") is not None
    assert output_mismatch("a\n...\nz", "a\nb\nc\nz") is None and output_mismatch("a\nz", "a\nb\nz") is not None


def _run_page(path: Path, tmp_path: Path, monkeypatch) -> list[tuple[int, str]]:
    """Run the page's blocks; ``(line, what it printed)`` of each block that ran."""
    import matplotlib

    matplotlib.use("Agg")
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("MPLBACKEND", "Agg")
    namespace: dict = {"__name__": "__main__"}
    blocks = python_blocks(path)
    printed = []
    for line, code in blocks:
        if exemption(code) is not None:
            continue
        # pad so that tracebacks give the line number in the Markdown file
        compiled = compile("\n" * (line - 1) + code, str(path), "exec")
        out = io.StringIO()
        with contextlib.redirect_stdout(out):
            exec(compiled, namespace)
        printed.append((line, out.getvalue()))
    import matplotlib.pyplot as plt

    plt.close("all")
    return printed


@pytest.mark.parametrize("page", [p.name for p in PAGES if python_blocks(p)])
def test_snippets_run(page, tmp_path, monkeypatch):
    path = ROOT / ("README.md" if page == "README.md" else f"docs/{page}")
    if page in KNOWN_BROKEN:
        try:
            _run_page(path, tmp_path, monkeypatch)
        except Exception as exc:  # the known breakage: record it, fail if it ever goes away
            pytest.xfail(f"{KNOWN_BROKEN[page]} ({type(exc).__name__}: {exc})")
        pytest.fail(f"{page} runs now: remove it from KNOWN_BROKEN in tests/test_docs.py")
    if page in EXPECTED_WARNINGS:
        with pytest.warns(ClosureErrorWarning, match=re.escape(EXPECTED_WARNINGS[page])):
            printed = _run_page(path, tmp_path, monkeypatch)
    else:
        printed = _run_page(path, tmp_path, monkeypatch)
    shown = output_blocks(path)
    problems = []
    for line, text in printed:
        if line in shown:
            why = output_mismatch(shown[line][1], text)
            if why:
                problems.append(f"{page}:{shown[line][0]}: the output under the block at line {line}: {why}")
        elif text.strip() and page not in OUTPUT_NOT_REQUIRED:
            problems.append(f"{page}:{line}: the block prints but the page shows no output under it (add a "
                            f'```text title="Output" block):\n{text}')
    assert not problems, "\n\n".join(problems)


def _command_outputs() -> list[tuple[str, int, str, str]]:
    """``(page, line, command, shown output)`` of every ``bash`` block ending in a ``casmom``
    command and followed by an ``Output`` block."""
    found = []
    for path in PAGES:
        shown = output_blocks(path)
        for line, info, code in fenced_blocks(path):
            if info.split()[:1] == ["bash"] and line in shown:
                command = code.split("&&")[-1].strip()
                assert command.startswith("casmom "), f"{path.name}:{line}: an Output block under {command!r}"
                found.append((path.name, line, command, shown[line][1]))
    return found


@pytest.mark.slow
@pytest.mark.parametrize("page, line, command, shown", _command_outputs(),
                         ids=[f"{p}:{ln}" for p, ln, _, _ in _command_outputs()])
def test_commands_print_what_the_page_shows(page, line, command, shown, tmp_path):
    """The numbers a page quotes beside a command are what the command prints (its output
    folder here a temporary one, no progress bar)."""
    argv = shlex.split(command)[1:]
    if "--out" in argv:
        argv[argv.index("--out") + 1] = str(tmp_path / "out")
    proc = subprocess.run([sys.executable, "-m", "casmom", *argv, "--quiet"], cwd=tmp_path, capture_output=True,
                          text=True, timeout=600, env={**os.environ, "MPLBACKEND": "Agg"})
    assert proc.returncode == 0, proc.stderr[-3000:]
    why = output_mismatch(shown, proc.stdout)
    assert why is None, f"{page}:{line} ({command}): {why}"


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
