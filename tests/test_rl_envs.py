"""The Gymnasium and PettingZoo environments: their libraries' own checkers, seeding, spaces, rewards."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from pettingzoo.test import parallel_api_test

from khepera_lab.model.scenario import RewardWeights
from khepera_lab.rl.common import unicycle_action
from khepera_lab.rl.config import FormationEnvConfig, GoToTargetConfig, default_task, env_config
from khepera_lab.rl.envs import CooperativeLeaderEnv, FormationEnv, GoToTargetEnv
from khepera_lab.rl.episodes import EpisodeSampler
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


def test_the_wait_term_charges_a_cooperative_leader_for_driving_on_while_the_formation_is_apart() -> None:
    """-wait_weight·d_s·max(0, v/v_max) on the leader alone: forward speed while d_s > 0 costs at once,
    reversing or standing costs nothing more, and the followers' rewards are untouched."""
    plain, waiting = FormationEnv(max_episode_steps=30), FormationEnv(max_episode_steps=30, wait_weight=20.0)
    observations, _ = plain.reset(seed=4)
    waiting.reset(seed=4)
    rng = np.random.default_rng(2)
    charged = 0
    for _ in range(30):
        actions = {a: rng.uniform(-0.1, 0.1, 2).astype(np.float32) for a in plain.possible_agents}
        d_s_seen = float(observations["leader"][2])
        observations, rewards, *_ = plain.step(actions)
        _, with_wait, *_ = waiting.step(actions)
        seen_after = float(observations["leader"][2])
        forward = max(0.0, float(np.mean(actions["leader"])) / 0.1)
        assert with_wait["leader"] == pytest.approx(rewards["leader"] - 20.0 * seen_after * forward, rel=1e-5)
        assert [with_wait[a] for a in plain.possible_agents[1:]] == [rewards[a] for a in plain.possible_agents[1:]]
        charged += forward > 0 and d_s_seen > 0
    assert charged > 5
    with pytest.raises(ValueError, match="wait_weight"):
        FormationEnv(wait_weight=-1.0)


@pytest.mark.parametrize(
    "env_id",
    [
        "KheperaGoToTarget-v0",
        "KheperaGoToTarget-v1",
        "KheperaGoToTarget-v2",
        "KheperaGoToTarget-v3",
        "KheperaGoToTarget-v4",
        "KheperaCooperativeLeader-v0",
    ],
)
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


# ------------------------------------------------------------------- registration and truncation
def _episode_length(env, seed: int = 0) -> int:
    env.reset(seed=seed)
    steps, done = 0, False
    while not done:
        _, _, terminated, truncated, _ = env.step(np.zeros(2, dtype=np.float32))
        steps, done = steps + 1, terminated or truncated
    return steps


@pytest.mark.parametrize(
    ("env_id", "steps"),
    [
        ("KheperaGoToTarget-v0", 300),
        ("KheperaGoToTarget-v1", 400),
        ("KheperaGoToTarget-v2", 400),
        ("KheperaGoToTarget-v3", 400),
        ("KheperaGoToTarget-v4", 400),
        ("KheperaCooperativeLeader-v0", 600),
    ],
)
def test_the_ids_are_registered_with_their_episode_length_for_gymnasiums_time_limit(env_id: str, steps: int) -> None:
    import gymnasium
    from gymnasium.wrappers import TimeLimit

    import khepera_lab.rl  # noqa: F401  (registers the ids)

    env = gymnasium.make(env_id)
    assert env.spec.max_episode_steps == steps
    assert isinstance(env, TimeLimit) and env.unwrapped.max_episode_steps is None  # no truncation of its own
    env.close()


def test_gymnasium_make_truncates_at_the_asked_length_not_the_envs_default() -> None:
    import gymnasium

    import khepera_lab.rl  # noqa: F401

    assert _episode_length(gymnasium.make("KheperaGoToTarget-v0", max_episode_steps=305)) == 305
    assert _episode_length(gymnasium.make("KheperaGoToTarget-v0", max_episode_steps=7)) == 7
    assert _episode_length(gymnasium.make("KheperaCooperativeLeader-v0", max_episode_steps=4)) == 4


def test_direct_construction_and_the_trainer_keep_their_own_truncation() -> None:
    from khepera_lab.rl.train import make_env

    assert GoToTargetEnv().max_episode_steps == 300 and FormationEnv().max_episode_steps == 600
    assert CooperativeLeaderEnv(lambda o: np.zeros(2, dtype=np.float32)).max_episode_steps == 600
    assert _episode_length(GoToTargetEnv(max_episode_steps=12)) == 12
    for role in ("follower", "leader"):
        task = default_task(role)
        task.episode_steps = 9
        assert _episode_length(make_env(task)) == 9


def test_gymnasium_make_by_module_path_works_in_a_fresh_interpreter() -> None:
    import subprocess
    import sys

    code = (
        "import gymnasium, numpy as np\n"
        "env = gymnasium.make('khepera_lab.rl:KheperaGoToTarget-v0', max_episode_steps=3)\n"
        "env.reset(seed=0)\n"
        "print([env.step(np.zeros(2, dtype=np.float32))[3] for _ in range(3)])\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "[False, False, True]"


# ----------------------------------------------------------------------- settings, one sampler
def _rollout(env, seed: int, steps: int) -> list:
    observation, _ = env.reset(seed=seed)
    rng, trace = np.random.default_rng(0), [observation.tolist()]
    for _ in range(steps):
        observation, reward, *_ = env.step(rng.uniform(-0.1, 0.1, 2))
        trace.append((observation.tolist(), reward))
    return trace


def test_an_env_is_the_same_from_keywords_from_its_config_and_from_a_task() -> None:
    from khepera_lab.rl.train import make_env

    keywords = GoToTargetEnv(target_speed=0.04, obstacle_probability=1.0, avoidance=True, max_episode_steps=20)
    config = GoToTargetConfig(target_speed=0.04, obstacle_probability=1.0, avoidance=True, max_episode_steps=20)
    assert keywords.config == config
    assert _rollout(keywords, 3, 20) == _rollout(GoToTargetEnv(config), 3, 20)
    task = default_task("follower")
    assert _rollout(GoToTargetEnv(task), 5, 10) == _rollout(make_env(task), 5, 10)
    settings = env_config(task)
    assert isinstance(settings, GoToTargetConfig)
    assert settings.max_episode_steps == task.episode_steps
    assert settings.moving_probability == task.moving_target_fraction
    assert settings.robot.max_wheel_speed == task.wheel_limit and settings.features == task.features
    assert (settings.arena.width, settings.arena.height) == task.arena
    leader = env_config(default_task("leader"))
    assert isinstance(leader, FormationEnvConfig) and leader.cooperative and leader.max_episode_steps == 600


def test_bad_settings_are_refused_by_name() -> None:
    with pytest.raises(TypeError, match="no setting 'speed'"):
        GoToTargetEnv(speed=1.0)
    with pytest.raises(TypeError, match="expected a GoToTargetConfig, got a FormationEnvConfig"):
        GoToTargetEnv(default_task("leader"))
    with pytest.raises(ValueError, match="target_distance"):
        GoToTargetEnv(target_distance=(1.0, 0.5))
    with pytest.raises(ValueError, match="at least one follower"):
        FormationEnv(followers=0)
    with pytest.raises(ValueError, match="only a cooperative leader observes d_s"):
        GoToTargetEnv(features=("e", "d", "d_s"))


def test_both_envs_draw_their_episodes_from_the_one_sampler() -> None:
    from gymnasium.utils import seeding

    env = GoToTargetEnv(obstacle_probability=1.0, max_obstacles=3, target_speed=0.05)
    env.reset(seed=8)
    episode = EpisodeSampler(env.config).sample(seeding.np_random(8)[0])
    scenario = env.simulation.scenario
    assert (scenario.robots[0].x, scenario.robots[0].y, scenario.robots[0].theta) == episode.poses[0]
    assert (scenario.target.x, scenario.target.y) == episode.target and scenario.seed == episode.seed
    assert [o.name for o in scenario.obstacles] == [o.name for o in episode.obstacles]
    formation = FormationEnv(obstacle_probability=1.0, followers=3)
    formation.reset(seed=8)
    episode = EpisodeSampler(formation.config).sample(np.random.default_rng(8))
    assert [(r.x, r.y, r.theta) for r in formation.simulation.scenario.robots] == list(episode.poses)
    assert formation.simulation.scenario.seed == episode.seed


def test_a_lone_robots_episodes_have_obstacles_and_bystanders_clear_of_start_and_target() -> None:
    config = GoToTargetConfig(obstacle_probability=1.0, max_obstacles=3)
    sampler, rng, body = EpisodeSampler(config), np.random.default_rng(1), config.robot.body_radius
    bystanders = 0
    for _ in range(40):
        episode = sampler.sample(rng)
        x, y, _ = episode.poses[0]
        assert 1 <= len(episode.obstacles) <= 3 and episode.target_velocity == (0.0, 0.0)
        assert 0.1 <= math.dist((x, y), episode.target) <= 1.2
        for o in episode.obstacles:
            assert math.dist((o.x, o.y), (x, y)) >= o.radius + body + 0.02
            assert math.dist((o.x, o.y), episode.target) >= o.radius + 0.1
        bystanders += sum(o.radius == body for o in episode.obstacles)
    assert bystanders > 0


def test_a_formations_episodes_keep_the_robots_apart_inside_the_margin() -> None:
    config = FormationEnvConfig(followers=3, min_separation=0.3, obstacle_probability=0.5)
    sampler, rng = EpisodeSampler(config), np.random.default_rng(2)
    half_w, half_h = config.arena.width / 2 - config.margin, config.arena.height / 2 - config.margin
    for _ in range(20):
        episode = sampler.sample(rng)
        assert len(episode.poses) == 4
        assert all(abs(x) <= half_w and abs(y) <= half_h for x, y, _ in episode.poses)
        assert all(
            math.dist(a[:2], b[:2]) >= 0.3 for k, a in enumerate(episode.poses) for b in episode.poses[k + 1 :]
        )


def test_the_formations_shaped_reward_is_the_go_to_targets() -> None:
    env = FormationEnv(
        cooperative=False,
        max_episode_steps=40,
        target_distance=(0.3, 0.5),
        follower_offset=0.05,
        distance_weight=2.0,
        conflict_weight=4.0,
        heading_fade=0.3,
        arrival_bonus=1.0,
        arrival_radius=0.35,
        avoidance=True,
    )
    _, infos = env.reset(seed=6)
    previous = {a: infos[a]["d"] for a in env.agents}
    rng = np.random.default_rng(3)
    for _ in range(40):
        _, rewards, _, _, infos = env.step({a: rng.uniform(-0.1, 0.1, 2) for a in env.possible_agents})
        for agent, info in infos.items():
            d, e = info["d"], info["e"]
            v_d = (d - previous[agent]) / 0.05
            if agent == "leader":
                paper = leader_reward(e, v_d, 0.0, False, RewardWeights())
            else:
                paper = follower_reward(e, v_d, RewardWeights())
            expected = paper + 10.0 * (1.0 - min(1.0, d / 0.3)) * e * e - 2.0 * d - 4.0 * info["conflict"]
            expected += 1.0 if d < 0.35 else 0.0
            assert rewards[agent] == pytest.approx(expected)
            previous[agent] = d


# ------------------------------------------------------------------------------------ v1 and faults
def _drive_to_target(env, seed: int) -> tuple[list[float], bool, bool, dict]:
    """Villela-like steering straight at the target; the rewards, and how the episode ended."""
    observation, _ = env.reset(seed=seed)
    rewards, terminated, truncated, info = [], False, False, {}
    while not (terminated or truncated):
        e, d = float(observation[0]), float(observation[1])
        forward = 0.1 * max(0.0, math.cos(e)) * min(1.0, d / 0.1)
        turn = 0.05 * max(-1.0, min(1.0, e))
        action = np.clip([forward - turn, forward + turn], -0.1, 0.1).astype(np.float32)
        observation, reward, terminated, truncated, info = env.step(action)
        rewards.append(reward)
    return rewards, terminated, truncated, info


def test_v1_rewards_progress_and_ends_on_arrival_with_the_goal_bonus() -> None:
    import gymnasium

    import khepera_lab.rl  # noqa: F401

    env = gymnasium.make("KheperaGoToTarget-v1")
    _check(env.unwrapped)
    rewards, terminated, truncated, info = _drive_to_target(env, seed=3)
    assert terminated and not truncated and info["d"] < 0.05
    assert 10.0 - 1.0 <= rewards[-1] <= 10.0 + 1.0  # the arriving step: progress (|.| <= 1) plus the bonus
    assert all(-1.0 - 1e-6 <= r <= 1.0 + 1e-6 for r in rewards[:-1])
    assert max(rewards[:-1]) > 0.5  # driving straight at the target gains most of a full-speed step
    standing = gymnasium.make("KheperaGoToTarget-v1")
    standing.reset(seed=3)
    _, reward, *_ = standing.step(np.zeros(2, dtype=np.float32))
    assert reward == pytest.approx(0.0, abs=1e-9)


def test_v2_charges_every_step_so_that_standing_still_costs_and_arriving_still_pays() -> None:
    import gymnasium

    import khepera_lab.rl  # noqa: F401

    env = gymnasium.make("KheperaGoToTarget-v2")
    _check(env.unwrapped)
    rewards, terminated, truncated, info = _drive_to_target(env, seed=3)
    assert terminated and not truncated and info["d"] < 0.05
    assert 10.0 - 1.25 <= rewards[-1] <= 10.0 + 0.75
    assert all(-1.25 - 1e-6 <= r <= 0.75 + 1e-6 for r in rewards[:-1])
    v1 = gymnasium.make("KheperaGoToTarget-v1")
    v1_rewards, *_ = _drive_to_target(v1, seed=3)
    assert len(v1_rewards) == len(rewards)  # the same episode: only the reward differs
    assert rewards == pytest.approx([r - 0.25 for r in v1_rewards])
    standing = gymnasium.make("KheperaGoToTarget-v2")
    standing.reset(seed=3)
    _, reward, *_ = standing.step(np.zeros(2, dtype=np.float32))
    assert reward == pytest.approx(-0.25, abs=1e-9)
    with pytest.raises(ValueError, match="step_cost"):
        GoToTargetEnv(reward="progress", step_cost=float("nan"))
    with pytest.raises(ValueError, match="step_cost"):
        GoToTargetEnv(reward="progress", step_cost=-1.0)


def test_v3_charges_the_wheel_effort_on_top_of_v2() -> None:
    """v3 = v2 minus 0.25 times the mean squared wheel command as a share of the limit: the same
    episode, a full-speed step costs 0.25 more, a standing one nothing more."""
    import gymnasium

    import khepera_lab.rl  # noqa: F401

    env = gymnasium.make("KheperaGoToTarget-v3")
    _check(env.unwrapped)
    actions: list[np.ndarray] = []
    original_step = env.step

    def recording_step(action):
        actions.append(np.asarray(action, dtype=float))
        return original_step(action)

    env.step = recording_step
    rewards, terminated, truncated, info = _drive_to_target(env, seed=3)
    assert terminated and not truncated and info["d"] < 0.05
    v2_rewards, *_ = _drive_to_target(gymnasium.make("KheperaGoToTarget-v2"), seed=3)
    assert len(v2_rewards) == len(rewards)
    efforts = [0.5 * float(np.sum((a / 0.1) ** 2)) for a in actions]
    assert max(efforts) > 0.5  # the episode has fast steps, so the check below can fail
    assert rewards == pytest.approx([r - 0.25 * u for r, u in zip(v2_rewards, efforts, strict=True)])
    standing = gymnasium.make("KheperaGoToTarget-v3")
    standing.reset(seed=3)
    _, reward, *_ = standing.step(np.zeros(2, dtype=np.float32))
    assert reward == pytest.approx(-0.25, abs=1e-9)
    for bad in (float("inf"), -0.5):
        with pytest.raises(ValueError, match="effort_cost"):
            GoToTargetEnv(reward="progress", effort_cost=bad)


def test_the_unicycle_action_maps_forward_and_turn_shares_to_wheels_keeping_the_curvature() -> None:
    assert unicycle_action([1.0, 0.0], 0.1) == (0.1, 0.1)  # full speed ahead: the turn still free
    assert unicycle_action([0.0, -1.0], 0.1) == (0.1, -0.1)  # pivot right
    assert unicycle_action([1.0, 1.0], 0.1) == pytest.approx((0.0, 0.1))  # scaled down together
    assert unicycle_action([0.6, 0.2], 0.1) == pytest.approx((0.04, 0.08))
    assert unicycle_action([5.0, 0.0], 0.1) == (0.1, 0.1)  # outside the box: clipped
    with pytest.raises(ValueError, match="finite"):
        unicycle_action([float("nan"), 0.0], 0.1)
    with pytest.raises(ValueError, match="shape"):
        unicycle_action([1.0, 0.0, 0.0], 0.1)
    with pytest.raises(ValueError, match="action must be"):
        GoToTargetEnv(action="tank")


def test_v4_is_v3_with_forward_and_turn_as_the_action() -> None:
    """The same episode driven through v3's wheels and v4's (forward, turn): the same rewards."""
    import gymnasium

    import khepera_lab.rl  # noqa: F401

    v4 = gymnasium.make("KheperaGoToTarget-v4")
    _check(v4.unwrapped)
    assert v4.action_space.low.tolist() == [-1.0, -1.0] and v4.action_space.high.tolist() == [1.0, 1.0]
    original_step = v4.step

    def as_shares(action):  # _drive_to_target's wheels (inside the limit) as (forward, turn) shares
        left, right = (float(a) / 0.1 for a in action)
        return original_step(np.array([(left + right) / 2, (right - left) / 2], dtype=np.float32))

    v4.step = as_shares
    rewards, terminated, truncated, info = _drive_to_target(v4, seed=3)
    assert terminated and not truncated and info["d"] < 0.05
    v3_rewards, *_ = _drive_to_target(gymnasium.make("KheperaGoToTarget-v3"), seed=3)
    assert rewards == pytest.approx(v3_rewards, abs=1e-5)


def test_v0_is_unchanged_by_v1() -> None:
    import gymnasium

    import khepera_lab.rl  # noqa: F401

    made = gymnasium.make("KheperaGoToTarget-v0").unwrapped
    assert made.config.reward == "shaped" and not made.config.terminate_on_arrival
    with pytest.raises(ValueError, match="reward must be"):
        GoToTargetEnv(reward="fast")


def test_follower_faults_are_drawn_only_when_asked_and_then_fail_one_follower_early() -> None:
    plain = EpisodeSampler(FormationEnvConfig())
    faulty = EpisodeSampler(FormationEnvConfig(follower_fault_probability=1.0))
    kinds = set()
    for seed in range(30):
        a = plain.sample(np.random.default_rng(seed))
        b = faulty.sample(np.random.default_rng(seed))
        assert a.faults == () and (a.poses, a.target, a.seed) == (b.poses, b.target, b.seed)
        (fault,) = b.faults
        assert fault.robot in ("follower_1", "follower_2") and 0.0 <= fault.at <= 15.0
        kinds.add(fault.kind)
        if fault.kind == "wheel":
            assert fault.factor <= 0.4
    assert kinds == {"stop", "wheel", "kidnap"}
    with pytest.raises(ValueError, match="follower_fault_probability"):
        FormationEnvConfig(follower_fault_probability=1.5)


def test_a_stopped_follower_in_a_leader_episode_is_left_out_of_what_the_leader_sees() -> None:
    env = CooperativeLeaderEnv(follower_fault_probability=1.0)
    for seed in range(8):
        env.reset(seed=seed)
        (fault,) = env.formation.simulation.scenario.faults.robot_faults
        if fault.kind == "stop" and fault.at < 5.0:
            break
    else:
        pytest.fail("no early stop among 8 seeds")
    infos = []
    for _ in range(600):
        observation, _, _, truncated, info = env.step(np.zeros(2, dtype=np.float32))
        infos.append((float(observation[2]), info["d_s"]))
        if truncated:
            break
    seen, true = infos[-1]
    assert true > 0.05 and seen < true  # the dead follower's error no longer reaches the leader
    task = default_task("leader")
    assert task.follower_fault_probability > 0
    assert env_config(task).follower_fault_probability == task.follower_fault_probability
