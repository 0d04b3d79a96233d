"""The 3D scene: arena, Khepera IV look-alikes, trails with time marks, target, obstacles, slots, IR rays.

Everything here is drawn from :class:`khepera_lab.sim.frame.Frame` objects and never touches the
simulation. Costs were chosen from measurements (see ``benchmarks/lab_frame.py``):

* Robots are two batched meshes (coloured bodies; dark wheels and heading arrows) whose instance poses
  are reassigned per frame: two messages per property whatever the number of robots.
* Trails are chunked (:mod:`app.trails`), time marks (paper Fig. 8, 14: robot positions every few
  seconds) are small point clouds, both bounded.

:func:`fit_camera` frames this scene (the arena and the control surfaces beside it) in a browser's view.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable

import numpy as np
import trimesh
import viser

from khepera_lab.model.robot import KheperaIV
from khepera_lab.model.scenario import Arena, BoxObstacle, CylinderObstacle
from khepera_lab.sim.frame import Frame

from ._viser import set_props_together
from .framing import frame_view, free_width
from .look import (
    FAULT_COLOUR,
    LINK_Z,
    MARK_COLOUR,
    OBSTACLE_COLOUR,
    OBSTACLE_HEIGHT,
    TARGET_COLOUR,
    WALL_HEIGHT,
    khepera_meshes,
    link_colours,
    robot_colour,
    yaw_from_quaternion,
    yaw_quaternions,
)
from .surface_view import surface_extent
from .trails import TimeMarks, TrailChunks

DRAG_TIMEOUT = 3.0
"""Seconds without a drag update after which a drag counts as over (the browser went away)."""
RESYNC_DELAY = 0.25
"""Seconds after a drag ends before the gizmos are put back on the simulation's poses."""
MIN_VISIBLE_MOVE = 0.004
"""Metres a robot must move for the robots to be sent again: two pixels of a 2 m arena shown 1,000 pixels
wide (a projector's view). Smaller motion is sent within :data:`MAX_STALE`."""
MIN_VISIBLE_TURN = math.radians(2.0)
"""A turn that moves the heading arrow's tip (7 cm out) by about 2.5 mm."""
MAX_STALE = 0.25
"""Seconds the robots as drawn may lag a smaller motion."""
TRAIL_MIN_STEP = 0.001
"""Metres a robot must have moved since the trail's last point for a new one (a still robot adds none)."""
DragHandler = Callable[[str, float, float, "float | None", "viser.ClientHandle | None"], None]
"""(what: "target" or an obstacle's name, x, y, yaw for a turned box or None, the dragging browser)."""


def scene_extent(arena: Arena, *, surfaces: bool) -> np.ndarray:
    """The points a camera must keep in view: the arena's walls, and the control surfaces if shown."""
    w, h = arena.width / 2 + arena.wall_thickness, arena.height / 2 + arena.wall_thickness
    corners = [(x, y, z) for x in (-w, w) for y in (-h, h) for z in (0.0, WALL_HEIGHT)]
    points = np.array(corners)
    return np.vstack([points, surface_extent(arena)]) if surfaces else points


def fit_camera(
    camera: viser.CameraHandle, arena: Arena, *, surfaces: bool = True, css_width: float | None = None
) -> None:
    """Frame the whole arena (and the control surfaces beside it, with ``surfaces``) in ``camera``'s
    view, centred in the part of the window the panel leaves free (``css_width``: the window's width in
    CSS pixels, which the panel's size is known in), as large as fits (:func:`app.framing.frame_view`)."""
    width, height = max(1, camera.image_width), max(1, camera.image_height)
    fov = camera.fov if 0.05 < camera.fov < 3.0 else math.radians(75.0)
    pose = frame_view(
        scene_extent(arena, surfaces=surfaces), fov, width, height, free=free_width(width, css_width)
    )
    # Position first: viser moves look_at along with a new position; look_at set after it stays put.
    camera.position = pose.position
    camera.look_at = pose.look_at
    camera.up_direction = (0.0, 0.0, 1.0)


class LabScene:
    """All scene nodes of one lab, shared by every browser.

    ``rebuild(frame)`` lays out arena and robots; ``update(frame)`` moves them. Every node lives under
    ``root``. A drag of the target or an obstacle goes to :attr:`on_drag` (its owner decides whether
    that browser may move it); gizmos are moved back to where the simulation has things whenever it
    moved them itself (a reset, a click, another browser, a refused drag).
    """

    def __init__(
        self,
        scene: viser.SceneApi,
        *,
        root: str = "/world",
        trail_period: float = 0.2,
        time_mark_period: float = 5.0,
        max_time_marks: int = 40,
        chunk_points: int = 4,
        max_chunks: int = 240,
        merge_every: int = 8,
    ) -> None:
        self.scene = scene
        self.root = root
        self.trail_period = trail_period
        self.time_mark_period = time_mark_period
        self.max_time_marks = max_time_marks
        self.chunk_points = chunk_points
        self.max_chunks = max_chunks
        self.merge_every = merge_every
        self.show_ir = False
        self.show_slots = True
        self.show_trails = True
        self.arena: Arena | None = None
        self.target_gizmo: viser.TransformControlsHandle | None = None
        self.obstacle_gizmos: dict[str, viser.TransformControlsHandle] = {}
        self.obstacle_specs: dict[str, BoxObstacle | CylinderObstacle] = {}
        self.trails: TrailChunks | None = None
        self.time_marks = TimeMarks(self.scene, max_marks=max_time_marks, prefix=f"{root}/marks")
        self._bodies: viser.BatchedMeshHandle | None = None
        self._marks: viser.BatchedMeshHandle | None = None
        self._slots: viser.BatchedMeshHandle | None = None
        self._ir: viser.LineSegmentsHandle | None = None
        self._links: viser.LineSegmentsHandle | None = None
        self._link_colours: np.ndarray | None = None
        self.show_links = True
        self._colours = np.zeros((0, 3), dtype=np.uint8)
        self._failures: tuple[str | None, ...] = ()
        self._last_trail_time = -math.inf
        self._last_trail_points: np.ndarray | None = None
        self._next_mark_time = 0.0
        self._last_target: tuple[float, float] | None = None
        self._robot: KheperaIV | None = None
        self._resync_at: float | None = None
        self._drawn_poses: np.ndarray | None = None
        """The poses the robots were last sent at (None: send them at the next update)."""
        self._drawn_slots: np.ndarray | None = None
        self._drawn_at = -math.inf
        self.behind = False
        """Whether the robots as sent lag the last frame by a motion too small to send yet: the owner
        calls :meth:`update` with ``exact=True`` within :data:`MAX_STALE` seconds."""
        self.on_drag: DragHandler | None = None  # set by the owner, to hear drags
        self._drags: dict[str, float] = {}
        self.scene.set_up_direction("+z")

    # ------------------------------------------------------------------------------ layout
    def rebuild(self, frame: Frame) -> None:
        """Lay out the arena, robots, target and obstacles for a (new or reset) scenario."""
        arena, robot = frame.scenario.arena, frame.scenario.robot
        self.clear_dynamic()
        self.arena = arena
        self._robot = robot
        self._draw_arena(arena)
        count = frame.robot_count
        self._colours = np.array([robot_colour(i, r) for i, r in enumerate(frame.roles)], dtype=np.uint8)
        self._failures = tuple(frame.controller_failures)
        meshes = khepera_meshes(robot)
        positions, wxyzs = self._instance_poses(frame)
        self._bodies = self.scene.add_batched_meshes_simple(
            f"{self.root}/robots/bodies",
            meshes.body.vertices,
            meshes.body.faces,
            np.tile((1.0, 0.0, 0.0, 0.0), (count, 1)),  # never turned: the body is round
            positions,
            batched_colors=self._body_colours(frame.controller_failures),
            lod="off",
        )
        marks = meshes.marks
        self._marks = self.scene.add_batched_meshes_simple(
            f"{self.root}/robots/marks",
            marks.vertices,
            marks.faces,
            wxyzs,
            positions,
            batched_colors=MARK_COLOUR,
            lod="off",
        )
        self.trails = TrailChunks(
            self.scene,
            self._colours,
            prefix=f"{self.root}/trails",
            chunk_points=self.chunk_points,
            max_chunks=self.max_chunks,
            merge_every=self.merge_every,
        )
        self.trails.set_visible(self.show_trails)
        self.time_marks.colours = self._colours
        if count > 1:
            ring = trimesh.creation.annulus(r_min=0.045, r_max=0.06, height=0.002, sections=32)
            slot_positions = np.zeros((count - 1, 3))
            slot_positions[:, :2] = frame.target_points[1:]
            self._slots = self.scene.add_batched_meshes_simple(
                f"{self.root}/slots",
                ring.vertices,
                ring.faces,
                np.tile((1.0, 0.0, 0.0, 0.0), (count - 1, 1)),
                slot_positions,
                batched_colors=self._colours[1:],
                lod="off",
                visible=self.show_slots,
            )
        self._add_target(frame.goal)
        for obstacle in frame.obstacles:
            self._add_obstacle(obstacle)
        self._last_trail_time = -math.inf
        self._last_trail_points = None
        self._next_mark_time = 0.0
        self.update(frame)

    def clear_dynamic(self) -> None:
        """Remove robots, trails, marks, target, obstacles and rays (the arena is redrawn by rebuild)."""
        self._drawn_poses = None  # the robots are sent whole at the next update
        if self.trails is not None:
            self.trails.clear()
        self._last_trail_points = None
        self.time_marks.clear()
        for handle in (self._bodies, self._marks, self._slots, self._ir, self._links, self.target_gizmo):
            if handle is not None:
                handle.remove()
        self._bodies = self._marks = self._slots = self._ir = self._links = None
        self._link_colours = None
        self.target_gizmo = None
        for gizmo in self.obstacle_gizmos.values():
            gizmo.remove()
        self.obstacle_gizmos.clear()
        self.obstacle_specs.clear()
        self._last_target = None

    def clear_trails(self) -> None:
        """Drop every trail chunk and time mark; new ones start from the robots' current poses."""
        if self.trails is not None:
            self.trails.clear()
        self._last_trail_points = None
        self.time_marks.clear()

    def _draw_arena(self, arena: Arena) -> None:
        w, h, t = arena.width, arena.height, arena.wall_thickness
        self.scene.add_box(
            f"{self.root}/arena/floor",
            color=(236, 236, 230),
            dimensions=(w, h, 0.002),
            position=(0.0, 0.0, -0.0011),
        )
        self.scene.add_grid(
            f"{self.root}/arena/grid",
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
                f"{self.root}/arena/wall_{name}",
                color=(90, 90, 100),
                dimensions=(sx, sy, WALL_HEIGHT),
                position=(x, y, WALL_HEIGHT / 2),
            )

    def _add_target(self, target: tuple[float, float]) -> None:
        assert self.arena is not None
        w, h = self.arena.width / 2, self.arena.height / 2
        self.target_gizmo = self.scene.add_transform_controls(
            f"{self.root}/target",
            scale=0.3,
            active_axes=(True, True, False),
            disable_rotations=True,
            translation_limits=((-w, w), (-h, h), (0.0, 0.0)),
            position=(target[0], target[1], 0.0),
            depth_test=False,
        )
        self.scene.add_cylinder(
            f"{self.root}/target/pole",
            radius=0.006,
            height=0.18,
            color=TARGET_COLOUR,
            position=(0.0, 0.0, 0.09),
        )
        flag = trimesh.creation.annulus(r_min=0.03, r_max=0.05, height=0.003, sections=32)
        self.scene.add_mesh_simple(
            f"{self.root}/target/ring",
            flag.vertices,
            flag.faces,
            color=TARGET_COLOUR,
            position=(0.0, 0.0, 0.002),
        )
        self._last_target = tuple(target)
        self._wire(self.target_gizmo, "target", turns=False)

    def _add_obstacle(self, obstacle: BoxObstacle | CylinderObstacle) -> None:
        assert self.arena is not None
        w, h = self.arena.width / 2, self.arena.height / 2
        angle = obstacle.angle if isinstance(obstacle, BoxObstacle) else 0.0
        box = isinstance(obstacle, BoxObstacle)
        gizmo = self.scene.add_transform_controls(
            f"{self.root}/obstacles/{obstacle.name}",
            scale=0.25,
            active_axes=(True, True, box),  # a box also shows the ring that turns it about z
            disable_rotations=not box,
            disable_sliders=True,
            translation_limits=((-w, w), (-h, h), (0.0, 0.0)),
            position=(obstacle.x, obstacle.y, 0.0),
            wxyz=yaw_quaternions(np.array([angle]))[0],
            depth_test=False,
        )
        if isinstance(obstacle, BoxObstacle):
            self.scene.add_box(
                f"{self.root}/obstacles/{obstacle.name}/shape",
                color=OBSTACLE_COLOUR,
                dimensions=(obstacle.width, obstacle.height, OBSTACLE_HEIGHT),
                position=(0.0, 0.0, OBSTACLE_HEIGHT / 2),
            )
        else:
            self.scene.add_cylinder(
                f"{self.root}/obstacles/{obstacle.name}/shape",
                radius=obstacle.radius,
                height=OBSTACLE_HEIGHT,
                color=OBSTACLE_COLOUR,
                position=(0.0, 0.0, OBSTACLE_HEIGHT / 2),
            )
        self.obstacle_gizmos[obstacle.name] = gizmo
        self.obstacle_specs[obstacle.name] = obstacle
        self._wire(gizmo, obstacle.name, turns=box)

    # ---------------------------------------------------------------------------- dragging
    def _wire(self, gizmo: viser.TransformControlsHandle, what: str, *, turns: bool) -> None:
        @gizmo.on_update
        def _(event: viser.TransformControlsEvent) -> None:
            key = gizmo.name
            if event.phase == "end":
                self._drags.pop(key, None)
                # Soon, put the gizmo where the simulation put the thing (it may have clamped it).
                self._resync_at = time.monotonic() + RESYNC_DELAY
            else:
                self._drags[key] = time.monotonic()
            x, y = (float(v) for v in event.target.position[:2])
            yaw = yaw_from_quaternion(np.asarray(event.target.wxyz)) if turns else None
            if self.on_drag is not None:
                self.on_drag(what, x, y, yaw, event.client)

    def active_drags(self) -> frozenset[str]:
        """Gizmos someone is dragging now (a browser that vanished mid-drag times out)."""
        now = time.monotonic()
        for name, last in list(self._drags.items()):
            if now - last > DRAG_TIMEOUT:
                self._drags.pop(name, None)
        return frozenset(self._drags)

    # ------------------------------------------------------------------------------ per frame
    def _instance_poses(self, frame: Frame) -> tuple[np.ndarray, np.ndarray]:
        positions = np.zeros((frame.robot_count, 3))
        positions[:, :2] = frame.poses[:, :2]
        return positions, yaw_quaternions(frame.poses[:, 2])

    def _body_colours(self, failures: tuple[str | None, ...]) -> np.ndarray:
        colours = self._colours.copy()
        for i, failure in enumerate(failures):
            if failure is not None:
                colours[i] = FAULT_COLOUR
        return colours

    def add_trail_point(self, frame: Frame) -> None:
        """Record the robots' positions in the trail (every ``trail_period``) and the time marks."""
        if self.trails is None:
            return
        if frame.time - self._last_trail_time >= self.trail_period - 1e-9:
            points = frame.poses[:, :2]
            last = self._last_trail_points
            # Robots standing still add nothing: a stopped formation sends no trail updates.
            if last is None or last.shape != points.shape or np.max(np.abs(points - last)) >= TRAIL_MIN_STEP:
                self.trails.add(points)
                self._last_trail_points = points.copy()
            self._last_trail_time = frame.time
        if frame.time >= self._next_mark_time - 1e-9:
            self.time_marks.add(frame, visible=self.show_trails)
            self._next_mark_time = (
                math.floor(frame.time / self.time_mark_period) + 1
            ) * self.time_mark_period


    def update(self, frame: Frame, *, exact: bool = False) -> None:
        """Move robots, slots and rays to ``frame``; move gizmos the simulation moved (not while dragged).

        The robots (and their slots, rays and links) are sent only when one moved or turned visibly
        since they were last sent (:data:`MIN_VISIBLE_MOVE`, :data:`MIN_VISIBLE_TURN`), or when
        something else about them changed; a smaller motion waits, at most :data:`MAX_STALE` seconds
        (then :attr:`behind` asks the owner for an ``exact`` update). Robots at 5 cm/s are then sent 10
        times a second instead of 20: each send moves them 5 mm, two pixels of a projected arena."""
        if self._bodies is None:
            return
        dragging = self.active_drags()
        force = self._resync_at is not None and time.monotonic() >= self._resync_at and not dragging
        if force:
            self._resync_at = None
            self._last_target = None
        if self._robots_due(frame, exact=exact):
            self._draw_robots(frame)
        target_name = f"{self.root}/target"
        if frame.goal != self._last_target and target_name not in dragging and self.target_gizmo is not None:
            self.target_gizmo.position = (frame.goal[0], frame.goal[1], 0.0)
        self._last_target = frame.goal
        self._sync_obstacles(frame, dragging, force)

    def _robots_due(self, frame: Frame, *, exact: bool) -> bool:
        """Whether the robots must be sent now (see :meth:`update`); sets :attr:`behind` otherwise."""
        drawn = self._drawn_poses
        if exact or drawn is None or drawn.shape != frame.poses.shape:
            return True
        if frame.controller_failures != self._failures:
            return True
        links_shown = self.show_links and frame.robot_count > 1 and self._link_colours is not None
        if links_shown and not np.array_equal(self._link_colours_of(frame), self._link_colours):
            return True
        if frame.robot_count == 0:
            return False
        slots = np.asarray(frame.target_points)
        if self._drawn_slots is None or self._drawn_slots.shape != slots.shape:
            return True
        moved = max(float(np.max(np.abs(frame.poses[:, :2] - drawn[:, :2]))),
                    float(np.max(np.abs(slots - self._drawn_slots))))
        turned = float(np.max(np.abs(np.angle(np.exp(1j * (frame.poses[:, 2] - drawn[:, 2]))))))
        if moved >= MIN_VISIBLE_MOVE or turned >= MIN_VISIBLE_TURN:
            return True
        if moved == 0.0 and turned == 0.0 and not self.show_ir:
            self.behind = False
            return False
        if time.monotonic() - self._drawn_at >= MAX_STALE:
            return True
        self.behind = True
        return False

    def _draw_robots(self, frame: Frame) -> None:
        assert self._bodies is not None and self._marks is not None
        positions, wxyzs = self._instance_poses(frame)
        self._bodies.batched_positions = positions  # a round body: its heading shows in the marks only
        set_props_together(self._marks, batched_positions=positions, batched_wxyzs=wxyzs)
        if frame.controller_failures != self._failures:
            self._failures = tuple(frame.controller_failures)
            self._bodies.batched_colors = self._body_colours(frame.controller_failures)
        if self._slots is not None and self.show_slots:
            slot_positions = np.zeros((frame.robot_count - 1, 3))
            slot_positions[:, :2] = frame.target_points[1:]
            self._slots.batched_positions = slot_positions
        if self.show_ir:
            self._update_ir(frame)
        if self.show_links:
            self._update_links(frame)
        self._drawn_poses = np.array(frame.poses, copy=True)
        self._drawn_slots = np.array(frame.target_points, copy=True)
        self._drawn_at = time.monotonic()
        self.behind = False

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
                if f"{self.root}/obstacles/{name}" not in dragging:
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
            self._ir = self.scene.add_line_segments(f"{self.root}/ir", segments, colours, thickness=0.003)
        else:
            self._ir.points = segments
            self._ir.colors = colours

    def _update_links(self, frame: Frame) -> None:
        """A line from the leader to each follower, coloured by how old its last radio message is."""
        count = frame.robot_count
        if count < 2:
            return
        segments = np.zeros((count - 1, 2, 3), dtype=np.float32)
        segments[:, 0, :2] = frame.poses[0, :2]
        segments[:, 1, :2] = frame.poses[1:, :2]
        segments[:, :, 2] = LINK_Z
        colours = self._link_colours_of(frame)
        if self._links is None:
            self._link_colours = colours
            self._links = self.scene.add_line_segments(
                f"{self.root}/links", segments, np.repeat(colours[:, None, :], 2, axis=1), thickness=0.012
            )
            return
        self._links.points = segments
        if self._link_colours is None or not np.array_equal(colours, self._link_colours):
            self._link_colours = colours
            self._links.colors = np.repeat(colours[:, None, :], 2, axis=1)

    @property
    def robot_positions_sent(self) -> np.ndarray | None:
        """The robots' positions (N×3) as last sent to the browsers; None before the first frame."""
        if self._bodies is None:
            return None
        return np.array(self._bodies.batched_positions)

    @staticmethod
    def _link_colours_of(frame: Frame) -> np.ndarray:
        timeout = frame.faults.drop_timeout or 2.0
        return link_colours(np.array(frame.link_age[1:]), np.array(frame.dropped[1:]), timeout)

    @property
    def link_colours(self) -> np.ndarray | None:
        """The colour (k×3 uint8) of each leader → follower line as last sent to the browsers; None
        while no lines are drawn (hidden, or fewer than two robots)."""
        if self._links is None:
            return None
        return np.asarray(self._links.colors)[:, 0, :]

    def set_links_visible(self, visible: bool) -> None:
        self._drawn_poses = None  # the robots are sent whole at the next update
        self.show_links = visible
        if not visible and self._links is not None:
            self._links.remove()
            self._links = None
            self._link_colours = None

    def set_ir_visible(self, visible: bool) -> None:
        self._drawn_poses = None  # the robots are sent whole at the next update
        self.show_ir = visible
        if not visible and self._ir is not None:
            self._ir.remove()
            self._ir = None

    def set_slots_visible(self, visible: bool) -> None:
        self._drawn_poses = None  # the robots are sent whole at the next update
        self.show_slots = visible
        if self._slots is not None:
            self._slots.visible = visible

    def set_trails_visible(self, visible: bool) -> None:
        self.show_trails = visible
        if self.trails is not None:
            self.trails.set_visible(visible)
        self.time_marks.set_visible(visible)

    def clear_all(self) -> None:
        """Remove every node of this scene (a sandbox that closes)."""
        self.clear_dynamic()
        self.scene.remove_by_name(self.root)
