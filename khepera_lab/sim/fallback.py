"""The liveness fallback: which robots are stuck, and when they are handed back (see ``FallbackConfig``).

One :class:`LivenessFallback` per simulation decides, each control step and for each robot, whether its
own controller or the fallback law drives it. It reads only what the robot itself knows: its measured
position, its distance to its target and its controller's command, so that the same rule can run on a
robot.
"""

from __future__ import annotations

import math
from collections import deque
from typing import NamedTuple

from khepera_lab.model.scenario import FallbackConfig


class Handover(NamedTuple):
    """A robot handed to the fallback law (``engaged``) or back to its controller, and why."""

    robot: int
    engaged: bool
    reason: str


class _Engagement(NamedTuple):
    since: float
    distance: float


class LivenessFallback:
    """Per-robot stuck detection with a hand-back on progress (one instance per simulation run)."""

    def __init__(self, config: FallbackConfig, robots: int, period: float) -> None:
        self.config = config
        self._window = max(1, round(config.after / period))
        self._positions: list[deque[tuple[float, float]]] = [deque(maxlen=self._window + 1) for _ in range(robots)]
        self._engaged: list[_Engagement | None] = [None] * robots
        self._changes: list[Handover] = []

    @property
    def engaged(self) -> tuple[bool, ...]:
        """Which robots the fallback law drives now."""
        return tuple(e is not None for e in self._engaged)

    def decide(self, robot: int, time: float, x: float, y: float, d: float, command: tuple[float, float]) -> bool:
        """Whether the fallback law drives ``robot`` this step, from its measured position (m), its
        distance to its target ``d`` (m) and its own controller's ``command`` (m/s) at ``time`` (s)."""
        config = self.config
        positions = self._positions[robot]
        engagement = self._engaged[robot]
        if engagement is not None:
            reason = None
            if d <= config.arrived:
                reason = f"within {config.arrived:g} m of its target"
            elif engagement.distance - d >= config.progress:
                reason = f"{engagement.distance - d:.2f} m closer to its target"
            elif config.retreat > 0 and d - engagement.distance >= config.retreat:
                reason = f"{d - engagement.distance:.2f} m farther from its target"
            elif time - engagement.since >= config.hold - 1e-9:
                reason = f"{config.hold:g} s passed"
            if reason is None:
                return True
            self._engaged[robot] = None
            positions.clear()
            self._changes.append(Handover(robot, False, reason))
        positions.append((x, y))
        if len(positions) <= self._window or d <= config.arrived:
            return False
        if max(abs(command[0]), abs(command[1])) < config.min_command or not self._still(positions, x, y):
            return False
        self._engaged[robot] = _Engagement(time, d)
        why = f"moved under {config.move:g} m in {config.after:g} s, {d:.2f} m from its target"
        self._changes.append(Handover(robot, True, why))
        return True

    def _still(self, positions: deque[tuple[float, float]], x: float, y: float) -> bool:
        """Whether every position of the window is within ``move`` of (x, y)."""
        move = self.config.move
        return all(math.hypot(px - x, py - y) < move for px, py in positions)

    def changes(self) -> list[Handover]:
        """The handovers since the last call, oldest first."""
        changes, self._changes = self._changes, []
        return changes
