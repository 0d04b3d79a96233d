"""Running scenarios headless: overrides (cooperation, controllers, duration, seed), runs and comparisons.

The CLI's ``run`` and ``compare``, the report and the tests all go through here, so the same scenario and
seed give the same numbers everywhere.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

from pydantic import ValidationError

from khepera_lab.controllers.sets import CONTROLLER_SETS, ControllerSet, resolve_set
from khepera_lab.experiments.metrics import MetricsAccumulator, RunMetrics, compute_metrics
from khepera_lab.experiments.recorder import Recorder
from khepera_lab.model.scenario import FaultsConfig, Scenario, ScenarioError, format_validation_error
from khepera_lab.sim.frame import Frame
from khepera_lab.sim.simulation import Simulation

__all__ = [
    "CONTROLLER_SETS",
    "ComparisonRow",
    "RunResult",
    "compare",
    "run_scenario",
    "stream_scenario",
    "with_overrides",
]


def with_overrides(
    scenario: Scenario,
    *,
    cooperative: bool | None = None,
    controller_set: str | ControllerSet | None = None,
    duration: float | None = None,
    seed: int | None = None,
    faults: FaultsConfig | None = None,
) -> Scenario:
    """A validated copy of the scenario with the given fields replaced (robot-level overrides cleared
    when a controller set is given, so that the set applies to every robot)."""
    data = scenario.model_dump()
    if faults is not None:
        data["faults"] = faults.model_dump()
    if cooperative is not None:
        data["formation"]["cooperative"] = cooperative
    if duration is not None:
        data["duration"] = duration
    if seed is not None:
        data["seed"] = seed
    if controller_set is not None:
        chosen = resolve_set(scenario, controller_set)
        data["controllers"] = {"leader": chosen.leader.model_dump(), "follower": chosen.follower.model_dump()}
        for robot in data["robots"]:
            robot["controller"] = None
    try:
        return Scenario.model_validate(data)
    except ValidationError as error:  # an override that does not fit the scenario (a fault on no robot)
        raise ScenarioError(format_validation_error(scenario.name, error)) from None


@dataclass(frozen=True)
class RunResult:
    scenario: Scenario
    frames: list[Frame]
    metrics: RunMetrics

    def recorder(self) -> Recorder:
        recorder = Recorder(max_frames=None)
        recorder.extend(self.frames)
        return recorder


def run_scenario(scenario: Scenario, on_step: Callable[[Frame], None] | None = None) -> RunResult:
    """Run the whole duration headless and compute the metrics."""
    simulation = Simulation(scenario)
    frames = []
    for _ in range(scenario.steps):
        frame = simulation.step()
        frames.append(frame)
        if on_step is not None:
            on_step(frame)
    metrics = compute_metrics(frames)
    return RunResult(scenario, frames, metrics)


def stream_scenario(scenario: Scenario, on_frame: Callable[[Frame], None]) -> RunMetrics:
    """Run the whole duration handing each frame to ``on_frame`` and keeping none (flat memory)."""
    simulation = Simulation(scenario, strict_physics=True)
    metrics = MetricsAccumulator()
    for _ in range(scenario.steps):
        frame = simulation.step()
        metrics.add(frame)
        on_frame(frame)
    return metrics.result()


@dataclass(frozen=True)
class ComparisonRow:
    controller_set: str
    cooperative: bool
    metrics: RunMetrics


def compare(
    scenario: Scenario,
    controller_sets: Sequence[str] = CONTROLLER_SETS,
    cooperative_modes: Sequence[bool] | None = None,
    duration: float | None = None,
) -> list[ComparisonRow]:
    """Run the scenario under each controller set and cooperation mode (the scenario's own by default)."""
    modes = [scenario.formation.cooperative] if cooperative_modes is None else list(cooperative_modes)
    rows = []
    for cooperative in modes:
        for name in controller_sets:
            variant = with_overrides(
                scenario, cooperative=cooperative, controller_set=name, duration=duration
            )
            rows.append(ComparisonRow(name, cooperative, run_scenario(variant).metrics))
    return rows


def comparison_table(rows: Sequence[ComparisonRow]) -> str:
    """Rows like the paper's Table 1: IAE and ISE per robot and in total, with ratios to the first set."""
    if not rows:
        return "(no runs)"
    names = [r.name for r in rows[0].metrics.robots]
    header = f"{'controllers':<11} {'coop':<5} " + " ".join(
        f"{'IAE ' + n:>16} {'ISE ' + n:>16}" for n in names
    )
    header += f" {'IAE total':>10} {'ISE total':>10} {'d_s max':>8} {'arrival s':>9} {'coll':>4}"
    lines = [header]
    baselines: dict[bool, RunMetrics] = {}
    for row in rows:
        m = row.metrics
        baselines.setdefault(row.cooperative, m)
        cells = " ".join(f"{r.iae:16.3f} {r.ise:16.3f}" for r in m.robots)
        arrival = "never" if m.leader_arrival_time is None else f"{m.leader_arrival_time:.2f}"
        lines.append(
            f"{row.controller_set:<11} {'on' if row.cooperative else 'off':<5} {cells} {m.iae_total:10.3f} "
            f"{m.ise_total:10.3f} {m.d_s_max:8.3f} {arrival:>9} {m.collisions:4d}"
        )
    for row in rows:
        base = baselines[row.cooperative]
        if row.metrics is base:
            continue
        m = row.metrics
        mode = "on" if row.cooperative else "off"
        lines.append(
            f"ratio {row.controller_set}/{rows[0].controller_set} (coop {mode}): "
            f"leader IAE {m.leader.iae / base.leader.iae:.2f}, ISE {m.leader.ise / base.leader.ise:.2f}; "
            f"total IAE {m.iae_total / base.iae_total:.2f}, ISE {m.ise_total / base.ise_total:.2f}"
        )
    return "\n".join(lines)
