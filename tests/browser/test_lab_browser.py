"""The lab in a real browser: headless Chromium on a real lab server, clicking what a teacher clicks."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from app.server import Lab
from khepera_lab.sim.commands import SetController
from tests.browser.conftest import LabPage, wait_for

pytestmark = [pytest.mark.browser, pytest.mark.slow]


def orange_pixels(path: Path) -> int:
    """Pixels of the leader's orange (its body, trail and time marks) in a screenshot."""
    rgb = np.asarray(Image.open(path).convert("RGB")).astype(int)
    r, g, b = rgb[..., 0], rgb[..., 1], rgb[..., 2]
    return int(np.sum((r > 170) & (g > 60) & (g < 170) & (b < 100)))


def orange_pixels_near(path: Path, pixel: tuple[float, float], radius: int = 25) -> int:
    """Leader-orange pixels within ``radius`` pixels of ``pixel`` (x, y) in a screenshot."""
    rgb = np.asarray(Image.open(path).convert("RGB")).astype(int)
    x, y = round(pixel[0]), round(pixel[1])
    patch = rgb[max(0, y - radius) : y + radius, max(0, x - radius) : x + radius]
    r, g, b = patch[..., 0], patch[..., 1], patch[..., 2]
    return int(np.sum((r > 170) & (g > 60) & (g < 170) & (b < 100)))


def test_page_loads_with_scene_and_panels(lab_page: LabPage, tmp_path: Path) -> None:
    page = lab_page.page
    for text in ("Scenario", "Cooperative", "Braitenberg", "Leader", "Followers", "Spacing (m)"):
        assert page.get_by_text(text, exact=True).first.is_visible(), text
    # One Play/Pause button saying what a click does (the run plays), and Step / Reset.
    for button in ("Pause", "Step", "Reset"):
        assert page.get_by_role("button", name=button, exact=True).is_visible(), button
    assert page.get_by_role("button", name="Play", exact=True).count() == 0
    page.get_by_text("Distance", exact=True).first.wait_for()
    page.get_by_text("total", exact=False).first.wait_for()  # the metrics table
    assert page.locator("canvas").first.is_visible()
    # Let the robots drive a little so trails exist, then look at the picture.
    start = lab_page.lab.latest.time
    wait_for(lambda: lab_page.lab.latest.time > start + 3.0, what="the simulation to run")
    wait_for(
        lambda: orange_pixels(lab_page.screenshot(tmp_path / "lab_loaded.png")) > 30,
        what="the leader and its trail to be drawn",
    )
    assert lab_page.errors == []


def test_cooperative_toggle_takes_effect(lab_page: LabPage, lab: Lab) -> None:
    checkbox = lab_page.page.get_by_label("Cooperative")
    before = lab.latest.cooperative
    checkbox.click()
    wait_for(lambda: lab.latest.cooperative is (not before), what="cooperative to flip")
    checkbox.click()
    wait_for(lambda: lab.latest.cooperative is before, what="cooperative to flip back")
    assert lab_page.errors == []


def test_switching_a_controller_takes_effect(lab_page: LabPage, lab: Lab) -> None:
    page = lab_page.page
    page.get_by_label("Followers").click()
    page.get_by_role("option", name="DDPG").click()
    wait_for(lambda: lab.latest.controllers[1:] == ("ddpg", "ddpg"), what="the shipped DDPG policy to run")
    assert page.get_by_text("Controller not changed").count() == 0
    page.get_by_label("Followers").click()
    page.get_by_role("option", name="Villela").click()
    wait_for(lambda: lab.latest.controllers[1] == "villela", what="Villela back")
    assert lab_page.errors == []


def test_play_pause_step_and_reset(lab_page: LabPage, lab: Lab) -> None:
    page = lab_page.page
    page.get_by_role("button", name="Pause", exact=True).click()
    wait_for(lambda: lab.class_world.settled, what="pause")
    page.get_by_role("button", name="Play", exact=True).wait_for()
    paused_at = lab.latest.time
    rendered = lab.class_world.frames_rendered
    wait_for(lambda: lab.class_world.frames_rendered >= rendered + 2, what="two paused redraws")
    assert lab.latest.time == paused_at
    page.get_by_text("paused").first.wait_for()
    page.get_by_role("button", name="Step", exact=True).click()
    wait_for(lambda: lab.latest.time == pytest.approx(paused_at + 0.05), what="one step")
    page.get_by_role("button", name="Reset", exact=True).click()
    wait_for(lambda: lab.latest.time == 0.0, what="the reset")
    assert np.allclose(lab.latest.poses[0, :2], (-0.8, 0.0))
    page.get_by_role("button", name="Play", exact=True).click()
    wait_for(lambda: lab.latest.time > 0.5, what="play")
    page.get_by_role("button", name="Pause", exact=True).wait_for()
    assert lab_page.errors == []


def test_dragging_the_target_turns_the_leader(lab_page: LabPage, lab: Lab) -> None:
    """Grab the target gizmo's y arrow with the mouse and pull it to the leader's left."""
    page = lab_page.page
    resets = lab.class_world.resets
    page.get_by_role("button", name="Reset", exact=True).click()
    wait_for(lambda: lab.class_world.resets > resets, what="a fresh run")
    rendered = lab.class_world.frames_rendered
    wait_for(lambda: lab.class_world.frames_rendered > rendered + 5, what="the fresh run to be drawn")
    tx, ty = lab.latest.goal
    arm = 0.3 * 0.75  # along the arrow of a gizmo of scale 0.3
    grab = lab_page.project((tx, ty + arm, 0.0))
    drop = lab_page.project((tx, ty + arm + 0.9, 0.0))
    leader_before = lab.latest.poses[0].copy()
    page.mouse.move(*grab)
    page.mouse.down()
    for k in range(1, 11):
        page.mouse.move(grab[0] + (drop[0] - grab[0]) * k / 10, grab[1] + (drop[1] - grab[1]) * k / 10)
    page.mouse.up()
    wait_for(lambda: lab.latest.goal[1] > 0.5, what="the target to move to +y")
    x, y = lab.latest.goal
    assert abs(x - tx) < 0.2, "the drag follows the y arrow"
    assert lab.latest.target_points[0][1] == pytest.approx(y)
    # The goal went to the leader's left (its heading was +x): it turns left, towards the new goal.
    assert math.atan2(y - leader_before[1], x - leader_before[0]) > 0.3
    wait_for(
        lambda: float(lab.latest.poses[0, 2]) > float(leader_before[2]) + 0.3, what="the leader to turn left"
    )
    wait_for(lambda: float(lab.latest.poses[0, 1]) > float(leader_before[1]) + 0.05, what="it to drive to +y")
    assert lab_page.errors == []


class _FailingController:
    name = "failing"

    def wheel_speeds(self, observation: object) -> tuple[float, float]:
        raise RuntimeError("deliberate failure")

    def reset(self) -> None:
        pass


class _Config:
    type = "failing_browser_test"


def test_a_failing_controller_shows_a_notification(
    lab_page: LabPage, lab: Lab, registered_controller
) -> None:
    registered_controller("failing_browser_test", lambda config, robot: _FailingController())
    lab.class_world.submit(SetController("follower_2", _Config()))  # type: ignore[arg-type]
    lab_page.page.get_by_text("deliberate failure").first.wait_for()
    assert lab.latest.controller_failures[2] is not None and lab.latest.controller_failures[1] is None
    start = lab.latest.time
    wait_for(lambda: lab.latest.time > start + 0.5, what="the others to run on")
    lab.class_world.submit(SetController("follower_2", lab.class_world.scenario.controllers.follower))
    wait_for(lambda: lab.latest.controller_failures[2] is None, what="the robot back")


def test_two_browsers_see_the_same_change(lab_page: LabPage, second_page: LabPage, lab: Lab) -> None:
    first, second = lab_page.page.get_by_label("Cooperative"), second_page.page.get_by_label("Cooperative")
    before = lab.latest.cooperative
    assert second.is_checked() == before
    first.click()
    wait_for(lambda: lab.latest.cooperative is (not before), what="the simulation to change")
    wait_for(lambda: second.is_checked() == (not before), what="the second browser to show it")
    # And the other way round, for the run controls' status line.
    second_page.page.get_by_role("button", name="Pause", exact=True).click()
    lab_page.page.get_by_text("paused").first.wait_for()
    lab_page.page.get_by_role("button", name="Play", exact=True).wait_for()
    second_page.page.get_by_role("button", name="Play", exact=True).click()
    wait_for(lambda: not lab.class_world.paused, what="play")
    assert lab_page.errors == [] and second_page.errors == []
