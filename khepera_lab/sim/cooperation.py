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

import numpy as np

from khepera_lab.model.scenario import FormationConfig

NEAR_SLOT = 0.05
"""A follower this close to its slot (m) has arrived there: the closing rule never leaves it out (the
evaluation's stall rule uses the same 5 cm)."""
SAMPLE_PERIOD = 1.0
"""Seconds between the samples of each follower's pose and wheel command that motion is judged on."""


def travelled(a: np.ndarray, b: np.ndarray, half_axle: float) -> np.ndarray:
    """How far a robot moved from pose ``a`` to pose ``b`` (arrays ``(..., 3)``): the distance between
    the positions, or its wheels' travel Δθ·L/2 in a turn (Δθ wrapped to [-π, π]), whichever is more.
    The one formula both guards judge motion by."""
    turn = b[..., 2] - a[..., 2]
    turn = np.abs(turn - math.tau * np.rint(turn / math.tau)) * half_axle
    return np.maximum(np.hypot(b[..., 0] - a[..., 0], b[..., 1] - a[..., 1]), turn)


@dataclass(frozen=True)
class GuardChange:
    """A follower the guard left out of d_s (``left_out``) or took back, and why, in words."""

    follower: int
    """Index among the followers (0 = the first follower)."""
    left_out: bool
    reason: str


class _GuardRules:
    """The formation's wait-guard rules, as both guards read them."""

    tolerance: float
    timeout: float | None
    progress: float
    drive: float
    closing_timeout: float | None
    half_axle: float

    def _take_rules(self, formation: FormationConfig, half_axle: float) -> tuple[int, int]:
        """Read the rules; returns how many pose samples the motion rule keeps and how many error
        samples the closing rule keeps (1 when a rule is off)."""
        self.tolerance = formation.slot_tolerance
        self.timeout = formation.wait_timeout
        self.progress = formation.wait_progress
        self.drive = formation.wait_drive
        self.closing_timeout = formation.closing_timeout
        self.half_axle = half_axle
        samples = 1 + round(self.timeout / SAMPLE_PERIOD) if self.timeout is not None else 1
        closing = 1 + round(self.closing_timeout / SAMPLE_PERIOD) if self.closing_timeout is not None else 1
        return samples, closing


class WaitGuard(_GuardRules):
    """Per-follower motion over the last ``wait_timeout`` seconds, and the d_s the leader waits for."""

    def __init__(self, formation: FormationConfig, followers: int, half_axle: float = 0.0527) -> None:
        samples, closing = self._take_rules(formation, half_axle)
        self._poses: list[deque[tuple[float, float, float]]] = [deque(maxlen=samples) for _ in range(followers)]
        self._driving: list[deque[tuple[float, float]]] = [deque(maxlen=samples - 1 or 1) for _ in range(followers)]
        self._command_sum = [[0.0, 0.0] for _ in range(followers)]
        self._command_count = [0] * followers
        self._left_at: list[tuple[float, float, float] | None] = [None] * followers
        self._errors: list[deque[float]] = [deque(maxlen=closing) for _ in range(followers)]
        self._leader_poses: deque[tuple[float, float, float]] = deque(maxlen=closing)
        self._left_error: list[float | None] = [None] * followers
        """The error of a follower left out for not closing in, when it was left out."""
        self._next_sample = 0.0
        self.waited_for: list[bool] = [True] * followers

    def _moved(self, a: tuple[float, float, float], b: tuple[float, float, float]) -> float:
        """How far a robot moved from pose ``a`` to ``b``: position, or its wheels' travel in a turn."""
        return float(travelled(np.asarray(a), np.asarray(b), self.half_axle))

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


def _push(ring: np.ndarray, count: np.ndarray, worlds: np.ndarray, values: np.ndarray, axis: int) -> None:
    """Append ``values`` to the rings of ``worlds`` (a ring keeps its newest samples last along
    ``axis``, of the per-world shape; the oldest falls out when full), counting up to the ring's length."""
    view = np.moveaxis(ring, axis, 1)  # (worlds, samples, ...)
    rows = view[worlds]
    rows[:, :-1] = rows[:, 1:].copy()
    rows[:, -1] = values
    view[worlds] = rows
    count[worlds] = np.minimum(count[worlds] + 1, view.shape[1])


class BatchedWaitGuard(_GuardRules):
    """:class:`WaitGuard` for N worlds at once (arrays of shape (worlds, followers)): the same rules, the
    same constants and motion formula (:func:`travelled`), the same order of decisions and sums, so each
    world leaves out and takes back the followers its own ``WaitGuard`` would, at the same steps (tested
    against it). Each world has its own clock (an episode restarts one world: :meth:`reset`)."""

    def __init__(self, formation: FormationConfig, worlds: int, followers: int, half_axle: float = 0.0527) -> None:
        samples, closing = self._take_rules(formation, half_axle)
        n, f = worlds, followers
        self._poses = np.zeros((n, f, samples, 3))
        self._pose_count = np.zeros(n, dtype=np.int64)
        self._driving = np.zeros((n, f, samples - 1 or 1, 2))
        self._driving_count = np.zeros(n, dtype=np.int64)
        self._command_sum = np.zeros((n, f, 2))
        self._command_count = np.zeros(n, dtype=np.int64)
        self._left_at = np.zeros((n, f, 3))
        self._left_moving = np.zeros((n, f), dtype=bool)
        """Left out for not moving (from ``_left_at``)."""
        self._errors = np.zeros((n, f, closing))
        self._error_count = np.zeros(n, dtype=np.int64)
        self._leader_poses = np.zeros((n, closing, 3))
        self._leader_count = np.zeros(n, dtype=np.int64)
        self._left_error = np.zeros((n, f))
        self._left_closing = np.zeros((n, f), dtype=bool)
        """Left out for not closing in (at error ``_left_error``)."""
        self._next_sample = np.zeros(n)
        self.waited_for = np.ones((n, f), dtype=bool)

    def reset(self, worlds: np.ndarray) -> None:
        """``worlds`` start again at time 0 with every follower waited for."""
        for array in (self._pose_count, self._driving_count, self._command_sum, self._command_count,
                      self._error_count, self._leader_count, self._next_sample):
            array[worlds] = 0
        self._left_moving[worlds] = False
        self._left_closing[worlds] = False
        self.waited_for[worlds] = True

    def update(
        self,
        time: np.ndarray,
        follower_d: np.ndarray,
        follower_poses: np.ndarray,
        commanded: np.ndarray,
        leader_pose: np.ndarray | None = None,
        worlds: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`WaitGuard.update` for every world in the mask ``worlds`` (all by default) at its own
        ``time`` (worlds,): errors (worlds, followers), measured poses (…, 3), the wheel speeds commanded
        last step (…, 2) and the leader's pose (worlds, 3; None: the closing rule is off). Returns the
        masks (worlds, followers) of followers left out now and taken back now."""
        n, f = self.waited_for.shape
        left_out, back = np.zeros((n, f), dtype=bool), np.zeros((n, f), dtype=bool)
        if self.timeout is None:
            return left_out, back
        active = np.ones(n, dtype=bool) if worlds is None else np.asarray(worlds, dtype=bool)
        self._command_sum[active] += commanded[active]
        self._command_count[active] += 1
        sampling = active & (time >= self._next_sample - 1e-9)
        if not sampling.any():
            return left_out, back
        rows = np.flatnonzero(sampling)
        self._next_sample[rows] = time[rows] + SAMPLE_PERIOD
        leader_still = np.zeros(n, dtype=bool)
        if leader_pose is not None and self.closing_timeout is not None:
            _push(self._leader_poses, self._leader_count, rows, leader_pose[rows], axis=1)
            moved = travelled(self._leader_poses, leader_pose[:, None, :], self.half_axle).max(axis=1)
            leader_still = (self._leader_count == self._leader_poses.shape[1]) & (moved < self.progress)
        had_poses = rows[self._pose_count[rows] > 0]  # each wheel's mean signed command over the interval
        if had_poses.size:
            mean = self._command_sum[had_poses] / np.maximum(1, self._command_count[had_poses])[:, None, None]
            _push(self._driving, self._driving_count, had_poses, mean, axis=2)
        self._command_sum[rows] = 0.0
        self._command_count[rows] = 0
        pose = np.asarray(follower_poses, dtype=float)
        d = np.asarray(follower_d, dtype=float)
        _push(self._poses, self._pose_count, rows, pose[rows], axis=2)
        _push(self._errors, self._error_count, rows, d[rows], axis=2)
        return self._judge(sampling, d, pose, leader_still)

    def _judge(
        self, sampling: np.ndarray, d: np.ndarray, pose: np.ndarray, leader_still: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`WaitGuard._judge` for every follower of the sampling worlds."""
        sampled = sampling[:, None]
        closing_left = sampled & self._left_closing
        back_closing = closing_left & (d <= self._left_error - self.progress)
        moving_left = sampled & ~self._left_closing & self._left_moving
        back_moving = moving_left & (travelled(self._left_at, pose, self.half_axle) >= self.progress)
        judged = sampled & ~self._left_closing & ~self._left_moving & (d > self.tolerance)
        samples, intervals = self._poses.shape[2], self._driving.shape[2]
        full = ((self._pose_count == samples) & (self._driving_count == intervals))[:, None]
        moved = travelled(self._poses, pose[:, :, None, :], self.half_axle).max(axis=2)
        left_sum = right_sum = np.zeros_like(d)
        for j in range(intervals):  # in order, as the single guard sums
            left_sum = left_sum + self._driving[:, :, j, 0]
            right_sum = right_sum + self._driving[:, :, j, 1]
        drove = np.maximum(np.abs(left_sum), np.abs(right_sum)) / intervals
        stuck = judged & full & (moved < self.progress) & (drove >= self.drive)
        window = self._errors
        closing_full = (self._error_count == window.shape[2])[:, None] & (window.shape[2] > 1)
        not_closing = (window[:, :, 1:].min(axis=2, initial=np.inf) > window[:, :, 0] - self.progress) & closing_full
        astray = judged & ~stuck & leader_still[:, None] & (d > NEAR_SLOT) & not_closing
        self._left_closing &= ~back_closing
        self._left_moving &= ~back_moving
        self._left_moving |= stuck
        self._left_at[stuck] = pose[stuck]
        self._left_closing |= astray
        self._left_error[astray] = d[astray]
        back = back_closing | back_moving
        left_out = stuck | astray
        self.waited_for = (self.waited_for | back) & ~left_out
        return left_out, back

    def d_s_seen(self, follower_d: np.ndarray, exclude: np.ndarray | None = None) -> np.ndarray:
        """:meth:`WaitGuard.d_s_seen` per world (worlds,)."""
        counted = self.waited_for if exclude is None else self.waited_for & ~np.asarray(exclude, dtype=bool)
        return excess_sum(follower_d, self.tolerance, counted)


def excess_sum(follower_d: np.ndarray, tolerance: float, counted: np.ndarray | None = None) -> np.ndarray:
    """Per world (rows of ``follower_d``), the followers' errors beyond ``tolerance`` summed in order (as
    :meth:`WaitGuard.d_s_seen` sums them), those not ``counted`` left out: the d_s a leader is shown."""
    excess = np.maximum(0.0, np.asarray(follower_d, dtype=float) - tolerance)
    if counted is not None:
        excess = np.where(counted, excess, 0.0)
    total = np.zeros(excess.shape[0])
    for k in range(excess.shape[1]):
        total = total + excess[:, k]
    return total
