"""Contacts a Khepera would make, at the hardware's 0.813 m/s: robots do not sink into each other, are
not spun or slid by a push, one push is one collision, nothing leaves the arena; the wheel ramp."""

from __future__ import annotations

import math

import numpy as np
import pytest

from khepera_lab.model.robot import HARDWARE_MAX_WHEEL_SPEED as V
from khepera_lab.model.robot import KheperaIV
from khepera_lab.model.scenario import Arena, BoxObstacle, CylinderObstacle
from khepera_lab.sim.commands import AddObstacle
from khepera_lab.sim.simulation import Simulation
from khepera_lab.sim.world import World

from .helpers import scenario

FAST = KheperaIV(max_wheel_speed=V)


def drive(world: World, commands: list[tuple[float, float]], seconds: float) -> tuple[float, np.ndarray]:
    """Step the world; (deepest overlap seen after any substep, poses per control step T×N×3)."""
    deepest = 0.0
    plain_step = world.space.step

    def step_and_measure(dt: float) -> None:
        nonlocal deepest
        plain_step(dt)
        deepest = max(deepest, *(world.penetration(i) for i in range(world.robot_count)))

    world.space.step = step_and_measure  # type: ignore[method-assign]
    poses = []
    for _ in range(round(seconds / world.control_period)):
        world.step(commands)
        poses.append(world.poses())
    world.space.step = plain_step  # type: ignore[method-assign]
    return deepest, np.array(poses)


def two_robots(first: tuple[float, float, float], second: tuple[float, float, float]) -> World:
    world = World(FAST, Arena(width=6.0, height=4.0))
    world.add_robot(*first)
    world.add_robot(*second)
    return world


def test_two_robots_head_on_overlap_less_than_a_centimetre_and_keep_their_headings() -> None:
    world = two_robots((-0.5, 0.0, 0.0), (0.5, 0.0, math.pi))
    deepest, poses = drive(world, [(V, V), (V, V)], 2.0)
    assert deepest < 0.01
    assert np.abs(poses[:, 0, 2]).max() < 0.05 and np.abs(poses[:, 1, 2] - math.pi).max() < 0.05
    assert world.collisions == [1, 1]


@pytest.mark.parametrize("offset", [0.0, 0.04, 0.09])
def test_robots_crossing_at_right_angles_are_not_spun(offset: float) -> None:
    world = two_robots((-0.5, 0.0, 0.0), (offset, -0.5, math.pi / 2))
    deepest, poses = drive(world, [(V, V), (V, V)], 1.5)
    assert deepest < 0.01
    assert np.abs(poses[:, 0, 2]).max() < 0.05
    assert np.abs(poses[:, 1, 2] - math.pi / 2).max() < 0.05
    assert world.collisions[0] >= 1


@pytest.mark.parametrize("heading_deg", [0.0, 30.0])
def test_driving_into_a_wall_does_not_swing_the_robot_square(heading_deg: float) -> None:
    world = World(FAST, Arena(width=2.0, height=2.0))
    heading = math.radians(heading_deg)
    world.add_robot(0.0, 0.0, heading)
    deepest, poses = drive(world, [(V, V)], 2.0)
    assert deepest < 0.01
    assert np.abs(poses[:, 0, 2] - heading).max() < 0.05
    assert poses[:, 0, 0].max() < 1.0 - FAST.body_radius + 0.01
    assert world.collisions == [1]


def test_sliding_past_a_thin_post_does_not_turn_the_robot() -> None:
    post = CylinderObstacle(name="post", x=0.5, y=0.06, radius=0.01)
    world = World(FAST, Arena(width=4.0, height=4.0), obstacles=[post])
    world.add_robot(0.0, 0.0, 0.0)
    _, poses = drive(world, [(V, V)], 1.5)
    assert np.abs(poses[:, 0, 2]).max() < 0.05
    assert world.collisions == [1]


def test_a_robot_pushed_side_on_is_not_slid_faster_than_the_pusher_and_then_holds() -> None:
    world = two_robots((-0.5, 0.0, 0.0), (0.0, 0.0, math.pi / 2))
    _, poses = drive(world, [(V, V), (0.0, 0.0)], 2.0)
    pusher = np.diff(poses[:, 0, 0]) / world.control_period
    pushed_sideways = np.abs(np.diff(poses[:, 1, 0])) / world.control_period
    # Momentum shared at the impact moves both at the same speed (within what one control period of
    # sampling blurs); the pushed robot is never faster than the one pushing it.
    assert (pushed_sideways - np.abs(pusher)).max() < 0.02
    assert pushed_sideways[-10:].max() < 0.005  # its wheels hold: the push stalls
    assert abs(poses[-1, 1, 2] - math.pi / 2) < 0.05


@pytest.mark.parametrize("heading_deg", [0.0, 5.0])
def test_one_continuous_push_is_one_collision(heading_deg: float) -> None:
    world = two_robots((-0.3, 0.0, math.radians(heading_deg)), (0.0, 0.0, 0.0))
    drive(world, [(0.1, 0.1), (0.0, 0.0)], 10.0)
    assert world.collisions == [1, 1]
    along_wall = World(KheperaIV(), Arena(width=2.0, height=2.0))
    along_wall.add_robot(0.8, 0.0, math.radians(85.0))
    drive(along_wall, [(0.1, 0.1)], 10.0)
    assert along_wall.collisions == [1]


def test_nothing_is_pushed_out_of_the_arena() -> None:
    robots = [
        {"name": f"r{k}", "role": "leader" if k == 0 else "follower", "x": 0.85, "y": -0.8 + 0.16 * k}
        for k in range(10)
    ]
    sim = Simulation(
        scenario(
            arena={"width": 2.0, "height": 2.0},
            robots=robots,
            target={"x": 0.9, "y": 0.0},
            controllers={
                "leader": {"type": "constant", "v_left": 0.1, "v_right": 0.1},
                "follower": {"type": "constant", "v_left": 0.1, "v_right": 0.1},
            },
        )
    )
    sim.step()
    # A slab dropped right onto the whole stack by the east wall, and a post into the corner.
    sim.submit(AddObstacle(BoxObstacle(name="slab", x=0.8, y=0.0, width=0.3, height=1.9)))
    sim.submit(AddObstacle(CylinderObstacle(name="post", x=0.95, y=0.95, radius=0.2)))
    half = 1.0 - KheperaIV().body_radius + 0.01  # a body may touch a wall by 1 cm, never cross it
    for _ in range(200):
        frame = sim.step()
        assert np.isfinite(frame.poses).all()
        assert (np.abs(frame.poses[:, :2]) <= half).all(), frame.poses[:, :2]


def test_wheels_ramp_at_the_motor_acceleration_when_asked() -> None:
    command = {"leader": {"type": "constant", "v_left": 0.5, "v_right": -0.5}}
    fast = {"max_wheel_speed": 0.5}
    ideal = Simulation(scenario(controllers=command, robot=fast)).step()
    assert ideal.wheel_speeds[0].tolist() == [0.5, -0.5]  # off by default: commands apply at once
    ramped = Simulation(scenario(controllers=command, robot={**fast, "limit_acceleration": True}))
    step = KheperaIV().wheel_acceleration * 0.05  # 2.74 m/s² of the Webots motor, per control period
    speeds = [ramped.step().wheel_speeds[0].tolist() for _ in range(5)]
    assert speeds[0] == pytest.approx([step, -step])
    assert speeds[2] == pytest.approx([3 * step, -3 * step])
    assert speeds[4] == pytest.approx([0.5, -0.5])
