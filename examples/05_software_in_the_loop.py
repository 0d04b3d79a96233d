"""05 · Software in the loop: the robot program in C drives the simulated robots.

Exports the shipped policies as C (``khepera-lab export``), builds the Khepera IV robot program of
``deploy/khepera4`` with its simulator bridge (``make sim``: needs ``cc`` and ``make``), runs one program
per robot against the pymunk world (their radio over UDP on 127.0.0.1), runs the same scenario with the
lab's Python controllers, and prints how far apart the two closed loops are; then draws both trajectories.
This is the check to make before a policy drives a real robot (``deploy/khepera4/README.md``).

Run it from the repository root::

    python examples/05_software_in_the_loop.py                      # formation, cooperative, 30 s
    python examples/05_software_in_the_loop.py single 30 sil.png    # a scenario, seconds, the figure
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

from khepera_lab.deploy.sil import run_in_the_loop
from khepera_lab.experiments.plotting import plot_trajectories, save_figure
from khepera_lab.experiments.runs import with_overrides
from khepera_lab.model.scenario import load_scenario


def main(name: str = "formation", seconds: float = 30.0, figure: str = "runs/sil/sil.png") -> None:
    """Run ``name`` (cooperative when it has followers) for ``seconds`` both ways; print and draw them."""
    loaded = load_scenario(name)
    scenario = with_overrides(loaded, cooperative=len(loaded.robots) > 1, duration=seconds)
    with tempfile.TemporaryDirectory() as build:
        comparison = run_in_the_loop(scenario, Path(build))
    error = comparison.position_error
    for k, robot in enumerate(comparison.reference[0].names):
        print(f"{robot}: largest gap between the C program's and Python's positions {error[:, k].max() * 1000:.3f} mm")
    steps = comparison.arrival(comparison.reference), comparison.arrival(comparison.programs)
    print(f"leader arrives at step {steps[0]} (Python) and {steps[1]} (C program), Ts = {scenario.control_period} s")
    Path(figure).parent.mkdir(parents=True, exist_ok=True)
    title = f"{name}: Python (solid), the C program via the bridge (dashed); largest gap {error.max() * 1000:.2f} mm"
    drawn = plot_trajectories(
        scenario, comparison.reference, overlay=comparison.programs, label="Python", overlay_label="C", title=title
    )
    print(f"wrote {save_figure(drawn, figure)}")


if __name__ == "__main__":
    arguments = sys.argv[1:]
    main(*(arguments[:1]), *(float(a) for a in arguments[1:2]), *(arguments[2:3]))
