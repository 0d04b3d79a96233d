"""What a cooperative leader is told about its followers: the d_s it waits for (paper eq. 6-7, with guards).

The followers share their positions with the leader (paper §3); from them the leader gets d_s, the sum
of their distance errors. Two guards keep eq. 6's meaning ("slow down for the followers") without
letting the leader wait for what cannot come (both in :class:`~khepera_lab.model.scenario.FormationConfig`):

* ``slot_tolerance``: a follower within it of its slot is in formation and adds only the excess;
* ``wait_timeout``: a follower that **cannot move** is left out of d_s: during the last ``wait_timeout``
  seconds its wheel commands would have carried it at least ``wait_drive`` m/s on average (the signed
  integral of the commanded speed of either wheel: a command that only flips sign carries it nowhere), but
  its own pose did not change by ``wait_progress`` (position, or heading as wheel travel: Δθ·L/2). A motor
  that stopped, a robot pinned against a wall or another robot. It comes back once it has moved
  ``wait_progress`` from where it was left out, on its own;
* ``closing_timeout``: a follower that moves but comes no closer: for ``closing_timeout`` seconds the
  leader stood still (so the slot did), and the follower's error never fell ``wait_progress`` below what
  it was at the start (it circles its slot, or an obstacle keeps pushing it off), and it is more than
  :data:`NEAR_SLOT` from its slot. It comes back once its
  error is ``wait_progress`` below what it was when it was left out. A follower closing in, however slowly,
  is never left out by this rule.

What the guard judges is the follower's own motion, never its slot's distance: the slot moves with the
leader, so a follower that lags steadily, or a dead one whose slot swings closer as the leader turns,
must not be re-judged by it (an earlier guard that looked at the slot distance dropped slowly closing
followers and re-admitted dead ones). A follower whose controller has stopped it short of its slot is
not "cannot move": the leader waits for it.

The Frame's ``d_s`` stays eq. 7's plain sum; ``d_s_seen`` is what the leader was told (with a faulty
radio: from its followers' last reported positions, without the followers it has not heard for
``faults.drop_timeout``). The motion the guard judges is the follower's measured pose and its own wheel
command, which a real follower would send along with its error (the radio model carries the error only:
under packet loss the guard still sees the motion; a follower silent past ``drop_timeout`` is dropped by
the radio rule anyway).
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass

from khepera_lab.model.scenario import FormationConfig

NEAR_SLOT = 0.05
"""A follower this close to its slot (m) has arrived there: the closing rule never leaves it out (the
evaluation's stall rule uses the same 5 cm)."""
SAMPLE_PERIOD = 1.0
"""Seconds between the samples of each follower's pose and wheel command that motion is judged on."""


@dataclass(frozen=True)
class GuardChange:
    """A follower the guard left out of d_s (``left_out``) or took back, and why, in words."""

    follower: int
    """Index among the followers (0 = the first follower)."""
    left_out: bool
    reason: str


class WaitGuard:
    """Per-follower motion over the last ``wait_timeout`` seconds, and the d_s the leader waits for."""

    def __init__(self, formation: FormationConfig, followers: int, half_axle: float = 0.0527) -> None:
        self.tolerance = formation.slot_tolerance
        self.timeout = formation.wait_timeout
        self.progress = formation.wait_progress
        self.drive = formation.wait_drive
        self.half_axle = half_axle
        samples = 1 + round(self.timeout / SAMPLE_PERIOD) if self.timeout is not None else 1
        self._poses: list[deque[tuple[float, float, float]]] = [deque(maxlen=samples) for _ in range(followers)]
        self._driving: list[deque[tuple[float, float]]] = [deque(maxlen=samples - 1 or 1) for _ in range(followers)]
        self._command_sum = [[0.0, 0.0] for _ in range(followers)]
        self._command_count = [0] * followers
        self._left_at: list[tuple[float, float, float] | None] = [None] * followers
        self.closing_timeout = formation.closing_timeout
        closing = 1 + round(self.closing_timeout / SAMPLE_PERIOD) if self.closing_timeout is not None else 1
        self._errors: list[deque[float]] = [deque(maxlen=closing) for _ in range(followers)]
        self._leader_poses: deque[tuple[float, float, float]] = deque(maxlen=closing)
        self._left_error: list[float | None] = [None] * followers
        """The error of a follower left out for not closing in, when it was left out."""
        self._next_sample = 0.0
        self.waited_for: list[bool] = [True] * followers

    def _moved(self, a: tuple[float, float, float], b: tuple[float, float, float]) -> float:
        """How far a robot moved from pose ``a`` to ``b``: position, or its wheels' travel in a turn."""
        turn = abs(math.remainder(b[2] - a[2], math.tau)) * self.half_axle
        return max(math.hypot(b[0] - a[0], b[1] - a[1]), turn)

    def update(
        self,
        time: float,
        follower_d: Sequence[float],
        follower_poses: Sequence[Sequence[float]],
        commanded: Sequence[tuple[float, float]],
        leader_pose: Sequence[float] | None = None,
    ) -> list[GuardChange]:
        """Record the followers at ``time`` (once per step, in time order): their errors, measured poses
        and the wheel speeds they commanded last step, and the leader's pose (without it the closing rule
        is off). Returns the followers left out or taken back now."""
        if self.timeout is None:
            return []
        for k, (left, right) in enumerate(commanded):
            sums = self._command_sum[k]
            sums[0] += left
            sums[1] += right
            self._command_count[k] += 1
        if time < self._next_sample - 1e-9:
            return []
        self._next_sample = time + SAMPLE_PERIOD
        changes: list[GuardChange] = []
        leader_still = False
        if leader_pose is not None and self.closing_timeout is not None:
            here = (float(leader_pose[0]), float(leader_pose[1]), float(leader_pose[2]))
            self._leader_poses.append(here)
            full = len(self._leader_poses) == self._leader_poses.maxlen
            leader_still = full and max(self._moved(old, here) for old in self._leader_poses) < self.progress
        for k, d in enumerate(follower_d):
            pose = (float(follower_poses[k][0]), float(follower_poses[k][1]), float(follower_poses[k][2]))
            poses, driving, errors = self._poses[k], self._driving[k], self._errors[k]
            if poses:  # each wheel's mean signed command over the sample interval that ends now
                count = max(1, self._command_count[k])
                driving.append((self._command_sum[k][0] / count, self._command_sum[k][1] / count))
            self._command_sum[k], self._command_count[k] = [0.0, 0.0], 0
            poses.append(pose)
            errors.append(float(d))
            change = self._judge(k, float(d), pose, leader_still)
            if change is not None:
                changes.append(change)
        return changes

    def _judge(
        self, k: int, d: float, pose: tuple[float, float, float], leader_still: bool
    ) -> GuardChange | None:
        """Follower ``k`` left out, taken back, or neither, after its sample (error ``d``, ``pose``)."""
        if self._left_error[k] is not None:  # left out for not closing in
            if d > self._left_error[k] - self.progress:
                return None
            self._left_error[k] = None
            self.waited_for[k] = True
            return GuardChange(k, False, f"closing in again ({d:.2f} m from its slot)")
        left_at = self._left_at[k]
        if left_at is not None:  # left out for not moving
            if self._moved(left_at, pose) < self.progress:
                return None
            self._left_at[k] = None
            self.waited_for[k] = True
            return GuardChange(k, False, f"moving again ({self.progress * 100:.0f} cm on its own)")
        if d <= self.tolerance:
            return None
        poses, driving, errors = self._poses[k], self._driving[k], self._errors[k]
        if len(poses) == poses.maxlen and len(driving) == driving.maxlen:
            moved = max(self._moved(old, pose) for old in poses)
            drove = max(abs(sum(c[0] for c in driving)), abs(sum(c[1] for c in driving))) / len(driving)
            if moved < self.progress and drove >= self.drive:
                self._left_at[k] = pose
                self.waited_for[k] = False
                reason = (
                    f"cannot move: {moved * 100:.1f} cm in {self.timeout:.0f} s while driving its wheels "
                    f"at {drove:.3f} m/s"
                )
                return GuardChange(k, True, reason)
        window = list(errors)
        closing = len(window) > 1 and len(window) == errors.maxlen and min(window[1:]) > window[0] - self.progress
        if leader_still and d > NEAR_SLOT and closing:
            self._left_error[k] = d
            self.waited_for[k] = False
            reason = (
                f"not closing in: {min(errors):.2f} m or more from its slot for {self.closing_timeout:.0f} s "
                f"while the leader waited"
            )
            return GuardChange(k, True, reason)
        return None

    def d_s_seen(self, follower_d: Sequence[float], exclude: Sequence[bool] | None = None) -> float:
        """The d_s the leader waits for: each waited-for follower's error beyond the tolerance, summed;
        ``exclude`` leaves out followers the leader has lost contact with (see :mod:`khepera_lab.sim.faults`)."""
        tolerance = self.tolerance
        dropped = exclude if exclude is not None else [False] * len(follower_d)
        return sum(
            max(0.0, d - tolerance)
            for d, waited, lost in zip(follower_d, self.waited_for, dropped, strict=True)
            if waited and not lost
        )
