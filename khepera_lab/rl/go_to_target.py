"""The go-to-target environment: one Khepera IV's position control, as a Gymnasium env over Simulation.

There is no second simulator here: every episode is a real :class:`~khepera_lab.sim.simulation.Simulation`
(pymunk world, Braitenberg layer when enabled, saturation at the wheel limit) whose robot is driven by
the agent's action through :meth:`Simulation.install_controller`. Observations and rewards come from
:meth:`Simulation.observe`, the same code path as the Frames, so they equal what the next Frame reports.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any, Literal

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from khepera_lab.model.robot import KheperaIV
from khepera_lab.model.scenario import (
    Arena,
    BraitenbergConfig,
    CylinderObstacle,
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
from khepera_lab.sim.commands import SetTarget
from khepera_lab.sim.rewards import follower_reward
from khepera_lab.sim.simulation import Simulation

RewardKind = Literal["shaped", "paper"]


class GoToTargetEnv(gym.Env):
    """One Khepera IV drives to a target point: the follower's (and non-cooperative leader's) task.

    ## Description
    A single robot in a rectangular arena with walls starts at a random pose and must reach a random
    target point by commanding its two wheel speeds directly (paper §3, Fig. 3). With
    ``obstacle_probability`` > 0, that share of the episodes puts 1 to ``max_obstacles`` cylinders near
    the straight path, some of them robot-sized and close to the start or the target (the neighbours a
    follower meets); with ``avoidance=True`` the simulation's Braitenberg layer acts after the agent, as
    in the lab. With ``target_speed > 0`` the target moves (in a share ``moving_probability`` of the
    episodes) at a constant random velocity of up to ``target_speed`` m/s and bounces off the arena's
    inner margin, like a follower's slot that moves with its leader.

    ## Action Space
    ``Box(-limit, limit, (2,), float32)``, ``limit = robot.max_wheel_speed`` (default 0.1 m/s):

    | Num | Action                  | Min    | Max   | Unit |
    |-----|-------------------------|--------|-------|------|
    | 0   | left wheel speed v_L    | -limit | limit | m/s  |
    | 1   | right wheel speed v_R   | -limit | limit | m/s  |

    Actions outside the box are clipped; a non-finite action raises ``ValueError``.

    ## Observation Space
    ``Box(float32)``, one entry per name in ``features`` (default ``("e", "d")``; ``extras=("ir",)`` adds
    the eight IR distances):

    | Name          | Observation                                   | Min | Max            | Unit |
    |---------------|-----------------------------------------------|-----|----------------|------|
    | ``e``         | heading error e = wrap(atan2(dy, dx) - theta) | -pi | pi             | rad  |
    | ``d``         | distance to the target                        | 0   | arena diagonal | m    |
    | ``d_fine``    | the same distance (a policy scales it finely) | 0   | arena diagonal | m    |
    | ``ir_0..7``   | the IR sensors' distances, firmware order     | 0   | IR range       | m    |

    ## Rewards
    ``reward="shaped"`` (the default: the configuration that trains, for our DDPG and off-the-shelf
    learners alike) is the paper's follower reward with three terms added::

        R = -w_e·g(d)·e² - w_vd·v_d  - distance_weight·d + arrival_bonus·[d < arrival_radius]
            - conflict_weight·|avoidance correction|

    with v_d = (d - d_previous)/Ts, paper weights w_e = 10, w_vd = 36, and g(d) = min(1, d/heading_fade):
    the heading error matters less within a few centimetres of the target, where it is ill-defined (the
    paper's reward alone makes a learner stop short, see ``assets/policies/README.md``). The last term
    is the wheel-speed change the Braitenberg layer had to make (m/s, both wheels): a policy learns to
    move so that the layer need not fight it. ``reward="paper"`` is R_f = -w_e·e² - w_vd·v_d exactly
    (SPEC §5), every added term zero.

    ## Starting State
    Robot position uniform in the arena shrunk by ``margin``, heading uniform in (-pi, pi]; target at a
    distance uniform in ``target_distance`` in a uniform random direction, inside the same margin;
    obstacles clear of both (see Description).

    ## Episode End
    * Termination: only with ``terminate_on_arrival=True``, when d < ``arrival_tolerance``.
    * Truncation: after ``max_episode_steps`` control steps (default 300, i.e. 15 s at Ts = 0.05 s).

    ``info`` holds ``d``, ``e``, ``arrived`` (d < ``arrival_tolerance``) and ``conflict``.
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
        features: Sequence[str] = ("e", "d"),
        extras: Sequence[str] = (),
        avoidance: bool = False,
        reward: RewardKind = "shaped",
        distance_weight: float = 10.0,
        heading_fade: float = 0.05,
        arrival_bonus: float = 2.0,
        arrival_radius: float = 0.02,
        conflict_weight: float = 0.0,
        obstacle_probability: float = 0.0,
        max_obstacles: int = 1,
    ) -> None:
        if not 0.0 <= target_distance[0] < target_distance[1]:
            raise ValueError(f"target_distance must be (min, max) with 0 <= min < max, got {target_distance}")
        if reward not in ("shaped", "paper"):
            raise ValueError(f"reward must be 'shaped' or 'paper', got {reward!r}")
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
        self.features = check_features(features, extras, cooperative=False)
        self.avoidance = avoidance
        self.reward_kind = reward
        shaped = reward == "shaped"
        self.distance_weight = distance_weight if shaped else 0.0
        self.heading_fade = heading_fade if shaped else 0.0
        self.arrival_bonus = arrival_bonus if shaped else 0.0
        self.arrival_radius = arrival_radius
        self.conflict_weight = conflict_weight if shaped else 0.0
        self.obstacle_probability = obstacle_probability
        self.max_obstacles = max_obstacles
        limit = self.robot.max_wheel_speed
        self.wheel_limit = limit
        self.action_space = spaces.Box(-limit, limit, shape=(2,), dtype=np.float32)
        diagonal = math.hypot(self.arena.width, self.arena.height)
        low, high = feature_bounds(self.features, diagonal, self.robot.ir_range)
        self.observation_space = spaces.Box(low, high, dtype=np.float32)
        self.observation_names = self.features
        self.simulation: Simulation | None = None
        self._agent = ActionController()
        self._steps = 0
        self._d = 0.0
        self._target_velocity = (0.0, 0.0)
        self._target = (0.0, 0.0)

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

    def _obstacles(self, start: tuple[float, float], goal: tuple[float, float]) -> list[CylinderObstacle]:
        """1..max_obstacles cylinders: the first near the straight path, the others near the path or,
        robot-sized, beside the start or the goal; all clear of both and of each other."""
        rng = self.np_random
        body = self.robot.body_radius
        half_w = self.arena.width / 2 - 0.15
        half_h = self.arena.height / 2 - 0.15
        placed: list[CylinderObstacle] = []
        for k in range(int(rng.integers(1, self.max_obstacles + 1))):
            for _ in range(50):
                if k == 0 or rng.uniform() < 0.5:
                    t = rng.uniform(0.2, 0.8)
                    x = start[0] + t * (goal[0] - start[0]) + rng.normal(0.0, 0.08)
                    y = start[1] + t * (goal[1] - start[1]) + rng.normal(0.0, 0.08)
                    radius = rng.uniform(0.03, 0.12)
                else:
                    cx, cy = goal if rng.uniform() < 0.5 else start
                    angle, reach = rng.uniform(-math.pi, math.pi), rng.uniform(0.22, 0.35)
                    x, y = cx + reach * math.cos(angle), cy + reach * math.sin(angle)
                    radius = body
                if abs(x) > half_w or abs(y) > half_h:
                    continue
                if math.dist((x, y), start) < radius + body + 0.02 or math.dist((x, y), goal) < radius + 0.1:
                    continue
                if any(math.dist((x, y), (o.x, o.y)) < radius + o.radius + 0.2 for o in placed):
                    continue
                obstacle = CylinderObstacle(
                    name=f"obstacle_{k}", x=float(x), y=float(y), radius=float(radius)
                )
                placed.append(obstacle)
                break
        return placed

    def _observe(self) -> tuple[np.ndarray, float, float]:
        assert self.simulation is not None
        view = self.simulation.observe(ir=any(name.startswith("ir_") for name in self.features))
        d, e = view.errors.d[0], view.errors.e[0]
        ir = view.ir_distance[0] if view.ir_distance is not None else ()
        values = feature_values(self.features, e, d, 0.0, ir)
        observation = np.asarray(values, dtype=np.float32)
        return np.clip(observation, self.observation_space.low, self.observation_space.high), d, e

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        (x, y, theta), (tx, ty) = self._random_start()
        obstacles: list[CylinderObstacle] = []
        if self.obstacle_probability > 0 and self.np_random.uniform() < self.obstacle_probability:
            obstacles = self._obstacles((x, y), (tx, ty))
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
        self._target = (tx, ty)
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
        info = {"d": self._d, "e": e, "arrived": self._d < self.arrival_tolerance, "conflict": 0.0}
        return observation, info

    def _move_target(self) -> None:
        assert self.simulation is not None
        vx, vy = self._target_velocity
        if vx == 0.0 and vy == 0.0:
            return
        half_w = self.arena.width / 2 - self.margin
        half_h = self.arena.height / 2 - self.margin
        tx, ty = self._target
        tx, ty = tx + vx * self.control_period, ty + vy * self.control_period
        if abs(tx) > half_w:
            vx, tx = -vx, math.copysign(half_w, tx)
        if abs(ty) > half_h:
            vy, ty = -vy, math.copysign(half_h, ty)
        self._target_velocity = (vx, vy)
        self._target = (tx, ty)
        self.simulation.submit(SetTarget(tx, ty))

    def shaped_reward(self, e: float, d: float, previous_d: float, conflict: float) -> float:
        """The reward of one step (see the class docstring); the paper's R_f when ``reward="paper"``."""
        weights = self.reward_weights
        reward = follower_reward(e, (d - previous_d) / self.control_period, weights)
        if self.heading_fade > 0:  # give back the heading term's share that fades near the target
            reward += weights.follower_e * (1.0 - min(1.0, d / self.heading_fade)) * e * e
        reward -= self.distance_weight * d + self.conflict_weight * conflict
        if d < self.arrival_radius:
            reward += self.arrival_bonus
        return reward

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        if self.simulation is None:
            raise RuntimeError("call reset() before step()")
        wheels = wheel_action(action, self.wheel_limit)
        self._agent.action = wheels
        self._move_target()
        frame = self.simulation.step()
        applied = frame.wheel_speeds[0]
        conflict = abs(float(applied[0]) - wheels[0]) + abs(float(applied[1]) - wheels[1])
        self._steps += 1
        previous = self._d
        observation, self._d, e = self._observe()
        reward = self.shaped_reward(e, self._d, previous, conflict)
        arrived = self._d < self.arrival_tolerance
        terminated = self.terminate_on_arrival and arrived
        truncated = self._steps >= self.max_episode_steps
        info = {"d": self._d, "e": e, "arrived": arrived, "conflict": conflict}
        return observation, float(reward), terminated, truncated, info
