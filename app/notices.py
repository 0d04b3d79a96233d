"""Notifications in the browsers, throttled: the same message at most every ``repeat_after`` seconds."""

from __future__ import annotations

import contextlib
import math
import time

import viser

from khepera_lab.frame import Event

NOTICE_SECONDS = 8.0


class Notifier:
    """Shows notifications to some or all of a server's browsers, dropping quick repeats."""

    def __init__(self, server: viser.ViserServer, *, repeat_after: float = 2.0, memory: int = 200) -> None:
        self.server = server
        self.repeat_after = repeat_after
        self.memory = memory
        self._recent: dict[str, float] = {}

    def notify(self, body: str, *, title: str, clients: list[viser.ClientHandle] | None = None) -> bool:
        """Show ``body`` under ``title`` in ``clients`` (every browser by default); False if throttled."""
        now = time.monotonic()
        if now - self._recent.get(body, -math.inf) < self.repeat_after:
            return False
        self._recent[body] = now
        if len(self._recent) > self.memory:
            self._recent = {k: v for k, v in self._recent.items() if now - v < self.repeat_after}
        targets = clients if clients is not None else list(self.server.get_clients().values())
        for client in targets:
            with contextlib.suppress(Exception):  # a browser that just closed
                client.add_notification(title, body, auto_close_seconds=NOTICE_SECONDS, color="red")
        return True

    def event(self, event: Event) -> None:
        """A simulation event as a notification in every browser (resets are not announced)."""
        if event.kind == "rejected":
            title = "Controller not changed" if event.command == "SetController" else "Command rejected"
            body = (
                event.message.removeprefix("SetController: ")
                if event.command == "SetController"
                else event.message
            )
            self.notify(body, title=title)
        elif event.kind == "robot_stopped":
            self.notify(event.message, title="Robot stopped")
