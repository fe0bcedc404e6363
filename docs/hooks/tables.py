"""MkDocs hook: pages made of wide tables get the column the right-hand table of contents
would take (``hide: [toc]``), and tables of many columns a smaller type, so that they fit
a 1280 px window without scrolling (tests/test_browser.py checks it).

A page is table-heavy when one of its Markdown tables has `TOC_COLUMNS` columns or
more; a table is wide from `SMALL_COLUMNS` columns (it is then wrapped in
``<div class="wide-table">``, which docs/stylesheets/extra.css sets smaller).
"""

from __future__ import annotations

import re

#: A page with a table of this many columns loses its right-hand table of contents.
TOC_COLUMNS = 5
#: A table of this many columns is set in smaller type.
SMALL_COLUMNS = 8

_ROW = re.compile(r"^\s*\|(.+)\|\s*$")
_RULE = re.compile(r"^\s*\|(\s*:?-{3,}:?\s*\|)+\s*$")


def _columns(markdown: str) -> list[int]:
    """Column counts of the Markdown tables (a header row followed by a ``|---|`` rule)."""
    lines = markdown.splitlines()
    return [len(_cells(lines[i - 1])) for i, line in enumerate(lines) if i and _RULE.match(line)
            and _ROW.match(lines[i - 1])]


def _cells(row: str) -> list[str]:
    # a | inside inline code or escaped does not separate cells
    body = re.sub(r"`[^`]*`", "code", row.strip().strip("|")).replace("\\|", "")
    return body.split("|")


def on_page_markdown(markdown, page, config, files):
    if any(n >= TOC_COLUMNS for n in _columns(markdown)):
        hide = list(page.meta.get("hide") or [])
        if "toc" not in hide:
            page.meta["hide"] = hide + ["toc"]
    return markdown


def on_page_content(html, page, config, files):
    def wrap(match: re.Match) -> str:
        table = match.group(0)
        header = re.search(r"<thead>.*?</thead>", table, re.S)
        n = header.group(0).count("<th") if header else 0
        return f'<div class="wide-table">{table}</div>' if n >= SMALL_COLUMNS else table

    return re.sub(r"<table>.*?</table>", wrap, html, flags=re.S)
