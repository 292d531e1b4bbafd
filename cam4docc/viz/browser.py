"""Headless Chromium driving the HTML viewer, for its tests and ``benchmarks/bench_viewer.py``.

Uses playwright (the ``test`` extra) with the system's Chromium (Debian: ``apt-get install
chromium``); it never downloads a browser. ``CAM4DOCC_CHROMIUM`` names another executable.
Page errors and console errors are collected, so a caller can fail on them::

    with open_viewer("viewer.html") as (page, errors):
        set_frame(page, 2)
        pixels = screenshot(page, "#plot")
"""

from __future__ import annotations

import contextlib
import io as _io
import os
import shutil
from pathlib import Path
from typing import Iterator

import numpy as np

#: Chromium flags: no sandbox (containers), no GPU (WebGL in software through SwiftShader), and
#: none of the background connections a closed network refuses.
CHROMIUM_FLAGS = (
    "--no-sandbox", "--disable-gpu", "--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--disable-quic",
    "--no-first-run", "--disable-background-networking", "--disable-component-update", "--disable-sync",
)


def find_chromium() -> str | None:
    """The Chromium executable: ``$CAM4DOCC_CHROMIUM``, else the first of chromium,
    chromium-browser, google-chrome on PATH; None when there is none."""
    named = os.environ.get("CAM4DOCC_CHROMIUM")
    if named:
        return named
    return next((path for name in ("chromium", "chromium-browser", "google-chrome") if (path := shutil.which(name))),
                None)


@contextlib.contextmanager
def open_viewer(path: str | os.PathLike, width: int = 1400, height: int = 1000,
                timeout_s: float = 120.0) -> Iterator[tuple[object, list[str]]]:
    """Open a viewer file in headless Chromium (a fresh profile) and wait for its first picture.
    Yields (playwright page, list of page and console errors, growing while it is open)."""
    import tempfile

    from playwright.sync_api import sync_playwright

    executable = find_chromium()
    if executable is None:
        raise FileNotFoundError("no Chromium found (apt-get install chromium, or set CAM4DOCC_CHROMIUM)")
    errors: list[str] = []
    with tempfile.TemporaryDirectory(prefix="cam4docc-chromium-") as profile, sync_playwright() as playwright:
        context = playwright.chromium.launch_persistent_context(
            profile, executable_path=executable, headless=True, args=list(CHROMIUM_FLAGS),
            viewport={"width": width, "height": height})
        try:
            page = context.new_page()
            page.on("pageerror", lambda error: errors.append(f"page error: {error}"))
            page.on("console", lambda message: errors.append(f"console {message.type}: {message.text}")
                    if message.type == "error" else None)
            page.goto(Path(path).resolve().as_uri())
            page.wait_for_function("window.cam4docc && window.cam4docc.firstRender !== null",
                                   timeout=timeout_s * 1000)
            yield page, errors
        finally:
            context.close()


def wait_drawn(page, renders: int, timeout_s: float = 60.0) -> None:
    """Wait until the viewer has drawn more than ``renders`` pictures in all (see ``renders``)."""
    page.wait_for_function(f"window.cam4docc.renders > {int(renders)}", timeout=timeout_s * 1000)


def renders(page) -> int:
    """How many pictures the viewer has drawn so far."""
    return int(page.evaluate("window.cam4docc.renders"))


def set_frame(page, t: int) -> None:
    """Move the time slider to output frame ``t`` as a user would, and wait for the picture."""
    before = renders(page)
    page.eval_on_selector("#time", "(slider, t) => { slider.value = t; slider.dispatchEvent(new Event('input')); }", t)
    wait_drawn(page, before)


def click(page, selector: str) -> None:
    """Click a control (a toggle or button) and wait for the picture it changes."""
    before = renders(page)
    page.click(selector)
    wait_drawn(page, before)


def screenshot(page, selector: str) -> np.ndarray:
    """uint8 H x W x 3 pixels of one element of the page."""
    from PIL import Image

    return np.asarray(Image.open(_io.BytesIO(page.locator(selector).screenshot())).convert("RGB"))
