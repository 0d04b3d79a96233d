"""The GUI panel of one browser: its world's controls, its plots and metrics, and the classroom tools.

Every control lives on that browser's own GUI (``client.gui``): each browser has a panel of its own,
showing the world it looks at (the class's shared world, or the student's sandbox). Each control is
written once, its callback below it; the View checkboxes come from one table (:data:`VIEW_TOGGLES`).
Callbacks only call the panel's :class:`~app.controls.LabControls` (which submits commands or sets plain
flags, after checking that this browser may) or write a :class:`~app.controls.ViewState`. When the
simulation changes a state itself (a reset, a rejected controller) ``sync_state`` writes it back;
callbacks ignore those server-side writes (``event.client`` is None), so a sync never turns into a
command. A control this browser may not use is disabled (and viser's guard drops forged updates to it).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import TypeVar

import viser

from khepera_lab.model.scenario import FormationShape
from khepera_lab.sim.frame import Frame
from khepera_lab.sim.interaction import CONTROLLER_CHOICES, controller_label

from .controls import LabControls, ViewState, show_value
from .fault_panel import FaultPanel

CONTROLLER_LABELS = tuple(CONTROLLER_CHOICES)
FORMATION_SHAPES: tuple[FormationShape, ...] = ("wedge", "line", "column", "diamond", "circle")
SPACING_RANGE = (0.2, 1.5)
SPEED_RANGE = (0.1, 10.0)
TEACHER_ACTIONS = ("Push", "Push current", "Reset all", "Pause all")
"""The teacher's buttons for every sandbox: push the class's layout (robots at their start) or its state
as it is now, reset or pause them all."""
NO_OBSTACLE = "(none)"
CHARTS = ("Distance", "Wheels", "Rewards", "None")
"""The charts a browser can show; "None" shows none and is sent nothing (viser does not tell the server
that a folder was folded, so folding "Live plots" alone still receives the chart)."""
# Notifications go to the lower left, where they hide neither the panel's first controls (viser shows
# "Software WebGL rendering detected" top left on machines without a GPU) nor the arena.
NOTIFICATION_STYLE = "<style>.mantine-Notifications-root{top:auto!important;bottom:1em!important}</style>"
VIEW_TOGGLES: dict[str, tuple[str, str | None]] = {
    "click_places_target": ("Click floor sets target", "click anywhere on the floor to move the goal"),
    "trails": ("Trails and time marks", None),
    "slots": ("Formation slots", None),
    "links": ("Radio links", None),
    "ir_rays": ("IR rays", None),
    "surface": ("Control surface beside arena", None),
}
"""The checkboxes that switch a :class:`~app.controls.ViewState` field: field -> (label, hint). Each
starts at the field's default, writes the field, is synced from it and is read-only where the world is."""

H = TypeVar("H", bound=viser.GuiInputHandle)


def from_browser(event: viser.GuiEvent) -> bool:
    """Whether an update came from a browser (not from the server's own write of the value)."""
    return event.client is not None


def _clear_trails(view: ViewState) -> None:
    view.trail_clears += 1


class Panels:
    """Builds one browser's panel, turns its events into LabControls calls, and shows what frames say.

    Each control is written once, with its callback right below it. Callbacks are coroutines, so viser
    runs them on its loop right after it sets the value (a thread-pool callback would read
    ``handle.value`` after a redraw may have written it back); only the download and the upload, which
    build or parse files, run on viser's thread pool.
    """

    def __init__(
        self,
        gui: viser.GuiApi,
        controls: LabControls,
        scenario_choices: list[str],
        initial_choice: str,
        *,
        speed: float = 1.0,
        classroom: bool = False,
        teacher: bool = False,
    ) -> None:
        self.gui = gui
        self.controls = controls
        self.classroom = classroom
        self.teacher = teacher
        self.editable = True
        self.view_toggles: dict[str, viser.GuiCheckboxHandle] = {}
        """The View checkboxes by ViewState field (see :data:`VIEW_TOGGLES`)."""
        self._world_controls: list[viser.GuiInputHandle] = []
        self._obstacle_names: tuple[str, ...] = ()
        self._boxes: dict[str, float] = {}
        self._names: tuple[str, ...] = ()
        self._playing: bool | None = None
        self.config_label: Callable[[object], str | None] = lambda config: None
        """The dropdown label of a controller config that is not a named set's (a policy kept from a
        live training), or None."""
        gui.set_panel_label("khepera-lab · Khepera IV formation lab")
        gui.add_html(NOTIFICATION_STYLE)

        with gui.add_folder("Simulation"):
            self.where = gui.add_markdown("")
            self.scenario = self._world_control(
                gui.add_dropdown("Scenario", tuple(scenario_choices), initial_value=initial_choice)
            )

            @self.scenario.on_update
            async def _(event: viser.GuiEvent) -> None:
                if from_browser(event):
                    controls.load_scenario(self.scenario.value, event.client)

            self.play_pause = self._world_control(
                gui.add_button("Pause", color="green", hint="the run is playing; click to pause")
            )

            @self.play_pause.on_click
            async def _(event: viser.GuiEvent) -> None:
                if self._playing:
                    controls.pause()
                else:
                    controls.play()

            self.step_reset = self._world_control(gui.add_button_group("Run", ("Step", "Reset")))

            @self.step_reset.on_click
            async def _(event: viser.GuiEvent) -> None:
                if self.step_reset.value == "Step":
                    controls.request_step()
                else:
                    controls.reset()

            self.speed = self._world_control(
                gui.add_slider(
                    "Speed ×", min=SPEED_RANGE[0], max=SPEED_RANGE[1], step=0.1, initial_value=float(speed)
                )
            )

            @self.speed.on_update
            async def _(event: viser.GuiEvent) -> None:
                if from_browser(event):
                    controls.set_speed(float(self.speed.value))

            self.status = gui.add_markdown("starting…")

        self.sandbox_button: viser.GuiButtonHandle | None = None
        self.teacher_buttons: viser.GuiButtonGroupHandle | None = None
        self.class_folder: viser.GuiFolderHandle | None = None
        if classroom:
            self.class_folder = gui.add_folder("Classroom")
            with self.class_folder:
                if teacher:
                    self._add_teacher_buttons()
                else:
                    self.sandbox_button = button = gui.add_button("My sandbox", color="blue")

                    @button.on_click
                    async def _(event: viser.GuiEvent) -> None:
                        controls.toggle_sandbox(event.client)

        self.plots_folder = gui.add_folder("Live plots")
        with self.plots_folder:
            gui.add_markdown("Paper Fig. 9-13, 16-17: the last 30 s of simulated time.")
            self.chart_choice = gui.add_button_group("Chart", CHARTS)

            @self.chart_choice.on_click
            async def _(event: viser.GuiEvent) -> None:
                controls.show_chart(self.chart_choice.value)

        self.control_folders: list[viser.GuiFolderHandle] = []
        """Folders that hold only world controls: a read-only panel hides them whole."""
        with self._control_folder("Formation control"):
            self.cooperative = self._world_control(
                gui.add_checkbox(
                    "Cooperative", initial_value=False, hint="the leader slows down for the followers (eq. 6)"
                )
            )

            @self.cooperative.on_update
            async def _(event: viser.GuiEvent) -> None:
                if from_browser(event):
                    controls.set_cooperative(bool(self.cooperative.value), event.client)

            self.leader_controller = self._world_control(
                gui.add_dropdown("Leader", CONTROLLER_LABELS, initial_value="Villela")
            )

            @self.leader_controller.on_update
            async def _(event: viser.GuiEvent) -> None:
                if from_browser(event):
                    controls.set_controller("leader", self.leader_controller.value, event.client)

            self.follower_controller = self._world_control(
                gui.add_dropdown("Followers", CONTROLLER_LABELS, initial_value="Villela")
            )

            @self.follower_controller.on_update
            async def _(event: viser.GuiEvent) -> None:
                if from_browser(event):
                    controls.set_controller("followers", self.follower_controller.value, event.client)

            self.avoidance = self._world_control(
                gui.add_checkbox(
                    "Braitenberg", initial_value=True, hint="IR obstacle avoidance after the position controller"
                )
            )

            @self.avoidance.on_update
            async def _(event: viser.GuiEvent) -> None:
                if from_browser(event):
                    controls.set_avoidance(bool(self.avoidance.value), event.client)

            # Shape and spacing are one command: either control sends both values.
            self.formation_shape = self._world_control(
                gui.add_dropdown("Shape", FORMATION_SHAPES, initial_value="wedge")
            )
            self.formation_spacing = self._world_control(
                gui.add_slider(
                    "Spacing (m)", min=SPACING_RANGE[0], max=SPACING_RANGE[1], step=0.05, initial_value=0.5
                )
            )

            @self.formation_shape.on_update
            @self.formation_spacing.on_update
            async def _(event: viser.GuiEvent) -> None:
                if from_browser(event):
                    shape, spacing = self.formation_shape.value, float(self.formation_spacing.value)
                    controls.set_formation(shape, spacing, event.client)

        with self._control_folder("Target & obstacles", expand_by_default=False):
            self._view_toggle("click_places_target")
            self.add_obstacle = self._world_control(gui.add_button_group("Add obstacle", ("Box", "Cylinder")))

            @self.add_obstacle.on_click
            async def _(event: viser.GuiEvent) -> None:
                controls.add_obstacle("box" if self.add_obstacle.value == "Box" else "cylinder", event.client)

            self.obstacle_choice = self._world_control(
                gui.add_dropdown("Obstacle", (NO_OBSTACLE,), initial_value=NO_OBSTACLE)
            )

            @self.obstacle_choice.on_update
            async def _(event: viser.GuiEvent) -> None:
                self._show_obstacle_choice()

            # Enabled by the obstacle chosen (see _show_obstacle_choice), not by set_place alone.
            self.obstacle_angle = gui.add_slider(
                "Box angle (°)", min=-180, max=180, step=5, initial_value=0, disabled=True
            )

            @self.obstacle_angle.on_update
            async def _(event: viser.GuiEvent) -> None:
                name = self.obstacle_choice.value
                if from_browser(event) and name in self._boxes:
                    controls.turn_obstacle(name, float(self.obstacle_angle.value), event.client)

            self.remove_obstacle = gui.add_button("Remove obstacle", color="red", disabled=True)

            @self.remove_obstacle.on_click
            async def _(event: viser.GuiEvent) -> None:
                if self.obstacle_choice.value != NO_OBSTACLE:
                    controls.remove_obstacle(self.obstacle_choice.value, event.client)

        self.faults = FaultPanel(gui, controls)
        for handle in (*self.faults.inputs, self.faults.robot_fault):
            self._world_control(handle)

        with gui.add_folder("Metrics"):
            self.metrics = gui.add_markdown("")

        with self._control_folder("View", expand_by_default=False):
            self._view_toggle("trails")
            self.clear_trails = self._world_control(gui.add_button("Clear trails"))

            @self.clear_trails.on_click
            async def _(event: viser.GuiEvent) -> None:
                controls.change_view(_clear_trails, event.client)

            for field in ("slots", "links", "ir_rays", "surface"):
                self._view_toggle(field)
            self.surface_robot = self._world_control(
                gui.add_dropdown("Surface of", ("leader",), initial_value="leader")
            )

            @self.surface_robot.on_update
            async def _(event: viser.GuiEvent) -> None:
                robot = self.surface_robot.value
                controls.change_view(lambda view: setattr(view, "surface_robot", robot), event.client)

            self.surface_note = gui.add_markdown("")

        with gui.add_folder("Save and load", expand_by_default=False):
            self.downloads = gui.add_button_group("Download", ("Run (CSV + metrics)", "Layout (YAML)"))

            @self.downloads.on_click
            def _(event: viser.GuiEvent) -> None:
                controls.download("run" if self.downloads.value.startswith("Run") else "layout", event.client)

            self.upload = self._world_control(
                gui.add_upload_button("Load a scenario (YAML)", mime_type=".yaml,.yml,.json")
            )

            @self.upload.on_upload
            def _(event: viser.GuiEvent) -> None:
                file = self.upload.value
                controls.upload_scenario(file.name, file.content, event.client)

            self.upload_note = gui.add_markdown("")

    # ------------------------------------------------------------------------- building
    def _world_control(self, handle: H) -> H:
        """Mark ``handle`` as a control that changes the world: a read-only panel hides it (and disables
        it where viser can, so that the guard refuses a forged update before the action's own check)."""
        self._world_controls.append(handle)
        return handle

    def _control_folder(self, label: str, *, expand_by_default: bool = True) -> viser.GuiFolderHandle:
        folder = self.gui.add_folder(label, expand_by_default=expand_by_default)
        self.control_folders.append(folder)
        return folder

    def _view_toggle(self, field: str) -> viser.GuiCheckboxHandle:
        """The checkbox of :data:`VIEW_TOGGLES` ``field``, at its default, writing the world's view."""
        label, hint = VIEW_TOGGLES[field]
        handle = self._world_control(
            self.gui.add_checkbox(label, initial_value=getattr(ViewState(), field), hint=hint)
        )
        self.view_toggles[field] = handle
        controls = self.controls

        @handle.on_update
        async def _(event: viser.GuiEvent) -> None:
            value = bool(handle.value)
            controls.change_view(lambda view: setattr(view, field, value), event.client)

        return handle

    def _add_teacher_buttons(self) -> None:
        buttons = self.gui.add_button_group("All sandboxes", TEACHER_ACTIONS)
        self.teacher_buttons = buttons
        controls = self.controls

        @buttons.on_click
        async def _(event: viser.GuiEvent) -> None:
            controls.teacher_action(buttons.value, event.client)

    def add_teacher_tools(self) -> None:
        """Turn a student's panel into the teacher's (the token arrived after the panel was built)."""
        self.teacher = True
        if self.sandbox_button is not None:
            self.sandbox_button.visible = False
        if self.teacher_buttons is None and self.class_folder is not None:
            with self.class_folder:
                self._add_teacher_buttons()

    # ---------------------------------------------------------------- permissions and place
    def set_place(self, markdown: str, *, editable: bool, in_sandbox: bool) -> None:
        """Say which world this panel shows; enable or disable what changes it (the view too: it is the
        world's, drawn for everyone who looks at it)."""
        self.where.content = markdown
        self.editable = editable
        # A student sees what a student can use: the world's controls are hidden, not greyed out.
        for handle in self._world_controls:
            if not isinstance(handle, viser.GuiButtonGroupHandle):  # viser cannot disable a button group
                handle.disabled = not editable
            handle.visible = editable
        for folder in self.control_folders:
            folder.visible = editable
        self._show_obstacle_choice()
        if self.sandbox_button is not None:
            self.sandbox_button.label = "Back to the class" if in_sandbox else "My sandbox"

    def sync_view(self, view: ViewState) -> None:
        """The View checkboxes as the world's view has them (someone else may have changed them)."""
        for field, handle in self.view_toggles.items():
            value = getattr(view, field)
            if handle.value != value:
                handle.value = value
        if view.surface_robot in self.surface_robot.options and self.surface_robot.value != view.surface_robot:
            self.surface_robot.value = view.surface_robot

    def _show_obstacle_choice(self) -> None:
        name = self.obstacle_choice.value
        self.remove_obstacle.disabled = not self.editable or name == NO_OBSTACLE
        box = name in self._boxes
        self.obstacle_angle.disabled = not self.editable or not box
        if box:
            self.obstacle_angle.value = float(round(self._boxes[name]))

    # -------------------------------------------------------------------------------- sync
    def on_new_run(self, frame: Frame, *, with_state: bool = True) -> None:
        """Bring every control to the state of a freshly (re)started simulation (``with_state=False``
        leaves cooperative, Braitenberg and the controllers alone: an edit is still on its way)."""
        if with_state:
            self.sync_state(frame)
        formation = frame.formation
        self.formation_shape.value = formation.shape or self.formation_shape.value
        low, high = SPACING_RANGE
        self.formation_spacing.value = float(min(high, max(low, formation.spacing)))
        if frame.scenario.name in self.scenario.options:
            self.scenario.value = frame.scenario.name
        if frame.names != self._names:
            self._names = frame.names
            self.surface_robot.options = frame.names
            self.surface_robot.value = frame.names[0]
            self.faults.set_robots(frame.names)
        self.sync_obstacles(frame)

    def sync_state(self, frame: Frame) -> None:
        """Cooperative, Braitenberg and controller choices as the simulation has them, sent to the
        browser even where the server's copy already holds them (the browser may show its own click)."""
        show_value(self.cooperative, frame.cooperative)
        show_value(self.avoidance, frame.avoidance_enabled)
        leader = self._controller_label(frame, 0)
        if leader is not None:
            show_value(self.leader_controller, leader)
        if frame.robot_count > 1:
            follower = self._controller_label(frame, 1)
            if follower is not None:
                show_value(self.follower_controller, follower)
        self.faults.sync(frame.faults)

    def _controller_label(self, frame: Frame, index: int) -> str | None:
        label = self.config_label(frame.controller_configs[index])
        return label if label is not None else controller_label(frame.controllers[index])

    def set_extra_controllers(self, labels: tuple[str, ...]) -> None:
        """Offer these controllers (policies kept from live trainings) after Villela and DDPG."""
        options = (*CONTROLLER_LABELS, *labels)
        for dropdown in (self.leader_controller, self.follower_controller):
            if tuple(dropdown.options) != options:
                current = dropdown.value
                dropdown.options = options
                if current in options and dropdown.value != current:
                    dropdown.value = current

    def sync_obstacles(self, frame: Frame) -> None:
        self._boxes = {o.name: math.degrees(o.angle) for o in frame.obstacles if o.kind == "box"}
        names = tuple(o.name for o in frame.obstacles)
        if names != self._obstacle_names:
            self._obstacle_names = names
            options = (NO_OBSTACLE, *names)
            current = self.obstacle_choice.value
            self.obstacle_choice.options = options
            self.obstacle_choice.value = current if current in options else NO_OBSTACLE
        self._show_obstacle_choice()

    def show_run_state(self, playing: bool) -> None:
        """The Play/Pause button says what a click does; its colour what the run is doing."""
        if playing == self._playing:
            return
        self._playing = playing
        self.play_pause.label = "Pause" if playing else "Play"
        self.play_pause.color = "green" if playing else "orange"
        self.play_pause.hint = "the run is playing; click to pause" if playing else "paused; click to play"

    def show_status(self, markdown: str) -> None:
        self.status.content = markdown

    def show_metrics(self, markdown: str) -> None:
        self.metrics.content = markdown

    def show_surface_note(self, text: str) -> None:
        self.surface_note.content = text


def status_text(
    frame: Frame, *, paused: bool, achieved_rtf: float, speed: float, behind: bool, editable: bool = True
) -> str:
    """The panel's status line: time, achieved vs requested speed, arrival, stopped robots. On a
    read-only panel (a student watching the class) a pause is the teacher's. No media-control glyphs:
    Debian's Chromium has no font with "⏸" and drew a missing-glyph box."""
    if paused:
        pace = "**paused** (Play to run)" if editable else "**paused by the teacher**"
    else:
        shown = max(0.0, achieved_rtf)
        pace = f"**playing**, real time × {shown:.2f} (asked × {speed:.1f})"
        if behind:
            pace += " — **falling behind**"
    arrived = "leader arrived" if frame.arrived else f"leader d = {frame.distance_error[0]:.3f} m"
    stopped = sum(f is not None for f in frame.controller_failures)
    stopped_text = f" · **{stopped} robot(s) stopped**" if stopped else ""
    mode = "cooperative" if frame.cooperative else "non-cooperative"
    return f"t = {frame.time:.1f} s · {pace}  \n{mode} · {arrived} · d_s = {frame.d_s:.3f} m{stopped_text}"

