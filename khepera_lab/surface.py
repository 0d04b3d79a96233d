"""Control surfaces (paper Fig. 18-19): a controller's wheel speeds sampled over an (e, d) grid.

A two-input controller (heading error e, distance d) is a pair of surfaces v_L(e, d) and v_R(e, d); their
shape shows at a glance how sharply the law reacts. Saturation at the wheel limit is applied, as on the
robot, and the Braitenberg layer is not (it reacts to IR readings, not to (e, d)).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from khepera_lab.controllers import Controller, Observation
from khepera_lab.robot import saturate_wheels


@dataclass(frozen=True)
class ControlSurface:
    """``v_left[i, j]`` and ``v_right[i, j]`` are the wheel speeds at ``e[j]``, ``d[i]``."""

    controller: str
    e: np.ndarray
    d: np.ndarray
    v_left: np.ndarray
    v_right: np.ndarray


def control_surface(
    controller: Controller,
    *,
    wheel_limit: float,
    e_range: tuple[float, float] = (-math.pi, math.pi),
    d_range: tuple[float, float] = (0.0, 1.0),
    resolution: tuple[int, int] = (61, 41),
    d_s: float = 0.0,
) -> ControlSurface:
    """Sample ``controller`` on a grid of ``resolution`` = (points in e, points in d)."""
    n_e, n_d = resolution
    if n_e < 2 or n_d < 2:
        raise ValueError("a control surface needs at least 2 points along each axis")
    e_values = np.linspace(*e_range, n_e)
    d_values = np.linspace(*d_range, n_d)
    v_left = np.empty((n_d, n_e))
    v_right = np.empty((n_d, n_e))
    for i, d in enumerate(d_values):
        for j, e in enumerate(e_values):
            observation = Observation(d=float(d), e=float(e), d_s=d_s, cooperative=d_s > 0)
            left, right = controller.wheel_speeds(observation)
            v_left[i, j], v_right[i, j] = saturate_wheels(float(left), float(right), wheel_limit)
    return ControlSurface(getattr(controller, "name", "controller"), e_values, d_values, v_left, v_right)
