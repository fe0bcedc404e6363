"""The documentation site and a study report, opened in a real headless browser (Debian's
Chromium driven by Selenium, tests/chromium.py): what a reader sees, not what the HTML says.

Checked on every page: no console error (KaTeX logs one for a formula it cannot parse), every
equation typeset (no raw ``$`` / ``\\(`` / ``\\[`` left in the visible text, no KaTeX error
box), every image loaded (``naturalWidth > 0``); on the site, the search box finds the
``propagate`` API page, no table on any page is wider than its column at 1280 px (none
scrolls sideways) and no code in a table cell breaks over two lines, and the landing and
getting-started pages' code fits its column; the report loads nothing from anywhere (it is
one file) and opens with its verdict.

Without Chromium the test skips, with the reason; under ``CI=true`` it fails instead, since
``.ci/run`` installs Chromium there.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import chromium
import pytest

ROOT = Path(__file__).resolve().parents[1]
IN_CI = os.environ.get("CI", "").lower() == "true"

#: pages with equations, figures or API reference (the whole site's math goes through the
#: same hook and script, so these stand for the others)
SITE_PAGES = [
    "",
    "getting_started/",
    "maintainers/",
    "mixture/",
    "coordinates/",
    "benchmarks/",
    "theory/",
    "cumulant/",
    "choosing_a_closure/",
    "errata/",
    "rigid_body/",
    "two_body/",
    "api/generator/",
    "api/propagate/",
    "api/closures/",
    "api/moments/",
    "api/algebra/",
    "api/bounds/",
    "sweeps/",
    "montecarlo/",
    "reactions/",
    "peers/",
    "conventions/",
    "api/sde/",
    "api/invariants/",
    "api/solution/",
    "api/validate/",
    "api/models/",
    "api/reactions/",
    "api/plot/",
    "api/checks/",
]

#: visible text that is not typeset math: code, scripts, and KaTeX's own output (whose
#: MathML annotation keeps the TeX source on purpose)
_RAW_MATH_JS = r"""
const skip = "code, pre, script, style, .katex, .katex-display";
const walker = document.createTreeWalker(document.body, NodeFilter.SHOW_TEXT);
const raw = [];
for (let node = walker.nextNode(); node; node = walker.nextNode()) {
  if (node.parentElement.closest(skip)) continue;
  const text = node.textContent;
  if (/\$|\\\(|\\\)|\\\[|\\\]/.test(text)) raw.push(text.trim().slice(0, 120));
}
return {
  raw: raw,
  untypeset: document.querySelectorAll(".arithmatex:not(:has(.katex))").length,
  typeset: document.querySelectorAll(".arithmatex .katex").length,
  errors: Array.from(document.querySelectorAll(".katex-error")).map(e => e.textContent.slice(0, 120)),
  images: Array.from(document.images).map(i => [i.currentSrc.slice(0, 80), i.complete, i.naturalWidth]),
  resources: performance.getEntriesByType("resource").map(r => r.name.slice(0, 100)),
};
"""


def _need_browser() -> None:
    why = chromium.missing()
    if why:
        if IN_CI:
            pytest.fail(f"CI=true but the browser test cannot run: {why}; .ci/run installs it with apt-get")
        pytest.skip(why)


@pytest.fixture(scope="module")
def driver():
    _need_browser()
    with chromium.browser() as drv:
        yield drv


@pytest.fixture(scope="module")
def site(tmp_path_factory):
    """The site, built as tests/test_docs.py builds it (strict), served on 127.0.0.1."""
    try:
        import material  # noqa: F401
        import mkdocs  # noqa: F401
    except ImportError as exc:
        if IN_CI:
            raise
        pytest.skip(f"{exc.name} is not installed: the site needs the docs extra (pip install -e '.[docs]')")
    out = tmp_path_factory.mktemp("site")
    proc = subprocess.run(
        [sys.executable, "-m", "mkdocs", "build", "--strict", "-q", "-f", str(ROOT / "mkdocs.yml"), "-d", str(out)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
        env={**os.environ, "NO_MKDOCS_2_WARNING": "1", "MPLBACKEND": "Agg"},
    )
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    with chromium.serve(out) as base:
        yield base, out


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    """A real ``casmom study rigid-body`` report, small: 400 paths over 20 s."""
    from casmom.studies import rigid_body_study

    out = tmp_path_factory.mktemp("rigid-body")
    result = rigid_body_study(samples=400, seed=1, t_final=20.0, out=out)
    return Path(result.files["report"])


def _open(driver, url: str) -> dict:
    driver.get_log("browser")  # drop what earlier pages logged
    driver.get(url)
    chromium.wait_ready(driver)
    state = driver.execute_script(_RAW_MATH_JS)
    state["console"] = [e["message"] for e in driver.get_log("browser") if e["level"] == "SEVERE"]
    return state


def _check_page(state: dict, where: str) -> None:
    assert not state["console"], f"{where}: console errors {state['console']}"
    assert not state["errors"], f"{where}: KaTeX could not typeset {state['errors']}"
    assert state["untypeset"] == 0, f"{where}: {state['untypeset']} equations left untypeset"
    assert not state["raw"], f"{where}: raw math left in the text: {state['raw'][:5]}"
    broken = [src for src, complete, width in state["images"] if not (complete and width > 0)]
    assert not broken, f"{where}: images not loaded: {broken}"


@pytest.mark.parametrize("page", SITE_PAGES)
def test_site_page_renders(driver, site, page):
    site, _ = site
    state = _open(driver, site + page)
    _check_page(state, page or "index")
    outside = [r for r in state["resources"] if not r.startswith((site, "data:"))]
    assert not outside, f"{page or 'index'}: fetched from outside the site: {outside}"
    if page in ("theory/", "cumulant/", "two_body/", "errata/", "montecarlo/", "reactions/", "api/closures/",
                "api/moments/", "api/algebra/", "api/sde/", "api/invariants/", "api/models/", "api/reactions/"):
        assert state["typeset"] >= 10, f"{page}: only {state['typeset']} equations typeset"
    if page in ("", "getting_started/", "rigid_body/", "two_body/", "cumulant/", "mixture/"):
        assert state["images"], f"{page}: its figures are missing"


#: tables wider than their column (the scrolling wrapper Material puts round them, or the
#: content column), code in a table cell on more than one line, code blocks that scroll
_LAYOUT_JS = r"""
const content = document.querySelector('.md-content__inner').getBoundingClientRect();
const out = {tables: [], cells: [], code: []};
document.querySelectorAll('.md-content table').forEach((t, i) => {
  const wrap = t.closest('.md-typeset__scrollwrap') || t.parentElement;
  if (wrap.scrollWidth > wrap.clientWidth + 1 || t.getBoundingClientRect().right > content.right + 1)
    out.tables.push(`table ${i + 1} (${wrap.scrollWidth} px in ${wrap.clientWidth}): ` + t.innerText.slice(0, 50));
  t.querySelectorAll('code').forEach(c => {
    if (c.getClientRects().length > 1) out.cells.push(`table ${i + 1}: ${c.innerText}`);
  });
});
document.querySelectorAll('.md-content pre > code').forEach((c, i) => {
  if (c.scrollWidth > c.clientWidth + 1)
    out.code.push(c.innerText.split('\n').reduce((a, b) => b.length > a.length ? b : a));
});
return out;
"""


def _site_pages(site_dir: Path) -> list[str]:
    return sorted("" if p.parent == site_dir else p.parent.relative_to(site_dir).as_posix() + "/"
                  for p in site_dir.rglob("index.html") if "assets" not in p.parts)


def test_tables_and_code_fit_at_1280px(driver, site):
    assert driver.get_window_size()["width"] == 1280
    base, folder = site
    pages = _site_pages(folder)
    assert "benchmarks/" in pages and "mixture/" in pages and len(pages) > 40
    problems = []
    for page in pages:
        driver.get(base + page)
        chromium.wait_ready(driver)
        state = driver.execute_script(_LAYOUT_JS)
        problems += [f"{page or 'index'}: {t} is clipped" for t in state["tables"]]
        problems += [f"{page or 'index'}: code broken over two lines in {c}" for c in state["cells"]]
        if page in ("", "getting_started/"):
            problems += [f"{page or 'index'}: a code line runs past the column: {c!r}" for c in state["code"]]
    assert not problems, "\n".join(problems)


def test_site_search_finds_propagate(driver, site):
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support import expected_conditions as ec
    from selenium.webdriver.support.ui import WebDriverWait

    site, _ = site
    driver.get(site)
    chromium.wait_ready(driver)
    box = WebDriverWait(driver, 10).until(ec.element_to_be_clickable((By.CSS_SELECTOR, "input.md-search__input")))
    box.click()
    box.send_keys("propagate")

    def hrefs(d):
        links = d.find_elements(By.CSS_SELECTOR, ".md-search-result__item a")
        return [a.get_attribute("href") for a in links] or False

    found = WebDriverWait(driver, 15).until(hrefs)
    assert any("/api/propagate/" in h for h in found), f"search for 'propagate' returned {found}"


def test_report_is_self_contained_and_renders(driver, report):
    state = _open(driver, report.as_uri())
    _check_page(state, report.name)
    assert state["typeset"] >= 10, f"only {state['typeset']} equations typeset in the report"
    # the paper's two figures and variances.png (the paper's closure beside the recommended one)
    assert len(state["images"]) == 3 and all(src.startswith("data:image/png") for src, _, _ in state["images"])
    # one file: nothing fetched, from the network or from disk beside it
    assert not [r for r in state["resources"] if not r.startswith("data:")], state["resources"]
    text = driver.find_element("tag name", "body").text
    for heading in ("Model", "Closure", "Monte Carlo", "Versions", "Agreement with the Monte Carlo",
                    "The paper's closure and casmom's recommended one"):
        assert heading in text, heading
    # the verdict first: its box above every section, one row per closure, fully on screen
    box = driver.find_element("css selector", "div.verdict")
    model = driver.find_element("xpath", "//h2[normalize-space()='Model']")
    assert box.location["y"] < model.location["y"]
    rows = box.find_elements("css selector", "tr.agree, tr.disagree")
    assert [r.find_element("css selector", "code").text for r in rows] == ["gaussian", "cumulant:6"]
    assert box.location["y"] + box.size["height"] < 900, "the verdict box does not fit the first screen"
