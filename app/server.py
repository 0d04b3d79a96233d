"""The lab: one viser server, the class's shared world, a session per browser, a sandbox per student.

A :class:`Lab` composes the parts:

* the **class world** (:class:`~app.world.LabWorld`): a Simulation stepped by a Runner, drawn once into
  the server's scene for every browser;
* a **session** per browser (:class:`~app.session.Session`): its own panel on its own GUI, looking at
  the class world or at the student's **sandbox**, a private world drawn only into that browser's scene
  (the class's nodes are hidden for it meanwhile);
* the **guard** (:mod:`app.guard`) in front of viser: every frame a browser sends is checked before viser
  acts on it, including who may change the class world (:meth:`Lab._permission`);
* everything that touches viser runs on viser's event loop (:mod:`app.loop`); the few viser internals
  the lab needs are in :mod:`app._viser`.

The lab reads and steers a world only through :class:`~app.world.LabWorld` (``lab.class_world.play()``,
``lab.class_world.latest``, ...); each world calls back :meth:`Lab.on_world_events` and
:meth:`Lab.on_world_drag`.

Without ``classroom`` every browser may change the class world (one user on this machine, or a shared
demo). With ``classroom`` only a browser holding the teacher token may; students watch it read-only and
can open a sandbox of their own (``max_sandboxes`` at most), take their run and layout home, and load a
scenario file into it. The teacher can push the class world into every sandbox, reset or pause them all.
"""

from __future__ import annotations

import math
import secrets
import time
from pathlib import Path

import viser

from khepera_lab.model.scenario import Scenario, ScenarioError, builtin_names, load_scenario
from khepera_lab.sim.frame import Frame
from khepera_lab.sim.interaction import floor_point
from khepera_lab.sim.pool import WorldPool
from khepera_lab.sim.runner import RunnerThread

from . import _viser, guard
from ._viser import messages
from .classroom import CLASS_ROOT, Classroom, release_memory
from .controls import Client
from .loop import ViserLoop
from .notices import Notifier
from .session import Session
from .training import LabTraining
from .world import LabWorld

TOKEN_FIELD = "__teacher_token"
MAX_TOKEN_CHARS = 200
"""A teacher token is compared on at most this many characters (ours are 12)."""
VISIBILITY_FIELD = "__visibility"
PAGE_WIDTH_FIELD = "__page_width"
PAGE_WIDTH_RANGE = (100, 20_000)
"""A page's width as its browser reports it, in CSS pixels; anything else is ignored."""
REFUSAL_EVERY = 5.0
"""Seconds between two 'not applied' notices to the same browser about dropped messages."""
RELEASE_AFTER = 1.0
"""Seconds after the last browser left (no sandbox open) before the lab's freed memory is handed back."""
RELEASE_EVERY = 10.0
"""Seconds between two hand-backs (each is a full garbage collection on viser's loop, about 0.1 s)."""


def _report_script(uuid: str, source: str, event: str = "visibilitychange") -> str:
    """JavaScript that writes ``source`` (an expression) into the hidden text field ``uuid`` now, and
    again at every ``event`` of the page (by default: the tab shown or hidden): how a browser tells its
    token, its visibility and its width."""
    target = "window" if event == "resize" else "document"
    return (
        "(() => { const send = () => { const m = window.__viserMutable;"
        " if (!m || !m.sendMessage) { setTimeout(send, 200); return; }"
        f" m.sendMessage({{type: 'GuiUpdateMessage', uuid: {uuid!r}, updates: {{value: String({source})}}}}); }};"
        f" {target}.addEventListener({event!r}, send); send(); }})();"
    )


UPLOAD_DONE_TEXT = "File uploaded successfully."
HIDE_UPLOAD_DONE_SCRIPT = (
    "(() => { const hide = () => { for (const note of document.querySelectorAll('.mantine-Notification-root'))"
    f" {{ if (note.textContent.includes({UPLOAD_DONE_TEXT!r})) note.style.display = 'none'; }} }};"
    " new MutationObserver(hide).observe(document.body, {childList: true, subtree: true, characterData: true});"
    " hide(); })();"
)
"""Hides viser's own "File uploaded successfully." once a transfer ends: it means only that the bytes
arrived, and it stood beside the lab's "Scenario not loaded". The lab answers every upload itself
(loaded, or refused with the reason); viser's progress bar while the bytes travel stays."""


class Lab:
    """A running browser lab. ``start()`` it, open ``url`` (``teacher_url`` in a classroom), ``stop()`` it.

    Args:
        scenario: a built-in scenario name, a scenario file, or a Scenario.
        host: the interface to bind; 127.0.0.1 (this machine only) unless opened for a class.
        port: the port to try first; viser moves to the next free one, see ``port``.
        speed: simulated seconds per wall-clock second.
        paused: keep the class world paused until someone presses Play.
        wait_for_browser: hold the class world at t = 0 until the first browser connects, then play (so
            that whoever opens the page first sees the run from its start).
        classroom: teacher and students (see the module docstring).
        teacher_token: the teacher's secret (a random one when not given).
        max_sandboxes: the most sandboxes open at once.
        sandboxes_per_address: the most sandboxes open at once from one network address (one computer:
            a browser opening many tabs must not take every sandbox).
        scenario_files: scenario files the Scenario menu may load, besides the built-ins (and nothing else).
        render_hz, plot_hz: the most scene drawings, and plot/metrics/status refreshes, per second.
        sandbox_render_hz: the most drawings per second of each sandbox (each student's own screen;
            40 of them at 30 Hz would take more than this lab's share of a 2-core laptop).
        training_workers: live trainings (:mod:`app.training`) at once; each takes a core.
        world_workers: step the worlds (the class world and every sandbox) in this many worker processes
            (:mod:`khepera_lab.sim.pool`), so that they do not share this process's GIL with the drawing;
            0 (the default here, and for tests) steps them in this process. ``serve`` uses one per core.
        training_dir: where live trainings write their folders (a temporary folder, removed when the
            lab stops, if not given).
    """

    def __init__(
        self,
        scenario: str | Path | Scenario = "formation",
        *,
        host: str = "127.0.0.1",
        port: int = 8080,
        speed: float = 1.0,
        paused: bool = False,
        wait_for_browser: bool = False,
        classroom: bool = False,
        teacher_token: str | None = None,
        max_sandboxes: int = 40,
        sandboxes_per_address: int = 1,
        scenario_files: tuple[str | Path, ...] = (),
        render_hz: float = 30.0,
        sandbox_render_hz: float = 15.0,
        plot_hz: float = 2.0,
        verbose: bool = False,
        training_workers: int = 1,
        training_dir: str | Path | None = None,
        world_workers: int = 0,
    ) -> None:
        if isinstance(scenario, Scenario):
            initial = scenario
            self._menu: dict[str, Scenario | str] = {name: name for name in builtin_names()}
            self._menu[scenario.name] = scenario
        else:
            initial = load_scenario(scenario)
            self._menu = {name: name for name in builtin_names()}
            if str(scenario) not in self._menu:
                self._menu[initial.name] = str(scenario)
        for path in scenario_files:
            extra = load_scenario(path)
            self._menu[extra.name] = str(path)
        self.scenario_choices = list(self._menu)
        self.classroom = classroom
        self.teacher_token = teacher_token or secrets.token_urlsafe(9)
        self.max_sandboxes = max_sandboxes
        self.sandboxes_per_address = sandboxes_per_address
        self.plot_hz = plot_hz
        self.sandbox_render_hz = sandbox_render_hz
        self.sessions: dict[int, Session] = {}
        self._last_refusal: dict[tuple[str | int, str], float] = {}
        self._release_generation = 0
        self._released_at = -math.inf
        self.memory_releases = 0
        """How many times the lab handed freed memory back after a lesson (for tests and benchmarks)."""
        self._wait_for_browser = wait_for_browser and not paused

        if not (isinstance(world_workers, int) and 0 <= world_workers <= 64):
            raise ValueError(f"world_workers must be a whole number from 0 to 64, got {world_workers!r}")
        self.server = viser.ViserServer(host=host, port=port, label="khepera-lab", verbose=verbose)
        self.policy = guard.install(self.server, extra=self._permission)
        self.policy.notify = self._tell_dropped
        self.loop = ViserLoop(self.server)
        self.notices = Notifier(self.server, self.loop)
        self.server.gui.configure_theme(
            control_width="large", dark_mode=False, show_logo=False, show_share_button=False
        )
        # Shadows cost a lot of fill rate on weak (or software) WebGL and add little on a flat floor.
        self.server.scene.configure_default_lights(enabled=True, cast_shadow=False)
        self.server.scene.set_up_direction("+z")
        self.pool = WorldPool(world_workers) if world_workers else None
        """The worker processes that step the worlds (None: they step in this process)."""
        self.class_world = LabWorld(
            "class",
            initial,
            self.server.scene,
            self.loop,
            root=CLASS_ROOT,
            speed=speed,
            paused=paused or self._wait_for_browser,
            render_hz=render_hz,
            plot_hz=plot_hz,
            on_event=self.on_world_events,
            pool=self.pool,
            on_restart=self.on_world_restart,
            exclusive=True,
        )
        self.class_world.scene.on_drag = lambda *drag: self.on_world_drag(self.class_world, *drag)
        self.class_scope = _viser.SceneScope(self.server, CLASS_ROOT)
        """Which browsers are sent the class world: not a student in a sandbox, nor a hidden tab."""
        _viser.share_prop_hints()  # one dict of type hints per props class, not per handle
        _viser.quiet_dead_writes()
        self._class_thread = RunnerThread("khepera-lab-class")
        self.class_world.run_on(self._class_thread)
        self.classroom_worlds = Classroom(self)
        self.training = LabTraining(self, Path(training_dir) if training_dir else None, training_workers)
        self.server.on_client_connect(self._connect)
        self.server.on_client_disconnect(self._disconnect)
        self.server.scene.on_click()(self._click)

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
        """The page (the students' page in a classroom)."""
        host = self.host
        shown = "127.0.0.1" if host in ("0.0.0.0", "", "localhost", "::") else host
        return f"http://{shown}:{self.port}/"

    @property
    def teacher_url(self) -> str:
        return f"{self.url}?teacher={self.teacher_token}"

    @property
    def latest(self) -> Frame | None:
        """The class world's newest frame: ``class_world.latest``, kept as a shorthand for scripts that
        time the lab from outside (benchmarks/lab_frame.py)."""
        return self.class_world.latest

    @property
    def error(self) -> BaseException | None:
        """Why a simulation thread stopped, if one did."""
        return self._class_thread.error or self.classroom_worlds.thread.error

    def start(self, timeout: float = 30.0) -> Lab:
        """Start the simulation threads and wait until the class world's first frame is drawn."""
        self._class_thread.start()
        self.classroom_worlds.thread.start()
        deadline = time.monotonic() + timeout
        while not self.class_world.ready.wait(0.05):
            if self.error is not None or time.monotonic() > deadline:
                break
        if self.error is not None:
            raise RuntimeError(f"the simulation thread failed: {self.error}") from self.error
        if not self.class_world.ready.is_set():
            raise RuntimeError("the lab did not draw its first frame in time")
        return self

    def stop(self) -> None:
        """End the training workers, stop the simulation threads (joined) and the server."""
        self.training.close()
        self._class_thread.stop()
        self.classroom_worlds.thread.stop()
        guard.uninstall(self.server)
        self.class_scope.close()
        if self.pool is not None:
            self.pool.close()
        self.server.stop()

    def __enter__(self) -> Lab:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # --------------------------------------------------------------------------- scenarios
    def scenario_by_choice(self, name: str, client: viser.ClientHandle | None = None) -> Scenario | None:
        """A scenario of the menu (built-ins and the files ``serve`` was given): nothing else is read."""
        entry = self._menu.get(name)
        if entry is None:
            self.notices.notify(
                "that is not one of the lab's scenarios",
                title="Scenario not loaded",
                clients=[client] if client else None,
            )
            return None
        if isinstance(entry, Scenario):
            return entry
        try:
            return load_scenario(entry)
        except ScenarioError:
            self.notices.notify(
                f"scenario '{name}' cannot be loaded any more",
                title="Scenario not loaded",
                clients=[client] if client else None,
            )
            return None

    # ---------------------------------------------------------------------------- browsers
    def _connect(self, client: viser.ClientHandle) -> None:
        self.loop.post(lambda: self._open_session(client))

    def _open_session(self, client: viser.ClientHandle) -> None:
        if client.client_id in self.sessions:
            return
        session = Session(self, client, self.class_world, teacher=not self.classroom)
        session.address = _viser.client_address(self.server, client.client_id)
        self.sessions[client.client_id] = session
        session.show_world(self.class_world)
        token = client.gui.add_text(TOKEN_FIELD, initial_value="", visible=False)
        visibility = client.gui.add_text(VISIBILITY_FIELD, initial_value="visible", visible=False)
        page_width = client.gui.add_text(PAGE_WIDTH_FIELD, initial_value="", visible=False)

        @token.on_update
        def _(event: viser.GuiEvent) -> None:
            offered = str(token.value)[:MAX_TOKEN_CHARS].encode("utf-8", "replace")  # any text, compared as bytes
            if (
                self.classroom
                and not session.teacher
                and secrets.compare_digest(offered, self.teacher_token.encode("utf-8"))
            ):
                self.loop.post(lambda: self._make_teacher(session))

        @visibility.on_update
        async def _(event: viser.GuiEvent) -> None:
            self._visibility(session, visibility.value == "hidden")

        @page_width.on_update
        async def _(event: viser.GuiEvent) -> None:
            text = str(page_width.value)
            if text.isascii() and text.isdigit() and len(text) <= 5:
                width = int(text)
                low, high = PAGE_WIDTH_RANGE
                if low <= width <= high and width != session.css_width:
                    session.css_width = width
                    self.loop.post(session.fit_camera)

        reporting = _report_script(
            _viser.element_uuid(visibility), "document.hidden ? 'hidden' : 'visible'"
        )
        reporting += _report_script(_viser.element_uuid(page_width), "Math.round(window.innerWidth)", "resize")
        if self.classroom:
            reporting += _report_script(
                _viser.element_uuid(token), "new URLSearchParams(location.search).get('teacher') || ''"
            )
        _viser.run_javascript(client, reporting + HIDE_UPLOAD_DONE_SCRIPT)
        session.fit_camera()

        @client.camera.on_update
        def _(camera: viser.CameraHandle) -> None:
            size = (camera.image_width, camera.image_height)
            if size != session.camera_size:
                session.camera_size = size
                self.loop.post(session.fit_camera)

        if self._wait_for_browser:
            self._wait_for_browser = False
            self.class_world.play()
        self.class_world.request_redraw()

    def _make_teacher(self, session: Session) -> None:
        session.become_teacher()
        self.notices.notify("You drive the class's world.", title="Teacher", clients=[session.client], info=True)

    def _disconnect(self, client: viser.ClientHandle) -> None:
        self.loop.post(lambda: self._close_session(client.client_id))

    def _close_session(self, client_id: int) -> None:
        session = self.sessions.pop(client_id, None)
        self._last_refusal = {k: t for k, t in self._last_refusal.items() if k[0] != client_id}
        self.policy.forget_client(client_id)
        self.class_scope.forget(client_id)
        if session is None:
            return
        if session in session.world.viewers:
            session.world.viewers.remove(session)
        self.classroom_worlds.forget(session)
        if not self.classroom_worlds.sandboxes:
            self._release_memory_soon()

    def _release_memory_soon(self) -> None:
        """Give a closed lesson's memory back to the system :data:`RELEASE_AFTER` seconds after the last
        browser without a sandbox left (viser still holds a leaving browser's buffers while it tells the
        lab; released at once, they would stay). At most once per :data:`RELEASE_EVERY` seconds."""
        self._release_generation += 1
        generation = self._release_generation

        def release() -> None:
            now = time.monotonic()
            if generation != self._release_generation or self.classroom_worlds.sandboxes:
                return  # someone left since (a later release is due), or a sandbox opened
            if now - self._released_at < RELEASE_EVERY:
                self.loop.post_later(RELEASE_EVERY - (now - self._released_at), release)
                return
            self._released_at = now
            release_memory()
            self.memory_releases += 1

        self.loop.post_later(RELEASE_AFTER, release)

    def scope_class_world(self, session: Session) -> None:
        """Send the class world to ``session``'s browser only while it shows it: not inside a sandbox, not
        while its tab is hidden (on its return it is sent the world as it is then)."""
        client_id = session.client.client_id
        if session.sandbox is None and not session.hidden:
            self.class_scope.back(client_id)
        else:
            self.class_scope.away(client_id)

    def _visibility(self, session: Session, hidden: bool) -> None:
        """A hidden tab is sent nothing of its world (its panel and, in the class, the class world) until it
        shows again; a sandbox pauses meanwhile and plays again when it shows (if it was playing)."""
        was_hidden, session.hidden = session.hidden, hidden
        self.scope_class_world(session)
        if was_hidden and not hidden:
            session.world.request_redraw()
        world = session.sandbox
        if world is None:
            return
        if hidden and not world.paused:
            session.paused_by_hiding = True
            world.pause()
        elif not hidden and session.paused_by_hiding:
            session.paused_by_hiding = False
            world.play()

    # ---------------------------------------------------------------------------- sandboxes
    @property
    def sandboxes(self) -> dict[int, LabWorld]:
        """The students' sandboxes by client id."""
        return self.classroom_worlds.sandboxes

    def open_sandbox(self, session: Session) -> None:
        """Give ``session``'s student a world of their own, started from the class world as it is now."""
        self.loop.post(lambda: self.classroom_worlds.open(session))

    def close_sandbox(self, session: Session) -> None:
        self.loop.post(lambda: self.classroom_worlds.close(session))

    def teacher_action(self, action: str, session: Session) -> None:
        """Push the class's layout or its current state into every sandbox, reset or pause them all."""
        self.classroom_worlds.teacher_action(action, session)

    # ------------------------------------------------------------- hooks every world calls
    def on_world_drag(
        self, world: LabWorld, what: str, x: float, y: float, yaw: float | None, client: Client
    ) -> None:
        """A browser dragged the target or an obstacle of ``world``: applied if that browser looks at
        ``world`` and may change it (on viser's loop)."""
        session = self.sessions.get(client.client_id) if client is not None else None
        if session is None or session.world is not world or not session.may_edit(world):
            return
        if what == "target":
            session.move_target(x, y)
        else:
            session.move_obstacle(what, x, y, yaw)

    def _click(self, event: viser.SceneClickEvent) -> None:
        session = self.sessions.get(event.client.client_id) if event.client is not None else None
        if session is None or not session.may_edit():
            return
        point = floor_point(tuple(event.ray_origin), tuple(event.ray_direction))
        if point is None or not session.world.arena.contains(*point):
            return
        if session.place_kidnapped(float(point[0]), float(point[1])):
            return
        if session.world.view.click_places_target:
            session.move_target(float(point[0]), float(point[1]))

    # ---------------------------------------------------------------------------- guarding
    def _permission(self, client_id: str | int, message: messages.Message) -> str | None:
        """The lab's part of the guard: only who may change the class world drags its gizmos."""
        if isinstance(
            message,
            messages.TransformControlsUpdateMessage
            | messages.TransformControlsDragStartMessage
            | messages.TransformControlsDragEndMessage,
        ):
            name = message.name
            if isinstance(name, str) and name.startswith(CLASS_ROOT + "/"):
                session = self.sessions.get(client_id)  # type: ignore[arg-type]
                if session is None or not session.may_edit(self.class_world):
                    return "only the teacher moves things in the class's world"
        return None

    def _tell_dropped(self, client_id: str | int, why: str) -> None:
        """Tell the browser whose message was dropped (each kind of refusal at most every few seconds)."""
        now = time.monotonic()
        key = (client_id, why.split(";")[0][:40])
        if now - self._last_refusal.get(key, -math.inf) < REFUSAL_EVERY:
            return
        self._last_refusal[key] = now
        if len(self._last_refusal) > 10_000:  # a client sending endless kinds: forget the old ones
            self._last_refusal = {k: t for k, t in self._last_refusal.items() if now - t < REFUSAL_EVERY}
        client = self.server.get_clients().get(client_id)  # type: ignore[arg-type]
        if client is not None:
            self.notices.notify(f"{why[:1].upper()}{why[1:]}.", title="Not applied", clients=[client])

    def on_world_restart(self, world: LabWorld, why: str) -> None:
        """A world's worker process died and the world was started again: its viewers are told (from a
        pool's reader thread; the notice is sent on viser's loop)."""

        def tell() -> None:
            viewers = [session.client for session in world.viewers]
            if viewers:
                self.notices.notify(f"This world {why}.", title="World restarted", clients=viewers)

        self.loop.post(tell)

    def on_world_events(self, world: LabWorld, frame: Frame) -> None:
        """A world's events as notifications to the browsers that look at it (on viser's loop)."""
        viewers = [session.client for session in world.viewers]
        if not viewers:
            return
        for event in frame.events:
            self.notices.event(event, clients=viewers)

