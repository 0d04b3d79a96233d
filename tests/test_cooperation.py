"""The cooperative leader's wait guard: it leaves out only a follower that cannot move, says so, and the
leader (Villela and DDPG) still ends at its goal with any robot fault on any follower."""

from __future__ import annotations

import numpy as np
import pytest

from khepera_lab.experiments.runs import run_scenario, with_overrides
from khepera_lab.model.scenario import FaultsConfig, FormationConfig, RobotFault, load_scenario
from khepera_lab.sim.cooperation import WaitGuard
from khepera_lab.sim.simulation import Simulation

TS = 0.05


def drive(guard: WaitGuard, seconds: float, d, poses, commands, start: float = 0.0, leader=None):
    """Feed the guard ``seconds`` of steps; poses/commands/d (and the leader's pose) are functions of
    time; returns every change."""
    changes = []
    for k in range(round(seconds / TS)):
        t = start + k * TS
        changes += guard.update(t, d(t), poses(t), commands(t), leader(t) if leader else None)
    return changes


def guard() -> WaitGuard:
    return WaitGuard(FormationConfig(wait_timeout=10.0, wait_progress=0.02, wait_drive=0.005), followers=1)


def test_a_follower_that_lags_but_moves_is_always_waited_for() -> None:
    wait = guard()
    # Its slot recedes as fast as it drives: its slot distance never falls, yet it moves 1 cm/s.
    changes = drive(
        wait, 60, d=lambda t: [1.0], poses=lambda t: [(0.01 * t, 0.0, 0.0)], commands=lambda t: [(0.01, 0.01)]
    )
    assert changes == []
    assert wait.waited_for == [True]
    assert wait.d_s_seen([1.0]) == pytest.approx(1.0)


def test_a_follower_that_drives_but_does_not_move_is_left_out_with_its_reason_and_stays_out() -> None:
    wait = guard()
    still = lambda t: [(0.5, 0.5, 1.0)]  # noqa: E731
    # Its slot swings 30 cm closer and away again (the leader turning at its goal): no return.
    slot = lambda t: [0.8 - 0.3 * float(np.sin(t / 3.0)) ** 2]  # noqa: E731
    changes = drive(wait, 40, d=slot, poses=still, commands=lambda t: [(0.08, 0.08)])
    assert [c.left_out for c in changes] == [True]
    assert "cannot move" in changes[0].reason and "10 s" in changes[0].reason
    assert wait.waited_for == [False]
    assert wait.d_s_seen([0.8]) == 0.0
    # Moving again on its own brings it back.
    back = drive(wait, 5, d=slot, poses=lambda t: [(0.5 + 0.02 * (t - 40), 0.5, 1.0)],
                 commands=lambda t: [(0.02, 0.02)], start=40)
    assert [c.left_out for c in back] == [False]
    assert wait.waited_for == [True]


def closing_guard() -> WaitGuard:
    return WaitGuard(
        FormationConfig(wait_timeout=10.0, wait_progress=0.02, wait_drive=0.005, closing_timeout=30.0), followers=1
    )


def circling(t: float) -> list[tuple[float, float, float]]:
    """A follower circling its slot at (0, 0) 0.3 m out, at 3 cm/s."""
    angle = 0.1 * t
    return [(0.3 * np.cos(angle), 0.3 * np.sin(angle), angle + np.pi / 2)]


def test_a_follower_that_circles_a_still_slot_is_left_out_until_it_closes_in() -> None:
    wait = closing_guard()
    still_leader = lambda t: (1.0, 0.0, 0.0)  # noqa: E731
    changes = drive(wait, 45, d=lambda t: [0.3], poses=circling, commands=lambda t: [(0.02, 0.04)],
                    leader=still_leader)
    assert [c.left_out for c in changes] == [True]
    assert "not closing in" in changes[0].reason and "30 s" in changes[0].reason
    assert wait.d_s_seen([0.3]) == 0.0
    # Closing in 2 cm below where it was left out brings it back.
    back = drive(wait, 5, d=lambda t: [0.3 - 0.01 * (t - 45)], poses=circling, commands=lambda t: [(0.02, 0.04)],
                 start=45, leader=still_leader)
    assert [c.left_out for c in back] == [False] and "closing in again" in back[0].reason


def test_the_closing_rule_waits_for_a_slow_follower_a_moving_leader_and_one_at_its_slot() -> None:
    still_leader = lambda t: (1.0, 0.0, 0.0)  # noqa: E731
    # 1 mm/s closer: slow, but closing: waited for.
    slow = closing_guard()
    assert drive(slow, 90, d=lambda t: [0.5 - 0.001 * t], poses=circling, commands=lambda t: [(0.02, 0.04)],
                 leader=still_leader) == []
    # Not closing, but the leader drives (the slot moves): that is lagging, waited for.
    lagging = closing_guard()
    assert drive(lagging, 90, d=lambda t: [0.3], poses=circling, commands=lambda t: [(0.02, 0.04)],
                 leader=lambda t: (0.01 * t, 0.0, 0.0)) == []
    # Within 5 cm of its slot it has arrived, even if it comes no closer.
    parked = closing_guard()
    assert drive(parked, 90, d=lambda t: [0.03], poses=circling, commands=lambda t: [(0.02, 0.04)],
                 leader=still_leader) == []
    # Off: it waits.
    off = WaitGuard(FormationConfig(closing_timeout=None), followers=1)
    assert drive(off, 90, d=lambda t: [0.3], poses=circling, commands=lambda t: [(0.02, 0.04)],
                 leader=still_leader) == []


def test_a_command_that_only_flips_sign_is_not_driving() -> None:
    wait = guard()
    flip = lambda t: [(0.1, 0.1) if round(t / TS) % 2 else (-0.1, -0.1)]  # noqa: E731
    assert drive(wait, 30, d=lambda t: [0.3], poses=lambda t: [(0.0, 0.0, 0.0)], commands=flip) == []
    assert wait.waited_for == [True]


def test_a_follower_turning_in_place_is_moving() -> None:
    wait = guard()
    spin = lambda t: [(0.0, 0.0, 0.5 * t)]  # noqa: E731
    assert drive(wait, 30, d=lambda t: [0.3], poses=spin, commands=lambda t: [(-0.03, 0.03)]) == []


@pytest.mark.parametrize("name", ["formation", "obstacles"])
@pytest.mark.parametrize("controllers", ["villela", "ddpg"])
def test_no_follower_is_dropped_in_the_built_in_scenarios(name: str, controllers: str) -> None:
    scenario = with_overrides(load_scenario(name), cooperative=True, controller_set=controllers)
    frames = Simulation(scenario).run()
    assert not [e for f in frames for e in f.events if e.kind in ("follower_dropped", "follower_back")]
    assert not any(any(f.dropped) for f in frames)
    # With nobody left out the leader is told every follower's error beyond the tolerance.
    tolerance = scenario.formation.slot_tolerance
    for frame in frames[::50]:
        expected = sum(max(0.0, d - tolerance) for d in frame.distance_error[1:])
        assert frame.d_s_seen == pytest.approx(expected, abs=1e-9)


def test_a_stopped_follower_is_dropped_once_shown_in_the_frame_and_metrics() -> None:
    faults = FaultsConfig(robot_faults=(RobotFault(robot="follower_1", kind="stop", at=5.0),))
    scenario = with_overrides(load_scenario("obstacles"), cooperative=True, controller_set="villela", faults=faults)
    result = run_scenario(scenario)
    events = [e for f in result.frames for e in f.events if e.kind in ("follower_dropped", "follower_back")]
    assert [(e.kind, e.robot) for e in events] == [("follower_dropped", "follower_1")]
    assert "cannot move" in events[0].message
    dropped_at = next(f.time for f in result.frames if f.dropped[1])
    assert 14.0 <= dropped_at <= 16.5
    assert all(f.dropped[1] for f in result.frames if f.time > dropped_at)
    assert result.metrics.follower_drops == 1


@pytest.mark.slow
@pytest.mark.parametrize("controllers", ["villela", "ddpg"])
@pytest.mark.parametrize("follower", ["follower_1", "follower_2"])
@pytest.mark.parametrize("kind", ["stop", "wheel", "kidnap"])
def test_the_cooperative_leader_ends_at_its_goal_and_stays_with_any_robot_fault(
    controllers: str, follower: str, kind: str
) -> None:
    place = {"x": -1.0, "y": 1.0, "theta": 2.0} if kind == "kidnap" else {}
    faults = FaultsConfig(robot_faults=(RobotFault(robot=follower, kind=kind, at=5.0, **place),))
    scenario = with_overrides(
        load_scenario("obstacles"), cooperative=True, controller_set=controllers, faults=faults, duration=120.0
    )
    frames = Simulation(scenario).run()
    d = np.array([f.distance_error[0] for f in frames])
    tolerance = scenario.target_tolerance
    arrived = np.flatnonzero(d < tolerance)
    assert arrived.size, f"the leader never arrived (closest {d.min():.3f} m)"
    assert (d[arrived[0] :] < tolerance).all(), f"the leader left its goal (up to {d[arrived[0]:].max():.3f} m)"
    # No reversing away from the goal: its mean wheel speed never goes below a creep.
    assert min(float(f.wheel_speeds[0].mean()) for f in frames) > -0.02


@pytest.mark.parametrize("closing", [None, 8.0], ids=["motion rule", "with the closing rule"])
def test_the_batched_guard_leaves_out_and_takes_back_what_each_worlds_guard_does(closing: float | None) -> None:
    """Twelve worlds of three followers that drive, stall, get stuck and move on at random (each with its
    own clock: worlds start at different steps), and a leader that stops and goes: the batched guard's
    leave-outs, returns and d_s seen are each world's WaitGuard's, step by step."""
    from khepera_lab.sim.cooperation import BatchedWaitGuard

    formation = FormationConfig(wait_timeout=4.0, wait_progress=0.02, wait_drive=0.005, closing_timeout=closing,
                                slot_tolerance=0.03)
    worlds, followers = 12, 3
    batched = BatchedWaitGuard(formation, worlds, followers)
    singles = [WaitGuard(formation, followers) for _ in range(worlds)]
    rng = np.random.default_rng(3)
    poses = rng.uniform(-1, 1, (worlds, followers, 3))
    leader = np.zeros((worlds, 3))
    d = rng.uniform(0.0, 0.6, (worlds, followers))
    commanded = np.zeros((worlds, followers, 2))
    steps = np.zeros(worlds, dtype=np.int64)
    moving = rng.uniform(size=(worlds, followers)) < 0.5
    changes = 0
    reasons: set[str] = set()
    for step in range(1200):
        running = np.arange(worlds) * 7 <= step  # world k starts at step 7k
        flip = rng.uniform(size=(worlds, followers)) < 0.01
        moving ^= flip
        speed = np.where(moving, rng.uniform(0.0, 0.002, (worlds, followers)), 0.0)
        poses[..., 0] += speed
        poses[..., 2] += np.where(rng.uniform(size=(worlds, followers)) < 0.05, 0.01, 0.0)
        leader[:, 0] += np.where((step // 200) % 2 == 0, 0.001, 0.0)
        d = np.clip(d + rng.normal(0.0, 0.002, d.shape) - np.where(moving, 0.0005, 0.0), 0.0, None)
        time = steps * TS
        left, back = batched.update(time, d, poses, commanded, leader, running)
        for k, guard in enumerate(singles):
            if not running[k]:
                continue
            expected = guard.update(float(time[k]), d[k].tolist(), poses[k].tolist(),
                                    [tuple(c) for c in commanded[k].tolist()], leader[k].tolist())
            assert [(c.follower, c.left_out) for c in expected] == sorted(
                [(int(f), True) for f in np.flatnonzero(left[k])] + [(int(f), False) for f in np.flatnonzero(back[k])]
            )
            assert batched.waited_for[k].tolist() == guard.waited_for
            assert batched.d_s_seen(d)[k] == guard.d_s_seen(d[k].tolist())
            changes += len(expected)
            reasons.update(c.reason.split(":")[0] for c in expected)
        commanded = rng.uniform(0.0, 0.05, (worlds, followers, 2))
        steps += running
    assert changes >= 10, f"only {changes} leave-outs and returns: the comparison must see the rules act"
    assert {"cannot move", "moving again (2 cm on its own)"} <= reasons
    if closing is not None:
        assert "not closing in" in reasons, reasons
    batched.reset(np.array([0]))
    assert batched.waited_for[0].all()
