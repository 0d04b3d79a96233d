"""Running work on viser's event-loop thread, the only thread that may touch viser's message buffers.

viser's setters (``handle.batched_positions = ...``, ``markdown.content = ...``, ``add_*``) end in a
buffer push that calls ``asyncio.Event.set()`` on the calling thread; from any thread but the event
loop's that races the loop's own waiters ("deque mutated during iteration") and can end the lab. So the
lab posts all of its drawing to the loop (:meth:`ViserLoop.post`). A task that raises is logged (at most
every few seconds) and dropped: a failed render never stops the simulation or the server.
"""

from __future__ import annotations

import asyncio
import logging
import math
import threading
import time
from collections.abc import Callable

import viser

LOG = logging.getLogger("khepera_lab.lab")
LOG_EVERY = 5.0


class ViserLoop:
    """Posts callables to one server's event loop; counts and logs the ones that fail."""

    def __init__(self, server: viser.ViserServer) -> None:
        self.loop = server.get_event_loop()
        self.failures = 0
        self.last_failure: str | None = None
        self._last_log = -math.inf
        self._lock = threading.Lock()

    def on_loop(self) -> bool:
        try:
            return asyncio.get_running_loop() is self.loop
        except RuntimeError:
            return False

    def post(self, work: Callable[[], object]) -> bool:
        """Run ``work()`` on the loop soon (now, if already on it); False once the loop has closed."""
        if self.on_loop():
            self._run(work)
            return True
        try:
            self.loop.call_soon_threadsafe(self._run, work)
        except RuntimeError:  # the server stopped
            return False
        return True

    def post_later(self, delay: float, work: Callable[[], object]) -> bool:
        """Run ``work()`` on the loop after ``delay`` seconds; False once the loop has closed."""
        try:
            self.loop.call_soon_threadsafe(self.loop.call_later, max(0.0, delay), self._run, work)
        except RuntimeError:  # the server stopped
            return False
        return True

    def _run(self, work: Callable[[], object]) -> None:
        try:
            work()
        except Exception as error:  # drawing must never take the lab down
            with self._lock:
                self.failures += 1
                self.last_failure = f"{type(error).__name__}: {error}"
                now = time.monotonic()
                if now - self._last_log >= LOG_EVERY:
                    self._last_log = now
                    LOG.warning("a lab update failed (%d so far): %s", self.failures, self.last_failure)
