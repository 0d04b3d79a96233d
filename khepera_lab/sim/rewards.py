"""The paper's rewards (§3.1-3.2, SPEC §5), recorded every step for every controller.

    follower:  R_f[k+1] = -w_e·e_f[k]² - w_vd·v_df[k]
    leader:    R_l[k+1] = -w_e·e_l[k]² - w_vd·v_dl[k] - w_ds·d_s[k]²   (the d_s term only when cooperative)

with v_d[k] = (d[k] - d[k-1]) / Ts the rate of change of the distance error.
"""

from __future__ import annotations

from collections.abc import Sequence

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
