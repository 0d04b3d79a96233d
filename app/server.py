"""The lab: one viser server, one Simulation stepped by one thread, and the callbacks that steer it.

Threads and who does what:

* The **simulation thread** (:meth:`Lab._run`) is the only caller of ``Simulation.step()``. It steps at
  real time × speed, sleeping until the next tick; it draws the scene, the plots and the panel status from
  the frames it produces (at most ``render_hz`` times per wall-clock second).
* **viser's callback threads** (GUI changes, gizmo drags, clicks) only call the small public methods below,
  which ``submit()`` commands or set plain flags. A command that fails when applied comes back as a
  "rejected ..." event in a frame, and a controller that raises or returns NaN stops its robot with a
  fault event; the simulation thread turns both into notifications in every browser.

The world is shared: every browser sees the same robots and the same controls (the projector case).
"""

from __future__ import annotations

import contextlib
import math
import threading
import time
from collections import deque
from pathlib import Path

import numpy as np
import viser

from app.panels import Panels
from app.plots import LivePlots, RunningMetrics
from app.scene import LabScene
from app.surface_view import SurfaceView
from khepera_lab.scenario import (
    BoxObstacle,
    CylinderObstacle,
    DDPGControllerConfig,
    Scenario,
    ScenarioError,
    VillelaControllerConfig,
    builtin_names,
    load_scenario,
)
from khepera_lab.simulation import (
    AddObstacle,
    Command,
    CommandError,
    Frame,
    MoveObstacle,
    RemoveObstacle,
    Reset,
    SetAvoidance,
    SetController,
    SetCooperative,
    SetFormation,
    SetTarget,
    Simulation,
)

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
        if not math.isfinite(speed) or speed <= 0:
            raise ValueError(f"speed must be a positive number, got {speed}")
        self.speed = float(speed)
        self.paused = paused
        self.render_hz = render_hz
        self.plot_hz = plot_hz
        self.simulation = Simulation(initial)
        self.scenario: Scenario = initial
        self.latest: Frame | None = None
        self.achieved_rtf = 0.0
        self.frames_rendered = 0
        self.resets = 0  # simulations (re)started, the first one included
        self.view_flags: dict[str, object] = {}
        self._step_requests = 0
        self._flag_lock = threading.Lock()
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._ready = threading.Event()
        self._thread: threading.Thread | None = None
        self._drags: dict[str, float] = {}  # gizmo name -> last drag activity (monotonic seconds)
        self._recent_notices: dict[str, float] = {}
        self._rtf_window: deque[tuple[float, float]] = deque(maxlen=64)
        self._surface_path: deque[tuple[float, float]] = deque(maxlen=1200)
        self._surface_robot = 0
        self._surface_controller: tuple[str, object] | None = None
        self.error: BaseException | None = None

        self.server = viser.ViserServer(host=host, port=port, label="khepera-lab", verbose=verbose)
        self.server.gui.configure_theme(
            control_width="large", dark_mode=False, show_logo=False, show_share_button=False
        )
        # Shadows cost a lot of fill rate on weak (or software) WebGL and add little on a flat floor.
        self.server.scene.configure_default_lights(enabled=True, cast_shadow=False)
        self.scene = LabScene(self.server)
        self.scene.on_target_gizmo_added = self._wire_target
        self.scene.on_obstacle_gizmo_added = self._wire_obstacle
        self.plots = LivePlots(self.server)
        self.surface = SurfaceView(self.server)
        self.metrics: RunningMetrics | None = None
        self.panels = Panels(self, choices, choice)
        self.server.scene.on_click()(self._on_floor_click)
        self._set_camera(initial)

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

    def start(self, timeout: float = 30.0) -> Lab:
        """Start the simulation thread and wait until the first frame is on the scene."""
        self._thread = threading.Thread(target=self._run_guarded, name="khepera-lab-simulation", daemon=True)
        self._thread.start()
        if not self._ready.wait(timeout):
            raise RuntimeError("the lab did not draw its first frame in time")
        if self.error is not None:
            raise RuntimeError(f"the simulation thread failed: {self.error}") from self.error
        return self

    def stop(self) -> None:
        """Stop the simulation thread (joined) and the server."""
        self._stop.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join(timeout=10.0)
        self.server.stop()

    def __enter__(self) -> Lab:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # --------------------------------------------------------------------- steering (any thread)
    def submit(self, command: Command, client: viser.ClientHandle | None = None) -> bool:
        """Queue a command; a value the simulation refuses at once is reported to ``client``."""
        try:
            self.simulation.submit(command)
        except CommandError as error:
            self._notify(str(error), title="Not applied", clients=[client] if client is not None else None)
            return False
        self._wake.set()
        return True

    def play(self) -> None:
        self.paused = False
        self._wake.set()

    def pause(self) -> None:
        self.paused = True

    def request_step(self) -> None:
        """Advance one control period (pauses the lab if it was running)."""
        with self._flag_lock:
            self.paused = True
            self._step_requests += 1
        self._wake.set()

    def reset(self, scenario: Scenario | None = None) -> None:
        """Start the current (or the given) scenario over; also when paused, the reset state is shown."""
        self.submit(Reset(scenario))
        with self._flag_lock:
            self._step_requests += 1 if self.paused else 0
        self._wake.set()

    def set_speed(self, speed: float) -> None:
        if math.isfinite(speed) and speed > 0:
            self.speed = float(speed)
            self._wake.set()

    def set_cooperative(self, cooperative: bool, client: viser.ClientHandle | None = None) -> None:
        self.submit(SetCooperative(cooperative), client)

    def set_avoidance(self, enabled: bool, client: viser.ClientHandle | None = None) -> None:
        self.submit(SetAvoidance(enabled), client)

    def set_formation(self, shape: str, spacing: float, client: viser.ClientHandle | None = None) -> None:
        self.submit(SetFormation(shape=shape, spacing=spacing), client)  # type: ignore[arg-type]

    def set_controller(self, role: str, kind: str, client: viser.ClientHandle | None = None) -> None:
        """Drive ``role`` ("leader" or "followers") with Villela (the scenario's tuned gains) or DDPG."""
        if kind == "DDPG":
            config = (
                DDPGControllerConfig() if role == "leader" else DDPGControllerConfig(cooperative_policy=None)
            )
        else:
            configured = (
                self.scenario.controllers.leader if role == "leader" else self.scenario.controllers.follower
            )
            config = (
                configured if isinstance(configured, VillelaControllerConfig) else VillelaControllerConfig()
            )
        self.submit(SetController(role, config), client)

    def set_target(self, x: float, y: float, client: viser.ClientHandle | None = None) -> bool:
        """Move the leader's goal, clamped into the arena."""
        x, y = self._clamp(x, y, 0.0)
        return self.submit(SetTarget(x, y), client)

    def move_obstacle(
        self,
        name: str,
        x: float,
        y: float,
        angle: float | None = None,
        client: viser.ClientHandle | None = None,
    ) -> bool:
        x, y = self._clamp(x, y, 0.0)
        return self.submit(MoveObstacle(name, x, y, angle), client)

    def add_obstacle(self, kind: str, client: viser.ClientHandle | None = None) -> str:
        """Drop a new box or cylinder halfway between the leader and its target; returns its name."""
        frame = self.latest
        taken = {o.name for o in frame.obstacles} if frame is not None else set()
        number = 1
        while f"{kind}_{number}" in taken:
            number += 1
        name = f"{kind}_{number}"
        if frame is not None:
            x = (float(frame.poses[0, 0]) + frame.target[0]) / 2
            y = (float(frame.poses[0, 1]) + frame.target[1]) / 2
        else:
            x, y = 0.0, 0.0
        x, y = self._clamp(x, y, 0.1)
        obstacle: BoxObstacle | CylinderObstacle
        if kind == "box":
            obstacle = BoxObstacle(name=name, x=x, y=y, width=0.15, height=0.15)
        else:
            obstacle = CylinderObstacle(name=name, x=x, y=y, radius=0.07)
        self.submit(AddObstacle(obstacle), client)
        return name

    def remove_obstacle(self, name: str, client: viser.ClientHandle | None = None) -> None:
        self.submit(RemoveObstacle(name), client)

    def load_scenario(self, name: str, client: viser.ClientHandle | None = None) -> None:
        """Switch to a built-in scenario or the file given on the command line."""
        try:
            scenario = (
                self._custom_scenario
                if self._custom_scenario is not None and name == self._custom_scenario.name
                else load_scenario(self.scenario_files.get(name, name))
            )
        except ScenarioError as error:
            self._notify(str(error), title="Scenario not loaded", clients=[client] if client else None)
            return
        self.reset(scenario)

    def _clamp(self, x: float, y: float, margin: float) -> tuple[float, float]:
        arena = self.scenario.arena
        half_w, half_h = arena.width / 2 - margin, arena.height / 2 - margin
        if not (math.isfinite(x) and math.isfinite(y)):
            return x, y  # submit() refuses non-finite values with a message
        return float(np.clip(x, -half_w, half_w)), float(np.clip(y, -half_h, half_h))

    # ---------------------------------------------------------------------- dragging and clicks
    def _drag_activity(self, name: str, phase: str) -> None:
        if phase == "end":
            self._drags.pop(name, None)
            frame = self.latest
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
        if not self.panels.click_places_target.value:
            return
        origin, direction = np.asarray(event.ray_origin), np.asarray(event.ray_direction)
        if direction[2] >= -1e-9:
            return  # the ray does not come down to the floor
        t = -origin[2] / direction[2]
        x, y = origin[:2] + t * direction[:2]
        if self.scenario.arena.contains(float(x), float(y)):
            self.set_target(float(x), float(y), event.client)

    # --------------------------------------------------------------------------- notifications
    def _notify(self, body: str, *, title: str, clients: list[viser.ClientHandle] | None = None) -> None:
        """Show a notification in the given browsers (all by default); repeated ones at most every 2 s."""
        now = time.monotonic()
        if now - self._recent_notices.get(body, -math.inf) < 2.0:
            return
        self._recent_notices[body] = now
        if len(self._recent_notices) > 200:
            self._recent_notices = {k: v for k, v in self._recent_notices.items() if now - v < 2.0}
        targets = clients if clients is not None else list(self.server.get_clients().values())
        for client in targets:
            with contextlib.suppress(Exception):  # a browser that just closed
                client.add_notification(title, body, auto_close_seconds=8.0, color="red")

    # ---------------------------------------------------------------------- simulation thread
    def _run_guarded(self) -> None:
        try:
            self._run()
        except BaseException as error:  # reported by start() or shown in the panel; never silent
            self.error = error
            self._ready.set()
            raise

    def _take_step_request(self) -> bool:
        with self._flag_lock:
            if self._step_requests > 0:
                self._step_requests -= 1
                return True
            return False

    def _run(self) -> None:
        frame = self.simulation.step()
        self._on_new_scenario(frame)
        self._ready.set()
        next_tick = time.perf_counter()
        last_render = 0.0
        last_plot = 0.0
        while not self._stop.is_set():
            now = time.perf_counter()
            if self.paused:
                if not self._take_step_request():
                    self._wake.wait(0.05)
                    self._wake.clear()
                    self._rtf_window.clear()
                    self.achieved_rtf = 0.0
                    if now - last_plot > 1.0 / self.plot_hz and self.latest is not None:
                        self._render(self.latest, slow_parts=True)
                        last_plot = now
                    continue
                next_tick = now
            elif now < next_tick:
                self._wake.wait(min(next_tick - now, 0.05))
                self._wake.clear()
                continue
            frame = self.simulation.step()
            self._after_step(frame)
            period = self.scenario.control_period
            next_tick += period / self.speed
            if next_tick < now - 0.2:  # far behind (slow machine or high speed): do not try to catch up
                next_tick = now
            self._rtf_window.append((time.perf_counter(), frame.time))
            now = time.perf_counter()
            if now - last_render >= 1.0 / self.render_hz or self.paused:
                slow = now - last_plot >= 1.0 / self.plot_hz or self.paused
                self._render(frame, slow_parts=slow)
                last_render = now
                if slow:
                    last_plot = now

    def _after_step(self, frame: Frame) -> None:
        """Bookkeeping for every frame (trails, histories, metrics); drawing happens in _render."""
        if "reset" in frame.events or (self.latest is not None and frame.names != self.latest.names):
            self._on_new_scenario(frame)
            self._report(frame)
            return
        previous = self.latest
        self.latest = frame
        self.scene.add_trail_point(frame)
        self.plots.add(frame)
        if self.metrics is not None:
            self.metrics.add(frame)
        if self._surface_robot < frame.robot_count:
            i = self._surface_robot
            self._surface_path.append((float(frame.heading_error[i]), float(frame.distance_error[i])))
        self._report(frame)
        if previous is not None:
            changed = (frame.cooperative, frame.avoidance, frame.controllers) != (
                previous.cooperative,
                previous.avoidance,
                previous.controllers,
            )
            if changed:
                self.panels.sync_state(frame)
            if frame.obstacles != previous.obstacles:
                self.panels.sync_obstacles(frame)

    def _report(self, frame: Frame) -> None:
        for event in frame.events:
            if event == "reset":
                continue
            if event.startswith("rejected SetController"):
                self.panels.sync_state(frame)
                self._notify(event.removeprefix("rejected SetController: "), title="Controller not changed")
            elif event.startswith("rejected"):
                self._notify(event, title="Command rejected")
            else:
                self._notify(event, title="Robot stopped" if "stopped" in event else "Simulation")

    def _on_new_scenario(self, frame: Frame) -> None:
        self.resets += 1
        self.scenario = self.simulation.scenario
        self.latest = frame
        with self.server.atomic():
            self.scene.rebuild(self.scenario.arena, self.scenario.robot, frame)
            self.scene.add_trail_point(frame)
            with self.panels.plots_folder:
                self.plots.rebuild(frame)
            self.metrics = RunningMetrics.start(frame, self.scenario.control_period)
            self.metrics.add(frame)
            self.plots.add(frame)
            self.panels.on_new_scenario(frame, self._scenario_choice(self.scenario))
            self._surface_robot = 0
            self._surface_path.clear()
            self._surface_controller = None
            self.view_flags["surface_robot"] = frame.names[0]
            self._set_camera(self.scenario)
        self._render(frame, slow_parts=True)

    def _scenario_choice(self, scenario: Scenario) -> str | None:
        return scenario.name if scenario.name in self.panels.scenario.options else None

    def _set_camera(self, scenario: Scenario) -> None:
        span = max(scenario.arena.width, scenario.arena.height)
        camera = self.server.initial_camera
        # Aim right of the arena's centre: the control surfaces stand on its +x side and the panel
        # covers the right of the page.
        camera.look_at = (0.45 * span, 0.0, 0.0)
        camera.position = (0.45 * span, -0.6 * span, 0.75 * span)
        camera.up = (0.0, 0.0, 1.0)

    def _apply_view_flags(self) -> None:
        flags = self.view_flags
        if "trails" in flags:
            self.scene.set_trails_visible(bool(flags.pop("trails")))
        if flags.pop("clear_trails", False):
            self.scene.clear_trails()
        if "slots" in flags:
            self.scene.set_slots_visible(bool(flags.pop("slots")))
        if "ir" in flags:
            self.scene.set_ir_visible(bool(flags.pop("ir")))
        if "surface" in flags:
            self.surface.set_visible(bool(flags.pop("surface")))
        chosen = flags.get("surface_robot")
        if chosen is not None and self.latest is not None and chosen in self.latest.names:
            index = self.latest.names.index(chosen)
            if index != self._surface_robot:
                self._surface_robot = index
                self._surface_path.clear()
                self._surface_controller = None

    def _update_surface(self, frame: Frame) -> None:
        """Resample the surface when the chosen robot's controller changed, then redraw the path."""
        index = self._surface_robot
        if index >= frame.robot_count:
            return
        config = self.simulation.controller_configs[index]
        key = (frame.names[index], config)
        if self._surface_controller != key:
            self._surface_controller = key
            label = f"· {frame.names[index]} · {frame.controllers[index]}"
            try:
                self.surface.show(config, self.scenario.robot, self.scenario.arena, label)
                note = f"{frame.names[index]}: {frame.controllers[index]}, sampled with d_s = 0."
            except Exception as error:  # a controller that cannot be sampled must not stop the lab
                note = f"cannot sample {frame.controllers[index]}: {error}"
            self.panels.surface_note.content = note
        if self._surface_path:
            path = np.array(self._surface_path)
            self.surface.update_path(path[:, 0], path[:, 1])

    def _render(self, frame: Frame, *, slow_parts: bool) -> None:
        """Push the frame to every browser: the scene always, plots/metrics/status when ``slow_parts``."""
        with self.server.atomic():
            self._apply_view_flags()
            self.scene.update(frame, dragging=self.active_drags())
            if slow_parts:
                self.plots.push()
                if self.metrics is not None:
                    self.panels.metrics.content = self.metrics.markdown(frame)
                self._update_rtf()
                self.panels.status.content = self.status_text(frame)
                if self.surface.visible:
                    self._update_surface(frame)
        self.frames_rendered += 1

    def _update_rtf(self) -> None:
        window = self._rtf_window
        if len(window) >= 2 and window[-1][0] > window[0][0]:
            self.achieved_rtf = (window[-1][1] - window[0][1]) / (window[-1][0] - window[0][0])

    def status_text(self, frame: Frame) -> str:
        """The panel's status line: time, achieved vs requested speed, arrival, faults."""
        if self.paused:
            pace = "**paused**"
        else:
            pace = f"real time × {self.achieved_rtf:.2f} (asked × {self.speed:.1f})"
            if self.achieved_rtf < 0.85 * self.speed and len(self._rtf_window) > 20:
                pace += " — **falling behind**"
        arrived = "leader arrived" if frame.arrived else f"leader d = {frame.distance_error[0]:.3f} m"
        faults = sum(f is not None for f in frame.faults)
        fault_text = f" · **{faults} robot(s) stopped**" if faults else ""
        mode = "cooperative" if frame.cooperative else "non-cooperative"
        return f"t = {frame.time:.1f} s · {pace}  \n{mode} · {arrived} · d_s = {frame.d_s:.3f} m{fault_text}"
