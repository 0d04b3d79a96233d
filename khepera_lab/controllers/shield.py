"""The shield: the forward speed a robot may keep so that no gap its IR sensors see closes below a limit.

A round differential-drive robot changes its distance to what sensor i (body angle phi_i) sees only by
driving: the gap shrinks at v·cos(phi_i), whatever the turn rate. Asking every seen gap to lose at most
``decay`` of its excess over ``min_gap`` per control period,

    v·cos(phi_i)·Ts <= decay·(g_i - min_gap),

is a discrete-time control barrier function on v alone (Ames et al., "Control Barrier Functions:
Theory and Applications", ECC 2019): the smallest change to the commanded wheels that keeps the robot
out of contact with what it sees, acting only within a few centimetres of it. The turn rate passes
unchanged, so the position controller and the avoidance layer can still turn the robot away.

The rays are 45° apart, so a small cylinder or a box's corner can reach the body between two of them
unseen; with ``known_obstacles`` the same barrier also holds for the true gap to every mapped obstacle
(:func:`map_gaps`), whose nearest point moves exactly as the rays assume: for a convex obstacle the gap
shrinks at v·cos(phi) with phi the body angle of its nearest point.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

from khepera_lab.model.scenario import BoxObstacle, CylinderObstacle, SafetyConfig

_SIDEWAYS = 1e-6
"""|cos phi| below this: a sensor looking straight sideways, which driving neither opens nor closes."""


MAP_REACH = 0.1
"""Mapped obstacles whose surface is farther than this from the body (m) cannot bind in one step."""


def map_gaps(
    pose: Sequence[float], obstacles: Sequence[BoxObstacle | CylinderObstacle], body_radius: float
) -> list[tuple[float, float]]:
    """(true gap in m, body angle in rad of its nearest point) to each mapped obstacle near a robot at
    ``pose`` (x, y, theta); a gap is negative when the body overlaps the obstacle."""
    x, y, theta = pose
    near = []
    for obstacle in obstacles:
        dx, dy = obstacle.x - x, obstacle.y - y
        centre = math.hypot(dx, dy)
        if centre - obstacle.reach - body_radius > MAP_REACH:
            continue
        if isinstance(obstacle, CylinderObstacle):
            gap = centre - obstacle.radius - body_radius
            angle = math.atan2(dy, dx)
        else:
            # The robot's centre in the box's frame, clamped to the box: the box's nearest point.
            c, s = math.cos(obstacle.angle), math.sin(obstacle.angle)
            u, v = -(c * dx + s * dy), -(-s * dx + c * dy)
            nu = min(max(u, -obstacle.width / 2), obstacle.width / 2)
            nv = min(max(v, -obstacle.height / 2), obstacle.height / 2)
            px, py = obstacle.x + c * nu - s * nv, obstacle.y + s * nu + c * nv
            gap = math.hypot(px - x, py - y) - body_radius
            angle = math.atan2(py - y, px - x) if (nu, nv) != (u, v) else math.atan2(dy, dx)
        near.append((gap, angle - theta))
    return near


def _bound(
    lowest: float, highest: float, gap: float, angle: float, kept: float, period: float, decay: float
) -> tuple[float, float]:
    """The bounds tightened by one gap at body angle ``angle`` that must stay above ``kept``."""
    along = math.cos(angle)
    if abs(along) < _SIDEWAYS:
        return lowest, highest
    allowed = decay * (gap - kept) / (period * abs(along))
    if along > 0:
        return lowest, min(highest, allowed)
    return max(lowest, -allowed), highest


def forward_speed_bounds(
    distances: Sequence[float],
    angles: Sequence[float],
    period: float,
    config: SafetyConfig,
    known: Sequence[tuple[float, float]] = (),
) -> tuple[float, float]:
    """(lowest, highest) forward speed (m/s) the seen gaps, and the ``known`` (gap, angle) pairs of
    :func:`map_gaps`, allow; (-inf, inf) when nothing is near."""
    lowest, highest = -math.inf, math.inf
    for gap, angle in zip(distances, angles, strict=True):
        lowest, highest = _bound(lowest, highest, gap, angle, config.min_gap, period, config.decay)
    for gap, angle in known:
        lowest, highest = _bound(lowest, highest, gap, angle, config.map_min_gap, period, config.decay)
    return lowest, highest


def shield_wheels(
    v_left: float,
    v_right: float,
    distances: Sequence[float],
    angles: Sequence[float],
    period: float,
    config: SafetyConfig,
    known: Sequence[tuple[float, float]] = (),
) -> tuple[float, float]:
    """The wheel speeds with the forward speed clamped to what the seen (and ``known``) gaps allow,
    the turn kept.

    Squeezed from both sides (the bounds cross), the robot stops driving and only turns.
    """
    lowest, highest = forward_speed_bounds(distances, angles, period, config, known)
    forward = 0.5 * (v_left + v_right)
    clamped = 0.0 if lowest > highest else min(max(forward, lowest), highest)
    if clamped == forward:
        return v_left, v_right
    shift = clamped - forward
    return v_left + shift, v_right + shift
