"""The shipped policies against Villela on the paper's scenarios (the claims of assets/policies/README.md)."""

from __future__ import annotations

from khepera_lab.experiment import compare
from khepera_lab.scenario import load_scenario


def test_ddpg_beats_villela_on_the_cooperative_obstacle_run() -> None:
    villela, ddpg = (row.metrics for row in compare(load_scenario("obstacles"), ["villela", "ddpg"]))
    assert ddpg.cooperative and villela.cooperative
    assert ddpg.leader.iae < villela.leader.iae and ddpg.leader.ise < villela.leader.ise
    assert ddpg.iae_total < villela.iae_total and ddpg.ise_total < villela.ise_total
    assert ddpg.collisions == 0
    assert ddpg.settle_time is not None  # the wedge re-forms at the target
    assert ddpg.leader_arrival_time is not None and ddpg.leader_arrival_time < villela.leader_arrival_time


def test_ddpg_reaches_the_target_sooner_from_the_same_start() -> None:
    villela, ddpg = (row.metrics for row in compare(load_scenario("single"), ["villela", "ddpg"]))
    assert ddpg.leader_arrival_time is not None and villela.leader_arrival_time is not None
    assert ddpg.leader_arrival_time < villela.leader_arrival_time
    assert ddpg.leader.iae < villela.leader.iae
