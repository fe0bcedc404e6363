"""casmom/studies/report.py without a browser: the markup, the embedding, self-containment
(tests/test_browser.py then opens a real report in Chromium)."""

from __future__ import annotations

import base64
import re

import numpy as np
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


# -- the verdict box and the closure's own estimate -------------------------------------------
def _verdicts():
    """Two closures' verdicts in the shape casmom.studies.rigid_body.closure_verdicts returns;
    the numbers are made up for the layout (nothing here is computed)."""
    return (
        {"closure": "gaussian", "verdict": "disagree", "level": 4.0, "worst_z": 12.5, "worst_z_of": "cov[w2,w2]",
         "worst_z_t": 99.9, "worst_error": {"error": 0.186, "of": "Var w2", "t": 100.0, "mc_rel_se": 0.015},
         "estimate": {"worst_relative_variance": 0.142, "estimator": "refinement", "refinement": "cumulant:4",
                      "decided_by": "refinement", "refinement_worst": 0.142, "where": "Var w2 at t = 100",
                      "sampled": {"method": "monte_carlo", "paths": 2000, "worst_relative_variance": 0.12,
                                  "detectable": 0.08}}},
        {"closure": "cumulant:6", "verdict": "agree", "level": 4.0, "worst_z": 2.61, "worst_z_of": "cov[w2,w3]",
         "worst_z_t": 7.1, "worst_error": None, "estimate": {"worst_relative_variance": None, "note": "no refinement"}},
    )


def test_verdict_box_shows_each_closure_and_what_its_estimate_carries():
    from types import SimpleNamespace

    from casmom.studies.pages import _rigid_body_verdict

    result = SimpleNamespace(verdicts=_verdicts(), monte_carlo=SimpleNamespace(samples=10_000),
                             report=SimpleNamespace(level=4.0, n_tests=13_000),
                             accuracy=({"at": [{"t": 10.0}, {"t": 100.0}]},))
    rep = Report("t")
    _rigid_body_verdict(rep, result)
    body = rep.html().split("<body>", 1)[1]
    box = body.split('<div class="verdict">', 1)[1].split("</div>", 1)[0]
    assert '<tr class="disagree"><td><code>gaussian</code></td><td class="kind">DISAGREE</td>' in box
    assert '<tr class="agree"><td><code>cumulant:6</code></td><td class="kind">AGREE</td>' in box
    assert "<strong>18.6 %</strong> (Var w2 at" in box and "<strong>14.2 %</strong>" in box
    # how the estimate was made: the leg that decided, each leg's value, where
    assert "decided by the refinement" in box and "refinement against <code>cumulant:4</code>: 14.2 %" in box
    assert "a 2000-path sampled check: at least 12.0 %, detecting errors above 8.0 %" in box
    assert "in Var w2 at t = 100" in box
    assert "none (no refinement)" in box and "10, 100 s" in box


def test_estimate_info_reads_what_the_solve_wrote():
    from types import SimpleNamespace

    from casmom.studies.rigid_body import estimate_info

    sampled = {"method": "monte_carlo", "paths": 500, "worst_relative_variance": 0.04, "detectable": 0.1, "seed": 1}
    err = SimpleNamespace(worst_relative_variance=0.05, estimator="refinement", refinement="cumulant:4",
                          decided_by="refinement", sampled=sampled)
    meta = {"error_estimate": {"estimator": "refinement", "refinement": "cumulant:4", "worst_relative_variance": 0.05,
                               "where": "Var w2 at t = 100", "refinement_worst": 0.05}}
    got = estimate_info(SimpleNamespace(error=err, meta=meta))
    assert got["worst_relative_variance"] == 0.05 and got["where"] == "Var w2 at t = 100"
    assert got["decided_by"] == "refinement" and got["refinement_worst"] == 0.05
    assert got["sampled"] == {"method": "monte_carlo", "paths": 500, "worst_relative_variance": 0.04,
                              "detectable": 0.1}
    # a solve with no estimate at all (error_estimate=False): every field None, nothing raised
    none = estimate_info(SimpleNamespace(error=None, meta={}))
    assert none["worst_relative_variance"] is None and none["sampled"] == {} and none["refinement"] is None


def test_bonferroni_p_is_typeset_as_a_power_of_ten():
    from types import SimpleNamespace

    from casmom.studies.report import validation_table

    comp = SimpleNamespace(name="mean[w1]", exact=False, z=np.array([0.0, 12.0]), worst=12.0, worst_time=1.0,
                           passed=False, cause="bias")
    val = SimpleNamespace(t=np.array([0.0, 1.0]), comparisons=[comp], level=4.0, verdict="disagree", worst=12.0,
                          worst_name="mean[w1]", worst_time=1.0, n_tests=2, p_worst=3.4e-31)
    rep = Report("t")
    validation_table(rep, val, [1.0])
    page = rep.html()
    assert r'Bonferroni <span class="arithmatex">\(p = 3.4 \times 10^{-31}\)</span>' in page and "3.4e-31" not in page
