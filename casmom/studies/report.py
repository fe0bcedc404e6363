r"""One self-contained HTML page per study (``report.html``): figures, tables, the model, the
closure, the Monte Carlo settings and the versions, readable from disk with no network.

Figures are embedded as base64 PNG; the math is typeset by the KaTeX that casmom ships
(``casmom/studies/katex/``), inlined with its fonts as ``data:`` URIs, so the page needs no
CDN and no file beside it. ``casmom study rigid-body``, ``casmom study two-body`` and
``casmom paper`` write theirs through `Report`.

Text passed to `Report.text` (and table cells) uses a small markup: ``$...$`` is inline
LaTeX, `` `...` `` is code, ``**...**`` is bold; everything else is escaped.

>>> rep = Report("Example")
>>> rep.section("Model")
>>> rep.text(r"Itô SDE $dx = f\,dt + g\,dB$ with `closure='gaussian'`.")
>>> rep.equation(r"\dot\mu = \mathbb{E}[f]")
>>> "arithmatex" in rep.html()
True
"""

from __future__ import annotations

import base64
import contextlib
import html
import platform
import re
import sys
from collections.abc import Iterable, Iterator, Mapping, Sequence
from pathlib import Path

import matplotlib
import numpy as np

from ..files import atomic_write

__all__ = ["Report", "KATEX_DIR", "KATEX_VERSION", "validation_table", "tex_number"]

KATEX_DIR = Path(__file__).resolve().parent / "katex"
KATEX_VERSION = "0.19.1"

_TOKEN = re.compile(r"(\$[^$]+\$|`[^`]+`)")
_BOLD = re.compile(r"\*\*(.+?)\*\*")
_ITALIC = re.compile(r"\*([^*\s][^*]*?)\*")

_CSS = """
body { font: 16px/1.5 system-ui, -apple-system, "Segoe UI", Roboto, sans-serif; color: #1d1d1f;
       max-width: 62rem; margin: 2rem auto; padding: 0 1.5rem; }
h1 { font-weight: 600; font-size: 1.9rem; margin-bottom: .2rem; }
h2 { font-weight: 600; font-size: 1.35rem; margin-top: 2.2rem; border-bottom: 1px solid #ddd; }
h3 { font-weight: 600; font-size: 1.12rem; margin-top: 1.6rem; }
.subtitle { color: #555; margin-top: 0; }
code, pre { font: .88em/1.4 ui-monospace, "SFMono-Regular", Menlo, Consolas, monospace; background: #f4f4f6; }
code { padding: .05em .3em; border-radius: 3px; }
pre { padding: .8rem 1rem; overflow-x: auto; border-radius: 4px; }
table { border-collapse: collapse; margin: .8rem 0 1.2rem; font-size: .92rem; }
p.caption { color: #444; font-size: .92rem; margin: 1rem 0 -.4rem; }
table.kv td { text-align: left; }
th, td { padding: .25rem .7rem; border-bottom: 1px solid #e3e3e6; text-align: right; }
th { background: #f4f4f6; font-weight: 600; }
th:first-child, td:first-child { text-align: left; }
td.bad { color: #b00020; font-weight: 600; }
figure { margin: 1rem 0 1.6rem; }
figure img { max-width: 100%; height: auto; border: 1px solid #eee; }
figcaption { color: #444; font-size: .92rem; margin-top: .3rem; }
div.arithmatex { overflow-x: auto; }
div.verdict { border: 2px solid #1d1d1f; border-radius: 6px; padding: .3rem 1.1rem .6rem; margin: 1.2rem 0 1.6rem; }
div.verdict h2 { border: none; margin: .5rem 0 .2rem; font-size: 1.2rem; }
div.verdict table { margin: .4rem 0 .3rem; }
div.verdict th, div.verdict td { text-align: left; vertical-align: top; }
details > summary { cursor: pointer; color: #444; font-size: .92rem; margin: .6rem 0; }
div.verdict p { margin: .3rem 0; font-size: .92rem; color: #333; }
tr.agree td.kind { color: #0a6e2a; font-weight: 700; }
tr.disagree td.kind { color: #b00020; font-weight: 700; }
footer { margin-top: 3rem; color: #777; font-size: .85rem; }
"""


def _markup(text: object) -> str:
    """``$tex$`` -> inline math, `` `code` `` -> code, ``**b**`` -> bold; the rest escaped."""
    out = []
    for part in _TOKEN.split(str(text)):
        if part.startswith("$") and part.endswith("$") and len(part) > 2:
            out.append(f'<span class="arithmatex">\\({html.escape(part[1:-1], quote=False)}\\)</span>')
        elif part.startswith("`") and part.endswith("`") and len(part) > 2:
            out.append(f"<code>{html.escape(part[1:-1], quote=False)}</code>")
        else:
            out.append(_ITALIC.sub(r"<em>\1</em>", _BOLD.sub(r"<strong>\1</strong>", html.escape(part, quote=False))))
    return "".join(out)


def _cell(value: object) -> str:
    if isinstance(value, bool) or value is None:
        return "—" if value is None else ("yes" if value else "no")
    if isinstance(value, float):
        return f"{value:.6g}"
    return _markup(value)


def _katex_assets() -> tuple[str, str]:
    """KaTeX's css with every font inlined as a ``data:`` URI, and its js plus casmom's
    ``render.js``: what a report needs to typeset its math offline."""
    css = (KATEX_DIR / "katex.min.css").read_text(encoding="utf-8")

    def inline(match: re.Match) -> str:
        font = KATEX_DIR / match.group(1)
        return f"url(data:font/woff2;base64,{base64.b64encode(font.read_bytes()).decode('ascii')})"

    css = re.sub(r"url\((fonts/[^)]+\.woff2)\)", inline, css)
    js = (KATEX_DIR / "katex.min.js").read_text(encoding="utf-8")
    js += "\n" + (KATEX_DIR / "render.js").read_text(encoding="utf-8")
    return css, js.replace("</script", "<\\/script")


class Report:
    """An HTML report built section by section, then written as one file.

    Parameters
    ----------
    title : str
        The page's title and first heading.
    subtitle : str, optional
        One line under the title (markup as in `text`).
    """

    def __init__(self, title: str, subtitle: str = ""):
        self.title = str(title)
        self._depth = 0
        self._parts: list[str] = [f"<h1>{html.escape(self.title)}</h1>"]
        if subtitle:
            self._parts.append(f'<p class="subtitle">{_markup(subtitle)}</p>')

    def section(self, title: str) -> None:
        """Start a section (an ``<h2>``, or an ``<h3>`` inside a `part`)."""
        level = 2 + self._depth
        self._parts.append(f"<h{level}>{_markup(title)}</h{level}>")

    @contextlib.contextmanager
    def part(self, title: str) -> Iterator[None]:
        """A part holding sections of its own (``with rep.part("Part 1"): rep.section(...)``)."""
        self.section(title)
        self._depth += 1
        try:
            yield
        finally:
            self._depth -= 1

    @contextlib.contextmanager
    def details(self, summary: str) -> Iterator[None]:
        """What is written inside is folded away under ``summary`` (a long table the reader
        opens when wanted)."""
        self._parts.append(f"<details><summary>{_markup(summary)}</summary>")
        try:
            yield
        finally:
            self._parts.append("</details>")

    def text(self, text: str) -> None:
        """A paragraph: ``$...$`` inline math, `` `...` `` code, ``**...**`` bold."""
        self._parts.append(f"<p>{_markup(text)}</p>")

    def equation(self, tex: str) -> None:
        """A displayed LaTeX equation (``aligned`` and the like are fine)."""
        self._parts.append(f'<div class="arithmatex">\\[{html.escape(tex, quote=False)}\\]</div>')

    def pre(self, text: str) -> None:
        """Preformatted text (a log, a plain-text table)."""
        self._parts.append(f"<pre>{html.escape(str(text), quote=False)}</pre>")

    def table(
        self,
        header: Sequence[object],
        rows: Iterable[Sequence[object]],
        caption: str = "",
        bad: Iterable[tuple[int, int]] = (),
        *,
        kind: str = "",
    ) -> None:
        """A table; cells are formatted (floats to 6 significant digits, booleans as yes/no,
        strings with the `text` markup). ``bad`` lists ``(row, column)`` cells to
        flag (a failed comparison)."""
        flagged = set(bad)
        lines = [f'<p class="caption">{_markup(caption)}</p>'] if caption else []
        lines.append(f'<table class="{kind}">' if kind else "<table>")
        if any(str(h) for h in header):
            lines.append("<tr>" + "".join(f"<th>{_markup(h)}</th>" for h in header) + "</tr>")
        for i, row in enumerate(rows):
            cells = "".join(
                f'<td class="bad">{_cell(v)}</td>' if (i, j) in flagged else f"<td>{_cell(v)}</td>"
                for j, v in enumerate(row)
            )
            lines.append(f"<tr>{cells}</tr>")
        lines.append("</table>")
        self._parts.append("\n".join(lines))

    def verdict(self, title: str, header: Sequence[object], rows: Iterable[Sequence[object]],
                kinds: Sequence[str], notes: Sequence[str] = ()) -> None:
        """A framed box of conclusions, meant to come first on the page: a table whose first
        column holds each row's kind (``'agree'`` green, ``'disagree'`` red, in capitals),
        then notes (markup as in `text`)."""
        lines = ['<div class="verdict">', f"<h2>{_markup(title)}</h2>", "<table>",
                 "<tr>" + "".join(f"<th>{_markup(h)}</th>" for h in header) + "</tr>"]
        for kind, row in zip(kinds, rows, strict=True):
            first, *rest = row
            lines.append(f'<tr class="{html.escape(kind)}"><td>{_cell(first)}</td>'
                         f'<td class="kind">{html.escape(kind.upper())}</td>'
                         + "".join(f"<td>{_cell(v)}</td>" for v in rest) + "</tr>")
        lines.append("</table>")
        lines += [f"<p>{_markup(n)}</p>" for n in notes]
        lines.append("</div>")
        self._parts.append("\n".join(lines))

    def items(self, mapping: Mapping[str, object], caption: str = "") -> None:
        """A two-column table of ``name: value`` (nested mappings are written inline)."""

        def show(v):
            if isinstance(v, Mapping):
                return ", ".join(f"{k} = {show(x)}" for k, x in v.items())
            if isinstance(v, (list, tuple)):
                return "[" + ", ".join(show(x) for x in v) + "]"
            return f"{v:.6g}" if isinstance(v, float) else str(v)

        self.table(["", ""], [(k, f"`{show(v)}`") for k, v in mapping.items()], caption=caption, kind="kv")

    def figure(self, png: str | Path | bytes, caption: str = "", alt: str = "") -> None:
        """A PNG (a path or its bytes), embedded as a base64 ``data:`` URI."""
        data = png if isinstance(png, bytes) else Path(png).read_bytes()
        if not data.startswith(b"\x89PNG"):
            raise ValueError(f"figure: expected a PNG file or its bytes, got {str(png)[:80]!r}")
        src = "data:image/png;base64," + base64.b64encode(data).decode("ascii")
        cap = f"<figcaption>{_markup(caption)}</figcaption>" if caption else ""
        self._parts.append(f'<figure><img src="{src}" alt="{html.escape(alt or caption)}">{cap}</figure>')

    # -- the sections every study has ------------------------------------------------
    def closure(self, meta: Mapping[str, object], title: str = "Closure") -> None:
        """The closure of a solution (``Solution.meta``): its name and settings, the
        exactness of each equation, the solver, and the closure's error estimate when the
        metadata carries one (``meta["error"]``, or ``meta["error_estimate"]``: how it was
        estimated)."""
        closure = dict(meta.get("closure", {}))
        self.section(title)
        self.items(closure, caption="closure")
        eqs = meta.get("equations", {})
        if eqs:
            rows = [
                (f"`{k}`", v.get("rhs_closure"), v.get("degree"), v.get("rule"), v.get("value_exact")) for k, v in eqs.items()
            ]
            exact = sum(bool(v.get("value_exact")) for v in eqs.values())
            with self.details(f"How each of the {len(eqs)} moment equations was closed ({exact} propagated exactly)"):
                self.table(
                    ["equation", "closed as", "integrand degree", "rule", "propagated value exact"],
                    rows,
                    caption="`exact`: the integrand needs only the tracked moments; the last column also asks "
                    "that everything it reads is exact",
                )
        if "error" in meta:
            self.section("Error estimate of the closure")
            err = meta["error"]
            self.items(err if isinstance(err, Mapping) else {"error": err})
        elif isinstance(meta.get("error_estimate"), Mapping):
            self.items(meta["error_estimate"], caption="the closure's estimate of its own error")
        if "solver" in meta:
            self.items(meta["solver"], caption="moment ODE solver")

    def monte_carlo(self, meta: Mapping[str, object], samples: int | None = None) -> None:
        """The Monte Carlo settings (``MonteCarloResult.meta``)."""
        self.section("Monte Carlo")
        keys = (
            "scheme",
            "weak_order",
            "dt",
            "steps_per_output",
            "samples",
            "seed",
            "backend",
            "rng",
            "nonfinite_paths",
        )
        shown = {k: meta[k] for k in keys if k in meta}
        if samples is not None:
            shown.setdefault("samples", samples)
        self.items(shown)

    def versions(self, versions: Mapping[str, str] | None = None) -> None:
        """The versions the results were computed with (``meta["versions"]``), plus Python,
        matplotlib and the platform."""
        v = dict(versions or {})
        v.setdefault("python", platform.python_version())
        v.setdefault("matplotlib", matplotlib.__version__)
        v.setdefault("platform", platform.platform())
        v["KaTeX (math in this page)"] = KATEX_VERSION
        self.section("Versions")
        self.items(v)

    # -- output ----------------------------------------------------------------------
    def html(self) -> str:
        """The whole page, self-contained (KaTeX and its fonts inlined)."""
        css, js = _katex_assets()
        body = "\n".join(self._parts)
        cmd = html.escape(" ".join([Path(sys.argv[0]).name, *sys.argv[1:]]) if sys.argv and sys.argv[0] else "")
        return (
            '<!DOCTYPE html>\n<html lang="en">\n<head>\n<meta charset="utf-8">\n'
            '<meta name="viewport" content="width=device-width, initial-scale=1">\n'
            f"<title>{html.escape(self.title)}</title>\n"
            f"<style>{css}</style>\n<style>{_CSS}</style>\n</head>\n<body>\n{body}\n"
            f"<footer>Written by casmom ({cmd}). Self-contained: figures, fonts and the math "
            "renderer are in this file.</footer>\n"
            f"<script>{js}</script>\n</body>\n</html>\n"
        )

    def write(self, path: str | Path) -> Path:
        """Write the page to ``path`` (atomically: a reader never sees half a file)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        return atomic_write(path, self.html())


def tex_number(x: float, digits: int = 2) -> str:
    r"""``x`` for math mode: ``1.2 \times 10^{-31}`` rather than ``1.2e-31`` (which KaTeX sets as
    a product and a subtraction); plain below 10^4 and above 10^-3.

    >>> tex_number(1.23e-31), tex_number(0.5), tex_number(1.0), tex_number(float("nan"))
    ('1.2 \\times 10^{-31}', '0.5', '1', '\\text{NaN}')
    """
    if not np.isfinite(x):
        return r"\text{NaN}" if np.isnan(x) else (r"\infty" if x > 0 else r"-\infty")
    text = f"{x:.{digits}g}"
    if "e" not in text:
        return text
    mant, exp = text.split("e")
    exp = str(int(exp))
    return (f"10^{{{exp}}}" if mant in ("1", "1.0") else f"{mant} \\times 10^{{{exp}}}")


def validation_table(rep: Report, report, times: Sequence[float]) -> None:
    """The z-scores of a [`ValidationReport`][casmom.validate.ValidationReport] at ``times`` as a table,
    the failed comparisons flagged."""
    t = np.asarray(report.t)
    idx = [int(np.argmin(np.abs(t - tt))) for tt in times]
    header = ["output", "exact"] + [f"$z$ at $t = {t[k]:g}$" for k in idx] + ["worst $|z|$", "at $t$", "verdict"]
    rows, bad = [], []
    for i, c in enumerate(report.comparisons):
        verdict = "ok" if c.passed else f"FAIL ({c.cause})"
        rows.append(
            [f"`{c.name}`", c.exact]
            + [f"{c.z[k]:+.2f}" for k in idx]
            + [f"{c.worst:.2f}", f"{c.worst_time:g}", verdict]
        )
        if not c.passed:
            bad.append((i, len(header) - 1))
    rep.table(
        header,
        rows,
        caption=f"$z = (\\text{{moment ODE}} - \\text{{Monte Carlo}}) / \\text{{s.e.}}$; agreement level "
        f"$|z| \\le {report.level:g}$. Verdict: **{report.verdict}** (worst $|z| = {report.worst:.2f}$, "
        f"`{report.worst_name}` at $t = {report.worst_time:g}$; {report.n_tests} comparisons, "
        f"Bonferroni $p = {tex_number(report.p_worst)}$)",
        bad=bad,
    )
