"""The DDPG leader the lab builds parks at its goal (``sets.LEADER_SETTLE_RADIUS``): every way the lab
makes a DDPG leader gives it the rule, no follower gets it, and in a real world the parked leader's wheels
stay at 0 where the actor alone keeps correcting."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from khepera_lab.controllers.sets import (
    LEADER_SETTLE_RADIUS,
    LEADER_SETTLE_RELEASE,
    policy_set,
    resolve_set,
    role_controller,
)
from khepera_lab.experiments.runs import run_scenario, with_overrides
from khepera_lab.experiments.seeds import seed_set
from khepera_lab.model.assets import resolve_policy
from khepera_lab.model.scenario import DDPGControllerConfig, Scenario, load_scenario
from khepera_lab.rl.sweep import SweepSpec, candidate_set

from .helpers import parked_from


def _parks(config: object) -> bool:
    return (
        isinstance(config, DDPGControllerConfig)
        and config.settle_radius == LEADER_SETTLE_RADIUS
        and config.settle_release == LEADER_SETTLE_RELEASE
    )


def test_every_ddpg_leader_the_lab_builds_parks_and_no_follower_does(tmp_path: Path) -> None:
    scenario = load_scenario("obstacles")
    assert _parks(role_controller(scenario, "leader", "ddpg"))
    assert not _parks(role_controller(scenario, "follower", "ddpg"))
    assert role_controller(scenario, "follower", "ddpg").settle_radius == 0.0
    named = resolve_set(scenario, "ddpg")
    assert _parks(named.leader) and named.follower.settle_radius == 0.0
    for trained in (policy_set("follower"), policy_set("leader")):
        assert _parks(trained.leader) and trained.follower.settle_radius == 0.0
    seed = tmp_path / "seed0"
    (seed / "follower").mkdir(parents=True)
    (seed / "follower" / "policy.safetensors").write_bytes(resolve_policy("follower").read_bytes())
    assert _parks(seed_set(seed).leader)
    for role in ("follower", "leader"):
        spec = SweepSpec(name="t", role=role, steps=10, parameters={"task.distance_weight": [5.0]})
        assert _parks(candidate_set(spec, resolve_policy(role)).leader)


def test_a_scenario_that_configures_its_ddpg_leader_keeps_its_own_settings() -> None:
    data = load_scenario("single").model_dump()
    data["controllers"]["leader"] = {"type": "ddpg", "settle_radius": 0.0}
    own = role_controller(Scenario.model_validate(data), "leader", "ddpg")
    assert isinstance(own, DDPGControllerConfig) and own.settle_radius == 0.0


def test_the_parked_leader_stands_still_where_the_actor_alone_keeps_correcting() -> None:
    parked = run_scenario(with_overrides(load_scenario("single"), controller_set="ddpg", duration=40.0)).frames
    leader = parked[0].controller_configs[0]
    assert _parks(leader)
    at = parked_from(parked)
    assert at is not None, "the leader never parked"
    assert parked[at].distance_error[0] < LEADER_SETTLE_RADIUS
    assert all(f.distance_error[0] == parked[at].distance_error[0] for f in parked[at:])
    data = parked[0].scenario.model_dump()
    data["controllers"]["leader"]["settle_radius"] = 0.0
    free = run_scenario(Scenario.model_validate(data)).frames
    assert np.abs(free[-1].wheel_speeds[0]).max() > 0
