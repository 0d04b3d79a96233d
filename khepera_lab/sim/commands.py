"""Commands: the only way to change a running Simulation from outside its stepping thread.

Any thread may ``Simulation.submit()`` one; the stepping thread applies it between two control steps.
Each is a small frozen dataclass. :func:`precheck` refuses plainly wrong values at submission, so that the
caller (a browser's callback) hears about them at once; a command that fails when applied becomes a
``rejected`` :class:`~khepera_lab.sim.frame.Event` in the next Frame instead.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from khepera_lab.model.scenario import (
    BoxObstacle,
    ControllerConfig,
    CylinderObstacle,
    FaultsConfig,
    FormationShape,
    RobotFault,
    Scenario,
    Slot,
)


class CommandError(ValueError):
    """A command that cannot be applied; the message says why. The world is left unchanged."""


@dataclass(frozen=True)
class SetTarget:
    """Move the leader's goal."""

    x: float
    y: float


@dataclass(frozen=True)
class MoveObstacle:
    """Move (and, for a box, turn) an obstacle; robots react on the next substep."""

    name: str
    x: float
    y: float
    angle: float | None = None


@dataclass(frozen=True)
class AddObstacle:
    obstacle: BoxObstacle | CylinderObstacle


@dataclass(frozen=True)
class RemoveObstacle:
    name: str


@dataclass(frozen=True)
class SetController:
    """Swap the controller of one robot (by index or name) or of a role (``leader``/``followers``)."""

    who: int | str
    config: ControllerConfig


@dataclass(frozen=True)
class SetCooperative:
    cooperative: bool


@dataclass(frozen=True)
class SetAvoidance:
    """Switch the Braitenberg layer on or off for every robot."""

    enabled: bool


@dataclass(frozen=True)
class SetFormation:
    """A named shape with spacing, or explicit slots (then ``shape`` is ignored)."""

    shape: FormationShape | None = None
    spacing: float | None = None
    slots: tuple[Slot, ...] | None = None


@dataclass(frozen=True)
class SetFaults:
    """Sensor and radio faults from the next step on (robot faults in it are ignored: see InjectFault)."""

    faults: FaultsConfig


@dataclass(frozen=True)
class InjectFault:
    """Make a robot fault happen now (its ``at`` is ignored)."""

    fault: RobotFault


@dataclass(frozen=True)
class Reset:
    """Start over from the scenario (a new one if given), seed included."""

    scenario: Scenario | None = None


Command = (
    SetTarget
    | MoveObstacle
    | AddObstacle
    | RemoveObstacle
    | SetController
    | SetCooperative
    | SetAvoidance
    | SetFormation
    | SetFaults
    | InjectFault
    | Reset
)


def precheck(command: Command, scenario: Scenario) -> None:
    """Reject commands whose values are plainly wrong before they reach the simulation thread."""
    numbers: dict[str, float] = {}
    if isinstance(command, SetTarget | MoveObstacle):
        numbers = {"x": command.x, "y": command.y}
        if isinstance(command, MoveObstacle) and command.angle is not None:
            numbers["angle"] = command.angle
    for name, value in numbers.items():
        if not isinstance(value, int | float) or not math.isfinite(value):
            raise CommandError(f"{type(command).__name__}.{name} must be a finite number, got {value!r}")
    if isinstance(command, SetTarget | MoveObstacle) and not scenario.arena.contains(command.x, command.y):
        raise CommandError(
            f"{type(command).__name__}: ({command.x:.3f}, {command.y:.3f}) is outside the "
            f"{scenario.arena.width} x {scenario.arena.height} m arena"
        )
    if isinstance(command, SetFaults) and not isinstance(command.faults, FaultsConfig):
        raise CommandError(f"SetFaults needs a FaultsConfig, got {type(command.faults).__name__}")
    if isinstance(command, InjectFault) and not isinstance(command.fault, RobotFault):
        raise CommandError(f"InjectFault needs a RobotFault, got {type(command.fault).__name__}")
    if isinstance(command, SetFormation) and command.spacing is not None and not command.spacing > 0:
        raise CommandError(f"formation spacing must be > 0, got {command.spacing}")
