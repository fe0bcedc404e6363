"""Headless Chromium for the browser test and the documentation screenshots.

Debian's ``chromium`` and ``chromium-driver`` (``apt-get install -y chromium chromium-driver``)
driven by Selenium through the system chromedriver: nothing is downloaded, no browser build
of Selenium's or Playwright's own. Pages are served from a folder by a local HTTP server on
127.0.0.1 (the site's search runs in a web worker that fetches its index, which a browser
refuses on ``file://``); a report is opened from disk as a user would.

As a script, it screenshots pages of a folder::

    python tests/chromium.py SITE_DIR theory/ /tmp/theory.png [PATH OUT.png ...]
"""

from __future__ import annotations

import contextlib
import functools
import http.server
import shutil
import tempfile
import threading
from collections.abc import Iterator
from pathlib import Path

CHROMIUM_CANDIDATES = ("/usr/bin/chromium", "/usr/bin/chromium-browser")
DRIVER_CANDIDATES = ("/usr/bin/chromedriver", "/usr/lib/chromium/chromedriver")

#: flags for a quiet, reproducible headless run: no GPU, no sandbox (CI runs as root), no
#: network of its own (updates, sync, QUIC), and a fresh profile per browser.
FLAGS = (
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--hide-scrollbars",
)


def find(candidates: tuple[str, ...], name: str) -> str | None:
    for path in candidates:
        if Path(path).is_file():
            return path
    return shutil.which(name)


def missing() -> str | None:
    """Why the browser cannot run here (``None`` when it can)."""
    try:
        import selenium  # noqa: F401
    except ImportError:
        return "selenium is not installed (python -m pip install -e '.[test]')"
    if find(CHROMIUM_CANDIDATES, "chromium") is None:
        return "chromium is not installed (apt-get install -y chromium chromium-driver)"
    if find(DRIVER_CANDIDATES, "chromedriver") is None:
        return "chromedriver is not installed (apt-get install -y chromium-driver)"
    return None


@contextlib.contextmanager
def browser(width: int = 1280, height: int = 900) -> Iterator:
    """A Selenium Chrome driver on Debian's Chromium, with the browser console recorded
    (``driver.get_log("browser")``) and a fresh profile removed afterwards."""
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    why = missing()
    if why:
        raise RuntimeError(why)
    profile = tempfile.mkdtemp(prefix="casmom-chromium-")
    opts = webdriver.ChromeOptions()
    opts.binary_location = find(CHROMIUM_CANDIDATES, "chromium")
    for flag in FLAGS:
        opts.add_argument(flag)
    opts.add_argument(f"--user-data-dir={profile}")
    opts.add_argument(f"--window-size={width},{height}")
    opts.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    driver = webdriver.Chrome(service=Service(executable_path=find(DRIVER_CANDIDATES, "chromedriver")), options=opts)
    try:
        yield driver
    finally:
        driver.quit()
        shutil.rmtree(profile, ignore_errors=True)


class _QuietHandler(http.server.SimpleHTTPRequestHandler):
    def log_message(self, format, *args):  # noqa: A002 - the base class's name
        pass


@contextlib.contextmanager
def serve(folder: str | Path) -> Iterator[str]:
    """Serve ``folder`` on 127.0.0.1 (a free port) for the duration; yields the base URL."""
    handler = functools.partial(_QuietHandler, directory=str(folder))
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        yield f"http://127.0.0.1:{server.server_address[1]}/"
    finally:
        server.shutdown()
        server.server_close()
        thread.join(timeout=5)


def wait_ready(driver, timeout: float = 10.0) -> None:
    """Wait until the page has loaded, its fonts are in and its math is typeset."""
    from selenium.webdriver.support.ui import WebDriverWait

    WebDriverWait(driver, timeout).until(lambda d: d.execute_script("return document.readyState") == "complete")
    driver.execute_async_script(
        "const done = arguments[arguments.length - 1]; document.fonts.ready.then(() => done());"
    )
    WebDriverWait(driver, timeout).until(
        lambda d: d.execute_script("return !document.querySelector('.arithmatex:not([data-typeset])')")
    )


def screenshot(driver, url: str, out: str | Path, height: int | None = None) -> None:
    """Open ``url`` and save a PNG of a ``height`` CSS pixels high window on it (from the
    top, or from the anchor of a ``#fragment``), or of the whole page when ``None``."""
    width = driver.get_window_size()["width"]
    if height:
        driver.set_window_size(width, height)
    driver.get(url)
    wait_ready(driver)
    if not height:
        driver.set_window_size(width, driver.execute_script("return document.documentElement.scrollHeight"))
    if "#" in url:
        driver.execute_script("document.getElementById(arguments[0]).scrollIntoView()", url.split("#", 1)[1])
    wait_ready(driver)
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    driver.save_screenshot(str(out))


if __name__ == "__main__":
    import sys

    folder, *pairs = sys.argv[1:]
    if not pairs or len(pairs) % 2:
        raise SystemExit(__doc__)
    with serve(folder) as base, browser() as drv:
        for path, out in zip(pairs[::2], pairs[1::2], strict=True):
            screenshot(drv, base + path, out, height=1400)
            print(out)
