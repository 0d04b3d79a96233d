"""One world of the lab: a Simulation stepped by a Runner, drawn into one scene, shown by some panels.

The class's shared world is drawn into the server's scene (every browser receives it once); a student's
sandbox into that student's own scene. Threads:

* the Runner's thread steps the Simulation and hands each frame to :meth:`LabWorld.on_frame`, which
  only queues it, and asks for a drawing (:meth:`LabWorld.on_render`), which posts one to viser's loop
  (at most one waits at a time: drawings coalesce);
* viser's event loop runs :meth:`LabWorld._draw`: it books every queued frame (trails, histories,
  metrics, panel syncs, notifications) and draws the latest, the only place this world touches viser.
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque
from collections.abc import Callable

import numpy as np
import viser

from khepera_lab.experiments.metrics import MetricsAccumulator
from khepera_lab.experiments.recorder import Recorder
from khepera_lab.model.scenario import Scenario
from khepera_lab.sim.commands import Command
from khepera_lab.sim.frame import Frame
from khepera_lab.sim.runner import Runner
from khepera_lab.sim.simulation import Simulation

from .controls import Viewer, ViewState
from .loop import ViserLoop
from .plots import PlotHistory
from .scene import LabScene
from .surface_view import SurfaceView

MAX_QUEUED = 2_000
"""Frames kept for the next drawing at most (a loop that falls far behind drops the oldest)."""
RECORDED_FRAMES = 40_000
"""Frames kept for a download (2000 s at Ts = 0.05 s)."""


SURFACE_PATH_POINTS = 150
"""The (e, d) path drawn on the control surface keeps this many points (re-sent whole when it changed)."""
SURFACE_PATH_PERIOD = 1.0
"""At most one path redraw per this many seconds of wall time (the path is the biggest message)."""


class LabWorld:
    """A Simulation, its Runner, its scene and its viewers (the sessions showing it)."""

    def __init__(
        self,
        name: str,
        scenario: Scenario,
        scene: viser.SceneApi,
        loop: ViserLoop,
        *,
        root: str,
        speed: float = 1.0,
        paused: bool = False,
        render_hz: float = 30.0,
        plot_hz: float = 2.0,
        on_event: Callable[[LabWorld, Frame], None] | None = None,
    ) -> None:
        self.name = name
        self.loop = loop
        self.detached = False
        self.draw_seconds = 0.0
        """Time spent drawing on viser's loop (for benchmarks/classroom.py)."""
        self.draws = 0
        self.view = ViewState()
        self.scene = LabScene(scene, root=root)
        self.surface = SurfaceView(scene, root=f"{root}/surface")
        self.history = PlotHistory()
        self.metrics: MetricsAccumulator | None = None
        self.recorder = Recorder(max_frames=RECORDED_FRAMES)
        self.viewers: list[Viewer] = []
        self.on_event = on_event
        self.resets = 0
        self.latest: Frame | None = None
        self._shown = ViewState()
        self._queue: deque[Frame] = deque(maxlen=MAX_QUEUED)
        self._slow_wanted = False
        self._draw_posted = False
        self._lock = threading.Lock()
        self._ready = threading.Event()
        self._surface_path: deque[tuple[float, float]] = deque(maxlen=SURFACE_PATH_POINTS)
        self._surface_added = 0
        self._surface_drawn = -1
        self._surface_drawn_at = -math.inf
        """Points added to the path, and that count when it was last drawn (none new: nothing is sent)."""
        self._surface_robot = 0
        self._surface_key: tuple[str, object] | None = None
        self.runner = Runner(
            Simulation(scenario), self, speed=speed, paused=paused, render_hz=render_hz, plot_hz=plot_hz
        )

    # ----------------------------------------------------------------- steering (any thread)
    def submit(self, command: Command) -> None:
        """Queue a command (CommandError at once for plainly bad values)."""
        self.runner.submit(command)

    @property
    def ready(self) -> threading.Event:
        """Set once the first frame is drawn."""
        return self._ready

    # ---------------------------------------------------------------- the runner's thread
    def on_frame(self, frame: Frame) -> None:
        self._queue.append(frame)

    def on_render(self, frame: Frame, *, slow_parts: bool) -> None:
        with self._lock:
            self._slow_wanted = self._slow_wanted or slow_parts
            if self._draw_posted:
                return
            self._draw_posted = True
        if not self.loop.post(self._draw):
            with self._lock:
                self._draw_posted = False

    # ------------------------------------------------------------------ viser's loop thread
    def _draw(self) -> None:
        started = time.perf_counter()
        try:
            self._draw_frames()
        finally:
            self.draw_seconds += time.perf_counter() - started
            self.draws += 1

    def _draw_frames(self) -> None:
        with self._lock:
            self._draw_posted = False
            slow, self._slow_wanted = self._slow_wanted, False
        if self.detached:
            self._queue.clear()
            return
        frames = []
        while self._queue:
            frames.append(self._queue.popleft())
        for frame in frames:
            self._book(frame)
        frame = self.latest
        if frame is None:
            return
        self._apply_view(frame)
        self.scene.update(frame)
        if slow:
            self._slow_parts(frame)
        for viewer in list(self.viewers):
            viewer.draw(frame, slow=slow)
        self._ready.set()

    def _book(self, frame: Frame) -> None:
        previous = self.latest
        self.latest = frame
        new_run = previous is None or any(e.kind == "reset" for e in frame.events)
        if new_run:
            self.resets += 1
            self.scene.rebuild(frame)
            self.history.restart(frame)
            self.metrics = MetricsAccumulator()
            self.recorder.frames.clear()
            self._surface_robot = 0
            self._surface_path.clear()
            self._surface_drawn = -1
            self._surface_key = None
        if not frame.preview:
            self.scene.add_trail_point(frame)
            self.history.add(frame)
            assert self.metrics is not None
            self.metrics.add(frame)
            self.recorder.append(frame)
            if self._surface_robot < frame.robot_count:
                i = self._surface_robot
                point = (float(frame.heading_error[i]), float(frame.distance_error[i]))
                last = self._surface_path[-1] if self._surface_path else None
                # A point only where the robot's (e, d) moved visibly: a robot at rest sends nothing.
                if last is None or abs(point[0] - last[0]) > 0.02 or abs(point[1] - last[1]) > 0.005:
                    self._surface_path.append(point)
                    self._surface_added += 1
        for viewer in list(self.viewers):
            viewer.book(frame, previous, new_run=new_run)
        if frame.events and self.on_event is not None:
            self.on_event(self, frame)

    def _apply_view(self, frame: Frame) -> None:
        """Bring the scene to what the viewers asked for since the last drawing."""
        view, shown = self.view, self._shown
        if view.trails != shown.trails:
            shown.trails = view.trails
            self.scene.set_trails_visible(view.trails)
        if view.trail_clears != shown.trail_clears:
            shown.trail_clears = view.trail_clears
            self.scene.clear_trails()
        if view.slots != shown.slots:
            shown.slots = view.slots
            self.scene.set_slots_visible(view.slots)
        if view.links != shown.links:
            shown.links = view.links
            self.scene.set_links_visible(view.links)
        if view.ir_rays != shown.ir_rays:
            shown.ir_rays = view.ir_rays
            self.scene.set_ir_visible(view.ir_rays)
        if view.surface != shown.surface:
            shown.surface = view.surface
            self.surface.set_visible(view.surface)
            self._surface_drawn = -1
        chosen = view.surface_robot
        if chosen is not None and chosen in frame.names:
            index = frame.names.index(chosen)
            if index != self._surface_robot:
                self._surface_robot = index
                self._surface_path.clear()
                self._surface_drawn = -1
                self._surface_key = None

    def _slow_parts(self, frame: Frame) -> None:
        if not self.surface.visible:
            return
        index = self._surface_robot
        if index >= frame.robot_count:
            return
        config = frame.controller_configs[index]
        key = (frame.names[index], config)
        if self._surface_key != key:
            self._surface_key = key
            self._surface_drawn = -1
            label = f"· {frame.names[index]} · {frame.controllers[index]}"
            if config is None:
                self.surface.note = (
                    f"{frame.names[index]}: {frame.controllers[index]} has no config to sample."
                )
            else:
                try:
                    self.surface.show(config, frame.scenario.robot, frame.scenario.arena, label)
                    self.surface.note = (
                        f"{frame.names[index]}: {frame.controllers[index]}, sampled with d_s = 0."
                    )
                except Exception as error:  # a controller that cannot be sampled must not stop the lab
                    self.surface.note = f"cannot sample {frame.controllers[index]}: {error}"
        now = time.monotonic()
        stale = self._surface_drawn != self._surface_added
        due = self._surface_drawn < 0 or now - self._surface_drawn_at >= SURFACE_PATH_PERIOD
        if self._surface_path and stale and due:
            path = np.array(self._surface_path)
            self.surface.update_path(path[:, 0], path[:, 1])
            self._surface_drawn = self._surface_added
            self._surface_drawn_at = now

    def status(self) -> dict[str, object]:
        """What a status line needs from the runner."""
        runner = self.runner
        return {
            "paused": runner.paused,
            "achieved_rtf": runner.achieved_rtf,
            "speed": runner.speed,
            "behind": runner.falling_behind,
        }

    def detach(self) -> None:
        """Draw nothing more (its browser has gone: its scene went with it)."""
        self.detached = True
        self.viewers.clear()

    def close(self) -> None:
        """Remove everything this world drew (on viser's loop)."""
        self.viewers.clear()
        self.loop.post(self.surface.clear)  # its nodes first: removing the root removes them too
        self.loop.post(self.scene.clear_all)
