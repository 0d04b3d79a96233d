"""The feature table: one vocabulary for the numpy actor, both environments, training and checkpoints."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest

from khepera_lab.controllers import Observation
from khepera_lab.controllers.ddpg import input_values, load_policy
from khepera_lab.controllers.features import (
    CLIP_SETTINGS,
    FEATURE_NAMES,
    FEATURES,
    IR_FEATURES,
    NOTHING_SEEN,
    Extent,
    Reading,
    check_feature_names,
    feature_values,
    observation_bounds,
    policy_bounds,
    uses_ir,
    with_d_s,
)
from khepera_lab.model.assets import resolve_policy
from khepera_lab.rl.config import TaskConfig, default_task
from khepera_lab.rl.envs import CooperativeLeaderEnv, FormationEnv, GoToTargetEnv
from khepera_lab.rl.train import actor_spec

IR = (0.02, 0.05, 0.1, 0.2, 0.2, 0.2, 0.15, 0.03)


def test_the_table_names_every_feature_once_in_the_canonical_order() -> None:
    assert ("e", "d", "d_fine", "d_s", *(f"ir_{k}" for k in range(8))) == FEATURE_NAMES
    assert FEATURE_NAMES[4:] == IR_FEATURES and all(FEATURES[name].ir for name in IR_FEATURES)
    assert not uses_ir(("e", "d", "d_s")) and uses_ir(("e", "d", "ir_3"))
    # Every clip setting is a training setting, so a task says how each input was scaled.
    task_fields = {f.name for f in dataclasses.fields(TaskConfig)}
    assert set(CLIP_SETTINGS) == {"d_clip", "d_fine_clip", "d_s_clip", "ir_clip"} <= task_fields
    assert all(f.unit and f.meaning for f in FEATURES.values())


def test_features_are_read_from_errors_and_ir_distances() -> None:
    reading = Reading(e=0.3, d=0.5, d_s=1.25, ir=IR)
    assert feature_values(FEATURE_NAMES, reading) == [0.3, 0.5, 0.5, 1.25, *IR]
    # A view without IR readings (a control surface over (e, d)) sees nothing in range.
    assert feature_values(("e", "ir_0", "ir_7"), Reading(0.1, 0.2, 0.0, ())) == [0.1, NOTHING_SEEN, NOTHING_SEEN]
    # The actor reads a robot's Observation through the same table.
    observation = Observation(d=0.5, e=0.3, d_s=1.25, cooperative=True, ir_distance=IR)
    assert input_values(FEATURE_NAMES, observation) == feature_values(FEATURE_NAMES, reading)
    with pytest.raises(KeyError):
        feature_values(("e", "speed"), reading)


def test_observation_bounds_scale_with_the_arena_and_the_ir_range() -> None:
    low, high = observation_bounds(FEATURE_NAMES, Extent(diagonal=5.0, ir_range=0.25))
    assert low.dtype == high.dtype == np.float32
    assert low.tolist() == pytest.approx([-math.pi] + [0.0] * 11)
    assert high.tolist() == pytest.approx([math.pi, 5.0, 5.0, 40.0] + [0.25] * 8)


def test_the_environments_spaces_come_from_the_table() -> None:
    env = GoToTargetEnv(extras=("ir",), max_episode_steps=5)
    diagonal = math.hypot(env.config.arena.width, env.config.arena.height)
    low, high = observation_bounds(env.observation_names, Extent(diagonal, env.config.robot.ir_range))
    assert env.observation_names == ("e", "d", *IR_FEATURES)
    assert np.array_equal(env.observation_space.low, low) and np.array_equal(env.observation_space.high, high)
    formation = FormationEnv(features=("e", "d", "d_fine"), max_episode_steps=5)
    assert formation.features_of("leader") == ("e", "d", "d_s", "d_fine") == with_d_s(formation.features)
    assert formation.features_of("follower_1") == ("e", "d", "d_fine")
    leader = CooperativeLeaderEnv(lambda o: np.zeros(2, dtype=np.float32), max_episode_steps=5)
    assert leader.observation_names == ("e", "d", "d_s")


def test_an_environments_observation_is_the_features_read_from_its_simulation() -> None:
    env = GoToTargetEnv(features=("e", "d", "d_fine"), extras=("ir",), max_episode_steps=5)
    observation, _ = env.reset(seed=4)
    view = env.simulation.observe(ir=True)
    reading = Reading(view.errors.e[0], view.errors.d[0], 0.0, view.ir_distance[0])
    expected = np.clip(
        np.asarray(feature_values(env.observation_names, reading), dtype=np.float32),
        env.observation_space.low,
        env.observation_space.high,
    )
    assert np.array_equal(observation, expected)


@pytest.mark.parametrize("role", ["follower", "leader"])
def test_a_tasks_actor_spec_is_the_shipped_policys(role: str) -> None:
    """The table's clip settings, applied to the shipped recipe, give the shipped checkpoint's metadata."""
    spec = actor_spec(default_task(role), (64, 64))
    shipped = load_policy(role).spec
    assert spec.observation_names == shipped.observation_names
    assert spec.observation_low == shipped.observation_low
    assert spec.observation_high == shipped.observation_high == shipped.observation_scale == spec.observation_scale
    assert json.loads(spec.to_json()) == json.loads(_actor_metadata(role))


def _actor_metadata(role: str) -> str:
    from safetensors import safe_open

    with safe_open(str(resolve_policy(role)), framework="numpy") as handle:
        return (handle.metadata() or {})["actor"]


def test_policy_bounds_read_each_clip_setting() -> None:
    clips = {"d_clip": 1.5, "d_fine_clip": 0.05, "d_s_clip": 3.0, "ir_clip": 0.25}
    low, high = policy_bounds(("e", "d", "d_s", "d_fine", "ir_2"), clips)
    assert low == (-math.pi, 0.0, 0.0, 0.0, 0.0)
    assert high == (math.pi, 1.5, 3.0, 0.05, 0.25)


@pytest.mark.parametrize(
    ("features", "extras", "cooperative", "message"),
    [
        (("d", "e"), (), False, "must start with e, d"),
        (("e", "d", "d"), (), False, "at most once"),
        (("e", "d", "speed"), (), False, "speed"),
        (("e", "d"), ("sonar",), False, "unknown observation extras"),
        (("e", "d", "d_s"), (), False, "only a cooperative leader observes d_s"),
    ],
)
def test_bad_feature_names_are_refused_by_name(features, extras, cooperative, message) -> None:
    with pytest.raises(ValueError, match=message):
        check_feature_names(features, extras, cooperative=cooperative)


def test_the_ir_extra_adds_the_ir_features_not_yet_named() -> None:
    names = check_feature_names(("e", "d", "ir_1"), ("ir",), cooperative=False)
    assert names == ("e", "d", "ir_1", "ir_0", *IR_FEATURES[2:])
    assert check_feature_names(("e", "d", "d_s"), cooperative=True) == ("e", "d", "d_s")
