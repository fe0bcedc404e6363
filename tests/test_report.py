"""casmom/studies/report.py without a browser: the markup, the embedding, self-containment
(tests/test_browser.py then opens a real report in Chromium)."""

from __future__ import annotations

import base64
import re

import pytest

from casmom.studies.report import KATEX_DIR, Report


def _png() -> bytes:
    import io

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(1, 1))
    ax.plot([0, 1], [0, 1])
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    return buf.getvalue()


def test_markup_math_code_and_escaping():
    rep = Report("t")
    rep.text(r"a <b> & $x_1 < y$ then `E[h] <` and **bold** *it*")
    body = rep.html().split("<body>", 1)[1]
    assert "a &lt;b&gt; &amp; " in body  # text escaped
    assert r'<span class="arithmatex">\(x_1 &lt; y\)</span>' in body  # math kept for KaTeX, escaped
    assert "<code>E[h] &lt;</code>" in body and "<strong>bold</strong>" in body and "<em>it</em>" in body


def test_page_is_self_contained(tmp_path):
    rep = Report("t")
    png = _png()
    rep.figure(png, "a figure")
    rep.equation(r"\dot\mu = \mathbb{E}[f]")
    page = rep.write(tmp_path / "report.html").read_text(encoding="utf-8")
    # the figure, byte for byte
    assert "data:image/png;base64," + base64.b64encode(png).decode() in page
    # every KaTeX font inlined, and no URL that would load anything
    fonts = sorted(p.name for p in (KATEX_DIR / "fonts").glob("*.woff2"))
    assert len(fonts) == 20 and page.count("data:font/woff2;base64,") == len(fonts)
    markup = re.sub(r"<script>.*?</script>", "", page, flags=re.S)  # KaTeX's code builds its own markup
    assert not re.findall(r"""(?:src|href)\s*=\s*["'](?!data:)""", markup)
    assert not re.findall(r"url\((?!data:)", markup)
    assert "katex.render" in page and "</script" not in page.split("<script>", 1)[1].split("</script>\n</body>")[0]


def test_figure_rejects_what_is_not_a_png(tmp_path):
    bad = tmp_path / "figure.svg"
    bad.write_text("<svg/>")
    with pytest.raises(ValueError, match="expected a PNG"):
        Report("t").figure(bad)
