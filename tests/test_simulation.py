"""The simulation loop: frames, the command queue, faults, the recorder's CSV and Parquet."""

from __future__ import annotations

import csv
import math
import threading
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from khepera_lab.controllers import Observation
from khepera_lab.experiments.recorder import COLUMNS, Recorder
from khepera_lab.model.scenario import (
    ConstantControllerConfig,
    CylinderObstacle,
    VillelaControllerConfig,
    load_scenario,
)
from khepera_lab.sim.commands import (
    AddObstacle,
    CommandError,
    MoveObstacle,
    RemoveObstacle,
    Reset,
    SetAvoidance,
    SetController,
    SetCooperative,
    SetFormation,
    SetTarget,
)
from khepera_lab.sim.simulation import Simulation

from .helpers import scenario


def test_frames_are_immutable_snapshots_with_one_row_per_robot() -> None:
    sim = Simulation(load_scenario("formation"))
    first = sim.step()
    second = sim.step()
    assert (first.step, second.step) == (0, 1)
    assert second.time == pytest.approx(0.05)
    assert first.poses.shape == (3, 3) and first.ir_raw.shape == (3, 8) and first.wheel_speeds.shape == (3, 2)
    with pytest.raises(ValueError):
        first.poses[0, 0] = 1.0
    assert not np.array_equal(first.poses, second.poses)  # the first frame did not change under us
    assert first.d_s == pytest.approx(first.distance_error[1:].sum())


def test_set_target_applies_on_the_next_step_not_before() -> None:
    sim = Simulation(scenario())
    sim.step()
    sim.submit(SetTarget(-1.0, 0.5))
    assert sim.goal == (1.0, 0.0)  # queued, not applied by the caller's thread
    frame = sim.step()
    assert frame.goal == (-1.0, 0.5)
    assert frame.distance_error[0] == pytest.approx(
        math.hypot(-1.0 - frame.poses[0, 0], 0.5 - frame.poses[0, 1]), abs=0.01
    )


def test_commands_with_bad_values_are_refused_at_once() -> None:
    sim = Simulation(scenario())
    with pytest.raises(CommandError, match="outside"):
        sim.submit(SetTarget(10.0, 0.0))
    with pytest.raises(CommandError, match="finite"):
        sim.submit(SetTarget(math.nan, 0.0))
    with pytest.raises(CommandError, match="spacing"):
        sim.submit(SetFormation(spacing=-1.0))


def test_commands_that_fail_when_applied_become_events_and_change_nothing() -> None:
    sim = Simulation(load_scenario("obstacles"))
    sim.submit(MoveObstacle("no_such_obstacle", 0.0, 0.0))
    sim.submit(RemoveObstacle("also_missing"))
    sim.submit(SetController("nobody", VillelaControllerConfig()))
    frame = sim.step()
    assert [e.kind for e in frame.events] == ["rejected"] * 3
    assert [e.command for e in frame.events] == ["MoveObstacle", "RemoveObstacle", "SetController"]
    assert "no_such_obstacle" in frame.events[0].message
    assert [o.name for o in frame.obstacles] == ["obstacle_1", "obstacle_2"]


def test_obstacle_commands_move_add_and_remove_what_the_sensors_see() -> None:
    sim = Simulation(scenario())
    assert (sim.step().ir_distance[0] == 0.25).all()
    sim.submit(AddObstacle(CylinderObstacle(name="post", x=1.0, y=1.0, radius=0.05)))
    sim.submit(MoveObstacle("post", 0.07 + 0.1 + 0.05, 0.0))
    frame = sim.step()
    assert [o.name for o in frame.obstacles] == ["post"] and frame.obstacles[0].x == pytest.approx(0.22)
    frame = sim.step()
    assert frame.ir_distance[0, 3] < 0.1  # the front sensor sees it (robot drove a little closer)
    sim.submit(RemoveObstacle("post"))
    sim.step()
    assert (sim.step().ir_distance[0] == 0.25).all()


def test_set_controller_swaps_one_robot_or_a_role_between_steps() -> None:
    sim = Simulation(load_scenario("formation"))
    sim.step()
    sim.submit(SetController("followers", ConstantControllerConfig(v_left=0.02, v_right=0.02)))
    frame = sim.step()
    assert frame.controllers == ("villela", "constant", "constant")
    np.testing.assert_allclose(frame.wheel_speeds[1:], 0.02)
    sim.submit(SetController(0, ConstantControllerConfig(v_left=-0.01, v_right=0.01)))
    assert sim.step().controllers[0] == "constant"


def test_toggles_and_formation_changes_take_effect_next_step() -> None:
    sim = Simulation(load_scenario("formation"))
    frame = sim.step()
    assert frame.cooperative is False and frame.avoidance_enabled is True
    sim.submit(SetCooperative(True))
    sim.submit(SetAvoidance(False))
    sim.submit(SetFormation(shape="line", spacing=0.3))
    frame = sim.step()
    assert frame.cooperative is True and frame.avoidance_enabled is False
    leader = frame.poses[0]
    slot = frame.target_points[1]
    assert math.hypot(slot[0] - leader[0], slot[1] - leader[1]) == pytest.approx(0.3)


def test_reset_restores_the_start_and_replays_the_same_trajectory() -> None:
    sim = Simulation(load_scenario("formation"))
    first = [sim.step().poses for _ in range(40)]
    sim.submit(SetTarget(1.0, 1.0))
    sim.step()
    sim.submit(Reset())
    replay = [sim.step().poses for _ in range(40)]
    assert sim.goal == (0.3, 0.0)
    assert all(np.array_equal(a, b) for a, b in zip(first, replay, strict=True))


def test_commands_from_other_threads_are_all_applied_by_the_stepping_thread() -> None:
    sim = Simulation(scenario(arena={"width": 4.0, "height": 3.0}))

    def add(prefix: str) -> None:
        for i in range(20):
            sim.submit(
                AddObstacle(CylinderObstacle(name=f"{prefix}{i}", x=-1.5 + 0.1 * i, y=1.0, radius=0.02))
            )

    threads = [threading.Thread(target=add, args=(p,)) for p in "ab"]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(timeout=30)
        assert not thread.is_alive(), "a submitting thread did not finish"
    frame = sim.step()
    assert len(frame.obstacles) == 40 and not frame.events


class _Exploding:
    name = "exploding"

    def __init__(self, failure: str) -> None:
        self.failure = failure

    def wheel_speeds(self, observation: Observation) -> tuple[float, float]:
        if self.failure == "nan":
            return math.nan, 0.0
        raise RuntimeError("policy blew up")

    def reset(self) -> None:
        pass


@pytest.mark.parametrize("failure", ["nan", "raise"])
def test_a_failing_controller_stops_only_its_robot(failure: str) -> None:
    sim = Simulation(load_scenario("formation"))
    sim.install_controller(1, _Exploding(failure))
    frame = sim.step()
    assert frame.controller_failures[1] is not None and "follower_1" in frame.controller_failures[1]
    assert [(e.kind, e.robot) for e in frame.events] == [("robot_stopped", "follower_1")]
    assert frame.events[0].message == frame.controller_failures[1]
    np.testing.assert_array_equal(frame.wheel_speeds[1], [0.0, 0.0])
    later = [sim.step() for _ in range(20)][-1]
    assert later.controllers[1] == "stopped"
    assert np.linalg.norm(later.poses[0, :2] - frame.poses[0, :2]) > 0.03  # the leader drives on
    sim.submit(SetController(1, VillelaControllerConfig()))
    assert sim.step().controller_failures[1] is None


def test_the_recorder_is_bounded_and_writes_csv_and_parquet(tmp_path: Path) -> None:
    sim = Simulation(load_scenario("formation"))
    recorder = Recorder(max_frames=25)
    for _ in range(40):
        recorder.append(sim.step())
    assert len(recorder) == 25 and recorder.frames[0].step == 15
    csv_path = recorder.write_csv(tmp_path / "trajectory.csv")
    with csv_path.open() as handle:
        rows = list(csv.reader(handle))
    assert rows[0] == COLUMNS
    assert rows[0][:16] == [
        "t",
        "robot",
        "role",
        "x",
        "y",
        "theta",
        "v_left",
        "v_right",
        *[f"ir_{k}" for k in range(8)],
    ]
    assert len(rows) == 1 + 25 * 3
    table = pq.read_table(recorder.write_parquet(tmp_path / "trajectory.parquet"))
    assert table.num_rows == 25 * 3 and table.column_names == COLUMNS
    assert table.column("x").to_pylist()[0] == pytest.approx(float(rows[1][3]))


class _Recording:
    name = "recording"

    def __init__(self) -> None:
        self.seen: list[Observation] = []

    def wheel_speeds(self, observation: Observation) -> tuple[float, float]:
        self.seen.append(observation)
        return 0.0, 0.0

    def reset(self) -> None:
        pass


def test_controllers_see_their_errors_and_ir_distances() -> None:
    sim = Simulation(load_scenario("formation"))
    spy = _Recording()
    sim.install_controller(1, spy)
    frame = sim.step()
    (observation,) = spy.seen
    assert observation.role == "follower" and observation.d_s == 0.0
    assert observation.d == frame.distance_error[1] and observation.e == frame.heading_error[1]
    assert observation.ir_distance == tuple(frame.ir_distance[1])


def _break_physics_once(simulation: Simulation, robot: int, position: tuple[float, float]) -> None:
    """After the next physics substep, robot ``robot`` is at ``position`` (as a physics blow-up would)."""
    body = simulation.world._robots[robot].body
    space_step = simulation.world.space.step

    def broken(dt: float) -> None:
        space_step(dt)
        body.position = position
        simulation.world.space.step = space_step

    simulation.world.space.step = broken


@pytest.mark.parametrize("position", [(math.nan, 0.0), (0.0, math.inf)])
def test_the_physics_guard_stops_a_robot_that_blew_up_and_keeps_every_frame_finite(position) -> None:
    simulation = Simulation(load_scenario("formation"))
    simulation.step()
    _break_physics_once(simulation, 1, position)
    frames = simulation.run(20)
    failure = frames[-1].controller_failures[1]
    assert failure is not None and "non-finite pose" in failure
    assert frames[-1].controller_failures[0] is None and frames[-1].controller_failures[2] is None
    assert all(np.isfinite(f.poses).all() and np.isfinite(f.distance_error).all() for f in frames)
    assert any(e.kind == "robot_stopped" and e.robot == "follower_1" for f in frames for e in f.events)
    assert frames[-1].poses[0, 0] > frames[0].poses[0, 0]  # the leader drives on


def test_a_strict_run_stops_at_the_physics_fault() -> None:
    from khepera_lab.sim.frame import PhysicsError

    simulation = Simulation(load_scenario("formation"), strict_physics=True)
    simulation.step()
    _break_physics_once(simulation, 2, (math.nan, math.nan))
    with pytest.raises(PhysicsError, match="follower_2"):
        simulation.step()
