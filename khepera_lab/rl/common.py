"""Pieces both environments share: the controller that applies the agent's action, and action checking.

(The observation's vocabulary is :mod:`khepera_lab.controllers.features`; the episodes' sampling is
:mod:`khepera_lab.rl.episodes`; the settings are :mod:`khepera_lab.rl.config`.)
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from khepera_lab.controllers import Observation
from khepera_lab.controllers.features import IR_EXTRA

__all__ = ["IR_EXTRA", "ActionController", "wheel_action"]


class ActionController:
    """A controller whose wheel speeds are whatever the environment last set: the agent's action."""

    name = "agent"

    def __init__(self) -> None:
        self.action = (0.0, 0.0)

    def wheel_speeds(self, observation: Observation) -> tuple[float, float]:
        return self.action

    def reset(self) -> None:
        self.action = (0.0, 0.0)


def wheel_action(action: Sequence[float], limit: float) -> tuple[float, float]:
    """The action as wheel speeds, clipped to the wheel limit; a NaN action is an error, not a crash later."""
    values = np.asarray(action, dtype=np.float64).reshape(-1)
    if values.shape != (2,):
        raise ValueError(f"an action is (v_left, v_right), got shape {np.shape(action)}")
    if not np.all(np.isfinite(values)):
        raise ValueError(f"action must be finite wheel speeds, got {values.tolist()}")
    clipped = np.clip(values, -limit, limit)
    return float(clipped[0]), float(clipped[1])
