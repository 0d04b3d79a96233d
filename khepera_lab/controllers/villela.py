"""Villela's position control law (paper eq. 4-5) and its cooperative leader form (paper eq. 6).

    V = max(sat_[0, V_max](K_p·d - K_f·d_s), min(floor, V_0)),  K_p = V_max / K_r
    omega = omega_max · sin(e) · V / V_0           (with d_s = 0: V_max if d > K_r, else V_max·d/K_r, eq. 4)
    v_left, v_right = V ∓ omega·L/2                             (CCW-positive omega)

V_0 is eq. 4's speed (d_s = 0), so V / V_0 is 1 for a follower or a leader that need not wait. A waiting
cooperative leader (V / V_0 < 1) also turns that much slower, and stands still while V = 0: turning in
place would swing every slot around it (the followers would chase slots that keep moving) and, with the
Braitenberg layer reacting to a follower beside it, can cancel out into a standstill that never ends.
The robot stops (both wheels 0) inside ``stop_radius`` of its target. ``floor`` (0 by default: the
paper's law) keeps a waiting leader creeping instead, as the DDPG leader's law prior does; the liveness
fallback's law has it (``FallbackConfig``).
"""

from __future__ import annotations

import math

from khepera_lab.controllers.base import Observation, register_controller
from khepera_lab.model.robot import KheperaIV, unicycle_to_wheels
from khepera_lab.model.scenario import VillelaControllerConfig


class VillelaController:
    name = "villela"

    def __init__(self, config: VillelaControllerConfig, axle_length: float) -> None:
        self.v_max = config.v_max
        self.omega_max = config.omega_max
        self.k_r = config.k_r
        self.k_p = config.v_max / config.k_r
        self.k_f = config.k_f
        self.floor = config.floor
        self.stop_radius = config.stop_radius
        self.axle_length = axle_length

    def linear_speed(self, d: float, d_s: float = 0.0) -> float:
        """V of eq. 4, or of eq. 6 when d_s > 0 (only a cooperative leader is given d_s), at least
        min(``floor``, V of eq. 4) then."""
        speed = min(self.v_max, max(0.0, self.k_p * d - self.k_f * d_s))
        if d_s <= 0.0 or self.floor <= 0.0:
            return speed
        return max(speed, min(self.floor, self.v_max, self.k_p * d))

    def wheel_speeds(self, observation: Observation) -> tuple[float, float]:
        if observation.d < self.stop_radius:
            return 0.0, 0.0
        v = self.linear_speed(observation.d, observation.d_s)
        omega = self.omega_max * math.sin(observation.e)
        if observation.d_s > 0.0:
            free = self.linear_speed(observation.d)
            omega *= v / free if free > 0.0 else 0.0
        return unicycle_to_wheels(v, omega, self.axle_length)

    def reset(self) -> None:
        pass


@register_controller("villela")
def _build(config: VillelaControllerConfig, robot: KheperaIV) -> VillelaController:
    return VillelaController(config, robot.axle_length)
