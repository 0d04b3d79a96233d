"""The page a class looks at, in Chromium at a laptop's, a 16:10 and a 1080p window: the arena and both
control surfaces framed whole, beside the panel and not under it, neither surface covering the other or
the arena, and their tick labels drawn at a readable size. Screenshots of each go to
``KHEPERA_SCREENSHOTS`` (default: the test's temporary folder).

Where things land is computed from the camera the page itself reports (pose, field of view, canvas
size), so the geometry is the browser's; the pixels are checked on a screenshot of the same page.
"""

from __future__ import annotations

import math
import os
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from playwright.sync_api import Browser

from app.framing import CameraPose, frame_view, free_width, project
from app.scene import scene_extent
from app.server import Lab
from app.surface_view import SURFACE_DEPTH, SURFACE_OFFSETS, SURFACE_WIDTH, surface_origin
from tests.browser.conftest import ACTION_DEADLINE_MS, PAGE_DEADLINE_MS
from tests.helpers import free_port, wait_for

pytestmark = [pytest.mark.browser, pytest.mark.slow]

WINDOWS = [(1366, 768), (1600, 1000), (1920, 1080)]


@pytest.fixture(scope="module")
def lab() -> Iterator[Lab]:
    # At the lab's own 30 Hz (not the other browser tests' 10): at 10 frames a second viser's page reads
    # its frame rate as low and renders at a lowered resolution, which blurs the text this test measures.
    with Lab("obstacles", port=free_port(), speed=2.0) as running:
        yield running


@pytest.fixture(scope="module")
def screenshots(tmp_path_factory: pytest.TempPathFactory) -> Path:
    folder = Path(os.environ.get("KHEPERA_SCREENSHOTS") or tmp_path_factory.mktemp("screens"))
    folder.mkdir(parents=True, exist_ok=True)
    return folder


def surface_core(arena, wheel: str) -> np.ndarray:
    """The corners of one surface's own box (no labels): what must be seen of it, n × 3."""
    origin = surface_origin(arena)
    return np.array(
        [
            origin + np.array([x, SURFACE_OFFSETS[wheel] + y, z])
            for x in (-SURFACE_WIDTH / 2, SURFACE_WIDTH / 2)
            for y in (-SURFACE_DEPTH / 2, SURFACE_DEPTH / 2)
            for z in (0.05, 0.55)
        ]
    )


def boxes_overlap(a: np.ndarray, b: np.ndarray) -> bool:
    (ax0, ay0), (ax1, ay1) = a.min(axis=0), a.max(axis=0)
    (bx0, by0), (bx1, by1) = b.min(axis=0), b.max(axis=0)
    return ax0 < bx1 and bx0 < ax1 and ay0 < by1 and by0 < ay1


@pytest.mark.parametrize(("width", "height"), WINDOWS, ids=[f"{w}x{h}" for w, h in WINDOWS])
def test_arena_and_surfaces_are_framed_whole_beside_the_panel(
    browser: Browser, lab: Lab, screenshots: Path, width: int, height: int
) -> None:
    context = browser.new_context(viewport={"width": width, "height": height})
    context.set_default_timeout(ACTION_DEADLINE_MS)
    try:
        page = context.new_page()
        known = set(lab.sessions)
        page.goto(lab.url)
        page.get_by_text("Cooperative").first.wait_for(timeout=PAGE_DEADLINE_MS)
        session = wait_for(lambda: next((s for c, s in list(lab.sessions.items()) if c not in known), None))
        wait_for(lambda: session.css_width == width, what="the page to report its width")
        arena = lab.class_world.arena
        points = scene_extent(arena, surfaces=True)

        def framed() -> CameraPose | None:
            camera = session.client.camera
            expected = frame_view(
                points,
                camera.fov,
                camera.image_width,
                camera.image_height,
                free=free_width(camera.image_width, width),
            )
            shown = CameraPose(tuple(camera.position), tuple(camera.look_at))
            return shown if np.allclose(shown.look_at, expected.look_at, atol=1e-3) else None

        pose = wait_for(framed, what="the page's camera to be the framed one")
        camera = session.client.camera
        css = width / camera.image_width  # canvas pixels to CSS pixels

        def to_css(world: np.ndarray) -> np.ndarray:
            return project(world, pose, camera.fov, camera.image_width, camera.image_height) * css

        # Every extreme point of the arena's walls and of the surfaces (with their labels) is on the page
        # and over the 3D canvas: not under the panel.
        every = to_css(points)
        assert np.all(np.isfinite(every))
        assert np.all(every >= 0) and np.all(every[:, 0] <= width) and np.all(every[:, 1] <= height)
        on_canvas = page.evaluate(
            "points => points.map(([x, y]) => document.elementFromPoint(x, y)?.tagName ?? null)",
            [[float(x), float(y)] for x, y in every],
        )
        assert all(tag == "CANVAS" for tag in on_canvas), on_canvas
        # Neither surface covers the other or the arena.
        wall = arena.width / 2 + arena.wall_thickness, arena.height / 2 + arena.wall_thickness
        arena_box = to_css(
            np.array([(x, y, z) for x in (-wall[0], wall[0]) for y in (-wall[1], wall[1]) for z in (0.0, 0.1)])
        )
        left, right = to_css(surface_core(arena, "v_L")), to_css(surface_core(arena, "v_R"))
        assert not boxes_overlap(left, right)
        assert not boxes_overlap(left, arena_box) and not boxes_overlap(right, arena_box)
        # Large: the scene fills the free part of the window (its wider side at least 80 %).
        free = free_width(width, width)
        span = every.max(axis=0) - every.min(axis=0)
        assert max(span[0] / free, span[1] / height) > 0.8

        shot = screenshots / f"projector_{width}x{height}.png"
        found: dict[str, object] = {}

        def drawn_and_readable() -> bool:
            """Whether a screenshot taken now shows each surface where it was projected (its red or blue
            shading is there) and, under each surface's near edge, the "e 0" tick with its digit at least
            7 px tall (8-9 px at full resolution): the size of the panel's own text at every window size
            (the ticks were 0.04 m tall in the scene: 5-6 px here). The page draws labels over a few
            renders, so this is awaited."""
            page.screenshot(path=str(shot))
            rgb = np.asarray(Image.open(shot).convert("RGB")).astype(int)
            for wheel, corners in (("v_L", left), ("v_R", right)):
                (x0, y0), (x1, y1) = corners.min(axis=0).astype(int), corners.max(axis=0).astype(int)
                patch = rgb[y0:y1, x0:x1]
                tinted = int((np.abs(patch[..., 0] - patch[..., 2]) > 40).sum())
                anchor = to_css(surface_origin(arena)[None, :] + np.array([[0.0, SURFACE_OFFSETS[wheel] - 0.5, 0.3]]))
                x, y = int(anchor[0, 0]), int(anchor[0, 1])
                text = rgb[y + 3 : y + 20, x - 30 : x + 30]  # below the zero-speed edge's line, above the next
                # Text is dark grey; where the page lowered its resolution (a slow machine) it is blurred
                # lighter, so "dark" is below 170 (the surfaces' shading and the floor are lighter still).
                rows = np.nonzero((text.max(axis=2) < 170).any(axis=1))[0]
                tall = int(rows.max() - rows.min() + 1) if rows.size else 0
                found[wheel] = {"tinted": tinted, "area": patch.shape[0] * patch.shape[1], "digit_px": tall}
                if tinted <= 0.05 * patch.shape[0] * patch.shape[1] or tall < 7:
                    return False
            return True

        try:
            wait_for(drawn_and_readable, timeout=90, what="the surfaces and their ticks on screen")
        except AssertionError as error:
            raise AssertionError(f"{error}: {found}") from None
        assert math.isfinite(camera.fov)
    finally:
        context.close()
