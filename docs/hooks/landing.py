"""MkDocs hook: the landing page's figure is the one its example writes.

When the site is built, the first ``python`` block of ``docs/index.md`` runs (in a temporary
folder, matplotlib's Agg backend) and the PNG it saves, `SAVES`, is added to the site as
`URI`, where the page shows it: the figure cannot drift from the code above it.
(tests/test_docs.py runs the same block and compares what it prints with the page.)
"""

from __future__ import annotations

import contextlib
import io
import os
import re
import tempfile
from pathlib import Path

import matplotlib
from mkdocs.structure.files import File

PAGE = Path(__file__).resolve().parents[1] / "index.md"
#: What the example saves, and where the page shows it.
SAVES = "rigid_body.png"
URI = "figures/rigid_body_landing.png"

_BLOCK = re.compile(r"^```python\n(.*?)^```$", re.S | re.M)


def on_files(files, config):
    match = _BLOCK.search(PAGE.read_text(encoding="utf-8"))
    if match is None:
        raise ValueError(f"{PAGE} has no python block: the landing figure cannot be made")
    matplotlib.use("Agg")
    here = os.getcwd()
    with tempfile.TemporaryDirectory() as folder:
        os.chdir(folder)
        try:
            with contextlib.redirect_stdout(io.StringIO()):
                exec(compile(match.group(1), str(PAGE), "exec"), {"__name__": "__main__"})
            png = Path(folder, SAVES).read_bytes()
        finally:
            os.chdir(here)
    import matplotlib.pyplot as plt  # the example's figures, closed after it ran

    plt.close("all")
    files.append(File.generated(config, URI, content=png))
    return files
