"""The go-to-target environment: one Khepera IV's position control, as a Gymnasium env over Simulation.

There is no second simulator here: every episode is a real :class:`~khepera_lab.sim.simulation.Simulation`
(pymunk world, Braitenberg layer when enabled, saturation at the wheel limit) whose robot is driven by
the agent's action through :meth:`Simulation.install_controller`. Observations and rewards come from
:meth:`Simulation.observe`, the same code path as the Frames, so they equal what the next Frame reports.
"""

from __future__ import annotations

import math
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from khepera_lab.controllers.features import Extent, Reading, feature_values, observation_bounds, uses_ir
from khepera_lab.model.scenario import RobotConfig
from khepera_lab.rl.common import ActionController, unicycle_action, wheel_action
from khepera_lab.rl.config import GoToTargetConfig, TaskConfig
from khepera_lab.rl.episodes import EpisodeSampler, episode_scenario
from khepera_lab.sim.commands import SetTarget
from khepera_lab.sim.rewards import follower_reward, shaped_reward
from khepera_lab.sim.simulation import Simulation


def progress_reward(
    d: Any, previous_d: Any, full_step: float, config: GoToTargetConfig, effort: Any = 0.0
) -> Any:
    """``reward="progress"``: (d_previous - d) / full_step, the share of a full-speed step gained toward the
    target (-1 to 1), minus ``step_cost``, minus ``effort_cost`` times ``effort`` (the mean squared wheel
    command as a share of the limit, 0 to 1), plus ``goal_bonus`` on the step whose d falls below
    ``arrival_tolerance``.

    Bounded and of one scale, unlike R_f's -w_e·e² (up to -99 per step) that a learner with default
    hyperparameters had to fit: with it, SB3 SAC's result at 20k steps depended on the seed (0 % to 100 %).
    """
    reward = (previous_d - d) / full_step - config.step_cost - config.effort_cost * effort
    return reward + config.goal_bonus * (d < config.arrival_tolerance)  # floats or arrays alike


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

    With ``action="unicycle"`` (the ``-v4`` id) the action is ``Box(-1, 1, (2,), float32)``: (forward,
    turn) as shares of the limit, v_L = limit·(forward - turn), v_R = limit·(forward + turn), both
    scaled down together when one would pass the limit.

    Actions outside the box are clipped; a non-finite action raises ``ValueError``.

    ## Observation Space
    ``Box(float32)``, one entry per name in ``features`` (default ``("e", "d")``; ``extras=("ir",)`` adds
    the eight IR distances); the names, bounds and readings are the table of
    :mod:`khepera_lab.controllers.features`:

    | Name          | Observation                                   | Min | Max            | Unit |
    |---------------|-----------------------------------------------|-----|----------------|------|
    | ``e``         | heading error e = wrap(atan2(dy, dx) - theta) | -pi | pi             | rad  |
    | ``d``         | distance to the target                        | 0   | arena diagonal | m    |
    | ``d_fine``    | the same distance (a policy scales it finely) | 0   | arena diagonal | m    |
    | ``ir_0..7``   | the IR sensors' distances, firmware order     | 0   | IR range       | m    |

    ## Rewards
    ``reward="shaped"`` (the default: the configuration that trains, for our DDPG and off-the-shelf
    learners alike) is the paper's follower reward with three terms added
    (:func:`khepera_lab.sim.rewards.shaped_reward`)::

        R = -w_e·g(d)·e² - w_vd·v_d  - distance_weight·d + arrival_bonus·[d < arrival_radius]
            - conflict_weight·|avoidance correction|

    with v_d = (d - d_previous)/Ts, paper weights w_e = 10, w_vd = 36, and g(d) = min(1, d/heading_fade):
    the heading error matters less within a few centimetres of the target, where it is ill-defined (the
    paper's reward alone makes a learner stop short, see ``assets/policies/README.md``). The last term
    is the wheel-speed change the Braitenberg layer had to make (m/s, both wheels): a policy learns to
    move so that the layer need not fight it. ``reward="paper"`` is R_f = -w_e·e² - w_vd·v_d exactly
    (SPEC §5), every added term zero. ``reward="progress"`` (the ``-v1`` id's) is the distance gained
    in the step over a full-speed step's, (d_previous - d)/(limit·Ts) in [-1, 1], plus ``goal_bonus``
    (10) on arrival, minus ``step_cost`` every step (:func:`progress_reward`).

    ## Starting State
    Robot position uniform in the arena shrunk by ``margin``, heading uniform in (-pi, pi]; target at a
    distance uniform in ``target_distance`` in a uniform random direction, inside the same margin;
    obstacles clear of both (:class:`khepera_lab.rl.episodes.EpisodeSampler`).

    ## Episode End
    * Termination: only with ``terminate_on_arrival=True``, when d < ``arrival_tolerance``.
    * Truncation: after ``max_episode_steps`` control steps (default 300, i.e. 15 s at Ts = 0.05 s).
      ``gymnasium.make("KheperaGoToTarget-v0")`` leaves it to Gymnasium's ``TimeLimit`` wrapper (300
      steps, or ``gymnasium.make(..., max_episode_steps=N)``): the env itself is made with
      ``max_episode_steps=None``.

    ``info`` holds ``d``, ``e``, ``arrived`` (d < ``arrival_tolerance``) and ``conflict``.

    ## Arguments
    ``GoToTargetEnv(config=None, **settings)``: ``config`` is a
    :class:`~khepera_lab.rl.config.GoToTargetConfig`, or a follower's
    :class:`~khepera_lab.rl.config.TaskConfig` (the env it trains on), or None (the defaults below);
    each keyword changes one setting (``GoToTargetEnv(reward="paper")``):

    | Argument               | Default         | Meaning                                                     |
    |------------------------|-----------------|-------------------------------------------------------------|
    | ``robot``              | ``KheperaIV()`` | the robot model; ``max_wheel_speed`` bounds the action      |
    | ``arena``              | ``Arena()``     | 4 × 3 m, walls around it                                    |
    | ``rewards``            | paper weights   | ``RewardWeights``: w_e, w_vd of R_f                          |
    | ``control_period``     | 0.05            | Ts (s), one step                                            |
    | ``substeps``           | 5               | physics substeps per step                                   |
    | ``max_episode_steps``  | 300             | truncation; None: never (the ``TimeLimit`` wrapper's job)   |
    | ``target_distance``    | (0.1, 1.2)      | start-to-target distance range (m)                          |
    | ``margin``             | 0.3             | starts and targets this far from the walls (m)              |
    | ``target_speed``       | 0.0             | fastest moving target (m/s); 0: targets stand still         |
    | ``moving_probability`` | 1.0             | share of episodes whose target moves                        |
    | ``features``           | ("e", "d")      | the observation's feature names                             |
    | ``extras``             | ()              | ``("ir",)`` adds the IR features                            |
    | ``avoidance``          | False           | the Braitenberg layer acts after the agent                  |
    | ``obstacle_probability`` | 0.0           | share of episodes with obstacles                            |
    | ``max_obstacles``      | 1               | the most obstacles in an episode                            |
    | ``reward``             | "shaped"        | "shaped", "paper" or "progress"                             |
    | ``distance_weight``    | 10.0            | shaped: -distance_weight·d                                  |
    | ``heading_fade``       | 0.05            | shaped: the heading term fades within this distance (m)     |
    | ``arrival_bonus``      | 2.0             | shaped: added per step within ``arrival_radius``            |
    | ``arrival_radius``     | 0.02            | (m)                                                         |
    | ``conflict_weight``    | 0.0             | shaped: -conflict_weight·(avoidance correction)             |
    | ``goal_bonus``         | 10.0            | progress: the reward of the arriving step                   |
    | ``step_cost``          | 0.0             | progress: subtracted every step (the ``-v2`` id's 0.25)      |
    | ``effort_cost``        | 0.0             | progress: times the mean squared wheel share (``-v3``: 0.25) |
    | ``arrival_tolerance``  | 0.05            | d below this is ``arrived`` (m)                             |
    | ``terminate_on_arrival`` | False         | terminate once arrived                                      |
    | ``action``             | "wheels"        | "wheels" (v_L, v_R in m/s) or "unicycle" (forward, turn)    |

    ## Version History
    * v0: the default reward is the shaped one; the paper's reward with ``reward="paper"``. Truncation
      by ``TimeLimit`` (300 steps) when made through ``gymnasium.make``.
    * v1: ``reward="progress"``, ``terminate_on_arrival=True`` (an episode ends, terminated, when d falls
      below 5 cm) and a 400-step time limit (20 s: a 1.2 m target behind the robot takes 13.7 s at full
      speed, too close to v0's 15 s). With v0, SB3 SAC's default hyperparameters reached 0 % to 100 % of
      the targets at 20k steps depending on the seed; see ``benchmarks/sb3_defaults.py``.
    * v2: v1 with ``step_cost=0.25``: every step costs a quarter of a full-speed step's progress, so the
      task is minimum-time. With v1's reward a robot circling or standing 5-7 cm from its target earns
      0 a step, nearly what finishing is worth to a learnt critic: SB3 SAC seed 0 reached 100 % at 8k-16k
      steps and fell back to 50 % at 20k, its late policy stopping 8.1 cm from every target it missed.
      Same observation, action, tolerance and time limit as v1. With v2, SB3 SAC's defaults reach 100 %
      of 50 targets at 20k steps for each of seeds 0-4; TD3's 34 % on average (its actor saturates).
    * v3: v2 with ``effort_cost=0.25``: each step also costs 0.25 times the mean squared wheel command
      as a share of the limit. v2's reward is linear in the action within a step, so a step's best
      action is a corner of the box; TD3's deterministic actor went there within 1k steps (seed 1:
      (+0.1, +0.1) m/s for every input), where its tanh saturates and no gradient brings it back. With
      the control cost the best action of a step is inside the box. Same observation, action,
      tolerance and time limit as v2. With v3, SB3's defaults at 20k steps over seeds 0-4: SAC
      100 % of 50 targets on average, TD3 75 % (58, 98, 98, 52, 68 %).
    * v4: v3 with ``action="unicycle"``: the action is (forward, turn) as shares of the wheel limit,
      ``Box(-1, 1, (2,))``. On v3 TD3 seed 3 (52 %) missed 24 of 50 targets one way: its actor output
      (+0.1, +0.1) m/s, full speed straight ahead, for targets behind it (e from -3.13 to -1.57 rad),
      and drove away into the wall. Full speed ahead is a corner of the wheel box, where both tanh
      outputs saturate and the difference of the wheels, the turn, has no gradient left; in v4 it is
      (1, 0), the turn free. Same reward (on the applied wheels), observation, tolerance and time limit
      as v3. With v4, SB3's defaults at 20k steps over seeds 0-4: SAC and TD3 100 % of 50 targets on
      every seed (TD3 on v3: 58, 98, 98, 52, 68 %).
    """

    metadata: dict[str, Any] = {"render_modes": []}  # noqa: RUF012  (Gymnasium's convention)

    def __init__(self, config: GoToTargetConfig | TaskConfig | None = None, **settings: Any) -> None:
        self.config = GoToTargetConfig.of(config, **settings)
        self.sampler = EpisodeSampler(self.config)
        self.observation_names = self.config.observation_names
        self.wheel_limit = self.config.robot.max_wheel_speed
        self._unicycle = self.config.action == "unicycle"
        bound = 1.0 if self._unicycle else self.wheel_limit
        self.action_space = spaces.Box(-bound, bound, shape=(2,), dtype=np.float32)
        arena = self.config.arena
        extent = Extent(math.hypot(arena.width, arena.height), self.config.robot.ir_range)
        low, high = observation_bounds(self.observation_names, extent)
        self.observation_space = spaces.Box(low, high, dtype=np.float32)
        self.simulation: Simulation | None = None
        self._agent = ActionController()
        self._ir = uses_ir(self.observation_names)
        self._shaping = self.config.shaping
        self._steps = 0
        self._d = 0.0
        self._target_velocity = (0.0, 0.0)
        self._target = (0.0, 0.0)

    @property
    def control_period(self) -> float:
        """Ts (s): the simulated time of one step."""
        return self.config.control_period

    @property
    def max_episode_steps(self) -> int | None:
        """The env's own truncation (None: none, a ``TimeLimit`` wrapper's job)."""
        return self.config.max_episode_steps

    def _observe(self) -> tuple[np.ndarray, float, float]:
        assert self.simulation is not None
        view = self.simulation.observe(ir=self._ir)
        d, e = view.errors.d[0], view.errors.e[0]
        ir = view.ir_distance[0] if view.ir_distance is not None else ()
        observation = np.asarray(feature_values(self.observation_names, Reading(e, d, 0.0, ir)), dtype=np.float32)
        return np.clip(observation, self.observation_space.low, self.observation_space.high), d, e

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        episode = self.sampler.sample(self.np_random)
        x, y, theta = episode.poses[0]
        robots = [RobotConfig(name="robot", role="leader", x=x, y=y, theta=theta)]
        self.simulation = Simulation(episode_scenario(self.config, episode, "go-to-target", robots))
        self._target = episode.target
        self._target_velocity = episode.target_velocity
        self._agent.reset()
        self.simulation.install_controller(0, self._agent)
        self._steps = 0
        observation, self._d, e = self._observe()
        info = {"d": self._d, "e": e, "arrived": self._d < self.config.arrival_tolerance, "conflict": 0.0}
        return observation, info

    def _move_target(self) -> None:
        assert self.simulation is not None
        vx, vy = self._target_velocity
        if vx == 0.0 and vy == 0.0:
            return
        half_w = self.config.arena.width / 2 - self.config.margin
        half_h = self.config.arena.height / 2 - self.config.margin
        tx, ty = self._target
        tx, ty = tx + vx * self.control_period, ty + vy * self.control_period
        if abs(tx) > half_w:
            vx, tx = -vx, math.copysign(half_w, tx)
        if abs(ty) > half_h:
            vy, ty = -vy, math.copysign(half_h, ty)
        self._target_velocity = (vx, vy)
        self._target = (tx, ty)
        self.simulation.submit(SetTarget(tx, ty))

    def shaped_reward(
        self, e: float, d: float, previous_d: float, conflict: float, effort: float = 0.0
    ) -> float:
        """The reward of one step (see the class docstring); the paper's R_f when ``reward="paper"``.
        ``effort``: the step's mean squared wheel command as a share of the limit (``progress`` only)."""
        if self.config.reward == "progress":
            return progress_reward(d, previous_d, self.wheel_limit * self.control_period, self.config, effort)
        weights = self.config.rewards
        paper = follower_reward(e, (d - previous_d) / self.control_period, weights)
        return shaped_reward(paper, e, d, conflict, self._shaping, weights.follower_e)

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        if self.simulation is None:
            raise RuntimeError("call reset() before step()")
        wheels = (unicycle_action if self._unicycle else wheel_action)(action, self.wheel_limit)
        self._agent.action = wheels
        self._move_target()
        frame = self.simulation.step()
        applied = frame.wheel_speeds[0]
        conflict = abs(float(applied[0]) - wheels[0]) + abs(float(applied[1]) - wheels[1])
        self._steps += 1
        previous = self._d
        observation, self._d, e = self._observe()
        effort = 0.5 * ((wheels[0] / self.wheel_limit) ** 2 + (wheels[1] / self.wheel_limit) ** 2)
        reward = self.shaped_reward(e, self._d, previous, conflict, effort)
        arrived = self._d < self.config.arrival_tolerance
        terminated = self.config.terminate_on_arrival and arrived
        limit = self.config.max_episode_steps
        truncated = limit is not None and self._steps >= limit
        info = {"d": self._d, "e": e, "arrived": arrived, "conflict": conflict}
        return observation, float(reward), terminated, truncated, info
