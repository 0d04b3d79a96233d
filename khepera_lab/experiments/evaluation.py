"""The evaluation suite: a seeded family of random formation layouts, run under controller sets and
cooperation modes, with per-layout and summary figures. The yardstick for every controller here.

Layout ``index`` of seed ``seed`` is :func:`khepera_lab.experiments.layouts.generate_layout` (from ``(seed,
index)`` alone, so the first 50 layouts of a 100-layout suite are the 50 of a 50-layout one).

Each run lasts ``60 + 3 · distance / 0.05`` seconds (Villela's V_max is 0.05 m/s: room for a leader that
waits), the same for every controller set, and is summarised as :class:`LayoutRun`: arrival and its
time, success (arrived with the formation settled: every robot within the target tolerance of its target
from some time to the end), the leader's and the formation's IAE/ISE, each follower's IAE, the RMS
formation error, max and mean d_s, collisions split robot–robot / robot–obstacle / robot–wall, stalls by
role, the longest time a follower was left out of the d_s its leader was told, and chatter (the most
wheel-sign flips per second of any robot, see :data:`khepera_lab.experiments.metrics.FLIP_SPEED`).

A *stall* is a robot that moves less than 1 cm in 10 s while more than 5 cm from its target point. A
cooperative leader standing still while its followers close in (d_s falls by more than 2 cm in those
10 s) is waiting, not stalled; it counts as a wait (``leader_waits``).
"""

from __future__ import annotations

import csv
import json
from collections.abc import Callable, Iterable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from khepera_lab.controllers.sets import CONTROLLER_SETS, ControllerSet
from khepera_lab.experiments.layouts import SuiteConfig, generate_layout
from khepera_lab.experiments.runs import run_scenario, with_overrides
from khepera_lab.experiments.tables import markdown_table
from khepera_lab.model.scenario import Scenario
from khepera_lab.sim.frame import Frame

STALL_WINDOW = 10.0
"""Seconds of (near) standstill that make a stall."""
STALL_MOVE = 0.01
"""Moving less than this (m) within the window is standing still."""
STALL_DISTANCE = 0.05
"""A robot this close to its target point (m) is not stalled, it has arrived."""
WAIT_PROGRESS = 0.02
"""A cooperative leader whose followers cut d_s by this much (m) in the window is waiting."""

# ---------------------------------------------------------------------------------------- running
@dataclass(frozen=True)
class LayoutRun:
    """One layout under one controller set and cooperation mode."""

    layout: int
    scenario: str
    controllers: str
    cooperative: bool
    followers: int
    obstacles: int
    arrived: bool
    arrival_time: float | None
    leader_iae: float
    leader_ise: float
    total_iae: float
    total_ise: float
    follower_iae: tuple[float, ...]
    d_s_max: float
    d_s_mean: float
    collisions: int
    stalls: int
    """Robots that stalled at least once (see the module docstring)."""
    leader_waits: int
    """10 s windows in which a cooperative leader stood still while its followers closed in."""
    stalled: tuple[str, ...] = field(default=())
    """Names of the robots that stalled."""
    follower_drops: int = 0
    """How often the leader left a follower out of d_s (a silent radio, or a follower that cannot move)."""
    success: bool = False
    """Arrived with the formation settled (every robot within tolerance of its target to the end)."""
    settle_time: float | None = None
    rms_formation_error: float = 0.0
    collisions_robot: int = 0
    collisions_obstacle: int = 0
    collisions_wall: int = 0
    leader_stalls: int = 0
    follower_stalls: int = 0
    out_of_d_s_max: float = 0.0
    """The longest any follower was left out of the leader's d_s (s)."""
    max_flips_per_s: float = 0.0
    """The most wheel-sign flips per second of any robot of the run."""
    fallback_handovers: int = 0
    """How often a stuck robot was handed to the liveness fallback (``FallbackConfig``)."""
    fallback_time: float = 0.0
    """Seconds, summed over the robots, that the fallback drove instead of their controllers."""
    duration: float = 0.0
    """Seconds of the run."""


def _standstill_windows(frames: Sequence[Frame], robot: int, window_steps: int) -> list[int]:
    """Start indices of windows in which ``robot`` stays within STALL_MOVE of where it started and
    more than STALL_DISTANCE from its target point throughout."""
    xy = np.array([f.poses[robot, :2] for f in frames])
    d = np.array([f.distance_error[robot] for f in frames])
    starts = []
    k = 0
    while k + window_steps < len(frames):
        segment = xy[k : k + window_steps + 1]
        moved = np.linalg.norm(segment - segment[0], axis=1).max()
        if moved < STALL_MOVE and d[k : k + window_steps + 1].min() > STALL_DISTANCE:
            starts.append(k)
            k += window_steps  # the next window starts where this one ends
        else:
            k += max(1, window_steps // 10)
    return starts


def count_stalls(frames: Sequence[Frame]) -> tuple[tuple[str, ...], int]:
    """(names of the robots that stalled, cooperative-leader waits) over a run."""
    if not frames:
        return (), 0
    period = frames[0].control_period
    window = max(1, round(STALL_WINDOW / period))
    d_s = np.array([f.d_s for f in frames])
    stalled: list[str] = []
    waits = 0
    for robot, name in enumerate(frames[0].names):
        for start in _standstill_windows(frames, robot, window):
            end = min(start + window, len(frames) - 1)
            cooperative = frames[start].cooperative and frames[end].cooperative
            if robot == 0 and cooperative and d_s[start] - d_s[end] > WAIT_PROGRESS:
                waits += 1
                continue
            stalled.append(name)
            break
    return tuple(stalled), waits


def run_layout(
    scenario: Scenario, index: int, controller_set: str | ControllerSet, cooperative: bool
) -> LayoutRun:
    """Run one layout under one set and mode."""
    variant = with_overrides(scenario, cooperative=cooperative, controller_set=controller_set)
    result = run_scenario(variant)
    metrics = result.metrics
    stalled, waits = count_stalls(result.frames)
    return LayoutRun(
        layout=index,
        scenario=scenario.name,
        controllers=controller_set if isinstance(controller_set, str) else controller_set.name,
        cooperative=cooperative,
        followers=len(scenario.robots) - 1,
        obstacles=len(scenario.obstacles),
        arrived=metrics.leader_arrival_time is not None,
        arrival_time=metrics.leader_arrival_time,
        leader_iae=metrics.leader.iae,
        leader_ise=metrics.leader.ise,
        total_iae=metrics.iae_total,
        total_ise=metrics.ise_total,
        follower_iae=tuple(r.iae for r in metrics.robots[1:]),
        d_s_max=metrics.d_s_max,
        d_s_mean=metrics.d_s_mean,
        collisions=metrics.collisions,
        stalls=len(stalled),
        leader_waits=waits,
        stalled=stalled,
        follower_drops=metrics.follower_drops,
        success=metrics.leader_arrival_time is not None and metrics.settle_time is not None,
        settle_time=metrics.settle_time,
        rms_formation_error=metrics.rms_formation_error,
        collisions_robot=sum(r.collisions_by_kind["robot"] for r in metrics.robots),
        collisions_obstacle=sum(r.collisions_by_kind["obstacle"] for r in metrics.robots),
        collisions_wall=sum(r.collisions_by_kind["wall"] for r in metrics.robots),
        leader_stalls=int(metrics.robots[0].name in stalled),
        follower_stalls=sum(1 for r in metrics.robots[1:] if r.name in stalled),
        out_of_d_s_max=max((r.out_of_d_s for r in metrics.robots[1:]), default=0.0),
        max_flips_per_s=max(r.wheel_flips_per_s for r in metrics.robots),
        fallback_handovers=metrics.fallback_handovers,
        fallback_time=sum(r.fallback_time for r in metrics.robots),
        duration=metrics.duration,
    )


def layout_jobs(
    config: SuiteConfig, controller_sets: Sequence[str | ControllerSet], modes: Sequence[bool]
) -> list[tuple[int, str | ControllerSet, bool]]:
    """Every (layout index, set, mode) of a suite, in the order results are reported."""
    return [(index, s, mode) for index in range(config.layouts) for mode in modes for s in controller_sets]


def run_suite(
    config: SuiteConfig,
    controller_sets: Sequence[str | ControllerSet] = CONTROLLER_SETS,
    modes: Sequence[bool] = (False, True),
    *,
    on_run: Callable[[LayoutRun], None] | None = None,
) -> list[LayoutRun]:
    """Every layout under every set and mode, in one process (see ``evaluate --workers`` for more)."""
    runs = []
    layouts: dict[int, Scenario] = {}
    for index, controller_set, mode in layout_jobs(config, controller_sets, modes):
        if index not in layouts:
            layouts = {index: generate_layout(config.seed, index, config)}
        run = run_layout(layouts[index], index, controller_set, mode)
        runs.append(run)
        if on_run is not None:
            on_run(run)
    return runs


# ---------------------------------------------------------------------------------------- summary
@dataclass(frozen=True)
class SetSummary:
    """One controller set in one cooperation mode over the whole suite."""

    controllers: str
    cooperative: bool
    layouts: int
    arrivals: int
    median_arrival_time: float | None
    median_total_iae: float
    mean_total_iae: float
    median_leader_iae: float
    median_d_s_max: float
    collisions: int
    stalls: int
    leader_waits: int
    beats_baseline: float | None
    """Share of layouts whose total IAE is below the baseline set's (the first set), same mode."""
    median_total_iae_ratio: float | None
    """Median over layouts of this set's total IAE over the baseline's."""
    successes: int = 0
    median_time_to_goal: float | None = None
    """Median arrival time over the layouts where the leader arrived (s)."""
    median_rms_formation_error: float = 0.0
    collisions_robot: int = 0
    collisions_obstacle: int = 0
    collisions_wall: int = 0
    leader_stalls: int = 0
    follower_stalls: int = 0
    out_of_d_s: float = 0.0
    """Seconds, summed over layouts, of the longest time a follower was left out of d_s."""
    max_flips_per_s: float = 0.0
    """The most wheel-sign flips per second of any robot in any layout."""
    mean_flips_per_s: float = 0.0
    """Mean over layouts of a run's most-chattering robot's flips per second."""
    fallback_handovers: int = 0
    """Handovers to the liveness fallback, summed over layouts."""
    fallback_share: float = 0.0
    """The fallback's share of all robot-seconds of the suite (0: every robot drove on its own)."""


def summarise(runs: Sequence[LayoutRun], baseline: str | None = None) -> list[SetSummary]:
    """Per (set, mode) figures; ratios against ``baseline`` (default: the first set that ran)."""
    if not runs:
        return []
    sets = list(dict.fromkeys(r.controllers for r in runs))
    modes = list(dict.fromkeys(r.cooperative for r in runs))
    baseline = baseline or sets[0]
    by_key = {(r.layout, r.controllers, r.cooperative): r for r in runs}
    summaries = []
    for mode in modes:
        for name in sets:
            own = [r for r in runs if r.controllers == name and r.cooperative == mode]
            if not own:
                continue
            times = [r.arrival_time for r in own if r.arrival_time is not None]
            beats = ratio = None
            if name != baseline:
                pairs = [
                    (r, by_key[(r.layout, baseline, mode)])
                    for r in own
                    if (r.layout, baseline, mode) in by_key
                ]
                if pairs:
                    beats = float(np.mean([r.total_iae < b.total_iae for r, b in pairs]))
                    ratio = float(np.median([r.total_iae / b.total_iae for r, b in pairs]))
            summaries.append(
                SetSummary(
                    controllers=name,
                    cooperative=mode,
                    layouts=len(own),
                    arrivals=sum(r.arrived for r in own),
                    median_arrival_time=float(np.median(times)) if times else None,
                    median_total_iae=float(np.median([r.total_iae for r in own])),
                    mean_total_iae=float(np.mean([r.total_iae for r in own])),
                    median_leader_iae=float(np.median([r.leader_iae for r in own])),
                    median_d_s_max=float(np.median([r.d_s_max for r in own])),
                    collisions=sum(r.collisions for r in own),
                    stalls=sum(r.stalls for r in own),
                    leader_waits=sum(r.leader_waits for r in own),
                    beats_baseline=beats,
                    median_total_iae_ratio=ratio,
                    successes=sum(r.success for r in own),
                    median_time_to_goal=float(np.median(times)) if times else None,
                    median_rms_formation_error=float(np.median([r.rms_formation_error for r in own])),
                    collisions_robot=sum(r.collisions_robot for r in own),
                    collisions_obstacle=sum(r.collisions_obstacle for r in own),
                    collisions_wall=sum(r.collisions_wall for r in own),
                    leader_stalls=sum(r.leader_stalls for r in own),
                    follower_stalls=sum(r.follower_stalls for r in own),
                    out_of_d_s=float(sum(r.out_of_d_s_max for r in own)),
                    max_flips_per_s=float(max(r.max_flips_per_s for r in own)),
                    mean_flips_per_s=float(np.mean([r.max_flips_per_s for r in own])),
                    fallback_handovers=sum(r.fallback_handovers for r in own),
                    fallback_share=_fallback_share(own),
                )
            )
    return summaries


def _fallback_share(runs: Sequence[LayoutRun]) -> float:
    """The fallback's robot-seconds over all robot-seconds of ``runs``."""
    robot_seconds = sum(r.duration * (r.followers + 1) for r in runs)
    return float(sum(r.fallback_time for r in runs) / robot_seconds) if robot_seconds > 0 else 0.0


SUMMARY_HEADER = (
    "controllers",
    "coop",
    "layouts",
    "arrived",
    "median arrival s",
    "median total IAE",
    "median leader IAE",
    "median d_s max",
    "collisions",
    "stalls",
    "leader waits",
    "beats baseline",
    "median IAE ratio",
    "success",
    "median RMS formation error",
    "collisions robot/obstacle/wall",
    "stalls leader/followers",
    "out of d_s s",
    "flips/s max (mean)",
    "fallback handovers (share of robot time)",
)


def summary_rows(summaries: Iterable[SetSummary]) -> list[list]:
    """Rows for :data:`SUMMARY_HEADER` (Markdown or text)."""
    rows = []
    for s in summaries:
        rows.append(
            [
                s.controllers,
                s.cooperative,
                s.layouts,
                f"{s.arrivals}/{s.layouts}",
                None if s.median_arrival_time is None else round(s.median_arrival_time, 2),
                s.median_total_iae,
                s.median_leader_iae,
                s.median_d_s_max,
                s.collisions,
                s.stalls,
                s.leader_waits,
                None if s.beats_baseline is None else f"{s.beats_baseline:.0%}",
                None if s.median_total_iae_ratio is None else round(s.median_total_iae_ratio, 3),
                f"{s.successes}/{s.layouts}",
                round(s.median_rms_formation_error, 3),
                f"{s.collisions_robot}/{s.collisions_obstacle}/{s.collisions_wall}",
                f"{s.leader_stalls}/{s.follower_stalls}",
                round(s.out_of_d_s, 1),
                f"{s.max_flips_per_s:.2f} ({s.mean_flips_per_s:.2f})",
                f"{s.fallback_handovers} ({s.fallback_share:.1%})",
            ]
        )
    return rows


def run_row(run: LayoutRun) -> dict:
    """A LayoutRun as a flat CSV/JSON row."""
    row = asdict(run)
    row["follower_iae"] = ";".join(f"{v:.4f}" for v in run.follower_iae)
    row["stalled"] = ";".join(run.stalled)
    return row


# ---------------------------------------------------------------------------------------- writing
def suite_record(config: SuiteConfig) -> dict:
    """The suite's settings as JSON-ready values (its faults as the scenario file would hold them)."""
    record = asdict(config)
    record["faults"] = config.faults.model_dump(mode="json") if config.faults is not None else None
    return record


def fallback_words(config: SuiteConfig) -> str:
    """How the suite ran the liveness fallback, for a table's title: off, on, or on without a part."""
    if not config.fallback:
        return "off"
    missing = [name for name, on in (("pass-by", config.pass_by), ("drift test", config.drift)) if not on]
    return "on" if not missing else "on without " + " and ".join(missing)


def write_evaluation(
    runs: Sequence[LayoutRun], config: SuiteConfig, out: Path, *, figure: bool = True
) -> dict[str, Path]:
    """``runs.csv`` (one row per layout, set and mode), ``summary.json``, ``summary.md`` and
    ``evaluation.png`` in ``out``; returns their paths by name."""
    out.mkdir(parents=True, exist_ok=True)
    summaries = summarise(runs)
    rows = [run_row(r) for r in runs]
    paths = {"runs": out / "runs.csv", "summary": out / "summary.json", "table": out / "summary.md"}
    with paths["runs"].open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(rows[0]) if rows else ["layout"])
        writer.writeheader()
        writer.writerows(rows)
    paths["summary"].write_text(
        json.dumps(
            {"suite": suite_record(config), "summary": [asdict(s) for s in summaries], "runs": rows}, indent=2
        )
        + "\n"
    )
    paths["table"].write_text(
        f"# Evaluation: {config.layouts} layouts, seed {config.seed}, liveness fallback "
        f"{fallback_words(config)}, "
        f"reversal hold {config.reversal_hold:g} s, "
        f"slot tolerance {config.slot_tolerance:g} m, formation frame {config.formation_frame}, "
        f"pass clearance {config.pass_clearance:g} m\n\n"
        + markdown_table(SUMMARY_HEADER, summary_rows(summaries))
        + "\n"
    )
    if figure and runs:
        from khepera_lab.experiments.plotting import plot_evaluation, save_figure

        paths["figure"] = save_figure(plot_evaluation(runs), out / "evaluation.png")
    return paths
