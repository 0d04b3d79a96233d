"""Gymnasium and PettingZoo environments: thin adapters over :class:`~khepera_lab.simulation.Simulation`.

There is no second simulator here. Each environment builds a :class:`~khepera_lab.scenario.Scenario` with
random start poses and target, runs it in a real ``Simulation`` (pymunk world, Braitenberg layer when
enabled, saturation at the wheel limit), and drives the learning robots through
:meth:`Simulation.install_controller` with a controller that returns the agent's action.

After ``Simulation.step()`` applies an action, the observation and the reward are those of the state the
action led to: the errors (d, e) and d_s are computed from the world's true poses with the same
functions the simulation uses (:func:`khepera_lab.formation.position_errors`, ``slot_position``), and the
rewards with :mod:`khepera_lab.rewards` (SPEC §5). They equal what the next ``Frame`` reports.

* :class:`GoToTargetEnv` -- one robot's position control (a follower, or a non-cooperative leader).
* :class:`FormationEnv` -- the leader-follower formation as a PettingZoo ``ParallelEnv``.
* :class:`CooperativeLeaderEnv` -- the leader's view of ``FormationEnv`` as a Gymnasium env, the
  followers driven by a fixed (trained) follower policy; this is what the cooperative leader trains on.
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

from khepera_lab.controllers import Observation
from khepera_lab.formation import position_errors, shape_slots, slot_position
from khepera_lab.rewards import follower_reward, leader_reward
from khepera_lab.robot import KheperaIV
from khepera_lab.scenario import (
    Arena,
    BraitenbergConfig,
    CylinderObstacle,
    FormationConfig,
    RewardWeights,
    RobotConfig,
    Scenario,
    Target,
)
from khepera_lab.simulation import SetTarget, Simulation

IR_EXTRA = "ir"
"""Name of the optional extra observation: the 8 IR distances, divided by the sensing range."""


class ActionController:
    """A controller whose wheel speeds are whatever the environment last set: the agent's action."""

    name = "agent"

    def __init__(self) -> None:
        self.action = (0.0, 0.0)

    def wheel_speeds(self, observation: Observation) -> tuple[float, float]:
        return self.action

    def reset(self) -> None:
        self.action = (0.0, 0.0)


def _wheel_action(action: Sequence[float], limit: float) -> tuple[float, float]:
    """The action as wheel speeds, clipped to the wheel limit; a NaN action is an error, not a crash later."""
    values = np.asarray(action, dtype=np.float64).reshape(-1)
    if values.shape != (2,):
        raise ValueError(f"an action is (v_left, v_right), got shape {np.shape(action)}")
    if not np.all(np.isfinite(values)):
        raise ValueError(f"action must be finite wheel speeds, got {values.tolist()}")
    clipped = np.clip(values, -limit, limit)
    return float(clipped[0]), float(clipped[1])


def _obstacle_on_the_way(
    rng: np.random.Generator,
    start: tuple[float, float],
    goal: tuple[float, float],
    keep_clear: Sequence[tuple[float, float]],
    clearance: float,
) -> CylinderObstacle | None:
    """A cylinder part-way along start -> goal, a little off the line, that leaves every point of
    ``keep_clear`` at least ``clearance`` plus its radius away; None if no such place was found."""
    for _ in range(20):
        fraction, offset = rng.uniform(0.3, 0.7), rng.normal(0.0, 0.05)
        radius = rng.uniform(0.04, 0.1)
        dx, dy = goal[0] - start[0], goal[1] - start[1]
        length = math.hypot(dx, dy)
        if length < 1e-6:
            return None
        x = start[0] + fraction * dx - offset * dy / length
        y = start[1] + fraction * dy + offset * dx / length
        if all(math.dist((x, y), p) >= radius + clearance for p in keep_clear):
            return CylinderObstacle(name="obstacle", x=float(x), y=float(y), radius=float(radius))
    return None


def _ir_extra(simulation: Simulation, index: int, poses: np.ndarray) -> np.ndarray:
    sensing_range = simulation.scenario.avoidance.sensing_range
    distances = simulation.world.ir_distances(poses)[index]
    return np.minimum(distances / sensing_range, 1.0)


# ------------------------------------------------------------------------------------ one robot
class GoToTargetEnv(gym.Env):
    """One Khepera IV drives to a target point: the follower's (and non-cooperative leader's) task.

    ## Description
    A single robot in a rectangular arena with walls starts at a random pose and must reach a random
    target point by commanding its two wheel speeds directly (paper §3, Fig. 3). In a share
    ``obstacle_probability`` of the episodes a cylinder stands part-way along the straight path; with
    ``avoidance=True`` the simulation's Braitenberg layer acts after the agent, as in the lab, so the
    policy learns position control that still works when the avoidance layer deflects it. With
    ``target_speed > 0`` the target moves (in a share ``moving_probability`` of the episodes) at a constant
    random velocity of up to ``target_speed`` m/s and bounces off the arena's inner margin, like a
    follower's slot that moves with its leader.

    ## Action Space
    ``Box(-limit, limit, (2,), float32)``, ``limit = robot.max_wheel_speed`` (default 0.1 m/s):

    | Num | Action                  | Min    | Max   | Unit |
    |-----|-------------------------|--------|-------|------|
    | 0   | left wheel speed v_L    | -limit | limit | m/s  |
    | 1   | right wheel speed v_R   | -limit | limit | m/s  |

    Actions outside the box are clipped; a non-finite action raises ``ValueError``.

    ## Observation Space
    ``Box(float32)`` of shape ``(2,)``, or ``(10,)`` with ``extras=("ir",)``:

    | Num  | Observation                                   | Min | Max               | Unit |
    |------|-----------------------------------------------|-----|-------------------|------|
    | 0    | heading error e = wrap(atan2(dy, dx) - theta) | -pi | pi                | rad  |
    | 1    | distance to the target d                      | 0   | arena diagonal    | m    |
    | 2-9  | (``ir`` extra) IR distances / sensing range   | 0   | 1                 | -    |

    ## Rewards
    The follower reward of SPEC §5, ``R_f = -w_e·e² - w_vd·v_d`` with ``v_d = (d - d_previous)/Ts``
    and the given weights (paper: w_e = 10, w_vd = 36), computed after the action is applied, minus
    ``distance_weight·d`` (0 by default, i.e. the paper's reward; the IAE integrand when > 0: see
    ``assets/policies/README.md`` for why the shipped policies use it).

    ## Starting State
    Robot position uniform in the arena shrunk by ``margin``, heading uniform in (-pi, pi]; target at a
    distance uniform in ``target_distance`` in a uniform random direction, inside the same margin; the
    optional obstacle 30-70 % of the way along, radius 4-10 cm, clear of start and target.

    ## Episode End
    * Termination: only with ``terminate_on_arrival=True``, when d < ``arrival_tolerance``.
    * Truncation: after ``max_episode_steps`` control steps (default 300, i.e. 15 s at Ts = 0.05 s).

    ``info`` holds ``d``, ``e`` and ``arrived`` (d < ``arrival_tolerance``).
    """

    metadata: dict[str, Any] = {"render_modes": []}  # noqa: RUF012  (Gymnasium's convention)

    def __init__(
        self,
        *,
        robot: KheperaIV | None = None,
        arena: Arena | None = None,
        rewards: RewardWeights | None = None,
        control_period: float = 0.05,
        substeps: int = 5,
        max_episode_steps: int = 300,
        target_distance: tuple[float, float] = (0.1, 1.2),
        target_speed: float = 0.0,
        moving_probability: float = 1.0,
        margin: float = 0.3,
        arrival_tolerance: float = 0.05,
        terminate_on_arrival: bool = False,
        extras: Sequence[str] = (),
        avoidance: bool = False,
        distance_weight: float = 0.0,
        obstacle_probability: float = 0.0,
    ) -> None:
        unknown = [x for x in extras if x != IR_EXTRA]
        if unknown:
            raise ValueError(f"unknown observation extras {unknown} (known: '{IR_EXTRA}')")
        if not 0.0 <= target_distance[0] < target_distance[1]:
            raise ValueError(f"target_distance must be (min, max) with 0 <= min < max, got {target_distance}")
        self.robot = robot or KheperaIV()
        self.arena = arena or Arena()
        self.reward_weights = rewards or RewardWeights()
        self.control_period = control_period
        self.substeps = substeps
        self.max_episode_steps = max_episode_steps
        self.target_distance = target_distance
        self.target_speed = target_speed
        self.moving_probability = moving_probability
        self.margin = margin
        self.arrival_tolerance = arrival_tolerance
        self.terminate_on_arrival = terminate_on_arrival
        self.extras = tuple(extras)
        self.avoidance = avoidance
        self.distance_weight = distance_weight
        self.obstacle_probability = obstacle_probability
        limit = self.robot.max_wheel_speed
        self.wheel_limit = limit
        self.action_space = spaces.Box(-limit, limit, shape=(2,), dtype=np.float32)
        low = [-math.pi, 0.0] + [0.0] * (8 if IR_EXTRA in self.extras else 0)
        high = [math.pi, math.hypot(self.arena.width, self.arena.height)]
        high += [1.0] * (8 if IR_EXTRA in self.extras else 0)
        self.observation_space = spaces.Box(
            np.array(low, dtype=np.float32), np.array(high, dtype=np.float32), dtype=np.float32
        )
        self.observation_names = ("e", "d") + (tuple(f"ir_{k}" for k in range(8)) if self.extras else ())
        self.simulation: Simulation | None = None
        self._agent = ActionController()
        self._steps = 0
        self._d = 0.0
        self._target_velocity = (0.0, 0.0)

    def _random_start(self) -> tuple[tuple[float, float, float], tuple[float, float]]:
        rng = self.np_random
        half_w = self.arena.width / 2 - self.margin
        half_h = self.arena.height / 2 - self.margin
        while True:
            x, y = rng.uniform(-half_w, half_w), rng.uniform(-half_h, half_h)
            theta = rng.uniform(-math.pi, math.pi)
            distance = rng.uniform(*self.target_distance)
            bearing = rng.uniform(-math.pi, math.pi)
            tx, ty = x + distance * math.cos(bearing), y + distance * math.sin(bearing)
            if abs(tx) <= half_w and abs(ty) <= half_h:
                return (float(x), float(y), float(theta)), (float(tx), float(ty))

    def _observe(self) -> tuple[np.ndarray, float, float]:
        assert self.simulation is not None
        poses = self.simulation.world.poses()
        x, y, theta = (float(v) for v in poses[0])
        d, e = position_errors(x, y, theta, *self.simulation.target)
        values = [e, d]
        if self.extras:
            values.extend(_ir_extra(self.simulation, 0, poses))
        observation = np.asarray(values, dtype=np.float32)
        return np.clip(observation, self.observation_space.low, self.observation_space.high), d, e

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        (x, y, theta), (tx, ty) = self._random_start()
        obstacles = []
        if self.obstacle_probability > 0 and self.np_random.uniform() < self.obstacle_probability:
            clearance = self.robot.body_radius + 0.05
            obstacle = _obstacle_on_the_way(self.np_random, (x, y), (tx, ty), [(x, y), (tx, ty)], clearance)
            obstacles = [obstacle] if obstacle is not None else []
        scenario = Scenario(
            name="go-to-target",
            arena=self.arena,
            robot=self.robot,
            robots=[RobotConfig(name="robot", role="leader", x=x, y=y, theta=theta)],
            target=Target(x=tx, y=ty),
            obstacles=obstacles,
            avoidance=BraitenbergConfig(enabled=self.avoidance),
            rewards=self.reward_weights,
            control_period=self.control_period,
            substeps=self.substeps,
            duration=self.max_episode_steps * self.control_period,
            seed=int(self.np_random.integers(2**31)),
        )
        self.simulation = Simulation(scenario)
        self._agent.reset()
        self.simulation.install_controller(0, self._agent)
        moving = self.np_random.uniform() < self.moving_probability
        if self.target_speed > 0 and moving:
            heading = self.np_random.uniform(-math.pi, math.pi)
            speed = self.np_random.uniform(0.0, self.target_speed)
            self._target_velocity = (speed * math.cos(heading), speed * math.sin(heading))
        else:
            self._target_velocity = (0.0, 0.0)
        self._steps = 0
        observation, self._d, e = self._observe()
        return observation, {"d": self._d, "e": e, "arrived": self._d < self.arrival_tolerance}

    def _move_target(self) -> None:
        assert self.simulation is not None
        vx, vy = self._target_velocity
        if vx == 0.0 and vy == 0.0:
            return
        half_w = self.arena.width / 2 - self.margin
        half_h = self.arena.height / 2 - self.margin
        tx, ty = self.simulation.target
        tx, ty = tx + vx * self.control_period, ty + vy * self.control_period
        if abs(tx) > half_w:
            vx, tx = -vx, math.copysign(half_w, tx)
        if abs(ty) > half_h:
            vy, ty = -vy, math.copysign(half_h, ty)
        self._target_velocity = (vx, vy)
        self.simulation.submit(SetTarget(tx, ty))

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        if self.simulation is None:
            raise RuntimeError("call reset() before step()")
        self._agent.action = _wheel_action(action, self.wheel_limit)
        self._move_target()
        self.simulation.step()
        self._steps += 1
        previous = self._d
        observation, self._d, e = self._observe()
        reward = follower_reward(e, (self._d - previous) / self.control_period, self.reward_weights)
        reward -= self.distance_weight * self._d
        arrived = self._d < self.arrival_tolerance
        terminated = self.terminate_on_arrival and arrived
        truncated = self._steps >= self.max_episode_steps
        return observation, float(reward), terminated, truncated, {"d": self._d, "e": e, "arrived": arrived}


# ------------------------------------------------------------------------------------ formation
class FormationEnv(ParallelEnv):
    """The leader-follower formation of paper §2.4 and §3 as a PettingZoo ``ParallelEnv``.

    ## Description
    A leader drives to a target point while ``followers`` robots keep their slots of a formation shape
    (default: the paper's wedge, 0.5 m) relative to the leader's pose. Agents: ``leader``,
    ``follower_1`` .. ``follower_N``; all act at once every control period Ts. With ``cooperative=True``
    the leader also observes d_s = Σ d_fi (paper eq. 7) and its reward penalises it.

    ## Action Spaces
    Each agent: ``Box(-limit, limit, (2,), float32)`` = (v_L, v_R) in m/s, ``limit = robot.max_wheel_speed``.
    Actions outside the box are clipped; a non-finite action raises ``ValueError``.

    ## Observation Spaces
    | Agent       | Observation                       | Min      | Max                |
    |-------------|-----------------------------------|----------|--------------------|
    | leader      | (e_l, d_l), plus d_s if coop.     | (-pi, 0) | (pi, diagonal, ..) |
    | follower_i  | (e_fi, d_fi) to its slot          | (-pi, 0) | (pi, diagonal)     |

    angles in rad, distances in m, ``float32``; with ``extras=("ir",)`` each agent also gets its 8 IR
    distances divided by the sensing range, in [0, 1]. d_s is bounded by N times the arena diagonal.

    ## Rewards (SPEC §5, computed after the actions are applied)
    * leader: ``R_l = -w_e·e_l² - w_vd·v_dl`` ``- w_ds·d_s²`` (the last term only when cooperative);
    * follower_i: ``R_f = -w_e·e_fi² - w_vd·v_dfi``; paper weights 10, 12, 10 and 10, 36;
    * each minus ``distance_weight·d`` of its own distance (0 by default: the paper's rewards).

    ## Starting State
    Leader uniform in the arena shrunk by ``margin``, heading uniform; target at a distance uniform in
    ``target_distance`` inside the margin; each follower at its slot plus a random offset of length up
    to ``follower_offset`` and a uniform heading, resampled until no two robots are closer than
    ``min_separation`` and everyone is inside the margin.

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
        extras: Sequence[str] = (),
        avoidance: bool = False,
        distance_weight: float = 0.0,
    ) -> None:
        if followers < 1:
            raise ValueError("a formation needs at least one follower")
        unknown = [x for x in extras if x != IR_EXTRA]
        if unknown:
            raise ValueError(f"unknown observation extras {unknown} (known: '{IR_EXTRA}')")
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
        self.extras = tuple(extras)
        self.avoidance = avoidance
        self.distance_weight = distance_weight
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

    @functools.cache  # noqa: B019  (PettingZoo's idiom: one space object per agent)
    def observation_space(self, agent: str) -> spaces.Box:
        diagonal = math.hypot(self.arena.width, self.arena.height)
        low, high = [-math.pi, 0.0], [math.pi, diagonal]
        if agent == "leader" and self.cooperative:
            low.append(0.0)
            high.append(self.followers * diagonal)
        if self.extras:
            low += [0.0] * 8
            high += [1.0] * 8
        return spaces.Box(np.array(low, dtype=np.float32), np.array(high, dtype=np.float32), dtype=np.float32)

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

    def _errors(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
        """(poses, d, e, d_s) after the last step, from the true poses."""
        assert self.simulation is not None
        poses = self.simulation.world.poses()
        lx, ly, lt = (float(v) for v in poses[0])
        targets = [self.simulation.target] + [slot_position(lx, ly, lt, s) for s in self.simulation.slots]
        d = np.empty(len(poses))
        e = np.empty(len(poses))
        for i, (x, y, theta) in enumerate(poses):
            d[i], e[i] = position_errors(float(x), float(y), float(theta), *targets[i])
        return poses, d, e, float(d[1:].sum())

    def _observations(
        self, poses: np.ndarray, d: np.ndarray, e: np.ndarray, d_s: float
    ) -> dict[str, np.ndarray]:
        assert self.simulation is not None
        observations = {}
        for i, agent in enumerate(self.possible_agents):
            values = [e[i], d[i]]
            if agent == "leader" and self.cooperative:
                values.append(d_s)
            if self.extras:
                values.extend(_ir_extra(self.simulation, i, poses))
            space = self.observation_space(agent)
            observations[agent] = np.clip(np.asarray(values, dtype=np.float32), space.low, space.high)
        return observations

    def _infos(self, d: np.ndarray, e: np.ndarray, d_s: float) -> dict[str, dict[str, Any]]:
        return {
            agent: {"d": float(d[i]), "e": float(e[i]), "d_s": d_s} for i, agent in enumerate(self.agents)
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
        poses_now, self._d, e, d_s = self._errors()
        return self._observations(poses_now, self._d, e, d_s), self._infos(self._d, e, d_s)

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
        for index, agent in enumerate(self.possible_agents):
            self._controllers[index].action = _wheel_action(actions[agent], self.wheel_limit)
        self.simulation.step()
        self._steps += 1
        previous = self._d
        poses, self._d, e, d_s = self._errors()
        v_d = (self._d - previous) / self.control_period
        weights = self.reward_weights
        extra = self.distance_weight * self._d
        rewards = {"leader": float(leader_reward(e[0], v_d[0], d_s, self.cooperative, weights) - extra[0])}
        for i, agent in enumerate(self.possible_agents[1:], start=1):
            rewards[agent] = float(follower_reward(e[i], v_d[i], weights) - extra[i])
        observations = self._observations(poses, self._d, e, d_s)
        truncated = self._steps >= self.max_episode_steps
        terminations = {agent: False for agent in self.agents}
        truncations = {agent: truncated for agent in self.agents}
        infos = self._infos(self._d, e, d_s)
        if truncated:
            self.agents = []
        return observations, rewards, terminations, truncations, infos


Policy = Callable[[np.ndarray], np.ndarray]
"""A function from one agent's observation to its action (v_L, v_R)."""


class CooperativeLeaderEnv(gym.Env):
    """The cooperative leader's task: :class:`FormationEnv` seen by the leader alone.

    The followers act with a fixed ``follower_policy`` (the trained follower, evaluated in numpy), so
    the leader learns to go to its target while keeping d_s small (paper §3.2).

    ## Action Space
    ``Box(-limit, limit, (2,), float32)``: the leader's (v_L, v_R) in m/s.

    ## Observation Space
    ``Box(float32)``: (e_l [rad, -pi..pi], d_l [m, 0..diagonal], d_s [m, 0..N·diagonal]).

    ## Rewards
    ``R_l = -w_e·e_l² - w_vd·v_dl - w_ds·d_s²`` (SPEC §5; paper weights 10, 12, 10).

    ## Starting State, Episode End
    Those of :class:`FormationEnv` (cooperative); truncation after ``max_episode_steps``.
    ``info`` holds the leader's ``d``, ``e``, ``d_s`` and ``arrived`` (d_l < ``arrival_tolerance``).
    """

    metadata: dict[str, Any] = {"render_modes": []}  # noqa: RUF012

    def __init__(self, follower_policy: Policy, *, arrival_tolerance: float = 0.05, **formation: Any) -> None:
        formation["cooperative"] = True
        self.formation = FormationEnv(**formation)
        self.follower_policy = follower_policy
        self.arrival_tolerance = arrival_tolerance
        self.observation_space = self.formation.observation_space("leader")
        self.action_space = self.formation.action_space("leader")
        self.observation_names = ("e", "d", "d_s")
        self.wheel_limit = self.formation.wheel_limit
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
