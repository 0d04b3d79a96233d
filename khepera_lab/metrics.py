"""Run metrics (paper §4.3.2, SPEC §6): IAE and ISE per robot, formation error, arrival, paths, collisions.

IAE = Σ|d|·Ts and ISE = Σd²·Ts over the run, d the distance from a robot to its own target (the goal for
the leader, its slot for a follower). ``total`` sums them over all robots: the formation's figure.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from khepera_lab.frame import Frame


@dataclass(frozen=True)
class RobotMetrics:
    name: str
    role: str
    controller: str
    iae: float
    ise: float
    path_length: float
    collisions: int
    final_distance: float


@dataclass(frozen=True)
class RunMetrics:
    scenario: str
    cooperative: bool
    duration: float
    robots: tuple[RobotMetrics, ...]
    iae_total: float
    ise_total: float
    d_s_mean: float
    d_s_max: float
    leader_arrival_time: float | None
    settle_time: float | None
    collisions: int

    @property
    def leader(self) -> RobotMetrics:
        return self.robots[0]

    def to_dict(self) -> dict:
        data = asdict(self)
        data["leader"] = asdict(self.leader)
        return data

    def write_json(self, path: str | Path) -> Path:
        path = Path(path)
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text(json.dumps(self.to_dict(), indent=2) + "\n")
        tmp.replace(path)
        return path


def compute_metrics(frames: Sequence[Frame]) -> RunMetrics:
    """Metrics of a run from its frames (in time order); Ts and the tolerance are the scenario's.

    ``settle_time`` is the first time from which the leader has arrived and every robot stays within
    the scenario's ``target_tolerance`` of its target until the end of the run; None if that never
    happens.
    """
    if not frames:
        raise ValueError("no frames to compute metrics from")
    scenario = frames[-1].scenario
    control_period, tolerance = scenario.control_period, scenario.target_tolerance
    d = np.array([f.distance_error for f in frames])  # T×N
    xy = np.array([f.poses[:, :2] for f in frames])  # T×N×2
    d_s = np.array([f.d_s for f in frames])
    last = frames[-1]
    step_lengths = (
        np.linalg.norm(np.diff(xy, axis=0), axis=2) if len(frames) > 1 else np.zeros((1, d.shape[1]))
    )
    robots = tuple(
        RobotMetrics(
            name=last.names[i],
            role=last.roles[i],
            controller=last.controllers[i],
            iae=float(np.sum(np.abs(d[:, i])) * control_period),
            ise=float(np.sum(d[:, i] ** 2) * control_period),
            path_length=float(step_lengths[:, i].sum()),
            collisions=int(last.collisions[i]),
            final_distance=float(d[-1, i]),
        )
        for i in range(d.shape[1])
    )
    arrival = next((f.time for f in frames if f.arrived), None)
    inside = np.all(d < tolerance, axis=1)
    settle = None
    if inside[-1]:
        outside = np.flatnonzero(~inside)
        first = 0 if outside.size == 0 else int(outside[-1]) + 1
        settle = frames[first].time
    return RunMetrics(
        scenario=scenario.name,
        cooperative=last.cooperative,
        duration=float(last.time + control_period),
        robots=robots,
        iae_total=float(sum(r.iae for r in robots)),
        ise_total=float(sum(r.ise for r in robots)),
        d_s_mean=float(d_s.mean()),
        d_s_max=float(d_s.max()),
        leader_arrival_time=arrival,
        settle_time=settle,
        collisions=int(sum(r.collisions for r in robots)),
    )


def format_metrics(metrics: RunMetrics) -> str:
    """A plain-text table of one run's metrics."""

    def opt(value: float | None) -> str:
        return "never" if value is None else f"{value:.2f} s"

    lines = [
        f"scenario {metrics.scenario}  cooperative={metrics.cooperative}  duration {metrics.duration:.2f} s",
        f"{'robot':<12} {'role':<9} {'controller':<10} {'IAE':>8} {'ISE':>8} {'path m':>7} {'coll':>4} "
        f"{'final d':>8}",
    ]
    for r in metrics.robots:
        lines.append(
            f"{r.name:<12} {r.role:<9} {r.controller:<10} {r.iae:8.3f} {r.ise:8.3f} {r.path_length:7.3f} "
            f"{r.collisions:4d} {r.final_distance:8.3f}"
        )
    lines.append(f"{'total':<33} {metrics.iae_total:8.3f} {metrics.ise_total:8.3f}")
    lines.append(
        f"d_s mean {metrics.d_s_mean:.3f} m, max {metrics.d_s_max:.3f} m; leader arrival "
        f"{opt(metrics.leader_arrival_time)}; formation settled {opt(metrics.settle_time)}; "
        f"collisions {metrics.collisions}"
    )
    return "\n".join(lines)
