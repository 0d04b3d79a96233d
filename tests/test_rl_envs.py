"""The Gymnasium and PettingZoo environments: their libraries' own checkers, seeding, spaces, rewards."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from pettingzoo.test import parallel_api_test

from khepera_lab.model.scenario import RewardWeights
from khepera_lab.rl.envs import CooperativeLeaderEnv, FormationEnv, GoToTargetEnv
from khepera_lab.sim.rewards import follower_reward, leader_reward


def _check(env) -> None:
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*render.*")  # no render modes: a headless env
        check_env(env, skip_render_check=True)


@pytest.mark.parametrize(
    "options",
    [{}, {"target_speed": 0.05}, {"extras": ("ir",)}, {"terminate_on_arrival": True, "avoidance": True}],
)
def test_go_to_target_passes_gymnasium_checker(options: dict) -> None:
    _check(GoToTargetEnv(max_episode_steps=40, **options))


def test_cooperative_leader_env_passes_gymnasium_checker() -> None:
    _check(CooperativeLeaderEnv(lambda o: np.zeros(2, dtype=np.float32), max_episode_steps=40))


@pytest.mark.parametrize("options", [{}, {"cooperative": False, "followers": 3, "extras": ("ir",)}])
def test_formation_env_passes_pettingzoo_parallel_api_test(options: dict) -> None:
    parallel_api_test(FormationEnv(max_episode_steps=30, **options), num_cycles=60)


def test_go_to_target_is_seeded_and_its_reward_is_the_papers() -> None:
    def rollout(seed: int) -> tuple[list, list]:
        env = GoToTargetEnv(max_episode_steps=25, target_speed=0.04, reward="paper")
        observation, info = env.reset(seed=seed)
        observations, rewards = [observation], []
        previous_d = info["d"]
        rng = np.random.default_rng(0)
        for _ in range(25):
            observation, reward, terminated, truncated, info = env.step(rng.uniform(-0.1, 0.1, 2))
            expected = follower_reward(info["e"], (info["d"] - previous_d) / 0.05, RewardWeights())
            assert reward == pytest.approx(expected)
            previous_d = info["d"]
            observations.append(observation)
            rewards.append(reward)
        assert truncated and not terminated
        return observations, rewards

    a, b, c = rollout(3), rollout(3), rollout(4)
    assert all(np.array_equal(x, y) for x, y in zip(a[0], b[0], strict=True)) and a[1] == b[1]
    assert not np.array_equal(a[0][0], c[0][0])


def test_the_shaped_reward_is_the_papers_plus_the_documented_terms() -> None:
    env = GoToTargetEnv(max_episode_steps=60, target_distance=(0.02, 0.2), conflict_weight=50.0, avoidance=True)
    _, info = env.reset(seed=5)
    previous_d = info["d"]
    rng = np.random.default_rng(1)
    for _ in range(60):
        _, reward, _, _, info = env.step(rng.uniform(-0.1, 0.1, 2))
        d, e = info["d"], info["e"]
        fade = min(1.0, d / 0.05)
        expected = -10.0 * fade * e * e - 36.0 * (d - previous_d) / 0.05 - 10.0 * d - 50.0 * info["conflict"]
        if d < 0.02:
            expected += 2.0
        assert reward == pytest.approx(expected)
        previous_d = d
    with pytest.raises(ValueError, match="reward must be"):
        GoToTargetEnv(reward="curiosity")  # type: ignore[arg-type]


def test_go_to_target_observation_is_the_simulations_error_and_actions_are_clipped() -> None:
    env = GoToTargetEnv(max_episode_steps=10, reward="paper")
    observation, info = env.reset(seed=11)
    assert env.observation_space.contains(observation)
    assert observation[1] == pytest.approx(info["d"], abs=1e-6)
    # Standing still: v_d = 0, so R_f = -10·e², and the next frame of the real simulation agrees.
    observation, reward, *_ = env.step(np.zeros(2, dtype=np.float32))
    assert reward == pytest.approx(-10.0 * info["e"] ** 2)
    env.step(np.zeros(2, dtype=np.float32))
    assert env.simulation.latest.distance_error[0] == pytest.approx(observation[1], abs=1e-6)
    assert env.simulation.latest.heading_error[0] == pytest.approx(observation[0], abs=1e-6)
    env.step(np.array([5.0, -5.0], dtype=np.float32))  # beyond the limit: clipped to 0.1 m/s
    assert env.simulation.latest.wheel_speeds[0].tolist() == pytest.approx([0.1, -0.1])
    with pytest.raises(ValueError, match="finite"):
        env.step(np.array([math.nan, 0.0]))


def test_formation_rewards_include_d_s_only_when_cooperative() -> None:
    for cooperative in (True, False):
        env = FormationEnv(cooperative=cooperative, max_episode_steps=5)
        observations, infos = env.reset(seed=2)
        assert observations["leader"].shape == ((3,) if cooperative else (2,))
        previous = {a: infos[a]["d"] for a in env.agents}
        actions = {a: np.array([0.05, 0.03], dtype=np.float32) for a in env.agents}
        observations, rewards, _, truncations, infos = env.step(actions)
        d_s = infos["leader"]["d_s"]
        assert d_s == pytest.approx(sum(infos[a]["d"] for a in env.possible_agents[1:]))
        if cooperative:
            assert observations["leader"][2] == pytest.approx(d_s, rel=1e-5)
        v_d = (infos["leader"]["d"] - previous["leader"]) / 0.05
        expected = leader_reward(infos["leader"]["e"], v_d, d_s, cooperative, RewardWeights())
        assert rewards["leader"] == pytest.approx(expected)
        v_df = (infos["follower_1"]["d"] - previous["follower_1"]) / 0.05
        assert rewards["follower_1"] == pytest.approx(
            follower_reward(infos["follower_1"]["e"], v_df, RewardWeights())
        )
        assert not any(truncations.values())


@pytest.mark.parametrize("env_id", ["KheperaGoToTarget-v0", "KheperaCooperativeLeader-v0"])
def test_gymnasium_make_finds_the_environments_by_id(env_id: str) -> None:
    import gymnasium

    import khepera_lab.rl  # noqa: F401  (registers the ids)

    env = gymnasium.make(env_id, max_episode_steps=40)
    _check(env.unwrapped)
    observation, _ = env.reset(seed=0)
    assert env.observation_space.contains(observation)
    _, reward, *_ = env.step(env.action_space.sample())
    assert np.isfinite(reward)
    env.close()


def test_the_rl_configs_import_without_torch() -> None:
    import subprocess
    import sys

    code = (
        "import sys; sys.modules['torch'] = None\n"
        "from khepera_lab.rl.config import DDPGConfig, TaskConfig, default_ddpg, default_task\n"
        "assert default_ddpg('leader').critic_warmup_updates > 0\n"
        "assert default_task('follower').role == 'follower' and TaskConfig().wheel_limit == 0.1\n"
        "print(DDPGConfig().to_dict()['batch_size'])"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "256"
