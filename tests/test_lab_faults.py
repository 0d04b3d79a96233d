"""The lab's Faults panel over the wire: a real Lab and a Python websocket client speaking viser's format.

Packet loss and a blackout make the followers' links stale (the Frame's link ages grow, the link lines
fade, the leader drops silent followers from d_s); the robot buttons stop, wear, kidnap and repair; a
reset keeps the faults set live; a read-only student cannot set any of it.
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import pytest

from app._viser import messages
from app.look import LINK_COLOUR, LINK_DROPPED_COLOUR, link_colours
from app.server import Lab

from .helpers import free_port, wait_for
from .wire import WireClient, connect, connected, gui_set


@pytest.fixture
def lab() -> Iterator[Lab]:
    with Lab("formation", port=free_port(), speed=5.0) as running:
        yield running


@pytest.fixture
def client(lab: Lab) -> Iterator[WireClient]:
    with connected(lab) as wire:
        yield wire


def _links(lab: Lab) -> np.ndarray:
    colours = lab.class_world.scene.link_colours
    assert colours is not None, "no link lines drawn"
    return colours


def test_link_colours_fade_with_age_and_go_dark_when_dropped() -> None:
    colours = link_colours(np.array([0.0, 1.0, 2.0, 5.0]), np.array([False, False, False, True]), 2.0)
    assert tuple(colours[0]) == LINK_COLOUR
    assert colours[1].tolist() != colours[0].tolist() and colours[1].tolist() != colours[2].tolist()
    assert tuple(colours[3]) == LINK_DROPPED_COLOUR


def test_a_blackout_from_the_panel_makes_links_stale_and_drops_the_followers(lab: Lab, client: WireClient) -> None:
    panels = client.session.panels
    wait_for(lambda: lab.class_world.scene.link_colours is not None, what="link lines")
    assert all(tuple(c) == LINK_COLOUR for c in _links(lab))  # a perfect radio: every link fresh
    gui_set(client, panels.faults.blackout, True)
    wait_for(lambda: lab.latest.faults.blackout is not None, what="the blackout")
    start = lab.latest.faults.blackout[0]
    wait_for(lambda: all(lab.latest.dropped[1:]), timeout=30, what="the followers dropped from d_s")
    assert lab.latest.time > start + lab.latest.faults.drop_timeout
    assert min(lab.latest.link_age[1:]) > lab.latest.faults.drop_timeout
    wait_for(lambda: all(tuple(c) == LINK_DROPPED_COLOUR for c in _links(lab)), what="dark link lines")
    wait_for(lambda: "out of d_s" in panels.faults.radio_status.content, what="the radio status")
    # The leader no longer waits for anyone: d_s counts only followers it hears.
    assert lab.latest.d_s_seen == 0.0 and lab.latest.d_s > 0.0
    gui_set(client, panels.faults.blackout, False)
    wait_for(lambda: not any(lab.latest.dropped), timeout=30, what="the followers back in d_s")
    wait_for(lambda: all(tuple(c) == LINK_COLOUR for c in _links(lab)), what="fresh link lines again")


def test_packet_loss_ages_links_and_survives_a_reset(lab: Lab, client: WireClient) -> None:
    panels = client.session.panels
    gui_set(client, panels.faults.packet_loss, 0.8)
    gui_set(client, panels.faults.latency, 4)
    wait_for(lambda: lab.latest.faults.latency_steps == 4, what="the faults")
    assert lab.latest.faults.packet_loss == 0.8
    wait_for(lambda: max(lab.latest.link_age[1:]) >= 4 * lab.latest.control_period, what="stale links")
    wait_for(lambda: "loss 80%" in panels.faults.radio_status.content, what="the radio status")
    gui_set(client, panels.step_reset, "Reset")
    wait_for(lambda: lab.class_world.resets >= 2, what="the reset")
    wait_for(lambda: lab.latest.time > 0.5, what="the run to go on")
    assert lab.latest.faults.packet_loss == 0.8 and lab.latest.faults.latency_steps == 4
    assert panels.faults.packet_loss.value == 0.8


def test_robot_buttons_stop_wear_kidnap_and_repair(lab: Lab, client: WireClient) -> None:
    panels = client.session.panels
    wait_for(lambda: panels.faults.fault_robot.options == lab.latest.names, what="the robot choice")
    gui_set(client, panels.faults.fault_robot, "follower_1")
    gui_set(client, panels.faults.robot_fault, "Stop motors")
    index = lab.latest.names.index("follower_1")
    wait_for(lambda: lab.latest.robot_faults[index] is not None, what="the motor failure")
    assert "stop" in lab.latest.robot_faults[index]
    held = lab.latest.poses[index].copy()
    t = lab.latest.time
    wait_for(lambda: lab.latest.time > t + 1.0, what="time to pass")
    assert np.allclose(lab.latest.poses[index], held, atol=0.01)  # it can be pushed, not drive
    gui_set(client, panels.faults.robot_fault, "Wear wheel")
    wait_for(lambda: "wheel" in (lab.latest.robot_faults[index] or ""), what="the worn wheel")
    gui_set(client, panels.faults.robot_fault, "Kidnap")
    wait_for(lambda: lab.class_world.view.kidnap_robot == "follower_1", what="the kidnap to wait for a click")
    client.send(
        messages.ScenePointerMessage(
            event_type="click",
            ray_origin=(-0.9, -1.9, 2.0),
            ray_direction=(0.0, 0.5, -1.0),
            screen_pos=((0.5, 0.5),),
            modifier=None,
        )
    )
    wait_for(lambda: np.hypot(*(lab.latest.poses[index, :2] - (-0.9, -0.9))) < 0.05, what="the kidnapped robot")
    assert lab.class_world.view.kidnap_robot is None
    assert lab.latest.goal != pytest.approx((-0.9, -0.9))  # the click moved the robot, not the target
    gui_set(client, panels.faults.robot_fault, "Repair")
    wait_for(lambda: lab.latest.robot_faults[index] is None, what="the repair")
    assert lab.error is None


def test_a_read_only_student_cannot_set_faults() -> None:
    with Lab("formation", port=free_port(), speed=5.0, classroom=True, teacher_token="t0ken") as lab:
        student = connect(lab)
        try:
            panels = student.session.panels
            wait_for(lambda: student.session.drawn, what="the student's panel")
            faults = panels.faults
            assert faults.blackout.disabled and faults.packet_loss.disabled and not faults.robot_fault.visible
            gui_set(student, panels.faults.blackout, True)
            gui_set(student, panels.faults.robot_fault, "Stop motors")
            t = lab.latest.time
            wait_for(lambda: lab.latest.time > t + 0.5, what="time to pass")
            assert lab.latest.faults.blackout is None
            assert all(fault is None for fault in lab.latest.robot_faults)
        finally:
            student.close()
