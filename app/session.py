"""One browser in the lab: its panel, its charts, the world it looks at, and what it may change.

A Session implements :class:`~app.controls.LabControls` for its panel. Every request checks that this
browser may change the world it looks at (the teacher, or everyone outside a classroom, for the shared
world; its owner for a sandbox), then submits a command to that world or asks the :class:`~app.server.Lab`
(sandboxes, teacher tools). Drawing (:meth:`book`, :meth:`draw`) runs on viser's event loop.
"""

from __future__ import annotations

import io
import json
import math
import zipfile
from collections.abc import Callable
from typing import Protocol

import viser

from khepera_lab.experiments.recorder import write_csv_table
from khepera_lab.model.scenario import Scenario, ScenarioError, scenario_from_text, scenario_text
from khepera_lab.model.validation import one_line
from khepera_lab.sim.commands import (
    CommandError,
    MoveObstacle,
    RemoveObstacle,
    SetAvoidance,
    SetController,
    SetCooperative,
    SetFormation,
    SetTarget,
)
from khepera_lab.sim.frame import Frame
from khepera_lab.sim.interaction import (
    CONTROLLER_CHOICES,
    clamp_to_arena,
    faults_command,
    kidnap,
    live_scenario,
    new_obstacle,
    robot_fault_command,
    set_role_controller,
)

from .controls import Client, FaultSettings, ViewState
from .fault_panel import radio_text
from .loop import ViserLoop
from .notices import Notifier
from .panels import Panels, status_text
from .plots import PlotView
from .scene import fit_camera
from .training import LabTraining, TrainingPanel
from .world import LabWorld


class LabHost(Protocol):
    """What a Session asks of the lab that holds it (:class:`~app.server.Lab`)."""

    classroom: bool
    training: LabTraining
    scenario_choices: list[str]
    class_world: LabWorld
    sandboxes: dict[int, LabWorld]
    sessions: dict[int, Session]
    loop: ViserLoop
    notices: Notifier

    def scenario_by_choice(self, name: str, client: viser.ClientHandle | None = None) -> Scenario | None: ...

    def open_sandbox(self, session: Session) -> None: ...

    def close_sandbox(self, session: Session) -> None: ...

    def teacher_action(self, action: str, session: Session) -> None: ...


class Session:
    """One connected browser."""

    def __init__(self, lab: LabHost, client: viser.ClientHandle, world: LabWorld, *, teacher: bool) -> None:
        self.lab = lab
        self.client = client
        self.teacher = teacher
        self.world = world
        self.sandbox: LabWorld | None = None
        self.hidden = False
        self.paused_by_hiding = False
        self.camera_size: tuple[int, int] | None = None
        self.css_width: float | None = None
        """The page's width in CSS pixels, as the page reports it (the panel's share of the view)."""
        self.panels = Panels(
            client.gui,
            self,
            lab.scenario_choices,
            world.scenario.name,
            speed=world.speed,
            classroom=lab.classroom,
            teacher=teacher,
        )
        self.plots = PlotView(client.gui, self.panels.plots_folder)
        self.panels.config_label = lab.training.label_of
        self.panels.set_extra_controllers(lab.training.controller_labels())
        self.training_panel: TrainingPanel | None = None
        if lab.training.may_train(self):
            self.add_training_panel()
        if world.shown is not None:  # a browser's first click must change what it sees, not a default
            self.panels.sync_state(world.shown)
            self.panels.sync_obstacles(world.shown)
        self._shown_state: tuple | None = None
        self._needs_run = True
        self.address: str | None = None
        """The network address this browser connects from (sandboxes are counted per address)."""

    # ------------------------------------------------------------------------------ permissions
    def may_edit(self, world: LabWorld | None = None) -> bool:
        world = world or self.world
        if world is self.sandbox:
            return True
        return world is self.lab.class_world and (self.teacher or not self.lab.classroom)

    def _refuse(self, client: Client) -> bool:
        """True (and a note to the browser) when this browser may not change its world."""
        if self.may_edit():
            return False
        self.lab.notices.notify(
            "Only the teacher changes the class's world; press 'My sandbox' to try things yourself.",
            title="Read-only",
            clients=[self.client],
        )
        return True

    def _submit(self, command: object, client: Client) -> bool:
        # This browser now shows its own pick; the next current frame puts the world's state back on
        # its controls, whatever else happened meanwhile (another browser's pick, a refusal).
        self._shown_state = None
        if self._refuse(client):
            return False
        try:
            self.world.submit(command)  # type: ignore[arg-type]
        except CommandError as error:
            self.lab.notices.notify(str(error), title="Not applied", clients=[self.client])
            return False
        return True

    # ------------------------------------------------------------------------- LabControls
    def view(self) -> ViewState:
        return self.world.view

    def change_view(self, change: Callable[[ViewState], None], client: Client = None) -> None:
        """Change the view of the world this browser looks at, authorised on viser's loop when it is
        applied (the view is the world's, drawn for everyone looking at it: a student never changes the
        class's); a refused change puts the world's view back on this panel."""

        def act() -> None:
            if self._refuse(client):
                self.panels.sync_view(self.world.view)
                return
            surface = self.world.view.surface
            change(self.world.view)
            if self.world.view.surface != surface:  # the scene grew or shrank: frame it again for all
                for viewer in list(self.world.viewers):
                    viewer.fit_camera()
            self.world.request_redraw()

        self.lab.loop.post(act)

    def fit_camera(self) -> None:
        """Frame this browser's world (with its control surfaces when they are shown) in its window."""
        world = self.world
        fit_camera(self.client.camera, world.arena, surfaces=world.view.surface, css_width=self.css_width)

    def play(self) -> None:
        if not self._refuse(None):
            self.world.play()

    def pause(self) -> None:
        if not self._refuse(None):
            self.world.pause()

    def request_step(self) -> None:
        if not self._refuse(None):
            self.world.request_step()

    def reset(self) -> None:
        """Start over from the start poses, keeping what was changed live (cooperation, controllers,
        formation, goal, obstacles)."""
        if self._refuse(None):
            return
        frame = self.world.shown
        self.world.reset(live_scenario(frame) if frame is not None else None)

    def set_speed(self, speed: float) -> None:
        if not self._refuse(None):
            self.world.set_speed(speed)

    def load_scenario(self, name: str, client: Client = None) -> None:
        if self._refuse(client):
            return
        scenario = self.lab.scenario_by_choice(name, self.client)
        if scenario is not None:
            self.world.reset(scenario)

    def set_cooperative(self, cooperative: bool, client: Client = None) -> None:
        self._submit(SetCooperative(cooperative), client)

    def set_avoidance(self, enabled: bool, client: Client = None) -> None:
        self._submit(SetAvoidance(enabled), client)

    def set_formation(self, shape: str, spacing: float, client: Client = None) -> None:
        self._submit(SetFormation(shape=shape, spacing=spacing), client)  # type: ignore[arg-type]

    def set_controller(self, role: str, label: str, client: Client = None) -> None:
        frame = self.world.shown
        if frame is None:
            return
        trained = self.lab.training.policy(label)
        if trained is not None:
            self._submit(SetController(role, trained.config), client)
        elif label in CONTROLLER_CHOICES:
            self._submit(set_role_controller(frame, role, label), client)

    # ------------------------------------------------------------------- live training
    def add_training_panel(self) -> None:
        """The Training folder, for a browser that may train (the teacher; anyone outside a classroom)."""
        if self.training_panel is None:
            self.training_panel = TrainingPanel(self.client.gui, self, self.panels.plots_folder)
            training = self.lab.training
            self.training_panel.show(training.current, len(training.pending), training.trying)

    def start_training(self, values: dict) -> None:
        self.lab.loop.post(lambda: self.lab.training.start(self, values))

    def pause_training(self) -> None:
        self.lab.loop.post(lambda: self.lab.training.pause(self))

    def stop_training(self) -> None:
        self.lab.loop.post(lambda: self.lab.training.stop(self))

    def try_training(self, on: bool) -> None:
        self.lab.loop.post(lambda: self.lab.training.try_it(self, on))

    def use_training(self, name: str) -> None:
        self.lab.loop.post(lambda: self.lab.training.use(self, name))

    def download_training(self) -> None:
        self.lab.loop.post(lambda: self.lab.training.download(self))

    def upload_policy(self, name: str, content: bytes) -> None:
        self.lab.loop.post(lambda: self.lab.training.upload_policy(self, name, content))

    def add_obstacle(self, kind: str, client: Client = None) -> None:
        frame = self.world.shown
        if frame is not None:
            self._submit(new_obstacle(frame, kind), client)

    def remove_obstacle(self, name: str, client: Client = None) -> None:
        self._submit(RemoveObstacle(name), client)

    def set_faults(self, settings: FaultSettings, client: Client = None) -> None:
        frame = self.world.shown
        if frame is None or self._refuse(client):
            return
        try:
            command = faults_command(
                frame,
                packet_loss=settings.packet_loss,
                latency_steps=settings.latency_steps,
                blackout=settings.blackout,
                ir_table_noise=settings.ir_table_noise,
                ir_dropout=settings.ir_dropout,
            )
        except CommandError as error:
            self._shown_state = None  # put the faults in force back on the controls
            self.lab.notices.notify(str(error), title="Not applied", clients=[self.client])
            return
        self._submit(command, client)

    def robot_fault(self, robot: str, action: str, client: Client = None) -> None:
        """A robot fault now; "Kidnap" waits for a click on the floor (where the robot is put)."""
        frame = self.world.shown
        if frame is None or self._refuse(client):
            return
        if action == "Kidnap":
            if robot not in frame.names:
                self.lab.notices.notify(f"no robot named {robot!r:.60}", title="Not applied", clients=[self.client])
                return
            self.world.view.kidnap_robot = robot
            self.lab.notices.notify(
                f"Click the floor where '{robot}' should be put.", title="Kidnap", clients=[self.client]
            )
            return
        try:
            command = robot_fault_command(frame, robot, action)
        except CommandError as error:
            self.lab.notices.notify(str(error), title="Not applied", clients=[self.client])
            return
        self._submit(command, client)

    def place_kidnapped(self, x: float, y: float) -> bool:
        """Put the robot waiting to be kidnapped at (x, y); False when none is waiting."""
        robot, frame = self.world.view.kidnap_robot, self.world.shown
        if robot is None or frame is None:
            return False
        self.world.view.kidnap_robot = None
        try:
            self._submit(kidnap(frame, robot, x, y), None)
        except CommandError as error:
            self.lab.notices.notify(str(error), title="Not applied", clients=[self.client])
        return True

    def turn_obstacle(self, name: str, degrees: float, client: Client = None) -> None:
        frame = self.world.shown
        spec = next((o for o in frame.obstacles if o.name == name), None) if frame is not None else None
        if spec is not None:
            self._submit(MoveObstacle(name, spec.x, spec.y, math.radians(degrees)), client)

    def move_target(self, x: float, y: float) -> None:
        """A drag of the target gizmo or a click on the floor (already checked: this browser may)."""
        x, y = clamp_to_arena(self.world.arena, x, y)
        self._submit(SetTarget(x, y), None)

    def move_obstacle(self, name: str, x: float, y: float, angle: float | None) -> None:
        x, y = clamp_to_arena(self.world.arena, x, y)
        self._submit(MoveObstacle(name, x, y, angle), None)

    def show_chart(self, chart: str) -> None:
        self.lab.loop.post(lambda: self.plots.show(chart))

    def toggle_sandbox(self, client: Client = None) -> None:
        if self.sandbox is None:
            self.lab.open_sandbox(self)
        else:
            self.lab.close_sandbox(self)

    def teacher_action(self, action: str, client: Client = None) -> None:
        if self.teacher:
            self.lab.teacher_action(action, self)

    def download(self, what: str, client: Client = None) -> None:
        if not self.lab.loop.on_loop():  # the world's frames are booked on viser's loop only
            self.lab.loop.post(lambda: self.download(what, client))
            return
        self.world.catch_up()
        frame = self.world.shown
        if frame is None:
            return
        if what == "layout":
            content = scenario_text(live_scenario(frame, robots_at="now")).encode()
            name = f"{frame.scenario.name}_layout.yaml"
        else:
            content, name = self._run_archive(frame)
        self.lab.loop.post(lambda: self.client.send_file_download(name, content, save_immediately=True))

    def _run_archive(self, frame: Frame) -> tuple[bytes, str]:
        """The run so far as a zip: trajectory.csv (the recorder's columns) and metrics.json."""
        world = self.world
        text = io.StringIO()
        write_csv_table(text, world.recorder.rows())
        metrics = (
            world.metrics.result().to_dict() if world.metrics is not None and world.metrics.frames else {}
        )
        buffer = io.BytesIO()
        with zipfile.ZipFile(buffer, "w", zipfile.ZIP_DEFLATED) as archive:
            archive.writestr("trajectory.csv", text.getvalue())
            archive.writestr("metrics.json", json.dumps(metrics, indent=2) + "\n")
        return buffer.getvalue(), f"{frame.scenario.name}_run.zip"

    def upload_scenario(self, name: str, content: bytes, client: Client = None) -> None:
        """A scenario file from the browser: it replaces this browser's sandbox (or, for the teacher, the
        class world); a bad file is refused in one line naming the field."""
        if self._refuse(client):
            return
        target = self.world  # the world this upload was asked for
        source = one_line(name, 60) or "upload"
        try:
            scenario = scenario_from_text(content, source)
        except ScenarioError as error:
            message = str(error)
            self.lab.notices.notify(message, title="Scenario not loaded", clients=[self.client])
            self.lab.loop.post(
                lambda: setattr(self.panels.upload_note, "content", f"**not loaded:** {message}")
            )
            return
        cost = sandbox_cost(scenario)
        if target is self.sandbox and not self.teacher and cost > SANDBOX_COST:
            message = (
                f"{source}: a sandbox may cost {SANDBOX_COST:,} robot-pairs a second, this one "
                f"{cost:,.0f} ({len(scenario.robots)} robots, {len(scenario.obstacles)} obstacles, "
                f"Ts {scenario.control_period:g} s, {scenario.substeps} substeps)"
            )
            self.lab.notices.notify(message, title="Scenario not loaded", clients=[self.client])
            return
        # Authorised again when it acts, on the loop that moves a browser between worlds: the parse takes
        # time, and meanwhile this browser may have gone back to the class world (a student must never
        # replace it) or lost its right to edit.
        def act() -> None:
            if self.world is not target:
                self.lab.notices.notify(
                    f"{source}: not loaded, you left that world while it was read", title="Scenario not loaded",
                    clients=[self.client],
                )
                return
            if self._refuse(client):
                return
            target.reset(scenario)
            self.panels.upload_note.content = f"loaded **{scenario.name}**"

        self.lab.loop.post(act)

    # --------------------------------------------------------------------- on viser's loop
    def become_teacher(self) -> None:
        """This browser holds the teacher token: it drives the class world and the sandboxes."""
        self.teacher = True
        self.panels.add_teacher_tools()
        self.add_training_panel()
        self._needs_run = True
        self.world.request_redraw()

    def show_world(self, world: LabWorld) -> None:
        """Look at ``world`` from now on (its panel state is refreshed at its next drawing)."""
        if self in self.world.viewers:
            self.world.viewers.remove(self)
        self.world = world
        world.viewers.append(self)
        self._needs_run = True

    @property
    def drawn(self) -> bool:
        """Whether the panel has been brought to its world's state since it started looking at it."""
        return not self._needs_run

    def book(self, frame: Frame, previous: Frame | None, *, new_run: bool) -> None:
        """Keep the panel in step with one frame of the world it looks at.

        Controls are set from a frame only once it has taken every command submitted so far: a frame
        that predates a click would put the old value back on the server's copy of the control, and
        viser then swallows the browser's next click as "no change"."""
        panels = self.panels
        state = (frame.cooperative, frame.avoidance_enabled, frame.controllers, frame.faults)
        current = self.world.is_current(frame)
        if new_run or self._needs_run:
            panels.on_new_run(frame, with_state=current)
            panels.sync_view(self.world.view)
            self._shown_state = state if current else None
            self.plots.restart(frame)
            self._place()
            self._needs_run = False  # last: `drawn` means the whole panel, permissions included, is set
            return
        assert previous is not None
        if any(e.kind == "rejected" and e.command == "SetController" for e in frame.events):
            self._shown_state = None  # the dropdown shows a refused pick: put the running one back
        if current and state != self._shown_state:
            panels.sync_state(frame)
            self._shown_state = state
        if frame.obstacles != previous.obstacles:
            panels.sync_obstacles(frame)
        panels.sync_view(self.world.view)

    def _place(self) -> None:
        in_sandbox = self.world is self.sandbox
        if in_sandbox:
            text = (
                "**Your sandbox**: nobody else sees it; 'Back to the class' returns to the teacher's world."
            )
        elif self.lab.classroom and not self.teacher:
            text = "**The class's world** (read-only): the teacher drives it."
        elif self.lab.classroom:
            students = sum(1 for other in list(self.lab.sessions.values()) if not other.teacher)
            text = (
                f"**The class's world** — you are the teacher · {counted(students, 'student')} connected, "
                f"{counted(len(self.lab.sandboxes), 'sandbox', 'sandboxes')} open"
            )
        else:
            text = ""
        self.panels.set_place(text, editable=self.may_edit(), in_sandbox=in_sandbox)

    def draw(self, frame: Frame, *, slow: bool) -> None:
        """The panel's share of a drawing: run state always, status, metrics and charts when ``slow``;
        nothing while the tab is hidden (its world redraws when it shows again)."""
        if self.hidden:
            return
        world = self.world
        self.panels.show_run_state(not world.paused)
        if not slow:
            return
        self.panels.show_status(
            status_text(frame, **world.status(), editable=self.panels.editable)  # type: ignore[arg-type]
        )
        if world.metrics is not None and world.metrics.frames:
            self.panels.show_metrics(metrics_markdown(world, frame))
        self.panels.faults.show_radio(radio_text(frame))
        self.plots.push(world.history)
        if world.surface.note:
            self.panels.show_surface_note(world.surface.note)
        if self.lab.classroom and self.teacher:
            self._place()


SANDBOX_COST = 20_000
"""The most a student's sandbox may cost to step: robots × (robots + obstacles) × substeps per second of
simulated time (the built-in ``obstacles``: 1,500; 20 robots among 20 obstacles at Ts 0.05 s: 80,000 is
refused). One sandbox at this cost steps in real time beside the class world on one core."""


def sandbox_cost(scenario: Scenario) -> float:
    """How much stepping ``scenario`` costs, in the units of :data:`SANDBOX_COST`."""
    robots = len(scenario.robots)
    return robots * (robots + len(scenario.obstacles)) * scenario.substeps / scenario.control_period


def counted(n: int, one: str, many: str | None = None) -> str:
    """``1 student``, ``2 students``, ``0 sandboxes``."""
    return f"{n} {one if n == 1 else (many or one + 's')}"


def metrics_markdown(world: LabWorld, frame: Frame, max_rows: int = 12) -> str:
    """The running IAE/ISE table of a world (what ``compute_metrics`` gives for the same frames)."""
    from khepera_lab.experiments.tables import markdown_table

    metrics = world.metrics
    assert metrics is not None
    iae, ise = metrics.iae, metrics.ise
    rows: list[list] = []
    for i, name in enumerate(frame.names[:max_rows]):
        rows.append([name, frame.controllers[i], float(iae[i]), float(ise[i])])
    if frame.robot_count > max_rows:
        rows.append([f"… {frame.robot_count - max_rows} more", "", None, None])
    rows.append(["**total**", "", f"**{iae.sum():.3f}**", f"**{ise.sum():.3f}**"])
    table = markdown_table(("robot", "controller", "IAE", "ISE"), rows, right_aligned=(2, 3))
    seconds = metrics.frames * frame.control_period
    return table + f"\n\nover {seconds:.1f} s simulated since the last reset"
