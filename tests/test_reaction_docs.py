"""The reaction-network pages quote what their blocks print: each ``python`` block of
docs/reactions.md and docs/bistable.md followed by "prints" and a ``text`` block must print
exactly that text (tests/test_docs.py runs the blocks; this checks their numbers)."""

from __future__ import annotations

import contextlib
import io
import re
import warnings
from pathlib import Path

import pytest
from test_docs import python_blocks

ROOT = Path(__file__).resolve().parents[1]
QUOTED = re.compile(r"\A\s*prints\s*\n\s*```text\n(?P<text>.*?)\n```", re.S)


@pytest.mark.slow
@pytest.mark.parametrize("page", ["reactions.md", "bistable.md"])
def test_quoted_outputs_are_what_the_blocks_print(page, tmp_path, monkeypatch):
    import matplotlib

    matplotlib.use("Agg")
    monkeypatch.chdir(tmp_path)
    path = ROOT / "docs" / page
    lines = path.read_text(encoding="utf-8").splitlines()
    namespace: dict = {"__name__": "__main__"}
    checked = 0
    for line, code in python_blocks(path):
        out = io.StringIO()
        with contextlib.redirect_stdout(out), warnings.catch_warnings():
            warnings.simplefilter("ignore")
            exec(compile("\n" * (line - 1) + code, str(path), "exec"), namespace)
        after = "\n".join(lines[line + code.count("\n") + 1:])
        quoted = QUOTED.match(after)
        if quoted:
            assert out.getvalue().rstrip("\n") == quoted["text"], f"{page}:{line}"
            checked += 1
    assert checked >= {"reactions.md": 2, "bistable.md": 3}[page]
