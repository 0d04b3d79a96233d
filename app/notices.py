"""Notifications in the browsers, throttled: the same message at most every ``repeat_after`` seconds.

Notifications are viser calls, so they are posted to viser's event loop (see :mod:`app.loop`); any
thread may call :meth:`Notifier.notify`.
"""

from __future__ import annotations

import contextlib
import math
import threading
import time

import viser

from khepera_lab.sim.frame import Event

from .loop import ViserLoop

NOTICE_SECONDS = 8.0


class Notifier:
    """Shows notifications to some or all of a server's browsers, dropping quick repeats."""

    def __init__(
        self, server: viser.ViserServer, loop: ViserLoop, *, repeat_after: float = 2.0, memory: int = 200
    ) -> None:
        self.server = server
        self.loop = loop
        self.repeat_after = repeat_after
        self.memory = memory
        self._recent: dict[tuple[str, tuple[int, ...] | None], float] = {}
        self._lock = threading.Lock()

    def notify(
        self, body: str, *, title: str, clients: list[viser.ClientHandle] | None = None, info: bool = False
    ) -> bool:
        """Show ``body`` under ``title`` in ``clients`` (every browser by default): red for a refusal or a
        failure, blue when it only informs (``info``); False if throttled."""
        key = (body, None if clients is None else tuple(sorted(c.client_id for c in clients)))
        now = time.monotonic()
        with self._lock:
            if now - self._recent.get(key, -math.inf) < self.repeat_after:
                return False
            self._recent[key] = now
            if len(self._recent) > self.memory:
                self._recent = {k: v for k, v in self._recent.items() if now - v < self.repeat_after}

        color = "blue" if info else "red"

        def send() -> None:
            targets = clients if clients is not None else list(self.server.get_clients().values())
            for client in targets:
                with contextlib.suppress(Exception):  # a browser that just closed
                    client.add_notification(title, body, auto_close_seconds=NOTICE_SECONDS, color=color)

        self.loop.post(send)
        return True

    def event(self, event: Event, *, clients: list[viser.ClientHandle] | None = None) -> None:
        """A simulation event as a notification (resets are not announced)."""
        if event.kind == "rejected":
            controller = event.command == "SetController"
            title = "Controller not changed" if controller else "Command rejected"
            body = event.message.removeprefix("SetController: ") if controller else event.message
            self.notify(body, title=title, clients=clients)
        elif event.kind == "robot_stopped":
            self.notify(event.message, title="Robot stopped", clients=clients)
        elif event.kind == "fault":
            self.notify(event.message, title="Fault", clients=clients, info=True)
        elif event.kind in ("follower_dropped", "follower_back"):
            self.notify(event.message, title="Cooperation", clients=clients, info=True)
        elif event.kind in ("fallback_on", "fallback_off"):
            self.notify(event.message, title="Liveness fallback", clients=clients, info=True)
