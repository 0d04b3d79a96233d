"""The liveness fallback (``scenario.fallback``): a stuck robot is driven by Villela's law until it has made
progress, every handover is an event, and the suite counts how long the fallback drove."""

from __future__ import annotations

import math

import pytest

from khepera_lab.controllers.braitenberg import FRONT_LEFT, FRONT_RIGHT, BraitenbergLayer
from khepera_lab.experiments.evaluation import count_stalls, run_layout
from khepera_lab.experiments.layouts import SuiteConfig, generate_layout
from khepera_lab.experiments.metrics import compute_metrics, format_metrics
from khepera_lab.experiments.runs import run_scenario, with_overrides
from khepera_lab.model.scenario import (
    BraitenbergConfig,
    FallbackConfig,
    ScenarioError,
    load_scenario,
    scenario_from_text,
)
from khepera_lab.sim.fallback import PASS_NEAR, PASS_RELEASE, LivenessFallback, PassBy
from khepera_lab.sim.simulation import Simulation

from .helpers import earlier_pair, scenario

PERIOD = 0.05
PIVOT = (-0.05, 0.05)
"""A pivot on the spot: the wheels turn, the robot's position does not change."""


ORIGIN, TARGET = (0.0, 0.0), (0.5, 0.0)


def _stand(fallback: LivenessFallback, steps: int, *, d: float = 0.5, command=PIVOT, start: int = 0) -> list[bool]:
    """Robot 0 standing at the origin for ``steps`` steps; whether the fallback drove it each step."""
    return [fallback.decide(0, (start + k) * PERIOD, ORIGIN, TARGET, d, command) for k in range(steps)]


def test_a_robot_that_turns_on_the_spot_for_the_window_is_handed_over_once() -> None:
    fallback = LivenessFallback(FallbackConfig(enabled=True, after=1.0), robots=1, period=PERIOD)
    driven = _stand(fallback, 30)
    assert driven.index(True) == 20  # one window of 1 s = 20 periods after the first sample
    assert all(driven[20:])
    changes = fallback.changes()
    assert [(c.robot, c.engaged) for c in changes] == [(0, True)]
    assert "0.50 m from its target" in changes[0].reason
    assert fallback.changes() == []
    assert fallback.engaged == (True,)


@pytest.mark.parametrize(
    ("what", "d", "command"),
    [("stands still by choice", 0.5, (0.0, 0.005)), ("is at its target", 0.04, PIVOT)],
)
def test_a_robot_that_is_not_stuck_is_left_alone(what: str, d: float, command: tuple[float, float]) -> None:
    fallback = LivenessFallback(FallbackConfig(enabled=True, after=1.0), robots=1, period=PERIOD)
    assert not any(_stand(fallback, 60, d=d, command=command)), what
    assert fallback.changes() == []


def test_a_robot_that_moves_is_left_alone() -> None:
    fallback = LivenessFallback(FallbackConfig(enabled=True, after=1.0, move=0.01), robots=1, period=PERIOD)
    # 1 mm a step: 2 cm a window, more than the 1 cm that is standing still.
    assert not any(fallback.decide(0, k * PERIOD, (0.001 * k, 0.0), TARGET, 0.5, PIVOT) for k in range(60))


def test_a_robot_that_stood_still_by_choice_gets_a_whole_window_once_it_means_to_move() -> None:
    """A waiting leader (or a follower at its slot) commands nothing while it stands; when it starts
    again it is not taken over at once, though its position has not changed for seconds."""
    fallback = LivenessFallback(FallbackConfig(enabled=True, after=1.0), robots=1, period=PERIOD)
    assert not any(_stand(fallback, 60, command=(0.0, 0.0)))
    assert not any(_stand(fallback, 20, start=60))  # 20 commanding periods: not yet a whole window
    assert _stand(fallback, 1, start=80) == [True]


def test_a_robot_that_stops_short_where_the_law_would_drive_on_is_stuck() -> None:
    """A learned leader that stands 13 cm from its goal with its followers in place: the fallback law
    (Villela's eq. 6, d_s = 0) would drive, so standing there is not a choice (``standing: law``)."""
    fallback = LivenessFallback(FallbackConfig(enabled=True, after=1.0), robots=1, period=PERIOD)
    goal = (0.13, 0.0)
    driven = [fallback.decide(0, k * PERIOD, ORIGIN, goal, 0.13, (0.0, 0.0), (0.05, 0.05)) for k in range(30)]
    assert driven.index(True) == 20 and all(driven[20:])


@pytest.mark.parametrize(
    ("standing", "law_command"),
    [("law", (0.0, 0.0)), ("own", (0.05, 0.05))],
)
def test_a_robot_stands_by_choice_when_the_law_would_stand_too_or_its_own_command_decides(
    standing: str, law_command: tuple[float, float]
) -> None:
    """A cooperative leader whose followers are far from their slots (eq. 6 gives V = 0) waits; with
    ``standing: own`` a robot that commands nothing is never taken over."""
    fallback = LivenessFallback(FallbackConfig(enabled=True, after=1.0, standing=standing), robots=1, period=PERIOD)
    assert not any(fallback.decide(0, k * PERIOD, ORIGIN, TARGET, 0.5, (0.0, 0.0), law_command) for k in range(60))


def test_in_a_world_a_robot_that_stops_short_is_driven_in_step_by_step_and_with_own_it_is_not() -> None:
    """Handed back after each 10 cm of progress, stuck again 2 s later: 1 m in about 40 s."""
    stopped = {"leader": {"type": "constant", "v_left": 0.0, "v_right": 0.0}}
    alone = Simulation(scenario(controllers=stopped, fallback={"enabled": True}, duration=60.0)).run()
    assert alone[-1].distance_error[0] < 0.05  # Villela's law drove it in and handed it back there
    kinds = [e.kind for f in alone for e in f.events if e.kind.startswith("fallback")]
    assert kinds[:2] == ["fallback_on", "fallback_off"]
    own = Simulation(scenario(controllers=stopped, fallback={"enabled": True, "standing": "own"}, duration=60.0)).run()
    assert own[-1].distance_error[0] == pytest.approx(1.0, abs=1e-6)


@pytest.mark.parametrize(
    ("d_after", "reason"),
    [(0.39, "0.11 m closer to its target"), (0.61, "0.11 m farther from where its target was"),
     (0.03, "within 0.05 m")],
)
def test_the_fallback_hands_back_on_progress_on_retreat_and_at_the_target(d_after: float, reason: str) -> None:
    fallback = LivenessFallback(FallbackConfig(enabled=True, after=1.0), robots=1, period=PERIOD)
    _stand(fallback, 21)
    fallback.changes()
    assert fallback.decide(0, 1.1, ORIGIN, TARGET, 0.45, PIVOT)  # still on the way
    # The robot itself moved: 0.61 from where the target was means it drove away (not that the target did).
    position = (0.5 - d_after, 0.0)
    assert not fallback.decide(0, 1.15, position, TARGET, d_after, PIVOT)
    (change,) = fallback.changes()
    assert not change.engaged and reason in change.reason
    # Handed back with an empty window: the controller gets a whole window before it can be stuck again.
    assert not any(_stand(fallback, 20, start=24))


def test_a_follower_whose_slot_moved_away_is_not_handed_back_for_a_retreat_it_did_not_make() -> None:
    fallback = LivenessFallback(FallbackConfig(enabled=True, after=1.0), robots=1, period=PERIOD)
    _stand(fallback, 21)
    # The slot moved 0.3 m on with the leader; the robot stayed where it was: 0.8 m from the slot now.
    assert fallback.decide(0, 1.1, ORIGIN, (0.8, 0.0), 0.8, PIVOT)


def _drive(fallback: LivenessFallback, steps: int, speed: float, *, slot_speed: float = 0.0) -> list[bool]:
    """Robot 0 driving straight along x from the origin at ``speed`` (m/s), its target 0.5 m ahead and
    moving on at ``slot_speed``; whether the fallback drove it each step."""
    driven = []
    for k in range(steps):
        t = k * PERIOD
        position, target = (speed * t, 0.0), (0.5 + slot_speed * t, 0.0)
        driven.append(fallback.decide(0, t, position, target, math.dist(position, target), (0.05, 0.05)))
    return driven


def test_a_robot_that_drives_away_from_a_target_that_waits_for_it_is_handed_over() -> None:
    """Seed 2's follower_3 in layout 10 of the suite: it drove along the south wall away from its slot
    for two minutes (1.4 -> 3.4 m) while its leader waited for it, and moved the whole time."""
    fallback = LivenessFallback(FallbackConfig(enabled=True, drift=0.25, drift_after=10.0), robots=1, period=PERIOD)
    driven = _drive(fallback, 201, -0.03)  # 3 cm/s away: 0.30 m a window of 10 s
    assert driven.index(True) == 200  # 201 samples: a whole window of 10 s behind the newest
    (change,) = fallback.changes()
    assert change.engaged and "drove 0.30 m farther from its target in 10 s" in change.reason


def test_after_a_drift_progress_counts_from_before_it_and_a_retreat_does_not_hand_back() -> None:
    fallback = LivenessFallback(FallbackConfig(enabled=True, drift=0.25, drift_after=10.0), robots=1, period=PERIOD)
    driven = _drive(fallback, 201, -0.03)
    assert driven[-1]
    # Turned round by the law, driving forward: 0.15 m farther first is its turn, not a retreat.
    assert fallback.decide(0, 10.1, (-0.45, 0.0), TARGET, 0.95, (0.05, 0.05))
    # 0.80 m from its target when handed over, 0.50 before it drifted: 0.75 is not yet progress.
    assert fallback.decide(0, 10.15, (-0.25, 0.0), TARGET, 0.75, (0.05, 0.05))
    assert not fallback.decide(0, 10.2, (0.11, 0.0), TARGET, 0.39, (0.05, 0.05))
    assert "0.11 m closer to its target" in fallback.changes()[-1].reason


@pytest.mark.parametrize(
    ("what", "speed", "slot_speed", "drift"),
    [
        ("it lags a target that drives on", 0.05, 0.1, 0.25),  # 0.5 m farther in 10 s, not by its own motion
        ("it drives away more slowly than the drift", -0.02, 0.0, 0.25),
        ("the drift test is off", -0.05, 0.0, 0.0),
    ],
)
def test_a_robot_is_not_drifting_when(what: str, speed: float, slot_speed: float, drift: float) -> None:
    fallback = LivenessFallback(FallbackConfig(enabled=True, drift=drift, drift_after=10.0), robots=1, period=PERIOD)
    assert not any(_drive(fallback, 400, speed, slot_speed=slot_speed)), what
    assert fallback.changes() == []


def _reversing(**fallback: object):
    """A robot whose controller backs away from its target, 1 m ahead, at 3 cm/s: it moves all the time."""
    return scenario(
        controllers={"leader": {"type": "constant", "v_left": -0.03, "v_right": -0.03}},
        fallback={"enabled": True, **fallback},
        duration=60.0,
    )


def test_in_a_world_a_robot_that_drives_away_is_brought_back_each_time_and_says_so() -> None:
    frames = Simulation(_reversing()).run()
    farthest = max(float(f.distance_error[0]) for f in frames)
    assert farthest < 1.4  # without the drift test it ends 1 + 0.03 x 60 = 2.8 m away (below)
    drifts = [e for f in frames for e in f.events if e.kind == "fallback_on" and "farther" in e.message]
    assert len(drifts) >= 2 and "'robot'" in drifts[0].message
    never = Simulation(_reversing(drift=0.0)).run()
    assert never[-1].distance_error[0] > 2.5
    assert not any(e.kind.startswith("fallback") for f in never for e in f.events)


def test_release_hands_back_at_once_and_says_why() -> None:
    fallback = LivenessFallback(FallbackConfig(enabled=True, after=1.0), robots=1, period=PERIOD)
    _stand(fallback, 21)
    fallback.release(0, "its controller changed")
    assert fallback.engaged == (False,)
    assert [c.engaged for c in fallback.changes()] == [True, False]
    fallback.release(0, "again")  # not driven by the fallback: nothing to hand back, nothing said
    assert fallback.changes() == []


def test_a_robot_given_another_controller_is_let_go_at_once_with_an_event() -> None:
    from khepera_lab.model.scenario import VillelaControllerConfig
    from khepera_lab.sim.commands import SetController

    simulation = Simulation(_pivoting(enabled=True))
    simulation.run(60)  # engaged at 2 s
    assert simulation.fallback.engaged == (True,)
    simulation.submit(SetController(who="robot", config=VillelaControllerConfig()))
    frames = simulation.run(40)
    off = [e for f in frames for e in f.events if e.kind == "fallback_off"]
    assert [e.robot for e in off] == ["robot"] and "controller" in off[0].message
    assert simulation.fallback.engaged == (False,)
    assert compute_metrics(frames).robots[0].fallback_time <= PERIOD


def test_a_robot_whose_motors_a_fault_stopped_is_left_alone() -> None:
    stopped = scenario(
        controllers={"leader": {"type": "constant", "v_left": 0.05, "v_right": 0.05}},
        fallback={"enabled": True},
        faults={"robot_faults": [{"robot": "robot", "kind": "stop", "at": 0.5}]},
        duration=30.0,
    )
    frames = Simulation(stopped).run()
    assert frames[-1].distance_error[0] > 0.9  # its motors stopped half a second in: it stands
    assert not any(e.kind.startswith("fallback") for f in frames for e in f.events)


def test_the_fallback_hands_back_after_hold_seconds_at_the_latest() -> None:
    fallback = LivenessFallback(FallbackConfig(enabled=True, after=1.0, hold=2.0), robots=1, period=PERIOD)
    driven = _stand(fallback, 61)
    assert driven[20:60] == [True] * 40 and not driven[60]
    assert [c.engaged for c in fallback.changes()] == [True, False]


def _pivoting(**fallback: object):
    """A robot whose controller only pivots on the spot, 1 m from its target: it never gets there."""
    return scenario(
        controllers={"leader": {"type": "constant", "v_left": -0.05, "v_right": 0.05}},
        fallback=fallback,
        duration=30.0,
    )


def test_in_a_world_the_fallback_drives_a_stuck_robot_to_its_target_and_says_so() -> None:
    frames = Simulation(_pivoting(enabled=True)).run()
    events = [e for f in frames for e in f.events if e.kind.startswith("fallback")]
    assert events[0].kind == "fallback_on" and events[0].robot == "robot"
    assert "driven by the fallback law" in events[0].message and "t = 2.0" in events[0].message
    assert frames[-1].distance_error[0] < 0.6  # Villela's law took it part of the way at least
    metrics = compute_metrics(frames)
    assert metrics.fallback_handovers == sum(e.kind == "fallback_on" for e in events) >= 1
    assert 0.0 < metrics.robots[0].fallback_time < 30.0
    assert f"liveness fallback: {metrics.fallback_handovers} handovers" in format_metrics(metrics)


def test_without_the_fallback_the_pivoting_robot_never_leaves_its_start() -> None:
    frames = Simulation(_pivoting(enabled=False)).run()
    assert not any(e.kind.startswith("fallback") for f in frames for e in f.events)
    assert frames[-1].distance_error[0] == pytest.approx(1.0, abs=1e-6)
    assert compute_metrics(frames).robots[0].fallback_time == 0.0


def test_a_villela_robot_is_never_handed_to_its_own_law() -> None:
    # Villela's robot pinned against a wall in front of it (the shield off): stuck while it commands.
    blocked = scenario(fallback={"enabled": True}, duration=10.0, target={"x": 1.0, "y": 0.0},
                       obstacles=[{"kind": "box", "name": "wall", "x": 0.2, "y": 0.0, "width": 0.1, "height": 1.0}],
                       avoidance={"enabled": False})
    frames = Simulation(blocked).run()
    assert frames[-1].poses[0, 0] < 0.1 and frames[-1].wheel_speeds[0].max() > 0.01  # stuck, commanding
    assert not any(e.kind.startswith("fallback") for f in frames for e in f.events)


def test_a_bad_fallback_setting_is_one_line_naming_the_field() -> None:
    text = "name: t\nrobots: [{name: r, role: leader, x: 0, y: 0}]\ntarget: {x: 1, y: 0}\nfallback: {after: -1}\n"
    with pytest.raises(ScenarioError) as raised:
        scenario_from_text(text, "t.yaml")
    message = str(raised.value)
    assert "fallback.after" in message and "-1" in message and "\n" not in message.strip()


def test_the_suite_runs_the_fallback_and_training_validations_do_not() -> None:
    from khepera_lab.rl.train import validation_layout

    assert generate_layout(2025, 0).fallback.enabled
    assert not generate_layout(2025, 0, SuiteConfig(fallback=False)).fallback.enabled
    assert not validation_layout(0).fallback.enabled


def test_a_ddpg_follower_that_stalled_at_an_obstacle_now_gets_on() -> None:
    """Suite layout 13, non-cooperative, the earlier pair: its follower_1 pivots towards its slot while the
    avoidance layer turns it back by as much (its front-left sensor sees an obstacle at 10 cm), and it
    stood there for the rest of the run (measured, with the slots in the leader's frame: in the route
    frame it does not get there; nor, giving way, does it). With the fallback it is not stalled."""
    layout = generate_layout(2025, 13, SuiteConfig(formation_frame="leader", pass_clearance=0.0))
    without = run_layout(
        generate_layout(2025, 13, SuiteConfig(fallback=False, formation_frame="leader", pass_clearance=0.0)),
        13,
        earlier_pair(),
        False,
    )
    with_fallback = run_layout(layout, 13, earlier_pair(), False)
    assert "follower_1" in without.stalled
    assert with_fallback.stalled == ()
    assert with_fallback.fallback_handovers >= 1 and with_fallback.fallback_time > 0
    assert without.fallback_handovers == 0
    frames_stalls = count_stalls(Simulation(layout).run())  # Villela's own layout: not stalled either
    assert frames_stalls[0] == ()


NOTHING = (0.25,) * 8
"""Eight IR readings beyond the layer's 0.2 m range."""


def _sees(index: int, distance: float) -> tuple[float, ...]:
    readings = list(NOTHING)
    readings[index] = distance
    return tuple(readings)


def _pass_by() -> tuple[PassBy, BraitenbergLayer]:
    layer = BraitenbergLayer(BraitenbergConfig(), 0.05)
    return PassBy(layer, 0.1), layer


def _step(pass_by: PassBy, layer: BraitenbergLayer, time: float, command, distances, *, d=0.5, driving=True):
    layered = layer.apply(*command, distances, 0, time)
    return layered, pass_by.wheels(0, time, command, layered, distances, d, driving)


TURN_LEFT = (-0.1, 0.1)


def test_pass_by_drives_a_robot_the_law_pivots_into_an_obstacle_round_it_instead() -> None:
    pass_by, layer = _pass_by()
    # The law turns left, towards what the front-left sensor sees 6 cm away: the layer alone pivots.
    layered, wheels = _step(pass_by, layer, 0.0, TURN_LEFT, _sees(FRONT_LEFT, 0.06))
    assert abs(layered[0] + layered[1]) < 0.05  # the authors' layer: a pivot on the spot
    assert pass_by.passing(0)
    assert wheels[0] > wheels[1] > 0.0  # forward, turning right: away from the obstacle
    # It no longer sees it: it curls back towards it (left), still forward, to follow its boundary.
    _, wheels = _step(pass_by, layer, 0.05, TURN_LEFT, NOTHING)
    assert wheels[1] > wheels[0] > 0.0 and pass_by.passing(0)
    # Unseen for longer than PASS_RELEASE: the pass ends and the layer's output passes unchanged.
    layered, wheels = _step(pass_by, layer, 0.05 + PASS_RELEASE + 0.05, TURN_LEFT, NOTHING)
    assert wheels == layered and not pass_by.passing(0)


def test_a_pass_ends_as_soon_as_the_law_turns_away_from_the_obstacle() -> None:
    pass_by, layer = _pass_by()
    _step(pass_by, layer, 0.0, TURN_LEFT, _sees(FRONT_LEFT, 0.06))
    layered, wheels = _step(pass_by, layer, 0.05, (0.1, -0.1), _sees(FRONT_LEFT, 0.06))
    assert wheels == layered and not pass_by.passing(0)


@pytest.mark.parametrize(
    ("what", "command", "distances", "d", "driving"),
    [
        ("its own controller drives it", TURN_LEFT, _sees(FRONT_LEFT, 0.06), 0.5, False),
        ("it is near its target", TURN_LEFT, _sees(FRONT_LEFT, 0.06), PASS_NEAR / 2, True),
        ("the obstacle is on the side it turns from", TURN_LEFT, _sees(FRONT_RIGHT, 0.06), 0.5, True),
        ("nothing is seen", TURN_LEFT, NOTHING, 0.5, True),
    ],
)
def test_no_pass_starts_when(what: str, command, distances, d: float, driving: bool) -> None:
    pass_by, layer = _pass_by()
    layered, wheels = _step(pass_by, layer, 0.0, command, distances, d=d, driving=driving)
    assert wheels == layered and not pass_by.passing(0), what


def _obstacles_with_fallback(pass_by: bool):
    variant = with_overrides(load_scenario("obstacles"), cooperative=True, controller_set=earlier_pair())
    fallback = variant.fallback.model_copy(update={"enabled": True, "pass_by": pass_by})
    return run_scenario(variant.model_copy(update={"fallback": fallback})).metrics


def test_with_pass_by_the_fallback_gets_the_ddpg_follower_round_its_cylinder_sooner() -> None:
    """`obstacles`, cooperative, the earlier DDPG pair, with the fallback: follower_1 pivots at obstacle_1 (policy and
    layer cancel) until the fallback takes it; Villela's law then pivots too, and with the pass it drives
    round (measured: follower_1's IAE 18.34 without, 13.84 with; no collision either way)."""
    without, with_pass = _obstacles_with_fallback(False), _obstacles_with_fallback(True)
    assert without.fallback_handovers >= 1 and with_pass.fallback_handovers >= 1
    assert with_pass.robots[1].iae < 0.85 * without.robots[1].iae
    assert with_pass.collisions == 0 and with_pass.leader_arrival_time is not None


def test_with_pass_by_the_suites_last_stall_is_gone() -> None:
    """Suite layout 40, cooperative, the earlier pair: follower_1 pivoted beside a cylinder between it and
    its slot, the fallback's law pivoted there too, and the leader stood for it over 10 s while d_s
    grew (a stall by the suite's rule). With the pass the follower drives round and no robot stalls
    (measured before the followers gave way and the fallback's law had a floor: the suite's layout as it
    was then). With the floor, the fallback creeps the leader on, and it does not stall even without the pass."""

    def run(pass_by: bool, floor: float = 0.0):
        layout = generate_layout(2025, 40, SuiteConfig(pass_by=pass_by, pass_clearance=0.0))
        law = layout.fallback.controller.model_copy(update={"floor": floor})
        layout = layout.model_copy(update={"fallback": layout.fallback.model_copy(update={"controller": law})})
        return run_layout(layout, 40, earlier_pair(), True)

    without, with_pass = run(False), run(True)
    assert without.stalled == ("leader",)
    assert with_pass.stalled == () and with_pass.arrived and with_pass.collisions == 0
    assert run(False, floor=FallbackConfig().controller.floor).stalled == ()
