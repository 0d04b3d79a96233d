"""Protocol-level tests of the lab: a real Lab (viser server + Simulation threads) and a Python websocket
client that speaks viser's wire format, as a browser would, without a browser.

They cover the drag paths (target and obstacle gizmos, out-of-arena drags, a client that vanishes
mid-drag), the GUI command paths (cooperative, controller, play/pause/step/reset), edits while paused,
notifications for rejected commands and faulted controllers, and that a second client sees a first
client's change.
"""

from __future__ import annotations

import math
from collections.abc import Iterator

import numpy as np
import pytest

from app._viser import messages
from app.plots import CHART_SPECS
from app.server import Lab
from app.training import VERSUS_TITLE
from khepera_lab.sim.commands import SetController

from .helpers import free_port, wait_for
from .wire import WireClient, connect, connected, drag, gui_set

TARGET = "/class/target"


@pytest.fixture
def lab() -> Iterator[Lab]:
    with Lab("obstacles", port=free_port(), speed=5.0) as running:
        yield running


@pytest.fixture
def client(lab: Lab) -> Iterator[WireClient]:
    with connected(lab) as wire:
        yield wire


def test_dragging_the_target_moves_the_leaders_goal(lab: Lab, client: WireClient) -> None:
    drag(client, TARGET, [(0.2, 0.3), (0.6, 0.7), (1.0, 0.8)])
    wait_for(lambda: lab.latest.goal == (1.0, 0.8), what="the new target in a frame")
    # The leader's own target point (row 0) is the goal; the followers' slots follow the leader.
    assert tuple(lab.latest.target_points[0]) == (1.0, 0.8)
    assert lab.class_world.scene.active_drags() == frozenset()


def test_a_drag_beyond_the_walls_is_clamped_into_the_arena(lab: Lab, client: WireClient) -> None:
    drag(client, TARGET, [(7.5, -9.0)])
    half_w, half_h = lab.class_world.scenario.arena.width / 2, lab.class_world.scenario.arena.height / 2
    wait_for(lambda: lab.latest.goal == (half_w, -half_h), what="the clamped target")
    t = lab.latest.time
    wait_for(lambda: lab.latest.time > t + 0.2, what="time to advance")


def test_dragging_an_obstacle_moves_it_in_the_world(lab: Lab, client: WireClient) -> None:
    drag(client, "/class/obstacles/obstacle_1", [(0.3, 0.9), (0.5, 1.0)])

    def moved() -> bool:
        spec = next(o for o in lab.latest.obstacles if o.name == "obstacle_1")
        return (spec.x, spec.y) == (0.5, 1.0)

    wait_for(moved, what="the obstacle to move")
    assert len(lab.latest.obstacles) == 2  # both still there, and the world still steps
    t = lab.latest.time
    wait_for(lambda: lab.latest.time > t + 0.2, what="time to advance")


def test_a_browser_closing_mid_drag_breaks_nothing(lab: Lab) -> None:
    first = connect(lab)
    drag(first, TARGET, [(0.5, -0.5), (0.6, -0.6)], end=False)
    wait_for(lambda: TARGET in lab.class_world.scene.active_drags(), what="the drag to start")
    first.close()
    wait_for(lambda: TARGET not in lab.class_world.scene.active_drags(), what="the drag to end with the client")
    second = connect(lab)
    try:
        drag(second, TARGET, [(-0.4, 0.4)])
        wait_for(lambda: lab.latest.goal == (-0.4, 0.4), what="a new drag from another browser")
        assert lab.error is None
    finally:
        second.close()


def test_gui_toggles_and_run_controls_take_effect(lab: Lab, client: WireClient) -> None:
    panels = client.session.panels
    gui_set(client, panels.cooperative, False)
    wait_for(lambda: lab.latest.cooperative is False, what="cooperative off")
    gui_set(client, panels.cooperative, True)
    wait_for(lambda: lab.latest.cooperative is True, what="cooperative on")
    gui_set(client, panels.avoidance, False)
    wait_for(lambda: lab.latest.avoidance_enabled is False, what="Braitenberg off")

    gui_set(client, panels.play_pause, True)  # the button says "Pause" while playing
    wait_for(lambda: lab.class_world.settled, what="pause")
    wait_for(lambda: panels.play_pause.label == "Play", what="the button to offer Play")
    paused_at = lab.latest.time
    # The paused lab keeps redrawing (2 Hz) without stepping: two redraws later time has not moved.
    rendered = lab.class_world.frames_rendered
    wait_for(lambda: lab.class_world.frames_rendered >= rendered + 2, what="two paused redraws")
    assert lab.latest.time == paused_at
    gui_set(client, panels.step_reset, "Step")
    wait_for(lambda: lab.latest.time == pytest.approx(paused_at + 0.05), what="one step")
    gui_set(client, panels.step_reset, "Reset")
    wait_for(lambda: lab.latest.time == 0.0, what="the reset frame, shown while paused")
    # Reset keeps what was changed live: cooperation stays on, Braitenberg stays off.
    assert lab.latest.cooperative is True and lab.latest.avoidance_enabled is False
    gui_set(client, panels.play_pause, True)
    wait_for(lambda: lab.latest.time > 0.3, what="play")


def test_edits_made_while_paused_show_at_once(lab: Lab, client: WireClient) -> None:
    lab.class_world.pause()
    wait_for(lambda: lab.class_world.settled and not lab.latest.preview, what="pause")
    paused_at = lab.latest.time
    drag(client, TARGET, [(1.5, -1.0)])
    wait_for(lambda: lab.latest.goal == (1.5, -1.0), what="the moved target, without a step")
    # A preview shows the world as it is now: after the last stepped frame's period, and no further.
    assert lab.latest.preview and lab.latest.time == pytest.approx(paused_at + 0.05)
    drag(client, "/class/obstacles/obstacle_2", [(0.2, -0.9)])
    wait_for(lambda: any((o.x, o.y) == (0.2, -0.9) for o in lab.latest.obstacles), what="the moved obstacle")
    assert lab.latest.time == pytest.approx(paused_at + 0.05) and lab.class_world.paused


def test_switching_the_follower_controller(lab: Lab, client: WireClient) -> None:
    """The shipped DDPG policy takes over both followers, and Villela (the scenario's tuning) comes back."""
    panels = client.session.panels
    gui_set(client, panels.follower_controller, "DDPG")
    wait_for(lambda: lab.latest.controllers[1:] == ("ddpg", "ddpg"), what="DDPG on both followers")
    assert lab.latest.controllers[0] == "villela"
    assert not any("Controller not changed" in n for n in client.notifications())
    gui_set(client, panels.follower_controller, "Villela")
    wait_for(lambda: lab.latest.controllers[1:] == ("villela", "villela"), what="Villela back")
    assert lab.latest.controller_configs[1] == lab.class_world.scenario.controllers.follower


class _Config:
    def __init__(self, type_name: str) -> None:
        self.type = type_name


def test_a_controller_that_cannot_load_is_refused_and_the_dropdown_reverts(
    lab: Lab, client: WireClient, registered_controller
) -> None:
    def refuse(config, robot):
        raise ValueError("no policy for this test")

    registered_controller("unloadable_test", refuse)
    panels = client.session.panels
    wait_for(lambda: client.session.drawn, what="the panel to show the run")
    lab.loop.post(lambda: setattr(panels.follower_controller, "value", "DDPG"))  # as a browser's pick leaves it
    wait_for(lambda: panels.follower_controller.value == "DDPG", what="the pick")
    lab.class_world.submit(SetController("followers", _Config("unloadable_test")))  # type: ignore[arg-type]
    wait_for(
        lambda: any("Controller not changed: no policy for this test" in n for n in client.notifications()),
        what="the refusal in the browser",
    )
    assert lab.latest.controllers[1:] == ("villela", "villela")
    wait_for(lambda: panels.follower_controller.value == "Villela", what="the dropdown to revert")


class _Exploding:
    """A controller that raises on its 5th call: a user's bug in the middle of a run."""

    name = "exploding"

    def __init__(self) -> None:
        self.calls = 0

    def wheel_speeds(self, observation: object) -> tuple[float, float]:
        self.calls += 1
        if self.calls >= 5:
            raise RuntimeError("boom")
        return 0.05, 0.05

    def reset(self) -> None:
        self.calls = 0


class _NaN:
    name = "nan"

    def wheel_speeds(self, observation: object) -> tuple[float, float]:
        return math.nan, 0.0

    def reset(self) -> None:
        pass


def test_a_controller_error_or_nan_stops_only_that_robot_and_notifies(
    lab: Lab, client: WireClient, registered_controller
) -> None:
    registered_controller("exploding_test", lambda config, robot: _Exploding())
    registered_controller("nan_test", lambda config, robot: _NaN())
    lab.class_world.submit(SetController("follower_1", _Config("exploding_test")))  # type: ignore[arg-type]
    lab.class_world.submit(SetController("follower_2", _Config("nan_test")))  # type: ignore[arg-type]
    wait_for(lambda: None not in lab.latest.controller_failures[1:], what="both followers stopped")
    wait_for(
        lambda: len([n for n in client.notifications() if "Robot stopped" in n]) >= 2, what="notifications"
    )
    stopped = lab.latest.poses[1:].copy()
    leader_before = lab.latest.poses[0].copy()
    t = lab.latest.time
    frame = wait_for(lambda: lab.latest if lab.latest.time > t + 1.0 else None, what="a second to pass")
    assert np.allclose(frame.wheel_speeds[1:], 0.0)
    assert np.allclose(frame.poses[1:, :2], stopped[:, :2], atol=1e-3)
    assert np.linalg.norm(frame.poses[0, :2] - leader_before[:2]) > 1e-3 or frame.arrived
    assert "boom" in frame.controller_failures[1] and "non-finite" in frame.controller_failures[2]


def test_a_second_browser_sees_the_first_ones_change(lab: Lab, client: WireClient) -> None:
    other = connect(lab)
    try:
        uuid = other.uuid_of("Cooperative")  # the other browser's own checkbox
        gui_set(client, client.session.panels.cooperative, False)

        def seen_by_other() -> bool:
            updates = [m for m in other.messages("GuiUpdateMessage") if m["uuid"] == uuid]
            return bool(updates) and updates[-1]["updates"].get("value") is False

        wait_for(seen_by_other, what="the change in the other browser")
        drag(client, TARGET, [(0.9, -0.9)])

        def gizmo_moved_for_other() -> bool:
            moves = [m for m in other.messages("SetPositionMessage") if m["name"] == TARGET]
            return bool(moves) and tuple(moves[-1]["position"][:2]) == (0.9, -0.9)

        wait_for(gizmo_moved_for_other, what="the target gizmo to move in the other browser")
    finally:
        other.close()


def test_scene_click_on_the_floor_places_the_target(lab: Lab, client: WireClient) -> None:
    # A ray from above, pointing down at (0.7, -0.2).
    client.send(
        messages.ScenePointerMessage(
            event_type="click",
            ray_origin=(0.7, -1.2, 2.0),
            ray_direction=(0.0, 0.5, -1.0),
            screen_pos=((0.5, 0.5),),
            modifier=None,
        )
    )
    wait_for(lambda: lab.latest.goal == pytest.approx((0.7, -0.2)), what="the clicked target")


def test_add_turn_and_remove_obstacles_from_the_panel(lab: Lab, client: WireClient) -> None:
    panels = client.session.panels
    assert panels.remove_obstacle.disabled  # nothing chosen yet
    gui_set(client, panels.add_obstacle, "Box")
    wait_for(lambda: any(o.name == "box_1" for o in lab.latest.obstacles), what="a new box")
    wait_for(lambda: "box_1" in lab.class_world.scene.obstacle_gizmos, what="its gizmo")
    wait_for(lambda: "box_1" in panels.obstacle_choice.options, what="its name in the panel")
    gui_set(client, panels.obstacle_choice, "box_1")
    wait_for(lambda: not panels.obstacle_angle.disabled, what="the angle slider for a box")
    gui_set(client, panels.obstacle_angle, 45)
    box = lambda: next(o for o in lab.latest.obstacles if o.name == "box_1")  # noqa: E731
    wait_for(lambda: box().angle == pytest.approx(math.radians(45)), what="the box to turn")
    gui_set(client, panels.obstacle_choice, "obstacle_1")
    wait_for(lambda: not panels.remove_obstacle.disabled, what="Remove to be enabled")
    gui_set(client, panels.remove_obstacle, True)
    wait_for(lambda: all(o.name != "obstacle_1" for o in lab.latest.obstacles), what="the removal")
    wait_for(lambda: "obstacle_1" not in lab.class_world.scene.obstacle_gizmos, what="its gizmo gone")


def test_the_live_chart_is_drawn_inside_its_folder(lab: Lab, client: WireClient) -> None:
    """Each chart, whenever it is first shown, goes in "Live plots" (it once landed below the whole panel)."""
    wait_for(lambda: client.session.drawn, what="the panel")
    folder = wait_for(
        lambda: next((m for m in client.messages("GuiFolderMessage") if m["props"]["label"] == "Live plots"), None),
        what="the Live plots folder",
    )
    for chart, (title, _) in CHART_SPECS.items():
        gui_set(client, "Chart", chart)
        wait_for(
            lambda t=title: any(m["props"]["title"] == t for m in client.messages("GuiUplotMessage")),
            what=f"the {chart} chart",
        )
    charts = client.messages("GuiUplotMessage")
    # The three charts, and the Training panel's two (a single-user lab: this browser may train).
    titles = sorted(m["props"]["title"] for m in charts)
    training_charts = ["Learning curve (training episodes)", VERSUS_TITLE]
    assert titles == sorted([title for title, _ in CHART_SPECS.values()] + training_charts)
    assert {m["container_uuid"] for m in charts} == {folder["uuid"]}
