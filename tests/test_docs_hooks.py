"""The two documentation hooks (docs/hooks/): the reStructuredText-to-Markdown griffe
extension and the hook that serves casmom's KaTeX with the site."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _load(name: str):
    pytest.importorskip("griffe" if name == "rst_roles" else "mkdocs")
    spec = importlib.util.spec_from_file_location(name, ROOT / "docs" / "hooks" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_rst_roles_become_markdown_code():
    md = _load("rst_roles").to_markdown
    assert md("see :class:`~casmom.propagate.Cvodes` and :func:`casmom.propagate`") == (
        "see `Cvodes` and `casmom.propagate`"
    )
    assert md("``closure`` (default ``'gaussian'``)") == "`closure` (default `'gaussian'`)"
    assert md("a ``multi\n    line`` span") == "a `multi line` span"
    assert md("Packed state::\n\n    mu (n)") == "Packed state:\n\n    mu (n)"
    # Markdown and LaTeX pass through untouched
    text = r"`x` and $\mathbb{E}[f]$ and a :: in the middle"
    assert md(text) == text


def test_katex_hook_finds_the_vendored_katex():
    hook = _load("katex")
    names = {p.relative_to(hook.KATEX).as_posix() for p in hook.KATEX.rglob("*") if p.is_file()}
    assert {"katex.min.js", "katex.min.css", "render.js"} <= names
    assert sum(n.endswith(".woff2") for n in names) == 20
