"""Leader-follower formation (paper §2.4): slots in the leader's frame, errors d and e, and d_s.

A follower's target point is its slot, ``p_leader + rho·(cos(theta_leader + phi), sin(theta_leader + phi))``;
``d_s`` is the sum of the followers' distance errors (paper eq. 7).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import NamedTuple

from khepera_lab.model.robot import wrap_angle
from khepera_lab.model.scenario import FormationConfig, FormationShape, Slot

_BEHIND_LEFT = math.pi - math.pi / 4
_DIAGONAL = math.sqrt(2.0)


def shape_slots(shape: FormationShape, spacing: float, followers: int) -> list[Slot]:
    """The slots of a named shape for ``followers`` robots, ``spacing`` metres apart.

    * ``wedge``: alternately behind-left and behind-right at ±135°, each rank one spacing further.
    * ``line``: abreast, alternately left and right at ±90°.
    * ``column``: one behind the other.
    * ``diamond``: groups of three (behind-left, behind-right, tail), each group one diamond further back.
    * ``circle``: evenly spaced on a circle of radius ``spacing`` around the leader, the front left free.
    """
    slots: list[Slot] = []
    for k in range(followers):
        side = 1.0 if k % 2 == 0 else -1.0
        rank = k // 2 + 1
        if shape == "wedge":
            slots.append(Slot(rho=rank * spacing, phi=side * _BEHIND_LEFT))
        elif shape == "line":
            slots.append(Slot(rho=rank * spacing, phi=side * math.pi / 2))
        elif shape == "column":
            slots.append(Slot(rho=(k + 1) * spacing, phi=math.pi))
        elif shape == "diamond":
            group, member = divmod(k, 3)
            depth = group * _DIAGONAL * spacing  # how far back this group's diamond starts
            if member == 2:
                slots.append(Slot(rho=depth + _DIAGONAL * spacing, phi=math.pi))
            else:
                bx = -depth - spacing / _DIAGONAL
                by = (1.0 if member == 0 else -1.0) * spacing / _DIAGONAL
                slots.append(Slot(rho=math.hypot(bx, by), phi=math.atan2(by, bx)))
        elif shape == "circle":
            phi = wrap_angle(math.tau * (k + 1) / (followers + 1))
            slots.append(Slot(rho=spacing, phi=phi))
        else:
            raise ValueError(f"unknown formation shape {shape!r}")
    return slots


def formation_slots(config: FormationConfig, followers: int) -> tuple[Slot, ...]:
    """Explicit slots when given, else the named shape's."""
    if config.slots is not None:
        if len(config.slots) != followers:
            raise ValueError(f"{len(config.slots)} explicit slots for {followers} followers")
        return tuple(config.slots)
    assert config.shape is not None
    return tuple(shape_slots(config.shape, config.spacing, followers))


def slot_position(x: float, y: float, theta: float, slot: Slot) -> tuple[float, float]:
    """World position of a slot relative to a leader pose."""
    angle = theta + slot.phi
    return x + slot.rho * math.cos(angle), y + slot.rho * math.sin(angle)


def position_errors(
    x: float, y: float, theta: float, target_x: float, target_y: float
) -> tuple[float, float]:
    """(d, e): distance to the target, and heading error wrap(atan2(dy, dx) - theta) in (-pi, pi]."""
    dx, dy = target_x - x, target_y - y
    return math.hypot(dx, dy), wrap_angle(math.atan2(dy, dx) - theta)


class FormationErrors(NamedTuple):
    """Every robot's target point and errors at one instant (lists, one entry per robot, leader first)."""

    target_points: list[tuple[float, float]]
    d: list[float]
    e: list[float]
    d_s: float
    """The followers' summed distance error (paper eq. 7)."""


def formation_errors(
    poses: Sequence[Sequence[float]],
    goal: tuple[float, float],
    slots: Sequence[Slot],
    leader_views: Sequence[Sequence[float]] | None = None,
) -> FormationErrors:
    """The leader's errors to ``goal`` and each follower's to its slot in the leader's frame.

    This is the one place d, e and d_s are computed: the Simulation's Frames and the environments'
    observations and rewards both come from here. ``leader_views`` (one pose per follower) places each
    follower's slot around the leader's pose as that follower last heard it (a faulty radio); by default
    around the leader's pose in ``poses``.
    """
    lx, ly, lt = poses[0]
    targets = [goal]
    if leader_views is None:
        targets.extend(slot_position(lx, ly, lt, slot) for slot in slots)
    else:
        targets.extend(slot_position(*view, slot) for view, slot in zip(leader_views, slots, strict=True))
    n = len(poses)
    d = [0.0] * n
    e = [0.0] * n
    for i in range(n):
        x, y, theta = poses[i]
        d[i], e[i] = position_errors(x, y, theta, targets[i][0], targets[i][1])
    return FormationErrors(targets, d, e, sum(d[1:]))
