"""Gymnasium ids for the environments, so that ``gymnasium.make(...)``-based scripts find them.

Registered when ``khepera_lab.rl`` is imported; the entry points are strings, so the environments (and
pettingzoo) are imported only when an environment is made.
"""

from __future__ import annotations

import gymnasium

GO_TO_TARGET_ID = "KheperaGoToTarget-v0"
COOPERATIVE_LEADER_ID = "KheperaCooperativeLeader-v0"


def register_environments() -> None:
    """Register the Gymnasium ids (idempotent)."""
    registry = gymnasium.envs.registration.registry
    if GO_TO_TARGET_ID not in registry:
        gymnasium.register(id=GO_TO_TARGET_ID, entry_point="khepera_lab.rl.go_to_target:GoToTargetEnv")
    if COOPERATIVE_LEADER_ID not in registry:
        gymnasium.register(
            id=COOPERATIVE_LEADER_ID, entry_point="khepera_lab.rl.formation_env:CooperativeLeaderEnv"
        )
