"""Run metrics (paper §4.3.2, SPEC §6): IAE and ISE per robot, formation error, arrival, paths, collisions.

IAE = Σ|d|·Ts and ISE = Σd²·Ts over the run, d the distance from a robot to its own target (the goal for
the leader, its slot for a follower). ``total`` sums them over all robots: the formation's figure.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from khepera_lab.sim.frame import Frame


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
    collisions_by_kind: dict[str, int] | None = None
    """Of ``collisions``: with another robot, an obstacle, a wall."""
    out_of_d_s: float = 0.0
    """Seconds a follower was left out of the d_s its leader was told (radio silence or cannot move)."""
    wheel_flips_per_s: float = 0.0
    """Chatter: steps at which a wheel's command flipped sign, both commands at least
    :data:`FLIP_SPEED` of the wheel limit, per second of the run."""
    fallback_time: float = 0.0
    """Seconds the liveness fallback drove the robot instead of its controller (``FallbackConfig``)."""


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
    max_link_age: float = 0.0
    """The oldest any robot's radio news got (s): 0 with a perfect radio."""
    follower_drops: int = 0
    """How often the leader left a follower out of d_s (a silent radio, or a follower that cannot move)."""
    d_s_gap_mean: float = 0.0
    """Mean of the true d_s minus the d_s the leader was told (m): what the guards hid from it."""
    d_s_gap_max: float = 0.0
    rms_formation_error: float = 0.0
    """Root mean square of the followers' slot errors over the run and the followers (m)."""
    faults: tuple[str, ...] = ()
    """What happened to robots (motor stops, worn wheels, kidnaps, repairs), in order (at most 100)."""
    fallback_handovers: int = 0
    """How often a stuck robot was handed to the liveness fallback."""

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


FLIP_SPEED = 0.1
"""A wheel-sign flip counts as chatter when both commands are at least this share of the wheel limit
(a robot dithering at a few mm/s around its slot is not chattering)."""


class MetricsAccumulator:
    """The run metrics, added up frame by frame in constant memory (for runs of any length, and the lab).

    ``settle_time`` is the first time from which the leader has arrived and every robot stays within
    the scenario's ``target_tolerance`` of its target until the end of the run; None if that never
    happens.
    """

    def __init__(self) -> None:
        self.frames = 0
        self._last: Frame | None = None
        self._iae: np.ndarray | None = None
        self._ise: np.ndarray | None = None
        self._path: np.ndarray | None = None
        self._previous_xy: np.ndarray | None = None
        self._d_s_sum = 0.0
        self._d_s_max = -math.inf
        self._arrival: float | None = None
        self._settle: float | None = None
        self._max_link_age = 0.0
        self._drops = 0
        self._faults: list[str] = []
        self._out: np.ndarray | None = None
        self._flips: np.ndarray | None = None
        self._previous_wheels: np.ndarray | None = None
        self._gap_sum = 0.0
        self._gap_max = 0.0
        self._slot_square_sum = 0.0
        self._fallback: np.ndarray | None = None
        self._falling_back: set[str] = set()
        self._handovers = 0

    def add(self, frame: Frame) -> None:
        """Count one frame (frames in time order, all of one run)."""
        d = frame.distance_error
        xy = frame.poses[:, :2]
        wheels = frame.wheel_speeds
        if self._iae is None:
            n = frame.robot_count
            self._iae, self._ise, self._path = np.zeros(n), np.zeros(n), np.zeros(n)
            self._out, self._flips, self._fallback = np.zeros(n), np.zeros(n), np.zeros(n)
        else:
            self._path += np.linalg.norm(xy - self._previous_xy, axis=1)
            least = FLIP_SPEED * frame.scenario.robot.max_wheel_speed
            previous = self._previous_wheels
            flipped = (wheels * previous < 0) & (np.abs(wheels) >= least) & (np.abs(previous) >= least)
            self._flips += flipped.any(axis=1)
        self._previous_wheels = wheels
        self._out += np.asarray(frame.dropped, dtype=float) * frame.control_period
        gap = max(0.0, frame.d_s - frame.d_s_seen) if frame.cooperative else 0.0
        self._gap_sum += gap
        self._gap_max = max(self._gap_max, gap)
        if len(d) > 1:
            self._slot_square_sum += float(np.mean(d[1:] ** 2))
        period = frame.control_period
        self._iae += np.abs(d) * period
        self._ise += d * d * period
        self._previous_xy = xy
        self._d_s_sum += frame.d_s
        self._d_s_max = max(self._d_s_max, frame.d_s)
        if self._arrival is None and frame.arrived:
            self._arrival = frame.time
        inside = bool(np.all(d < frame.scenario.target_tolerance))
        if not inside:
            self._settle = None
        elif self._settle is None:
            self._settle = frame.time
        self._max_link_age = max(self._max_link_age, max(frame.link_age))
        for event in frame.events:
            if event.kind == "follower_dropped":
                self._drops += 1
            elif event.kind == "fault" and len(self._faults) < 100:
                self._faults.append(event.message)
            elif event.kind == "fallback_on" and event.robot is not None:
                self._falling_back.add(event.robot)
                self._handovers += 1
            elif event.kind == "fallback_off":
                self._falling_back.discard(event.robot)
        if self._falling_back:
            for i, name in enumerate(frame.names):
                if name in self._falling_back:
                    self._fallback[i] += period
        self._last = frame
        self.frames += 1

    @property
    def iae(self) -> np.ndarray:
        return np.zeros(0) if self._iae is None else self._iae

    @property
    def ise(self) -> np.ndarray:
        return np.zeros(0) if self._ise is None else self._ise

    def result(self) -> RunMetrics:
        """The metrics of the frames added so far."""
        last = self._last
        if last is None:
            raise ValueError("no frames to compute metrics from")
        robots = tuple(
            RobotMetrics(
                name=last.names[i],
                role=last.roles[i],
                controller=last.controllers[i],
                iae=float(self._iae[i]),
                ise=float(self._ise[i]),
                path_length=float(self._path[i]),
                collisions=int(last.collisions[i]),
                final_distance=float(last.distance_error[i]),
                collisions_by_kind=dict(zip(("robot", "obstacle", "wall"),
                                            (int(c) for c in last.collisions_by_kind[i]), strict=True)),
                out_of_d_s=float(self._out[i]),
                wheel_flips_per_s=float(self._flips[i]) / (self.frames * last.control_period),
                fallback_time=float(self._fallback[i]),
            )
            for i in range(last.robot_count)
        )
        return RunMetrics(
            scenario=last.scenario.name,
            cooperative=last.cooperative,
            duration=float(last.time + last.control_period),
            robots=robots,
            iae_total=float(sum(r.iae for r in robots)),
            ise_total=float(sum(r.ise for r in robots)),
            d_s_mean=self._d_s_sum / self.frames,
            d_s_max=float(self._d_s_max),
            leader_arrival_time=self._arrival,
            settle_time=self._settle,
            collisions=int(sum(r.collisions for r in robots)),
            max_link_age=float(self._max_link_age),
            follower_drops=self._drops,
            faults=tuple(self._faults),
            d_s_gap_mean=self._gap_sum / self.frames,
            d_s_gap_max=float(self._gap_max),
            rms_formation_error=math.sqrt(self._slot_square_sum / self.frames),
            fallback_handovers=self._handovers,
        )


def compute_metrics(frames: Iterable[Frame]) -> RunMetrics:
    """Metrics of a run from its frames (in time order); see :class:`MetricsAccumulator`."""
    accumulator = MetricsAccumulator()
    for frame in frames:
        accumulator.add(frame)
    return accumulator.result()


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
    if metrics.fallback_handovers:
        seconds = sum(r.fallback_time for r in metrics.robots)
        lines.append(f"liveness fallback: {metrics.fallback_handovers} handovers, {seconds:.1f} robot-seconds")
    return "\n".join(lines)
