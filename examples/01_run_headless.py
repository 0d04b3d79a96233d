"""01 · Run a built-in scenario headless and read its Frames.

Shows the core loop without a browser: load a scenario, make a ``Simulation``, call ``step()`` and read
the immutable ``Frame`` it returns (here the distance error d, the heading error e of each robot and
the formation error d_s; distances in m, angles in rad), then the run's metrics (IAE, ISE, arrival) from all the frames.

Run it from the repository root::

    python examples/01_run_headless.py              # the whole scenario (60 s of simulated time)
    python examples/01_run_headless.py 5            # only the first 5 simulated seconds
"""

from __future__ import annotations

import sys

from khepera_lab.experiments.metrics import compute_metrics, format_metrics
from khepera_lab.model.scenario import load_scenario
from khepera_lab.sim.simulation import Simulation


def main(seconds: float | None = None) -> None:
    """Run the ``formation`` scenario for ``seconds`` (its whole duration by default) and print it."""
    scenario = load_scenario("formation")  # a leader and two followers; see `khepera-lab scenarios`
    simulation = Simulation(scenario)
    steps = scenario.steps if seconds is None else round(seconds / scenario.control_period)
    print_every = max(1, steps // 5)

    frames = []
    for _ in range(steps):
        frame = simulation.step()  # one control period (Ts = 0.05 s) later
        frames.append(frame)
        if frame.step % print_every == 0:
            errors = "  ".join(
                f"{name} d={d:.3f} e={e:+.2f}"
                for name, d, e in zip(frame.names, frame.distance_error, frame.heading_error, strict=True)
            )
            print(f"t={frame.time:5.2f} s  {errors}  d_s={frame.d_s:.3f}")

    print()
    print(format_metrics(compute_metrics(frames)))


if __name__ == "__main__":
    main(float(sys.argv[1]) if len(sys.argv) > 1 else None)
