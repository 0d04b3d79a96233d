"""Reinforcement learning: Gymnasium and PettingZoo environments over the Simulation, DDPG, training and
sweeps.

Importing this package registers the Gymnasium ids ``KheperaGoToTarget-v0`` and
``KheperaCooperativeLeader-v0`` (``gymnasium.make("khepera_lab.rl:KheperaGoToTarget-v0")`` imports it on
demand); the environments themselves, pettingzoo and torch load only when used.
"""

from khepera_lab.rl.registration import COOPERATIVE_LEADER_ID, GO_TO_TARGET_ID, register_environments

register_environments()

__all__ = ["COOPERATIVE_LEADER_ID", "GO_TO_TARGET_ID", "register_environments"]
