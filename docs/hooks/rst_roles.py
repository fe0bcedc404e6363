"""Griffe extension for the API reference: docstrings that still use reStructuredText inline
markup render as Markdown. ``:class:`~a.B``` / ``:func:`a.f``` (any role) become inline code
(``B`` with a ``~``, ``a.f`` without); ````x```` becomes ```x```; a paragraph ending in ``::``
ends in ``:`` (its indented block is a code block in Markdown too).

casmom's math-bearing docstrings are written in Markdown already; this keeps the rest of the
reference clean without touching the package (mkdocs.yml loads it for mkdocstrings).
"""

from __future__ import annotations

import re

import griffe

ROLE = re.compile(r":(?:py:)?(?:class|func|meth|mod|attr|data|obj|exc|const|term):`(~?)([^`]+)`")
DOUBLE = re.compile(r"``(.+?)``", re.S)
LITERAL = re.compile(r"(\S)::[ \t]*$", re.M)


def to_markdown(text: str) -> str:
    """The docstring ``text`` with reStructuredText roles, double backticks and ``::`` as Markdown."""
    text = ROLE.sub(lambda m: f"`{m.group(2).rsplit('.', 1)[-1] if m.group(1) else m.group(2)}`", text)
    text = DOUBLE.sub(lambda m: f"`{' '.join(m.group(1).split())}`", text)
    return LITERAL.sub(r"\1:", text)


class RstRoles(griffe.Extension):
    def on_object(self, *, obj, **kwargs) -> None:
        if obj.docstring is not None:
            obj.docstring.value = to_markdown(obj.docstring.value)
