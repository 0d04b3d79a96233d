"""Pieces every environment shares: the action controller, action checking, obstacle placement, IR."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from khepera_lab.controllers import Observation
from khepera_lab.scenario import CylinderObstacle

IR_EXTRA = "ir"
"""Name of the optional extra observation: the 8 IR distances, divided by the sensing range."""


class ActionController:
    """A controller whose wheel speeds are whatever the environment last set: the agent's action."""

    name = "agent"

    def __init__(self) -> None:
        self.action = (0.0, 0.0)

    def wheel_speeds(self, observation: Observation) -> tuple[float, float]:
        return self.action

    def reset(self) -> None:
        self.action = (0.0, 0.0)


def check_extras(extras: Sequence[str]) -> tuple[str, ...]:
    """The extra observations asked for, refused by name when unknown."""
    unknown = [x for x in extras if x != IR_EXTRA]
    if unknown:
        raise ValueError(f"unknown observation extras {unknown} (known: '{IR_EXTRA}')")
    return tuple(extras)


def wheel_action(action: Sequence[float], limit: float) -> tuple[float, float]:
    """The action as wheel speeds, clipped to the wheel limit; a NaN action is an error, not a crash later."""
    values = np.asarray(action, dtype=np.float64).reshape(-1)
    if values.shape != (2,):
        raise ValueError(f"an action is (v_left, v_right), got shape {np.shape(action)}")
    if not np.all(np.isfinite(values)):
        raise ValueError(f"action must be finite wheel speeds, got {values.tolist()}")
    clipped = np.clip(values, -limit, limit)
    return float(clipped[0]), float(clipped[1])


def obstacle_on_the_way(
    rng: np.random.Generator,
    start: tuple[float, float],
    goal: tuple[float, float],
    keep_clear: Sequence[tuple[float, float]],
    clearance: float,
) -> CylinderObstacle | None:
    """A cylinder part-way along start -> goal, a little off the line, that leaves every point of
    ``keep_clear`` at least ``clearance`` plus its radius away; None if no such place was found."""
    for _ in range(20):
        fraction, offset = rng.uniform(0.3, 0.7), rng.normal(0.0, 0.05)
        radius = rng.uniform(0.04, 0.1)
        dx, dy = goal[0] - start[0], goal[1] - start[1]
        length = math.hypot(dx, dy)
        if length < 1e-6:
            return None
        x = start[0] + fraction * dx - offset * dy / length
        y = start[1] + fraction * dy + offset * dx / length
        if all(math.dist((x, y), p) >= radius + clearance for p in keep_clear):
            return CylinderObstacle(name="obstacle", x=float(x), y=float(y), radius=float(radius))
    return None


def ir_observation(ir_distance: np.ndarray, index: int, sensing_range: float) -> np.ndarray:
    """Robot ``index``'s 8 IR distances divided by the sensing range, capped at 1."""
    return np.minimum(ir_distance[index] / sensing_range, 1.0)
