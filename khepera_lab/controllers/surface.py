"""Control surfaces (paper Fig. 18-19): a controller's wheel speeds sampled over an (e, d) grid.

A two-input controller (heading error e, distance d) is a pair of surfaces v_L(e, d) and v_R(e, d); their
shape shows at a glance how sharply the law reacts. Saturation at the wheel limit is applied, as on the
robot, and the Braitenberg layer is not (it reacts to IR readings, not to (e, d)).

This module samples and writes the numbers (CSV); :func:`khepera_lab.experiments.plotting.plot_control_surface`
draws them for files and the lab's ``app/surface_view.py`` draws them in 3D beside the arena.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from khepera_lab.controllers import Controller, Observation, make_controller
from khepera_lab.model.robot import KheperaIV, saturate_wheels
from khepera_lab.model.scenario import DDPGControllerConfig, VillelaControllerConfig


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


def controller_by_name(name: str, robot: KheperaIV, *, cooperative: bool = False) -> Controller:
    """``villela``, ``ddpg`` (the shipped follower, or the shipped leader when ``cooperative``), or a
    DDPG policy name/checkpoint path."""
    if name == "villela":
        return make_controller(VillelaControllerConfig(), robot)
    if name == "ddpg":
        config = DDPGControllerConfig(cooperative_policy="leader" if cooperative else None)
    elif cooperative:
        config = DDPGControllerConfig(cooperative_policy=name)
    else:
        config = DDPGControllerConfig(policy=name, cooperative_policy=None)
    return make_controller(config, robot)


def write_surface_csv(surface: ControlSurface, path: str | Path) -> Path:
    """One row per grid point: e (rad), d (m), v_left, v_right (m/s)."""
    path = Path(path)
    with open(path, "w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(["e", "d", "v_left", "v_right"])
        for i, d in enumerate(surface.d):
            for j, e in enumerate(surface.e):
                writer.writerow(
                    [f"{e:.6f}", f"{d:.6f}", f"{surface.v_left[i, j]:.6f}", f"{surface.v_right[i, j]:.6f}"]
                )
    return path
