"""02 · Write a controller of your own, register it, and race it against Villela's law.

A controller is any object with a ``name``, ``wheel_speeds(observation) -> (v_left, v_right)`` (m/s)
and ``reset()``. ``register_controller("type")`` files a factory under a config ``type`` name, so that
``make_controller(config, robot)`` builds it from any config whose ``type`` is that name, as it builds
the built-in ``villela``, ``ddpg`` and ``constant`` controllers. The simulation's Braitenberg layer and
wheel saturation still act after your controller, as they do after Villela's.

The controller here turns on the spot until it faces its target, then drives straight at it. Both
controllers drive every robot of the ``formation`` scenario; the lower IAE (the integral of each
robot's distance error over the run) is the better one.

Run it from the repository root::

    python examples/02_custom_controller.py         # the whole scenario (60 s of simulated time)
    python examples/02_custom_controller.py 10      # only the first 10 simulated seconds
"""

from __future__ import annotations

import math
import sys
from dataclasses import dataclass

from khepera_lab.controllers import Observation, make_controller, register_controller
from khepera_lab.experiments.metrics import RunMetrics, compute_metrics
from khepera_lab.model.robot import KheperaIV, unicycle_to_wheels
from khepera_lab.model.scenario import Scenario, load_scenario
from khepera_lab.sim.simulation import Simulation


@dataclass(frozen=True)
class TurnThenGoConfig:
    """The settings of our controller; ``type`` is the name it is registered under."""

    type: str = "turn_then_go"
    speed: float = 0.05  # m/s when driving
    turn_rate: float = 1.0  # rad/s when turning on the spot
    aligned: float = 0.2  # rad: heading errors below this count as facing the target
    stop_radius: float = 0.01  # m: close enough, stand still


class TurnThenGo:
    """Turn on the spot until the target is ahead, then drive at it (slowing down over the last 10 cm)."""

    name = "turn_then_go"

    def __init__(self, config: TurnThenGoConfig, axle_length: float) -> None:
        self.config = config
        self.axle_length = axle_length

    def wheel_speeds(self, observation: Observation) -> tuple[float, float]:
        c = self.config
        if observation.d < c.stop_radius:
            return 0.0, 0.0
        if abs(observation.e) > c.aligned:  # e > 0: the target is to the left, turn counter-clockwise
            return unicycle_to_wheels(0.0, math.copysign(c.turn_rate, observation.e), self.axle_length)
        v = c.speed * min(1.0, observation.d / 0.1)
        return unicycle_to_wheels(v, 2.0 * observation.e, self.axle_length)  # steer out what is left

    def reset(self) -> None:
        pass


@register_controller("turn_then_go")
def build_turn_then_go(config: TurnThenGoConfig, robot: KheperaIV) -> TurnThenGo:
    """The factory the registry calls with a config of type ``turn_then_go`` and the robot model."""
    return TurnThenGo(config, robot.axle_length)


def race(scenario: Scenario, config: object | None, steps: int) -> RunMetrics:
    """Run ``scenario`` for ``steps`` steps, every robot driven by ``config`` (None: the scenario's own)."""
    simulation = Simulation(scenario)
    if config is not None:
        for index in range(len(scenario.robots)):
            simulation.install_controller(index, make_controller(config, scenario.robot))
    return compute_metrics(simulation.run(steps))


def main(seconds: float | None = None) -> None:
    """Race our controller against the scenario's Villela controllers and print both IAEs."""
    scenario = load_scenario("formation")  # drives every robot with Villela's law
    steps = scenario.steps if seconds is None else round(seconds / scenario.control_period)
    for label, config in (("villela", None), ("turn_then_go", TurnThenGoConfig())):
        metrics = race(scenario, config, steps)
        per_robot = ", ".join(f"{r.name} {r.iae:.2f}" for r in metrics.robots)
        arrival = "never" if metrics.leader_arrival_time is None else f"{metrics.leader_arrival_time:.1f} s"
        print(f"{label:<13} total IAE {metrics.iae_total:7.2f}  ({per_robot});  leader arrived: {arrival}")


if __name__ == "__main__":
    main(float(sys.argv[1]) if len(sys.argv) > 1 else None)
