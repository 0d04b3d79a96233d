"""The batched world (``khepera_lab/sim/batch.py``) against the pymunk Simulation: the same poses, IR,
errors, d_s and rewards in free space (≤ 1e-9), contacts flagged in the same control period and no
overlap left, and one-line errors for batches that cannot be built."""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator

import numpy as np
import pytest

from khepera_lab.controllers.base import ExternalWheels
from khepera_lab.controllers.braitenberg import BraitenbergLayer, apply_batch
from khepera_lab.experiments.layouts import generate_layout
from khepera_lab.model.scenario import BraitenbergConfig, Scenario
from khepera_lab.sim.batch import BatchedSimulation, BatchedWorld, BatchError, BatchFrame, batch_ready
from khepera_lab.sim.formation import wrap_angles
from khepera_lab.sim.frame import Frame
from khepera_lab.sim.simulation import Simulation

from .helpers import scenario

TOLERANCE = 1e-9
STEPS = 200  # 10 s at Ts = 0.05 s


def _layouts(robots: int, count: int, seed: int = 2025) -> list[Scenario]:
    found = [s for s in (generate_layout(seed, i) for i in range(200)) if len(s.robots) == robots]
    assert len(found) >= count, f"the suite has {len(found)} layouts of {robots} robots"
    return [batch_ready(s) for s in found[:count]]


def _wrapped(angle: np.ndarray) -> np.ndarray:
    return np.abs(wrap_angles(np.asarray(angle)))


def _beside(
    layouts: list[Scenario], agent: type[ExternalWheels] = ExternalWheels
) -> tuple[BatchedSimulation, list[Simulation], list[list[ExternalWheels]]]:
    """The batch of ``layouts`` and a Simulation of each, every robot driven by an agent whose wheels
    are set from outside."""
    batch = BatchedSimulation(layouts)
    simulations = [Simulation(s) for s in layouts]
    agents = [[agent() for _ in s.robots] for s in layouts]
    for simulation, own in zip(simulations, agents, strict=True):
        for index, robot_agent in enumerate(own):
            simulation.install_controller(index, robot_agent)
    return batch, simulations, agents


def _until_contact(
    batch: BatchedSimulation,
    simulations: list[Simulation],
    agents: list[list[ExternalWheels]],
    wheels_of: Callable[[], np.ndarray],
    steps: int,
) -> Iterator[tuple[int, Frame, BatchFrame]]:
    """Step the batch and the Simulations with the same wheels (``wheels_of()`` each step) and yield
    (world, Frame, batch step) for each world that has not touched anything yet, after checking what
    every comparison shares: positions, IR distances, the d_s shown and the delivered wheels."""
    in_contact = np.zeros(len(simulations), dtype=bool)
    for _ in range(steps):
        wheels = wheels_of()
        for own, commands in zip(agents, wheels, strict=True):
            for agent, command in zip(own, commands, strict=True):
                agent.action = (float(command[0]), float(command[1]))
        step = batch.step(wheels)
        for k, simulation in enumerate(simulations):
            frame = simulation.step()
            if in_contact[k]:
                continue
            assert np.abs(frame.poses[:, :2] - step.poses[k, :, :2]).max() <= TOLERANCE
            assert np.abs(frame.ir_distance - step.ir_distance[k]).max() <= TOLERANCE
            assert abs(frame.d_s_seen - step.d_s_seen[k]) <= TOLERANCE
            assert np.abs(frame.wheel_speeds - step.wheel_speeds[k]).max() <= TOLERANCE
            yield k, frame, step
            in_contact[k] = step.touching[k].any() or any(simulation.world.collisions)


@pytest.mark.parametrize("robots", [3, 4])
def test_in_free_space_every_pose_reading_error_and_reward_is_the_simulations(robots: int) -> None:
    """Six suite layouts stepped together with the same random wheel commands as six Simulations (the
    avoidance layer on), compared each step until a world's first contact."""
    layouts = _layouts(robots, 6)
    batch, simulations, agents = _beside(layouts)
    rng = np.random.default_rng(7)
    compared = np.zeros(len(layouts), dtype=int)
    seen = 0
    wheels = lambda: rng.uniform(-0.1, 0.1, size=(len(layouts), robots, 2))  # noqa: E731
    for k, frame, step in _until_contact(batch, simulations, agents, wheels, STEPS):
        assert _wrapped(frame.poses[:, 2] - step.poses[k, :, 2]).max() <= TOLERANCE
        assert np.abs(frame.distance_error - step.distance_error[k]).max() <= TOLERANCE
        assert _wrapped(frame.heading_error - step.heading_error[k]).max() <= TOLERANCE
        assert abs(frame.d_s - step.d_s[k]) <= TOLERANCE
        assert np.abs(frame.rewards - step.rewards[k]).max() <= 1e-6  # rewards are O(100): relative 1e-8
        seen += int((step.ir_distance[k] < simulations[k].scenario.robot.ir_range).sum())
        compared[k] += 1
    assert (compared >= 100).sum() >= 4, f"steps compared per world before a contact: {compared.tolist()}"
    assert seen > 100, "the rays must have seen obstacles, walls or robots for the IR check to mean anything"


def _faulty(layout: Scenario, k: int) -> Scenario:
    """A layout made cooperative, with robot faults on both followers (the second kidnapped back to
    where it started) and, in turn: the table's IR noise with dropout and a lossy, late radio; a stuck
    sensor and a radio blackout long enough to drop the followers; IR and position noise."""
    names = [r.name for r in layout.robots]
    robot_faults = [
        {"robot": names[1], "kind": "stop", "at": 1.0 + 0.5 * k},
        {"robot": names[2], "kind": "wheel", "at": 2.0, "wheel": "left", "factor": 0.3},
        {"robot": names[1], "kind": "repair", "at": 16.0},
        {"robot": names[2], "kind": "kidnap", "at": 12.0, "x": layout.robots[2].x, "y": layout.robots[2].y,
         "theta": layout.robots[2].theta},
    ]
    sensors = [{"ir_table_noise": True, "ir_dropout": 0.05, "packet_loss": 0.3, "latency_steps": 2},
               {"stuck_sensors": [{"robot": names[0], "sensor": 2, "distance": 0.1}], "blackout": (3.0, 9.0),
                "drop_timeout": 1.0}, {}][k % 3]
    noise = {"ir_std": 4.0, "position_std": 0.002, "heading_std": 0.01} if k % 3 == 2 else {}
    return layout.model_copy(update={
        "faults": layout.faults.model_validate({**layout.faults.model_dump(), **sensors, "robot_faults": robot_faults}),
        "sensors": layout.sensors.model_copy(update=noise),
        "formation": layout.formation.model_copy(update={"cooperative": True}),
    })


class _Recording(ExternalWheels):
    """Drives with ``action`` and keeps the (d, e) its robot worked from last."""

    def wheel_speeds(self, observation):
        self.seen = (observation.d, observation.e)
        return self.action


def test_robot_faults_sensor_noise_the_radio_and_the_wait_guard_are_the_simulations() -> None:
    """Six suite layouts with failing followers (motors stopped then repaired, a worn wheel, a kidnap),
    noisy or faulty IR, position noise, a lossy or blacked-out radio and the wait guard, stepped with the
    same forward-biased random wheels as six Simulations: the same poses, readings (the same random
    draws), errors each robot works from, d_s seen, delivered wheels and leave-outs, until a world's
    first contact."""
    layouts = [_faulty(layout, k) for k, layout in enumerate(_layouts(3, 6))]
    batch, simulations, agents = _beside(layouts, _Recording)
    rng = np.random.default_rng(11)
    compared = np.zeros(len(layouts), dtype=int)
    left_out = differs = 0
    wheels = lambda: rng.uniform(-0.01, 0.06, size=(len(layouts), 3, 2))  # noqa: E731
    for k, frame, step in _until_contact(batch, simulations, agents, wheels, 400):  # 20 s: the guard needs 10
        assert np.array_equal(frame.ir_raw, step.ir_raw[k])
        assert list(frame.dropped[1:]) == step.left_out[k].tolist()
        assert np.abs(frame.distance_error - step.distance_error[k]).max() <= TOLERANCE
        seen = np.array([agent.seen for agent in agents[k]])
        assert np.abs(seen[:, 0] - step.observed_distance_error[k]).max() <= TOLERANCE
        assert _wrapped(seen[:, 1] - step.observed_heading_error[k]).max() <= TOLERANCE
        differs += int(np.abs(seen[:, 0] - frame.distance_error).max() > 1e-6)
        left_out += int((~batch.guard.waited_for[k]).sum())  # every world is cooperative: row k is world k
        compared[k] += 1
    assert (compared >= 250).sum() >= 3, f"steps compared per world before a contact: {compared.tolist()}"
    assert left_out > 0, "the guard must have left a stopped follower out for the check to mean anything"
    assert differs > 100, "the radio must have made the followers work from stale poses for the check to mean anything"
    assert not batch.robot_faults.motor_stopped.any()  # repaired at 16 s
    assert batch.robot_faults.wheel_factor[:, 2, 0].tolist() == [0.3] * 6


def test_a_restarted_world_runs_on_as_a_new_simulation_of_its_scenario() -> None:
    """Six faulty worlds run 8 s (a follower stopped, the radio lossy, ...); worlds 1 and 3 are put
    back at their starts and restarted: from then on they are new Simulations of their scenarios (the
    clock, the robot faults, the guard, the noise and the radio all start over), the others run on."""
    layouts = [_faulty(layout, k) for k, layout in enumerate(_layouts(3, 6))]
    batch = BatchedSimulation(layouts)
    rng = np.random.default_rng(2)
    for _ in range(160):
        batch.step(rng.uniform(-0.01, 0.06, size=(6, 3, 2)))
    assert batch.robot_faults.motor_stopped[:, 1].all()
    again = np.array([1, 3])
    starts = np.array([[[r.x, r.y, r.theta] for r in layouts[k].robots] for k in again])
    batch.world.set_poses(again, starts)
    batch.restart(again)
    assert batch.steps[again].tolist() == [0, 0] and not batch.robot_faults.motor_stopped[again].any()
    fresh = [Simulation(layouts[k]) for k in again]
    agents = [[ExternalWheels() for _ in range(3)] for _ in again]
    for simulation, own in zip(fresh, agents, strict=True):
        for index, agent in enumerate(own):
            simulation.install_controller(index, agent)
    compared = 0
    for _ in range(300):
        wheels = rng.uniform(-0.01, 0.06, size=(6, 3, 2))
        step = batch.step(wheels)
        for row, (k, simulation) in enumerate(zip(again.tolist(), fresh, strict=True)):
            for agent, command in zip(agents[row], wheels[k], strict=True):
                agent.action = (float(command[0]), float(command[1]))
            frame = simulation.step()
            if any(simulation.world.collisions) or step.touching[k].any():
                continue
            assert np.abs(frame.poses[:, :2] - step.poses[k, :, :2]).max() <= TOLERANCE
            assert np.array_equal(frame.ir_raw, step.ir_raw[k])
            assert abs(frame.d_s_seen - step.d_s_seen[k]) <= TOLERANCE
            assert list(frame.dropped[1:]) == step.left_out[k].tolist()
            assert np.abs(frame.rewards - step.rewards[k]).max() <= 1e-6
            compared += 1
    assert compared >= 400, f"steps compared before a contact: {compared}"


def test_the_batched_avoidance_layer_is_the_scalar_one() -> None:
    rng = np.random.default_rng(3)
    blended = BraitenbergConfig(front_blend=0.3, scale_with_speed=True, min_side_distance=0.02)
    for config in (BraitenbergConfig(), blended):
        layer = BraitenbergLayer(config, config.speed_scale)
        distances = np.where(rng.random((500, 8)) < 0.4, rng.uniform(0.0, 0.25, (500, 8)), 0.2)
        wheels = rng.uniform(-0.1, 0.1, (500, 2))
        left, right = apply_batch(config, wheels[:, 0], wheels[:, 1], distances)
        for k in range(500):
            expected = layer.apply(float(wheels[k, 0]), float(wheels[k, 1]), distances[k].tolist(), k, 0.0)
            assert (left[k], right[k]) == pytest.approx(expected, abs=1e-15)


def test_a_layer_with_per_robot_state_is_refused_in_one_line() -> None:
    with pytest.raises(ValueError, match=r"avoidance\.side_hold"):
        apply_batch(BraitenbergConfig(side_hold=True), np.zeros(1), np.zeros(1), np.full((1, 8), 0.2))
    layout = _layouts(3, 1)[0]
    held = layout.model_copy(update={"avoidance": layout.avoidance.model_copy(update={"hold_time": 1.0})})
    with pytest.raises(BatchError, match=r"avoidance\.hold_time"):
        BatchedSimulation([held])


def _first_contact(world: Scenario, wheels: list[tuple[float, float]], steps: int = 400):
    """The control period of the first contact in the pymunk world and in the batch, the deepest
    overlap each one leaves after a step, and how far the two trajectories part by the end."""
    world = world.model_copy(update={"avoidance": world.avoidance.model_copy(update={"enabled": False})})
    simulation = Simulation(world)
    for index, command in enumerate(wheels):
        agent = ExternalWheels()
        agent.action = command
        simulation.install_controller(index, agent)
    batch = BatchedWorld.of([world])
    first_pymunk = first_batch = None
    deepest_pymunk = deepest_batch = 0.0
    radius = world.robot.body_radius
    for k in range(steps):
        simulation.step()
        batch.step(np.array([wheels]))
        if first_pymunk is None and any(simulation.world._contacts):
            first_pymunk = k
        if first_batch is None and batch.touching.any():
            first_batch = k
        deepest_pymunk = max(deepest_pymunk, *(simulation.world.penetration(i) for i in range(len(wheels))))
        deepest_batch = max(deepest_batch, _batch_overlap(batch, world, radius))
    parted = float(np.abs(simulation.world.poses()[:, :2] - batch.poses[0, :, :2]).max())
    return first_pymunk, first_batch, deepest_pymunk, deepest_batch, parted


def _batch_overlap(batch: BatchedWorld, world: Scenario, radius: float) -> float:
    """The deepest overlap of any robot of world 0 with a wall, a cylinder, a box or another robot."""
    xy = batch.poses[0, :, :2]
    half = np.array([world.arena.width / 2, world.arena.height / 2])
    deepest = float(np.max(np.abs(xy) + radius - half, initial=0.0))
    for obstacle in world.obstacles:
        for x, y in xy:
            if obstacle.kind == "cylinder":
                gap = math.hypot(x - obstacle.x, y - obstacle.y) - obstacle.radius
            else:
                c, s = math.cos(obstacle.angle), math.sin(obstacle.angle)
                lx, ly = (x - obstacle.x) * c + (y - obstacle.y) * s, -(x - obstacle.x) * s + (y - obstacle.y) * c
                ex = max(abs(lx) - obstacle.width / 2, 0.0)
                ey = max(abs(ly) - obstacle.height / 2, 0.0)
                gap = math.hypot(ex, ey)
            deepest = max(deepest, radius - gap)
    for i in range(len(xy)):
        for j in range(i + 1, len(xy)):
            deepest = max(deepest, 2 * radius - float(np.hypot(*(xy[i] - xy[j]))))
    return deepest


ROBOT_AT = {"name": "r", "role": "leader", "x": 0.0, "y": 0.0, "theta": 0.0}
CONTACTS = {
    "wall": (scenario(robots=[{**ROBOT_AT, "x": 1.5}]), [(0.1, 0.1)]),
    "wall at 0.8 m/s, slanted": (
        scenario(robots=[{**ROBOT_AT, "x": 1.5, "theta": 0.3}], robot={"max_wheel_speed": 0.813}), [(0.8, 0.8)]
    ),
    "cylinder": (scenario(obstacles=[{"kind": "cylinder", "name": "c", "x": 0.5, "y": 0.03, "radius": 0.07}]),
                 [(0.1, 0.1)]),
    "turned box": (
        scenario(obstacles=[{"kind": "box", "name": "b", "x": 0.5, "y": 0.02, "width": 0.1, "height": 0.3,
                             "angle": 0.3}]),
        [(0.1, 0.1)],
    ),
    "robots head-on": (
        scenario(robots=[ROBOT_AT, {"name": "b", "role": "follower", "x": 0.4, "y": 0.01, "theta": math.pi}]),
        [(0.1, 0.1), (0.1, 0.1)],
    ),
    "a robot into a standing one": (
        scenario(robots=[ROBOT_AT, {"name": "b", "role": "follower", "x": 0.4, "y": 0.01, "theta": 1.0}]),
        [(0.1, 0.1), (0.0, 0.0)],
    ),
}


PARTED = {"a robot into a standing one": None}
"""How far the two worlds' robots may part over the 20 s (m): 5 mm unless listed. In the pymunk world a
standing robot that is pushed rolls along its heading and the pusher gets past (79 cm apart after 10 s,
measured); in the batch the pusher stops at it (see ``sim/batch.py``)."""


@pytest.mark.parametrize("case", list(CONTACTS))
def test_a_contact_is_flagged_in_the_same_control_period_and_leaves_no_overlap(case: str) -> None:
    world, wheels = CONTACTS[case]
    first_pymunk, first_batch, deepest_pymunk, deepest_batch, parted = _first_contact(world, wheels)
    assert first_pymunk is not None and first_batch == first_pymunk
    assert deepest_pymunk <= 0.01  # the pymunk world's own bound
    assert deepest_batch <= 1e-9
    bound = PARTED.get(case, 0.005)
    if bound is not None:  # the traction rule: a robot driving into something stops there, as in pymunk
        assert parted <= bound


def test_a_contact_counts_one_collision_per_touch_after_half_a_second_apart() -> None:
    world = scenario(robots=[{**ROBOT_AT, "x": 1.8}])
    batch = BatchedWorld.of([world])
    for _ in range(60):
        batch.step(np.array([[(0.1, 0.1)]]))  # reaches the east wall after 1.6 s, then pressed into it
    assert batch.collisions[0, 0].tolist() == [0, 0, 1]
    assert batch.touching[0, 0, 2]
    for _ in range(20):
        batch.step(np.array([[(-0.1, -0.1)]]))  # 1 s away from it
    for _ in range(40):
        batch.step(np.array([[(0.1, 0.1)]]))
    assert batch.collisions[0, 0].tolist() == [0, 0, 2]


def test_batches_that_cannot_be_built_are_one_line_naming_what() -> None:
    three, four = _layouts(3, 1)[0], _layouts(4, 1)[0]
    with pytest.raises(BatchError, match="differs"):
        BatchedWorld.of([three, four])
    with pytest.raises(BatchError, match=r"safety\.enabled"):
        BatchedSimulation([generate_layout(2025, 0)])
    guarded = three.model_copy(update={"formation": three.formation.model_copy(update={"wait_timeout": 5.0})})
    with pytest.raises(BatchError, match=r"formation\.wait_timeout"):
        BatchedSimulation([three, guarded])
    with pytest.raises(BatchError, match="at least one"):
        BatchedWorld.of([])
    batch = BatchedWorld.of([three])
    with pytest.raises(BatchError, match="wheels must be"):
        batch.step(np.zeros((2, 3, 2)))
    with pytest.raises(BatchError, match="finite"):
        batch.step(np.full((1, 3, 2), np.nan))
    assert three.obstacles
    with pytest.raises(BatchError, match="more obstacles"):
        BatchedWorld.of([three], cylinders=0, boxes=0)


@pytest.mark.parametrize(
    "obstacle",
    [
        {"kind": "cylinder", "name": "c", "x": 0.09, "y": 0.0, "radius": 0.03},
        {"kind": "box", "name": "b", "x": 0.1, "y": 0.0, "width": 0.07, "height": 0.2, "angle": 0.2},
    ],
    ids=["cylinder", "box"],
)
def test_a_ray_that_starts_inside_a_shape_reads_zero_as_in_pymunk(obstacle: dict) -> None:
    """A robot placed overlapping an obstacle (its front mount point inside it): Chipmunk's segment
    query answers 0 for a start inside a shape, and so does the batch."""
    world = scenario(obstacles=[obstacle], robots=[{**ROBOT_AT, "x": 0.0}])
    pymunk_reading = Simulation(world).world.ir_distances()
    batch_reading = BatchedWorld.of([world]).ir_distances()[0]
    assert pymunk_reading[0].min() == 0.0
    assert np.abs(pymunk_reading - batch_reading).max() <= TOLERANCE
