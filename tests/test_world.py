"""The pymunk world: faithful to the unicycle in free space, solid in contact, deterministic."""

from __future__ import annotations

import math

import numpy as np
import pytest

from khepera_lab.model.robot import HARDWARE_MAX_WHEEL_SPEED, KheperaIV, unicycle_step, wheels_to_unicycle
from khepera_lab.model.scenario import Arena, BoxObstacle, CylinderObstacle
from khepera_lab.sim.simulation import Simulation
from khepera_lab.sim.world import World, WorldError

from .helpers import scenario


@pytest.mark.parametrize("limit", [0.1, HARDWARE_MAX_WHEEL_SPEED])
def test_free_space_matches_exact_unicycle_after_10_s_of_random_commands(limit: float) -> None:
    robot = KheperaIV(max_wheel_speed=limit)
    world = World(robot, Arena(width=40.0, height=40.0), control_period=0.05, substeps=5)
    world.add_robot(0.0, 0.0, 0.3)
    rng = np.random.default_rng(7)
    x, y, theta = 0.0, 0.0, 0.3
    travelled = 0.0
    for _ in range(200):  # 10 s
        v_left, v_right = rng.uniform(-limit, limit, size=2)
        world.step([(v_left, v_right)])
        v, omega = wheels_to_unicycle(v_left, v_right, robot.axle_length)
        x, y, theta = unicycle_step(x, y, theta, v, omega, 0.05)
        travelled += abs(v) * 0.05
    pose = world.poses()[0]
    assert travelled > 2 * limit  # the robot really drove (metres of path)
    assert math.hypot(pose[0] - x, pose[1] - y) < 0.01
    assert abs(pose[2] - theta) < 0.02


def _drive_into(
    world: World, index: int, wheel: float, seconds: float, others: int = 0
) -> tuple[float, float]:
    """Drive robot ``index`` straight at ``wheel`` m/s; returns (max penetration, max x reached)."""
    deepest = 0.0
    farthest = -math.inf
    for _ in range(round(seconds / world.control_period)):
        commands = [(0.0, 0.0)] * world.robot_count
        commands[index] = (wheel, wheel)
        world.step(commands)
        deepest = max(deepest, world.penetration(index))
        farthest = max(farthest, world.poses()[index, 0])
        assert np.isfinite(world.poses()).all()
    return deepest, farthest


def test_no_tunnelling_through_a_2_cm_wall_at_the_hardware_limit() -> None:
    robot = KheperaIV(max_wheel_speed=HARDWARE_MAX_WHEEL_SPEED)
    wall = BoxObstacle(name="wall", x=0.5, y=0.0, width=0.02, height=1.0)
    world = World(robot, Arena(width=4.0, height=3.0), obstacles=[wall])
    world.add_robot(-0.5, 0.0, 0.0)
    deepest, farthest = _drive_into(world, 0, HARDWARE_MAX_WHEEL_SPEED, seconds=3.0)
    assert farthest < 0.5 - 0.01 - robot.body_radius + 0.01  # never past the wall's near face by 1 cm
    assert deepest < 0.01
    assert world.collisions[0] >= 1


def test_no_tunnelling_through_another_robot_at_the_hardware_limit() -> None:
    robot = KheperaIV(max_wheel_speed=HARDWARE_MAX_WHEEL_SPEED)
    world = World(robot, Arena(width=4.0, height=3.0))
    world.add_robot(-0.6, 0.0, 0.0)
    world.add_robot(0.3, 0.0, 0.0)  # standing still, wheels at 0
    deepest, _ = _drive_into(world, 0, HARDWARE_MAX_WHEEL_SPEED, seconds=3.0)
    poses = world.poses()
    assert poses[0, 0] < poses[1, 0]  # still behind the other robot: it pushed, it did not pass through
    assert deepest < 0.01
    assert world.collisions[0] >= 1 and world.collisions[1] >= 1


def test_the_arena_walls_hold_at_the_hardware_limit() -> None:
    robot = KheperaIV(max_wheel_speed=HARDWARE_MAX_WHEEL_SPEED)
    world = World(robot, Arena(width=2.0, height=2.0))
    world.add_robot(0.0, 0.0, 0.0)
    deepest, farthest = _drive_into(world, 0, HARDWARE_MAX_WHEEL_SPEED, seconds=3.0)
    assert farthest < 1.0 - robot.body_radius + 0.01
    assert deepest < 0.01


def test_an_obstacle_dropped_onto_a_robot_pushes_it_out_without_exploding() -> None:
    sim = Simulation(scenario(controllers={"leader": {"type": "constant", "v_left": 0.05, "v_right": 0.05}}))
    sim.step()
    from khepera_lab.sim.commands import AddObstacle

    sim.submit(AddObstacle(BoxObstacle(name="dropped", x=0.03, y=0.01, width=0.3, height=0.2)))
    sim.submit(AddObstacle(CylinderObstacle(name="dropped_too", x=-0.05, y=0.0, radius=0.1)))
    speeds = []
    for _ in range(200):
        frame = sim.step()
        assert np.isfinite(frame.poses).all()
        speeds.append(np.linalg.norm(sim.world._robots[0].body.velocity))
    assert max(speeds) < 1.0  # pushed out at a sane speed, not launched
    assert sim.world.penetration(0) < 0.02


def test_same_scenario_and_seed_give_bit_identical_trajectories() -> None:
    from khepera_lab.model.scenario import load_scenario

    base = load_scenario("obstacles").model_dump()
    base["sensors"] = {"ir_std": 8.0, "position_std": 0.002, "heading_std": 0.01}
    base["duration"] = 20.0
    from khepera_lab.model.scenario import Scenario

    runs = []
    for _ in range(2):
        frames = Simulation(Scenario.model_validate(base)).run()
        runs.append(np.stack([np.concatenate([f.poses.ravel(), f.ir_raw.ravel()]) for f in frames]))
    assert runs[0].tobytes() == runs[1].tobytes()
    base["seed"] = 1
    other = Simulation(Scenario.model_validate(base)).run()
    other_array = np.stack([np.concatenate([f.poses.ravel(), f.ir_raw.ravel()]) for f in other])
    assert other_array.tobytes() != runs[0].tobytes()  # the seed matters (noise)


def test_world_edits_reject_bad_values_and_keep_the_world_intact() -> None:
    world = World(KheperaIV(), Arena(width=2.0, height=2.0))
    world.add_obstacle(CylinderObstacle(name="post", x=0.5, y=0.5, radius=0.05))
    with pytest.raises(WorldError, match="outside"):
        world.move_obstacle("post", 5.0, 0.0)
    with pytest.raises(WorldError, match="finite"):
        world.move_obstacle("post", math.nan, 0.0)
    with pytest.raises(WorldError, match="no obstacle named 'nope'"):
        world.remove_obstacle("nope")
    with pytest.raises(WorldError, match="exists already"):
        world.add_obstacle(CylinderObstacle(name="post", x=0.0, y=0.5, radius=0.05))
    assert [(o.name, o.x, o.y) for o in world.obstacles] == [("post", 0.5, 0.5)]
