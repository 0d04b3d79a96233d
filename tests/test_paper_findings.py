"""The paper's qualitative findings, reproduced with Villela on the real simulation (SPEC §6)."""

from __future__ import annotations

import numpy as np
import pytest

from khepera_lab.experiments.runs import RunResult, run_scenario, with_overrides
from khepera_lab.model.scenario import SafetyConfig, load_scenario
from khepera_lab.sim.commands import SetAvoidance, SetCooperative
from khepera_lab.sim.simulation import Simulation

TOLERANCE = 0.05


@pytest.fixture(scope="module")
def formation_runs() -> dict[bool, RunResult]:
    scenario = load_scenario("formation")
    return {
        cooperative: run_scenario(with_overrides(scenario, cooperative=cooperative, controller_set="villela"))
        for cooperative in (False, True)
    }


@pytest.fixture(scope="module")
def obstacle_run() -> RunResult:
    return run_scenario(with_overrides(load_scenario("obstacles"), controller_set="villela"))


def _arrival_index(result: RunResult) -> int:
    return next(i for i, f in enumerate(result.frames) if f.arrived)


def _slowest_cruise(result: RunResult) -> float:
    """The leader's lowest speed after its start and before it docks at the target (m/s)."""
    cruise = result.frames[20 : _arrival_index(result) - 40]
    return min(f.wheel_speeds[0].mean() for f in cruise)


def test_non_cooperative_leader_does_not_wait_and_the_wedge_reforms_at_the_target(
    formation_runs: dict[bool, RunResult],
) -> None:
    run = formation_runs[False]
    arrival = _arrival_index(run)
    arrived_frame = run.frames[arrival]
    assert arrived_frame.d_s > 0.5  # the followers are still far behind when the leader arrives
    leader_speed = run.frames[10].wheel_speeds[0].mean()
    assert leader_speed == pytest.approx(0.05, abs=1e-3)  # and it drove at V_max from the start
    assert run.metrics.settle_time is not None and run.metrics.settle_time > arrived_frame.time + 5
    assert np.all(run.frames[-1].distance_error < TOLERANCE)  # re-formed at the target


def test_cooperative_leader_slows_down_for_the_followers(
    formation_runs: dict[bool, RunResult],
) -> None:
    without, with_cooperation = formation_runs[False].metrics, formation_runs[True].metrics
    assert with_cooperation.d_s_max < 0.75 * without.d_s_max
    assert with_cooperation.d_s_mean < 0.6 * without.d_s_mean
    assert with_cooperation.leader_arrival_time > without.leader_arrival_time + 10  # the run takes longer
    assert with_cooperation.settle_time is not None
    assert _slowest_cruise(formation_runs[True]) < 0.025  # it slows down (waits) for the followers
    assert _slowest_cruise(formation_runs[False]) > 0.049  # without cooperation it never does
    assert with_cooperation.collisions == 0 and without.collisions == 0


def test_obstacles_every_follower_avoids_its_obstacle_and_the_formation_reforms(
    obstacle_run: RunResult,
) -> None:
    metrics = obstacle_run.metrics
    assert obstacle_run.scenario.formation.cooperative
    assert metrics.collisions == 0
    assert metrics.leader_arrival_time is not None
    assert np.all(obstacle_run.frames[-1].distance_error < TOLERANCE)
    ir = np.array([f.ir_distance for f in obstacle_run.frames])  # T×N×8
    sensing = obstacle_run.scenario.avoidance.sensing_range
    for follower in (1, 2):
        assert ir[:, follower].min() < sensing / 2  # each follower's IR saw its obstacle up close
    assert ir[:, 0].min() >= sensing  # the leader's lane is clear


def test_obstacles_lie_on_the_followers_paths_without_avoidance() -> None:
    scenario = with_overrides(load_scenario("obstacles"), controller_set="villela")
    unshielded = scenario.model_copy(update={"safety": SafetyConfig(enabled=False)})
    sim = Simulation(unshielded)
    sim.submit(SetAvoidance(False))
    collisions = sim.run()[-1].collisions
    assert collisions[0] == 0 and collisions[1] >= 1 and collisions[2] >= 1
    assert scenario.safety.enabled  # the built-in scenario's shield, alone, keeps them off the obstacles
    shielded = Simulation(scenario)
    shielded.submit(SetAvoidance(False))
    assert shielded.run()[-1].collisions.tolist() == [0, 0, 0]


def test_toggling_cooperation_mid_run_changes_the_leaders_speed_on_the_next_step() -> None:
    sim = Simulation(with_overrides(load_scenario("formation"), cooperative=False))
    for _ in range(60):
        frame = sim.step()
    assert frame.wheel_speeds[0].mean() == pytest.approx(0.05, abs=1e-3)
    assert frame.d_s > 0.3
    sim.submit(SetCooperative(True))
    frame = sim.step()
    assert frame.cooperative
    assert frame.wheel_speeds[0].mean() < 0.02  # it waits at once: K_p·d_l - K_f·d_s is small
    sim.submit(SetCooperative(False))
    assert sim.step().wheel_speeds[0].mean() == pytest.approx(0.05, abs=1e-3)


def test_rewards_are_recorded_for_every_robot_every_step(formation_runs: dict[bool, RunResult]) -> None:
    frames = formation_runs[True].frames
    rewards = np.array([f.rewards for f in frames])
    assert rewards.shape == (len(frames), 3) and np.isfinite(rewards).all()
    frame = frames[5]
    previous = frames[4]
    weights = formation_runs[True].scenario.rewards
    v_d = (frame.distance_error[1] - previous.distance_error[1]) / 0.05
    assert frame.rewards[1] == pytest.approx(
        -weights.follower_e * frame.heading_error[1] ** 2 - weights.follower_vd * v_d
    )
    v_d = (frame.distance_error[0] - previous.distance_error[0]) / 0.05
    assert frame.rewards[0] == pytest.approx(
        -weights.leader_e * frame.heading_error[0] ** 2
        - weights.leader_vd * v_d
        - weights.leader_ds * frame.d_s**2
    )
