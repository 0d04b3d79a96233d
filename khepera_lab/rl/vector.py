"""The go-to-target task as a Gymnasium vector environment over the batched world (issue 23).

``gymnasium.make_vec("KheperaGoToTarget-v0", num_envs=N)`` (``vectorization_mode="vector_entry_point"``,
the default for these ids) gives a :class:`GoToTargetVectorEnv`: N sub-environments stepped together
in one :class:`~khepera_lab.sim.batch.BatchedWorld`, with the single env's settings, episodes, actions,
observations and rewards:

* each sub-environment draws its episodes as ``GoToTargetEnv`` does (the same
  :class:`~khepera_lab.rl.episodes.EpisodeSampler`, its own generator; ``reset(seed=s)`` seeds
  sub-environment k with s + k, as Gymnasium's ``SyncVectorEnv`` does);
* the observation is read by the same feature table, the reward is the same function
  (``progress_reward`` or ``shaped_reward`` on arrays), the avoidance layer is the batched one;
* it resets a finished sub-environment on its next step (Gymnasium's ``AutoresetMode.NEXT_STEP``: that
  step returns the new episode's first observation with reward 0 and neither flag set).

Until a robot touches something, a sub-environment's transitions are the single env's with the same
seed (a test holds them within 1e-6 in float32 observations); after a contact they part, because the
batched world resolves contacts by projection, not with pymunk's solver (see ``sim/batch.py``).
"""

from __future__ import annotations

import math
import numbers
from typing import Any

import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from khepera_lab.controllers.braitenberg import apply_batch
from khepera_lab.controllers.ddpg import unicycle_wheels
from khepera_lab.controllers.features import Extent, feature_columns, observation_bounds, uses_ir
from khepera_lab.model.scenario import BraitenbergConfig, RobotConfig
from khepera_lab.rl.config import GoToTargetConfig, TaskConfig
from khepera_lab.rl.episodes import EpisodeSampler, episode_scenario
from khepera_lab.rl.go_to_target import progress_reward
from khepera_lab.sim.batch import BatchedWorld, BatchLayouts
from khepera_lab.sim.cooperation import BatchedWaitGuard
from khepera_lab.sim.faults import BatchedRobotFaults
from khepera_lab.sim.formation import ARRAYS, formation_errors_batch, position_errors
from khepera_lab.sim.rewards import follower_reward, shaped_reward, step_rewards_batch

MAX_ENVS = 1_000_000


class GoToTargetVectorEnv(VectorEnv):
    """N go-to-target sub-environments in one batched world (see the module docstring).

    ``GoToTargetVectorEnv(num_envs, config=None, **settings)`` takes what ``GoToTargetEnv`` takes, plus
    ``max_cylinders`` (the most cylinders an episode may have, for the batch's arrays: the settings'
    ``max_obstacles`` by default)."""

    metadata: dict[str, Any] = {"render_modes": [], "autoreset_mode": AutoresetMode.NEXT_STEP}  # noqa: RUF012

    def __init__(
        self,
        num_envs: int = 1,
        config: GoToTargetConfig | TaskConfig | None = None,
        max_cylinders: int | None = None,
        **settings: Any,
    ) -> None:
        if isinstance(num_envs, bool) or not isinstance(num_envs, int) or not 1 <= num_envs <= MAX_ENVS:
            raise ValueError(f"num_envs must be an integer from 1 to {MAX_ENVS}, got {num_envs!r}")
        self.config = GoToTargetConfig.of(config, **settings)
        config = self.config
        self.num_envs = num_envs
        self.sampler = EpisodeSampler(config)
        self.observation_names = config.observation_names
        self.wheel_limit = config.robot.max_wheel_speed
        self._unicycle = config.action == "unicycle"
        bound = 1.0 if self._unicycle else self.wheel_limit
        self.single_action_space = spaces.Box(-bound, bound, shape=(2,), dtype=np.float32)
        self.action_space = batch_space(self.single_action_space, num_envs)
        extent = Extent(math.hypot(config.arena.width, config.arena.height), config.robot.ir_range)
        low, high = observation_bounds(self.observation_names, extent)
        self.single_observation_space = spaces.Box(low, high, dtype=np.float32)
        self.observation_space = batch_space(self.single_observation_space, num_envs)
        self._ir = uses_ir(self.observation_names)
        self._avoidance = BraitenbergConfig(enabled=config.avoidance)
        self._shaping = config.shaping
        cylinders = config.max_obstacles if max_cylinders is None else max_cylinders
        self._cylinders = cylinders
        blank = np.zeros((num_envs, 1, 3))
        layouts = BatchLayouts(
            half=np.tile([config.arena.width / 2, config.arena.height / 2], (num_envs, 1)),
            cylinders=np.zeros((num_envs, cylinders, 3)),
            cylinder_valid=np.zeros((num_envs, cylinders), dtype=bool),
            boxes=np.zeros((num_envs, 0, 5)),
            box_valid=np.zeros((num_envs, 0), dtype=bool),
        )
        self.world = BatchedWorld(config.robot, layouts, blank, config.control_period)
        self._generators: list[np.random.Generator] = [np.random.default_rng() for _ in range(num_envs)]
        self._target = np.zeros((num_envs, 2))
        self._velocity = np.zeros((num_envs, 2))
        self._d = np.zeros(num_envs)
        self._e = np.zeros(num_envs)
        self._distances: np.ndarray | None = None
        self._steps = np.zeros(num_envs, dtype=np.int64)
        self._done = np.zeros(num_envs, dtype=bool)
        self._started = False

    # ------------------------------------------------------------------------------ episodes
    def _start(self, k: int) -> None:
        """Sub-environment ``k`` draws and places its next episode."""
        episode = self.sampler.sample(self._generators[k])
        x, y, theta = episode.poses[0]
        if episode.obstacles:
            robots = [RobotConfig(name="robot", role="leader", x=x, y=y, theta=theta)]
            self.world.layouts.set_world(k, episode_scenario(self.config, episode, "go-to-target", robots))
        else:
            self.world.layouts.cylinder_valid[k] = False
        self.world.set_poses(np.array([k]), np.array([[[x, y, theta]]]))
        self._target[k] = episode.target
        self._velocity[k] = episode.target_velocity
        self._steps[k] = 0

    def _observe(self, worlds: np.ndarray | None = None) -> np.ndarray:
        """The observation of every sub-environment (the errors and IR at the robots' poses now)."""
        poses = self.world.poses[:, 0]
        self._d, self._e = position_errors(
            poses[:, 0], poses[:, 1], poses[:, 2], self._target[:, 0], self._target[:, 1], ARRAYS
        )
        self._distances = self.world.ir_distances()[:, 0] if (self._ir or self._avoidance.enabled) else None
        values = feature_columns(self.observation_names, self._e, self._d, 0.0, self._distances)
        low, high = self.single_observation_space.low, self.single_observation_space.high
        return np.clip(values.astype(np.float32), low, high)

    def _info(self) -> dict[str, Any]:
        return {"d": self._d.copy(), "e": self._e.copy(), "arrived": self._d < self.config.arrival_tolerance}

    def reset(
        self, *, seed: int | list[int | None] | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Every sub-environment starts a new episode; ``seed`` s seeds sub-environment k with s + k (a
        list gives each its own, None leaves it unseeded)."""
        seeds = _seeds(seed, self.num_envs)
        super().reset(seed=int(seed) if _is_integer(seed) else None)
        for k, value in enumerate(seeds):
            if value is not None or not self._started:
                self._generators[k] = np.random.default_rng(value)
        for k in range(self.num_envs):
            self._start(k)
        self._started = True
        self._done[:] = False
        return self._observe(), self._info()

    def start_finished(self) -> np.ndarray:
        """Start the next episode of every sub-environment whose episode just ended now, rather than on
        the next step (the same draws ``AutoresetMode.NEXT_STEP`` would give), and return every
        sub-environment's observation: for learners whose vector API resets at once (SB3's ``VecEnv``,
        :mod:`khepera_lab.rl.sb3`)."""
        for k in np.flatnonzero(self._done):
            self._start(int(k))
        self._done[:] = False
        return self._observe()

    # ------------------------------------------------------------------------------ stepping
    def _wheels(self, actions: np.ndarray) -> np.ndarray:
        values = np.asarray(actions, dtype=np.float64)
        if values.shape != (self.num_envs, 2):
            raise ValueError(f"actions must have shape ({self.num_envs}, 2), got {values.shape}")
        if not np.isfinite(values).all():
            raise ValueError("actions must be finite")
        if self._unicycle:
            return self.wheel_limit * unicycle_wheels(values)
        return np.clip(values, -self.wheel_limit, self.wheel_limit)

    def _move_targets(self, moving: np.ndarray) -> None:
        """Moving targets advance one period and bounce off the arena's inner margin (as in the env)."""
        config = self.config
        half = np.array([config.arena.width / 2 - config.margin, config.arena.height / 2 - config.margin])
        target = self._target + self._velocity * config.control_period
        out = (np.abs(target) > half) & moving[:, None]
        self._velocity = np.where(out, -self._velocity, self._velocity)
        target = np.where(out, np.copysign(half, target), target)
        self._target = np.where(moving[:, None], target, self._target)

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        if not self._started:
            raise RuntimeError("call reset() before step()")
        wheels = self._wheels(actions)
        restarting = self._done.copy()
        running = ~restarting
        moving = running & ((self._velocity[:, 0] != 0.0) | (self._velocity[:, 1] != 0.0))
        if moving.any():
            self._move_targets(moving)
        applied = wheels
        if self._avoidance.enabled:
            assert self._distances is not None  # the IR at the poses this step starts from
            left, right = apply_batch(self._avoidance, wheels[:, 0], wheels[:, 1], self._distances)
            applied = np.clip(np.stack([left, right], axis=-1), -self.wheel_limit, self.wheel_limit)
        commands = np.where(running[:, None], applied, 0.0)[:, None, :]
        previous = self._d
        self.world.step(commands)
        conflict = np.abs(applied - wheels).sum(axis=1)
        self._steps += running
        for k in np.flatnonzero(restarting):
            self._start(int(k))
        observation = self._observe()
        d, e = self._d, self._e
        config = self.config
        limit = self.wheel_limit
        if config.reward == "progress":
            effort = 0.5 * ((wheels[:, 0] / limit) ** 2 + (wheels[:, 1] / limit) ** 2)
            rewards = progress_reward(d, previous, limit * config.control_period, config, effort)
        else:
            paper = follower_reward(e, (d - previous) / config.control_period, config.rewards)
            rewards = shaped_reward(paper, e, d, conflict, self._shaping, config.rewards.follower_e)
        arrived = d < config.arrival_tolerance
        terminated = running & config.terminate_on_arrival & arrived
        truncated = running & (config.max_episode_steps is not None) & (self._steps >= (config.max_episode_steps or 0))
        rewards = np.where(running, rewards, 0.0)
        self._done = terminated | truncated
        info = self._info()
        info["conflict"] = np.where(running, conflict, 0.0)
        info["touching"] = self.world.touching[:, 0].any(axis=1)
        return observation, rewards.astype(np.float64), terminated, truncated, info


def _is_integer(value: object) -> bool:
    """A seed: an int or a numpy integer, not a bool."""
    return isinstance(value, numbers.Integral) and not isinstance(value, bool | np.bool_)


def _seeds(seed: Any, count: int) -> list[int | None]:
    """Each sub-environment's seed: s + k for an integer s, a list as given, None for none; anything
    else is a one-line error."""
    if seed is None:
        return [None] * count
    if _is_integer(seed):
        return [int(seed) + k for k in range(count)]
    seeds = list(seed) if isinstance(seed, list | tuple | np.ndarray) else None
    if seeds is None or len(seeds) != count or any(v is not None and not _is_integer(v) for v in seeds):
        raise ValueError(f"reset(seed=...) needs an integer or {count} integer seeds (or None), got {seed!r}")
    return [None if v is None else int(v) for v in seeds]


class FormationVectorEnv:
    """N formations in one batched world, for multi-agent trainers: one array per role.

    The episodes, observations and rewards of :class:`~khepera_lab.rl.formation_env.FormationEnv` (the
    same sampler, feature table and reward functions; ``reset(seed=s)`` seeds formation k with s + k, as
    ``FormationEnv.reset(seed=s + k)`` would), with the leader shown the d_s of the wait guard
    (:class:`~khepera_lab.sim.cooperation.BatchedWaitGuard`) and the episodes' follower faults
    (``follower_fault_probability``: a follower's motors stop, a wheel wears or it is kidnapped) applied
    by :class:`~khepera_lab.sim.faults.BatchedRobotFaults`, both at the steps the Simulation applies
    them.

    * ``reset(seed=None)`` -> (observations, info), observations ``{"leader": (N, D_l), "followers":
      (N, F, D_f)}`` (float32, in :attr:`leader_space` / :attr:`follower_space`);
    * ``step({"leader": (N, 2), "followers": (N, F, 2)})`` (wheel speeds in m/s, clipped to the limit)
      -> (observations, rewards ``{"leader": (N,), "followers": (N, F)}``, terminated (N,), truncated
      (N,), info). A formation whose episode ended starts its next one on the following step (that step
      gives its first observations, rewards 0, neither flag), as Gymnasium's ``AutoresetMode.NEXT_STEP``.
    """

    def __init__(self, num_envs: int = 1, config: Any = None, **settings: Any) -> None:
        from khepera_lab.rl.config import FormationEnvConfig

        if isinstance(num_envs, bool) or not isinstance(num_envs, int) or not 1 <= num_envs <= MAX_ENVS:
            raise ValueError(f"num_envs must be an integer from 1 to {MAX_ENVS}, got {num_envs!r}")
        self.config = FormationEnvConfig.of(config, **settings)
        config = self.config
        self.num_envs = num_envs
        self.followers = config.followers
        self.sampler = EpisodeSampler(config)
        self.cooperative = config.cooperative
        self.wheel_limit = config.robot.max_wheel_speed
        self.leader_names, self.follower_names = config.leader_names, config.observation_names
        extent = Extent(math.hypot(config.arena.width, config.arena.height), config.robot.ir_range)
        self.leader_space = spaces.Box(*observation_bounds(self.leader_names, extent), dtype=np.float32)
        self.follower_space = spaces.Box(*observation_bounds(self.follower_names, extent), dtype=np.float32)
        self.action_space = spaces.Box(-self.wheel_limit, self.wheel_limit, shape=(2,), dtype=np.float32)
        self._ir = uses_ir(self.leader_names)
        self._avoidance = BraitenbergConfig(enabled=config.avoidance)
        self._shaping = config.shaping
        weights = config.rewards
        self._heading_weights = np.array([weights.leader_e] + [weights.follower_e] * self.followers)
        robots = self.followers + 1
        layouts = BatchLayouts(
            half=np.tile([config.arena.width / 2, config.arena.height / 2], (num_envs, 1)),
            cylinders=np.zeros((num_envs, config.max_obstacles, 3)),
            cylinder_valid=np.zeros((num_envs, config.max_obstacles), dtype=bool),
            boxes=np.zeros((num_envs, config.max_obstacles, 5)),
            box_valid=np.zeros((num_envs, config.max_obstacles), dtype=bool),
        )
        self.world = BatchedWorld(config.robot, layouts, np.zeros((num_envs, robots, 3)), config.control_period)
        slots = self.sampler.slots
        from khepera_lab.sim.formation import BatchSlots

        self.slots = BatchSlots.of(slots)
        self.tolerance = config.formation.slot_tolerance
        self.guard = BatchedWaitGuard(config.formation, num_envs, self.followers, config.robot.axle_length / 2)
        self.names = ("leader", *(f"follower_{i}" for i in range(1, self.followers + 1)))
        self.faults = BatchedRobotFaults(num_envs, self.names)
        self._commanded = np.zeros((num_envs, robots, 2))
        """Each robot's wheel command of the last step (what the guard judges motion against)."""
        self.goal = np.zeros((num_envs, 2))
        self._generators = [np.random.default_rng() for _ in range(num_envs)]
        self._d = np.zeros((num_envs, robots))
        self._distances: np.ndarray | None = None
        self._steps = np.zeros(num_envs, dtype=np.int64)
        self._done = np.zeros(num_envs, dtype=bool)
        self._started = False
        self.d_s = np.zeros(num_envs)
        self.d_s_seen = np.zeros(num_envs)

    def _start(self, k: int) -> None:
        episode = self.sampler.sample(self._generators[k])
        roles = ["leader"] + ["follower"] * self.followers
        if episode.obstacles:
            robots = [RobotConfig(name=n, role=r, x=x, y=y, theta=t)
                      for n, r, (x, y, t) in zip(self.names, roles, episode.poses, strict=True)]
            self.world.layouts.set_world(k, episode_scenario(self.config, episode, "formation-training", robots))
        else:
            self.world.layouts.cylinder_valid[k] = False
            self.world.layouts.box_valid[k] = False
        self.world.set_poses(np.array([k]), np.array([episode.poses], dtype=float))
        self.goal[k] = episode.target
        self._steps[k] = 0
        self.faults.set(k, episode.faults)
        self.guard.reset(np.array([k]))
        self._commanded[k] = 0.0

    def _sense(self) -> None:
        """The errors and IR at the robots' poses now."""
        _, d, e, d_s = formation_errors_batch(self.world.poses, self.goal, self.slots)
        self._d, self._e, self.d_s = d, e, d_s
        self._distances = self.world.ir_distances() if (self._ir or self._avoidance.enabled) else None

    def _observe(self) -> dict[str, np.ndarray]:
        self._sense()
        d, e = self._d, self._e
        self.d_s_seen = self.guard.d_s_seen(d[:, 1:])  # a non-cooperative leader is shown nothing of it
        ir = self._distances
        leader = feature_columns(self.leader_names, e[:, 0], d[:, 0], self.d_s_seen, None if ir is None else ir[:, 0])
        followers = feature_columns(
            self.follower_names, e[:, 1:], d[:, 1:], self.d_s_seen[:, None], None if ir is None else ir[:, 1:]
        )
        return {
            "leader": np.clip(leader.astype(np.float32), self.leader_space.low, self.leader_space.high),
            "followers": np.clip(followers.astype(np.float32), self.follower_space.low, self.follower_space.high),
        }

    def _info(self) -> dict[str, Any]:
        return {"d": self._d.copy(), "e": self._e.copy(), "d_s": self.d_s.copy(), "d_s_seen": self.d_s_seen.copy()}

    def reset(self, *, seed: int | list[int | None] | None = None) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        """Every formation starts a new episode (formation k seeded with s + k)."""
        for k, value in enumerate(_seeds(seed, self.num_envs)):
            if value is not None or not self._started:
                self._generators[k] = np.random.default_rng(value)
            self._start(k)
        self._started = True
        self._done[:] = False
        return self._observe(), self._info()

    def start_finished(self) -> dict[str, np.ndarray]:
        """:meth:`GoToTargetVectorEnv.start_finished` for the formations: each that just ended starts its
        next episode now; returns every role's observations."""
        for k in np.flatnonzero(self._done):
            self._start(int(k))
        self._done[:] = False
        return self._observe()

    def _wheels(self, actions: dict[str, np.ndarray]) -> np.ndarray:
        if not isinstance(actions, dict) or set(actions) != {"leader", "followers"}:
            raise ValueError("actions must be {'leader': (N, 2), 'followers': (N, F, 2)}")
        leader = np.asarray(actions["leader"], dtype=np.float64)
        followers = np.asarray(actions["followers"], dtype=np.float64)
        if leader.shape != (self.num_envs, 2) or followers.shape != (self.num_envs, self.followers, 2):
            raise ValueError(
                f"actions must be leader ({self.num_envs}, 2) and followers ({self.num_envs}, {self.followers}, 2), "
                f"got {leader.shape} and {followers.shape}"
            )
        wheels = np.concatenate([leader[:, None, :], followers], axis=1)
        if not np.isfinite(wheels).all():
            raise ValueError("actions must be finite")
        return np.clip(wheels, -self.wheel_limit, self.wheel_limit)

    def step(self, actions: dict[str, np.ndarray]) -> tuple[Any, ...]:
        if not self._started:
            raise RuntimeError("call reset() before step()")
        wheels = self._wheels(actions)
        restarting = self._done.copy()
        running = ~restarting
        time = self._steps * self.config.control_period  # each formation's clock, as its Simulation's
        previous = self._d  # the errors of the last observation (a kidnap's jump counts as progress, as in the env)
        kidnapped = False
        for world, index, fault in self.faults.due(time, running):
            if fault.kind == "kidnap":
                self.world.set_robot_pose(world, index, fault.x, fault.y, fault.theta)
                kidnapped = True
        if kidnapped:  # the errors and IR this step works from are those after the kidnap
            self._sense()
        poses = self.world.poses
        self.guard.update(time, self._d[:, 1:], poses[:, 1:], self._commanded[:, 1:], poses[:, 0], running)
        applied = wheels
        if self._avoidance.enabled:
            assert self._distances is not None
            left, right = apply_batch(self._avoidance, wheels[..., 0], wheels[..., 1], self._distances)
            applied = np.clip(np.stack([left, right], axis=-1), -self.wheel_limit, self.wheel_limit)
        self._commanded = applied
        delivered = self.faults.wheels(applied)
        self.world.step(np.where(running[:, None, None], delivered, 0.0))
        conflict = np.abs(delivered - wheels).sum(axis=-1)
        self._steps += running
        for k in np.flatnonzero(restarting):
            self._start(int(k))
        observations = self._observe()
        config = self.config
        paper = np.empty_like(self._d)
        paper[:] = step_rewards_batch(self._e, self._d, previous, self.d_s_seen, self.cooperative, config.rewards,
                                      config.control_period)
        shown = np.zeros_like(self._d)
        if self.cooperative:
            shown[:, 0] = self.d_s_seen
        speed = wheels.mean(axis=-1) / self.wheel_limit
        reward = shaped_reward(paper, self._e, self._d, conflict, self._shaping, self._heading_weights, shown, speed)
        reward = np.where(running[:, None], reward, 0.0)
        limit = config.max_episode_steps
        truncated = running & (limit is not None) & (self._steps >= (limit or 0))
        terminated = np.zeros(self.num_envs, dtype=bool)
        self._done = truncated.copy()
        info = self._info()
        info["conflict"] = np.where(running[:, None], conflict, 0.0)
        info["touching"] = self.world.touching.any(axis=(1, 2))
        rewards = {"leader": reward[:, 0].astype(np.float64), "followers": reward[:, 1:].astype(np.float64)}
        return observations, rewards, terminated, truncated, info


class CooperativeLeaderVectorEnv(VectorEnv):
    """``gymnasium.make_vec("KheperaCooperativeLeader-v0", num_envs=N)``: the cooperative leader's task
    (:class:`~khepera_lab.rl.formation_env.CooperativeLeaderEnv`) for N formations in one batched world,
    the followers driven by the follower policy (one batched numpy call for all of them). Sub-environment
    k seeded with s + k draws its episodes as ``CooperativeLeaderEnv`` seeded with s + k does."""

    metadata: dict[str, Any] = {"render_modes": [], "autoreset_mode": AutoresetMode.NEXT_STEP}  # noqa: RUF012

    def __init__(self, num_envs: int = 1, config: Any = None, follower_policy: str | None = None,
                 **settings: Any) -> None:
        from khepera_lab.controllers.ddpg import check_role, load_policy

        name = follower_policy or (config.follower_policy if isinstance(config, TaskConfig) else "follower")
        self._follower = check_role(load_policy(name), cooperative=False)
        settings["features"] = tuple(self._follower.observation_names)
        self.formation = FormationVectorEnv(num_envs, config, **{**settings, "cooperative": True})
        self.num_envs = num_envs
        self.single_observation_space = self.formation.leader_space
        self.observation_space = batch_space(self.single_observation_space, num_envs)
        self.single_action_space = self.formation.action_space
        self.action_space = batch_space(self.single_action_space, num_envs)
        self.arrival_tolerance = self.formation.config.arrival_tolerance
        self._outer = [np.random.default_rng() for _ in range(num_envs)]
        self._observations: dict[str, np.ndarray] = {}
        self._started = False
        self._done = np.zeros(num_envs, dtype=bool)

    def _reseed(self, k: int) -> None:
        """Formation k's next episode generator, drawn from its sub-environment's (as the env does)."""
        self.formation._generators[k] = np.random.default_rng(int(self._outer[k].integers(2**31)))

    def _info(self, info: dict[str, Any]) -> dict[str, Any]:
        d = info["d"][:, 0]
        return {"d": d, "e": info["e"][:, 0], "d_s": info["d_s"], "arrived": d < self.arrival_tolerance}

    def reset(
        self, *, seed: int | list[int | None] | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        seeds = _seeds(seed, self.num_envs)
        super().reset(seed=int(seed) if _is_integer(seed) else None)
        for k, value in enumerate(seeds):
            if value is not None or not self._started:
                self._outer[k] = np.random.default_rng(value)
            self._reseed(k)
        self.formation._started = True  # its generators are set: draw from them
        self._observations, info = self.formation.reset(seed=None)
        self._started = True
        self._done[:] = False
        return self._observations["leader"], self._info(info)

    def start_finished(self) -> np.ndarray:
        """:meth:`GoToTargetVectorEnv.start_finished` for the leader's formations."""
        for k in np.flatnonzero(self._done):
            self._reseed(int(k))
        self._done[:] = False
        self._observations = self.formation.start_finished()
        return self._observations["leader"]

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        if not self._started:
            raise RuntimeError("call reset() before step()")
        leader = np.asarray(actions, dtype=np.float64)
        if leader.shape != (self.num_envs, 2):
            raise ValueError(f"actions must have shape ({self.num_envs}, 2), got {leader.shape}")
        followers = self._observations["followers"]
        wheels = self._follower(followers.reshape(-1, followers.shape[-1])).astype(np.float32)
        for k in np.flatnonzero(self._done):
            self._reseed(int(k))
        observations, rewards, terminated, truncated, info = self.formation.step(
            {"leader": leader, "followers": wheels.reshape(self.num_envs, -1, 2)}
        )
        self._observations = observations
        self._done = terminated | truncated
        leader_info = self._info(info)
        leader_info["touching"] = info["touching"]
        return observations["leader"], rewards["leader"], terminated, truncated, leader_info
