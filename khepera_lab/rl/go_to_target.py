"""The go-to-target environment: one Khepera IV's position control, as a Gymnasium env over Simulation.

There is no second simulator here: every episode is a real :class:`~khepera_lab.simulation.Simulation`
(pymunk world, Braitenberg layer when enabled, saturation at the wheel limit) whose robot is driven by
the agent's action through :meth:`Simulation.install_controller`. Observations and rewards come from
:meth:`Simulation.observe`, the same code path as the Frames, so they equal what the next Frame reports.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from khepera_lab.commands import SetTarget
from khepera_lab.rewards import follower_reward
from khepera_lab.rl.common import (
    IR_EXTRA,
    ActionController,
    check_extras,
    ir_observation,
    obstacle_on_the_way,
    wheel_action,
)
from khepera_lab.robot import KheperaIV
from khepera_lab.scenario import Arena, BraitenbergConfig, RewardWeights, RobotConfig, Scenario, Target
from khepera_lab.simulation import Simulation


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
        extras = check_extras(extras)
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
        self._target = (0.0, 0.0)
        self._sensing_range = BraitenbergConfig().sensing_range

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
        view = self.simulation.observe(ir=bool(self.extras))
        d, e = view.errors.d[0], view.errors.e[0]
        values = [e, d]
        if view.ir_distance is not None:
            values.extend(
                ir_observation(view.ir_distance, 0, self._sensing_range)
            )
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
            obstacle = obstacle_on_the_way(self.np_random, (x, y), (tx, ty), [(x, y), (tx, ty)], clearance)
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
        self._target = (tx, ty)
        self._sensing_range = scenario.avoidance.sensing_range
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
        tx, ty = self._target
        tx, ty = tx + vx * self.control_period, ty + vy * self.control_period
        if abs(tx) > half_w:
            vx, tx = -vx, math.copysign(half_w, tx)
        if abs(ty) > half_h:
            vy, ty = -vy, math.copysign(half_h, ty)
        self._target_velocity = (vx, vy)
        self._target = (tx, ty)
        self.simulation.submit(SetTarget(tx, ty))

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        if self.simulation is None:
            raise RuntimeError("call reset() before step()")
        self._agent.action = wheel_action(action, self.wheel_limit)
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
