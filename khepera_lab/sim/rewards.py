"""The paper's rewards (§3.1-3.2, SPEC §5), recorded every step for every controller, and the shaped
reward the environments train with.

    follower:  R_f[k+1] = -w_e·e_f[k]² - w_vd·v_df[k]
    leader:    R_l[k+1] = -w_e·e_l[k]² - w_vd·v_dl[k] - w_ds·d_s[k]²   (the d_s term only when cooperative)

with v_d[k] = (d[k] - d[k-1]) / Ts the rate of change of the distance error.

The shaped reward (:func:`shaped_reward`) is the paper's plus the terms of :class:`RewardShaping`, the
same for every robot of every environment; with every term at zero it is the paper's reward exactly.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import TypeVar

import numpy as np

from khepera_lab.model.scenario import RewardWeights


def follower_reward(e: float, v_d: float, weights: RewardWeights) -> float:
    return -weights.follower_e * e * e - weights.follower_vd * v_d


def leader_reward(e: float, v_d: float, d_s: float, cooperative: bool, weights: RewardWeights) -> float:
    reward = -weights.leader_e * e * e - weights.leader_vd * v_d
    if cooperative:
        reward -= weights.leader_ds * d_s * d_s
    return reward


def step_rewards(
    e: Sequence[float],
    d: Sequence[float],
    previous_d: Sequence[float],
    d_s: float,
    cooperative: bool,
    weights: RewardWeights,
    control_period: float,
) -> list[float]:
    """R_l for robot 0 (the leader) and R_f for every follower, v_d from two consecutive distances."""
    rewards = [leader_reward(e[0], (d[0] - previous_d[0]) / control_period, d_s, cooperative, weights)]
    rewards.extend(
        follower_reward(e[i], (d[i] - previous_d[i]) / control_period, weights) for i in range(1, len(d))
    )
    return rewards


def step_rewards_batch(
    e: np.ndarray,
    d: np.ndarray,
    previous_d: np.ndarray,
    d_s: np.ndarray,
    cooperative: bool,
    weights: RewardWeights,
    control_period: float,
) -> np.ndarray:
    """:func:`step_rewards` for a batch of worlds, with the same reward functions: ``e``, ``d`` and
    ``previous_d`` (worlds, robots), ``d_s`` (worlds); returns (worlds, robots), the leader first."""
    v_d = (d - previous_d) / control_period
    rewards = np.empty_like(d)
    rewards[:, 0] = leader_reward(e[:, 0], v_d[:, 0], d_s, cooperative, weights)
    rewards[:, 1:] = follower_reward(e[:, 1:], v_d[:, 1:], weights)
    return rewards


@dataclass(frozen=True)
class RewardShaping:
    """The terms added to the paper's reward so that a learner drives all the way to its target (the
    paper's reward alone makes it stop short: see ``assets/policies/README.md``). All zero: the paper's."""

    distance_weight: float = 0.0
    """-distance_weight·d, the IAE integrand."""
    heading_fade: float = 0.0
    """The heading term fades within this distance of the target (m), where the heading error is
    ill-defined: -w_e·g(d)·e² with g(d) = min(1, d/heading_fade); 0 keeps it whole."""
    arrival_bonus: float = 0.0
    """Added per step within ``arrival_radius`` of the target."""
    arrival_radius: float = 0.02
    conflict_weight: float = 0.0
    """-conflict_weight·(the wheel-speed change the Braitenberg layer made, m/s summed over both wheels):
    a policy learns to move so that the layer need not fight it."""
    d_s_weight: float = 0.0
    """A cooperative leader's -d_s_weight·d_s, beside the paper's -w_ds·d_s²."""
    wait_weight: float = 0.0
    """A cooperative leader's -wait_weight·d_s·max(0, v/v_max), v its commanded forward speed: driving on
    while the formation is apart costs in the step it happens. The paper's -w_ds·d_s² charges it only
    through d_s's later rise, a credit that the critic has to carry over many steps and that, in the
    recipe's episodes, d_s's fall towards an episode's end (followers catching up as the leader slows near
    its target) confounds."""


Value = TypeVar("Value", float, np.ndarray)


def shaped_reward(
    paper: Value,
    e: Value,
    d: Value,
    conflict: Value,
    shaping: RewardShaping,
    heading_weight: Value | float,
    d_s: Value | float = 0.0,
    speed: Value | float = 0.0,
) -> Value:
    """The shaped reward of one step, for one robot (floats) or several (arrays, one entry a robot):

        R = paper + w_e·(1 - g(d))·e² - distance_weight·d - conflict_weight·conflict - d_s_weight·d_s
            - wait_weight·d_s·max(0, speed) + arrival_bonus·[d < arrival_radius]

    ``paper`` is the robot's paper reward (:func:`follower_reward`, :func:`leader_reward`), whose heading
    term is -w_e·e² with w_e = ``heading_weight``: the second term gives back the share of it that fades
    near the target, leaving -w_e·g(d)·e². ``d_s`` is what a cooperative leader is shown (0 for everyone
    else), ``speed`` its commanded forward speed over the wheel limit (only the wait term reads it).
    Every term at zero (``RewardShaping()``) leaves ``paper`` as it is."""
    reward = paper
    if shaping.heading_fade > 0:
        reward = reward + heading_weight * (1.0 - np.minimum(1.0, d / shaping.heading_fade)) * e * e
    reward = reward - (shaping.distance_weight * d + shaping.conflict_weight * conflict + shaping.d_s_weight * d_s)
    if shaping.wait_weight > 0:
        reward = reward - shaping.wait_weight * d_s * np.maximum(speed, 0.0)
    return reward + shaping.arrival_bonus * (d < shaping.arrival_radius)
