"""Pieces every environment shares: the action controller, action checking, obstacle placement, IR."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from khepera_lab.controllers import Observation
from khepera_lab.model.scenario import CylinderObstacle

IR_EXTRA = "ir"
"""Name of the optional extra observation: the 8 IR distances (m)."""
IR_FEATURES = tuple(f"ir_{k}" for k in range(8))
FEATURES = ("e", "d", "d_fine", "d_s", *IR_FEATURES)
"""Observation entries by name; the same names a policy checkpoint lists as its inputs."""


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


def check_features(features: Sequence[str], extras: Sequence[str], *, cooperative: bool) -> tuple[str, ...]:
    """The observation's entries: ``features`` (starting with e, d), plus the IR ones if ``extras``
    asks for them; d_s only for a cooperative leader."""
    names = list(features)
    if IR_EXTRA in check_extras(extras):
        names += [name for name in IR_FEATURES if name not in names]
    unknown = [name for name in names if name not in FEATURES]
    if unknown or names[:2] != ["e", "d"] or len(set(names)) != len(names):
        raise ValueError(
            f"features must start with e, d and name each of {FEATURES} at most once, got {names}"
        )
    if "d_s" in names and not cooperative:
        raise ValueError("only a cooperative leader observes d_s")
    return tuple(names)


def feature_bounds(names: Sequence[str], diagonal: float, ir_range: float) -> tuple[np.ndarray, np.ndarray]:
    """(low, high) of each named entry, as float32 arrays for a Box space."""
    low, high = [], []
    for name in names:
        if name == "e":
            low.append(-math.pi)
            high.append(math.pi)
        elif name == "d_s":
            low.append(0.0)
            high.append(8 * diagonal)
        elif name.startswith("ir_"):
            low.append(0.0)
            high.append(ir_range)
        else:
            low.append(0.0)
            high.append(diagonal)
    return np.array(low, dtype=np.float32), np.array(high, dtype=np.float32)


def feature_values(names: Sequence[str], e: float, d: float, d_s: float, ir: Sequence[float]) -> list[float]:
    """The named entries' values (the same order :func:`khepera_lab.controllers.ddpg.input_values` uses)."""
    values = []
    for name in names:
        if name == "e":
            values.append(e)
        elif name in ("d", "d_fine"):
            values.append(d)
        elif name == "d_s":
            values.append(d_s)
        else:
            values.append(float(ir[int(name[3:])]))
    return values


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
