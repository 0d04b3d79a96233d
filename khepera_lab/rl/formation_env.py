"""The formation as a PettingZoo ``ParallelEnv``, and the cooperative leader's view of it as a Gymnasium env.

Like :mod:`khepera_lab.rl.go_to_target`, a thin adapter over a real Simulation: every agent's action
drives its robot through :meth:`Simulation.install_controller`, and observations and rewards come from
:meth:`Simulation.observe` and :func:`khepera_lab.sim.rewards.step_rewards`, the code path of the Frames.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from khepera_lab.controllers.features import Extent, Reading, feature_values, observation_bounds, uses_ir
from khepera_lab.model.scenario import RobotConfig
from khepera_lab.rl.common import ActionController, wheel_action
from khepera_lab.rl.config import FormationEnvConfig, TaskConfig
from khepera_lab.rl.episodes import EpisodeSampler, episode_scenario
from khepera_lab.sim.rewards import shaped_reward, step_rewards
from khepera_lab.sim.simulation import Simulation


class FormationEnv(ParallelEnv):
    """The leader-follower formation of paper §2.4 and §3 as a PettingZoo ``ParallelEnv``.

    ## Description
    A leader drives to a target point while ``followers`` robots keep their slots of a formation shape
    (default: the paper's wedge, 0.5 m) relative to the leader's pose. Agents: ``leader``,
    ``follower_1`` .. ``follower_N``; all act at once every control period Ts. With ``cooperative=True``
    the leader also observes the d_s it is told (paper eq. 7, with the guards of
    :mod:`khepera_lab.sim.cooperation`) and its reward penalises the formation error. Up to
    ``max_obstacles`` obstacles stand across the followers' lanes in a share ``obstacle_probability``
    of the episodes; ``avoidance=True`` runs the Braitenberg layer after every agent, as in the lab.

    ## Action Spaces
    Each agent: ``Box(-limit, limit, (2,), float32)`` = (v_L, v_R) in m/s, ``limit = robot.max_wheel_speed``.
    Actions outside the box are clipped; a non-finite action raises ``ValueError``.

    ## Observation Spaces
    Named entries (the features of :mod:`khepera_lab.controllers.features`): the followers'
    ``features`` (default ``("e", "d")``, each to its slot), the leader's the same plus ``d_s`` when
    cooperative; ``extras=("ir",)`` adds the eight IR distances to everyone's. Angles in rad, distances
    in m, ``float32``.

    ## Rewards (SPEC §5, computed after the actions are applied)
    * leader: ``R_l = -w_e·e_l² - w_vd·v_dl - w_ds·d_s²`` (the last term only when cooperative), minus
      ``d_s_weight·d_s`` and ``wait_weight·d_s·max(0, v/v_max)`` (v its commanded forward speed) when
      cooperative; d_s here is what the leader is shown (``d_s_seen``: a follower that cannot move
      drops out, see :mod:`khepera_lab.sim.cooperation`), so a stuck follower does not teach the
      leader to wait forever; ``infos`` report both;
    * follower_i: ``R_f = -w_e·e_fi² - w_vd·v_dfi``; paper weights 10, 12, 10 and 10, 36;
    * each minus ``distance_weight·d`` of its own distance and ``conflict_weight`` times the wheel-speed
      change its avoidance layer made, plus ``arrival_bonus`` within ``arrival_radius`` of its target;
      with ``heading_fade`` > 0 the heading term fades within that distance of the target. All added
      terms are 0 by default: the paper's rewards. The shaped reward is
      :func:`khepera_lab.sim.rewards.shaped_reward`, the go-to-target env's.

    ## Starting State
    Leader uniform in the arena shrunk by ``margin``, heading uniform; target at a distance uniform in
    ``target_distance`` inside the margin; each follower at its slot plus a random offset of length up
    to ``follower_offset`` and a uniform heading, resampled until no two robots are closer than
    ``min_separation`` and everyone is inside the margin; obstacles by
    :func:`khepera_lab.experiments.layouts.place_obstacles`, clear of every start, the target and the
    final slots (:class:`khepera_lab.rl.episodes.EpisodeSampler`).

    ## Episode End
    No termination; every agent is truncated after ``max_episode_steps`` (default 600, 30 s; None:
    never).

    ## Arguments
    ``FormationEnv(config=None, **settings)``: ``config`` is a
    :class:`~khepera_lab.rl.config.FormationEnvConfig` or None (the defaults below); each keyword changes
    one setting:

    | Argument               | Default              | Meaning                                              |
    |------------------------|----------------------|------------------------------------------------------|
    | ``followers``          | 2                    | followers (agents ``follower_1`` ..)                 |
    | ``cooperative``        | True                 | the leader observes d_s, its reward has the d_s term |
    | ``formation``          | wedge, 0.5 m         | ``FormationConfig``: shape and spacing, or slots     |
    | ``robot``              | ``KheperaIV()``      | the robot model; ``max_wheel_speed`` bounds actions  |
    | ``arena``              | 5 × 4 m              | ``Arena``                                            |
    | ``rewards``            | paper weights        | ``RewardWeights``                                    |
    | ``control_period``     | 0.05                 | Ts (s)                                               |
    | ``substeps``           | 5                    | physics substeps per step                            |
    | ``max_episode_steps``  | 600                  | truncation; None: never                              |
    | ``target_distance``    | (0.3, 2.5)           | start-to-target distance range (m)                   |
    | ``follower_offset``    | 0.6                  | followers start up to this far from their slots (m)  |
    | ``min_separation``     | 0.2                  | closest two robots start (m)                         |
    | ``margin``             | 0.3                  | starts and target this far from the walls (m)        |
    | ``features``           | ("e", "d")           | the followers' feature names                         |
    | ``extras``             | ()                   | ``("ir",)`` adds the IR features                     |
    | ``avoidance``          | False                | the Braitenberg layer acts after every agent         |
    | ``obstacle_probability`` | 0.0                | share of episodes with obstacles                     |
    | ``max_obstacles``      | 2                    | the most obstacles in an episode                     |
    | ``distance_weight``    | 0.0                  | added term -distance_weight·d                        |
    | ``heading_fade``       | 0.0                  | the heading term fades within this distance (m)      |
    | ``arrival_bonus``      | 0.0                  | added per step within ``arrival_radius``             |
    | ``arrival_radius``     | 0.02                 | (m)                                                  |
    | ``conflict_weight``    | 0.0                  | added term -conflict_weight·(avoidance correction)   |
    | ``d_s_weight``         | 0.0                  | the cooperative leader's added term -d_s_weight·d_s  |
    | ``wait_weight``        | 0.0                  | its -wait_weight·d_s·max(0, v/v_max), v its command  |

    ## Version History
    * v0: the paper's rewards by default, the added terms opt-in.
    """

    metadata: dict[str, Any] = {"render_modes": [], "name": "khepera_formation_v0"}  # noqa: RUF012

    def __init__(self, config: FormationEnvConfig | TaskConfig | None = None, **settings: Any) -> None:
        self.config = FormationEnvConfig.of(config, **settings)
        self.sampler = EpisodeSampler(self.config)
        self.features = self.config.observation_names
        self.leader_features = self.config.leader_names
        self.followers = self.config.followers
        self.cooperative = self.config.cooperative
        self.wheel_limit = self.config.robot.max_wheel_speed
        self.possible_agents = ["leader"] + [f"follower_{i}" for i in range(1, self.followers + 1)]
        self.agents: list[str] = []
        self.simulation: Simulation | None = None
        self._controllers = [ActionController() for _ in self.possible_agents]
        self._d = np.zeros(len(self.possible_agents))
        self._steps = 0
        self._rng = np.random.default_rng()
        self._ir = uses_ir(self.leader_features)
        self._shaping = self.config.shaping
        weights = self.config.rewards
        self._heading_weights = np.array([weights.leader_e] + [weights.follower_e] * self.followers)

    @property
    def control_period(self) -> float:
        """Ts (s): the simulated time of one step."""
        return self.config.control_period

    @property
    def max_episode_steps(self) -> int | None:
        """The env's own truncation (None: none)."""
        return self.config.max_episode_steps

    def features_of(self, agent: str) -> tuple[str, ...]:
        """The named entries of ``agent``'s observation."""
        return self.leader_features if agent == "leader" else self.features

    @functools.cache  # noqa: B019  (PettingZoo's idiom: one space object per agent)
    def observation_space(self, agent: str) -> spaces.Box:
        arena = self.config.arena
        extent = Extent(math.hypot(arena.width, arena.height), self.config.robot.ir_range)
        low, high = observation_bounds(self.features_of(agent), extent)
        return spaces.Box(low, high, dtype=np.float32)

    @functools.cache  # noqa: B019
    def action_space(self, agent: str) -> spaces.Box:
        return spaces.Box(-self.wheel_limit, self.wheel_limit, shape=(2,), dtype=np.float32)

    def _errors(self) -> tuple[np.ndarray | None, np.ndarray, np.ndarray, float, float]:
        """(IR distances or None, d, e, d_s, d_s seen by the leader) after the last step."""
        assert self.simulation is not None
        view = self.simulation.observe(ir=self._ir)
        errors = view.errors
        return view.ir_distance, np.array(errors.d), np.array(errors.e), errors.d_s, view.d_s_seen

    def _observations(
        self, ir_distance: np.ndarray | None, d: np.ndarray, e: np.ndarray, d_s_seen: float
    ) -> dict[str, np.ndarray]:
        observations = {}
        for i, agent in enumerate(self.possible_agents):
            ir = ir_distance[i] if ir_distance is not None else ()
            values = feature_values(self.features_of(agent), Reading(float(e[i]), float(d[i]), d_s_seen, ir))
            space = self.observation_space(agent)
            observations[agent] = np.clip(np.asarray(values, dtype=np.float32), space.low, space.high)
        return observations

    def _infos(
        self, d: np.ndarray, e: np.ndarray, d_s: float, conflict: np.ndarray
    ) -> dict[str, dict[str, Any]]:
        return {
            agent: {"d": float(d[i]), "e": float(e[i]), "d_s": d_s, "conflict": float(conflict[i])}
            for i, agent in enumerate(self.agents)
        }

    def reset(
        self, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, dict[str, Any]]]:
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        episode = self.sampler.sample(self._rng)
        roles = ["leader"] + ["follower"] * self.followers
        robots = [
            RobotConfig(name=name, role=role, x=x, y=y, theta=theta)
            for name, role, (x, y, theta) in zip(self.possible_agents, roles, episode.poses, strict=True)
        ]
        formation = self.config.formation.model_copy(update={"cooperative": self.cooperative})
        self.simulation = Simulation(episode_scenario(self.config, episode, "formation-training", robots, formation))
        for index, controller in enumerate(self._controllers):
            controller.reset()
            self.simulation.install_controller(index, controller)
        self.agents = list(self.possible_agents)
        self._steps = 0
        ir_distance, self._d, e, d_s, d_s_seen = self._errors()
        zero = np.zeros(len(self.possible_agents))
        return self._observations(ir_distance, self._d, e, d_s_seen), self._infos(self._d, e, d_s, zero)

    def step(
        self, actions: dict[str, np.ndarray]
    ) -> tuple[
        dict[str, np.ndarray], dict[str, float], dict[str, bool], dict[str, bool], dict[str, dict[str, Any]]
    ]:
        if self.simulation is None or not self.agents:
            raise RuntimeError("call reset() before step() (and again after the episode ends)")
        missing = [a for a in self.agents if a not in actions]
        if missing:
            raise ValueError(f"no action for agents {missing}")
        wheels = np.array([wheel_action(actions[agent], self.wheel_limit) for agent in self.possible_agents])
        for index, controller in enumerate(self._controllers):
            controller.action = (float(wheels[index, 0]), float(wheels[index, 1]))
        frame = self.simulation.step()
        conflict = np.abs(frame.wheel_speeds - wheels).sum(axis=1)
        self._steps += 1
        previous = self._d
        ir_distance, self._d, e, d_s, d_s_seen = self._errors()
        # The leader is rewarded on the d_s it is shown (followers that make no progress drop out of it,
        # see cooperation.WaitGuard): a stuck follower's error is nothing the leader can wait away.
        weights, period = self.config.rewards, self.config.control_period
        paper = np.array(step_rewards(e, self._d, previous, d_s_seen, self.cooperative, weights, period))
        shown_d_s = np.zeros(len(self.possible_agents))
        if self.cooperative:
            shown_d_s[0] = d_s_seen
        speed = wheels.mean(axis=1) / self.wheel_limit
        reward = shaped_reward(paper, e, self._d, conflict, self._shaping, self._heading_weights, shown_d_s, speed)
        rewards = {agent: float(reward[i]) for i, agent in enumerate(self.possible_agents)}
        observations = self._observations(ir_distance, self._d, e, d_s_seen)
        limit = self.config.max_episode_steps
        truncated = limit is not None and self._steps >= limit
        terminations = {agent: False for agent in self.agents}
        truncations = {agent: truncated for agent in self.agents}
        infos = self._infos(self._d, e, d_s, conflict)
        if truncated:
            self.agents = []
        return observations, rewards, terminations, truncations, infos


Policy = Callable[[np.ndarray], np.ndarray]
"""A function from one agent's observation to its action (v_L, v_R)."""


def load_follower_policy(name_or_path: str = "follower") -> tuple[Policy, tuple[str, ...]]:
    """A trained follower policy (a shipped name or a checkpoint path), evaluated in numpy, and the
    inputs it takes (the followers' features)."""
    from khepera_lab.controllers.ddpg import check_role, load_policy

    actor = check_role(load_policy(name_or_path), cooperative=False)
    return (lambda observation: actor(observation).astype(np.float32)), actor.observation_names


class CooperativeLeaderEnv(gym.Env):
    """The cooperative leader's task: :class:`FormationEnv` seen by the leader alone.

    ## Description
    The followers act with a fixed ``follower_policy`` (by default the shipped follower, evaluated in
    numpy, observing what it was trained on), so the leader learns to go to its target while keeping
    d_s small (paper §3.2).

    ## Action Space
    ``Box(-limit, limit, (2,), float32)``: the leader's (v_L, v_R) in m/s.

    ## Observation Space
    ``Box(float32)``: the leader's entries of :class:`FormationEnv` (e_l [rad], d_l [m], d_s [m], and
    whatever else the followers' features name).

    ## Rewards
    ``R_l = -w_e·e_l² - w_vd·v_dl - w_ds·d_s²`` (SPEC §5; paper weights 10, 12, 10) and the added terms
    of :class:`FormationEnv`.

    ## Starting State
    That of :class:`FormationEnv` (cooperative).

    ## Episode End
    No termination; truncation after ``max_episode_steps`` (default 600). ``gymnasium.make(
    "KheperaCooperativeLeader-v0")`` leaves it to Gymnasium's ``TimeLimit`` wrapper (600 steps, or
    ``max_episode_steps=N``): the env itself is made with ``max_episode_steps=None``.
    ``info`` holds the leader's ``d``, ``e``, ``d_s`` and ``arrived`` (d_l < ``arrival_tolerance``).

    ## Arguments
    ``CooperativeLeaderEnv(follower_policy=None, *, config=None, follower_features=None, **settings)``:

    | Argument              | Default              | Meaning                                                |
    |-----------------------|----------------------|--------------------------------------------------------|
    | ``follower_policy``   | the shipped follower | observation -> action of every follower                |
    | ``follower_features`` | the policy's inputs  | the followers' features (what the policy takes)        |
    | ``config``            | None                 | a ``FormationEnvConfig``, or a leader's ``TaskConfig`` |
    |                       |                      | (the env it trains on, its follower policy included)   |
    | ``arrival_tolerance`` | 0.05                 | d_l below this is ``arrived`` (m)                      |
    | ``**settings``        |                      | :class:`FormationEnv`'s (``cooperative`` is True)      |

    ## Version History
    * v0: the leader's view of the cooperative formation; truncation by ``TimeLimit`` (600 steps) when
      made through ``gymnasium.make``.
    """

    metadata: dict[str, Any] = {"render_modes": []}  # noqa: RUF012

    def __init__(
        self,
        follower_policy: Policy | None = None,
        *,
        config: FormationEnvConfig | TaskConfig | None = None,
        follower_features: Sequence[str] | None = None,
        **settings: Any,
    ) -> None:
        if follower_policy is None:
            name = config.follower_policy if isinstance(config, TaskConfig) else "follower"
            follower_policy, follower_features = load_follower_policy(name)
        if follower_features is not None:
            settings["features"] = tuple(follower_features)
        self.formation = FormationEnv(config, **{**settings, "cooperative": True})
        self.follower_policy = follower_policy
        self.arrival_tolerance = self.formation.config.arrival_tolerance
        self.observation_space = self.formation.observation_space("leader")
        self.action_space = self.formation.action_space("leader")
        self.observation_names = self.formation.leader_features
        self.wheel_limit = self.formation.wheel_limit
        self.control_period = self.formation.control_period
        self.max_episode_steps = self.formation.max_episode_steps
        self._observations: dict[str, np.ndarray] = {}

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        self._observations, infos = self.formation.reset(seed=int(self.np_random.integers(2**31)))
        return self._observations["leader"], self._leader_info(infos)

    def _leader_info(self, infos: dict[str, dict[str, Any]]) -> dict[str, Any]:
        info = dict(infos.get("leader", {}))
        info["arrived"] = info.get("d", math.inf) < self.arrival_tolerance
        return info

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        actions = {"leader": action}
        for agent in self.formation.possible_agents[1:]:
            actions[agent] = self.follower_policy(self._observations[agent])
        self._observations, rewards, terminations, truncations, infos = self.formation.step(actions)
        return (
            self._observations["leader"],
            rewards["leader"],
            terminations["leader"],
            truncations["leader"],
            self._leader_info(infos),
        )

