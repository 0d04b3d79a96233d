"""The Faults folder of a browser's panel: the leader ↔ follower radio, the IR sensors, a robot that fails.

Its controls call :meth:`~app.controls.LabControls.set_faults` with every value the folder shows (a
:class:`~app.controls.FaultSettings`) and :meth:`~app.controls.LabControls.robot_fault` for the robot
buttons; :meth:`FaultPanel.sync` puts the faults in force back on them, and :func:`radio_text` says how
old each follower's last message is.
"""

from __future__ import annotations

from typing import TypeVar

import viser

from khepera_lab.model.scenario import FaultsConfig
from khepera_lab.sim.frame import Frame

from .controls import FaultSettings, LabControls, show_value

ROBOT_FAULTS = ("Stop motors", "Wear wheel", "Kidnap", "Repair")
LATENCY_MAX = 40

H = TypeVar("H", bound=viser.GuiInputHandle)


class FaultPanel:
    """Builds the Faults folder on ``gui`` and wires it to ``controls`` (each control with its callback)."""

    def __init__(self, gui: viser.GuiApi, controls: LabControls) -> None:
        self.controls = controls
        with gui.add_folder("Faults", expand_by_default=False):
            gui.add_markdown("The leader ↔ follower radio (paper §3) and the IR sensors; a robot that fails.")
            self.packet_loss = self._setting(
                gui.add_slider(
                    "Packet loss", min=0.0, max=1.0, step=0.05, initial_value=0.0, hint="chance a message is lost"
                )
            )
            self.latency = self._setting(
                gui.add_slider(
                    "Latency (periods)", min=0, max=LATENCY_MAX, step=1, initial_value=0, hint="control periods late"
                )
            )
            self.blackout = self._setting(
                gui.add_checkbox("Radio blackout", initial_value=False, hint="no message gets through")
            )
            self.ir_table_noise = self._setting(
                gui.add_checkbox(
                    "IR noise (Webots table)", initial_value=False, hint="distance-dependent Gaussian noise"
                )
            )
            self.ir_dropout = self._setting(
                gui.add_slider(
                    "IR dropout", min=0.0, max=1.0, step=0.05, initial_value=0.0, hint="chance a sensor reads nothing"
                )
            )
            self.fault_robot = gui.add_dropdown("Robot", ("leader",), initial_value="leader")
            self.robot_fault = gui.add_button_group("Make it", ROBOT_FAULTS)

            @self.robot_fault.on_click
            async def _(event: viser.GuiEvent) -> None:
                controls.robot_fault(self.fault_robot.value, self.robot_fault.value, event.client)

            self.radio_status = gui.add_markdown("")
        self.inputs: tuple[viser.GuiInputHandle, ...] = (
            self.packet_loss,
            self.latency,
            self.blackout,
            self.ir_table_noise,
            self.ir_dropout,
            self.fault_robot,
        )
        """The inputs a read-only panel disables (the robot buttons, a button group, are hidden)."""

    def _setting(self, handle: H) -> H:
        """A radio or IR control: a browser's change sends every value the folder shows (a sync from the
        server, ``event.client`` None, sends nothing)."""
        controls = self.controls

        @handle.on_update
        async def _(event: viser.GuiEvent) -> None:
            if event.client is not None:
                controls.set_faults(self.settings(), event.client)

        return handle

    def set_robots(self, names: tuple[str, ...]) -> None:
        """The robots a fault can be given to (the last follower chosen)."""
        self.fault_robot.options = names
        self.fault_robot.value = names[-1]

    def sync(self, faults: FaultsConfig) -> None:
        """Show the faults in force (sent to the browser even where the server's copy already holds them)."""
        show = show_value
        show(self.packet_loss, float(faults.packet_loss))
        show(self.latency, int(min(faults.latency_steps, LATENCY_MAX)))
        show(self.blackout, faults.blackout is not None)
        show(self.ir_table_noise, faults.ir_table_noise)
        show(self.ir_dropout, float(faults.ir_dropout))

    def settings(self) -> FaultSettings:
        """What the controls show now."""
        return FaultSettings(
            packet_loss=float(self.packet_loss.value),
            latency_steps=int(self.latency.value),
            blackout=bool(self.blackout.value),
            ir_table_noise=bool(self.ir_table_noise.value),
            ir_dropout=float(self.ir_dropout.value),
        )

    def show_radio(self, markdown: str) -> None:
        if self.radio_status.content != markdown:
            self.radio_status.content = markdown


def radio_text(frame: Frame, max_rows: int = 12) -> str:
    """The Faults panel's radio line: how old each follower's last message is, who is out of d_s, and
    which robots have failed. Empty for a world without followers or faults."""
    if frame.robot_count < 2:
        return ""
    faults = frame.faults
    radio = []
    if faults.packet_loss > 0:
        radio.append(f"loss {faults.packet_loss:.0%}")
    if faults.latency_steps:
        radio.append(f"latency {faults.latency_steps * frame.control_period:.2f} s")
    if faults.blackout is not None and faults.blackout[0] <= frame.time <= faults.blackout[1]:
        radio.append("**blackout**")
    lines = [f"radio: {', '.join(radio) if radio else 'perfect'}"]
    for i in range(1, min(frame.robot_count, max_rows + 1)):
        age = frame.link_age[i]
        state = "**out of d_s**" if frame.dropped[i] else ("stale" if age > frame.control_period * 1.5 else "fresh")
        fault = frame.robot_faults[i]
        lines.append(f"{frame.names[i]}: last heard {age:.1f} s ago ({state})" + (f" · {fault}" if fault else ""))
    if frame.robot_faults[0]:
        lines.append(f"{frame.names[0]}: {frame.robot_faults[0]}")
    return "  \n".join(lines)
