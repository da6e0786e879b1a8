"""Headless Chromium for the page's browser tests and benchmarks (Selenium and Debian's
``chromium`` + ``chromium-driver``; nothing is downloaded: the driver is named, so Selenium's
manager never runs). Not used by the server itself; ``selenium`` is a test dependency.
"""

from __future__ import annotations

import shutil

#: what a machine without a network needs: no background connections, no first-run work
CHROMIUM_FLAGS = ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                  "--disable-background-networking", "--disable-component-update", "--disable-sync",
                  "--disable-dev-shm-usage")


def chromium_paths() -> tuple[str | None, str | None]:
    """(chromium, chromedriver) on PATH, or None for each that is missing."""
    return shutil.which("chromium") or shutil.which("chromium-browser"), shutil.which("chromedriver")


def launch(window=(1400, 1100)):
    """A Selenium WebDriver on headless Chromium."""
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    exe, driver = chromium_paths()
    if exe is None or driver is None:
        raise RuntimeError("needs chromium and chromedriver: apt-get install chromium chromium-driver")
    opts = webdriver.ChromeOptions()
    opts.binary_location = exe
    for a in CHROMIUM_FLAGS + (f"--window-size={window[0]},{window[1]}",):
        opts.add_argument(a)
    d = webdriver.Chrome(service=Service(driver), options=opts)
    d.set_script_timeout(30)
    return d


def drag_on(d, element, points, size, step_ms: int = 30) -> None:
    """Press at the first point, move through the others, release, as a mouse does.

    ``points`` are in the element's drawing coordinates, ``size`` = (w, h) of that drawing
    (e.g. the reference frame's pixels of a canvas that shows it scaled); Selenium's offsets
    are from the element's centre in CSS pixels.
    """
    from selenium.webdriver.common.action_chains import ActionChains

    w, h = d.execute_script("const r = arguments[0].getBoundingClientRect(); return [r.width, r.height];", element)
    kx, ky = w / size[0], h / size[1]
    off = [(int(round(x * kx - w / 2)), int(round(y * ky - h / 2))) for x, y in points]
    chain = ActionChains(d, duration=step_ms).move_to_element_with_offset(element, *off[0]).click_and_hold()
    for (x0, y0), (x1, y1) in zip(off, off[1:]):
        chain = chain.move_by_offset(x1 - x0, y1 - y0)
    chain.release().perform()
