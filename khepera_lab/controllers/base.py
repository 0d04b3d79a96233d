"""What every controller sees and returns, and the registry that builds them from scenario configs."""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple, Protocol, runtime_checkable

from khepera_lab.model.robot import KheperaIV


class Observation(NamedTuple):
    """One robot's view of the world at one control step (immutable; a NamedTuple because one is built
    per robot per step).

    ``e`` is the heading error to its target in (-pi, pi] and ``d`` the distance to it (m). ``d_s`` is
    the followers' summed distance error, non-zero only for a cooperative leader (paper eq. 7).
    ``ir_distance`` lets a controller see obstacles itself (the Braitenberg layer runs after it anyway).
    """

    d: float
    e: float
    d_s: float = 0.0
    cooperative: bool = False
    role: str = "leader"
    x: float = 0.0
    y: float = 0.0
    theta: float = 0.0
    target_x: float = 0.0
    target_y: float = 0.0
    time: float = 0.0
    ir_distance: tuple[float, ...] = ()
    """The 8 distances the IR sensors report (m), in firmware order; for IR-aware controllers."""


@runtime_checkable
class Controller(Protocol):
    """Maps one robot's observation to wheel speeds (v_left, v_right) in m/s, before saturation."""

    name: str

    def wheel_speeds(self, observation: Observation) -> tuple[float, float]: ...

    def reset(self) -> None: ...


ControllerFactory = Callable[[object, KheperaIV], Controller]
_REGISTRY: dict[str, ControllerFactory] = {}


def register_controller(type_name: str) -> Callable[[ControllerFactory], ControllerFactory]:
    """Register a factory ``(config, robot) -> Controller`` under the config's ``type`` name."""

    def decorate(factory: ControllerFactory) -> ControllerFactory:
        _REGISTRY[type_name] = factory
        return factory

    return decorate


def unregister_controller(type_name: str) -> None:
    """Forget a registered controller type (tests and plugins that clean up after themselves)."""
    _REGISTRY.pop(type_name, None)


def controller_names() -> list[str]:
    """The registered controller type names."""
    return sorted(_REGISTRY)


def make_controller(config: object, robot: KheperaIV) -> Controller:
    """Build the controller a scenario config describes (its ``type`` field picks the factory)."""
    type_name = getattr(config, "type", None)
    factory = _REGISTRY.get(type_name)  # type: ignore[arg-type]
    if factory is None:
        raise ValueError(f"unknown controller type {type_name!r} (known: {', '.join(controller_names())})")
    return factory(config, robot)


class ExternalWheels:
    """A controller whose wheel speeds are set from outside between steps (``action``): an agent's action
    in an environment, or an external robot program's answer through the simulator bridge."""

    name = "external"

    def __init__(self) -> None:
        self.action = (0.0, 0.0)

    def wheel_speeds(self, observation: Observation) -> tuple[float, float]:
        return self.action

    def reset(self) -> None:
        self.action = (0.0, 0.0)


class StoppedController:
    """What a failed robot runs until its controller is set again or the simulation resets."""

    name = "stopped"

    def wheel_speeds(self, observation: Observation) -> tuple[float, float]:
        return 0.0, 0.0

    def reset(self) -> None:
        pass
