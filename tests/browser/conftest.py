"""Fixtures for the browser tests: Debian's Chromium driven by Playwright, and a running lab.

The lab runs in this process on a free port of 127.0.0.1 and is stopped after the module's tests. The
browser is never downloaded: it is /usr/bin/chromium, headless, with software WebGL (fine for
functional checks, meaningless for frame rates).
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from playwright.sync_api import Browser, BrowserContext, Page, sync_playwright

from app.server import Lab
from tests.helpers import free_port, wait_for

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = [
    "--headless=new",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]
VIEWPORT = {"width": 1100, "height": 700}
PAGE_DEADLINE_MS = 120_000
"""How long a page may take to load and draw its panel. A deadline, not an expectation: here it takes
15 s (software WebGL on 2 cores), and on a loaded CI machine of the same kind over 30 s."""
RENDER_HZ = 10.0
"""The labs of the browser tests draw 10 frames a second, not 30: viser's page renders only when told
something changed, and software WebGL at 30 Hz kept Chromium's main thread so busy that every Playwright
action waited on it (the browser tests were a third of CI's time)."""
ACTION_DEADLINE_MS = 90_000
"""Playwright's deadline for every click, fill and wait of a page (its own default is 30 s)."""
# The viser client itself warns when WebGL runs in software; that is this machine, not the lab.
IGNORED_CONSOLE = ("GL Driver Message", "THREE.Clock", "Software WebGL")


@pytest.fixture(scope="session")
def browser() -> Iterator[Browser]:
    with sync_playwright() as playwright:
        chromium = playwright.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS, timeout=PAGE_DEADLINE_MS)
        yield chromium
        chromium.close()


@pytest.fixture(scope="module")
def lab() -> Iterator[Lab]:
    with Lab("formation", port=free_port(), speed=2.0, render_hz=RENDER_HZ) as running:
        # Software WebGL draws the big control surfaces at a few frames per second, which makes every
        # Playwright action wait; the surface has its own test, the browser tests hide it.
        running.class_world.view.surface = False
        yield running


class LabPage:
    """One browser tab on the lab, with its console errors and the camera it reports to the server."""

    def __init__(self, lab: Lab, page: Page, query: str = "") -> None:
        self.lab = lab
        self.page = page
        self.errors: list[str] = []
        page.on("console", self._console)
        page.on("pageerror", lambda error: self.errors.append(f"pageerror: {error}"))
        known = set(lab.server.get_clients())
        page.goto(lab.url.rstrip("/") + "/" + query)
        page.get_by_text("Cooperative").first.wait_for(timeout=PAGE_DEADLINE_MS)
        new = wait_for(lambda: set(lab.server.get_clients()) - known, timeout=60, what="the page to connect")
        self.client_id = min(new)  # type: ignore[type-var]

    def _console(self, message) -> None:
        if message.type == "error" and not any(text in message.text for text in IGNORED_CONSOLE):
            self.errors.append(message.text)

    @property
    def client(self):
        return self.lab.server.get_clients()[self.client_id]

    def project(self, world: tuple[float, float, float]) -> tuple[float, float]:
        """Pixel (x, y) of a world point, through the camera pose this tab reports (OpenCV convention)."""
        camera = self.client.camera
        w, x, y, z = camera.wxyz
        rotation = np.array(
            [
                [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
            ]
        )
        in_camera = rotation.T @ (np.asarray(world) - camera.position)
        focal = (camera.image_height / 2) / np.tan(camera.fov / 2)
        u = camera.image_width / 2 + focal * in_camera[0] / in_camera[2]
        v = camera.image_height / 2 + focal * in_camera[1] / in_camera[2]
        scale = VIEWPORT["width"] / camera.image_width
        return float(u * scale), float(v * scale)

    def screenshot(self, path: Path) -> Path:
        self.page.screenshot(path=str(path))
        return path


def new_context(browser: Browser, **options) -> BrowserContext:
    """A fresh browser profile at the tests' viewport, with the tests' deadline on every action."""
    context = browser.new_context(viewport=VIEWPORT, **options)
    context.set_default_timeout(ACTION_DEADLINE_MS)
    return context


@pytest.fixture(scope="module")
def lab_page(browser: Browser, lab: Lab) -> Iterator[LabPage]:
    context = new_context(browser)
    yield LabPage(lab, context.new_page())
    context.close()


@pytest.fixture
def second_page(browser: Browser, lab: Lab) -> Iterator[LabPage]:
    context = new_context(browser)
    yield LabPage(lab, context.new_page())
    context.close()
