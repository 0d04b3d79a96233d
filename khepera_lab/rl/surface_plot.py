"""Writing control surfaces (paper Fig. 18-19) as PNG (two 3D surfaces, v_L and v_R over (e, d)) or CSV.

Sampling is :func:`khepera_lab.surface.control_surface`; this module only builds the controller a name
stands for and writes files. No torch: surfaces of the shipped DDPG policies use the numpy actor.
"""

from __future__ import annotations

import csv
from pathlib import Path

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
    from khepera_lab.plotting import plot_control_surface, save_figure

    return save_figure(plot_control_surface(surface, title=title or "", z_limit=wheel_limit), path)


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
