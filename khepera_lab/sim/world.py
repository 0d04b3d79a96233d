"""The pymunk world: an arena with walls, static box and cylinder obstacles, and N Khepera IV robots.

How a robot is driven (measured on this machine, pymunk 7, see SPEC §2 and ``benchmarks/``):

* A robot in free space gets, once per control period, the constant velocity that moves it along the
  chord of its exact unicycle arc (:func:`khepera_lab.model.robot.chord_velocity`) and the commanded angular
  velocity. After the substeps it stands exactly where the unicycle would, with no Python work per
  substep.
* A robot touching something gets instead, before every substep, the force and torque that make
  pymunk's own velocity update land on the commanded velocity. The contact solver then corrects that
  velocity, so contacts stay faithful: no tunnelling, and an obstacle dropped onto a robot pushes it out
  without an explosion. Overwriting velocities every substep would discard that correction.
* In contact a robot's wheels hold it (measured on the issue's contact cases): its heading follows the
  commanded turn rate only (the body has an infinite moment of inertia, so a contact cannot spin it like
  a puck); the force that drives it along its heading is capped at what its motors and tyres give
  (:data:`DRIVE_TRACTION` · m · g), and across its heading its wheels hold with up to
  :data:`HOLD_TRACTION` · m · g, more than any robot can push: a robot pushed side-on is not slid away.
* Enough substeps that two robots closing at twice the wheel limit overlap by less than 1 cm
  (:func:`substeps_for`); at the lab's 0.1 m/s that is the scenario's 5.
* A contact counts as a new collision only after the two shapes were apart for
  :data:`COLLISION_GAP` s, so one push that flickers is one collision.
* The walls are thick boxes behind the arena's inner faces, so nothing is pushed through them; a robot
  squeezed into a wall (an obstacle dropped onto it) is put back so that it overlaps the wall by at most
  :data:`WALL_OVERLAP`.
* ``collision_slop`` is set for metres (1 mm); pymunk's default of 0.1 is sized for pixels.

IR rays, the nearby-shape check and the per-step body reads and writes go through
:mod:`khepera_lab.sim._chipmunk` (Chipmunk straight through pymunk's cffi binding): the public
``segment_query_first`` builds Python objects on every call and costs 2.6-6.4 µs a ray here against
1.1 µs. The readings are the same; a test checks them against the public API.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np
import pymunk

from khepera_lab.model.robot import KheperaIV, chord_velocity, wheels_to_unicycle
from khepera_lab.model.scenario import Arena, BoxObstacle, CylinderObstacle
from khepera_lab.sim import _chipmunk

COLLISION_ROBOT = 1
COLLISION_OBSTACLE = 2
COLLISION_WALL = 3
_COLLISION_KIND = {COLLISION_ROBOT: 0, COLLISION_OBSTACLE: 1, COLLISION_WALL: 2}
"""Column of a collision in ``World.collision_kinds`` by the other shape's collision type."""
SLOP = 0.001
# Heading look-ahead for force control: the velocity set before a substep is integrated into position
# during the next one, whose mid-point heading lies 1.5 substeps of turning ahead.
_FORCE_LOOKAHEAD = 1.5
DRIVE_TRACTION = 0.5
"""A touching robot pushes (or brakes) along its heading with at most DRIVE_TRACTION·m·g."""
HOLD_TRACTION = 1.0
"""A touching robot's wheels resist sideways motion with up to HOLD_TRACTION·m·g (rubber on the floor)."""
GRAVITY = 9.81
MAX_CLOSING_STEP = 0.008
"""The most two robots may close in on each other within one substep (m)."""
COLLISION_GAP = 0.5
"""Seconds two shapes must be apart before touching again counts as a new collision."""
WALL_BACKING = 0.5
"""How far the walls' collision boxes reach behind the arena's inner faces (m)."""
WALL_OVERLAP = 0.01
"""The deepest a robot may be pressed into a wall (m) before it is put back."""


def substeps_for(control_period: float, max_wheel_speed: float, requested: int) -> int:
    """Physics substeps per control period: the requested number, or more if two robots at the wheel
    limit would close in by more than :data:`MAX_CLOSING_STEP` within one substep."""
    return max(requested, math.ceil(2.0 * max_wheel_speed * control_period / MAX_CLOSING_STEP))


class WorldError(ValueError):
    """An invalid world edit: unknown obstacle, a pose outside the arena, a non-finite value."""


@dataclass
class _Robot:
    body: pymunk.Body
    shape: pymunk.Circle
    query_filter: object  # a cffi cpShapeFilter value that skips this robot's own shape
    v: float = 0.0
    omega: float = 0.0
    slide: float = 0.0  # sideways drift (m) since the wheels last gripped, undone while they hold


@dataclass
class _ObstacleEntry:
    spec: BoxObstacle | CylinderObstacle
    body: pymunk.Body
    shape: pymunk.Shape


class World:
    """A pymunk space of robots, walls and obstacles, advanced one control period at a time."""

    def __init__(
        self,
        robot: KheperaIV,
        arena: Arena,
        control_period: float = 0.05,
        substeps: int = 5,
        obstacles: Iterable[BoxObstacle | CylinderObstacle] = (),
    ) -> None:
        if control_period <= 0 or substeps < 1:
            raise WorldError("control_period must be > 0 and substeps >= 1")
        self.robot = robot
        self.arena = arena
        self.control_period = control_period
        self.substeps = substeps_for(control_period, robot.max_wheel_speed, substeps)
        self.substep_dt = control_period / self.substeps
        self.space = pymunk.Space()
        self.space.collision_slop = SLOP
        self._robots: list[_Robot] = []
        self._shape_to_robot: dict[pymunk.Shape, int] = {}
        self._contacts: list[set[pymunk.Shape]] = []
        self._last_apart: list[dict[pymunk.Shape, float]] = []
        self.collisions: list[int] = []
        self.collision_kinds: list[list[int]] = []
        """Per robot: collisions with another robot, an obstacle, a wall (the same counting)."""
        self.time = 0.0
        self._drive_force = DRIVE_TRACTION * robot.mass * GRAVITY
        self._hold_force = HOLD_TRACTION * robot.mass * GRAVITY
        self._obstacles: dict[str, _ObstacleEntry] = {}
        self._queries = _chipmunk.Queries(self.space)
        angles = robot.ir_angles_rad
        self._ir_cos = tuple(math.cos(a) for a in angles)
        self._ir_sin = tuple(math.sin(a) for a in angles)
        self._ir_reach = robot.ir_mount_radius + robot.ir_range
        self._add_walls()
        for obstacle in obstacles:
            self.add_obstacle(obstacle)
        self.space.on_collision(COLLISION_ROBOT, None, begin=self._on_begin, separate=self._on_separate)

    # ----------------------------------------------------------------- building
    def _add_walls(self) -> None:
        """Four boxes whose inner faces are the arena's edges, reaching WALL_BACKING behind them."""
        half_w, half_h = self.arena.width / 2, self.arena.height / 2
        depth = max(WALL_BACKING, self.arena.wall_thickness)
        outer_w, outer_h = half_w + depth, half_h + depth
        boxes = [
            (-outer_w, half_h, outer_w, outer_h),  # north
            (-outer_w, -outer_h, outer_w, -half_h),  # south
            (half_w, -half_h, outer_w, half_h),  # east
            (-outer_w, -half_h, -half_w, half_h),  # west
        ]
        for x0, y0, x1, y1 in boxes:
            wall = pymunk.Poly(self.space.static_body, [(x0, y0), (x1, y0), (x1, y1), (x0, y1)])
            wall.collision_type = COLLISION_WALL
            wall.friction = 0.5
            self.space.add(wall)

    def add_robot(self, x: float, y: float, theta: float) -> int:
        """Add a robot at a pose; returns its index (robots are never removed, only reset)."""
        _check_finite(x=x, y=y, theta=theta)
        self._check_inside(x, y, self.robot.body_radius, "robot")
        index = len(self._robots)
        # An infinite moment: contacts cannot turn the robot, only its wheels can (see the module docs).
        body = pymunk.Body(self.robot.mass, math.inf)
        body.position = (x, y)
        body.angle = theta
        shape = pymunk.Circle(body, self.robot.body_radius)
        shape.collision_type = COLLISION_ROBOT
        shape.friction = 0.3
        shape.elasticity = 0.0
        shape.filter = pymunk.ShapeFilter(group=index + 1)
        query_filter = _chipmunk.shape_filter(index + 1)
        self.space.add(body, shape)
        self._robots.append(_Robot(body, shape, query_filter))
        self._shape_to_robot[shape] = index
        self._contacts.append(set())
        self._last_apart.append({})
        self.collisions.append(0)
        self.collision_kinds.append([0, 0, 0])
        return index

    def add_obstacle(self, spec: BoxObstacle | CylinderObstacle) -> None:
        """Add a static obstacle; its name must be new."""
        if spec.name in self._obstacles:
            raise WorldError(f"an obstacle named '{spec.name}' exists already")
        _check_finite(x=spec.x, y=spec.y)
        self._check_inside(spec.x, spec.y, 0.0, f"obstacle '{spec.name}'")
        body = pymunk.Body(body_type=pymunk.Body.STATIC)
        body.position = (spec.x, spec.y)
        if isinstance(spec, BoxObstacle):
            body.angle = spec.angle
            shape: pymunk.Shape = pymunk.Poly.create_box(body, (spec.width, spec.height))
        else:
            shape = pymunk.Circle(body, spec.radius)
        shape.collision_type = COLLISION_OBSTACLE
        shape.friction = 0.5
        self.space.add(body, shape)
        self._obstacles[spec.name] = _ObstacleEntry(spec, body, shape)

    def move_obstacle(self, name: str, x: float, y: float, angle: float | None = None) -> None:
        """Move an obstacle (a drag in the lab); robots react on the next substep."""
        entry = self._obstacle(name)
        _check_finite(x=x, y=y, angle=0.0 if angle is None else angle)
        self._check_inside(x, y, 0.0, f"obstacle '{name}'")
        entry.body.position = (x, y)
        update: dict = {"x": x, "y": y}
        if angle is not None and isinstance(entry.spec, BoxObstacle):
            entry.body.angle = angle
            update["angle"] = angle
        entry.spec = entry.spec.model_copy(update=update)
        self.space.reindex_shapes_for_body(entry.body)

    def remove_obstacle(self, name: str) -> None:
        entry = self._obstacle(name)
        self.space.remove(entry.shape, entry.body)
        for contacts in self._contacts:
            contacts.discard(entry.shape)
        for apart in self._last_apart:
            apart.pop(entry.shape, None)
        del self._obstacles[name]

    def _obstacle(self, name: str) -> _ObstacleEntry:
        try:
            return self._obstacles[name]
        except KeyError:
            known = ", ".join(self._obstacles) or "none"
            raise WorldError(f"no obstacle named '{name}' (known: {known})") from None

    def _check_inside(self, x: float, y: float, margin: float, what: str) -> None:
        if not self.arena.contains(x, y, margin):
            raise WorldError(
                f"{what} at ({x:.3f}, {y:.3f}) is outside the "
                f"{self.arena.width} x {self.arena.height} m arena"
            )

    @property
    def obstacles(self) -> list[BoxObstacle | CylinderObstacle]:
        """The obstacles as they are now (moved ones at their new place), in insertion order."""
        return [entry.spec for entry in self._obstacles.values()]

    @property
    def robot_count(self) -> int:
        return len(self._robots)

    def set_robot_pose(self, index: int, x: float, y: float, theta: float) -> None:
        """Teleport a robot and stop it (used by resets)."""
        _check_finite(x=x, y=y, theta=theta)
        self._check_inside(x, y, self.robot.body_radius, "robot")
        robot = self._robots[index]
        robot.body.position = (x, y)
        robot.body.angle = theta
        robot.body.velocity = (0.0, 0.0)
        robot.body.angular_velocity = 0.0
        robot.v = robot.omega = 0.0
        self.space.reindex_shapes_for_body(robot.body)

    # ----------------------------------------------------------------- contacts
    def _robots_in(self, arbiter: pymunk.Arbiter) -> Iterable[tuple[int, pymunk.Shape]]:
        a, b = arbiter.shapes
        for own, other in ((a, b), (b, a)):
            index = self._shape_to_robot.get(own)
            if index is not None:
                yield index, other

    def _on_begin(self, arbiter: pymunk.Arbiter, space: pymunk.Space, data: object) -> None:
        for index, other in self._robots_in(arbiter):
            if other not in self._contacts[index]:
                self._contacts[index].add(other)
                apart_since = self._last_apart[index].get(other)
                if apart_since is None or self.time - apart_since > COLLISION_GAP:
                    self.collisions[index] += 1
                    kind = _COLLISION_KIND.get(other.collision_type)
                    if kind is not None:
                        self.collision_kinds[index][kind] += 1

    def _on_separate(self, arbiter: pymunk.Arbiter, space: pymunk.Space, data: object) -> None:
        for index, other in self._robots_in(arbiter):
            self._contacts[index].discard(other)
            self._last_apart[index][other] = self.time

    # ----------------------------------------------------------------- stepping
    def step(self, wheel_speeds: Sequence[tuple[float, float]]) -> list[int]:
        """Advance one control period with each robot's (v_left, v_right), already saturated.

        Returns the robots the physics guard had to put back (a non-finite pose or one outside the
        arena after the step): each is returned to its pose before the step, at rest. The caller decides
        what that means (the lab stops the robot, ``run`` stops the run); nothing non-finite is kept."""
        if len(wheel_speeds) != len(self._robots):
            raise WorldError(f"got {len(wheel_speeds)} wheel commands for {len(self._robots)} robots")
        before = [_chipmunk.body_pose(robot.body) for robot in self._robots]
        axle = self.robot.axle_length
        period = self.control_period
        for index, (v_left, v_right) in enumerate(wheel_speeds):
            robot = self._robots[index]
            robot.v, robot.omega = wheels_to_unicycle(v_left, v_right, axle)
            if not self._contacts[index]:
                chord = chord_velocity(_chipmunk.body_angle(robot.body), robot.v, robot.omega, period)
                _chipmunk.set_body_velocity(robot.body, chord, robot.omega)
        dt = self.substep_dt
        contacts = self._contacts
        for _ in range(self.substeps):
            for index, robot in enumerate(self._robots):
                if contacts[index]:
                    self._drive_in_contact(robot, dt)
                else:
                    robot.slide = 0.0
            self.space.step(dt)
            self.time += dt
        self._keep_inside()
        return self._guard(before)

    def _guard(self, before: list[tuple[float, float, float]]) -> list[int]:
        half_w, half_h = self.arena.width / 2, self.arena.height / 2
        faulty = []
        for index, robot in enumerate(self._robots):
            x, y, theta = _chipmunk.body_pose(robot.body)
            vx, vy = robot.body.velocity
            sane = all(math.isfinite(v) for v in (x, y, theta, vx, vy)) and abs(x) <= half_w and abs(y) <= half_h
            if sane:
                continue
            faulty.append(index)
            x, y, theta = before[index]
            robot.body.position = (x, y)
            robot.body.angle = theta
            robot.body.velocity = (0.0, 0.0)
            robot.body.angular_velocity = 0.0
            robot.v = robot.omega = robot.slide = 0.0
            self.space.reindex_shapes_for_body(robot.body)
        return faulty

    def _keep_inside(self) -> None:
        """Put back any robot pressed more than WALL_OVERLAP into a wall (and stop it moving outwards)."""
        limit_x = self.arena.width / 2 - self.robot.body_radius + WALL_OVERLAP
        limit_y = self.arena.height / 2 - self.robot.body_radius + WALL_OVERLAP
        for robot in self._robots:
            x, y, _ = _chipmunk.body_pose(robot.body)
            if (abs(x) <= limit_x and abs(y) <= limit_y) or not (math.isfinite(x) and math.isfinite(y)):
                continue  # inside, or a blow-up that the guard after the step deals with
            vx, vy = robot.body.velocity
            if abs(x) > limit_x:
                x, vx = math.copysign(limit_x, x), 0.0
            if abs(y) > limit_y:
                y, vy = math.copysign(limit_y, y), 0.0
            robot.body.position = (x, y)
            robot.body.velocity = (vx, vy)
            self.space.reindex_shapes_for_body(robot.body)

    def _drive_in_contact(self, robot: _Robot, dt: float) -> None:
        """The force that brings a touching robot's velocity to the commanded one, within what its wheels
        can push (along its heading) and hold (across it); its turn rate is the commanded one."""
        body = robot.body
        heading = body.angle + _FORCE_LOOKAHEAD * robot.omega * dt
        cos_h, sin_h = math.cos(heading), math.sin(heading)
        vx, vy = body.velocity
        mass, drive, hold = self.robot.mass, self._drive_force, self._hold_force
        along = min(drive, max(-drive, mass * (robot.v - (vx * cos_h + vy * sin_h)) / dt))
        # Across the heading (unit vector (sin h, -cos h)) the wheels grip like static friction: they
        # undo the sideways drift since they last gripped, unless that needs more than they can hold.
        sideways = vx * sin_h - vy * cos_h
        robot.slide += sideways * dt
        wanted = -mass * (sideways + robot.slide / dt) / dt
        if abs(wanted) > hold:
            robot.slide = 0.0  # sliding: the wheels grip again wherever this ends
        across = min(hold, max(-hold, wanted))
        body.force = (along * cos_h + across * sin_h, along * sin_h - across * cos_h)
        body.angular_velocity = robot.omega

    def poses(self) -> np.ndarray:
        """True poses, N×3 (x, y, theta), theta unwrapped as pymunk integrates it."""
        rows = [_chipmunk.body_pose(robot.body) for robot in self._robots]
        return np.array(rows, dtype=float).reshape(len(rows), 3)

    def ir_distances(self, poses: np.ndarray | None = None) -> np.ndarray:
        """Distance each of the 8 IR rays travels from its mount point before it hits a shape, N×8.

        A ray that hits nothing within ``ir_range`` reads ``ir_range``. A robot with no shape within
        mount radius + range of its centre cannot see anything, so its rays are not cast at all.
        """
        poses = self.poses() if poses is None else poses
        reach = self._ir_reach
        mount = self.robot.ir_mount_radius
        ray_range = self.robot.ir_range
        out = np.full((len(self._robots), 8), ray_range)
        anything_within = self._queries.anything_within
        ray_fraction = self._queries.ray_fraction
        for index, robot in enumerate(self._robots):
            x, y, theta = float(poses[index, 0]), float(poses[index, 1]), float(poses[index, 2])
            if not anything_within(x, y, reach, robot.query_filter):
                continue
            cos_t, sin_t = math.cos(theta), math.sin(theta)
            row = out[index]
            for k in range(8):
                dx = cos_t * self._ir_cos[k] - sin_t * self._ir_sin[k]
                dy = sin_t * self._ir_cos[k] + cos_t * self._ir_sin[k]
                start = (x + mount * dx, y + mount * dy)
                end = (x + reach * dx, y + reach * dy)
                fraction = ray_fraction(start, end, robot.query_filter)
                if fraction is not None:
                    row[k] = fraction * ray_range
        return out

    def ir_distances_public_api(self, poses: np.ndarray | None = None) -> np.ndarray:
        """The same as :meth:`ir_distances` through pymunk's public API, slower; for checking."""
        poses = self.poses() if poses is None else poses
        mount, ray_range = self.robot.ir_mount_radius, self.robot.ir_range
        out = np.full((len(self._robots), 8), ray_range)
        for index, robot in enumerate(self._robots):
            x, y, theta = poses[index]
            for k, angle in enumerate(self.robot.ir_angles_rad):
                dx, dy = math.cos(theta + angle), math.sin(theta + angle)
                hit = self.space.segment_query_first(
                    (x + mount * dx, y + mount * dy),
                    (x + (mount + ray_range) * dx, y + (mount + ray_range) * dy),
                    0.0,
                    robot.shape.filter,
                )
                if hit is not None:
                    out[index, k] = hit.alpha * ray_range
        return out

    def penetration(self, index: int) -> float:
        """How deep robot ``index`` overlaps the nearest other shape (m); 0 when it overlaps nothing."""
        robot = self._robots[index]
        hit = self.space.point_query_nearest(robot.body.position, self.robot.body_radius, robot.shape.filter)
        if hit is None:
            return 0.0
        return max(0.0, self.robot.body_radius - hit.distance)


def _check_finite(**values: float) -> None:
    for name, value in values.items():
        if not math.isfinite(value):
            raise WorldError(f"{name} must be a finite number, got {value}")
