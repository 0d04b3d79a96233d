"""Figures like the paper's, with matplotlib (Agg backend, no display needed).

* :func:`plot_trajectories`: position histories with time labels and initial-heading arrows (Fig. 8, 11,
  15, 20, 21), optionally a second run dashed on top (Fig. 21).
* :func:`plot_rewards`: rewards against time, one panel per robot (Fig. 9, 12, 16).
* :func:`plot_wheel_speeds`: the leader's wheel speeds against time (Fig. 10, 13, 17).
* :func:`plot_control_surface`: v_L and v_R over (e, d) with a robot's path on them (Fig. 18, 19).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.figure import Figure

from khepera_lab.controllers.surface import ControlSurface
from khepera_lab.model.scenario import BoxObstacle, Scenario
from khepera_lab.sim.frame import Frame

# The paper's colours: leader orange, follower 1 blue, follower 2 green.
ROLE_COLOURS = ["tab:orange", "tab:blue", "tab:green", "tab:red", "tab:purple", "tab:brown", "tab:pink"]


def robot_colour(index: int) -> str:
    return ROLE_COLOURS[index % len(ROLE_COLOURS)]


def _times(frames: Sequence[Frame]) -> np.ndarray:
    return np.array([f.time for f in frames])


def plot_trajectories(
    scenario: Scenario,
    frames: Sequence[Frame],
    *,
    title: str = "",
    overlay: Sequence[Frame] | None = None,
    overlay_label: str = "",
    label: str = "",
    time_mark_every: float = 5.0,
) -> Figure:
    """Position histories: a line per robot, its time every ``time_mark_every`` seconds, an arrow for
    its initial heading, the target as a cross, obstacles in light brown."""
    figure, axes = plt.subplots(figsize=(8, 6), layout="constrained")
    for obstacle in frames[-1].obstacles if frames else scenario.obstacles:
        if isinstance(obstacle, BoxObstacle):
            patch = plt.Rectangle(
                (obstacle.x - obstacle.width / 2, obstacle.y - obstacle.height / 2),
                obstacle.width,
                obstacle.height,
                angle=np.degrees(obstacle.angle),
                rotation_point="center",
                color="burlywood",
                zorder=1,
            )
        else:
            patch = plt.Circle((obstacle.x, obstacle.y), obstacle.radius, color="burlywood", zorder=1)
        axes.add_patch(patch)
    runs = [(frames, "-", label)]
    if overlay is not None:
        runs.append((overlay, "--", overlay_label))
    for run_frames, style, run_label in runs:
        poses = np.array([f.poses for f in run_frames])  # T×N×3
        times = _times(run_frames)
        marks = np.flatnonzero(np.diff(np.floor(times / time_mark_every), prepend=-1) > 0)
        for i, name in enumerate(run_frames[0].names):
            colour = robot_colour(i)
            text = f"{name} ({run_label})" if run_label else name
            axes.plot(poses[:, i, 0], poses[:, i, 1], style, color=colour, label=text, zorder=2)
            last_mark = None
            for k in marks:
                point = poses[k, i, :2]
                if last_mark is not None and np.hypot(*(point - last_mark)) < 0.05:
                    continue  # a robot standing still would stack its labels on one spot
                last_mark = point
                axes.annotate(
                    f"{times[k]:.0f}",
                    poses[k, i, :2],
                    fontsize=7,
                    color=colour,
                    xytext=(3, 3),
                    textcoords="offset points",
                )
                axes.plot(*poses[k, i, :2], ".", color=colour, markersize=3)
            if style == "-":
                x, y, theta = poses[0, i]
                tip = (x + 0.12 * np.cos(theta), y + 0.12 * np.sin(theta))
                axes.plot([x, tip[0]], [y, tip[1]], alpha=0.0)  # keeps the arrow inside the axes' limits
                axes.annotate("", xy=tip, xytext=(x, y), arrowprops={"arrowstyle": "->", "color": "black", "lw": 1.2})
    target = frames[-1].goal
    axes.plot(*target, "x", color="blue", markersize=12, markeredgewidth=2, label="target")
    axes.set_xlabel("x (m)")
    axes.set_ylabel("y (m)")
    axes.set_aspect("equal", adjustable="datalim")
    axes.grid(alpha=0.3)
    axes.legend(fontsize=8, loc="best")
    axes.set_title(title or f"{scenario.name}: position history (numbers: elapsed time in s)")
    return figure


def plot_rewards(frames: Sequence[Frame], *, title: str = "") -> Figure:
    """Rewards against time, one panel per robot (leader on top)."""
    names = frames[0].names
    figure, axes = plt.subplots(
        len(names), 1, figsize=(8, 2.2 * len(names)), sharex=True, layout="constrained", squeeze=False
    )
    times = _times(frames)
    rewards = np.array([f.rewards for f in frames])
    for i, name in enumerate(names):
        ax = axes[i, 0]
        ax.plot(times, rewards[:, i], color=robot_colour(i), label=f"{name} ({frames[0].roles[i]})")
        ax.set_ylabel("reward")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, loc="lower right")
    axes[-1, 0].set_xlabel("time (s)")
    figure.suptitle(title or "rewards (R_l for the leader, R_f for followers)")
    return figure


def plot_wheel_speeds(frames: Sequence[Frame], robot: int = 0, *, title: str = "") -> Figure:
    """One robot's left and right wheel speeds against time."""
    figure, axes = plt.subplots(figsize=(8, 3.2), layout="constrained")
    times = _times(frames)
    speeds = np.array([f.wheel_speeds[robot] for f in frames])
    axes.plot(times, speeds[:, 0], label="v_L (left)", color="tab:red")
    axes.plot(times, speeds[:, 1], label="v_R (right)", color="tab:blue", linestyle="--")
    axes.set_xlabel("time (s)")
    axes.set_ylabel("wheel speed (m/s)")
    axes.grid(alpha=0.3)
    axes.legend(fontsize=8)
    axes.set_title(title or f"{frames[0].names[robot]}: wheel speeds")
    return figure


def save_figure(figure: Figure, path: str | Path, dpi: int = 110) -> Path:
    """Write a figure (format from the suffix) and close it."""
    path = Path(path)
    figure.savefig(path, dpi=dpi)
    plt.close(figure)
    return path


def plot_control_surface(
    surface: ControlSurface,
    *,
    title: str = "",
    path_e: Sequence[float] | None = None,
    path_d: Sequence[float] | None = None,
    path_wheels: np.ndarray | None = None,
    z_limit: float | None = None,
) -> Figure:
    """v_L(e, d) and v_R(e, d) as two 3D surfaces on one z scale (paper Fig. 18-19); optionally a robot's
    (e, d) history drawn on them in blue with its starting point in red.

    ``z_limit`` (e.g. the wheel limit) fixes the z and colour scale to ±z_limit, so that surfaces of
    different controllers compare at a glance; by default it is the surface's own largest value."""
    e_grid, d_grid = np.meshgrid(surface.e, surface.d)
    largest = max(float(np.abs(surface.v_left).max()), float(np.abs(surface.v_right).max()), 1e-9)
    limit = z_limit or largest
    figure = plt.figure(figsize=(11, 4.6), layout="constrained")
    for k, (values, label) in enumerate(((surface.v_left, "v_L"), (surface.v_right, "v_R"))):
        axes = figure.add_subplot(1, 2, k + 1, projection="3d")
        axes.plot_surface(
            e_grid,
            d_grid,
            values,
            cmap="viridis",
            vmin=-limit,
            vmax=limit,
            linewidth=0,
            antialiased=True,
            alpha=0.55 if path_e is not None else 1.0,
        )
        if path_e is not None and path_d is not None and path_wheels is not None:
            z = path_wheels[:, k]
            axes.plot(path_e, path_d, z, color="blue", linewidth=2.5, label="robot (e, d) history", zorder=10)
            axes.scatter([path_e[0]], [path_d[0]], [z[0]], color="red", s=40, label="start")
            axes.legend(fontsize=7, loc="upper left")
        axes.set_xlabel("e (rad)")
        axes.set_ylabel("d (m)")
        axes.set_zlabel(f"{label} (m/s)")
        axes.set_zlim(-limit, limit)
        axes.set_title(f"{label} (m/s)")
        axes.view_init(elev=28, azim=-125)
    figure.suptitle(title or f"control surface: {surface.controller}")
    return figure


def plot_evaluation(runs: Sequence) -> Figure:
    """The evaluation suite at a glance: each set's total IAE against the first set's, layout by layout,
    one panel per cooperation mode (points below the diagonal beat the baseline; crosses never arrived)."""
    modes = sorted({r.cooperative for r in runs})
    sets = list(dict.fromkeys(r.controllers for r in runs))
    baseline = sets[0]
    figure, axes = plt.subplots(1, len(modes), figsize=(6 * len(modes), 5.2), layout="constrained", squeeze=False)
    for k, mode in enumerate(modes):
        ax = axes[0, k]
        base = {r.layout: r for r in runs if r.controllers == baseline and r.cooperative == mode}
        top = max([r.total_iae for r in runs if r.cooperative == mode] + [1.0])
        ax.plot([0, top], [0, top], color="grey", lw=1, ls="--", label="equal")
        for j, name in enumerate(sets[1:] or sets):
            own = [r for r in runs if r.controllers == name and r.cooperative == mode and r.layout in base]
            x = np.array([base[r.layout].total_iae for r in own])
            y = np.array([r.total_iae for r in own])
            arrived = np.array([r.arrived for r in own], dtype=bool)
            colour = robot_colour(j + 1)
            ax.scatter(x[arrived], y[arrived], s=18, color=colour, label=f"{name} (arrived)")
            if (~arrived).any():
                ax.scatter(x[~arrived], y[~arrived], s=40, marker="x", color=colour, label=f"{name} (never arrived)")
        ax.set_xlabel(f"{baseline}: total IAE (m·s)")
        ax.set_ylabel("total IAE (m·s)")
        ax.set_title(f"{'cooperative' if mode else 'non-cooperative'}: {len(base)} layouts")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    figure.suptitle("evaluation suite: formation total IAE, layout by layout")
    return figure


def plot_robustness(rows: Sequence, path: str | Path) -> Path:
    """Total IAE and max d_s against the fault level, per fault family and controller set (the median
    total IAE with the mean as a faint line; the mean of each run's max d_s)."""
    families = list(dict.fromkeys(r.family for r in rows))
    sets = list(dict.fromkeys(r.controllers for r in rows))
    figure, axes = plt.subplots(
        2, len(families), figsize=(5.5 * len(families), 7.5), layout="constrained", squeeze=False
    )
    for column, family in enumerate(families):
        for name in sets:
            own = [r for r in rows if r.family == family and r.controllers == name]
            x = [r.x for r in own]
            line = axes[0, column].plot(x, [r.median_total_iae for r in own], marker="o", label=f"{name} (median)")
            axes[0, column].plot(x, [r.mean_total_iae for r in own], color=line[0].get_color(), alpha=0.35, ls="--")
            axes[1, column].plot(x, [r.mean_d_s_max for r in own], marker="o", label=name)
        labels = [r.level for r in rows if r.family == family and r.controllers == sets[0]]
        ticks = [r.x for r in rows if r.family == family and r.controllers == sets[0]]
        for row in (0, 1):
            axes[row, column].set_xticks(ticks, labels, rotation=15 if family == "IR noise" else 0)
            axes[row, column].grid(alpha=0.3)
            axes[row, column].legend(fontsize=8)
        axes[0, column].set_title(f"{family}: formation total IAE")
        axes[1, column].set_title(f"{family}: max d_s (mean over layouts)")
        axes[0, column].set_ylabel("total IAE")
        axes[1, column].set_ylabel("max d_s (m)")
        axes[1, column].set_xlabel("packet loss probability" if family == "packet loss" else "IR sensor faults")
    figure.suptitle(f"Robustness of the cooperative formation ({rows[0].layouts} layouts)")
    path = Path(path)
    figure.savefig(path, dpi=110)
    plt.close(figure)
    return path


def plot_sweep(rows: Sequence[dict], parameters: Sequence[str], figure_name: str) -> Figure:
    """A sweep's rank figure against each swept parameter: one point per trial (seeds side by side),
    the mean over seeds as a line for numeric parameters."""
    figure, axes = plt.subplots(
        1, len(parameters), figsize=(4.8 * len(parameters), 3.8), layout="constrained", squeeze=False
    )
    for column, name in enumerate(parameters):
        axis = axes[0, column]
        points = [(row["params"].get(name), row.get("score")) for row in rows if row.get("score") is not None]
        numeric = all(isinstance(x, int | float) and not isinstance(x, bool) for x, _ in points)
        labels = sorted({str(x) for x, _ in points}) if not numeric else []
        positions = [float(x) if numeric else float(labels.index(str(x))) for x, _ in points]  # type: ignore[arg-type]
        axis.scatter(positions, [float(y) for _, y in points], alpha=0.7)
        means: dict[float, list[float]] = {}
        for x, (_, y) in zip(positions, points, strict=True):
            means.setdefault(x, []).append(float(y))
        xs = sorted(means)
        axis.plot(xs, [float(np.mean(means[x])) for x in xs], color="black", alpha=0.5, label="mean over seeds")
        if not numeric:
            axis.set_xticks(range(len(labels)), labels)
        axis.set_xlabel(name)
        axis.set_ylabel(figure_name)
        axis.grid(alpha=0.3)
        axis.legend(fontsize=8)
    figure.suptitle(f"Sweep: {figure_name} per trial")
    return figure
