"""One world of the lab: a Simulation stepped by a Runner, drawn into one scene, shown by some panels.

The class's shared world is drawn into the server's scene (every browser receives it once); a student's
sandbox into that student's own scene. A :class:`LabWorld` is the lab's face of a world: the lab, its
sessions and its classroom play, pause, step, reset and read it through its methods and properties,
never through its Runner or Simulation. Threads:

* the Runner's thread steps the Simulation and hands each frame to :meth:`LabWorld.on_frame`, which
  only queues it, and asks for a drawing (:meth:`LabWorld.on_render`), which posts one to viser's loop
  (at most one waits at a time: drawings coalesce);
* viser's event loop runs :meth:`LabWorld._draw`: it books every queued frame (trails, histories,
  metrics, panel syncs, notifications) and draws the latest, the only place this world touches viser.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable

import viser

from khepera_lab.experiments.metrics import MetricsAccumulator
from khepera_lab.experiments.recorder import CompactRecorder
from khepera_lab.model.scenario import Arena, Scenario
from khepera_lab.sim.commands import Command
from khepera_lab.sim.frame import Frame
from khepera_lab.sim.pool import RemoteRunner, WorldPool
from khepera_lab.sim.runner import Runner, RunnerThread
from khepera_lab.sim.simulation import Simulation

from .controls import Viewer, ViewState
from .loop import ViserLoop
from .plots import PlotHistory
from .scene import MAX_STALE, LabScene
from .surface_view import SurfaceTracker, SurfaceView

MAX_QUEUED = 2_000
"""Frames kept for the next drawing at most (a loop that falls far behind drops the oldest)."""
RECORDED_FRAMES = 40_000
"""Frames kept for a download (2000 s at Ts = 0.05 s)."""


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
        pool: WorldPool | None = None,
        on_restart: Callable[[LabWorld, str], None] | None = None,
        exclusive: bool = False,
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
        self.surface_tracker = SurfaceTracker(self.surface)
        self.history = PlotHistory()
        self.metrics: MetricsAccumulator | None = None
        self.recorder = CompactRecorder(max_frames=RECORDED_FRAMES)
        self.viewers: list[Viewer] = []
        self.on_event = on_event
        self.resets = 0
        self.shown: Frame | None = None
        """The newest frame booked on viser's loop: what this world's scene and panels show now
        (:attr:`latest` may be newer)."""
        self._view_applied = ViewState()
        self._queue: deque[Frame] = deque(maxlen=MAX_QUEUED)
        self._slow_wanted = False
        self._draw_posted = False
        self._catch_up_posted = False
        self._lock = threading.Lock()
        self._ready = threading.Event()
        self.on_restart = on_restart
        self.runner: Runner | RemoteRunner
        """What steps this world's Simulation: a Runner in this process, or a RemoteRunner whose
        Simulation steps in a worker process of ``pool``. The lab goes through the methods below; this
        stays public for measurements (benchmarks/lab_frame.py times an in-process Simulation)."""
        if pool is None:
            self.runner = Runner(
                Simulation(scenario), self, speed=speed, paused=paused, render_hz=render_hz, plot_hz=plot_hz
            )
        else:
            self.runner = pool.open(
                scenario, self, speed=speed, paused=paused, render_hz=render_hz, plot_hz=plot_hz,
                on_restart=self._restarted, exclusive=exclusive,
            )

    # ----------------------------------------------------------------- steering (any thread)
    def submit(self, command: Command) -> None:
        """Queue a command (CommandError at once for plainly bad values)."""
        self.runner.submit(command)

    def play(self) -> None:
        """Run at real time × :attr:`speed`."""
        self.runner.play()

    def pause(self) -> None:
        """Stop stepping (:attr:`settled` once no step is in flight any more)."""
        self.runner.pause()

    def request_step(self) -> None:
        """Advance one control period (pauses the world if it was running)."""
        self.runner.request_step()

    def reset(self, scenario: Scenario | None = None) -> None:
        """Start the current scenario (or ``scenario``) over; while paused the reset state is shown."""
        self.runner.reset(scenario)

    def set_speed(self, speed: float) -> None:
        """Simulated seconds per wall-clock second (non-positive or non-finite values are ignored)."""
        self.runner.set_speed(speed)

    def request_redraw(self) -> None:
        """Draw the latest frame again soon, slow parts included (a browser joined, a panel changed)."""
        self.runner.request_redraw()

    def run_on(self, thread: RunnerThread) -> None:
        """Have ``thread`` step this world (one thread can step many worlds); a world of a pool is
        stepped by its worker already."""
        if isinstance(self.runner, Runner):
            thread.add(self.runner)

    def leave(self, thread: RunnerThread) -> None:
        """Stop stepping this world (``thread`` stops stepping it; a pool's worker drops it)."""
        if isinstance(self.runner, Runner):
            thread.remove(self.runner)
        else:
            self.runner.close()

    # ----------------------------------------------------------------- reading (any thread)
    @property
    def latest(self) -> Frame | None:
        """The newest frame the simulation made (perhaps not drawn yet); None before the first."""
        return self.runner.latest

    @property
    def scenario(self) -> Scenario:
        """The scenario the simulation runs now (after a reset into another one, that one)."""
        return self.runner.scenario

    @property
    def arena(self) -> Arena:
        """The arena of :attr:`scenario`."""
        return self.scenario.arena

    @property
    def paused(self) -> bool:
        return self.runner.paused

    @property
    def settled(self) -> bool:
        """Paused with no step in flight: :attr:`latest` stays the latest."""
        return self.runner.paused and self.runner.settled

    @property
    def speed(self) -> float:
        """The asked simulated seconds per wall-clock second."""
        return self.runner.speed

    @property
    def achieved_rtf(self) -> float:
        """The real-time factor measured over the last steps."""
        return self.runner.achieved_rtf

    @property
    def frames_rendered(self) -> int:
        """How many drawings the runner has asked for (paused worlds are redrawn too)."""
        return self.runner.frames_rendered

    @property
    def listener_errors(self) -> int:
        """How many times this world's frame handling raised (the runner steps on regardless)."""
        return self.runner.listener_errors

    def is_current(self, frame: Frame) -> bool:
        """Whether ``frame`` has taken every command submitted to this world so far (an older frame
        predates some browser's edit and must not be written back onto its controls)."""
        return frame.commands_applied >= self.runner.commands_submitted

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

    def _restarted(self, why: str) -> None:
        """The worker stepping this world died and it was started again (a pool's reader thread)."""
        if self.on_restart is not None:
            self.on_restart(self, why)

    # ------------------------------------------------------------------ viser's loop thread
    def _draw(self) -> None:
        started = time.perf_counter()
        try:
            self._draw_frames()
        finally:
            self.draw_seconds += time.perf_counter() - started
            self.draws += 1

    def catch_up(self) -> None:
        """Book the frames stepped but not drawn yet (on viser's loop): a download of the run taken
        right after a pause must hold its last steps too."""
        if self.detached:
            return
        while self._queue:
            self._book(self._queue.popleft())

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
        frame = self.shown
        if frame is None:
            return
        # A browser that started looking at this world while it was paused has had no frame to set its
        # panel from (its permissions, its place line): it gets the one on screen.
        for viewer in list(self.viewers):
            if not viewer.drawn:
                viewer.book(frame, frame, new_run=False)
        self._apply_view(frame)
        self.scene.update(frame)
        if self.scene.behind and not self._catch_up_posted:
            self._catch_up_posted = self.loop.post_later(MAX_STALE, self._draw_robots_exactly)
        if slow:
            self.surface_tracker.draw(frame)
        for viewer in list(self.viewers):
            viewer.draw(frame, slow=slow)
        self._ready.set()

    def _draw_robots_exactly(self) -> None:
        """Send the robots at the frame on screen, when a motion too small to send was left behind."""
        self._catch_up_posted = False
        if not self.detached and self.shown is not None and self.scene.behind:
            self.scene.update(self.shown, exact=True)

    def _book(self, frame: Frame) -> None:
        previous = self.shown
        self.shown = frame
        # A reset, or a world started again on another worker (its time starts over with no reset event).
        new_run = previous is None or any(e.kind == "reset" for e in frame.events) or frame.time < previous.time
        if new_run:
            self.resets += 1
            self.scene.rebuild(frame)
            self.history.restart(frame)
            self.metrics = MetricsAccumulator()
            self.recorder.clear()
            self.surface_tracker.restart()
        if not frame.preview:
            self.scene.add_trail_point(frame)
            self.history.add(frame)
            assert self.metrics is not None
            self.metrics.add(frame)
            self.recorder.append(frame)
            self.surface_tracker.add(frame)
        for viewer in list(self.viewers):
            viewer.book(frame, previous, new_run=new_run)
        if frame.events and self.on_event is not None:
            self.on_event(self, frame)

    def _apply_view(self, frame: Frame) -> None:
        """Bring the scene to what the viewers asked for since the last drawing."""
        view, shown = self.view, self._view_applied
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
            self.surface_tracker.set_visible(view.surface)
        self.surface_tracker.follow(frame, view.surface_robot)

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
