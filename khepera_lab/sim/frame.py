"""The Frame: the immutable snapshot a Simulation hands out every control step, and its typed Events.

A Frame is the contract between the simulation and everything downstream: the recorder, the metrics,
the report, the environments and the browser lab read Frames and nothing else of a running Simulation.
So it carries, besides the per-robot arrays, what a reader needs to interpret them: the (immutable)
scenario the run started from, the formation as it is now, and each robot's controller config.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from khepera_lab.model.scenario import (
    BoxObstacle,
    ControllerConfig,
    CylinderObstacle,
    FaultsConfig,
    FormationShape,
    Scenario,
    Slot,
)
from khepera_lab.sim.formation import FormationErrors

EventKind = Literal[
    "reset", "rejected", "robot_stopped", "fault", "follower_dropped", "follower_back", "fallback_on", "fallback_off"
]


@dataclass(frozen=True)
class Event:
    """Something that happened between two frames.

    * ``reset``: the simulation started over (``message`` names the scenario);
    * ``rejected``: a command could not be applied (``command`` is its class name);
    * ``robot_stopped``: a controller raised or returned non-finite wheel speeds (``robot`` names it);
    * ``follower_dropped``/``follower_back``: the leader's d_s left a follower out, or took it back;
    * ``fallback_on``/``fallback_off``: a stuck robot was handed to the liveness fallback, or back to its
      controller (``FallbackConfig``).
    """

    kind: EventKind
    message: str
    command: str | None = None
    robot: str | None = None

    def __str__(self) -> str:
        return self.message


@dataclass(frozen=True)
class FormationState:
    """The formation as it is at one step: a named shape and spacing, or explicit slots (shape None)."""

    shape: FormationShape | None
    spacing: float
    slots: tuple[Slot, ...]


def frozen(array: np.ndarray) -> np.ndarray:
    """The same array, made read-only (a Frame's arrays must not change under its readers)."""
    array.flags.writeable = False
    return array


@dataclass(frozen=True)
class Frame:
    """The state at ``time`` and the wheel speeds applied from it for one control period.

    Arrays have one row per robot, in scenario order, and are read-only. A robot's *target point* is
    the leader's goal for the leader and its formation slot for a follower; ``distance_error`` (d) and
    ``heading_error`` (e) are measured to it.
    """

    step: int
    time: float
    scenario: Scenario
    """The scenario this run started from (arena, robot model, Ts, tolerances); immutable."""
    names: tuple[str, ...]
    roles: tuple[str, ...]
    poses: np.ndarray  # N×3: x, y, theta (wrapped to (-pi, pi])
    wheel_speeds: np.ndarray  # N×2: v_left, v_right after avoidance and saturation (m/s)
    ir_raw: np.ndarray  # N×8: readings 0..1023
    ir_distance: np.ndarray  # N×8: distance each sensor reports (m)
    target_points: np.ndarray  # N×2: each robot's target point (the goal, or a follower's slot)
    distance_error: np.ndarray  # N: d
    heading_error: np.ndarray  # N: e
    rewards: np.ndarray  # N: R_l for the leader, R_f for followers
    collisions: np.ndarray  # N: contacts begun so far
    collisions_by_kind: np.ndarray  # N×3: of those, with a robot, an obstacle, a wall
    d_s: float
    """The followers' summed distance error (paper eq. 7): the formation error."""
    d_s_seen: float
    """What a cooperative leader was told d_s is (:mod:`khepera_lab.sim.cooperation`: the guards)."""
    goal: tuple[float, float]
    """The leader's goal (where the formation is going)."""
    formation: FormationState
    cooperative: bool
    avoidance_enabled: bool
    arrived: bool
    controllers: tuple[str, ...]
    """The name each robot's running controller reports (``stopped`` after a fault)."""
    controller_configs: tuple[ControllerConfig | None, ...]
    """The config each robot's controller was built from (None for one installed as an object)."""
    controller_failures: tuple[str | None, ...]
    """Why each robot's controller was stopped (it raised or returned NaN), None while it runs."""
    link_age: tuple[float, ...]
    """Per robot, how old (s) its last radio message is (the older direction; 0 for the leader and with
    a perfect radio)."""
    dropped: tuple[bool, ...]
    """Per robot, whether the leader has dropped it from d_s for silence (False for the leader)."""
    robot_faults: tuple[str | None, ...]
    """Per robot, its standing fault (``motors stopped``, a worn wheel), None when sound."""
    faults: FaultsConfig
    """The sensor and radio faults in force (the scenario's, changed live by ``SetFaults``)."""
    events: tuple[Event, ...] = ()
    obstacles: tuple[BoxObstacle | CylinderObstacle, ...] = field(default=())
    preview: bool = False
    """A still picture of the world after edits made while paused (:meth:`Simulation.preview`): no time
    passed, nothing moved on its own, wheels and rewards are 0; metrics and histories skip it."""
    commands_applied: int = 0
    """How many commands the simulation had taken when it made this frame (a front end compares it with
    :attr:`Simulation.commands_submitted` to tell a frame that predates a user's edit)."""

    @property
    def robot_count(self) -> int:
        return len(self.names)

    @property
    def control_period(self) -> float:
        return self.scenario.control_period


class PhysicsError(RuntimeError):
    """The physics guard caught a robot outside the arena or with a non-finite pose (strict runs stop)."""


@dataclass
class StepProfile:
    """Seconds spent in each stage of ``step()`` over ``steps`` steps (``Simulation(profile=True)``).

    ``sensing`` includes applying queued commands, ``frame`` building the Frame.
    """

    steps: int = 0
    sensing: float = 0.0
    control: float = 0.0
    physics: float = 0.0
    frame: float = 0.0


@dataclass(frozen=True)
class WorldView:
    """The world as it is now, noise-free, from :meth:`Simulation.observe` (for environments)."""

    poses: np.ndarray
    """N×3 true poses (x, y, theta unwrapped)."""
    errors: FormationErrors
    """Target points, d, e and d_s, computed as the next Frame computes them (without sensor noise)."""
    d_s_seen: float
    """The d_s a cooperative leader would be told now (see :mod:`khepera_lab.sim.cooperation`)."""
    ir_distance: np.ndarray | None
    """N×8 true IR distances (m), when asked for."""
