"""``gymnasium.make_vec`` on the go-to-target ids: N sub-environments in one batched world that are, until a
contact, the single env with the same seed, and that behave as a Gymnasium vector env must."""

from __future__ import annotations

import dataclasses

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.vector import AutoresetMode

import khepera_lab.rl  # noqa: F401  (registers the ids)
from khepera_lab.rl.registration import GO_TO_TARGET_ID, GO_TO_TARGET_V4_ID
from khepera_lab.rl.vector import GoToTargetVectorEnv

ENVS = 5
CROWDED = {"obstacle_probability": 0.7, "max_obstacles": 2, "avoidance": True, "extras": ("ir",), "target_speed": 0.05}


def _single_step(env: gym.Env, finished: np.ndarray, k: int, action: np.ndarray) -> tuple:
    """What the single env k gives for this step, as a NEXT_STEP vector env does: a finished episode
    starts over (first observation, reward 0, neither flag) instead of stepping."""
    if finished[k]:
        expected, reward, end, cut = env.reset()[0], 0.0, False, False
    else:
        expected, reward, end, cut, _ = env.step(action)
    finished[k] = end or cut
    return expected, reward, end, cut


def _make(env_id: str, **settings: object) -> gym.vector.VectorEnv:
    return gym.make_vec(env_id, num_envs=ENVS, vectorization_mode="vector_entry_point", **settings)


@pytest.mark.parametrize(
    ("env_id", "settings"),
    [(GO_TO_TARGET_ID, {}), (GO_TO_TARGET_V4_ID, {}), (GO_TO_TARGET_ID, CROWDED)],
    ids=["v0", "v4", "v0 with obstacles, IR, avoidance and moving targets"],
)
def test_each_sub_environment_is_the_single_env_with_its_seed(env_id: str, settings: dict) -> None:
    """900 random steps (three episodes each, auto-reset on the next step) of the vector env and of
    gymnasium.make(id) seeded 10 + k, compared until a sub-environment's robot first touches something."""
    vector = _make(env_id, **settings)
    singles = [gym.make(env_id, **settings) for _ in range(ENVS)]
    observation, _ = vector.reset(seed=10)
    for k, env in enumerate(singles):
        assert np.array_equal(observation[k], env.reset(seed=10 + k)[0])
    rng = np.random.default_rng(0)
    high = vector.single_action_space.high
    finished = np.zeros(ENVS, dtype=bool)
    touched = np.zeros(ENVS, dtype=bool)
    compared, ends, seen = 0, 0, 0
    for _ in range(900):
        actions = (rng.uniform(-1.0, 1.0, (ENVS, 2)) * high).astype(np.float32)
        observation, rewards, terminated, truncated, info = vector.step(actions)
        touched |= info["touching"]
        for k, env in enumerate(singles):
            expected, reward, end, cut = _single_step(env, finished, k, actions[k])
            if touched[k]:
                continue
            assert np.allclose(observation[k], expected, rtol=0.0, atol=1e-6)
            assert rewards[k] == pytest.approx(reward, abs=1e-9)
            assert (terminated[k], truncated[k]) == (end, cut)
            compared += 1
            ends += int(end or cut)
            if "extras" in settings:
                seen += int((observation[k][-8:] < 0.2).any())
    assert compared >= 0.8 * 900 * ENVS and ends >= 2 * ENVS * 0.8
    if "extras" in settings:
        assert seen > 50, "obstacles must have been in sight for the IR comparison to mean anything"


def test_the_vector_env_passes_the_checks_a_gymnasium_vector_env_must() -> None:
    vector = _make(GO_TO_TARGET_ID)
    assert isinstance(vector.unwrapped, GoToTargetVectorEnv)
    assert vector.metadata["autoreset_mode"] == AutoresetMode.NEXT_STEP
    assert vector.observation_space.shape == (ENVS, *vector.single_observation_space.shape)
    assert vector.action_space.shape == (ENVS, 2)
    first, _ = vector.reset(seed=3)
    again, _ = vector.reset(seed=3)
    assert np.array_equal(first, again), "reset(seed) must be deterministic"
    assert vector.observation_space.contains(first)
    assert np.array_equal(vector.reset(seed=np.int64(3))[0], first), "a numpy integer seeds as an int does"
    seeded = [vector.reset(seed=[3, None, 5, None, 7])[0]]
    assert np.array_equal(seeded[0][0], first[0]) and np.array_equal(seeded[0][2], first[2])
    vector.action_space.seed(0)
    previous = first
    for _ in range(50):
        observation, rewards, terminated, truncated, info = vector.step(vector.action_space.sample())
        assert vector.observation_space.contains(observation)
        assert not np.shares_memory(observation, previous), "returned data must not be reused"
        assert rewards.shape == terminated.shape == truncated.shape == (ENVS,)
        assert rewards.dtype == np.float64 and terminated.dtype == truncated.dtype == np.bool_
        assert np.isfinite(rewards).all() and info["d"].shape == (ENVS,)
        previous = observation
    wild = np.full((ENVS, 2), 1e6, dtype=np.float32)  # outside the box: clipped, as the single env does
    assert np.isfinite(vector.step(wild)[1]).all()


def test_a_finished_sub_environment_starts_over_on_its_next_step() -> None:
    vector = _make(GO_TO_TARGET_ID, max_episode_steps=4)
    vector.reset(seed=0)
    zeros = np.zeros((ENVS, 2), dtype=np.float32)
    for _ in range(3):
        assert not vector.step(zeros)[3].any()
    _, _, _, truncated, _ = vector.step(zeros)
    assert truncated.all()  # truncated at the time limit make_vec was given
    observation, rewards, terminated, truncated, _ = vector.step(zeros)
    assert not terminated.any() and not truncated.any() and (rewards == 0.0).all()
    assert vector.observation_space.contains(observation)


def test_bad_vector_env_inputs_are_one_line_errors() -> None:
    with pytest.raises(ValueError, match="num_envs"):
        GoToTargetVectorEnv(0)
    with pytest.raises(ValueError, match="num_envs"):
        GoToTargetVectorEnv(True)
    vector = GoToTargetVectorEnv(2)
    with pytest.raises(RuntimeError, match="reset"):
        vector.step(np.zeros((2, 2)))
    vector.reset(seed=0)
    with pytest.raises(ValueError, match="shape"):
        vector.step(np.zeros((3, 2)))
    with pytest.raises(ValueError, match="finite"):
        vector.step(np.array([[np.nan, 0.0], [0.0, 0.0]]))
    with pytest.raises(ValueError, match="integer seeds"):
        vector.reset(seed=[1])


def test_the_trainer_runs_on_the_batched_env_and_counts_transitions_not_steps() -> None:
    """``ddpg.envs`` > 1: every step of the 4 sub-environments adds 4 transitions (none for the step that
    starts a finished one over) and is followed by one update; episodes are the sub-environments'."""
    torch = pytest.importorskip("torch")
    from khepera_lab.rl.config import DDPGConfig
    from khepera_lab.rl.ddpg import train_vector
    from khepera_lab.rl.train import actor_spec, default_task

    task = default_task("follower")
    spec = actor_spec(task, (16, 16))
    config = DDPGConfig(total_steps=200, learning_starts=40, batch_size=32, envs=4, actor_hidden=(16, 16),
                        critic_hidden=(16, 16))
    runs = []
    for _ in range(2):
        envs = GoToTargetVectorEnv(4, task, max_episode_steps=20)
        runs.append(train_vector(envs, spec, config, progress=False))
    result = runs[0]
    assert result.steps == 200
    assert [row.length for row in result.curve] == [20] * len(result.curve) and len(result.curve) >= 8
    assert result.curve[-1].step <= 200 and result.curve[0].step == 80  # 4 episodes of 20 end together
    # 50 steps of 4 transitions and 2 that start the sub-environments over (steps 21 and 42, adding
    # none): 52 steps; one update follows each step from the 10th (transition 40) on.
    assert result.agent.updates == 52 - 9
    same = [torch.cat([p.flatten() for p in r.agent.actor.parameters()]) for r in runs]
    assert torch.equal(same[0], same[1]), "a seeded run on the batched env must be deterministic"


def _leader_envs(envs: int, settings: dict) -> tuple[gym.vector.VectorEnv, list[gym.Env]]:
    """The leader's vector env of ``envs`` formations and as many single envs, reset with seeds 10 and
    10 + k: their first observations must already be equal."""
    from khepera_lab.rl.registration import COOPERATIVE_LEADER_ID

    vector = gym.make_vec(COOPERATIVE_LEADER_ID, num_envs=envs, vectorization_mode="vector_entry_point", **settings)
    singles = [gym.make(COOPERATIVE_LEADER_ID, **settings) for _ in range(envs)]
    observation, _ = vector.reset(seed=10)
    for k, env in enumerate(singles):
        assert np.array_equal(observation[k], env.reset(seed=10 + k)[0])
    return vector, singles


@pytest.mark.parametrize(
    "settings", [{}, {"obstacle_probability": 0.6, "max_obstacles": 2, "avoidance": True}], ids=["open", "obstacles"]
)
def test_each_cooperative_leader_sub_environment_is_the_single_env_with_its_seed(settings: dict) -> None:
    """The leader's id: 1,300 random leader actions (two episodes of 600 steps and the auto-reset), the
    followers driven by the shipped follower policy, against gymnasium.make(id) seeded 10 + k."""
    from khepera_lab.rl.vector import CooperativeLeaderVectorEnv

    envs = 3
    vector, singles = _leader_envs(envs, settings)
    assert isinstance(vector.unwrapped, CooperativeLeaderVectorEnv)
    rng = np.random.default_rng(0)
    finished = np.zeros(envs, dtype=bool)
    touched = np.zeros(envs, dtype=bool)
    compared = truncations = 0
    for _ in range(1300):
        actions = rng.uniform(-0.1, 0.1, (envs, 2)).astype(np.float32)
        observation, rewards, terminated, truncated, info = vector.step(actions)
        assert vector.observation_space.contains(observation)
        touched |= info["touching"]
        for k, env in enumerate(singles):
            expected, reward, end, cut = _single_step(env, finished, k, actions[k])
            if touched[k]:
                continue
            assert np.allclose(observation[k], expected, rtol=0.0, atol=1e-6)
            assert rewards[k] == pytest.approx(reward, rel=1e-9, abs=1e-9)
            assert (terminated[k], truncated[k]) == (end, cut)
            compared += 1
            truncations += int(cut)
    assert compared >= 2 * 1300 and truncations >= 2


def test_the_formation_batch_gives_one_array_per_role() -> None:
    from khepera_lab.rl.vector import FormationVectorEnv

    formation = FormationVectorEnv(4, followers=3, cooperative=True, max_episode_steps=30)
    observations, info = formation.reset(seed=1)
    assert observations["leader"].shape == (4, 3) and observations["followers"].shape == (4, 3, 2)
    assert formation.leader_space.contains(observations["leader"][0])
    actions = {"leader": np.full((4, 2), 0.05), "followers": np.full((4, 3, 2), 0.05)}
    for _ in range(30):
        observations, rewards, terminated, truncated, info = formation.step(actions)
    assert rewards["leader"].shape == (4,) and rewards["followers"].shape == (4, 3)
    assert truncated.all() and not terminated.any()
    assert np.allclose(info["d_s_seen"], info["d_s"])  # slot_tolerance 0: every follower's whole error
    with pytest.raises(ValueError, match="followers"):
        formation.step({"leader": np.zeros((4, 2)), "followers": np.zeros((4, 2, 2))})


@pytest.mark.parametrize("avoidance", [False, True], ids=["open", "obstacles"])
def test_failing_followers_and_the_wait_guard_are_the_single_envs(avoidance: bool) -> None:
    """Every episode fails a follower (its motors stop, a wheel wears or it is kidnapped, at a random
    time): 1,900 random leader actions on 4 formations (three episodes each) against the single env
    seeded 10 + k, compared until a contact, episode by episode. The guard must have left followers out,
    and both envs at the same steps (the leader's d_s is one of its inputs)."""

    settings = {"follower_fault_probability": 1.0}
    if avoidance:
        settings |= {"obstacle_probability": 0.6, "max_obstacles": 2, "avoidance": True}
    envs = 4
    vector, singles = _leader_envs(envs, settings)
    formation = vector.unwrapped.formation
    kinds = {fault.kind for faults in formation.faults._faults if faults for fault in faults._pending}
    rng = np.random.default_rng(0)
    finished = np.zeros(envs, dtype=bool)
    touched = np.zeros(envs, dtype=bool)
    compared = left_out = 0
    for _ in range(1900):
        actions = rng.uniform(-0.1, 0.1, (envs, 2)).astype(np.float32)
        observation, rewards, terminated, truncated, info = vector.step(actions)
        touched |= info["touching"]
        left_out += int((~formation.guard.waited_for).sum())
        for k, env in enumerate(singles):
            expected, reward, end, cut = _single_step(env, finished, k, actions[k])
            if not touched[k]:
                assert np.allclose(observation[k], expected, rtol=0.0, atol=1e-6)
                # Rounding only: the followers' policy reads the IR, so the two worlds' last-digit
                # differences (analytic rays against Chipmunk's queries) feed back step by step, and the
                # reward multiplies d's by 12/Ts. Measured: at most 4.8e-10 with the shipped follower
                # (seed 4), 3.5e-8 with seed 3's, so the bound leaves room for a retrained one.
                assert rewards[k] == pytest.approx(reward, rel=1e-8, abs=1e-7)
                assert (terminated[k], truncated[k]) == (end, cut)
                compared += 1
            if cut:
                touched[k] = False  # the next episode is compared afresh
    assert compared >= 4000, f"steps compared before contacts: {compared}"
    assert left_out > 100, "the guard must have left a failed follower out for the test to mean anything"
    assert len(kinds) >= 2, f"the first episodes' faults were only {kinds}"


def test_the_leaders_recipe_trains_on_batched_formations_with_failing_followers() -> None:
    pytest.importorskip("torch")
    from khepera_lab.rl.config import DDPGConfig
    from khepera_lab.rl.ddpg import train_vector
    from khepera_lab.rl.train import actor_spec, default_task, make_env
    from khepera_lab.rl.vector import CooperativeLeaderVectorEnv

    recipe = default_task("leader")
    assert recipe.follower_fault_probability > 0
    task = dataclasses.replace(recipe, episode_steps=20)
    envs = CooperativeLeaderVectorEnv(2, task)
    assert envs.single_observation_space == make_env(task).observation_space  # the leader's own inputs
    spec = actor_spec(task, (16, 16))
    config = DDPGConfig(total_steps=80, learning_starts=20, batch_size=16, envs=2, actor_hidden=(16, 16),
                        critic_hidden=(16, 16))
    result = train_vector(envs, spec, config, progress=False)
    assert result.steps == 80 and [row.length for row in result.curve] == [20] * 4


def test_every_role_of_the_formation_batch_is_the_parallel_envs_with_failing_followers() -> None:
    """FormationVectorEnv against PettingZoo's FormationEnv seeded 10 + k, a follower failing in every
    episode (a kidnap among them: the reward of a kidnapped follower counts its jump as the single env
    does): every agent's observation and reward, one episode of 400 steps, until a contact."""
    from khepera_lab.rl.formation_env import FormationEnv
    from khepera_lab.rl.vector import FormationVectorEnv

    settings = {"follower_fault_probability": 1.0, "cooperative": True, "max_episode_steps": 400}
    envs = 6
    batch = FormationVectorEnv(envs, **settings)
    singles = [FormationEnv(**settings) for _ in range(envs)]
    observations, _ = batch.reset(seed=10)
    single_observations = [env.reset(seed=10 + k)[0] for k, env in enumerate(singles)]
    kinds = [faults._pending[0].kind for faults in batch.faults._faults if faults]
    assert len(kinds) == envs and "kidnap" in kinds, kinds
    agents = singles[0].possible_agents
    rng = np.random.default_rng(5)
    touched = np.zeros(envs, dtype=bool)
    compared = 0
    for _ in range(400):
        for k in range(envs):
            if touched[k]:
                continue
            leader = single_observations[k]["leader"]
            followers = np.stack([single_observations[k][a] for a in agents[1:]])
            assert np.allclose(observations["leader"][k], leader, rtol=0.0, atol=1e-6)
            assert np.allclose(observations["followers"][k], followers, rtol=0.0, atol=1e-6)
        actions = rng.uniform(-0.1, 0.1, (envs, len(agents), 2)).astype(np.float32)
        observations, rewards, _, truncated, info = batch.step({"leader": actions[:, 0], "followers": actions[:, 1:]})
        touched |= info["touching"]
        for k, env in enumerate(singles):
            single_observations[k], reward, _, _, _ = env.step({a: actions[k, i] for i, a in enumerate(agents)})
            if touched[k]:
                continue
            expected = np.array([reward[a] for a in agents])
            got = np.concatenate([[rewards["leader"][k]], rewards["followers"][k]])
            assert np.allclose(got, expected, rtol=1e-9, atol=1e-9)
            compared += 1
    assert truncated.all()
    assert compared >= envs * 300, f"steps compared before contacts: {compared}"


@pytest.mark.parametrize("env_id", ["KheperaGoToTarget-v4", "KheperaCooperativeLeader-v0"])
def test_sb3_runs_on_the_batched_worlds_and_sees_each_finished_episode_reset_at_once(env_id: str) -> None:
    """The SB3 adapter: a sub-environment that finishes is started again in the same step, its last
    observation in ``terminal_observation``, and the first observation of its next episode is the one
    Gymnasium's NEXT_STEP env gives one step later (the same draws). SAC then learns on it."""
    pytest.importorskip("stable_baselines3")
    from stable_baselines3 import SAC

    from khepera_lab.rl.sb3 import BatchedVecEnv

    settings = {"max_episode_steps": 15}
    adapter = BatchedVecEnv(gym.make_vec(env_id, num_envs=3, **settings))
    reference = gym.make_vec(env_id, num_envs=3, **settings)
    adapter.seed(21)
    observations = adapter.reset()
    expected, _ = reference.reset(seed=21)
    assert np.array_equal(observations, expected)
    rng = np.random.default_rng(4)
    for step in range(15):
        actions = rng.uniform(-0.1, 0.1, (3, 2)).astype(np.float32)
        observations, rewards, dones, infos = adapter.step(actions)
        expected, expected_rewards, terminated, truncated, _ = reference.step(actions)
        assert np.allclose(rewards, expected_rewards, atol=1e-5) and rewards.dtype == np.float32
        assert np.array_equal(dones, terminated | truncated)
        if step < 14:
            assert not dones.any() and np.array_equal(observations, expected)
    assert dones.all() and all(info["TimeLimit.truncated"] for info in infos)
    assert all(np.array_equal(info["terminal_observation"], expected[k]) for k, info in enumerate(infos))
    started, *_ = reference.step(np.zeros((3, 2), np.float32))  # NEXT_STEP: this step starts them over
    assert np.array_equal(observations, started)
    with pytest.raises(TypeError, match="batched vector envs"):
        BatchedVecEnv(gym.vector.SyncVectorEnv([lambda: gym.make("KheperaGoToTarget-v4")]))

    model = SAC("MlpPolicy", BatchedVecEnv(gym.make_vec(env_id, num_envs=4)), learning_starts=40, batch_size=32,
                seed=0)
    model.learn(200)
    assert model.num_timesteps >= 200 and model.replay_buffer.size() >= 40
