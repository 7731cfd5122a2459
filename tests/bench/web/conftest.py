"""A real browser for the pages: Playwright's Python package driving the distribution's Chromium
(no browser download), one per session; under CI a missing browser is a failure, not a skip."""

from __future__ import annotations

import os
import shutil
import tempfile
from collections.abc import Iterator

import pytest

CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync"]


def chromium_path() -> str | None:
    for candidate in (os.environ.get("COMPASS_CHROMIUM"), "/usr/bin/chromium", shutil.which("chromium"),
                      shutil.which("chromium-browser")):
        if candidate and os.path.isfile(candidate) and os.access(candidate, os.X_OK):
            return candidate
    return None


def _missing(why: str) -> None:
    if os.environ.get("CI"):
        pytest.fail(f"CI needs {why}: .ci/run installs chromium and the dev extra installs playwright")
    pytest.skip(f"{why} (apt-get install chromium; pip install -e '.[dev]')")


@pytest.fixture(scope="session")
def browser() -> Iterator:
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        _missing("the playwright Python package")
    path = chromium_path()
    if path is None:
        _missing("a Chromium browser (/usr/bin/chromium)")
    profile = tempfile.mkdtemp(prefix="compass-chromium-")
    with sync_playwright() as p:
        # a persistent context gives the fresh --user-data-dir; each test opens its own pages in it
        context = p.chromium.launch_persistent_context(profile, executable_path=path, headless=True,
                                                       args=CHROMIUM_ARGS, viewport={"width": 1400, "height": 1000})
        try:
            yield context
        finally:
            context.close()
            shutil.rmtree(profile, ignore_errors=True)


class ConsoleLog:
    """Every console error and uncaught exception of the pages it watches."""

    def __init__(self) -> None:
        self.errors: list[str] = []

    def watch(self, page) -> None:
        page.on("console", lambda m: self.errors.append(f"console {m.type}: {m.text}") if m.type == "error" else None)
        page.on("pageerror", lambda e: self.errors.append(f"page error: {e}"))


@pytest.fixture
def console() -> ConsoleLog:
    return ConsoleLog()
