"""The lab: one viser server showing one running world, and the callbacks that steer it.

A :class:`Lab` composes the parts, each with one job:

* a :class:`~khepera_lab.runner.Runner` (in a :class:`~khepera_lab.runner.RunnerThread`) steps the
  Simulation at real time × speed and hands the Lab every frame (``on_frame``) and, throttled, a frame
  to draw (``on_render``); the runner's thread is the only one that steps the world;
* the :class:`~app.scene.LabScene`, :class:`~app.plots.LivePlots` and :class:`~app.surface_view.SurfaceView`
  draw frames; :class:`~app.panels.Panels` builds the GUI and calls the Lab through the
  :class:`~app.controls.LabControls` interface; a :class:`~app.notices.Notifier` shows notifications.

viser's callback threads (GUI changes, gizmo drags, clicks) only call the Lab's small public methods,
which submit commands (built by :mod:`khepera_lab.interaction`) or set plain flags. Everything drawn is
read off Frames. The world is shared: every browser sees the same robots and the same controls.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from pathlib import Path

import numpy as np
import viser

from khepera_lab.commands import (
    Command,
    CommandError,
    MoveObstacle,
    RemoveObstacle,
    SetAvoidance,
    SetCooperative,
    SetFormation,
    SetTarget,
)
from khepera_lab.frame import Frame
from khepera_lab.interaction import (
    clamp_to_arena,
    floor_point,
    new_obstacle,
    set_role_controller,
)
from khepera_lab.runner import Runner, RunnerThread
from khepera_lab.scenario import Scenario, ScenarioError, builtin_names, load_scenario
from khepera_lab.simulation import Simulation

from .controls import Client, ViewState
from .notices import Notifier
from .panels import Panels, status_text
from .plots import LivePlots, RunningMetrics
from .scene import LabScene
from .surface_view import SurfaceView

DRAG_TIMEOUT = 3.0  # seconds without a drag update after which a drag counts as over (browser gone)


class Lab:
    """A running browser lab. ``start()`` it, open ``url``, ``stop()`` it.

    Args:
        scenario: a built-in scenario name, a scenario file, or a Scenario.
        host: the interface to bind; 127.0.0.1 (this machine only) unless opened for a class.
        port: the port to try first; viser moves to the next free one, see ``port``.
        speed: simulated seconds per wall-clock second.
        paused: start paused (the first frame is drawn, then the lab waits for Play or Step).
        render_hz: the most scene updates pushed per wall-clock second.
        plot_hz: the most plot, metrics and surface-path updates per second.
    """

    def __init__(
        self,
        scenario: str | Path | Scenario = "formation",
        *,
        host: str = "127.0.0.1",
        port: int = 8080,
        speed: float = 1.0,
        paused: bool = False,
        render_hz: float = 30.0,
        plot_hz: float = 2.0,
        verbose: bool = False,
    ) -> None:
        if isinstance(scenario, Scenario):
            initial, choice = scenario, scenario.name
        else:
            initial, choice = load_scenario(scenario), str(scenario)
        choices = builtin_names()
        if choice not in choices:
            choices = [*choices, choice]
        self.scenario_files = {name: name for name in choices}
        self._custom_scenario = initial if isinstance(scenario, Scenario) else None
        self._initial_scenario = initial
        self.view = ViewState()
        self.resets = 0  # simulations (re)started, the first one included
        self.metrics: RunningMetrics | None = None
        self._ready = threading.Event()
        self._drags: dict[str, float] = {}  # gizmo name -> last drag activity (monotonic seconds)
        self._surface_path: deque[tuple[float, float]] = deque(maxlen=1200)
        self._surface_robot = 0
        self._surface_key: tuple[str, object] | None = None
        self._shown = ViewState()  # what the scene shows now, to apply only the view changes
        self._latest_seen: Frame | None = None

        self.server = viser.ViserServer(host=host, port=port, label="khepera-lab", verbose=verbose)
        self.server.gui.configure_theme(
            control_width="large", dark_mode=False, show_logo=False, show_share_button=False
        )
        # Shadows cost a lot of fill rate on weak (or software) WebGL and add little on a flat floor.
        self.server.scene.configure_default_lights(enabled=True, cast_shadow=False)
        self.scene = LabScene(self.server.scene)
        self.scene.on_target_gizmo_added = self._wire_target
        self.scene.on_obstacle_gizmo_added = self._wire_obstacle
        self.plots = LivePlots(self.server.gui)
        self.surface = SurfaceView(self.server.scene)
        self.notices = Notifier(self.server)
        self.panels = Panels(self.server.gui, self, self.view, choices, choice, speed=speed)
        self.server.scene.on_click()(self._on_floor_click)
        self._set_camera(initial)
        self.runner = Runner(
            Simulation(initial), self, speed=speed, paused=paused, render_hz=render_hz, plot_hz=plot_hz
        )
        self._thread = RunnerThread("khepera-lab-simulation")
        self._thread.add(self.runner)

    # ------------------------------------------------------------------------------- lifecycle
    @property
    def host(self) -> str:
        return self.server.get_host()

    @property
    def port(self) -> int:
        """The port actually bound (viser moves on when the requested one is taken)."""
        return self.server.get_port()

    @property
    def url(self) -> str:
        host = self.host
        shown = "127.0.0.1" if host in ("0.0.0.0", "", "localhost") else host
        return f"http://{shown}:{self.port}/"

    @property
    def latest(self) -> Frame | None:
        """The newest frame."""
        return self.runner.latest

    @property
    def scenario(self) -> Scenario:
        """The scenario of the newest frame."""
        frame = self.runner.latest
        return frame.scenario if frame is not None else self._initial_scenario

    @property
    def paused(self) -> bool:
        return self.runner.paused

    @property
    def speed(self) -> float:
        return self.runner.speed

    @property
    def error(self) -> BaseException | None:
        """Why the simulation thread stopped, if it did."""
        return self._thread.error

    def start(self, timeout: float = 30.0) -> Lab:
        """Start the simulation thread and wait until the first frame is on the scene."""
        self._thread.start()
        deadline = time.monotonic() + timeout
        while not self._ready.wait(0.05):
            if self._thread.error is not None or time.monotonic() > deadline:
                break
        if self._thread.error is not None:
            raise RuntimeError(f"the simulation thread failed: {self._thread.error}") from self._thread.error
        if not self._ready.is_set():
            raise RuntimeError("the lab did not draw its first frame in time")
        return self

    def stop(self) -> None:
        """Stop the simulation thread (joined) and the server."""
        self._thread.stop()
        self.server.stop()

    def __enter__(self) -> Lab:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # --------------------------------------------------------------------- steering (any thread)
    def submit(self, command: Command, client: Client = None) -> bool:
        """Queue a command; a value the simulation refuses at once is reported to ``client``."""
        try:
            self.runner.submit(command)
        except CommandError as error:
            self.notices.notify(
                str(error), title="Not applied", clients=[client] if client is not None else None
            )
            return False
        return True

    def play(self) -> None:
        self.runner.play()

    def pause(self) -> None:
        self.runner.pause()

    def request_step(self) -> None:
        """Advance one control period (pauses the lab if it was running)."""
        self.runner.request_step()

    def reset(self, scenario: Scenario | None = None) -> None:
        """Start the current (or the given) scenario over; also when paused, the reset state is shown."""
        self.runner.reset(scenario)

    def set_speed(self, speed: float) -> None:
        self.runner.set_speed(speed)

    def set_cooperative(self, cooperative: bool, client: Client = None) -> None:
        self.submit(SetCooperative(cooperative), client)

    def set_avoidance(self, enabled: bool, client: Client = None) -> None:
        self.submit(SetAvoidance(enabled), client)

    def set_formation(self, shape: str, spacing: float, client: Client = None) -> None:
        self.submit(SetFormation(shape=shape, spacing=spacing), client)  # type: ignore[arg-type]

    def set_controller(self, role: str, label: str, client: Client = None) -> None:
        """Drive ``role`` ("leader" or "followers") with ``label`` ("Villela" or "DDPG")."""
        frame = self.runner.latest
        if frame is not None:
            self.submit(set_role_controller(frame, role, label), client)

    def set_target(self, x: float, y: float, client: Client = None) -> bool:
        """Move the leader's goal, clamped into the arena."""
        x, y = clamp_to_arena(self.scenario.arena, x, y)
        return self.submit(SetTarget(x, y), client)

    def move_obstacle(
        self, name: str, x: float, y: float, angle: float | None = None, client: Client = None
    ) -> bool:
        x, y = clamp_to_arena(self.scenario.arena, x, y)
        return self.submit(MoveObstacle(name, x, y, angle), client)

    def add_obstacle(self, kind: str, client: Client = None) -> str | None:
        """Drop a new box or cylinder halfway between the leader and its goal; returns its name."""
        frame = self.runner.latest
        if frame is None:
            return None
        command = new_obstacle(frame, kind)
        self.submit(command, client)
        return command.obstacle.name

    def remove_obstacle(self, name: str, client: Client = None) -> None:
        self.submit(RemoveObstacle(name), client)

    def load_scenario(self, name: str, client: Client = None) -> None:
        """Switch to a built-in scenario or the file given on the command line."""
        try:
            scenario = (
                self._custom_scenario
                if self._custom_scenario is not None and name == self._custom_scenario.name
                else load_scenario(self.scenario_files.get(name, name))
            )
        except ScenarioError as error:
            self.notices.notify(str(error), title="Scenario not loaded", clients=[client] if client else None)
            return
        self.reset(scenario)

    # ---------------------------------------------------------------------- dragging and clicks
    def _drag_activity(self, name: str, phase: str) -> None:
        if phase == "end":
            self._drags.pop(name, None)
            frame = self.runner.latest
            self.scene.resync(after_step=(frame.step + 2) if frame is not None else 0)
        else:
            self._drags[name] = time.monotonic()

    def active_drags(self) -> frozenset[str]:
        """Gizmos someone is dragging now (a browser that vanished mid-drag times out)."""
        now = time.monotonic()
        for name, last in list(self._drags.items()):
            if now - last > DRAG_TIMEOUT:
                self._drags.pop(name, None)
        return frozenset(self._drags)

    def _wire_target(self, gizmo: viser.TransformControlsHandle) -> None:
        @gizmo.on_update
        def _(event: viser.TransformControlsEvent) -> None:
            self._drag_activity("/target", event.phase)
            x, y = (float(v) for v in event.target.position[:2])
            self.set_target(x, y, event.client)

    def _wire_obstacle(self, name: str, gizmo: viser.TransformControlsHandle) -> None:
        @gizmo.on_update
        def _(event: viser.TransformControlsEvent) -> None:
            self._drag_activity(f"/obstacles/{name}", event.phase)
            x, y = (float(v) for v in event.target.position[:2])
            self.move_obstacle(name, x, y, None, event.client)

    def _on_floor_click(self, event: viser.SceneClickEvent) -> None:
        if not self.view.click_places_target:
            return
        point = floor_point(tuple(event.ray_origin), tuple(event.ray_direction))
        if point is not None and self.scenario.arena.contains(*point):
            self.set_target(float(point[0]), float(point[1]), event.client)

    # ------------------------------------------------------------- frames (the runner's thread)
    def on_frame(self, frame: Frame) -> None:
        """Bookkeeping for every frame (trails, histories, metrics, notifications)."""
        previous = self._latest_seen
        self._latest_seen = frame
        if previous is None or any(e.kind == "reset" for e in frame.events):
            self._on_new_scenario(frame)
        else:
            self.scene.add_trail_point(frame)
            self.plots.add(frame)
            if self.metrics is not None:
                self.metrics.add(frame)
            if self._surface_robot < frame.robot_count:
                i = self._surface_robot
                self._surface_path.append((float(frame.heading_error[i]), float(frame.distance_error[i])))
            changed = (frame.cooperative, frame.avoidance_enabled, frame.controllers) != (
                previous.cooperative,
                previous.avoidance_enabled,
                previous.controllers,
            )
            if changed:
                self.panels.sync_state(frame)
            if frame.obstacles != previous.obstacles:
                self.panels.sync_obstacles(frame)
        for event in frame.events:
            if event.kind == "rejected" and event.command == "SetController":
                self.panels.sync_state(frame)
            self.notices.event(event)

    def _on_new_scenario(self, frame: Frame) -> None:
        self.resets += 1
        with self.server.atomic():
            self.scene.rebuild(frame)
            self.scene.add_trail_point(frame)
            with self.panels.plots_folder:
                self.plots.rebuild(frame)
            self.metrics = RunningMetrics.start(frame)
            self.metrics.add(frame)
            self.plots.add(frame)
            self.panels.on_new_scenario(frame)
            self._surface_robot = 0
            self._surface_path.clear()
            self._surface_key = None
            self._set_camera(frame.scenario)

    def on_render(self, frame: Frame, *, slow_parts: bool) -> None:
        """Push the frame to every browser: the scene always, plots/metrics/status when ``slow_parts``."""
        with self.server.atomic():
            self._apply_view(frame)
            self.scene.update(frame, dragging=self.active_drags())
            if slow_parts:
                self.plots.push()
                if self.metrics is not None:
                    self.panels.show_metrics(self.metrics.markdown(frame))
                runner = self.runner
                self.panels.show_status(
                    status_text(
                        frame,
                        paused=runner.paused,
                        achieved_rtf=runner.achieved_rtf,
                        speed=runner.speed,
                        behind=runner.falling_behind,
                    )
                )
                if self.surface.visible:
                    self._update_surface(frame)
        self._ready.set()

    @property
    def achieved_rtf(self) -> float:
        return self.runner.achieved_rtf

    @property
    def frames_rendered(self) -> int:
        return self.runner.frames_rendered

    def _set_camera(self, scenario: Scenario) -> None:
        span = max(scenario.arena.width, scenario.arena.height)
        camera = self.server.initial_camera
        # Aim right of the arena's centre: the control surfaces stand on its +x side and the panel
        # covers the right of the page.
        camera.look_at = (0.45 * span, 0.0, 0.0)
        camera.position = (0.45 * span, -0.6 * span, 0.75 * span)
        camera.up = (0.0, 0.0, 1.0)

    def _apply_view(self, frame: Frame) -> None:
        """Bring the scene to what the viewer asked for since the last render."""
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
        if view.ir_rays != shown.ir_rays:
            shown.ir_rays = view.ir_rays
            self.scene.set_ir_visible(view.ir_rays)
        if view.surface != shown.surface:
            shown.surface = view.surface
            self.surface.set_visible(view.surface)
        chosen = view.surface_robot
        if chosen is not None and chosen in frame.names:
            index = frame.names.index(chosen)
            if index != self._surface_robot:
                self._surface_robot = index
                self._surface_path.clear()
                self._surface_key = None

    def _update_surface(self, frame: Frame) -> None:
        """Resample the surface when the chosen robot's controller changed, then redraw the path."""
        index = self._surface_robot
        if index >= frame.robot_count:
            return
        config = frame.controller_configs[index]
        key = (frame.names[index], config)
        if self._surface_key != key:
            self._surface_key = key
            label = f"· {frame.names[index]} · {frame.controllers[index]}"
            if config is None:
                note = f"{frame.names[index]}: {frame.controllers[index]} has no config to sample."
            else:
                try:
                    self.surface.show(config, frame.scenario.robot, frame.scenario.arena, label)
                    note = f"{frame.names[index]}: {frame.controllers[index]}, sampled with d_s = 0."
                except Exception as error:  # a controller that cannot be sampled must not stop the lab
                    note = f"cannot sample {frame.controllers[index]}: {error}"
            self.panels.show_surface_note(note)
        if self._surface_path:
            path = np.array(self._surface_path)
            self.surface.update_path(path[:, 0], path[:, 1])
