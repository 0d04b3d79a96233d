"""What cooperation survives: the evaluation suite under a lossy radio and noisy IR sensors.

``khepera-lab evaluate --robustness`` runs every layout of the suite, cooperative, under each controller
set at each fault level of two families: packet loss on the leader ↔ follower radio (0, 0.1, 0.3, 0.5,
0.8; each message lost independently, see :mod:`khepera_lab.sim.faults`) and IR noise (off; the Webots
table's distance-dependent noise; the table's noise plus 10 % sensor dropout). It writes one row per
(set, family, level) with the median and mean total IAE, the mean of each run's max d_s, arrivals,
collisions and follower drops, as CSV, JSON, Markdown and a figure.
"""

from __future__ import annotations

import csv
import json
import statistics
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

from khepera_lab.controllers.sets import ControllerSet
from khepera_lab.experiments.evaluation import run_layout
from khepera_lab.experiments.layouts import SuiteConfig, generate_layout
from khepera_lab.model.scenario import FaultsConfig

PACKET_LOSS = (0.0, 0.1, 0.3, 0.5, 0.8)
IR_NOISE = (
    ("off", FaultsConfig()),
    ("Webots table", FaultsConfig(ir_table_noise=True)),
    ("table + 10% dropout", FaultsConfig(ir_table_noise=True, ir_dropout=0.1)),
)


@dataclass(frozen=True)
class RobustnessRow:
    controllers: str
    family: str
    level: str
    x: float
    layouts: int
    arrived: int
    median_total_iae: float
    mean_total_iae: float
    mean_d_s_max: float
    collisions: int
    follower_drops: int


def fault_levels() -> list[tuple[str, str, float, FaultsConfig]]:
    """(family, level label, x position, faults) of every level the sweep runs."""
    levels = [("packet loss", f"{p:g}", p, FaultsConfig(packet_loss=p)) for p in PACKET_LOSS]
    levels += [("IR noise", label, float(k), faults) for k, (label, faults) in enumerate(IR_NOISE)]
    return levels


def run_robustness(
    suite: SuiteConfig,
    controller_sets: Sequence[str | ControllerSet],
    *,
    on_run: Callable[[], None] | None = None,
) -> list[RobustnessRow]:
    """Every layout of ``suite`` (its seed, count and settings: the fallback, the reversal hysteresis, the
    slot tolerance, the formation's frame, as the suite runs them; its own faults are replaced by the
    sweep's), cooperative, under every set at every level (the no-fault runs of both families are the
    same runs and are run once)."""
    scenarios = [generate_layout(suite.seed, index, suite) for index in range(suite.layouts)]
    cache: dict[tuple[str, str], list] = {}
    rows = []
    for family, label, x, faults in fault_levels():
        for controller_set in controller_sets:
            name = controller_set if isinstance(controller_set, str) else controller_set.name
            key = (name, faults.model_dump_json())
            if key not in cache:
                runs = []
                for index, scenario in enumerate(scenarios):
                    faulty = scenario.model_copy(update={"faults": faults})
                    runs.append(run_layout(faulty, index, controller_set, True))
                    if on_run is not None:
                        on_run()
                cache[key] = runs
            runs = cache[key]
            totals = [run.total_iae for run in runs]
            rows.append(
                RobustnessRow(
                    controllers=name,
                    family=family,
                    level=label,
                    x=x,
                    layouts=len(runs),
                    arrived=sum(run.arrived for run in runs),
                    median_total_iae=statistics.median(totals),
                    mean_total_iae=statistics.fmean(totals),
                    mean_d_s_max=statistics.fmean(run.d_s_max for run in runs),
                    collisions=sum(run.collisions for run in runs),
                    follower_drops=sum(run.follower_drops for run in runs),
                )
            )
    return rows


HEADER = (
    "controllers",
    "fault",
    "level",
    "arrived",
    "median total IAE",
    "mean total IAE",
    "mean max d_s (m)",
    "collisions",
    "follower drops",
)


def write_robustness(rows: Sequence[RobustnessRow], out: str | Path, suite: SuiteConfig) -> dict[str, Path]:
    """robustness.csv, .json, .md and .png in ``out``, for the sweep over ``suite``."""
    from khepera_lab.experiments.plotting import plot_robustness
    from khepera_lab.experiments.tables import markdown_table

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    paths = {name: out / f"robustness.{name}" for name in ("csv", "json", "md", "png")}
    with paths["csv"].open("w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(list(asdict(rows[0]).keys()))
        writer.writerows(list(asdict(row).values()) for row in rows)
    paths["json"].write_text(
        json.dumps({"seed": suite.seed, "layouts": suite.layouts, "fallback": suite.fallback,
                    "pass_by": suite.pass_by, "drift": suite.drift, "reversal_hold": suite.reversal_hold,
                    "slot_tolerance": suite.slot_tolerance, "formation_frame": suite.formation_frame,
                    "pass_clearance": suite.pass_clearance,
                    "rows": [asdict(r) for r in rows]}, indent=2) + "\n"
    )
    table = markdown_table(
        HEADER,
        [
            [
                r.controllers,
                r.family,
                r.level,
                f"{r.arrived}/{r.layouts}",
                r.median_total_iae,
                r.mean_total_iae,
                r.mean_d_s_max,
                r.collisions,
                r.follower_drops,
            ]
            for r in rows
        ],
        right_aligned=(3, 4, 5, 6, 7, 8),
    )
    paths["md"].write_text(
        f"# Robustness: {suite.layouts} layouts of seed {suite.seed}, cooperative\n\n{table}\n\n"
        "![robustness](robustness.png)\n"
    )
    plot_robustness(rows, paths["png"])
    return paths
