"""Many worlds of one scenario family stepped together in numpy: the batched world for training at scale.

A :class:`BatchedWorld` holds N worlds with the same number of robots (arrays of shape (N, robots, …))
and steps them all at once. What it shares with the pymunk :class:`~khepera_lab.sim.world.World`, and
where it differs:

* **Free space: the same motion.** Each control period a robot moves along the chord of its exact
  unicycle arc (:func:`khepera_lab.model.robot.chord_velocity`'s rule) and turns by ω·Ts, which is
  where the pymunk world's robot ends after its substeps. The agreement tests hold every pose within
  1e-9 m of the ``Simulation``'s over 10 s.
* **IR: the same rays, cast analytically.** Each of the 8 rays starts at its mount point and reaches
  ``ir_range``; it is intersected with the arena's inner faces, with every box (slab test in the box's
  frame) and every cylinder and other robot (circle test), as Chipmunk's segment queries do (a ray that
  starts inside a shape reads 0). Readings go through the same Webots table
  (:class:`~khepera_lab.sim.sensors.IRResponse`).
* **Errors and rewards from the same formulas**: d, e and d_s by
  :func:`~khepera_lab.sim.formation.formation_errors_batch` (the Simulation's formulas on arrays), the
  paper's rewards by :mod:`khepera_lab.sim.rewards`' own functions; the d_s a cooperative leader is
  shown by the wait guard on arrays (:class:`~khepera_lab.sim.cooperation.BatchedWaitGuard`).
* **The fault models** of the Simulation: robot faults, IR and position noise, sensor faults and the
  radio, each world's own objects with its Simulation's seeds (see :class:`BatchedSimulation`).
* **Contacts without a physics engine.** After the move, a robot that overlaps a wall, a box or a
  cylinder is put back onto its surface; two robots that overlap are pushed apart along the line between
  their centres, each by the share of the overlap its own motion towards the other made (both half when
  neither moved). The way back follows the pymunk world's rules: its wheels hold a touching robot across
  its heading, so it goes back along its heading, no further than it came this step (a robot driving
  slantwise into a wall stops at it rather than sliding along it); only what that cannot resolve is
  resolved along the shortest way out. A contact never turns a robot (its heading follows its wheels
  only: the pymunk world's infinite moment). The overlap left after a step is 0 up to rounding in the
  tested cases (a crowded world, a robot pressed by a wall into another, can keep a little after the
  three passes), where pymunk's solver leaves up to about 1 cm; each robot's contact this step is
  flagged by kind (robot, obstacle, wall) in :attr:`BatchedWorld.touching`, and a contact that starts
  after the robot touched nothing of that kind for ``COLLISION_GAP`` s counts as a collision, as in the
  pymunk world (per kind rather than per pair of shapes). Measured against the pymunk world
  (``tests/test_batch.py``): the contact is flagged in the same control period, and a robot driven into
  a wall, a cylinder, a turned box or a robot driving at it ends within 1 mm of the pymunk world's robot
  10 s later. One case parts: in the pymunk world a standing robot that is pushed rolls along its
  heading and lets the pusher by; here the pusher stops at it (2.4 cm apart after 1 s, 79 cm after 10
  s).

Only numpy; no physics engine, no torch.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from khepera_lab.controllers.braitenberg import apply_batch, batch_layer_refusal
from khepera_lab.model.robot import KheperaIV
from khepera_lab.model.scenario import BoxObstacle, CylinderObstacle, Scenario, Slot
from khepera_lab.sim.cooperation import BatchedWaitGuard, excess_sum
from khepera_lab.sim.faults import BatchedRobotFaults, Radio, SensorFaults
from khepera_lab.sim.formation import BatchSlots, formation_errors_batch, formation_slots
from khepera_lab.sim.rewards import step_rewards_batch
from khepera_lab.sim.sensors import IRNoise, IRResponse, PositionSensor
from khepera_lab.sim.world import COLLISION_GAP

ROBOT, OBSTACLE, WALL = 0, 1, 2
"""Columns of :attr:`BatchedWorld.touching` and :attr:`BatchedWorld.collisions` (the pymunk world's order)."""
_NO_HIT = np.inf
IR_BLOCK = 512
"""Worlds whose rays are cast together (the scratch arrays of a step are this many worlds long)."""
_SEPARATION_PASSES = 3
"""Rounds of robot-robot separation per step (a push can press a robot into a third one)."""


class BatchError(ValueError):
    """A batch that cannot be built: worlds of different shape, or a bad array."""


@dataclass
class BatchLayouts:
    """The static geometry of N worlds as padded arrays (a padding entry has ``valid`` False).

    ``half`` (N, 2): the arena's half width and height; ``cylinders`` (N, C, 3): x, y, radius;
    ``boxes`` (N, B, 5): x, y, half width, half height, angle."""

    half: np.ndarray
    cylinders: np.ndarray
    cylinder_valid: np.ndarray
    boxes: np.ndarray
    box_valid: np.ndarray
    box_cos: np.ndarray | None = None
    box_sin: np.ndarray | None = None
    box_corner: np.ndarray | None = None
    """Each box's cos and sin of its angle and its half diagonal (N, B), kept with ``boxes``."""

    def __post_init__(self) -> None:
        self._box_trig()

    def _box_trig(self) -> None:
        self.box_cos, self.box_sin = np.cos(self.boxes[..., 4]), np.sin(self.boxes[..., 4])
        self.box_corner = np.hypot(self.boxes[..., 2], self.boxes[..., 3])

    @property
    def worlds(self) -> int:
        return self.half.shape[0]

    @classmethod
    def of(cls, scenarios: Sequence[Scenario], cylinders: int | None = None, boxes: int | None = None) -> BatchLayouts:
        """The layouts of ``scenarios``, padded to the most cylinders and boxes of any (or to the given
        counts, so that layouts drawn later fit the same arrays)."""
        cyl = [[o for o in s.obstacles if isinstance(o, CylinderObstacle)] for s in scenarios]
        box = [[o for o in s.obstacles if isinstance(o, BoxObstacle)] for s in scenarios]
        c = max((len(x) for x in cyl), default=0) if cylinders is None else cylinders
        b = max((len(x) for x in box), default=0) if boxes is None else boxes
        if any(len(x) > c for x in cyl) or any(len(x) > b for x in box):
            raise BatchError(f"a layout has more obstacles than the batch's {c} cylinders and {b} boxes")
        n = len(scenarios)
        layouts = cls(
            half=np.array([[s.arena.width / 2, s.arena.height / 2] for s in scenarios], dtype=float).reshape(n, 2),
            cylinders=np.zeros((n, c, 3)),
            cylinder_valid=np.zeros((n, c), dtype=bool),
            boxes=np.zeros((n, b, 5)),
            box_valid=np.zeros((n, b), dtype=bool),
        )
        for k in range(n):
            layouts.set_world(k, scenarios[k])
        return layouts

    def set_world(self, index: int, scenario: Scenario) -> None:
        """World ``index`` takes ``scenario``'s arena and obstacles (an auto-reset to a new layout)."""
        cylinders = [o for o in scenario.obstacles if isinstance(o, CylinderObstacle)]
        boxes = [o for o in scenario.obstacles if isinstance(o, BoxObstacle)]
        if len(cylinders) > self.cylinders.shape[1] or len(boxes) > self.boxes.shape[1]:
            raise BatchError(
                f"scenario '{scenario.name}' has {len(cylinders)} cylinders and {len(boxes)} boxes; "
                f"the batch holds {self.cylinders.shape[1]} and {self.boxes.shape[1]}"
            )
        self.half[index] = (scenario.arena.width / 2, scenario.arena.height / 2)
        self.cylinders[index] = 0.0
        self.cylinder_valid[index] = False
        for j, o in enumerate(cylinders):
            self.cylinders[index, j] = (o.x, o.y, o.radius)
            self.cylinder_valid[index, j] = True
        self.boxes[index] = 0.0
        self.box_valid[index] = False
        for j, o in enumerate(boxes):
            self.boxes[index, j] = (o.x, o.y, o.width / 2, o.height / 2, o.angle)
            self.box_valid[index, j] = True
        assert self.box_cos is not None and self.box_sin is not None and self.box_corner is not None
        self.box_cos[index], self.box_sin[index] = np.cos(self.boxes[index, :, 4]), np.sin(self.boxes[index, :, 4])
        self.box_corner[index] = np.hypot(self.boxes[index, :, 2], self.boxes[index, :, 3])


class BatchedWorld:
    """N worlds of R robots each, stepped together (see the module docstring for what is exact)."""

    def __init__(
        self, robot: KheperaIV, layouts: BatchLayouts, poses: np.ndarray, control_period: float = 0.05
    ) -> None:
        poses = np.array(poses, dtype=float)
        if poses.ndim != 3 or poses.shape[2] != 3 or poses.shape[0] != layouts.worlds:
            raise BatchError(f"poses must be ({layouts.worlds}, robots, 3), got {poses.shape}")
        if not np.isfinite(poses).all():
            raise BatchError("poses must be finite")
        if not (math.isfinite(control_period) and control_period > 0):
            raise BatchError(f"control_period must be > 0, got {control_period}")
        self.robot = robot
        self.layouts = layouts
        self.poses = poses
        self.control_period = control_period
        self.time = np.zeros(layouts.worlds)
        n, r = poses.shape[:2]
        angles = np.array(robot.ir_angles_rad)
        self._ray_cos, self._ray_sin = np.cos(angles), np.sin(angles)
        self._not_self = ~np.eye(r, dtype=bool)
        self.touching = np.zeros((n, r, 3), dtype=bool)
        """Per world and robot: whether it touched another robot, an obstacle, a wall this step."""
        self.collisions = np.zeros((n, r, 3), dtype=np.int32)  # counts: int32 is plenty (36 B a world less)
        """Per world and robot: collisions so far by kind (a touch after ``COLLISION_GAP`` s apart)."""
        self._apart_since = np.full((n, r, 3), np.inf)  # never touched: a first touch counts
        self._was_touching = np.zeros((n, r, 3), dtype=bool)

    @classmethod
    def of(cls, scenarios: Sequence[Scenario], **pad: int) -> BatchedWorld:
        """One world per scenario (the same robot model, control period and number of robots)."""
        if not scenarios:
            raise BatchError("a batch needs at least one scenario")
        first = scenarios[0]
        for s in scenarios[1:]:
            if len(s.robots) != len(first.robots) or s.robot != first.robot or s.control_period != first.control_period:
                raise BatchError(f"scenario '{s.name}' differs from '{first.name}' in robots or control period")
        poses = np.array([[(r.x, r.y, r.theta) for r in s.robots] for s in scenarios], dtype=float)
        return cls(first.robot, BatchLayouts.of(scenarios, **pad), poses, first.control_period)

    @property
    def worlds(self) -> int:
        return self.poses.shape[0]

    @property
    def robots(self) -> int:
        return self.poses.shape[1]

    # ------------------------------------------------------------------------------------ motion
    def step(self, wheels: np.ndarray) -> np.ndarray:
        """Advance every world one control period with wheel speeds (worlds, robots, 2) in m/s, already
        saturated. Returns :attr:`touching` (worlds, robots, 3) of this step."""
        wheels = np.asarray(wheels, dtype=float)
        if wheels.shape != (*self.poses.shape[:2], 2):
            raise BatchError(f"wheels must be {(*self.poses.shape[:2], 2)}, got {wheels.shape}")
        if not np.isfinite(wheels).all():
            raise BatchError("wheel speeds must be finite")
        before = self.poses[..., :2].copy()
        v = 0.5 * (wheels[..., 0] + wheels[..., 1])
        omega = (wheels[..., 1] - wheels[..., 0]) / self.robot.axle_length
        period = self.control_period
        # The chord of the exact arc (chord_velocity's rule, times the period).
        half_turn = 0.5 * omega * period
        small = np.abs(half_turn) < 1e-9
        safe = np.where(small, 1.0, half_turn)
        scale = np.where(small, v, v * np.sin(safe) / safe)
        heading = self.poses[..., 2] + half_turn
        self.poses[..., 0] += scale * np.cos(heading) * period
        self.poses[..., 1] += scale * np.sin(heading) * period
        self.poses[..., 2] += omega * period
        self._resolve_contacts(before)
        self.time += period
        return self.touching

    def _resolve_contacts(self, before: np.ndarray) -> None:
        """Put every overlapping robot back onto what it overlaps, and flag the contacts. A push can
        press a robot into a third shape, so the worlds with a contact are gone over again (up to
        ``_SEPARATION_PASSES`` times in all). Each pass's way out is turned onto the robot's heading
        (:meth:`_with_traction`), the last pass's is the plain shortest way out, so no overlap is left."""
        touching = np.zeros_like(self.touching)
        radius = self.robot.body_radius
        worlds = np.arange(self.worlds)
        for done in range(1, _SEPARATION_PASSES + 1):
            poses = self.poses[worlds]
            xy = poses[..., :2]
            start = xy.copy()
            moved = start - before[worlds]  # this step's way so far: a second pass goes back no further
            robots = self._separate_robots(xy, before[worlds], radius)
            obstacles = self._out_of_cylinders(xy, worlds, radius) | self._out_of_boxes(xy, worlds, radius)
            walls = self._inside_walls(xy, worlds, radius)
            pressed = robots | obstacles | walls
            if done < _SEPARATION_PASSES and pressed.any():
                world, robot = np.nonzero(pressed)  # the traction rule for the robots that were put back
                xy[world, robot] = start[world, robot] + self._with_traction(
                    xy[world, robot] - start[world, robot], poses[world, robot, 2], moved[world, robot]
                )
            self.poses[worlds] = poses
            touching[worlds, :, ROBOT] |= robots
            touching[worlds, :, OBSTACLE] |= obstacles
            touching[worlds, :, WALL] |= walls
            worlds = worlds[pressed.any(axis=1)]
            if worlds.size == 0:
                break
        period = self.control_period
        starts = touching & ~self._was_touching & (self._apart_since >= COLLISION_GAP - 1e-9)
        self.collisions += starts
        self._apart_since = np.where(touching, 0.0, self._apart_since + period)
        self._was_touching = touching
        self.touching = touching

    @staticmethod
    def _with_traction(correction: np.ndarray, heading: np.ndarray, moved: np.ndarray) -> np.ndarray:
        """The pymunk world's traction rule on a way out of overlap: a touching robot's wheels hold it
        across its heading, so it goes back along its heading (no further than it came this step) by as
        much as resolves the overlap along ``correction``; what that leaves is resolved along
        ``correction`` itself (a robot that is pushed, not driving). A robot driving slantwise into a
        wall stops at it, as in the pymunk world, instead of sliding along it."""
        hx, hy = np.cos(heading), np.sin(heading)
        size = np.hypot(correction[..., 0], correction[..., 1])
        safe = np.where(size > 0, size, 1.0)
        nx, ny = correction[..., 0] / safe, correction[..., 1] / safe
        along = hx * nx + hy * ny  # cos of the angle between the heading and the way out
        came = np.abs(moved[..., 0] * hx + moved[..., 1] * hy)
        with np.errstate(divide="ignore", invalid="ignore"):
            wanted = np.where(np.abs(along) > 1e-9, size / along, 0.0)
        back = np.clip(wanted, -came, came)
        left = np.maximum(0.0, size - back * along)
        out = np.empty_like(correction)
        out[..., 0] = np.where(size > 0, back * hx + left * nx, 0.0)
        out[..., 1] = np.where(size > 0, back * hy + left * ny, 0.0)
        return out

    def _inside_walls(self, xy: np.ndarray, worlds: np.ndarray, radius: float) -> np.ndarray:
        """Robots (of ``worlds``, positions ``xy`` changed in place) pressed into a wall, put back."""
        limit = self.layouts.half[worlds, None, :] - radius
        out = np.abs(xy) > limit
        if out.any():
            np.minimum(xy, limit, out=xy)
            np.maximum(xy, -limit, out=xy)
        return out.any(axis=-1)

    def _out_of_cylinders(self, xy: np.ndarray, worlds: np.ndarray, radius: float) -> np.ndarray:
        """Robots overlapping a cylinder, put back onto it along the centre line."""
        layouts = self.layouts
        inside = np.zeros(xy.shape[:2], dtype=bool)
        if layouts.cylinders.shape[1] == 0:
            return inside
        cylinders = layouts.cylinders[worlds]
        gx = xy[:, :, None, 0] - cylinders[:, None, :, 0]  # (W, R, C)
        gy = xy[:, :, None, 1] - cylinders[:, None, :, 1]
        reach = cylinders[:, None, :, 2] + radius
        pressed = (gx * gx + gy * gy < reach * reach) & layouts.cylinder_valid[worlds, None, :]
        world, who, which = np.nonzero(pressed)
        if world.size == 0:
            return inside
        ox, oy = gx[world, who, which], gy[world, who, which]
        distance = np.hypot(ox, oy)
        safe = np.where(distance > 0, distance, 1.0)
        push = reach[world, 0, which] - distance
        # Out along the centre line (a robot exactly on a centre goes out along +x).
        np.add.at(xy[..., 0], (world, who), push * np.where(distance > 0, ox / safe, 1.0))
        np.add.at(xy[..., 1], (world, who), push * np.where(distance > 0, oy / safe, 0.0))
        inside[world, who] = True
        return inside

    def _out_of_boxes(self, xy: np.ndarray, worlds: np.ndarray, radius: float) -> np.ndarray:
        """Robots overlapping a box, put back onto it: along the nearest point's normal, or out through
        the nearest face if the centre went inside."""
        layouts = self.layouts
        inside = np.zeros(xy.shape[:2], dtype=bool)
        if layouts.boxes.shape[1] == 0:
            return inside
        boxes = layouts.boxes[worlds]
        gx = xy[:, :, None, 0] - boxes[:, None, :, 0]  # (W, R, B)
        gy = xy[:, :, None, 1] - boxes[:, None, :, 1]
        span = layouts.box_corner[worlds, None, :] + radius
        near = (gx * gx + gy * gy < span * span) & layouts.box_valid[worlds, None, :]
        world, who, which = np.nonzero(near)
        if world.size == 0:
            return inside
        cos_a, sin_a = layouts.box_cos[worlds][world, which], layouts.box_sin[worlds][world, which]
        dx, dy = gx[world, who, which], gy[world, who, which]
        lx, ly = dx * cos_a + dy * sin_a, -dx * sin_a + dy * cos_a  # the centre in the box's frame
        hx, hy = boxes[world, which, 2], boxes[world, which, 3]
        ex, ey = lx - np.clip(lx, -hx, hx), ly - np.clip(ly, -hy, hy)  # from the box's nearest point
        gap = np.hypot(ex, ey)
        within = (np.abs(lx) <= hx) & (np.abs(ly) <= hy)
        pressed = (gap < radius) | within
        if not pressed.any():
            return inside
        safe = np.where(gap > 0, gap, 1.0)
        out_x = np.where(within, 0.0, ex / safe * (radius - gap))
        out_y = np.where(within, 0.0, ey / safe * (radius - gap))
        face_x, face_y = hx - np.abs(lx), hy - np.abs(ly)
        through_x = within & (face_x <= face_y)
        out_x = np.where(through_x, np.where(lx >= 0, 1.0, -1.0) * (face_x + radius), out_x)
        out_y = np.where(within & ~through_x, np.where(ly >= 0, 1.0, -1.0) * (face_y + radius), out_y)
        out_x, out_y = np.where(pressed, out_x, 0.0), np.where(pressed, out_y, 0.0)
        np.add.at(xy[..., 0], (world, who), out_x * cos_a - out_y * sin_a)
        np.add.at(xy[..., 1], (world, who), out_x * sin_a + out_y * cos_a)
        inside[world[pressed], who[pressed]] = True
        return inside

    def _separate_robots(self, xy: np.ndarray, before: np.ndarray, radius: float) -> np.ndarray:
        """Overlapping robots pushed apart, each by the share of the overlap its own motion made."""
        r = xy.shape[1]
        pressed_any = np.zeros(xy.shape[:2], dtype=bool)
        if r < 2:
            return pressed_any
        offset = xy[:, :, None, :] - xy[:, None, :, :]  # (W, R, R, 2): from robot j to robot i
        square = offset[..., 0] ** 2 + offset[..., 1] ** 2
        pressed = (square < (2 * radius) ** 2) & self._not_self
        world, i, j = np.nonzero(pressed)
        if world.size == 0:
            return pressed_any
        ox, oy = offset[world, i, j, 0], offset[world, i, j, 1]
        distance = np.sqrt(square[world, i, j])
        safe = np.where(distance > 0, distance, 1.0)
        ux, uy = np.where(distance > 0, ox / safe, 1.0), np.where(distance > 0, oy / safe, 0.0)
        # Exactly coincident robots part along ±x: i gets +x, j (its pair entry) -x.
        ux = np.where(distance > 0, ux, np.where(i < j, 1.0, -1.0))
        moved = xy - before
        towards_i = np.maximum(0.0, -(moved[world, i, 0] * ux + moved[world, i, 1] * uy))
        towards_j = np.maximum(0.0, moved[world, j, 0] * ux + moved[world, j, 1] * uy)
        together = towards_i + towards_j
        share = np.where(together > 0, towards_i / np.where(together > 0, together, 1.0), 0.5)
        push = (2 * radius - distance) * share
        np.add.at(xy[..., 0], (world, i), push * ux)
        np.add.at(xy[..., 1], (world, i), push * uy)
        pressed_any[world, i] = True
        return pressed_any

    def set_poses(self, worlds: np.ndarray, poses: np.ndarray) -> None:
        """Put the robots of ``worlds`` (indices or a mask) at ``poses`` (a reset); their contact
        history starts over."""
        self.poses[worlds] = poses
        self.touching[worlds] = False
        self._was_touching[worlds] = False
        self._apart_since[worlds] = np.inf
        self.collisions[worlds] = 0
        self.time[worlds] = 0.0

    def set_robot_pose(self, world: int, index: int, x: float, y: float, theta: float) -> None:
        """Teleport one robot (a kidnap), as the pymunk world's ``set_robot_pose``: its contact
        history goes on."""
        self.poses[world, index] = (x, y, theta)

    # ------------------------------------------------------------------------------------ sensing
    def ir_distances(self) -> np.ndarray:
        """The distance each IR ray travels from its mount point before it hits a shape, (N, R, 8);
        ``ir_range`` where it hits nothing within range (the pymunk world's ``ir_distances``).

        Only the (robot, shape) pairs close enough for a ray to reach are cast (a few in a hundred in a
        4 x 3 m arena); the rest cannot be seen, as the pymunk world's nearby-shape check also says. The
        worlds are cast in blocks of ``IR_BLOCK``, so a step's scratch memory does not grow with N."""
        n, r = self.poses.shape[:2]
        out = np.empty((n, r, 8))
        for start in range(0, n, IR_BLOCK):
            block = slice(start, min(n, start + IR_BLOCK))
            out[block] = self._ir_block(block)
        return out

    def _ir_block(self, block: slice) -> np.ndarray:
        robot = self.robot
        mount, reach = robot.ir_mount_radius, robot.ir_range
        poses = self.poses[block]
        theta = poses[..., 2].reshape(-1, 1)
        cos_t, sin_t = np.cos(theta), np.sin(theta)
        ux = cos_t * self._ray_cos - sin_t * self._ray_sin  # (W·R, 8)
        uy = sin_t * self._ray_cos + cos_t * self._ray_sin
        best = np.full(ux.shape, _NO_HIT)
        self._walls(best, block, poses, ux, uy, mount, reach)
        self._circles(best, block, poses, ux, uy, mount, reach)
        if self.layouts.boxes.shape[1]:
            self._boxes(best, block, poses, ux, uy, mount, reach)
        return np.minimum(best, reach).reshape(poses.shape[0], poses.shape[1], 8)

    def _walls(self, best: np.ndarray, block: slice, poses: np.ndarray, ux: np.ndarray, uy: np.ndarray,
               mount: float, reach: float) -> None:
        """The arena's inner faces (the faces of the wall boxes that a ray from inside meets first), for
        the robots within reach of one."""
        half = np.repeat(self.layouts.half[block], self.robots, axis=0)  # (W·R, 2)
        px, py = poses[..., 0].reshape(-1, 1), poses[..., 1].reshape(-1, 1)
        margin = mount + reach
        near = np.flatnonzero((np.abs(px[:, 0]) > half[:, 0] - margin) | (np.abs(py[:, 0]) > half[:, 1] - margin))
        if near.size == 0:
            return
        hx, hy = half[near, 0:1], half[near, 1:2]
        vx, vy = ux[near], uy[near]
        ox, oy = px[near] + mount * vx, py[near] + mount * vy
        with np.errstate(divide="ignore", invalid="ignore"):
            tx = np.where(vx > 0, (hx - ox) / vx, np.where(vx < 0, (-hx - ox) / vx, _NO_HIT))
            ty = np.where(vy > 0, (hy - oy) / vy, np.where(vy < 0, (-hy - oy) / vy, _NO_HIT))
        t = np.minimum(tx, ty)
        best[near] = np.minimum(best[near], np.maximum(t, 0.0))  # a start beyond a face (in a wall) reads 0

    def _circles(self, best: np.ndarray, block: slice, poses: np.ndarray, ux: np.ndarray, uy: np.ndarray,
                 mount: float, reach: float) -> None:
        """Cylinders and the other robots (Chipmunk's circle query: the nearer root; 0 for a ray that
        starts inside the circle), for the pairs within reach."""
        layouts, n, r = self.layouts, poses.shape[0], self.robots
        cylinders, cylinder_valid = layouts.cylinders[block], layouts.cylinder_valid[block]
        c = cylinders.shape[1]
        centres = np.empty((n, c + r, 2))
        radii = np.empty((n, c + r))
        valid = np.empty((n, r, c + r), dtype=bool)
        centres[:, :c] = cylinders[..., :2]
        radii[:, :c] = cylinders[..., 2]
        valid[:, :, :c] = cylinder_valid[:, None, :]
        centres[:, c:] = poses[..., :2]
        radii[:, c:] = self.robot.body_radius
        valid[:, :, c:] = self._not_self
        gx = poses[:, :, None, 0] - centres[:, None, :, 0]  # (W, R, K): robot centre - circle centre
        gy = poses[:, :, None, 1] - centres[:, None, :, 1]
        span = mount + reach + radii[:, None, :]
        world, who, shape = np.nonzero(valid & (gx * gx + gy * gy < span * span))
        if world.size == 0:
            return
        ray = world * r + who
        vx, vy = ux[ray], uy[ray]  # (M, 8)
        fx = gx[world, who, shape][:, None] + mount * vx  # ray start - circle centre
        fy = gy[world, who, shape][:, None] + mount * vy
        b = fx * vx + fy * vy
        cc = fx * fx + fy * fy - (radii[world, shape] ** 2)[:, None]
        disc = b * b - cc
        hit = (disc >= 0) & (cc >= 0) & (b <= 0)
        t = np.where(hit, -b - np.sqrt(np.where(hit, disc, 0.0)), _NO_HIT)
        t = np.where(cc <= 0, 0.0, t)  # the ray starts inside the circle: it reads 0, as Chipmunk's query
        _keep_nearest(best, ray, t, shape)

    def _boxes(self, best: np.ndarray, block: slice, poses: np.ndarray, ux: np.ndarray, uy: np.ndarray,
               mount: float, reach: float) -> None:
        """Boxes: a slab test in each box's frame, for the pairs within reach."""
        layouts, r = self.layouts, self.robots
        boxes = layouts.boxes[block]
        assert layouts.box_corner is not None and layouts.box_cos is not None and layouts.box_sin is not None
        gx = poses[:, :, None, 0] - boxes[:, None, :, 0]
        gy = poses[:, :, None, 1] - boxes[:, None, :, 1]
        span = mount + reach + layouts.box_corner[block][:, None, :]
        world, who, box = np.nonzero(layouts.box_valid[block][:, None, :] & (gx * gx + gy * gy < span * span))
        if world.size == 0:
            return
        ray = world * r + who
        cos_a, sin_a = layouts.box_cos[block][world, box][:, None], layouts.box_sin[block][world, box][:, None]
        hx, hy = boxes[world, box, 2][:, None], boxes[world, box, 3][:, None]
        dx = gx[world, who, box][:, None] + mount * ux[ray]  # ray start - box centre
        dy = gy[world, who, box][:, None] + mount * uy[ray]
        lx, ly = dx * cos_a + dy * sin_a, -dx * sin_a + dy * cos_a  # in the box's frame
        vx = ux[ray] * cos_a + uy[ray] * sin_a
        vy = -ux[ray] * sin_a + uy[ray] * cos_a
        with np.errstate(divide="ignore", invalid="ignore"):
            ax, bx = (-hx - lx) / vx, (hx - lx) / vx
            ay, by = (-hy - ly) / vy, (hy - ly) / vy
        # A ray parallel to a slab's faces is inside that slab for every t, or for none.
        inside_x, inside_y = np.abs(lx) <= hx, np.abs(ly) <= hy
        enter_x = np.where(vx != 0, np.minimum(ax, bx), np.where(inside_x, -_NO_HIT, _NO_HIT))
        leave_x = np.where(vx != 0, np.maximum(ax, bx), np.where(inside_x, _NO_HIT, -_NO_HIT))
        enter_y = np.where(vy != 0, np.minimum(ay, by), np.where(inside_y, -_NO_HIT, _NO_HIT))
        leave_y = np.where(vy != 0, np.maximum(ay, by), np.where(inside_y, _NO_HIT, -_NO_HIT))
        enter, leave = np.maximum(enter_x, enter_y), np.minimum(leave_x, leave_y)
        t = np.where((enter <= leave) & (enter >= 0), enter, _NO_HIT)
        t = np.where(inside_x & inside_y, 0.0, t)  # the ray starts inside the box: it reads 0
        _keep_nearest(best, ray, t, box)

    # ------------------------------------------------------------------------------------ errors
    def formation_errors(self, goal: np.ndarray, slots: BatchSlots) -> tuple[np.ndarray, ...]:
        """(target points, d, e, d_s) of every world at its current poses (the Simulation's formulas)."""
        return formation_errors_batch(self.poses, np.asarray(goal, dtype=float), slots)


def _keep_nearest(best: np.ndarray, rows: np.ndarray, t: np.ndarray, shapes: np.ndarray) -> None:
    """``best[rows] = min(best[rows], t)`` where ``rows`` may repeat (one entry per (robot, shape) pair):
    one shape at a time, within which each robot's row appears once (faster than ``np.minimum.at``)."""
    for shape in np.unique(shapes):
        mine = shapes == shape
        own = rows[mine]
        best[own] = np.minimum(best[own], t[mine])


class BatchFrame(NamedTuple):
    """One step of every world, as the Simulation's Frame reports it: the poses the step started from
    (worlds, robots, 3; headings unwrapped), the IR distances the robots sensed there and their raw
    readings (…, 8; with IR noise or sensor faults, the distances read back from the faulty readings,
    as the Frame's), the targets (…, 2), d and e (worlds, robots), d_s and the d_s the leader is shown
    (worlds), the rewards of the step, the wheel speeds the robots' wheels delivered (after a robot
    fault), the contacts the move made (…, 3), and which followers the leader's d_s leaves out (worlds,
    followers: the guard's, or not heard past ``drop_timeout``). One difference from the Frame: the
    guard runs for the cooperative worlds only, so a non-cooperative world's ``d_s_seen`` and
    ``left_out`` leave out only the followers not heard (its Frame reports what its guard decides,
    which nothing there acts on)."""

    poses: np.ndarray
    ir_distance: np.ndarray
    ir_raw: np.ndarray
    target_points: np.ndarray
    distance_error: np.ndarray
    heading_error: np.ndarray
    d_s: np.ndarray
    d_s_seen: np.ndarray
    rewards: np.ndarray
    wheel_speeds: np.ndarray
    touching: np.ndarray
    left_out: np.ndarray
    observed_distance_error: np.ndarray
    """d as each robot works from it (worlds, robots): with a faulty radio, each follower's slot placed
    around the leader's pose as it last heard it; otherwise ``distance_error``."""
    observed_heading_error: np.ndarray
    """e as each robot works from it, likewise."""


GUARD_FIELDS = ("slot_tolerance", "wait_timeout", "wait_progress", "wait_drive", "closing_timeout")
"""The formation settings every world of a batch shares (the wait guard's)."""


class BatchedSimulation:
    """The Simulation's step for N worlds of one family: robot faults, sense (with IR noise and sensor
    faults), errors, the wait guard and d_s, the paper's rewards, the commanded wheels through the
    avoidance layer and the saturation, the wheels a fault leaves, the move.

    The wait guard is :class:`~khepera_lab.sim.cooperation.BatchedWaitGuard` (arrays), run for the
    cooperative worlds, whose leaders are shown what it decides; a non-cooperative world's leader is
    shown nothing, so its ``d_s_seen`` counts the excess over ``slot_tolerance`` of every follower it
    hears (where its Simulation's Frame reports what its own guard decides) and ``left_out`` only the
    followers not heard. Robot faults
    (stop, wheel, kidnap, repair at their scheduled times), IR noise (``sensors.ir_std``) and sensor
    faults (table noise, dropout, stuck sensors) are each world's own ``RobotFaults``, ``IRNoise`` and
    ``SensorFaults``, seeded as its Simulation seeds them, so a world draws the same random numbers as
    its Simulation; so are position noise (``PositionSensor``) and the radio (``Radio``: packet loss,
    latency, blackout, ``drop_timeout``; each follower works from the leader's pose as it last heard
    it, the leader from the last reports it received). They are visited only in the worlds that have
    them (a Python loop over those worlds: a fault-free batch stays whole-array). What it leaves out,
    and so what a scenario must not need: the shield, the liveness fallback, the acceleration limit, the
    wheel-reversal hysteresis, the route frame and the giving way (see :func:`unbatched_needs`, and
    :func:`batch_ready` for a layout without them); faults a lab command throws at a running world
    (only the scheduled ones). The layer is the additive one without per-robot state (see
    :func:`~khepera_lab.controllers.braitenberg.batch_layer_refusal`).
    Controllers stay outside: :meth:`step` takes the wheels every robot commands."""

    def __init__(self, scenarios: Sequence[Scenario], **pad: int) -> None:
        self.world = BatchedWorld.of(scenarios, **pad)
        first = scenarios[0]
        for s in scenarios:
            for field in GUARD_FIELDS:
                if getattr(s.formation, field) != getattr(first.formation, field):
                    raise BatchError(f"scenario '{s.name}' has another formation.{field} than '{first.name}'")
            if s.avoidance != first.avoidance or s.rewards != first.rewards:
                raise BatchError(f"scenario '{s.name}' has another avoidance layer or rewards than '{first.name}'")
            if s.avoidance.enabled and (refusal := batch_layer_refusal(s.avoidance)) is not None:
                raise BatchError(f"scenario '{s.name}': {refusal}")
            if (needs := unbatched_needs(s)) is not None:
                raise BatchError(f"scenario '{s.name}' needs {needs}, which the batched simulation does not have")
        self.scenario = first
        per_world = [scenario_slots(s) for s in scenarios]
        self.slots = BatchSlots(np.stack([p.rho for p in per_world]), np.stack([p.phi for p in per_world]))
        self.goal = np.array([(s.target.x, s.target.y) for s in scenarios], dtype=float)
        self.cooperative = np.array([s.formation.cooperative for s in scenarios])
        self.response = IRResponse(first.robot.ir_max_reading)
        self.limit = first.robot.max_wheel_speed
        self._previous_d: np.ndarray | None = None
        n, robots = self.world.worlds, self.world.robots
        self.tolerance = first.formation.slot_tolerance
        self.steps = np.zeros(n, dtype=np.int64)
        """Control periods each world has run (its clock: ``steps · control_period``)."""
        self.guarded = np.flatnonzero(self.cooperative)
        """The worlds the wait guard runs for (the cooperative ones)."""
        guarded = len(self.guarded)
        self.guard = BatchedWaitGuard(first.formation, guarded, robots - 1, first.robot.axle_length / 2)
        self._commanded = np.zeros((guarded, robots, 2))
        """The guarded worlds' wheel commands of the last step (what the guard judges motion against)."""
        self.scenarios = list(scenarios)
        self.robot_faults: BatchedRobotFaults | None = None
        if any(s.faults.robot_faults for s in scenarios):
            self.robot_faults = BatchedRobotFaults(n, [r.name for r in first.robots])
        self._noise: dict[int, tuple[IRNoise, SensorFaults]] = {}
        """Per world with IR noise or sensor faults: its Simulation's generators."""
        self._positions: dict[int, PositionSensor] = {}
        """Per world with position noise: its Simulation's position sensor."""
        self._radios: dict[int, tuple[Radio, tuple[Slot, ...]]] = {}
        """Per world with a faulty radio: its Simulation's radio and the world's slots."""
        for k in range(n):
            self._start_world(k)

    def _start_world(self, k: int) -> None:
        """World ``k``'s faults, noise and radio as a new Simulation of its scenario has them: its robot
        faults scheduled, its generators seeded from the scenario's seed."""
        s = self.scenarios[k]
        names = [r.name for r in s.robots]
        if self.robot_faults is not None:
            self.robot_faults.set(k, s.faults.robot_faults, names)
        seeds = np.random.SeedSequence(s.seed).spawn(2)
        noise = IRNoise(s.sensors.ir_std, int(seeds[0].generate_state(1)[0]), s.robot.ir_max_reading)
        faults = SensorFaults(s.faults, names, self.response, s.seed)
        if noise.std > 0 or faults.active:
            self._noise[k] = (noise, faults)
        sensor = PositionSensor(s.sensors.position_std, s.sensors.heading_std, int(seeds[1].generate_state(1)[0]))
        if sensor.noisy:
            self._positions[k] = sensor
        if s.faults.radio:
            followers = len(s.robots) - 1
            self._radios[k] = (Radio(s.faults, followers, s.seed), formation_slots(s.formation, followers))

    def restart(self, worlds: np.ndarray) -> None:
        """Worlds (indices or a mask) whose robots were put somewhere new (``world.set_poses``) start
        over as a new Simulation of their scenario would: the clock at 0, the robot faults rescheduled,
        the guard waiting for every follower, noise and radio seeded anew, no previous step for the
        next reward."""
        worlds = np.atleast_1d(np.asarray(worlds))
        worlds = np.flatnonzero(worlds) if worlds.dtype == bool else worlds.astype(np.int64)
        self.steps[worlds] = 0
        for k in worlds.tolist():
            self._start_world(k)
        guarded = np.flatnonzero(np.isin(self.guarded, worlds))  # their rows in the guard's arrays
        self.guard.reset(guarded)
        self._commanded[guarded] = 0.0
        if self._previous_d is not None:
            slots = BatchSlots(self.slots.rho[worlds], self.slots.phi[worlds])
            _, d, _, _ = formation_errors_batch(self.world.poses[worlds], self.goal[worlds], slots)
            self._previous_d = self._previous_d.copy()  # the last Frame's d stays as it was
            self._previous_d[worlds] = d

    def _sense(self) -> tuple[np.ndarray, np.ndarray | None]:
        """(sensed distances, raw readings) of every robot: the Webots table's readings, then each noisy
        world's IR noise and sensor faults, read back into distances where they changed. Without noise
        the readings are None: the step derives them from the distances after the move (so they do not
        take memory while the world steps)."""
        distances = self.world.ir_distances()
        if not self._noise:
            return distances, None
        raw = self.response.raw(distances)
        sensed = distances.copy()
        raw = np.array(raw, dtype=float)
        for k, (noise, faults) in self._noise.items():
            readings = noise.apply(raw[k])
            if faults.active:
                readings = faults.apply(readings, distances[k])
            raw[k] = readings
            sensed[k] = self.response.distance_from_raw(readings)
        return sensed, raw

    def step(self, wheels: np.ndarray) -> BatchFrame:
        """Every robot's commanded (v_left, v_right), (worlds, robots, 2), through one control period."""
        world, scenario = self.world, self.scenario
        time = self.steps * scenario.control_period
        faults = self.robot_faults
        if faults is not None:
            for k, index, fault in faults.due(time):
                if fault.kind == "kidnap":
                    world.set_robot_pose(k, index, fault.x, fault.y, fault.theta)
        poses = world.poses.copy()
        measured = poses
        if self._positions:
            measured = poses.copy()
            for k, sensor in self._positions.items():
                measured[k] = sensor.measure(poses[k])
        distances, raw = self._sense()
        targets, d, e, d_s = formation_errors_batch(measured, self.goal, self.slots)
        reported, own_d, own_e, silent = d[:, 1:], d, e, None
        if self._radios:
            reported, own_d, own_e = reported.copy(), d.copy(), e.copy()
            silent = np.zeros(reported.shape, dtype=bool)
            for k, (radio, slots) in self._radios.items():
                at = float(time[k])
                errors = ([tuple(t) for t in targets[k].tolist()], d[k].tolist(), e[k].tolist())
                _, own_d[k], own_e[k], reported[k] = radio.exchange(
                    int(self.steps[k]), at, measured[k].tolist(), (float(self.goal[k, 0]), float(self.goal[k, 1])),
                    slots, errors,
                )
                silent[k] = radio.silent(at)
        d_s_seen = excess_sum(reported, self.tolerance, None if silent is None else ~silent)
        left_out = np.zeros(reported.shape, dtype=bool) if silent is None else silent.copy()
        guarded = self.guarded
        if guarded.size:
            g_poses = measured[guarded]
            self.guard.update(time[guarded], reported[guarded], g_poses[:, 1:], self._commanded[:, 1:], g_poses[:, 0])
            lost = None if silent is None else silent[guarded]
            d_s_seen[guarded] = self.guard.d_s_seen(reported[guarded], exclude=lost)
            left_out[guarded] |= ~self.guard.waited_for
        previous = d if self._previous_d is None else self._previous_d
        rewards = np.empty_like(d)
        for cooperative in (False, True):  # the reward's d_s term is a plain bool: one call per mode
            mask = self.cooperative == cooperative
            if mask.any():
                rewards[mask] = step_rewards_batch(
                    e[mask], d[mask], previous[mask], d_s[mask], cooperative, scenario.rewards, scenario.control_period
                )
        d.flags.writeable = False  # kept as the next step's previous d: the Frame's copy must not change it
        self._previous_d = d
        wheels = np.asarray(wheels, dtype=float)
        v_left, v_right = wheels[..., 0], wheels[..., 1]
        if scenario.avoidance.enabled:
            v_left, v_right = apply_batch(scenario.avoidance, v_left, v_right, distances)
        commanded = np.clip(np.stack([v_left, v_right], axis=-1), -self.limit, self.limit)
        if guarded.size:
            self._commanded = commanded[guarded]
        delivered = commanded if faults is None else faults.wheels(commanded)
        touching = world.step(delivered).copy()
        self.steps += 1
        if raw is None:
            raw = self.response.raw(distances)
        return BatchFrame(poses, distances, raw, targets, d, e, d_s, d_s_seen, rewards, delivered, touching,
                          left_out, own_d, own_e)


def unbatched_needs(scenario: Scenario) -> str | None:
    """The first setting of ``scenario`` that :class:`BatchedSimulation` leaves out, or None."""
    checks = (
        (scenario.safety.enabled, "safety.enabled (the shield)"),
        (scenario.fallback.enabled, "fallback.enabled"),
        (scenario.robot.limit_acceleration, "robot.limit_acceleration"),
        (scenario.smoothing.reversal_hold > 0, "smoothing.reversal_hold"),
        (scenario.formation.frame != "leader", "formation.frame 'route'"),
        (scenario.formation.pass_clearance > 0, "formation.pass_clearance"),
    )
    return next((what for needed, what in checks if needed), None)


def batch_ready(scenario: Scenario) -> Scenario:
    """``scenario`` with every setting :func:`unbatched_needs` names turned off (the shield, the
    fallback, the acceleration limit, the reversal hysteresis, the route frame, the giving way): a suite layout as the
    batch runs it."""
    return scenario.model_copy(
        update={
            "safety": scenario.safety.model_copy(update={"enabled": False}),
            "fallback": scenario.fallback.model_copy(update={"enabled": False}),
            "robot": scenario.robot.model_copy(update={"limit_acceleration": False}),
            "smoothing": scenario.smoothing.model_copy(update={"reversal_hold": 0.0}),
            "formation": scenario.formation.model_copy(update={"frame": "leader", "pass_clearance": 0.0}),
        }
    )


def scenario_slots(scenario: Scenario) -> BatchSlots:
    """A scenario's follower slots as arrays for :func:`formation_errors_batch`."""
    return BatchSlots.of(formation_slots(scenario.formation, len(scenario.robots) - 1))


def ir_readings(distances: np.ndarray, response: IRResponse) -> np.ndarray:
    """Raw 10-bit readings from ray distances, any shape (the Webots table, as every robot reads it)."""
    return response.raw(distances)
