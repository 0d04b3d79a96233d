"""The control surface of a controller as a 3D surface beside the arena (paper Fig. 18-19).

Two coloured surfaces, v_L(e, d) and v_R(e, d), sampled by :func:`khepera_lab.controllers.surface.control_surface`,
with the chosen robot's recent (e, d) path drawn on each (its height read off the surface, so the path
lies on it). The surfaces stand next to the arena in the same 3D scene, so the projector shows robots
and surface at once; the panel can hide them.
"""

from __future__ import annotations

import math
import time

import numpy as np
import trimesh
import viser
from trimesh.visual import TextureVisuals
from trimesh.visual.material import PBRMaterial

from khepera_lab.controllers import make_controller
from khepera_lab.controllers.surface import ControlSurface, control_surface
from khepera_lab.model.robot import KheperaIV
from khepera_lab.model.scenario import Arena, ControllerConfig
from khepera_lab.sim.frame import Frame

from .plots import RingHistory

SURFACE_WIDTH = 1.2  # metres of scene along e
SURFACE_DEPTH = 1.0  # metres of scene along d
SURFACE_HEIGHT = 0.5  # metres of scene from -limit to +limit
SURFACE_BASE = 0.3  # metres of scene at zero speed
SURFACE_GAP = 0.5  # metres of floor between the arena's wall and the surfaces (room for the speed ticks)
SURFACE_OFFSETS = {"v_L": 0.8, "v_R": -0.8}
"""Where each wheel's surface stands along y (its centre). The gap between them (0.6 m) is wide enough that,
seen from the lab's camera tilt (35°), the near one's top never covers the far one's bottom."""
LABEL_SCALE = 1.0
"""Screen-space size of the surfaces' labels: they keep their pixel size at every window size, so the
ticks stay readable on a projector. Not larger: with any other scale viser 1.1's client drew none of
them for a browser that joined after they were made (seen in Chromium at 1.15)."""
SURFACE_PATH_POINTS = 150
"""The (e, d) path drawn on the control surface keeps about this many points (whole chunks leave it)."""
SURFACE_PATH_CHUNK = 25
"""Points per node of the path: the newest chunk is re-sent as it grows, full ones never again."""
SURFACE_PATH_PERIOD = 1.0
"""At most one path redraw per this many seconds of wall time (the path is the biggest message)."""


def _colour_map(values: np.ndarray) -> np.ndarray:
    """Blue (negative) through white to red (positive), values in [-1, 1], as RGBA uint8."""
    v = np.clip(values, -1.0, 1.0)
    rgba = np.full((v.size, 4), 255, dtype=np.uint8)
    pos, neg = np.clip(v, 0, 1), np.clip(-v, 0, 1)
    rgba[:, 0] = (255 - 200 * neg).astype(np.uint8)
    rgba[:, 1] = (255 - 200 * (pos + neg)).astype(np.uint8)
    rgba[:, 2] = (255 - 200 * pos).astype(np.uint8)
    return rgba


def bilinear(surface: ControlSurface, values: np.ndarray, e: np.ndarray, d: np.ndarray) -> np.ndarray:
    """``values`` (d × e grid of ``surface``) interpolated at the points (e, d), clamped to the grid."""
    e_grid, d_grid = surface.e, surface.d
    fe = np.interp(e, e_grid, np.arange(e_grid.size))
    fd = np.interp(d, d_grid, np.arange(d_grid.size))
    j0 = np.clip(np.floor(fe).astype(int), 0, e_grid.size - 2)
    i0 = np.clip(np.floor(fd).astype(int), 0, d_grid.size - 2)
    te, td = fe - j0, fd - i0
    top = values[i0, j0] * (1 - te) + values[i0, j0 + 1] * te
    bottom = values[i0 + 1, j0] * (1 - te) + values[i0 + 1, j0 + 1] * te
    return top * (1 - td) + bottom * td


def surface_origin(arena: Arena) -> np.ndarray:
    """The scene point the surfaces are laid out around: beside the arena's +x wall, at y = 0."""
    return np.array([arena.width / 2 + SURFACE_GAP + SURFACE_WIDTH / 2, 0.0, 0.0])


def surface_extent(arena: Arena) -> np.ndarray:
    """The corners of the boxes the two surfaces (with their labels) stand in, n × 3: what a camera
    must keep in view to show them whole."""
    origin = surface_origin(arena)
    top = SURFACE_BASE + SURFACE_HEIGHT / 2 + 0.08  # the title label sits on the top corner
    corners = []
    for offset in SURFACE_OFFSETS.values():
        for x in (-SURFACE_WIDTH / 2 - 0.3, SURFACE_WIDTH / 2 + 0.35):  # the speed and d ticks stand out
            for y in (-SURFACE_DEPTH / 2 - 0.12, SURFACE_DEPTH / 2):
                for z in (0.0, top):
                    corners.append(origin + np.array([x, offset + y, z]))
    return np.array(corners)


class SurfaceView:
    """Both wheel surfaces of one controller, and one robot's (e, d) path on them."""

    def __init__(
        self,
        scene: viser.SceneApi,
        *,
        root: str = "/surface",
        d_max: float = 1.0,
        resolution: tuple[int, int] = (49, 33),
    ) -> None:
        self.scene = scene
        self.root = root
        self.note = ""
        self.d_max = d_max
        self.resolution = resolution
        self.surface: ControlSurface | None = None
        self.visible = True
        self._wheel_limit = 0.1
        self._origin = np.zeros(3)
        self._nodes: list[viser.SceneNodeHandle] = []
        self._paths: dict[tuple[str, int], viser.LineSegmentsHandle] = {}
        """The path's chunk nodes by (wheel, chunk number)."""
        self._complete_paths: set[tuple[str, int]] = set()
        """Chunks drawn with all their points: they are not sent again."""
        self.title = ""

    def _to_scene(self, e: np.ndarray, d: np.ndarray, v: np.ndarray, offset_y: float) -> np.ndarray:
        x = self._origin[0] + (np.asarray(e) / math.pi) * SURFACE_WIDTH / 2
        y = self._origin[1] + offset_y + (np.asarray(d) / self.d_max - 0.5) * SURFACE_DEPTH
        z = SURFACE_BASE + (np.asarray(v) / self._wheel_limit) * SURFACE_HEIGHT / 2
        return np.stack([x, y, z], axis=-1)

    def show(self, config: ControllerConfig, robot: KheperaIV, arena: Arena, label: str, d_s: float = 0.0) -> None:
        """Sample the controller ``config`` builds and draw its two surfaces beside ``arena``."""
        controller = make_controller(config, robot)
        self._wheel_limit = robot.max_wheel_speed
        self.surface = control_surface(
            controller,
            wheel_limit=robot.max_wheel_speed,
            d_range=(0.0, self.d_max),
            resolution=self.resolution,
            d_s=d_s,
        )
        self._origin = surface_origin(arena)
        self.title = label
        self._draw()

    def clear(self) -> None:
        """Remove both surfaces, their axes and paths."""
        self._clear()
        self.surface = None

    def _clear(self) -> None:
        for node in self._nodes:
            node.remove()
        self._nodes = []
        self.clear_path()

    def _draw(self) -> None:
        self._clear()
        surface = self.surface
        assert surface is not None
        e_mesh, d_mesh = np.meshgrid(surface.e, surface.d)
        n_d, n_e = e_mesh.shape
        index = np.arange(n_d * n_e).reshape(n_d, n_e)
        a, b = index[:-1, :-1].ravel(), index[:-1, 1:].ravel()
        c, d = index[1:, :-1].ravel(), index[1:, 1:].ravel()
        faces = np.concatenate([np.stack([a, b, d], 1), np.stack([a, d, c], 1)])
        for wheel, values in (("v_L", surface.v_left), ("v_R", surface.v_right)):
            offset = SURFACE_OFFSETS[wheel]
            vertices = self._to_scene(e_mesh.ravel(), d_mesh.ravel(), values.ravel(), offset)
            # One sheet with a double-sided material and the colour map as vertex colours: half the bytes
            # of a sheet and its reversed copy, which matters when a live training redraws it often.
            visual = TextureVisuals(material=PBRMaterial(doubleSided=True, baseColorFactor=[255, 255, 255, 255]))
            visual.vertex_attributes["color"] = _colour_map(values.ravel() / self._wheel_limit)
            mesh = trimesh.Trimesh(vertices=vertices, faces=faces, visual=visual, process=False)
            self._nodes.append(
                self.scene.add_mesh_trimesh(f"{self.root}/{wheel}", mesh, visible=self.visible, cast_shadow=False)
            )
            corner = self._to_scene(np.array(0.0), np.array(self.d_max), np.array(self._wheel_limit), offset)
            self._nodes.append(
                self.scene.add_label(
                    f"{self.root}/{wheel}_label",
                    f"{wheel}(e, d) {self.title}",
                    position=tuple(float(v) for v in corner),
                    font_screen_scale=LABEL_SCALE,
                    anchor="bottom-center",
                    visible=self.visible,
                )
            )
            self._nodes.append(self._axes(wheel, offset))

    def _axes(self, wheel: str, offset: float) -> viser.SceneNodeHandle:
        """The frame of one surface: e along x, d along y, v up (on the far left edge, where the speed
        ticks are); zero-speed rectangle."""
        corners = [
            self._to_scene(np.array(e), np.array(d), np.array(0.0), offset)
            for e, d in ((-math.pi, 0.0), (math.pi, 0.0), (math.pi, self.d_max), (-math.pi, self.d_max))
        ]
        segments = np.array([[corners[i], corners[(i + 1) % 4]] for i in range(4)], dtype=np.float32)
        back_left = (np.array(-math.pi), np.array(self.d_max))
        vertical = np.array(
            [
                [
                    self._to_scene(*back_left, np.array(-self._wheel_limit), offset),
                    self._to_scene(*back_left, np.array(self._wheel_limit), offset),
                ]
            ],
            dtype=np.float32,
        )
        self._ticks(wheel, offset)
        return self.scene.add_line_segments(
            f"{self.root}/{wheel}_axes",
            np.concatenate([segments, vertical]),
            (60, 60, 60),
            thickness=0.004,
            visible=self.visible,
        )

    def _ticks(self, wheel: str, offset: float) -> None:
        """Tick labels with units, each axis on its own side so that none covers another: e (rad) along
        the near edge, d (m) along the right edge, the wheel speed (m/s) up the far left edge."""
        limit = self._wheel_limit
        ticks = [
            (f"e {value:+.2f} rad" if value else "e 0", (value, 0.0, 0.0), "top-center")
            for value in (-math.pi, 0.0, math.pi)
        ]
        ticks += [(f"d {value:g} m", (math.pi, value, 0.0), "center-left") for value in (0.5 * self.d_max, self.d_max)]
        ticks += [(f"{value:+.2f} m/s", (-math.pi, self.d_max, value), "center-right") for value in (-limit, limit)]
        for k, (text, (e, d, v), anchor) in enumerate(ticks):
            position = self._to_scene(np.array(e), np.array(d), np.array(v), offset)
            self._nodes.append(
                self.scene.add_label(
                    f"{self.root}/{wheel}_tick_{k}",
                    text,
                    position=tuple(float(p) for p in position),
                    font_screen_scale=LABEL_SCALE,
                    anchor=anchor,  # type: ignore[arg-type]
                    visible=self.visible,
                )
            )

    def update_path(self, e: np.ndarray, d: np.ndarray, first: int = 0) -> None:
        """Draw the (e, d) path on both surfaces: points in time order, ``first`` the number of the
        first one since the path began.

        The path is drawn in chunks of :data:`SURFACE_PATH_CHUNK` points, each its own node: a full
        chunk is sent once, only the newest is sent again as it grows, and a chunk is removed once
        all its points have left the path. (The whole path re-sent was 7 kB a second while a robot
        moved, more than the robots themselves.)"""
        surface = self.surface
        if surface is None or len(e) < 2 or not self.visible:
            return
        size, last = SURFACE_PATH_CHUNK, first + len(e) - 1
        d = np.clip(d, 0.0, self.d_max)
        for key in [k for k in self._paths if (k[1] + 1) * size < first]:
            self._paths.pop(key).remove()
            self._complete_paths.discard(key)
        for wheel, values in (("v_L", surface.v_left), ("v_R", surface.v_right)):
            offset = SURFACE_OFFSETS[wheel]
            for chunk in range(first // size, last // size + 1):
                lo, hi = max(chunk * size, first), min((chunk + 1) * size, last)
                key = (wheel, chunk)
                if hi <= lo or key in self._complete_paths:
                    continue
                ce, cd = e[lo - first : hi - first + 1], d[lo - first : hi - first + 1]
                points = self._to_scene(ce, cd, bilinear(surface, values, ce, cd), offset)
                points[:, 2] += 0.01
                segments = np.stack([points[:-1], points[1:]], axis=1).astype(np.float32)
                # Skip the jumps where e wraps from +pi to -pi.
                segments = segments[np.abs(np.diff(ce)) < math.pi]
                if hi == (chunk + 1) * size:
                    self._complete_paths.add(key)
                if len(segments) == 0:
                    continue
                handle = self._paths.get(key)
                if handle is None or handle.points.shape != segments.shape:
                    if handle is not None:
                        handle.remove()
                    self._paths[key] = self.scene.add_line_segments(
                        f"{self.root}/{wheel}_path_{chunk}", segments, (20, 20, 20), thickness=0.012
                    )
                else:
                    handle.points = segments

    def clear_path(self) -> None:
        """Remove the path (it is drawn again, whole, by the next :meth:`update_path`)."""
        for path in self._paths.values():
            path.remove()
        self._paths = {}
        self._complete_paths = set()

    def set_visible(self, visible: bool) -> None:
        self.visible = visible
        for node in self._nodes:
            node.visible = visible
        for path in self._paths.values():
            path.visible = visible


class SurfaceTracker:
    """Which robot's control surface a world shows in its :class:`SurfaceView`, that robot's recent
    (e, d) path, and when either must be drawn again.

    A :class:`~app.world.LabWorld` feeds it on viser's loop: :meth:`restart` for a new run, :meth:`add`
    for every stepped frame, :meth:`follow` and :meth:`set_visible` for what the viewers asked, and
    :meth:`draw` in the slow part of a drawing. The surface is sampled again only when the robot or its
    controller config changed; the path is re-sent only when it gained points, and at most every
    ``period`` seconds (it is the biggest message the lab sends).
    """

    def __init__(
        self, view: SurfaceView, *, points: int = SURFACE_PATH_POINTS, period: float = SURFACE_PATH_PERIOD
    ) -> None:
        self.view = view
        self.period = period
        self.robot = 0
        """The index of the robot whose surface and path are shown."""
        self._path = RingHistory(points, {"ed": 2})
        """The robot's recent (e, d), in two arrays: not a tuple per point (a lesson of 40 sandboxes kept
        thousands of them alive, scattered through the lab's heap)."""
        self._last_point: tuple[float, float] | None = None
        self._added = 0
        self._drawn = -1
        self._drawn_at = -math.inf
        """Points added to the path, and that count when it was last drawn (none new: nothing is sent)."""
        self._key: tuple[str, object] | None = None
        """(robot name, controller config) of the surface shown; another one samples it again."""
        self.override: tuple[str, object] | None = None
        """(label, controller config) shown instead of the robot's controller: a live training's newest
        snapshot (:mod:`app.training`), so the class watches the policy's shape form."""
        self.override_until_reset = False
        """Drop :attr:`override` at the next new run (a training that ended leaves its last surfaces up
        until the world is reset)."""

    def restart(self) -> None:
        """A new run: the leader's surface, sampled again, and an empty path."""
        self.robot = 0
        self._path.clear()
        self._last_point = None
        self._drawn = -1
        self._key = None
        if self.override_until_reset:
            self.override, self.override_until_reset = None, False

    def add(self, frame: Frame) -> None:
        """Add the robot's (e, d) at a stepped ``frame`` where it moved visibly (a robot at rest adds none)."""
        if self.robot >= frame.robot_count:
            return
        i = self.robot
        point = (float(frame.heading_error[i]), float(frame.distance_error[i]))
        last = self._last_point
        if last is None or abs(point[0] - last[0]) > 0.02 or abs(point[1] - last[1]) > 0.005:
            self._path.append(0.0, ed=np.array(point))
            self._last_point = point
            self._added += 1

    def follow(self, frame: Frame, name: str | None) -> None:
        """Show robot ``name``'s surface from now on (None, or a name not in ``frame``: no change)."""
        if name is None or name not in frame.names:
            return
        index = frame.names.index(name)
        if index != self.robot:
            self.robot = index
            self._path.clear()
            self._last_point = None
            self._drawn = -1
            self._key = None

    def set_visible(self, visible: bool) -> None:
        """Show or hide the surfaces and the path (the path is drawn again at the next chance)."""
        self.view.set_visible(visible)
        self._drawn = -1

    def draw(self, frame: Frame) -> None:
        """Sample the robot's controller if it changed, and draw the path if it grew (when visible)."""
        view = self.view
        if not view.visible:
            return
        index = self.robot
        if index >= frame.robot_count:
            return
        config = frame.controller_configs[index]
        label = f"· {frame.names[index]} · {frame.controllers[index]}"
        if self.override is not None:
            label, config = self.override
        key = (frame.names[index], config)
        if self._key != key:
            self._key = key
            self._drawn = -1
            if self.override is not None and config is not None:
                try:
                    view.show(config, frame.scenario.robot, frame.scenario.arena, label)  # type: ignore[arg-type]
                    view.note = f"the training's newest snapshot {label[2:]}, sampled with d_s = 0."
                except Exception as error:  # a snapshot that cannot be sampled must not stop the lab
                    view.note = f"cannot sample the training snapshot: {error}"
            elif config is None:
                view.note = f"{frame.names[index]}: {frame.controllers[index]} has no config to sample."
            else:
                try:
                    view.show(config, frame.scenario.robot, frame.scenario.arena, label)
                    view.note = f"{frame.names[index]}: {frame.controllers[index]}, sampled with d_s = 0."
                except Exception as error:  # a controller that cannot be sampled must not stop the lab
                    view.note = f"cannot sample {frame.controllers[index]}: {error}"
        now = time.monotonic()
        stale = self._drawn != self._added
        due = self._drawn < 0 or now - self._drawn_at >= self.period
        if self._path.count and stale and due:
            if self._drawn < 0:
                view.clear_path()
            path = self._path.series("ed")
            view.update_path(path[:, 0], path[:, 1], first=self._added - len(path))
            self._drawn = self._added
            self._drawn_at = now
