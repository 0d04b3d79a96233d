"""The shipped policies against Villela on the paper's scenarios (the claims of assets/policies/README.md)."""

from __future__ import annotations

import pytest

from khepera_lab.experiments.evaluation import run_layout
from khepera_lab.experiments.layouts import SuiteConfig, generate_layout
from khepera_lab.experiments.runs import compare
from khepera_lab.model.scenario import load_scenario


def test_the_cooperative_ddpg_leader_waits_for_its_followers() -> None:
    """Paper Fig. 11-13: with cooperation on, the leader slows down so the followers keep their slots."""
    alone, waiting = (
        row.metrics for row in compare(load_scenario("formation"), ["ddpg"], cooperative_modes=[False, True])
    )
    assert not alone.cooperative and waiting.cooperative
    assert alone.leader_arrival_time is not None and waiting.leader_arrival_time is not None
    assert waiting.leader_arrival_time >= 1.5 * alone.leader_arrival_time
    assert waiting.d_s_max <= 0.7 * alone.d_s_max
    assert waiting.collisions == 0 and waiting.settle_time is not None


def test_ddpg_beats_villela_on_the_cooperative_obstacle_run() -> None:
    """With the authors' additive avoidance layer (the scenario's default): no override needed."""
    scenario = load_scenario("obstacles")
    assert scenario.avoidance.mode == "add"
    villela, ddpg = (row.metrics for row in compare(scenario, ["villela", "ddpg"]))
    assert ddpg.cooperative and villela.cooperative
    assert ddpg.leader.iae < villela.leader.iae and ddpg.leader.ise < villela.leader.ise
    # Issue 18's lines: the ISE within 1.15x of the straight-line limit at the 0.1 m/s wheel limit
    # (52.2), and each follower's IAE below Villela's.
    assert ddpg.leader.ise <= 1.15 * 52.2
    assert all(ours.iae < theirs.iae for ours, theirs in zip(ddpg.robots[1:], villela.robots[1:], strict=True))
    assert ddpg.iae_total < villela.iae_total and ddpg.ise_total < villela.ise_total
    assert ddpg.collisions == 0
    assert ddpg.settle_time is not None  # the wedge re-forms at the target
    assert ddpg.leader_arrival_time is not None and ddpg.leader_arrival_time < villela.leader_arrival_time


def test_ddpg_reaches_the_target_sooner_from_the_same_start() -> None:
    villela, ddpg = (row.metrics for row in compare(load_scenario("single"), ["villela", "ddpg"]))
    assert ddpg.leader_arrival_time is not None and villela.leader_arrival_time is not None
    assert ddpg.leader_arrival_time < villela.leader_arrival_time
    assert ddpg.leader.iae < villela.leader.iae


@pytest.mark.parametrize(("layout", "cooperative"), [(18, True), (28, False)], ids=["18-coop", "28-alone"])
def test_the_suite_layouts_turn_44_missed_arrive_without_a_stall(layout: int, cooperative: bool) -> None:
    """Suite 2025 as it runs (the fallback's law with a floor, followers giving way): turn 44's shipped
    pair stalled in layout 18 (the fallback's eq. 6 stood its waiting leader still for 10 s) and did not
    arrive in layout 28 (a follower beside its leader steered it off its goal). The shipped pair arrives in
    both, with no stall and no collision."""
    run = run_layout(generate_layout(2025, layout, SuiteConfig()), layout, "ddpg", cooperative)
    assert run.arrived and run.stalled == () and run.collisions == 0
