"""The constant controller: fixed wheel speeds from the scenario, for kinematics checks and teaching."""

from __future__ import annotations

from khepera_lab.controllers.base import Observation, register_controller
from khepera_lab.model.robot import KheperaIV
from khepera_lab.model.scenario import ConstantControllerConfig


class ConstantController:
    name = "constant"

    def __init__(self, config: ConstantControllerConfig) -> None:
        self.v_left = config.v_left
        self.v_right = config.v_right

    def wheel_speeds(self, observation: Observation) -> tuple[float, float]:
        return self.v_left, self.v_right

    def reset(self) -> None:
        pass


@register_controller("constant")
def _build(config: ConstantControllerConfig, robot: KheperaIV) -> ConstantController:
    return ConstantController(config)
