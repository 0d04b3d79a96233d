"""Gymnasium ids for the environments, so that ``gymnasium.make(...)``-based scripts find them.

Registered when ``khepera_lab.rl`` is imported; the entry points are strings, so the environments (and
pettingzoo) are imported only when an environment is made.

As Gymnasium's own environments are, each id is registered with its ``max_episode_steps`` (the envs'
defaults: 300 and 600), so Gymnasium's ``TimeLimit`` wrapper truncates the episodes and
``gymnasium.make(id, max_episode_steps=N)`` truncates at N; the environment itself is made with
``max_episode_steps=None`` (no truncation of its own). Built directly (``GoToTargetEnv()``) or by the
trainer, an environment truncates by itself, at its ``max_episode_steps``.
"""

from __future__ import annotations

import gymnasium

GO_TO_TARGET_ID = "KheperaGoToTarget-v0"
COOPERATIVE_LEADER_ID = "KheperaCooperativeLeader-v0"
GO_TO_TARGET_V1_ID = "KheperaGoToTarget-v1"
GO_TO_TARGET_STEPS = 300
GO_TO_TARGET_V1_STEPS = 400
GO_TO_TARGET_V2_ID = "KheperaGoToTarget-v2"
GO_TO_TARGET_V2_STEP_COST = 0.25
GO_TO_TARGET_V3_ID = "KheperaGoToTarget-v3"
GO_TO_TARGET_V3_EFFORT_COST = 0.25
COOPERATIVE_LEADER_STEPS = 600


def register_environments() -> None:
    """Register the Gymnasium ids (idempotent)."""
    registry = gymnasium.envs.registration.registry
    if GO_TO_TARGET_ID not in registry:
        gymnasium.register(
            id=GO_TO_TARGET_ID,
            entry_point="khepera_lab.rl.go_to_target:GoToTargetEnv",
            max_episode_steps=GO_TO_TARGET_STEPS,
            kwargs={"max_episode_steps": None},
        )
    if GO_TO_TARGET_V1_ID not in registry:
        gymnasium.register(
            id=GO_TO_TARGET_V1_ID,
            entry_point="khepera_lab.rl.go_to_target:GoToTargetEnv",
            max_episode_steps=GO_TO_TARGET_V1_STEPS,
            kwargs={"max_episode_steps": None, "reward": "progress", "terminate_on_arrival": True},
        )
    if GO_TO_TARGET_V2_ID not in registry:
        gymnasium.register(
            id=GO_TO_TARGET_V2_ID,
            entry_point="khepera_lab.rl.go_to_target:GoToTargetEnv",
            max_episode_steps=GO_TO_TARGET_V1_STEPS,
            kwargs={
                "max_episode_steps": None,
                "reward": "progress",
                "terminate_on_arrival": True,
                "step_cost": GO_TO_TARGET_V2_STEP_COST,
            },
        )
    if GO_TO_TARGET_V3_ID not in registry:
        gymnasium.register(
            id=GO_TO_TARGET_V3_ID,
            entry_point="khepera_lab.rl.go_to_target:GoToTargetEnv",
            max_episode_steps=GO_TO_TARGET_V1_STEPS,
            kwargs={
                "max_episode_steps": None,
                "reward": "progress",
                "terminate_on_arrival": True,
                "step_cost": GO_TO_TARGET_V2_STEP_COST,
                "effort_cost": GO_TO_TARGET_V3_EFFORT_COST,
            },
        )
    if COOPERATIVE_LEADER_ID not in registry:
        gymnasium.register(
            id=COOPERATIVE_LEADER_ID,
            entry_point="khepera_lab.rl.formation_env:CooperativeLeaderEnv",
            max_episode_steps=COOPERATIVE_LEADER_STEPS,
            kwargs={"max_episode_steps": None},
        )
