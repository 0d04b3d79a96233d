"""The GUI panels: scenario, run controls, formation control, obstacles, view, plots, metrics, surface.

Every control is created on the GUI it is given (the server's, so its state is shared by every connected
browser: the projector and the students' laptops see the same switches). Callbacks run in viser's
thread pool: they only call a :class:`~app.controls.LabControls` (which enqueues commands or sets plain
flags) or write the :class:`~app.controls.ViewState`. When the simulation changes a state itself (a
reset, a rejected controller), ``sync_state`` writes it back to the controls; callbacks ignore those
server-side writes (``event.client`` is None), so a sync never turns into a command.
"""

from __future__ import annotations

import viser

from khepera_lab.frame import Frame
from khepera_lab.interaction import CONTROLLER_CHOICES, controller_label
from khepera_lab.scenario import FormationShape

from .controls import LabControls, ViewState

CONTROLLER_LABELS = tuple(CONTROLLER_CHOICES)
FORMATION_SHAPES: tuple[FormationShape, ...] = ("wedge", "line", "column", "diamond", "circle")
SPACING_RANGE = (0.2, 1.5)


class Panels:
    """Builds the control panel, turns its events into LabControls calls, and shows what frames say."""

    def __init__(
        self,
        gui: viser.GuiApi,
        controls: LabControls,
        view: ViewState,
        scenario_choices: list[str],
        initial_choice: str,
        *,
        speed: float = 1.0,
    ) -> None:
        self.controls = controls
        self.view = view
        gui.set_panel_label("khepera-lab · Khepera IV formation lab")

        with gui.add_folder("Simulation"):
            self.scenario = gui.add_dropdown(
                "Scenario", tuple(scenario_choices), initial_value=initial_choice
            )
            self.run_buttons = gui.add_button_group("Run", ("Play", "Pause", "Step", "Reset"))
            self.speed = gui.add_slider(
                "Speed ×", min=0.1, max=10.0, step=0.1, initial_value=float(speed)
            )
            self.status = gui.add_markdown("starting…")

        with gui.add_folder("Formation control"):
            self.cooperative = gui.add_checkbox(
                "Cooperative", initial_value=False, hint="the leader slows down for the followers (eq. 6)"
            )
            self.leader_controller = gui.add_dropdown("Leader", CONTROLLER_LABELS, initial_value="Villela")
            self.follower_controller = gui.add_dropdown(
                "Followers", CONTROLLER_LABELS, initial_value="Villela"
            )
            self.avoidance = gui.add_checkbox(
                "Braitenberg", initial_value=True, hint="IR obstacle avoidance after the position controller"
            )
            self.formation_shape = gui.add_dropdown("Shape", FORMATION_SHAPES, initial_value="wedge")
            self.formation_spacing = gui.add_slider(
                "Spacing (m)", min=SPACING_RANGE[0], max=SPACING_RANGE[1], step=0.05, initial_value=0.5
            )

        with gui.add_folder("Target & obstacles"):
            self.click_places_target = gui.add_checkbox(
                "Click floor sets target",
                initial_value=True,
                hint="click anywhere on the floor to move the goal",
            )
            self.add_obstacle = gui.add_button_group("Add obstacle", ("Box", "Cylinder"))
            self.obstacle_choice = gui.add_dropdown("Obstacle", ("(none)",), initial_value="(none)")
            self.remove_obstacle = gui.add_button("Remove obstacle", color="red")

        with gui.add_folder("View"):
            self.show_trails = gui.add_checkbox("Trails and time marks", initial_value=True)
            self.clear_trails = gui.add_button("Clear trails")
            self.show_slots = gui.add_checkbox("Formation slots", initial_value=True)
            self.show_ir = gui.add_checkbox("IR rays", initial_value=False)

        # LivePlots (re)builds its charts inside this folder after every reset.
        self.plots_folder = gui.add_folder("Live plots")
        with self.plots_folder:
            gui.add_markdown("Paper Fig. 9-13, 16-17: the last 60 s of simulated time.")

        with gui.add_folder("Metrics"):
            self.metrics = gui.add_markdown("")

        with gui.add_folder("Control surface", expand_by_default=True):
            self.show_surface = gui.add_checkbox("Show beside arena", initial_value=True)
            self.surface_robot = gui.add_dropdown("Robot", ("leader",), initial_value="leader")
            self.surface_note = gui.add_markdown("")

        self._wire()
        self._obstacle_names: tuple[str, ...] = ()
        self._names: tuple[str, ...] = ()

    # ---------------------------------------------------------------------------- callbacks
    def _wire(self) -> None:
        controls = self.controls
        view = self.view

        @self.scenario.on_update
        def _(event: viser.GuiEvent) -> None:
            if event.client is not None:
                controls.load_scenario(self.scenario.value, event.client)

        @self.run_buttons.on_click
        def _(event: viser.GuiEvent) -> None:
            choice = self.run_buttons.value
            if choice == "Play":
                controls.play()
            elif choice == "Pause":
                controls.pause()
            elif choice == "Step":
                controls.request_step()
            elif choice == "Reset":
                controls.reset()

        @self.speed.on_update
        def _(event: viser.GuiEvent) -> None:
            if event.client is not None:
                controls.set_speed(float(self.speed.value))

        @self.cooperative.on_update
        def _(event: viser.GuiEvent) -> None:
            if event.client is not None:
                controls.set_cooperative(bool(self.cooperative.value), event.client)

        @self.leader_controller.on_update
        def _(event: viser.GuiEvent) -> None:
            if event.client is not None:
                controls.set_controller("leader", self.leader_controller.value, event.client)

        @self.follower_controller.on_update
        def _(event: viser.GuiEvent) -> None:
            if event.client is not None:
                controls.set_controller("followers", self.follower_controller.value, event.client)

        @self.avoidance.on_update
        def _(event: viser.GuiEvent) -> None:
            if event.client is not None:
                controls.set_avoidance(bool(self.avoidance.value), event.client)

        @self.formation_shape.on_update
        def _(event: viser.GuiEvent) -> None:
            if event.client is not None:
                controls.set_formation(
                    self.formation_shape.value, float(self.formation_spacing.value), event.client
                )

        @self.formation_spacing.on_update
        def _(event: viser.GuiEvent) -> None:
            if event.client is not None:
                controls.set_formation(
                    self.formation_shape.value, float(self.formation_spacing.value), event.client
                )

        @self.add_obstacle.on_click
        def _(event: viser.GuiEvent) -> None:
            controls.add_obstacle("box" if self.add_obstacle.value == "Box" else "cylinder", event.client)

        @self.remove_obstacle.on_click
        def _(event: viser.GuiEvent) -> None:
            if self.obstacle_choice.value != "(none)":
                controls.remove_obstacle(self.obstacle_choice.value, event.client)

        @self.click_places_target.on_update
        def _(event: viser.GuiEvent) -> None:
            view.click_places_target = bool(self.click_places_target.value)

        @self.show_trails.on_update
        def _(event: viser.GuiEvent) -> None:
            view.trails = bool(self.show_trails.value)

        @self.clear_trails.on_click
        def _(event: viser.GuiEvent) -> None:
            view.trail_clears += 1

        @self.show_slots.on_update
        def _(event: viser.GuiEvent) -> None:
            view.slots = bool(self.show_slots.value)

        @self.show_ir.on_update
        def _(event: viser.GuiEvent) -> None:
            view.ir_rays = bool(self.show_ir.value)

        @self.show_surface.on_update
        def _(event: viser.GuiEvent) -> None:
            view.surface = bool(self.show_surface.value)

        @self.surface_robot.on_update
        def _(event: viser.GuiEvent) -> None:
            view.surface_robot = self.surface_robot.value

    # -------------------------------------------------------------------------------- sync
    def on_new_scenario(self, frame: Frame) -> None:
        """Bring every control to the state of a freshly (re)started simulation."""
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
        self.view.surface_robot = frame.names[0]
        self.sync_obstacles(frame)

    def sync_state(self, frame: Frame) -> None:
        """Cooperative, Braitenberg and controller choices as the simulation has them."""
        self.cooperative.value = frame.cooperative
        self.avoidance.value = frame.avoidance_enabled
        leader = controller_label(frame.controllers[0])
        if leader is not None:
            self.leader_controller.value = leader
        if frame.robot_count > 1:
            follower = controller_label(frame.controllers[1])
            if follower is not None:
                self.follower_controller.value = follower

    def sync_obstacles(self, frame: Frame) -> None:
        names = tuple(o.name for o in frame.obstacles)
        if names == self._obstacle_names:
            return
        self._obstacle_names = names
        options = names or ("(none)",)
        current = self.obstacle_choice.value
        self.obstacle_choice.options = options
        self.obstacle_choice.value = current if current in options else options[-1]

    # ----------------------------------------------------------------------------- showing
    def show_status(self, markdown: str) -> None:
        self.status.content = markdown

    def show_metrics(self, markdown: str) -> None:
        self.metrics.content = markdown

    def show_surface_note(self, text: str) -> None:
        self.surface_note.content = text


def status_text(frame: Frame, *, paused: bool, achieved_rtf: float, speed: float, behind: bool) -> str:
    """The panel's status line: time, achieved vs requested speed, arrival, stopped robots."""
    if paused:
        pace = "**paused**"
    else:
        pace = f"real time × {achieved_rtf:.2f} (asked × {speed:.1f})"
        if behind:
            pace += " — **falling behind**"
    arrived = "leader arrived" if frame.arrived else f"leader d = {frame.distance_error[0]:.3f} m"
    stopped = sum(f is not None for f in frame.controller_failures)
    stopped_text = f" · **{stopped} robot(s) stopped**" if stopped else ""
    mode = "cooperative" if frame.cooperative else "non-cooperative"
    return f"t = {frame.time:.1f} s · {pace}  \n{mode} · {arrived} · d_s = {frame.d_s:.3f} m{stopped_text}"
