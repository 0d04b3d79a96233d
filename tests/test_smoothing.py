"""The wheel-reversal hysteresis (``SmoothingConfig``): an alternating pivot is never obeyed, a lasting
reversal is obeyed after the hold, small commands reverse nothing, the suite runs with it and the
recipe's validations without it, and the batched world refuses it by name."""

from __future__ import annotations

import numpy as np
import pytest

from khepera_lab.controllers.base import ExternalWheels
from khepera_lab.experiments.layouts import REVERSAL_HOLD, SuiteConfig, generate_layout
from khepera_lab.model.scenario import (
    ConstantControllerConfig,
    Scenario,
    SmoothingConfig,
)
from khepera_lab.rl.train import validation_layout
from khepera_lab.sim.batch import BatchedSimulation, unbatched_needs
from khepera_lab.sim.commands import SetController
from khepera_lab.sim.simulation import Simulation

from .helpers import refusal_of, scenario

PIVOT_RIGHT, PIVOT_LEFT = (0.1, -0.1), (-0.1, 0.1)


def driven(hold: float, commands: list[tuple[float, float]], **fields) -> tuple[np.ndarray, np.ndarray]:
    """Applied wheels (T×2) and headings (T) of one robot fed ``commands`` from outside, one per step."""
    sim = Simulation(scenario(smoothing={"reversal_hold": hold}, **fields))
    wheels = ExternalWheels()
    sim.install_controller(0, wheels)
    applied, headings = [], []
    for command in commands:
        wheels.action = command
        frame = sim.step()
        applied.append(frame.wheel_speeds[0].copy())
        headings.append(frame.poses[0, 2])
    return np.array(applied), np.unwrap(np.array(headings))


def test_off_by_default_and_an_alternating_pivot_then_flips_every_step() -> None:
    assert Scenario.model_validate(scenario().model_dump()).smoothing.reversal_hold == 0.0
    applied, headings = driven(0.0, [PIVOT_RIGHT, PIVOT_LEFT] * 20)
    assert (np.sign(applied[1:, 0]) != np.sign(applied[:-1, 0])).all()
    assert np.ptp(headings) < 0.2  # the robot dithers where it is


def test_an_alternating_pivot_is_never_obeyed_and_the_robot_keeps_turning_one_way() -> None:
    applied, headings = driven(0.25, [PIVOT_RIGHT, PIVOT_LEFT] * 20)
    assert (applied == PIVOT_RIGHT).all()
    assert headings[-1] - headings[0] < -2.0  # it turned on, about 1.9 rad/s clockwise


def test_a_lasting_reversal_is_obeyed_after_the_hold() -> None:
    commands = [PIVOT_RIGHT] * 10 + [PIVOT_LEFT] * 20
    applied, _ = driven(0.25, commands)  # 5 control periods of 0.05 s
    assert (applied[:15] == PIVOT_RIGHT).all()
    assert (applied[15:] == PIVOT_LEFT).all()
    forward, _ = driven(0.25, [(0.1, 0.1)] * 4 + [(-0.1, -0.1)] * 10)  # a reversal of both wheels alike
    assert (forward[:9] > 0).all() and (forward[9:] < 0).all()


def test_the_hold_is_a_whole_number_of_periods_halves_rounded_up_at_least_one() -> None:
    steps = [SmoothingConfig(reversal_hold=h).held_steps(0.05) for h in (0.0, 0.01, 0.025, 0.125, 0.225, 0.25)]
    assert steps == [0, 1, 1, 3, 5, 5]


def test_a_new_controller_is_obeyed_at_once() -> None:
    sim = Simulation(scenario(smoothing={"reversal_hold": 0.25}))
    wheels = ExternalWheels()
    sim.install_controller(0, wheels)
    wheels.action = PIVOT_RIGHT
    for _ in range(3):
        sim.step()
    fresh = ExternalWheels()
    fresh.action = PIVOT_LEFT
    sim.install_controller(0, fresh)
    assert sim.step().wheel_speeds[0].tolist() == list(PIVOT_LEFT)  # not held at the old one's pivot
    sim.submit(SetController("robot", ConstantControllerConfig(v_left=0.1, v_right=-0.1)))
    assert sim.step().wheel_speeds[0].tolist() == list(PIVOT_RIGHT)


def test_small_commands_reverse_nothing() -> None:
    applied, _ = driven(0.25, [PIVOT_RIGHT] * 3 + [(-0.005, 0.005)] * 3 + [PIVOT_LEFT] * 3)
    assert applied[3:6].tolist() == [[-0.005, 0.005]] * 3  # under a tenth of the limit: let through
    assert (applied[6:] == PIVOT_LEFT).all()  # and what follows reverses nothing it obeyed


def test_the_shield_still_acts_after_a_held_command() -> None:
    wall = {"obstacles": [{"kind": "box", "name": "wall", "x": 0.16, "y": 0.0, "width": 0.05, "height": 1.0}],
            "safety": {"enabled": True}}  # fmt: skip
    applied, _ = driven(0.25, [(0.1, 0.1), (-0.1, -0.1)] * 20, **wall)
    assert (applied[:, 0] <= 0.1).all() and applied[-1, 0] < 0.1  # held forward, bounded by the shield


def test_turns_the_shield_makes_opposite_pivots_are_held_like_any_reversal() -> None:
    # At a wall the shield stops forward motion and keeps the turn: a left and a right turn, which
    # reverse no wheel, become opposite pivots. The hold sees the shielded command (seed 11's layout
    # 12, where a flickering IR reading flipped both wheels of a follower every step).
    wall = {"obstacles": [{"kind": "box", "name": "wall", "x": 0.16, "y": 0.0, "width": 0.05, "height": 1.0}],
            "safety": {"enabled": True}, "avoidance": {"enabled": False}}  # fmt: skip
    turns = [(0.1, 0.1)] * 30 + [(0.06, 0.1), (0.1, 0.04)] * 20  # to the wall, then left, right, left…

    def flips(applied: np.ndarray) -> int:
        return int((np.sign(applied[1:]) * np.sign(applied[:-1]) < 0).any(axis=1).sum())

    free, _ = driven(0.0, turns, **wall)
    assert (np.abs(free[25:30]) < 0.005).all()  # at the wall: the shield lets (almost) no speed through
    assert flips(free[30:]) == 39  # without the hold: a pivot each way in turn
    held, headings = driven(0.25, turns, **wall)
    assert flips(held[30:]) == 0
    assert (held[30:, 0] < 0).all() and headings[-1] - headings[30] > 0.5  # it pivots on to the left
    assert (held[30:].mean(axis=1) < 0.02).all()  # the shield still bounds its forward speed (0.07–0.08 asked)


def test_the_suite_runs_with_the_hold_and_the_recipe_validates_without_it() -> None:
    assert generate_layout(2025, 0, SuiteConfig()).smoothing.reversal_hold == REVERSAL_HOLD > 0
    assert generate_layout(2025, 0, SuiteConfig(reversal_hold=0.0)).smoothing.reversal_hold == 0.0
    assert validation_layout(0).smoothing.reversal_hold == 0.0
    assert generate_layout(2025, 0, SuiteConfig()).smoothing.held_steps(0.05) == 5


def test_the_batched_world_refuses_the_hold_by_name() -> None:
    held = scenario(smoothing={"reversal_hold": 0.25})
    assert unbatched_needs(held) == "smoothing.reversal_hold"
    with pytest.raises(ValueError, match=r"smoothing\.reversal_hold"):
        BatchedSimulation([held])


@pytest.mark.parametrize("value", ["-1", "6", ".nan", "'soon'"])
def test_a_hostile_hold_is_refused_in_one_line_naming_the_field(value: str) -> None:
    message = refusal_of(f"smoothing: {{reversal_hold: {value}}}")
    assert "\n" not in message and "reversal_hold" in message

