"""The 3D scene: arena, Khepera IV look-alikes, trails with time marks, target, obstacles, slots, IR rays.

Everything here is drawn from :class:`khepera_lab.simulation.Frame` objects and never touches the
simulation. Costs were chosen from measurements (see ``benchmarks/lab_frame.py``):

* Robots are three batched meshes (bodies, wheels, heading marks) whose instance poses are reassigned
  per frame; one message per property whatever the number of robots.
* Trails are chunked: the last few points live in a small "tail" node that is re-sent when it grows; every
  ``chunk_points`` points the tail is frozen into its own line-segments node, and the oldest chunks are
  removed, so memory and bandwidth stay flat over hours.
* Time marks (paper Fig. 8, 14: robot positions every few seconds) are small point clouds, also bounded.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np
import trimesh
import viser

from khepera_lab.robot import KheperaIV
from khepera_lab.scenario import Arena, BoxObstacle, CylinderObstacle
from khepera_lab.simulation import Frame

LEADER_COLOUR = (230, 120, 20)
FOLLOWER_COLOURS = (
    (40, 110, 220),
    (30, 160, 80),
    (150, 60, 200),
    (0, 160, 170),
    (200, 50, 120),
    (120, 120, 30),
)
FAULT_COLOUR = (120, 120, 120)
TARGET_COLOUR = (220, 30, 30)
OBSTACLE_COLOUR = (140, 100, 70)
OBSTACLE_HEIGHT = 0.1
WALL_HEIGHT = 0.08
TRAIL_Z = 0.002


def robot_colour(index: int, role: str) -> tuple[int, int, int]:
    """The colour of robot ``index``: orange for the leader, a cycling palette for followers."""
    if role == "leader":
        return LEADER_COLOUR
    return FOLLOWER_COLOURS[(index - 1) % len(FOLLOWER_COLOURS)]


def yaw_quaternions(theta: np.ndarray) -> np.ndarray:
    """wxyz quaternions (N×4) of rotations by ``theta`` about +z."""
    half = np.asarray(theta, dtype=np.float64) / 2.0
    quats = np.zeros((half.shape[0], 4))
    quats[:, 0] = np.cos(half)
    quats[:, 3] = np.sin(half)
    return quats


def yaw_from_quaternion(wxyz: np.ndarray) -> float:
    """The rotation about +z of a wxyz quaternion (its tilt, if any, is ignored)."""
    w, x, y, z = (float(v) for v in wxyz)
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


# --------------------------------------------------------------------------------- robot meshes
@dataclass(frozen=True)
class RobotMeshes:
    """The three parts of a Khepera IV look-alike, in the robot's frame (x forward, z up)."""

    body: trimesh.Trimesh
    wheels: trimesh.Trimesh
    heading: trimesh.Trimesh


def khepera_meshes(robot: KheperaIV) -> RobotMeshes:
    """Build the robot from primitives: a round body over two wheels, with a heading arrow on top.

    The body floats a few millimetres above the floor so that the wheels show below its rim, as on the
    real robot seen from the side; the arrow points along the robot's +x (its heading).
    """
    clearance = 0.008
    body_height = robot.body_height - clearance
    body = trimesh.creation.cylinder(radius=robot.body_radius, height=body_height, sections=40)
    body.apply_translation((0.0, 0.0, clearance + body_height / 2))
    wheel_width = 0.01
    wheels = []
    for side in (-1.0, 1.0):
        wheel = trimesh.creation.cylinder(radius=robot.wheel_radius, height=wheel_width, sections=24)
        wheel.apply_transform(trimesh.transformations.rotation_matrix(math.pi / 2, (1.0, 0.0, 0.0)))
        offset = side * (robot.axle_length / 2 + wheel_width / 2)
        wheel.apply_translation((0.0, offset, robot.wheel_radius))
        wheels.append(wheel)
    r = robot.body_radius
    arrow_2d = np.array([[0.85 * r, 0.0], [-0.35 * r, 0.5 * r], [-0.35 * r, -0.5 * r]])
    heading = convex_prism(arrow_2d, robot.body_height, robot.body_height + 0.004)
    return RobotMeshes(body=body, wheels=trimesh.util.concatenate(wheels), heading=heading)


def convex_prism(polygon: np.ndarray, z_bottom: float, z_top: float) -> trimesh.Trimesh:
    """A prism over a convex polygon given counter-clockwise (K×2), from ``z_bottom`` to ``z_top``."""
    k = len(polygon)
    vertices = np.vstack(
        [np.column_stack([polygon, np.full(k, z_bottom)]), np.column_stack([polygon, np.full(k, z_top)])]
    )
    faces = []
    for i in range(1, k - 1):
        faces.append((0, i + 1, i))  # bottom, facing down
        faces.append((k, k + i, k + i + 1))  # top, facing up
    for i in range(k):
        j = (i + 1) % k
        faces.append((i, j, k + j))
        faces.append((i, k + j, k + i))
    return trimesh.Trimesh(vertices=vertices, faces=np.array(faces), process=False)


# ------------------------------------------------------------------------------------------ trails
class TrailChunks:
    """Trails of N robots as bounded chunks of line segments, oldest dropped.

    ``add(points)`` appends one point per robot. The tail (points since the last chunk) is re-sent each
    time; a full tail becomes an immutable chunk node of N×``chunk_points`` segments.
    """

    def __init__(
        self,
        scene: viser.SceneApi,
        colours: np.ndarray,
        *,
        prefix: str = "/trails",
        chunk_points: int = 32,
        max_chunks: int = 120,
        thickness: float = 0.006,
    ) -> None:
        self._scene = scene
        self._colours = np.asarray(colours, dtype=np.uint8)
        self._prefix = prefix
        self.chunk_points = chunk_points
        self.max_chunks = max_chunks
        self._thickness = thickness
        self._tail: list[np.ndarray] = []
        self._tail_handle: viser.LineSegmentsHandle | None = None
        self.chunks: deque[viser.LineSegmentsHandle] = deque()
        self._next_chunk_id = 0
        self.visible = True

    def _segments(self, points: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        stacked = np.stack(points)  # K+1 × N × 2
        count = stacked.shape[1]
        starts, ends = stacked[:-1], stacked[1:]
        segments = np.zeros((count, len(points) - 1, 2, 3), dtype=np.float32)
        segments[:, :, 0, :2] = np.transpose(starts, (1, 0, 2))
        segments[:, :, 1, :2] = np.transpose(ends, (1, 0, 2))
        segments[..., 2] = TRAIL_Z
        colours = np.broadcast_to(self._colours[:, None, None, :], segments.shape).reshape(-1, 2, 3)
        return segments.reshape(-1, 2, 3), np.ascontiguousarray(colours)

    def add(self, points: np.ndarray) -> None:
        """Append one (x, y) point per robot (N×2)."""
        self._tail.append(np.asarray(points, dtype=np.float32)[:, :2].copy())
        if len(self._tail) < 2:
            return
        segments, colours = self._segments(self._tail)
        if len(self._tail) > self.chunk_points:
            handle = self._scene.add_line_segments(
                f"{self._prefix}/chunk_{self._next_chunk_id}",
                segments,
                colours,
                thickness=self._thickness,
                visible=self.visible,
            )
            self._next_chunk_id += 1
            self.chunks.append(handle)
            while len(self.chunks) > self.max_chunks:
                self.chunks.popleft().remove()
            self._tail = [self._tail[-1]]
            if self._tail_handle is not None:
                self._tail_handle.remove()
                self._tail_handle = None
            return
        if self._tail_handle is None:
            self._tail_handle = self._scene.add_line_segments(
                f"{self._prefix}/tail", segments, colours, thickness=self._thickness, visible=self.visible
            )
        else:
            self._tail_handle.points = segments
            self._tail_handle.colors = colours

    def set_visible(self, visible: bool) -> None:
        self.visible = visible
        for handle in self.chunks:
            handle.visible = visible
        if self._tail_handle is not None:
            self._tail_handle.visible = visible

    def clear(self) -> None:
        """Remove every chunk and the tail."""
        while self.chunks:
            self.chunks.popleft().remove()
        if self._tail_handle is not None:
            self._tail_handle.remove()
            self._tail_handle = None
        self._tail = []

    @property
    def segment_count(self) -> int:
        """Segments currently in the scene (chunks and tail), for tests and the benchmark."""
        total = sum(int(h.points.shape[0]) for h in self.chunks)
        if self._tail_handle is not None:
            total += int(self._tail_handle.points.shape[0])
        return total


# ------------------------------------------------------------------------------------------- scene
class LabScene:
    """All scene nodes of one lab, shared by every browser.

    ``rebuild(scenario)`` lays out arena and robots; ``update(frame)`` moves them. Dragging is wired by
    :class:`app.server.Lab`, which owns the transform controls' callbacks; this class only creates the
    gizmos and moves them when the simulation changed a pose itself (a reset, a click, another browser).
    """

    def __init__(
        self,
        server: viser.ViserServer,
        *,
        trail_period: float = 0.1,
        time_mark_period: float = 5.0,
        max_time_marks: int = 40,
        chunk_points: int = 32,
        max_chunks: int = 120,
    ) -> None:
        self.server = server
        self.scene = server.scene
        self.trail_period = trail_period
        self.time_mark_period = time_mark_period
        self.max_time_marks = max_time_marks
        self.chunk_points = chunk_points
        self.max_chunks = max_chunks
        self.show_ir = False
        self.show_slots = True
        self.show_trails = True
        self.arena: Arena | None = None
        self.target_gizmo: viser.TransformControlsHandle | None = None
        self.obstacle_gizmos: dict[str, viser.TransformControlsHandle] = {}
        self.obstacle_specs: dict[str, BoxObstacle | CylinderObstacle] = {}
        self.trails: TrailChunks | None = None
        self.time_marks: deque[tuple[viser.PointCloudHandle, viser.LabelHandle | None]] = deque()
        self._last_label_at: tuple[float, float] | None = None
        self._bodies: viser.BatchedMeshHandle | None = None
        self._wheels: viser.BatchedMeshHandle | None = None
        self._headings: viser.BatchedMeshHandle | None = None
        self._slots: viser.BatchedMeshHandle | None = None
        self._ir: viser.LineSegmentsHandle | None = None
        self._colours = np.zeros((0, 3), dtype=np.uint8)
        self._faults: tuple[str | None, ...] = ()
        self._last_trail_time = -math.inf
        self._next_mark_time = 0.0
        self._last_target: tuple[float, float] | None = None
        self._robot: KheperaIV | None = None
        self._resync_step: int | None = None
        self.on_obstacle_gizmo_added = None  # set by the Lab: called with (name, gizmo) to wire dragging
        self.on_target_gizmo_added = None
        self.scene.set_up_direction("+z")

    # ------------------------------------------------------------------------------ layout
    def rebuild(self, arena: Arena, robot: KheperaIV, frame: Frame) -> None:
        """Lay out the arena, robots, target and obstacles for a (new or reset) scenario."""
        self.clear_dynamic()
        self.arena = arena
        self._robot = robot
        self._draw_arena(arena)
        count = frame.robot_count
        self._colours = np.array([robot_colour(i, r) for i, r in enumerate(frame.roles)], dtype=np.uint8)
        self._faults = tuple(frame.faults)
        meshes = khepera_meshes(robot)
        positions, wxyzs = self._instance_poses(frame)
        self._bodies = self.scene.add_batched_meshes_simple(
            "/robots/bodies",
            meshes.body.vertices,
            meshes.body.faces,
            wxyzs,
            positions,
            batched_colors=self._body_colours(frame.faults),
            lod="off",
        )
        self._wheels, self._headings = (
            self.scene.add_batched_meshes_simple(
                f"/robots/{part}",
                mesh.vertices,
                mesh.faces,
                wxyzs,
                positions,
                batched_colors=colour,
                lod="off",
            )
            for part, mesh, colour in (
                ("wheels", meshes.wheels, (35, 35, 35)),
                ("headings", meshes.heading, (250, 250, 250)),
            )
        )
        self.trails = TrailChunks(
            self.scene, self._colours, chunk_points=self.chunk_points, max_chunks=self.max_chunks
        )
        self.trails.set_visible(self.show_trails)
        if count > 1:
            ring = trimesh.creation.annulus(r_min=0.045, r_max=0.06, height=0.002, sections=32)
            slot_positions = np.zeros((count - 1, 3))
            slot_positions[:, :2] = frame.targets[1:]
            self._slots = self.scene.add_batched_meshes_simple(
                "/slots",
                ring.vertices,
                ring.faces,
                np.tile((1.0, 0.0, 0.0, 0.0), (count - 1, 1)),
                slot_positions,
                batched_colors=self._colours[1:],
                lod="off",
                visible=self.show_slots,
            )
        self._add_target(frame.target)
        for obstacle in frame.obstacles:
            self._add_obstacle(obstacle)
        self._last_trail_time = -math.inf
        self._next_mark_time = 0.0
        self.update(frame)

    def clear_dynamic(self) -> None:
        """Remove robots, trails, marks, target, obstacles and rays (the arena is redrawn by rebuild)."""
        if self.trails is not None:
            self.trails.clear()
        self.clear_time_marks()
        for handle in (self._bodies, self._wheels, self._headings, self._slots, self._ir, self.target_gizmo):
            if handle is not None:
                handle.remove()
        self._bodies = self._wheels = self._headings = self._slots = self._ir = None
        self.target_gizmo = None
        for gizmo in self.obstacle_gizmos.values():
            gizmo.remove()
        self.obstacle_gizmos.clear()
        self.obstacle_specs.clear()
        self._last_target = None

    def clear_time_marks(self) -> None:
        while self.time_marks:
            cloud, label = self.time_marks.popleft()
            cloud.remove()
            if label is not None:
                label.remove()
        self._last_label_at = None

    def clear_trails(self) -> None:
        """Drop every trail chunk and time mark; new ones start from the robots' current poses."""
        if self.trails is not None:
            self.trails.clear()
        self.clear_time_marks()

    def _draw_arena(self, arena: Arena) -> None:
        w, h, t = arena.width, arena.height, arena.wall_thickness
        self.scene.add_box(
            "/arena/floor", color=(236, 236, 230), dimensions=(w, h, 0.002), position=(0.0, 0.0, -0.0011)
        )
        self.scene.add_grid(
            "/arena/grid",
            width=w,
            height=h,
            cell_size=0.25,
            section_size=1.0,
            plane="xy",
            position=(0.0, 0.0, 0.0005),
            cell_color=(200, 200, 200),
            section_color=(150, 150, 150),
        )
        walls = {
            "north": ((0.0, h / 2 + t / 2), (w + 2 * t, t)),
            "south": ((0.0, -h / 2 - t / 2), (w + 2 * t, t)),
            "east": ((w / 2 + t / 2, 0.0), (t, h)),
            "west": ((-w / 2 - t / 2, 0.0), (t, h)),
        }
        for name, ((x, y), (sx, sy)) in walls.items():
            self.scene.add_box(
                f"/arena/wall_{name}",
                color=(90, 90, 100),
                dimensions=(sx, sy, WALL_HEIGHT),
                position=(x, y, WALL_HEIGHT / 2),
            )

    def _add_target(self, target: tuple[float, float]) -> None:
        assert self.arena is not None
        w, h = self.arena.width / 2, self.arena.height / 2
        self.target_gizmo = self.scene.add_transform_controls(
            "/target",
            scale=0.3,
            active_axes=(True, True, False),
            disable_rotations=True,
            translation_limits=((-w, w), (-h, h), (0.0, 0.0)),
            position=(target[0], target[1], 0.0),
            depth_test=False,
        )
        self.scene.add_cylinder(
            "/target/pole", radius=0.006, height=0.18, color=TARGET_COLOUR, position=(0.0, 0.0, 0.09)
        )
        flag = trimesh.creation.annulus(r_min=0.03, r_max=0.05, height=0.003, sections=32)
        self.scene.add_mesh_simple(
            "/target/ring", flag.vertices, flag.faces, color=TARGET_COLOUR, position=(0.0, 0.0, 0.002)
        )
        self._last_target = tuple(target)
        if self.on_target_gizmo_added is not None:
            self.on_target_gizmo_added(self.target_gizmo)

    def _add_obstacle(self, obstacle: BoxObstacle | CylinderObstacle) -> None:
        assert self.arena is not None
        w, h = self.arena.width / 2, self.arena.height / 2
        angle = obstacle.angle if isinstance(obstacle, BoxObstacle) else 0.0
        gizmo = self.scene.add_transform_controls(
            f"/obstacles/{obstacle.name}",
            scale=0.25,
            active_axes=(True, True, False),
            disable_rotations=True,
            translation_limits=((-w, w), (-h, h), (0.0, 0.0)),
            position=(obstacle.x, obstacle.y, 0.0),
            wxyz=yaw_quaternions(np.array([angle]))[0],
            depth_test=False,
        )
        if isinstance(obstacle, BoxObstacle):
            self.scene.add_box(
                f"/obstacles/{obstacle.name}/shape",
                color=OBSTACLE_COLOUR,
                dimensions=(obstacle.width, obstacle.height, OBSTACLE_HEIGHT),
                position=(0.0, 0.0, OBSTACLE_HEIGHT / 2),
            )
        else:
            self.scene.add_cylinder(
                f"/obstacles/{obstacle.name}/shape",
                radius=obstacle.radius,
                height=OBSTACLE_HEIGHT,
                color=OBSTACLE_COLOUR,
                position=(0.0, 0.0, OBSTACLE_HEIGHT / 2),
            )
        self.obstacle_gizmos[obstacle.name] = gizmo
        self.obstacle_specs[obstacle.name] = obstacle
        if self.on_obstacle_gizmo_added is not None:
            self.on_obstacle_gizmo_added(obstacle.name, gizmo)

    # ------------------------------------------------------------------------------ per frame
    def _instance_poses(self, frame: Frame) -> tuple[np.ndarray, np.ndarray]:
        positions = np.zeros((frame.robot_count, 3))
        positions[:, :2] = frame.poses[:, :2]
        return positions, yaw_quaternions(frame.poses[:, 2])

    def _body_colours(self, faults: tuple[str | None, ...]) -> np.ndarray:
        colours = self._colours.copy()
        for i, fault in enumerate(faults):
            if fault is not None:
                colours[i] = FAULT_COLOUR
        return colours

    def add_trail_point(self, frame: Frame) -> None:
        """Record the robots' positions in the trail (every ``trail_period``) and the time marks."""
        if self.trails is None:
            return
        if frame.time - self._last_trail_time >= self.trail_period - 1e-9:
            self.trails.add(frame.poses[:, :2])
            self._last_trail_time = frame.time
        if frame.time >= self._next_mark_time - 1e-9:
            self._add_time_mark(frame)
            self._next_mark_time = (
                math.floor(frame.time / self.time_mark_period) + 1
            ) * self.time_mark_period

    def _add_time_mark(self, frame: Frame) -> None:
        points = np.zeros((frame.robot_count, 3), dtype=np.float32)
        points[:, :2] = frame.poses[:, :2]
        points[:, 2] = TRAIL_Z + 0.001
        key = f"{frame.step}"
        cloud = self.scene.add_point_cloud(
            f"/marks/points_{key}",
            points,
            colors=self._colours,
            point_size=0.03,
            point_shape="circle",
            visible=self.show_trails,
        )
        # A time label by the leader, unless it would sit on the previous one (a leader that waits).
        leader = (float(frame.poses[0, 0]), float(frame.poses[0, 1]))
        label = None
        if self._last_label_at is None or math.dist(leader, self._last_label_at) > 0.12:
            self._last_label_at = leader
            label = self.scene.add_label(
                f"/marks/label_{key}",
                f"{frame.time:.0f} s",
                position=(leader[0], leader[1] + 0.1, 0.02),
                font_size_mode="scene",
                font_scene_height=0.05,
                visible=self.show_trails,
            )
        self.time_marks.append((cloud, label))
        while len(self.time_marks) > self.max_time_marks:
            old_cloud, old_label = self.time_marks.popleft()
            old_cloud.remove()
            if old_label is not None:
                old_label.remove()

    def resync(self, after_step: int) -> None:
        """Put every gizmo back on the simulation's pose once frame ``after_step`` is drawn (after a drag,
        the simulation may have clamped or refused where the user let go)."""
        self._resync_step = after_step

    def update(self, frame: Frame, *, dragging: set[str] | frozenset[str] = frozenset()) -> None:
        """Move robots, slots and rays to ``frame``; move gizmos the simulation moved (not while dragged)."""
        if self._bodies is None:
            return
        force = self._resync_step is not None and frame.step >= self._resync_step and not dragging
        if force:
            self._resync_step = None
            self._last_target = None
        positions, wxyzs = self._instance_poses(frame)
        for handle in (self._bodies, self._wheels, self._headings):
            assert handle is not None
            handle.batched_positions = positions
            handle.batched_wxyzs = wxyzs
        if frame.faults != self._faults:
            self._faults = tuple(frame.faults)
            self._bodies.batched_colors = self._body_colours(frame.faults)
        if self._slots is not None and self.show_slots:
            slot_positions = np.zeros((frame.robot_count - 1, 3))
            slot_positions[:, :2] = frame.targets[1:]
            self._slots.batched_positions = slot_positions
        if self.show_ir:
            self._update_ir(frame)
        if frame.target != self._last_target and "/target" not in dragging and self.target_gizmo is not None:
            self.target_gizmo.position = (frame.target[0], frame.target[1], 0.0)
        self._last_target = frame.target
        self._sync_obstacles(frame, dragging, force)

    def _sync_obstacles(self, frame: Frame, dragging: set[str] | frozenset[str], force: bool = False) -> None:
        current = {o.name: o for o in frame.obstacles}
        for name in list(self.obstacle_gizmos):
            if name not in current:
                self.obstacle_gizmos.pop(name).remove()
                self.obstacle_specs.pop(name, None)
        for name, spec in current.items():
            known = self.obstacle_specs.get(name)
            if known is None:
                self._add_obstacle(spec)
            elif known != spec or force:
                self.obstacle_specs[name] = spec
                if f"/obstacles/{name}" not in dragging:
                    gizmo = self.obstacle_gizmos[name]
                    gizmo.position = (spec.x, spec.y, 0.0)
                    if isinstance(spec, BoxObstacle):
                        gizmo.wxyz = yaw_quaternions(np.array([spec.angle]))[0]

    def _update_ir(self, frame: Frame) -> None:
        assert self._robot is not None
        robot = self._robot
        angles = np.array(robot.ir_angles_rad)
        theta = frame.poses[:, 2:3] + angles[None, :]  # N×8
        cos, sin = np.cos(theta), np.sin(theta)
        mount = robot.ir_mount_radius
        reach = mount + np.minimum(frame.ir_distance, robot.ir_range)
        segments = np.zeros((frame.robot_count * 8, 2, 3), dtype=np.float32)
        x, y = frame.poses[:, 0:1], frame.poses[:, 1:2]
        segments[:, 0, 0] = (x + mount * cos).ravel()
        segments[:, 0, 1] = (y + mount * sin).ravel()
        segments[:, 1, 0] = (x + reach * cos).ravel()
        segments[:, 1, 1] = (y + reach * sin).ravel()
        segments[:, :, 2] = 0.03
        seen = (frame.ir_distance < robot.ir_range - 1e-6).ravel()
        colours = np.where(seen[:, None, None], np.array([230, 40, 40]), np.array([60, 200, 90]))
        colours = np.broadcast_to(colours, segments.shape).astype(np.uint8)
        if self._ir is None:
            self._ir = self.scene.add_line_segments("/ir", segments, colours, thickness=0.003)
        else:
            self._ir.points = segments
            self._ir.colors = colours

    def set_ir_visible(self, visible: bool) -> None:
        self.show_ir = visible
        if not visible and self._ir is not None:
            self._ir.remove()
            self._ir = None

    def set_slots_visible(self, visible: bool) -> None:
        self.show_slots = visible
        if self._slots is not None:
            self._slots.visible = visible

    def set_trails_visible(self, visible: bool) -> None:
        self.show_trails = visible
        if self.trails is not None:
            self.trails.set_visible(visible)
        for cloud, label in self.time_marks:
            cloud.visible = visible
            if label is not None:
                label.visible = visible
