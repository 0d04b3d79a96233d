"""``khepera-lab report``: the paper's results section regenerated — figures, Table 1, control surfaces.

For every scenario (the built-ins, or any scenario files) it runs Villela and the shipped DDPG policies,
with and without cooperation when the scenario has followers, through the same code path as
``khepera-lab compare`` (so both print the same numbers), and writes into the output folder:

* ``<scenario>/<controllers>_<mode>_trajectory|rewards|wheels.<fmt>``: position histories with time
  labels and initial-heading arrows, rewards per robot, the leader's wheel speeds (Fig. 8-17);
* ``<scenario>/overlay_<mode>.<fmt>``: DDPG dashed over Villela (Fig. 20, 21);
* ``<scenario>/surface_<controllers>.<fmt>``: the position controller's v_L, v_R surfaces with the
  robot's (e, d) path (Fig. 18, 19) — the single robot, or the first follower;
* ``<scenario>/table.md|csv``: IAE and ISE per robot and in total for every run;
* ``table1.md|csv``: the paper's Table 1 (cooperative ``obstacles``, or the first formation scenario in
  its own mode) beside ours with the DDPG/Villela ratios; ``metrics.json``; ``index.md`` tying it up.
"""

from __future__ import annotations

import csv
import json
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from khepera_lab.controllers import make_controller
from khepera_lab.controllers.sets import CONTROLLER_SETS, role_controllers
from khepera_lab.controllers.surface import control_surface
from khepera_lab.experiments.metrics import RunMetrics
from khepera_lab.experiments.plotting import (
    plot_control_surface,
    plot_rewards,
    plot_trajectories,
    plot_wheel_speeds,
    save_figure,
)
from khepera_lab.experiments.runs import RunResult, run_scenario, with_overrides
from khepera_lab.experiments.tables import markdown_table
from khepera_lab.model.scenario import DDPGControllerConfig, Scenario
from khepera_lab.model.validation import confined_path

PAPER_TABLE1 = {"villela": {"iae": 32.27, "ise": 28.63}, "ddpg": {"iae": 13.93, "ise": 8.91}}
"""Paper Table 1 (cooperative obstacle scenario, CoppeliaSim): its DRL column is our ``ddpg`` set."""

# Which paper figure each built-in run corresponds to: (scenario, controllers, cooperative, kind).
PAPER_FIGURES = {
    ("formation", "ddpg", False, "trajectory"): "Fig. 8",
    ("formation", "ddpg", False, "rewards"): "Fig. 9",
    ("formation", "ddpg", False, "wheels"): "Fig. 10",
    ("formation", "ddpg", True, "trajectory"): "Fig. 11",
    ("formation", "ddpg", True, "rewards"): "Fig. 12",
    ("formation", "ddpg", True, "wheels"): "Fig. 13",
    ("obstacles", "ddpg", True, "trajectory"): "Fig. 15",
    ("obstacles", "ddpg", True, "rewards"): "Fig. 16",
    ("obstacles", "ddpg", True, "wheels"): "Fig. 17",
    ("single", "ddpg", False, "surface"): "Fig. 18",
    ("single", "villela", False, "surface"): "Fig. 19",
    ("single", "overlay", False, "overlay"): "Fig. 20",
    ("obstacles", "overlay", True, "overlay"): "Fig. 21",
}

READING = {
    "trajectory": "position history; numbers are elapsed seconds, arrows the initial headings",
    "rewards": "rewards against time (R_l for the leader, R_f for the followers)",
    "wheels": "the leader's left and right wheel speeds",
    "overlay": "DDPG (dashed) over Villela (solid) from the same starts",
    "surface": "wheel speeds over (e, d) with the robot's (e, d) history in blue, its start in red",
}


@dataclass(frozen=True)
class ReportRun:
    scenario: str
    controller_set: str
    cooperative: bool
    result: RunResult

    @property
    def mode(self) -> str:
        return "coop" if self.cooperative else "noncoop"


@dataclass(frozen=True)
class FigureEntry:
    scenario: str
    kind: str
    path: Path
    caption: str


def report_plan(
    scenario: Scenario, controller_sets: Sequence[str] = CONTROLLER_SETS
) -> list[tuple[str, bool]]:
    """(controllers, cooperative) pairs to run: both modes when the scenario has followers."""
    modes = [False, True] if len(scenario.robots) > 1 else [scenario.formation.cooperative]
    return [(name, cooperative) for cooperative in modes for name in controller_sets]


def run_report_experiments(
    scenarios: Sequence[Scenario],
    duration: float | None = None,
    on_run: Callable[[str], None] | None = None,
    controller_sets: Sequence[str] = CONTROLLER_SETS,
) -> list[ReportRun]:
    """Every run of the report, seeded by each scenario's seed, as ``compare`` would run it."""
    runs = []
    for scenario in scenarios:
        for controller_set, cooperative in report_plan(scenario, controller_sets):
            variant = with_overrides(
                scenario, cooperative=cooperative, controller_set=controller_set, duration=duration
            )
            runs.append(ReportRun(scenario.name, controller_set, cooperative, run_scenario(variant)))
            if on_run is not None:
                on_run(f"{scenario.name} {controller_set} {'coop' if cooperative else 'noncoop'}")
    return runs


def _figure_caption(scenario: str, run_key: str, cooperative: bool, kind: str, text: str) -> str:
    paper = PAPER_FIGURES.get((scenario, run_key, cooperative, kind))
    return f"{text} — {READING[kind]}" + (f" (paper {paper})" if paper else "")


def _write_run_figures(run: ReportRun, folder: Path, formats: Sequence[str]) -> list[FigureEntry]:
    result = run.result
    label = f"{run.scenario}, {run.controller_set}, {'cooperative' if run.cooperative else 'non-cooperative'}"
    figures = {
        "trajectory": lambda: plot_trajectories(
            result.scenario, result.frames, title=f"{label}: position history"
        ),
        "rewards": lambda: plot_rewards(result.frames, title=f"{label}: rewards"),
        "wheels": lambda: plot_wheel_speeds(result.frames, 0, title=f"{label}: leader wheel speeds"),
    }
    entries = []
    for kind, build in figures.items():
        for fmt in formats:
            path = save_figure(build(), folder / f"{run.controller_set}_{run.mode}_{kind}.{fmt}")
            caption = _figure_caption(run.scenario, run.controller_set, run.cooperative, kind, label)
            entries.append(FigureEntry(run.scenario, kind, path, caption))
    return entries


def _write_overlays(runs: Sequence[ReportRun], folder: Path, formats: Sequence[str]) -> list[FigureEntry]:
    entries = []
    for cooperative in sorted({r.cooperative for r in runs}):
        by_set = {r.controller_set: r for r in runs if r.cooperative == cooperative}
        if not {"villela", "ddpg"} <= set(by_set):
            continue
        villela, ddpg = by_set["villela"].result, by_set["ddpg"].result
        mode = "coop" if cooperative else "noncoop"
        label = f"{runs[0].scenario}, {'cooperative' if cooperative else 'non-cooperative'}"
        for fmt in formats:
            figure = plot_trajectories(
                villela.scenario,
                villela.frames,
                overlay=ddpg.frames,
                label="Villela",
                overlay_label="DDPG",
                title=f"{label}: Villela (solid) and DDPG (dashed)",
            )
            path = save_figure(figure, folder / f"overlay_{mode}.{fmt}")
            entries.append(
                FigureEntry(
                    runs[0].scenario,
                    "overlay",
                    path,
                    _figure_caption(runs[0].scenario, "overlay", cooperative, "overlay", label),
                )
            )
    return entries


def _write_surfaces(runs: Sequence[ReportRun], folder: Path, formats: Sequence[str]) -> list[FigureEntry]:
    """Surfaces of each set's (e, d) position controller, with the single robot's or first follower's path."""
    entries = []
    for run in runs:
        if run.cooperative and any(
            r.controller_set == run.controller_set and not r.cooperative for r in runs
        ):
            continue  # one surface per controller set, from the non-cooperative run when there is one
        scenario = run.result.scenario
        robot_index = 0 if len(scenario.robots) == 1 else 1
        leader_config, follower_config = role_controllers(scenario, run.controller_set)
        config = leader_config if robot_index == 0 else follower_config
        if isinstance(config, DDPGControllerConfig):
            config = config.model_copy(update={"cooperative_policy": None})
        frames = run.result.frames
        path_e = [f.heading_error[robot_index] for f in frames]
        path_d = [f.distance_error[robot_index] for f in frames]
        surface = control_surface(
            make_controller(config, scenario.robot),
            wheel_limit=scenario.robot.max_wheel_speed,
            d_range=(0.0, max(1.0, 1.05 * max(path_d))),
        )
        wheels = np.array([f.wheel_speeds[robot_index] for f in frames])
        name = scenario.robots[robot_index].name
        label = f"{run.scenario}: {run.controller_set} control surface, path of {name}"
        for fmt in formats:
            figure = plot_control_surface(
                surface,
                title=label,
                path_e=path_e,
                path_d=path_d,
                path_wheels=wheels,
                z_limit=scenario.robot.max_wheel_speed,
            )
            path = save_figure(figure, folder / f"surface_{run.controller_set}.{fmt}")
            entries.append(
                FigureEntry(
                    run.scenario,
                    "surface",
                    path,
                    _figure_caption(run.scenario, run.controller_set, run.cooperative, "surface", label),
                )
            )
    return entries


TABLE_COLUMNS = ["scenario", "controllers", "cooperative", "robot", "role", "iae", "ise"]


def metric_rows(runs: Sequence[ReportRun]) -> list[list]:
    """IAE/ISE per robot, then the leader's and the formation's total, for every run."""
    rows = []
    for run in runs:
        m = run.result.metrics
        for robot in m.robots:
            rows.append(
                [
                    run.scenario,
                    run.controller_set,
                    run.cooperative,
                    robot.name,
                    robot.role,
                    robot.iae,
                    robot.ise,
                ]
            )
        rows.append(
            [
                run.scenario,
                run.controller_set,
                run.cooperative,
                "total",
                "formation",
                m.iae_total,
                m.ise_total,
            ]
        )
    return rows


def _write_table(rows: Sequence[Sequence], folder: Path, stem: str, title: str) -> tuple[Path, Path]:
    csv_path = folder / f"{stem}.csv"
    with csv_path.open("w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(TABLE_COLUMNS)
        writer.writerows(rows)
    md_path = folder / f"{stem}.md"
    md_path.write_text(f"# {title}\n\n" + markdown_table(TABLE_COLUMNS, rows) + "\n")
    return md_path, csv_path


def _table1_source(runs: Sequence[ReportRun]) -> tuple[ReportRun, ReportRun] | None:
    """The Villela and DDPG runs Table 1 compares: cooperative obstacles, else the first formation."""

    def pair(scenario: str, cooperative: bool) -> tuple[ReportRun, ReportRun] | None:
        found = {r.controller_set: r for r in runs if r.scenario == scenario and r.cooperative == cooperative}
        return (found["villela"], found["ddpg"]) if {"villela", "ddpg"} <= set(found) else None

    candidates = [("obstacles", True)] + [
        (r.scenario, True) for r in runs if len(r.result.scenario.robots) > 1
    ]
    candidates += [(r.scenario, r.cooperative) for r in runs]
    for scenario, cooperative in candidates:
        found = pair(scenario, cooperative)
        if found:
            return found
    return None


def write_table1(runs: Sequence[ReportRun], out: Path) -> dict | None:
    """Table 1 as Markdown and CSV: the paper's values and ratios beside ours (leader and formation)."""
    source = _table1_source(runs)
    if source is None:
        return None
    villela, ddpg = (r.result.metrics for r in source)

    def figures(m: RunMetrics) -> dict[str, float]:
        return {
            "leader_iae": m.leader.iae,
            "leader_ise": m.leader.ise,
            "total_iae": m.iae_total,
            "total_ise": m.ise_total,
        }

    ours = {"villela": figures(villela), "ddpg": figures(ddpg)}
    ratios = {key: ours["ddpg"][key] / ours["villela"][key] for key in ours["villela"]}
    paper_ratios = {
        index: PAPER_TABLE1["ddpg"][index] / PAPER_TABLE1["villela"][index] for index in ("iae", "ise")
    }
    summary = {
        "scenario": source[0].scenario,
        "cooperative": source[0].cooperative,
        "ours": ours,
        "ratios": ratios,
        "paper": {**PAPER_TABLE1, "ratio_iae": paper_ratios["iae"], "ratio_ise": paper_ratios["ise"]},
    }
    rows = [
        [index.upper(), PAPER_TABLE1["villela"][index], PAPER_TABLE1["ddpg"][index], paper_ratios[index]]
        + [
            value
            for scope in ("leader", "total")
            for value in (
                ours["villela"][f"{scope}_{index}"],
                ours["ddpg"][f"{scope}_{index}"],
                ratios[f"{scope}_{index}"],
            )
        ]
        for index in ("iae", "ise")
    ]
    header = [
        "index",
        "paper Villela",
        "paper DRL",
        "paper DRL/Villela",
        "our leader Villela",
        "our leader DDPG",
        "our leader DDPG/Villela",
        "our total Villela",
        "our total DDPG",
        "our total DDPG/Villela",
    ]
    with (out / "table1.csv").open("w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(header)
        writer.writerows(rows)
    mode = "cooperative" if source[0].cooperative else "non-cooperative"
    lines = [
        f"# Table 1: IAE and ISE, {source[0].scenario} ({mode})",
        "",
        "The paper's values come from CoppeliaSim with unpublished starting positions, so only the ratios "
        "compare. 'total' sums the three robots (the formation).",
        "",
        markdown_table(header, rows, digits=2),
    ]
    (out / "table1.md").write_text("\n".join(lines) + "\n")
    return summary


def write_report(
    scenarios: Sequence[Scenario],
    out: str | Path,
    *,
    formats: Sequence[str] = ("png",),
    duration: float | None = None,
    on_progress: Callable[[str], None] | None = None,
    controller_sets: Sequence[str] = CONTROLLER_SETS,
) -> Path:
    """Run every experiment and write the whole report into ``out``; returns the index.md path."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    names = [s.name for s in scenarios]
    if len(set(names)) != len(names):
        raise ValueError(f"scenario names must be unique in one report, got {names}")
    folders = {name: confined_path(out, name) for name in names}  # before any run: a name is a folder
    runs = run_report_experiments(scenarios, duration, on_progress, controller_sets)
    figures: list[FigureEntry] = []
    for scenario in scenarios:
        folder = folders[scenario.name]
        folder.mkdir(exist_ok=True)
        own = [r for r in runs if r.scenario == scenario.name]
        for run in own:
            figures += _write_run_figures(run, folder, formats)
        figures += _write_overlays(own, folder, formats)
        figures += _write_surfaces(own, folder, formats)
        _write_table(metric_rows(own), folder, "table", f"IAE and ISE per robot: {scenario.name}")
        if on_progress is not None:
            on_progress(f"{scenario.name} figures")
    table1 = write_table1(runs, out)
    metrics = [
        {
            "scenario": r.scenario,
            "controllers": r.controller_set,
            "cooperative": r.cooperative,
            "metrics": r.result.metrics.to_dict(),
        }
        for r in runs
    ]
    (out / "metrics.json").write_text(json.dumps({"runs": metrics, "table1": table1}, indent=2) + "\n")
    return _write_index(out, scenarios, runs, figures, table1)


def _write_index(
    out: Path,
    scenarios: Sequence[Scenario],
    runs: Sequence[ReportRun],
    figures: Sequence[FigureEntry],
    table1: dict | None,
) -> Path:
    lines = [
        "# khepera-lab report",
        "",
        "Regenerated by `khepera-lab report`; every run is seeded, so the numbers repeat exactly.",
        "",
    ]
    if table1:
        r, p = table1["ratios"], table1["paper"]
        lines += [
            "## Table 1",
            "",
            f"[table1.md](table1.md) ({table1['scenario']}, "
            f"{'cooperative' if table1['cooperative'] else 'non-cooperative'}):"
            f" DDPG/Villela IAE {r['leader_iae']:.2f} (leader), {r['total_iae']:.2f} (formation); ISE "
            f"{r['leader_ise']:.2f} (leader), {r['total_ise']:.2f} (formation). The paper: IAE "
            f"{p['ratio_iae']:.2f}, ISE {p['ratio_ise']:.2f}.",
            "",
        ]
    header = [
        "scenario",
        "controllers",
        "cooperative",
        "IAE total",
        "ISE total",
        "leader arrival (s)",
        "d_s max (m)",
        "collisions",
    ]
    rows = []
    for run in runs:
        m = run.result.metrics
        arrival = "never" if m.leader_arrival_time is None else f"{m.leader_arrival_time:.2f}"
        cells = [run.scenario, run.controller_set, run.cooperative, m.iae_total, m.ise_total]
        rows.append([*cells, arrival, m.d_s_max, m.collisions])
    lines += ["## Runs", "", markdown_table(header, rows)]
    if (out / "robustness" / "robustness.md").is_file():  # written by `evaluate --robustness --out OUT/robustness`
        lines += [
            "",
            "## Robustness",
            "",
            "Faults against the cooperative formation (`khepera-lab evaluate --robustness`): "
            "[robustness/robustness.md](robustness/robustness.md), ![robustness](robustness/robustness.png)",
        ]
    for scenario in scenarios:
        lines += [
            "",
            f"## {scenario.name}",
            "",
            " ".join(scenario.description.split()),
            "",
            f"Per-robot IAE/ISE: [{scenario.name}/table.md]({scenario.name}/table.md)",
            "",
        ]
        for entry in figures:
            if entry.scenario == scenario.name:
                relative = entry.path.relative_to(out).as_posix()
                lines.append(f"- [{relative}]({relative}): {entry.caption}")
    index = out / "index.md"
    index.write_text("\n".join(lines) + "\n")
    return index
