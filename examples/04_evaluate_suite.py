"""04 · Evaluate the formation controllers on the seeded layout suite.

The suite is a family of random formation layouts (a leader, 2 to 4 followers in a wedge, line or
column, 0 to 4 obstacles) that follows from a seed alone, so the same seed gives the same table on
every machine. Each layout runs under each controller set (here the paper's two: ``villela`` and the
trained ``ddpg`` policies) with cooperation on, and the summary compares them: arrivals, median IAE,
the formation's worst error d_s, collisions, stalls, and how often DDPG beats Villela on a layout.

This is what ``khepera-lab evaluate`` does with 50 layouts, both cooperation modes and output files.

Run it from the repository root::

    python examples/04_evaluate_suite.py            # 3 layouts (about 20 s)
    python examples/04_evaluate_suite.py 10         # 10 layouts
"""

from __future__ import annotations

import sys

from khepera_lab.experiments.evaluation import (
    SUMMARY_HEADER,
    LayoutRun,
    SuiteConfig,
    run_suite,
    summarise,
    summary_rows,
)
from khepera_lab.experiments.tables import markdown_table


def main(layouts: int = 3, seed: int = 2025) -> None:
    """Run ``layouts`` layouts of suite ``seed`` under Villela and DDPG, cooperative, and print the table."""
    config = SuiteConfig(seed=seed, layouts=layouts)

    def show(run: LayoutRun) -> None:
        arrival = "never" if run.arrival_time is None else f"{run.arrival_time:.1f} s"
        print(
            f"layout {run.layout}: {run.followers} followers, {run.obstacles} obstacles, {run.controllers:<7} "
            f"total IAE {run.total_iae:6.2f}, leader arrived {arrival}"
        )

    runs = run_suite(config, controller_sets=("villela", "ddpg"), modes=(True,), on_run=show)
    print()
    print(markdown_table(SUMMARY_HEADER, summary_rows(summarise(runs))))


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 3)
