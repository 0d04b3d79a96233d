"""What a cooperative leader is told about its followers: the d_s it waits for (paper eq. 6-7, with guards).

The followers share their positions with the leader (paper §3); from them the leader gets d_s, the sum
of their distance errors. Two guards keep eq. 6's meaning ("slow down for the followers") without
letting the leader wait for what cannot come (both in :class:`~khepera_lab.model.scenario.FormationConfig`):

* ``slot_tolerance``: a follower within it of its slot is in formation and adds only the excess;
* ``wait_timeout``: a follower that has not come ``wait_progress`` closer to its slot during the last
  ``wait_timeout`` seconds is left out of d_s (it cannot make it: a slot behind a wall, a robot stuck
  against another) until it does.

The Frame's ``d_s`` stays eq. 7's plain sum; ``d_s_seen`` is what the leader was told (with a faulty
radio: from its followers' last reported positions, without the followers it has not heard for
``faults.drop_timeout``).
"""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence

from khepera_lab.model.scenario import FormationConfig

SAMPLE_PERIOD = 1.0
"""Seconds between the samples of each follower's error that progress is judged on."""


class WaitGuard:
    """Per-follower progress over the last ``wait_timeout`` seconds, and the d_s the leader waits for."""

    def __init__(self, formation: FormationConfig, followers: int) -> None:
        self.tolerance = formation.slot_tolerance
        self.timeout = formation.wait_timeout
        self.progress = formation.wait_progress
        samples = 1 + round(self.timeout / SAMPLE_PERIOD) if self.timeout is not None else 1
        self._history: list[deque[float]] = [deque(maxlen=samples) for _ in range(followers)]
        self._next_sample = 0.0
        self.waited_for: list[bool] = [True] * followers

    def update(self, time: float, follower_d: Sequence[float]) -> None:
        """Record the followers' errors at ``time`` (called once per step, in time order)."""
        if self.timeout is None or time < self._next_sample - 1e-9:
            return
        self._next_sample = time + SAMPLE_PERIOD
        for k, d in enumerate(follower_d):
            history = self._history[k]
            history.append(d)
            full = len(history) == history.maxlen
            stuck = full and d > self.tolerance and max(history) - d < self.progress
            self.waited_for[k] = not stuck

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
