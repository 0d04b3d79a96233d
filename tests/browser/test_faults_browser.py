"""The Faults panel in a real browser: turn the radio's packet loss up to 100 % and watch the leader →
follower link lines fade from bright cyan (and the follower drop out of d_s), then bring the radio back."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from PIL import Image

from app.look import LINK_Z
from app.server import Lab
from tests.browser.conftest import LabPage, wait_for
from tests.browser.test_lab_browser import pytestmark  # noqa: F401  (browser, slow)


def link_pixels(lab_page: LabPage, path: Path, radius: int = 14) -> int:
    """Pixels of a fresh radio link's cyan (look.LINK_COLOUR, lightened by the renderer) around the
    middle of each leader → follower line, in a screenshot taken now."""
    frame = lab_page.lab.latest
    middles = [(frame.poses[0, :2] + frame.poses[i, :2]) / 2 for i in range(1, frame.robot_count)]
    pixels = [lab_page.project((float(m[0]), float(m[1]), LINK_Z)) for m in middles]
    rgb = np.asarray(Image.open(lab_page.screenshot(path)).convert("RGB")).astype(int)
    count = 0
    for x, y in pixels:
        x, y = round(x), round(y)
        patch = rgb[max(0, y - radius) : y + radius, max(0, x - radius) : x + radius]
        r, g, b = patch[..., 0], patch[..., 1], patch[..., 2]
        count += int(np.sum((b - r > 70) & (g - r > 40)))
    return count


def slide_to_end(lab_page: LabPage, label: str, key: str) -> None:
    """Move the slider labelled ``label`` to its maximum (``End``) or minimum (``Home``) by keyboard."""
    page = lab_page.page
    slider_id = page.locator("label", has_text=label).first.get_attribute("for")
    thumb = page.locator(f"[id='{slider_id}'] [role=slider]")
    thumb.focus()
    thumb.press(key)


def test_packet_loss_makes_the_link_lines_go_stale(lab_page: LabPage, lab: Lab, tmp_path: Path) -> None:
    page = lab_page.page
    page.get_by_text("Faults", exact=True).first.click()
    page.get_by_text("Packet loss", exact=True).first.wait_for()
    wait_for(
        lambda: link_pixels(lab_page, tmp_path / "links_fresh.png") > 30,
        what="fresh link lines on screen",
    )
    fresh = link_pixels(lab_page, tmp_path / "links_fresh.png")
    slide_to_end(lab_page, "Packet loss", "End")
    wait_for(lambda: lab.latest.faults.packet_loss == 1.0, what="the loss")
    wait_for(lambda: all(lab.latest.dropped[1:]), timeout=30, what="the followers dropped from d_s")
    page.get_by_text("out of d_s", exact=False).first.wait_for()
    wait_for(
        lambda: link_pixels(lab_page, tmp_path / "links_stale.png") < fresh * 0.2,
        what="the link lines to fade",
    )
    assert lab.latest.d_s_seen == 0.0  # the cooperative metric changed: nobody is heard
    slide_to_end(lab_page, "Packet loss", "Home")
    wait_for(lambda: not any(lab.latest.dropped), timeout=30, what="the followers back")
    wait_for(
        lambda: link_pixels(lab_page, tmp_path / "links_back.png") > fresh * 0.5,
        what="fresh link lines again",
    )
    page.get_by_text("Faults", exact=True).first.click()  # fold the panel again for the other tests
    assert lab_page.errors == []
