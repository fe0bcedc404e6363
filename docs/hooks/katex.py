"""MkDocs hook: serve the KaTeX that casmom ships (``casmom/studies/katex/``) as part of the
site, under ``assets/katex/``, so that the site's math renders offline from the one copy the
study reports also inline (no CDN, no second vendored copy in ``docs/``)."""

from __future__ import annotations

from pathlib import Path

from mkdocs.structure.files import File

KATEX = Path(__file__).resolve().parents[2] / "casmom" / "studies" / "katex"


def on_files(files, config):
    if not (KATEX / "katex.min.js").is_file():
        raise FileNotFoundError(f"KaTeX is missing from {KATEX}: the site's math cannot render")
    for path in sorted(KATEX.rglob("*")):
        if path.is_file() and path.suffix in {".js", ".css", ".woff2"}:
            uri = "assets/katex/" + path.relative_to(KATEX).as_posix()
            files.append(File.generated(config, uri, abs_src_path=str(path)))
    return files
