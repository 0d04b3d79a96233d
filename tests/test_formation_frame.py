"""The formation's frame (``formation.frame``): the paper's leader frame, or the route frame the suite uses.

In the route frame the slots face the goal as seen from where the leader stood when the goal was set, so a
leader turning on the spot moves no slot; in the leader's frame every slot swings round with it.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from khepera_lab.controllers.base import ExternalWheels
from khepera_lab.deploy.policy import ExportError
from khepera_lab.deploy.sil import check_portable
from khepera_lab.experiments.layouts import FORMATION_FRAME, SuiteConfig, generate_layout
from khepera_lab.model.scenario import builtin_names, load_scenario
from khepera_lab.rl.train import validation_layout
from khepera_lab.sim.batch import BatchedSimulation, batch_ready, unbatched_needs
from khepera_lab.sim.commands import SetTarget
from khepera_lab.sim.formation import route_heading, slot_position
from khepera_lab.sim.simulation import Simulation

from .helpers import refusal_of, scenario

LEADER = {"name": "leader", "role": "leader", "x": 0.0, "y": 0.0, "theta": 0.0}
FOLLOWERS = [
    {"name": "f1", "role": "follower", "x": -0.6, "y": 0.6, "theta": 0.0},
    {"name": "f2", "role": "follower", "x": -0.6, "y": -0.6, "theta": 0.0},
]


def wedge(frame: str, **fields) -> tuple[Simulation, ExternalWheels]:
    """A wedge whose leader faces +x and whose goal lies up and to the right (bearing 45°), and the
    leader's wheels (set from outside; the followers stand still, their wheels 0 too)."""
    sim = Simulation(
        scenario(
            robots=[LEADER, *FOLLOWERS], target={"x": 1.0, "y": 1.0},
            formation={"shape": "wedge", "spacing": 0.5, "frame": frame}, **fields,
        )
    )
    wheels = [ExternalWheels() for _ in range(3)]
    for index, controller in enumerate(wheels):
        sim.install_controller(index, controller)
    return sim, wheels[0]


def turn_on_the_spot(frame: str, steps: int, **fields) -> tuple[Simulation, list[np.ndarray]]:
    """The followers' target points in each of ``steps`` control periods of the leader pivoting."""
    sim, leader = wedge(frame, **fields)
    leader.action = (-0.05, 0.05)
    return sim, [np.array(sim.step().target_points[1:]) for _ in range(steps)]


def test_route_slots_stay_put_while_the_leader_turns_on_the_spot() -> None:
    route, on_route = turn_on_the_spot("route", 40)
    _, on_leader = turn_on_the_spot("leader", 40)
    turned = abs(route.latest.poses[0, 2])
    assert turned > 1.5  # the leader really turned (1.85 rad)
    assert np.abs(on_route[-1] - on_route[1]).max() < 2e-3  # a pure pivot moves no route slot
    assert np.abs(on_leader[-1] - on_leader[1]).max() > 0.1  # the paper's slots swing round


def test_the_route_faces_the_goal_from_the_start_and_from_where_a_new_goal_was_set() -> None:
    sim, _ = wedge("route")
    assert sim.frame_heading == pytest.approx(math.pi / 4)
    leader = sim.scenario.robots[0]
    slot = sim._formation.slots[0]
    sim.step()
    assert np.allclose(sim.latest.target_points[1], slot_position(leader.x, leader.y, math.pi / 4, slot))
    sim.submit(SetTarget(x=0.0, y=-1.0))
    sim.step()
    assert sim.frame_heading == pytest.approx(-math.pi / 2, abs=1e-6)
    assert wedge("leader")[0].frame_heading is None
    assert route_heading((0.3, 0.2, 1.25), (0.3, 0.2)) == 1.25  # on its goal: the leader's own heading


def test_a_follower_with_a_late_radio_places_its_slot_on_the_route_too() -> None:
    _, points = turn_on_the_spot("route", 30, faults={"latency_steps": 4})
    assert np.abs(points[-1] - points[5]).max() < 2e-3


def test_the_suite_runs_the_route_frame_and_the_paper_and_the_recipe_do_not() -> None:
    assert FORMATION_FRAME == "route"
    assert generate_layout(2025, 0).formation.frame == "route"
    assert generate_layout(2025, 0, SuiteConfig(formation_frame="leader")).formation.frame == "leader"
    assert validation_layout(0).formation.frame == "leader"  # the recipe chooses as it was trained
    assert {load_scenario(name).formation.frame for name in builtin_names()} == {"leader"}


def test_the_route_frame_puts_the_final_slots_where_the_layout_checked_them() -> None:
    """The generator keeps the final slots at the straight bearing inside the arena and off every
    obstacle: in the route frame those are the slots the followers are sent to."""
    layout = generate_layout(2025, 3)
    sim = Simulation(layout)
    start, goal = layout.robots[0], (layout.target.x, layout.target.y)
    bearing = math.atan2(goal[1] - start.y, goal[0] - start.x)
    assert sim.frame_heading == pytest.approx(bearing)


def test_the_batch_and_the_robot_program_refuse_the_route_frame_by_name() -> None:
    routed = scenario(formation={"shape": "wedge", "frame": "route"})
    assert unbatched_needs(routed) == "formation.frame 'route'"
    with pytest.raises(ValueError, match=r"formation\.frame"):
        BatchedSimulation([routed])
    assert batch_ready(generate_layout(2025, 0)).formation.frame == "leader"
    with pytest.raises(ExportError, match=r"formation\.frame"):
        check_portable(routed)


@pytest.mark.parametrize("value", ["'sideways'", "1", "[route]", "''"])
def test_a_hostile_frame_is_refused_in_one_line_naming_the_field(value: str) -> None:
    message = refusal_of(f"formation: {{shape: wedge, frame: {value}}}")
    assert "\n" not in message and "frame" in message
