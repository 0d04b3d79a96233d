"""Writing control surfaces (paper Fig. 18-19) as PNG (two 3D surfaces, v_L and v_R over (e, d)) or CSV.

Sampling is :func:`khepera_lab.surface.control_surface`; this module only builds the controller a name
stands for and writes files. No torch: surfaces of the shipped DDPG policies use the numpy actor.
"""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

from khepera_lab.controllers import Controller, make_controller
from khepera_lab.robot import KheperaIV
from khepera_lab.scenario import DDPGControllerConfig, VillelaControllerConfig
from khepera_lab.surface import ControlSurface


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


def write_surface_png(
    surface: ControlSurface, path: str | Path, title: str | None = None, wheel_limit: float | None = None
) -> Path:
    """v_L(e, d) and v_R(e, d) as two 3D surfaces side by side, on the same colour and z scale
    (± ``wheel_limit`` when given, so that surfaces of different controllers compare at a glance)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path = Path(path)
    e_grid, d_grid = np.meshgrid(surface.e, surface.d)
    largest = max(float(np.abs(surface.v_left).max()), float(np.abs(surface.v_right).max()), 1e-9)
    limit = wheel_limit or largest
    fig = plt.figure(figsize=(11, 4.6), dpi=110)
    for k, (values, label) in enumerate(((surface.v_left, "v_L"), (surface.v_right, "v_R"))):
        ax = fig.add_subplot(1, 2, k + 1, projection="3d")
        ax.plot_surface(
            e_grid, d_grid, values, cmap="viridis", vmin=-limit, vmax=limit, linewidth=0, antialiased=True
        )
        ax.set_xlabel("e (rad)")
        ax.set_ylabel("d (m)")
        ax.set_zlabel(f"{label} (m/s)")
        ax.set_zlim(-limit, limit)
        ax.set_title(label)
        ax.view_init(elev=28, azim=-125)
    fig.suptitle(title or f"control surface: {surface.controller}")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def write_surface(
    surface: ControlSurface, path: str | Path, title: str | None = None, wheel_limit: float | None = None
) -> Path:
    """PNG or CSV by the file's suffix."""
    suffix = Path(path).suffix.lower()
    if suffix == ".png":
        return write_surface_png(surface, path, title, wheel_limit)
    if suffix == ".csv":
        return write_surface_csv(surface, path)
    raise ValueError(f"{path}: a control surface is written as .png or .csv, not {suffix or 'no suffix'!r}")
