"""Pieces both environments share: the controller that applies the agent's action, and action checking.

(The observation's vocabulary is :mod:`khepera_lab.controllers.features`; the episodes' sampling is
:mod:`khepera_lab.rl.episodes`; the settings are :mod:`khepera_lab.rl.config`.)
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from khepera_lab.controllers.base import ExternalWheels
from khepera_lab.controllers.ddpg import unicycle_wheels
from khepera_lab.controllers.features import IR_EXTRA

__all__ = ["IR_EXTRA", "ActionController", "unicycle_action", "wheel_action"]


class ActionController(ExternalWheels):
    """A controller whose wheel speeds are whatever the environment last set: the agent's action."""

    name = "agent"


def _action_pair(action: Sequence[float], shape_name: str, values_name: str) -> np.ndarray:
    """The action as two finite floats; a wrong shape or a NaN is an error, not a crash later."""
    values = np.asarray(action, dtype=np.float64).reshape(-1)
    if values.shape != (2,):
        raise ValueError(f"an action is {shape_name}, got shape {np.shape(action)}")
    if not np.all(np.isfinite(values)):
        raise ValueError(f"action must be finite {values_name}, got {values.tolist()}")
    return values


def wheel_action(action: Sequence[float], limit: float) -> tuple[float, float]:
    """The action as wheel speeds, clipped to the wheel limit; a NaN action is an error, not a crash later."""
    clipped = np.clip(_action_pair(action, "(v_left, v_right)", "wheel speeds"), -limit, limit)
    return float(clipped[0]), float(clipped[1])


def unicycle_action(action: Sequence[float], limit: float) -> tuple[float, float]:
    """A (forward, turn) action, each a share of the wheel limit in [-1, 1], as wheel speeds (m/s).

    v_L = limit·(forward - turn), v_R = limit·(forward + turn), both scaled down together when one
    would pass the limit, so the path's curvature is the one asked for. Full speed straight ahead is
    (1, 0): one component at its bound, the turn free, unlike (v_L, v_R) = (limit, limit), where a
    tanh-squashed actor has both outputs saturated and no gradient left to turn with.
    """
    values = _action_pair(action, "(forward, turn)", "(forward, turn) shares")
    left, right = (limit * unicycle_wheels(values)).tolist()
    return left, right
