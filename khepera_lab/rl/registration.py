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

from collections.abc import Callable
from typing import Any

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
GO_TO_TARGET_V4_ID = "KheperaGoToTarget-v4"
COOPERATIVE_LEADER_STEPS = 600


_GO_TO_TARGET = "khepera_lab.rl.go_to_target:GoToTargetEnv"
_LEADER = "khepera_lab.rl.formation_env:CooperativeLeaderEnv"
_PROGRESS = {"reward": "progress", "terminate_on_arrival": True}
_V2 = {**_PROGRESS, "step_cost": GO_TO_TARGET_V2_STEP_COST}
_V3 = {**_V2, "effort_cost": GO_TO_TARGET_V3_EFFORT_COST}
_V4 = {**_V3, "action": "unicycle"}
_ENVIRONMENTS: tuple[tuple[str, str, int, dict], ...] = (
    (GO_TO_TARGET_ID, _GO_TO_TARGET, GO_TO_TARGET_STEPS, {}),
    (GO_TO_TARGET_V1_ID, _GO_TO_TARGET, GO_TO_TARGET_V1_STEPS, _PROGRESS),
    (GO_TO_TARGET_V2_ID, _GO_TO_TARGET, GO_TO_TARGET_V1_STEPS, _V2),
    (GO_TO_TARGET_V3_ID, _GO_TO_TARGET, GO_TO_TARGET_V1_STEPS, _V3),
    (GO_TO_TARGET_V4_ID, _GO_TO_TARGET, GO_TO_TARGET_V1_STEPS, _V4),
    (COOPERATIVE_LEADER_ID, _LEADER, COOPERATIVE_LEADER_STEPS, {}),
)
"""(id, entry point, the ``TimeLimit`` length, the settings the id fixes); each env itself is made with
``max_episode_steps=None``, the wrapper truncates."""


def _vector_creator(kind: str, steps: int) -> Callable[..., Any]:
    """An id's ``vector_entry_point``: the batched env ``kind`` of :mod:`khepera_lab.rl.vector`, which
    truncates at the id's time limit (``gymnasium.make_vec(id, max_episode_steps=N)``: at N)."""

    def create(num_envs: int = 1, max_episode_steps: int | None = None, **settings: Any) -> Any:
        from khepera_lab.rl import vector

        return getattr(vector, kind)(num_envs, max_episode_steps=max_episode_steps or steps, **settings)

    return create


_VECTOR_ENVS = {_GO_TO_TARGET: "GoToTargetVectorEnv", _LEADER: "CooperativeLeaderVectorEnv"}


def register_environments() -> None:
    """Register the Gymnasium ids (idempotent). Each also has a vector entry point
    (``gymnasium.make_vec(id, num_envs=N)``: N sub-environments in one batched world)."""
    registry = gymnasium.envs.registration.registry
    for env_id, entry_point, steps, settings in _ENVIRONMENTS:
        if env_id not in registry:
            gymnasium.register(
                id=env_id,
                entry_point=entry_point,
                vector_entry_point=_vector_creator(_VECTOR_ENVS[entry_point], steps),
                max_episode_steps=steps,
                kwargs={"max_episode_steps": None, **settings},
            )
