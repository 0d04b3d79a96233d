"""The shield (``scenario.safety``): a forward-speed bound from the IR gaps that keeps robots out of contact."""

from __future__ import annotations

import math

import pytest

from khepera_lab.controllers.shield import forward_speed_bounds, map_gaps, shield_wheels
from khepera_lab.model.robot import KheperaIV
from khepera_lab.model.scenario import BoxObstacle, CylinderObstacle, SafetyConfig
from khepera_lab.sim.simulation import Simulation

from .helpers import scenario

ANGLES = KheperaIV().ir_angles_rad
FAR = 0.25
PERIOD = 0.05
ON = SafetyConfig(enabled=True, min_gap=0.01)


def _gaps(**near: float) -> list[float]:
    """Eight sensed distances, FAR except the named sensors (firmware order)."""
    names = ("back_left", "left", "front_left", "front", "front_right", "right", "back_right", "back")
    return [near.get(name, FAR) for name in names]


def test_nothing_near_leaves_the_wheels_as_commanded() -> None:
    assert shield_wheels(0.1, 0.07, _gaps(), ANGLES, PERIOD, ON) == (0.1, 0.07)
    assert shield_wheels(-0.1, -0.1, _gaps(), ANGLES, PERIOD, ON) == (-0.1, -0.1)


def test_a_gap_ahead_bounds_the_forward_speed_and_keeps_the_turn() -> None:
    low, high = forward_speed_bounds(_gaps(front=0.02), ANGLES, PERIOD, ON)
    assert high == pytest.approx(0.3 * (0.02 - 0.01) / PERIOD)  # 0.06 m/s
    assert low < -1.0  # nothing behind
    left, right = shield_wheels(0.08, 0.1, _gaps(front=0.02), ANGLES, PERIOD, ON)
    assert 0.5 * (left + right) == pytest.approx(0.06)
    assert right - left == pytest.approx(0.02)  # the turn rate is the commanded one
    assert shield_wheels(-0.1, -0.1, _gaps(front=0.02), ANGLES, PERIOD, ON) == (-0.1, -0.1)  # backing off is free


def test_a_diagonal_gap_bounds_less_than_the_same_gap_ahead_and_a_side_gap_not_at_all() -> None:
    _, ahead = forward_speed_bounds(_gaps(front=0.02), ANGLES, PERIOD, ON)
    _, diagonal = forward_speed_bounds(_gaps(front_left=0.02), ANGLES, PERIOD, ON)
    assert diagonal == pytest.approx(ahead / math.cos(math.radians(45.0)))
    assert forward_speed_bounds(_gaps(left=0.0, right=0.0), ANGLES, PERIOD, ON)[1] > 1.0


def test_closer_than_the_kept_gap_backs_away_and_squeezed_it_only_turns() -> None:
    left, right = shield_wheels(0.1, 0.1, _gaps(front=0.005), ANGLES, PERIOD, ON)
    assert left == right < 0.0
    left, right = shield_wheels(0.05, 0.1, _gaps(front=0.005, back=0.005), ANGLES, PERIOD, ON)
    assert left + right == pytest.approx(0.0) and right - left == pytest.approx(0.05)


def _drive_at_the_wall(safety: dict) -> tuple[int, float]:
    """A robot driven straight at the east wall at full speed, avoidance off: (collisions, end gap in m)."""
    sim = Simulation(
        scenario(
            arena={"width": 2.0, "height": 2.0},
            robots=[{"name": "robot", "role": "leader", "x": 0.0, "y": 0.0, "theta": 0.0}],
            target={"x": 0.9, "y": 0.9},
            controllers={"leader": {"type": "constant", "v_left": 0.1, "v_right": 0.1}},
            avoidance={"enabled": False},
            safety=safety,
            duration=20.0,
        )
    )
    frame = sim.step()
    for _ in range(300):
        frame = sim.step()
    gap = 1.0 - float(frame.poses[0, 0]) - KheperaIV().body_radius
    return int(frame.collisions[0]), gap


def test_in_a_world_the_shield_stops_a_robot_short_of_the_wall_it_would_hit() -> None:
    collisions, gap = _drive_at_the_wall({"enabled": False})
    assert collisions == 1 and gap < 0.005
    collisions, gap = _drive_at_the_wall({"enabled": True, "min_gap": 0.01})
    assert collisions == 0
    assert 0.008 <= gap <= 0.03
    _, default_gap = _drive_at_the_wall({"enabled": True})
    assert 0.022 <= default_gap <= 0.045  # the default keeps 2.5 cm


def test_the_shield_is_off_unless_a_scenario_asks_for_it() -> None:
    assert not scenario().safety.enabled
    with pytest.raises(ValueError, match="decay"):
        scenario(safety={"enabled": True, "decay": 0.0})


def test_map_gaps_are_the_true_gaps_to_a_cylinder_and_to_a_box_corner() -> None:
    radius = KheperaIV().body_radius
    cylinder = CylinderObstacle(name="post", x=0.2, y=0.0, radius=0.04)
    [(gap, angle)] = map_gaps((0.0, 0.0, math.pi / 2), [cylinder], radius)
    assert gap == pytest.approx(0.2 - 0.04 - radius)
    assert angle == pytest.approx(-math.pi / 2)  # ahead-right turned to the robot's right side
    # A square turned 45°: its corner points at the robot, 3 cm from the body.
    corner = BoxObstacle(name="crate", x=radius + 0.03 + 0.05 * math.sqrt(2), y=0.0, width=0.1, height=0.1,
                         angle=math.pi / 4)
    [(gap, angle)] = map_gaps((0.0, 0.0, 0.0), [corner], radius)
    assert gap == pytest.approx(0.03) and angle == pytest.approx(0.0, abs=1e-9)
    assert map_gaps((0.0, 0.0, 0.0), [CylinderObstacle(name="far", x=1.0, y=0.0, radius=0.04)], radius) == []


def test_a_known_gap_bounds_the_speed_that_no_ray_sees() -> None:
    _, high = forward_speed_bounds(_gaps(), ANGLES, PERIOD, ON, known=[(0.015, 0.0)])
    assert high == pytest.approx(0.3 * (0.015 - ON.map_min_gap) / PERIOD)


def _drive_past_a_thin_post(safety: dict) -> tuple[int, float]:
    """A robot driven straight at full speed toward a 4 cm post whose centre is 4.5 cm off its heading
    line (so between the front and front-left rays), avoidance off: (collisions, the least ray reading
    in m before the first contact)."""
    sim = Simulation(
        scenario(
            arena={"width": 2.0, "height": 2.0},
            robots=[{"name": "robot", "role": "leader", "x": -0.5, "y": 0.0, "theta": 0.0}],
            target={"x": 0.9, "y": 0.9},
            obstacles=[{"kind": "cylinder", "name": "post", "x": 0.0, "y": 0.045, "radius": 0.04}],
            controllers={"leader": {"type": "constant", "v_left": 0.1, "v_right": 0.1}},
            avoidance={"enabled": False},
            safety=safety,
            duration=20.0,
        )
    )
    least = math.inf
    frame = sim.step()
    for _ in range(200):
        frame = sim.step()
        if not frame.collisions[0]:
            least = min(least, float(frame.ir_distance[0].min()))
    return int(frame.collisions[0]), least


def test_the_map_keeps_a_robot_off_an_obstacle_its_rays_miss() -> None:
    collisions, least = _drive_past_a_thin_post({"enabled": True, "known_obstacles": False})
    assert collisions == 1  # the IR shield alone cannot see it ...
    assert least > 0.2  # ... since no ray reads it before it touches
    collisions, _ = _drive_past_a_thin_post({"enabled": True})
    assert collisions == 0
