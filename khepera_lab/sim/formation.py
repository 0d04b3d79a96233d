"""Leader-follower formation (paper §2.4): slots in the leader's frame, errors d and e, and d_s.

A follower's target point is its slot, ``p_leader + rho·(cos(theta_leader + phi), sin(theta_leader + phi))``;
``d_s`` is the sum of the followers' distance errors (paper eq. 7). In the ``route`` frame
(``formation.frame``) ``theta_leader`` is replaced by the bearing from where the leader stood when its goal
was set to the goal (:func:`route_heading`), so the slots do not turn when the leader does.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import numpy as np

from khepera_lab.model.robot import wrap_angle
from khepera_lab.model.scenario import FormationConfig, FormationShape, Slot


def wrap_angles(angle: np.ndarray) -> np.ndarray:
    """:func:`~khepera_lab.model.robot.wrap_angle` for arrays: each angle wrapped to (-pi, pi]."""
    wrapped = angle - math.tau * np.round(angle / math.tau)
    return np.where(wrapped <= -math.pi, wrapped + math.tau, np.where(wrapped > math.pi, wrapped - math.tau, wrapped))


class Maths(NamedTuple):
    """The few functions the formation's formulas call, for floats or for arrays: the formulas below are
    written once and run on one robot (the Simulation) or on a batch of worlds (``sim/batch.py``)."""

    hypot: Callable[[Any, Any], Any]
    atan2: Callable[[Any, Any], Any]
    cos: Callable[[Any], Any]
    sin: Callable[[Any], Any]
    wrap: Callable[[Any], Any]


FLOATS = Maths(math.hypot, math.atan2, math.cos, math.sin, wrap_angle)
ARRAYS = Maths(np.hypot, np.arctan2, np.cos, np.sin, wrap_angles)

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


def route_heading(leader: Sequence[float], goal: tuple[float, float]) -> float:
    """The ``route`` frame's heading: from the leader's position towards ``goal`` (its own heading when it
    stands on the goal)."""
    dx, dy = goal[0] - leader[0], goal[1] - leader[1]
    return math.atan2(dy, dx) if math.hypot(dx, dy) > 1e-9 else float(leader[2])


def slot_position(x: float, y: float, theta: float, slot: Slot, maths: Maths = FLOATS) -> tuple[Any, Any]:
    """World position of a slot relative to a leader pose (floats, or arrays with ``maths=ARRAYS`` and
    a slot whose ``rho`` and ``phi`` are arrays too)."""
    angle = theta + slot.phi
    return x + slot.rho * maths.cos(angle), y + slot.rho * maths.sin(angle)


def position_errors(
    x: float, y: float, theta: float, target_x: float, target_y: float, maths: Maths = FLOATS
) -> tuple[Any, Any]:
    """(d, e): distance to the target, and heading error wrap(atan2(dy, dx) - theta) in (-pi, pi]
    (floats, or arrays of any shape with ``maths=ARRAYS``)."""
    dx, dy = target_x - x, target_y - y
    return maths.hypot(dx, dy), maths.wrap(maths.atan2(dy, dx) - theta)


GIVE_WAY_REACH = 0.4
"""A follower farther than this (m, centre to centre) from its leader steers straight at its slot, whatever
lies between: it has room to go round (``FormationConfig.pass_clearance``)."""
_PARALLEL = 0.2
"""Below this |cos| between the leader's heading and the bypass direction, "behind the leader" is no
side: the bypass keeps the side the straight path already passes on."""


def give_way_point(
    follower: Sequence[float], leader: Sequence[float], slot: Sequence[float], clearance: float
) -> tuple[float, float] | None:
    """The point a follower at ``follower`` (x, y) steers towards instead of its ``slot`` (x, y) while its
    leader at ``leader`` (x, y, theta) stands in the way, or None when it does not.

    The leader is in the way when the follower is within :data:`GIVE_WAY_REACH` of it and the straight
    path to the slot passes within ``clearance`` of the leader's centre, between the two. The aim is then
    the point ``clearance`` beside the leader, perpendicular to that path, on the side behind the leader's
    heading: the follower goes round the leader's back instead of driving alongside it. It is a heading
    to steer by, not a place to stop at: the Simulation keeps the slot's distance as the follower's d,
    so it drives on past the point (which moves round the leader as it does). Without it a
    follower whose slot is across its leader runs beside it at its speed, each robot's avoidance layer
    turning it away from the other, and the leader is steered off its goal by its own follower (suite
    2025, layout 28: 60 s of it, and the leader did not arrive). Recomputed every step, the point turns
    round the leader as the follower does, and gives way to the slot once the path is clear."""
    fx, fy = follower[0], follower[1]
    lx, ly, heading = leader[0], leader[1], leader[2]
    vx, vy = slot[0] - fx, slot[1] - fy
    length_sq = vx * vx + vy * vy
    if clearance <= 0.0 or length_sq < 1e-12 or math.hypot(lx - fx, ly - fy) > GIVE_WAY_REACH:
        return None
    along = ((lx - fx) * vx + (ly - fy) * vy) / length_sq
    if not 0.0 < along < 1.0:
        return None
    nearest_x, nearest_y = fx + along * vx, fy + along * vy
    miss = math.hypot(lx - nearest_x, ly - nearest_y)
    if miss >= clearance:
        return None
    length = math.sqrt(length_sq)
    nx, ny = -vy / length, vx / length
    behind = -(nx * math.cos(heading) + ny * math.sin(heading))
    if abs(behind) > _PARALLEL or miss < 1e-3:
        side = 1.0 if behind >= 0.0 else -1.0
    else:
        side = 1.0 if (nearest_x - lx) * nx + (nearest_y - ly) * ny >= 0.0 else -1.0
    return lx + side * clearance * nx, ly + side * clearance * ny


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
    frame_heading: float | None = None,
) -> FormationErrors:
    """The leader's errors to ``goal`` and each follower's to its slot in the leader's frame.

    This is the one place d, e and d_s are computed: the Simulation's Frames and the environments'
    observations and rewards both come from here. ``leader_views`` (one pose per follower) places each
    follower's slot around the leader's pose as that follower last heard it (a faulty radio); by default
    around the leader's pose in ``poses``. With ``frame_heading`` (a formation in the ``route`` frame,
    :class:`~khepera_lab.model.scenario.FormationConfig`) the slots face that heading instead of the
    leader's.
    """
    lx, ly, lt = poses[0]
    targets = [goal]
    views = [(lx, ly, lt)] * len(slots) if leader_views is None else leader_views
    for (vx, vy, vt), slot in zip(views, slots, strict=True):
        targets.append(slot_position(vx, vy, vt if frame_heading is None else frame_heading, slot))
    n = len(poses)
    d = [0.0] * n
    e = [0.0] * n
    for i in range(n):
        x, y, theta = poses[i]
        d[i], e[i] = position_errors(x, y, theta, targets[i][0], targets[i][1])
    return FormationErrors(targets, d, e, sum(d[1:]))


class BatchSlots(NamedTuple):
    """The followers' slots as arrays for :func:`formation_errors_batch`: (followers,) shared by every
    world, or (worlds, followers)."""

    rho: np.ndarray
    phi: np.ndarray

    @classmethod
    def of(cls, slots: Sequence[Slot]) -> BatchSlots:
        return cls(np.array([s.rho for s in slots], dtype=float), np.array([s.phi for s in slots], dtype=float))


def formation_errors_batch(
    poses: np.ndarray, goal: np.ndarray, slots: BatchSlots
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """:func:`formation_errors` for a batch of worlds, with the same formulas: ``poses`` (worlds, robots,
    3), ``goal`` (worlds, 2) and the followers' slots. Returns the target points
    (worlds, robots, 2), d and e (worlds, robots) and d_s (worlds)."""
    leader = poses[:, :1, :]
    targets = np.empty((*poses.shape[:2], 2))
    targets[:, 0] = goal
    sx, sy = slot_position(leader[..., 0], leader[..., 1], leader[..., 2], slots, ARRAYS)
    targets[:, 1:, 0], targets[:, 1:, 1] = sx, sy
    d, e = position_errors(poses[..., 0], poses[..., 1], poses[..., 2], targets[..., 0], targets[..., 1], ARRAYS)
    return targets, d, e, d[:, 1:].sum(axis=1)
