"""The liveness fallback: which robots are stuck, and when they are handed back (see ``FallbackConfig``).

One :class:`LivenessFallback` per simulation decides, each control step and for each robot, whether its
own controller or the fallback law drives it. It reads only what the robot itself knows: its measured
position, its target and its distance to it, and its controller's command, so that the same rule can
run on a robot.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence
from itertools import islice
from typing import NamedTuple

from khepera_lab.controllers.braitenberg import (
    BACK_LEFT,
    BACK_RIGHT,
    FRONT,
    FRONT_LEFT,
    FRONT_RIGHT,
    LEFT,
    RIGHT,
    BraitenbergLayer,
)
from khepera_lab.model.scenario import FallbackConfig

PASS_CURL = 0.4
"""While passing, the turn towards an obstacle no sensor of its side sees any more (half the wheel-speed
difference, as a share of the wheel limit): it curls the robot round the obstacle's far side."""
PASS_RELEASE = 1.5
"""Seconds an obstacle being passed may stay unseen before the pass ends."""
PASS_NEAR = 0.15
"""A robot this close to its target (m) is never driven past anything: it could be driven off it."""

SAMPLE_PERIOD = 0.05
"""Seconds between two samples kept for the stuck and drift tests (at most ``max(after, drift_after) /
SAMPLE_PERIOD`` + 1 of them per robot, whatever the control period)."""


class Handover(NamedTuple):
    """A robot handed to the fallback law (``engaged``) or back to its controller, and why."""

    robot: int
    engaged: bool
    reason: str


class _Engagement(NamedTuple):
    since: float
    d_at_start: float
    target_at_start: tuple[float, float]
    progress_from: float
    """The distance ``progress`` is counted from: ``d_at_start``, or for a robot that drifted away, its
    distance before it drifted."""
    drifted: bool
    """Handed over for drifting away: it faces away from its target, and the law turns it round driving
    forward, so a retreat is its turn, not the law driving it the wrong way (no hand-back for it)."""


class _Sample(NamedTuple):
    position: tuple[float, float]
    target: tuple[float, float]
    d: float


class LivenessFallback:
    """Per-robot stuck and drift detection with a hand-back on progress (one instance per simulation run)."""

    def __init__(self, config: FallbackConfig, robots: int, period: float) -> None:
        self.config = config
        self._every = max(1, round(SAMPLE_PERIOD / period))
        self._window = max(1, round(config.after / (period * self._every)))
        self._drift_window = max(1, round(config.drift_after / (period * self._every)))
        kept = max(self._window, self._drift_window) + 1
        self._samples: list[deque[_Sample]] = [deque(maxlen=kept) for _ in range(robots)]
        self._steps = [0] * robots
        self._engaged: list[_Engagement | None] = [None] * robots
        self._changes: list[Handover] = []

    @property
    def engaged(self) -> tuple[bool, ...]:
        """Which robots the fallback law drives now."""
        return tuple(e is not None for e in self._engaged)

    def decide(
        self,
        robot: int,
        time: float,
        position: tuple[float, float],
        target: tuple[float, float],
        d: float,
        command: tuple[float, float],
        law_command: tuple[float, float] | None = None,
    ) -> bool:
        """Whether the fallback law drives ``robot`` this step, from its measured ``position`` (m), its
        ``target`` and distance ``d`` to it (m) and its own controller's ``command`` (m/s) at ``time`` (s).
        ``law_command`` is what the fallback law would command now: with ``standing: law`` a robot stands
        by choice only when that is below ``min_command`` too."""
        config = self.config
        engagement = self._engaged[robot]
        if engagement is not None:
            reason = self._hand_back_reason(engagement, time, position, d)
            if reason is None:
                return True
            self.release(robot, reason)
        samples = self._samples[robot]
        if d <= config.arrived or self._stands_by_choice(command, law_command):
            samples.clear()  # standing still by choice: a whole window of commanded motion must follow
            self._steps[robot] = 0
            return False
        if self._steps[robot] % self._every == 0:
            samples.append(_Sample(position, target, d))
        self._steps[robot] += 1
        if len(samples) > self._window and self._still(samples, position):
            why = f"moved under {config.move:g} m in {config.after:g} s, {d:.2f} m from its target"
            return self._engage(robot, _Engagement(time, d, target, d, False), why)
        drifted = self._drifted(samples, position, d)
        if drifted is None:
            return False
        away, d_before = drifted
        why = f"drove {away:.2f} m farther from its target in {config.drift_after:g} s, now {d:.2f} m from it"
        return self._engage(robot, _Engagement(time, d, target, d_before, True), why)

    def _engage(self, robot: int, engagement: _Engagement, why: str) -> bool:
        self._engaged[robot] = engagement
        self._changes.append(Handover(robot, True, why))
        return True

    def _drifted(
        self, samples: deque[_Sample], position: tuple[float, float], d: float
    ) -> tuple[float, float] | None:
        """How far a robot's own motion took it from where its target was a whole drift window ago, and
        its distance to its target then, when that and its distance now both grew by ``drift``; None
        otherwise."""
        drift = self.config.drift
        if drift <= 0 or len(samples) <= self._drift_window:
            return None
        then = samples[-1 - self._drift_window]
        away = math.dist(position, then.target) - math.dist(then.position, then.target)
        return (away, then.d) if away >= drift and d - then.d >= drift else None

    def _stands_by_choice(self, command: tuple[float, float], law_command: tuple[float, float] | None) -> bool:
        least = self.config.min_command
        if max(abs(command[0]), abs(command[1])) >= least:
            return False
        if self.config.standing == "own" or law_command is None:
            return True
        return max(abs(law_command[0]), abs(law_command[1])) < least

    def release(self, robot: int, reason: str) -> None:
        """Hand ``robot`` back to its controller now (if the fallback drives it) and start its window
        over: its controller was changed or stopped, or a hand-back rule was met."""
        if self._engaged[robot] is not None:
            self._engaged[robot] = None
            self._changes.append(Handover(robot, False, reason))
        self._samples[robot].clear()
        self._steps[robot] = 0

    def _hand_back_reason(
        self, engagement: _Engagement, time: float, position: tuple[float, float], d: float
    ) -> str | None:
        """Why an engaged robot goes back to its controller this step; None while it stays engaged."""
        config = self.config
        if d <= config.arrived:
            return f"within {config.arrived:g} m of its target"
        if engagement.progress_from - d >= config.progress:
            return f"{engagement.progress_from - d:.2f} m closer to its target"
        # A follower's target moves with its leader: a retreat is judged from where the target was.
        away = math.dist(position, engagement.target_at_start) - engagement.d_at_start
        if config.retreat > 0 and away >= config.retreat and not engagement.drifted:
            return f"{away:.2f} m farther from where its target was when it got stuck"
        if time - engagement.since >= config.hold - 1e-9:
            return f"{config.hold:g} s passed"
        return None

    def _still(self, samples: deque[_Sample], position: tuple[float, float]) -> bool:
        """Whether every position of the stuck test's window (the newest ``after`` seconds of samples) is
        within ``move`` of ``position``."""
        move = self.config.move
        newest = islice(reversed(samples), self._window + 1)
        return all(math.dist(sample.position, position) < move for sample in newest)

    def changes(self) -> list[Handover]:
        """The handovers since the last call, oldest first."""
        changes, self._changes = self._changes, []
        return changes


class _Pass(NamedTuple):
    side: int
    """+1: the obstacle is on the robot's left (it is passed clockwise), -1: on its right."""
    last_seen: float


class PassBy:
    """Boundary following for the fallback law: a robot it drives is driven past an obstacle, not pivoted.

    The fallback takes over a robot that stands while it commands, and at an obstacle between a robot and
    its target that is nearly always one pattern: the position law turns the robot towards the target,
    the avoidance layer turns it away by as much, and the robot pivots on the spot (the authors' additive
    layer adds turns, never forward speed). Villela's law meets that point as well as a policy does. A
    *pass* starts when the law turns the robot towards the side on which a side or diagonal sensor sees
    something (and the robot is more than ``PASS_NEAR`` from its target); while it lasts the robot
    drives forward at the wheel limit and turns away from the obstacle while a front or diagonal sensor
    of that side sees it, straight on while only the side sensor does, and towards it
    (``PASS_CURL``) once neither does, so that it follows the obstacle's boundary round to the far side
    (the boundary-following mode of the Bug algorithms: Lumelsky and Stepanov, Algorithmica 1987). The
    pass ends when the law turns the robot the other way (the target is clear), when neither that side's
    sensors nor the front one have seen anything for ``PASS_RELEASE`` s, near the target, or when the
    fallback hands the robot back. It reads what the robot knows (its IR, its distance to its target,
    the law's command).
    """

    def __init__(self, layer: BraitenbergLayer, wheel_limit: float) -> None:
        self.layer = layer
        self.wheel_limit = wheel_limit
        self._passes: dict[int, _Pass] = {}

    def passing(self, robot: int) -> bool:
        """Whether ``robot`` is being driven past an obstacle now."""
        return robot in self._passes

    def wheels(
        self,
        robot: int,
        time: float,
        command: tuple[float, float],
        layered: tuple[float, float],
        distances: Sequence[float],
        d: float,
        driving: bool,
    ) -> tuple[float, float]:
        """The wheel speeds of ``robot`` at ``time`` (s): ``layered`` (the avoidance layer's output for the
        law's ``command``) unless the fallback is ``driving`` it and it is passing an obstacle."""
        if not driving or d < PASS_NEAR:
            self._passes.pop(robot, None)
            return layered
        closeness = self.layer.closeness
        turn = command[1] - command[0]  # > 0: the law turns the robot left
        current = self._passes.get(robot)
        if current is None:
            left = max(closeness(distances[LEFT]), closeness(distances[FRONT_LEFT]))
            right = max(closeness(distances[RIGHT]), closeness(distances[FRONT_RIGHT]))
            if left > 0 and turn > 0 and left >= right:
                current = _Pass(+1, time)
            elif right > 0 and turn < 0 and right > left:
                current = _Pass(-1, time)
            else:
                return layered
        side = current.side
        diagonal = closeness(distances[FRONT_LEFT if side > 0 else FRONT_RIGHT])
        beside = closeness(distances[LEFT if side > 0 else RIGHT])
        behind = closeness(distances[BACK_LEFT if side > 0 else BACK_RIGHT])
        front = closeness(distances[FRONT])
        last_seen = time if max(diagonal, beside, behind, front) > 0 else current.last_seen
        if turn * side <= 0 or time - last_seen > PASS_RELEASE:
            self._passes.pop(robot, None)
            return layered
        self._passes[robot] = _Pass(side, last_seen)
        config = self.layer.config
        if front > 0 or diagonal > 0:  # away from it, as the layer's side and front laws weigh it
            away = config.diagonal_weight * diagonal + config.front_weights[1] * front
            towards = -self.layer.speed_scale * away / 2
        elif beside > 0:
            towards = 0.0
        else:
            towards = PASS_CURL * self.wheel_limit
        forward = self.wheel_limit
        return forward - side * towards, forward + side * towards
