"""The seam between a panel and the lab: what a control can ask for, and what the viewer wants shown.

:class:`~app.panels.Panels` builds one browser's GUI and calls a :class:`LabControls` (the browser's
:class:`~app.session.Session` implements it); it never reaches into the lab, the server or the
simulation. :class:`ViewState` holds a world's display choices, written by GUI callbacks and read by the
drawing step.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import viser

from khepera_lab.sim.frame import Frame

from . import _viser

Client = viser.ClientHandle | None
"""The browser a request comes from (None: the server itself); errors are shown to it."""


class LabControls(Protocol):
    """Everything a panel can ask for; each call only queues a command, sets a flag or posts work."""

    def view(self) -> ViewState: ...

    def change_view(self, change: Callable[[ViewState], None], client: Client = None) -> None: ...

    def toggle_sandbox(self, client: Client = None) -> None: ...

    def teacher_action(self, action: str, client: Client = None) -> None: ...

    def show_chart(self, chart: str) -> None: ...

    def turn_obstacle(self, name: str, degrees: float, client: Client = None) -> None: ...

    def download(self, what: str, client: Client = None) -> None: ...

    def upload_scenario(self, name: str, content: bytes, client: Client = None) -> None: ...

    def play(self) -> None: ...

    def pause(self) -> None: ...

    def request_step(self) -> None: ...

    def reset(self) -> None: ...

    def set_speed(self, speed: float) -> None: ...

    def load_scenario(self, name: str, client: Client = None) -> None: ...

    def set_cooperative(self, cooperative: bool, client: Client = None) -> None: ...

    def set_avoidance(self, enabled: bool, client: Client = None) -> None: ...

    def set_controller(self, role: str, label: str, client: Client = None) -> None: ...

    def set_formation(self, shape: str, spacing: float, client: Client = None) -> None: ...

    def add_obstacle(self, kind: str, client: Client = None) -> None: ...

    def remove_obstacle(self, name: str, client: Client = None) -> None: ...

    def set_faults(self, settings: FaultSettings, client: Client = None) -> None: ...

    def robot_fault(self, robot: str, action: str, client: Client = None) -> None: ...


class Viewer(Protocol):
    """A browser looking at a world (a :class:`~app.session.Session`): what a LabWorld calls on it."""

    client: viser.ClientHandle

    @property
    def drawn(self) -> bool:
        """Whether its panel has been set from this world since it started looking at it."""
        ...

    def book(self, frame: Frame, previous: Frame | None, *, new_run: bool) -> None: ...

    def draw(self, frame: Frame, *, slow: bool) -> None: ...

    def fit_camera(self) -> None:
        """Frame the world (and its control surfaces when shown) in this browser's window again."""
        ...


@dataclass(frozen=True)
class FaultSettings:
    """What the Faults panel sets: the radio and the IR sensors (stuck sensors stay as they are)."""

    packet_loss: float = 0.0
    latency_steps: int = 0
    blackout: bool = False
    ir_table_noise: bool = False
    ir_dropout: float = 0.0


@dataclass
class ViewState:
    """What the viewer wants shown. Plain attributes, each written whole by one GUI callback."""

    trails: bool = True
    slots: bool = True
    ir_rays: bool = False
    surface: bool = True
    surface_robot: str | None = None
    """The robot whose control surface and (e, d) path are shown (None: the leader)."""
    click_places_target: bool = True
    links: bool = True
    """Draw a radio link from the leader to each follower (it fades while the link is stale)."""
    kidnap_robot: str | None = None
    """The robot the next click on the floor moves there ("Kidnap" in the Faults panel)."""
    trail_clears: int = 0
    """Bumped by "Clear trails"; the render step clears when it sees a new value."""


def show_value(handle: viser.GuiInputHandle, value: object) -> None:
    """Set a control's value and make sure its browser is told, changed or not: viser's setter sends
    nothing when the server's copy already equals ``value``, but the browser may show something else
    (its own click, still on its way or refused)."""
    if handle.value != value:
        handle.value = value
    else:
        _viser.resend_value(handle, value)
