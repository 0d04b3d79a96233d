"""The shield: the forward speed a robot may keep so that no gap its IR sensors see closes below a limit.

A round differential-drive robot changes its distance to what sensor i (body angle phi_i) sees only by
driving: the gap shrinks at v·cos(phi_i), whatever the turn rate. Asking every seen gap to lose at most
``decay`` of its excess over ``min_gap`` per control period,

    v·cos(phi_i)·Ts <= decay·(g_i - min_gap),

is a discrete-time control barrier function on v alone (Ames et al., "Control Barrier Functions:
Theory and Applications", ECC 2019): the smallest change to the commanded wheels that keeps the robot
out of contact with what it sees, acting only within a few centimetres of it. The turn rate passes
unchanged, so the position controller and the avoidance layer can still turn the robot away.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

from khepera_lab.model.scenario import SafetyConfig

_SIDEWAYS = 1e-6
"""|cos phi| below this: a sensor looking straight sideways, which driving neither opens nor closes."""


def forward_speed_bounds(
    distances: Sequence[float], angles: Sequence[float], period: float, config: SafetyConfig
) -> tuple[float, float]:
    """(lowest, highest) forward speed (m/s) the seen gaps allow; (-inf, inf) when nothing is near."""
    lowest, highest = -math.inf, math.inf
    for gap, angle in zip(distances, angles, strict=True):
        along = math.cos(angle)
        if abs(along) < _SIDEWAYS:
            continue
        allowed = config.decay * (gap - config.min_gap) / (period * abs(along))
        if along > 0:
            highest = min(highest, allowed)
        else:
            lowest = max(lowest, -allowed)
    return lowest, highest


def shield_wheels(
    v_left: float,
    v_right: float,
    distances: Sequence[float],
    angles: Sequence[float],
    period: float,
    config: SafetyConfig,
) -> tuple[float, float]:
    """The wheel speeds with the forward speed clamped to what the seen gaps allow, the turn kept.

    Squeezed from both sides (the bounds cross), the robot stops driving and only turns.
    """
    lowest, highest = forward_speed_bounds(distances, angles, period, config)
    forward = 0.5 * (v_left + v_right)
    clamped = 0.0 if lowest > highest else min(max(forward, lowest), highest)
    if clamped == forward:
        return v_left, v_right
    shift = clamped - forward
    return v_left + shift, v_right + shift
