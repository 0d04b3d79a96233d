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

from khepera_lab.experiments.layouts import place_obstacles
from khepera_lab.model.robot import KheperaIV
from khepera_lab.model.scenario import (
    Arena,
    BraitenbergConfig,
    FormationConfig,
    RewardWeights,
    RobotConfig,
    Scenario,
    Target,
)
from khepera_lab.rl.common import (
    ActionController,
    check_features,
    feature_bounds,
    feature_values,
    wheel_action,
)
from khepera_lab.sim.formation import shape_slots, slot_position
from khepera_lab.sim.rewards import step_rewards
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
    Named entries (see :class:`~khepera_lab.rl.go_to_target.GoToTargetEnv`): the followers'
    ``features`` (default ``("e", "d")``, each to its slot), the leader's the same plus ``d_s`` when
    cooperative; ``extras=("ir",)`` adds the eight IR distances to everyone's. Angles in rad, distances
    in m, ``float32``.

    ## Rewards (SPEC §5, computed after the actions are applied)
    * leader: ``R_l = -w_e·e_l² - w_vd·v_dl - w_ds·d_s²`` (the last term only when cooperative), minus
      ``d_s_weight·d_s`` when cooperative; d_s here is what the leader is shown (``d_s_seen``: followers
      that made no progress for ``wait_timeout`` drop out, see :mod:`khepera_lab.sim.cooperation`), so a
      stuck follower does not teach the leader to wait forever; ``infos`` report both;
    * follower_i: ``R_f = -w_e·e_fi² - w_vd·v_dfi``; paper weights 10, 12, 10 and 10, 36;
    * each minus ``distance_weight·d`` of its own distance and ``conflict_weight`` times the wheel-speed
      change its avoidance layer made, plus ``arrival_bonus`` within ``arrival_radius`` of its target;
      with ``heading_fade`` > 0 the heading term fades within that distance of the target. All added
      terms are 0 by default: the paper's rewards.

    ## Starting State
    Leader uniform in the arena shrunk by ``margin``, heading uniform; target at a distance uniform in
    ``target_distance`` inside the margin; each follower at its slot plus a random offset of length up
    to ``follower_offset`` and a uniform heading, resampled until no two robots are closer than
    ``min_separation`` and everyone is inside the margin; obstacles by
    :func:`khepera_lab.experiments.layouts.place_obstacles`, clear of every start, the target and the final slots.

    ## Episode End
    No termination; every agent is truncated after ``max_episode_steps`` (default 600, 30 s).
    """

    metadata: dict[str, Any] = {"render_modes": [], "name": "khepera_formation_v0"}  # noqa: RUF012

    def __init__(
        self,
        *,
        followers: int = 2,
        cooperative: bool = True,
        robot: KheperaIV | None = None,
        arena: Arena | None = None,
        formation: FormationConfig | None = None,
        rewards: RewardWeights | None = None,
        control_period: float = 0.05,
        substeps: int = 5,
        max_episode_steps: int = 600,
        target_distance: tuple[float, float] = (0.3, 2.5),
        follower_offset: float = 0.6,
        min_separation: float = 0.2,
        margin: float = 0.3,
        features: Sequence[str] = ("e", "d"),
        extras: Sequence[str] = (),
        avoidance: bool = False,
        distance_weight: float = 0.0,
        d_s_weight: float = 0.0,
        conflict_weight: float = 0.0,
        heading_fade: float = 0.0,
        arrival_bonus: float = 0.0,
        arrival_radius: float = 0.02,
        obstacle_probability: float = 0.0,
        max_obstacles: int = 2,
    ) -> None:
        if followers < 1:
            raise ValueError("a formation needs at least one follower")
        self.features = check_features(features, extras, cooperative=False)
        self.leader_features = self.features
        if cooperative:
            self.leader_features = (*self.features[:2], "d_s", *self.features[2:])
        self.followers = followers
        self.cooperative = cooperative
        self.robot = robot or KheperaIV()
        self.arena = arena or Arena(width=5.0, height=4.0)
        self.formation = formation or FormationConfig(shape="wedge", spacing=0.5)
        self.reward_weights = rewards or RewardWeights()
        self.control_period = control_period
        self.substeps = substeps
        self.max_episode_steps = max_episode_steps
        self.target_distance = target_distance
        self.follower_offset = follower_offset
        self.min_separation = min_separation
        self.margin = margin
        self.avoidance = avoidance
        self.distance_weight = distance_weight
        self.d_s_weight = d_s_weight
        self.conflict_weight = conflict_weight
        self.heading_fade = heading_fade
        self.arrival_bonus = arrival_bonus
        self.arrival_radius = arrival_radius
        self.obstacle_probability = obstacle_probability
        self.max_obstacles = max_obstacles
        self.wheel_limit = self.robot.max_wheel_speed
        self.possible_agents = ["leader"] + [f"follower_{i}" for i in range(1, followers + 1)]
        self.agents: list[str] = []
        self.simulation: Simulation | None = None
        self._controllers = [ActionController() for _ in self.possible_agents]
        self._d = np.zeros(len(self.possible_agents))
        self._steps = 0
        self._rng = np.random.default_rng()
        if self.formation.slots is not None:
            self._slots = list(self.formation.slots)
        else:
            assert self.formation.shape is not None
            self._slots = shape_slots(self.formation.shape, self.formation.spacing, followers)

    def features_of(self, agent: str) -> tuple[str, ...]:
        """The named entries of ``agent``'s observation."""
        return self.leader_features if agent == "leader" else self.features

    @functools.cache  # noqa: B019  (PettingZoo's idiom: one space object per agent)
    def observation_space(self, agent: str) -> spaces.Box:
        diagonal = math.hypot(self.arena.width, self.arena.height)
        low, high = feature_bounds(self.features_of(agent), diagonal, self.robot.ir_range)
        return spaces.Box(low, high, dtype=np.float32)

    @functools.cache  # noqa: B019
    def action_space(self, agent: str) -> spaces.Box:
        return spaces.Box(-self.wheel_limit, self.wheel_limit, shape=(2,), dtype=np.float32)

    def _random_start(self) -> tuple[list[tuple[float, float, float]], tuple[float, float]]:
        rng = self._rng
        half_w = self.arena.width / 2 - self.margin
        half_h = self.arena.height / 2 - self.margin
        while True:
            x, y, theta = (
                rng.uniform(-half_w, half_w),
                rng.uniform(-half_h, half_h),
                rng.uniform(-math.pi, math.pi),
            )
            distance, bearing = rng.uniform(*self.target_distance), rng.uniform(-math.pi, math.pi)
            target = (x + distance * math.cos(bearing), y + distance * math.sin(bearing))
            poses = [(x, y, theta)]
            for slot in self._slots:
                sx, sy = slot_position(x, y, theta, slot)
                radius, angle = (
                    self.follower_offset * math.sqrt(rng.uniform()),
                    rng.uniform(-math.pi, math.pi),
                )
                poses.append(
                    (
                        sx + radius * math.cos(angle),
                        sy + radius * math.sin(angle),
                        rng.uniform(-math.pi, math.pi),
                    )
                )
            inside = all(abs(px) <= half_w and abs(py) <= half_h for px, py, _ in poses)
            inside = inside and abs(target[0]) <= half_w and abs(target[1]) <= half_h
            apart = all(
                math.dist(a[:2], b[:2]) >= self.min_separation
                for k, a in enumerate(poses)
                for b in poses[k + 1 :]
            )
            if inside and apart:
                return [(float(a), float(b), float(c)) for a, b, c in poses], (
                    float(target[0]),
                    float(target[1]),
                )

    def _obstacles(self, poses: list[tuple[float, float, float]], target: tuple[float, float]) -> list[dict]:
        if self.obstacle_probability <= 0 or self._rng.uniform() >= self.obstacle_probability:
            return []
        heading = math.atan2(target[1] - poses[0][1], target[0] - poses[0][0])
        finals = [slot_position(target[0], target[1], heading, slot) for slot in self._slots]
        half_w, half_h = self.arena.width / 2, self.arena.height / 2
        for _ in range(20):
            count = int(self._rng.integers(1, self.max_obstacles + 1))
            placed = place_obstacles(self._rng, count, poses, target, finals, half_w, half_h)
            if placed is not None:
                return placed
        return []

    def _errors(self) -> tuple[np.ndarray | None, np.ndarray, np.ndarray, float, float]:
        """(IR distances or None, d, e, d_s, d_s seen by the leader) after the last step."""
        assert self.simulation is not None
        wants_ir = any(name.startswith("ir_") for name in self.leader_features)
        view = self.simulation.observe(ir=wants_ir)
        errors = view.errors
        return view.ir_distance, np.array(errors.d), np.array(errors.e), errors.d_s, view.d_s_seen

    def _observations(
        self, ir_distance: np.ndarray | None, d: np.ndarray, e: np.ndarray, d_s_seen: float
    ) -> dict[str, np.ndarray]:
        observations = {}
        for i, agent in enumerate(self.possible_agents):
            ir = ir_distance[i] if ir_distance is not None else ()
            values = feature_values(self.features_of(agent), float(e[i]), float(d[i]), d_s_seen, ir)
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
        poses, target = self._random_start()
        robots = [RobotConfig(name="leader", role="leader", x=poses[0][0], y=poses[0][1], theta=poses[0][2])]
        robots += [
            RobotConfig(name=name, role="follower", x=x, y=y, theta=theta)
            for name, (x, y, theta) in zip(self.possible_agents[1:], poses[1:], strict=True)
        ]
        scenario = Scenario(
            name="formation-training",
            arena=self.arena,
            robot=self.robot,
            robots=robots,
            formation=self.formation.model_copy(update={"cooperative": self.cooperative}),
            target=Target(x=target[0], y=target[1]),
            obstacles=self._obstacles(poses, target),
            avoidance=BraitenbergConfig(enabled=self.avoidance),
            rewards=self.reward_weights,
            control_period=self.control_period,
            substeps=self.substeps,
            duration=self.max_episode_steps * self.control_period,
            seed=int(self._rng.integers(2**31)),
        )
        self.simulation = Simulation(scenario)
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
        paper = step_rewards(
            e, self._d, previous, d_s_seen, self.cooperative, self.reward_weights, self.control_period
        )
        extra = self.distance_weight * self._d + self.conflict_weight * conflict
        extra -= self.arrival_bonus * (self._d < self.arrival_radius)
        if self.heading_fade > 0:  # give back the heading term's share that fades near the target
            weights = self.reward_weights
            heading = np.array([weights.leader_e] + [weights.follower_e] * self.followers)
            extra -= heading * (1.0 - np.minimum(1.0, self._d / self.heading_fade)) * e * e
        if self.cooperative:
            extra[0] += self.d_s_weight * d_s_seen
        rewards = {agent: float(paper[i] - extra[i]) for i, agent in enumerate(self.possible_agents)}
        observations = self._observations(ir_distance, self._d, e, d_s_seen)
        truncated = self._steps >= self.max_episode_steps
        terminations = {agent: False for agent in self.agents}
        truncations = {agent: truncated for agent in self.agents}
        infos = self._infos(self._d, e, d_s, conflict)
        if truncated:
            self.agents = []
        return observations, rewards, terminations, truncations, infos


Policy = Callable[[np.ndarray], np.ndarray]
"""A function from one agent's observation to its action (v_L, v_R)."""


def _shipped_follower() -> tuple[Policy, tuple[str, ...]]:
    """The shipped follower policy, evaluated in numpy, and the inputs it takes."""
    from khepera_lab.controllers.ddpg import load_policy

    actor = load_policy("follower")
    return (lambda observation: actor(observation).astype(np.float32)), actor.observation_names


class CooperativeLeaderEnv(gym.Env):
    """The cooperative leader's task: :class:`FormationEnv` seen by the leader alone.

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

    ## Starting State, Episode End
    Those of :class:`FormationEnv` (cooperative); truncation after ``max_episode_steps``.
    ``info`` holds the leader's ``d``, ``e``, ``d_s`` and ``arrived`` (d_l < ``arrival_tolerance``).
    """

    metadata: dict[str, Any] = {"render_modes": []}  # noqa: RUF012

    def __init__(
        self,
        follower_policy: Policy | None = None,
        *,
        arrival_tolerance: float = 0.05,
        follower_features: Sequence[str] | None = None,
        **formation: Any,
    ) -> None:
        formation["cooperative"] = True
        if follower_policy is None:
            follower_policy, follower_features = _shipped_follower()
        if follower_features is not None:
            formation["features"] = tuple(follower_features)
        self.formation = FormationEnv(**formation)
        self.follower_policy = follower_policy
        self.arrival_tolerance = arrival_tolerance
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
