"""Headless Chromium for the browser tests (selenium + Debian's chromium and chromium-driver).

``needs_browser`` marks a test ``browser`` and skips it where Chromium, its driver or selenium is
missing (``scripts/setup.sh`` installs all three). WebGL runs on SwiftShader (software).
"""

from __future__ import annotations

import io
import json
import shutil
from contextlib import contextmanager

import numpy as np
import pytest

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser") or shutil.which("google-chrome")
CHROMEDRIVER = shutil.which("chromedriver")
try:
    import selenium  # noqa: F401

    HAVE_SELENIUM = True
except ImportError:
    HAVE_SELENIUM = False

_why = [w for w, ok in (("chromium", CHROMIUM), ("chromedriver", CHROMEDRIVER), ("selenium", HAVE_SELENIUM)) if not ok]
MISSING = ", ".join(_why)


def needs_browser(fn):
    """Mark ``fn`` a ``browser`` test, skipped (with the reason) where a browser part is missing."""
    skip = pytest.mark.skipif(
        bool(_why), reason=f"browser test: {MISSING} not installed (bash scripts/setup.sh installs them)"
    )
    return pytest.mark.browser(skip(fn))


CHROME_ARGS = [
    "--headless=new",
    "--no-sandbox",
    "--disable-dev-shm-usage",
    "--use-angle=swiftshader",
    "--enable-unsafe-swiftshader",
    "--window-size=1280,900",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]


@contextmanager
def chrome():
    """A headless Chromium driven by selenium, with the browser console and performance logs."""
    from selenium import webdriver

    opts = webdriver.ChromeOptions()
    opts.binary_location = CHROMIUM
    for a in CHROME_ARGS:
        opts.add_argument(a)
    opts.set_capability("goog:loggingPrefs", {"browser": "ALL", "performance": "ALL"})
    driver = webdriver.Chrome(options=opts, service=webdriver.ChromeService(executable_path=CHROMEDRIVER))
    driver.set_page_load_timeout(60)
    try:
        yield driver
    finally:
        driver.quit()


def console_errors(driver) -> list[dict]:
    """Console entries of level SEVERE (errors, uncaught exceptions, failed loads)."""
    return [e for e in driver.get_log("browser") if e.get("level") == "SEVERE"]


def requested_urls(driver) -> list[str]:
    """Every URL the page asked the network stack for (Chrome's performance log)."""
    urls = []
    for e in driver.get_log("performance"):
        msg = json.loads(e["message"])["message"]
        if msg.get("method") == "Network.requestWillBeSent":
            urls.append(msg["params"]["request"]["url"])
        elif msg.get("method") == "Network.webSocketCreated":
            urls.append(msg["params"]["url"])
    return urls


def wait_for(fn, timeout: float = 60.0, step: float = 0.2):
    """Poll ``fn()`` until it returns something truthy; that value, or None after ``timeout``."""
    import time

    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        v = fn()
        if v:
            return v
        time.sleep(step)
    return None


def png_stats(png: bytes) -> tuple[tuple[int, int], float, int]:
    """(width, height), pixel standard deviation (0..255) and number of distinct colours."""
    from PIL import Image

    im = np.asarray(Image.open(io.BytesIO(png)).convert("RGB"))
    n_colors = len(np.unique(im.reshape(-1, 3), axis=0))
    return (im.shape[1], im.shape[0]), float(im.std()), n_colors
