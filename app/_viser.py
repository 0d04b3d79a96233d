"""The few viser internals the lab relies on (written against viser 1.1.1), in one place.

viser's public API cannot do everything the lab needs: judge each frame a browser sends before viser
acts on it, address a GUI element by the id the browser knows it by, tell a browser a value again, or run
a script of the lab's own in one browser. Each such use is a small named function (or re-export) here,
with the reason it is needed; nothing else in ``app/`` or ``tests/`` touches a private name of viser, and
``tests/test_viser_internals.py`` checks that every name used here still exists in the installed viser,
so an upgrade that moves one fails there, with the name, instead of somewhere inside the lab.

* :data:`messages` (``viser._messages``): viser's message classes. The guard judges every frame by its
  class and its fields' annotations; the lab sends a ``RunJavascriptMessage``; the tests' wire client
  builds the messages a browser (or a hostile client) sends.
* :func:`guard_incoming` (``viser.infra._infra._message_consumer``): viser reads a connection's frames in
  that coroutine and acts on each at once (it updates and rebroadcasts a GUI value before any callback
  runs); the guard replaces it, module-wide, with one that judges each frame first.
* :func:`client_of_connection` (``server._websock_server._live_connections``): which client a websocket
  connection belongs to, for the guard's consumer, which viser hands only the connection.
* :func:`is_connected` (``server._connected_clients``): whether a client has reported its camera (viser
  takes nothing else before that). ``get_clients()`` would copy the whole map for every frame judged.
* :func:`gui_input` (``GuiApi._gui_input_handle_from_uuid``): the input a GuiUpdateMessage's uuid names,
  on the server's GUI or the client's own, so that its value can be checked against its range/options.
* :func:`is_disabled` (``handle._impl.props``): the ``disabled`` prop of any input handle, including the
  kinds that do not expose it as an attribute.
* :func:`element_uuid` (``handle._impl.uuid``): the id a browser knows an element by (handles have no
  public one); the page's reporting script writes into the lab's hidden text fields by it.
* :func:`resend_value` (``handle._impl.gui_api._websock_interface``): send a control's value to its
  browser although the server's copy already holds it (viser's setter then sends nothing, but the
  browser may show its own click, still on its way or refused).
* :func:`run_javascript` (``client._websock_connection``): run the lab's script in one browser (viser
  only runs scripts it writes itself).
* :func:`set_props_together` (``handle._impl.props``, ``_cast_value_recursive``, the scene API's
  ``_queue_scene_message``): change several props of a scene node in one ``SceneNodeUpdateMessage``
  (viser sends one message per prop set; a robot's poses are two props, sent 20 times a second).
* :func:`share_prop_hints` (``viser._assignable_props_api.AssignablePropsBase._prop_hints``): viser
  evaluates the type hints of a handle's props once per handle (a ``cached_property``): hundreds of
  short-lived typing objects and a dict kept for every trail chunk, label or path node the lab makes,
  turning typing's caches over all lesson long. The lab shares one dict per props class instead.
* :func:`websocket_subprotocol`: the subprotocol viser's websocket expects (the tests' wire client).
* :class:`SceneScope` (``viser.infra._infra._message_producer``, the broadcast buffer's
  ``message_from_id``): viser sends the server's scene to every browser; the lab sends the class world
  only to the browsers that can see it (not to a student in a sandbox, nor to a hidden tab).
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import time
import typing
from collections.abc import Callable, Coroutine
from typing import Any

import numpy as np
import viser
import viser._assignable_props_api as _assignable_props
import viser.infra._infra as _infra
from viser import _messages as messages

__all__ = [
    "IncomingConsumer",
    "SceneScope",
    "client_of_connection",
    "element_uuid",
    "guard_incoming",
    "gui_input",
    "is_connected",
    "is_disabled",
    "messages",
    "resend_value",
    "run_javascript",
    "set_props_together",
    "share_prop_hints",
    "websocket_subprotocol",
]

IncomingConsumer = Callable[
    [Any, Callable[[messages.Message], None], type[messages.Message]], Coroutine[Any, Any, None]
]
"""viser's per-connection reader: (websocket, handle_message, message_class) -> coroutine."""


def guard_incoming(consumer: IncomingConsumer) -> None:
    """Make every viser server of this process read its browsers' frames with ``consumer`` (which must
    call ``handle_message`` for each frame it lets through). RuntimeError when this viser has no such
    reader to replace."""
    if not hasattr(_infra, "_message_consumer"):
        raise RuntimeError("this viser version has no message consumer to guard (needs viser 1.1)")
    _infra._message_consumer = consumer


def client_of_connection(server: viser.ViserServer, websocket: object) -> int | None:
    """The id of ``server``'s client on ``websocket``, or None when it is not one of its connections."""
    connections = server._websock_server._live_connections
    for client_id, connection in list(connections.items()):
        if connection is websocket:
            return client_id
    return None


def drop_upload(server: viser.ViserServer, client_id: object, transfer_uuid: object) -> None:
    """Forget an unfinished upload's parts (viser keeps them, in the GUI of the browser's own panel or the
    server's, until the upload completes or its browser disconnects)."""
    client = server.get_clients().get(client_id)  # type: ignore[call-overload]
    for gui in (server.gui, client.gui if client is not None else None):
        if gui is not None:
            gui._current_file_upload_states.pop(transfer_uuid, None)


def client_address(server: viser.ViserServer, client_id: int) -> str | None:
    """The network address (IP, no port) ``client_id`` connects from, or None if it is not connected."""
    connection = server._websock_server._live_connections.get(client_id)
    remote = getattr(connection, "remote_address", None) if connection is not None else None
    return str(remote[0]) if remote else None


def is_connected(server: viser.ViserServer, client_id: object) -> bool:
    """Whether ``client_id`` is a connected client of ``server`` (it has reported its camera)."""
    return client_id in server._connected_clients


def gui_input(server: viser.ViserServer, client_id: object, uuid: str) -> Any:
    """The GUI input handle ``uuid`` names, on the server's GUI or on client ``client_id``'s; None when
    neither has it."""
    handle = server.gui._gui_input_handle_from_uuid.get(uuid)
    if handle is None:
        client = server._connected_clients.get(client_id)  # type: ignore[call-overload]
        if client is not None:
            handle = client.gui._gui_input_handle_from_uuid.get(uuid)
    return handle


def is_disabled(handle: Any) -> bool:
    """Whether a GUI input is disabled (False for a kind that has no such prop)."""
    return bool(getattr(handle._impl.props, "disabled", False))


def element_uuid(handle: Any) -> str:
    """The id of a GUI element in viser's messages (what a browser names it by)."""
    return handle._impl.uuid


def resend_value(handle: viser.GuiInputHandle, value: object) -> None:
    """Send ``value`` as ``handle``'s value to the browser(s) of its GUI, whatever the server's copy holds."""
    message = messages.GuiUpdateMessage(handle._impl.uuid, {"value": value})
    handle._impl.gui_api._websock_interface.queue_message(message)


def run_javascript(client: viser.ClientHandle, source: str) -> None:
    """Run the JavaScript ``source`` in ``client``'s page."""
    client._websock_connection.queue_message(messages.RunJavascriptMessage(source=source))


def set_props_together(handle: Any, **values: Any) -> bool:
    """Set array props of a scene node as viser's setters would (cast, skipped when equal), but send the
    changed ones in one message instead of one each; returns whether anything was sent.

    Callers set the same group of props every time, so that viser's latest-wins slot for the group
    (keyed by the props' names) always holds the latest of each."""
    impl = handle._impl
    if impl.removed:
        raise RuntimeError(f"cannot update the removed scene node {impl.name}")
    changed = False
    updates: dict[str, Any] = {}
    for name, value in values.items():
        value = handle._cast_value_recursive(handle._prop_hints[name], value, name)
        current = getattr(impl.props, name)
        if isinstance(current, np.ndarray) and value.dtype != current.dtype:
            value = value.astype(current.dtype)
        if not (isinstance(current, np.ndarray) and current.shape == value.shape and np.array_equal(current, value)):
            changed = True
        updates[name] = value
    if not changed:
        return False
    for name, value in updates.items():
        setattr(impl.props, name, value.copy())
        updates[name] = value.copy()  # the wire's own copy: neither the caller's nor the server's array
    impl.api._queue_scene_message(messages.SceneNodeUpdateMessage(impl.name, updates))
    return True


_PROP_HINTS: dict[type, dict[str, Any]] = {}


def share_prop_hints() -> None:
    """Make every handle of a props class share one dict of its type hints (see the module's text).

    Idempotent; the hints are the same :func:`typing.get_type_hints` gives, evaluated once per class."""
    base = _assignable_props.AssignablePropsBase
    if isinstance(base.__dict__.get("_prop_hints"), property):
        return

    def shared(handle: Any) -> dict[str, Any]:
        kind = type(handle._impl.props)
        hints = _PROP_HINTS.get(kind)
        if hints is None:
            hints = _PROP_HINTS[kind] = typing.get_type_hints(kind)
        return hints

    base._prop_hints = property(shared)


DEAD_WRITE_WARNING = r"Queued a \w+ on a closed connection"
"""viser's warning (once per browser) when a message is queued for a browser that has gone."""


def quiet_dead_writes() -> None:
    """Ignore viser's warning that a message was queued on a closed connection.

    A leaving browser's last drawings are already on viser's loop when the lab learns it has gone: they
    are dropped with its buffer, as the warning says, and nothing is lost. In a lesson that was one
    warning per leaving student on the teacher's terminal (40 at the end of a class). Idempotent."""
    import warnings

    warnings.filterwarnings("ignore", message=DEAD_WRITE_WARNING, category=UserWarning)


def websocket_subprotocol() -> str:
    """The websocket subprotocol a viser client asks for (the server refuses other versions)."""
    return f"viser-v{viser.__version__}"


# ------------------------------------------------------------------------ what each browser is sent
MIN_SCOPE_CHANGE = 0.25
"""Seconds between two changes of what one browser is sent (each "back" resends the whole class world)."""


class SceneScope:
    """Which browsers are sent the server scene's nodes under ``root`` (the class world's drawing).

    viser sends every message of the server's scene to every browser. A student inside a sandbox, or a
    tab that is hidden, cannot see the class world, and drawing it for them costs the lab and the network
    for nothing. A browser that is :meth:`away` is sent none of the messages naming a node under ``root``
    (from the moment the next window of messages leaves); its copy of those nodes is removed, so it shows
    nothing stale. When it is :meth:`back`, it is sent the current state of every such node (viser's
    persistent buffer of the server's scene: what a browser that connects now would be sent) before any
    newer message, so it sees the world as it is, not as it was when it left.

    Done in viser's per-connection producer (``viser.infra._infra._message_producer``), which this
    replaces, module-wide, with one that sends the server scene's messages through the scope of their
    server (other servers of the process are unchanged).
    """

    def __init__(self, server: viser.ViserServer, root: str) -> None:
        if not hasattr(_infra, "_message_producer"):
            raise RuntimeError("this viser version has no message producer to scope (needs viser 1.1)")
        self.root = root
        self._buffer = server._websock_server._broadcast_buffer
        self._away: set[int] = set()
        self._wakers: dict[int, asyncio.Event] = {}
        self.withheld: dict[int, int] = {}
        """Per browser: how many messages under ``root`` were not sent to it (for tests and benchmarks)."""
        _install_scoped_producer()
        _SCOPES[id(self._buffer)] = self

    def close(self) -> None:
        """Stop scoping (the server is stopping)."""
        _SCOPES.pop(id(self._buffer), None)

    def under(self, message: messages.Message) -> bool:
        """Whether ``message`` names a node at or under the root."""
        name = getattr(message, "name", None)
        return isinstance(name, str) and (name == self.root or name.startswith(self.root + "/"))

    def sees(self, client_id: int) -> bool:
        return client_id not in self._away

    def away(self, client_id: int) -> None:
        """``client_id`` stops being sent the nodes under the root (and its copy of them is removed)."""
        if client_id not in self._away:
            self._away.add(client_id)
            self._wake(client_id)

    def back(self, client_id: int) -> None:
        """``client_id`` is sent the nodes under the root again, starting with their current state."""
        if client_id in self._away:
            self._away.discard(client_id)
            self._wake(client_id)

    def forget(self, client_id: int) -> None:
        """The browser has gone."""
        self._away.discard(client_id)
        self._wakers.pop(client_id, None)
        self.withheld.pop(client_id, None)

    def _wake(self, client_id: int) -> None:
        waker = self._wakers.get(client_id)
        if waker is not None:
            with contextlib.suppress(RuntimeError):  # the loop has closed: nothing to wake
                self._buffer.event_loop.call_soon_threadsafe(waker.set)

    def _current(self) -> list[messages.Message]:
        """The persistent messages under the root, oldest first: the nodes' current state."""
        buffer = self._buffer
        with buffer.buffer_lock:
            held = sorted(buffer.message_from_id.items())
        return [message for _, message in held if self.under(message)]

    def _removals(self) -> list[messages.Message]:
        """One removal per node under the root, deepest first (a removal does not cascade)."""
        names = {m.name for m in self._current() if m.entity_type == "scene"}  # type: ignore[attr-defined]
        return [messages.RemoveSceneNodeMessage(name) for name in sorted(names, key=len, reverse=True)]

    async def windows(self, client_id: int, inner: Any) -> Any:
        """``inner``'s windows as ``client_id`` is to be sent them (see the class docstring)."""
        waker = self._wakers.setdefault(client_id, asyncio.Event())
        sending = self.sees(client_id)
        last_change = -math.inf
        pending: asyncio.Future | None = None
        woken: asyncio.Future | None = None
        try:
            while True:
                if pending is None:
                    pending = asyncio.ensure_future(inner.__anext__())
                if woken is None:
                    woken = asyncio.ensure_future(waker.wait())
                await asyncio.wait((pending, woken), return_when=asyncio.FIRST_COMPLETED)
                window: list[messages.Message] = []
                if pending.done():
                    finished, pending = pending, None
                    try:
                        arrived = finished.result()
                    except StopAsyncIteration:
                        return
                    kept = [m for m in arrived if sending or not self.under(m)]
                    if len(kept) < len(arrived):
                        self.withheld[client_id] = self.withheld.get(client_id, 0) + len(arrived) - len(kept)
                    window.extend(kept)
                if woken.done():
                    woken = None
                    waker.clear()
                now = self.sees(client_id)
                if now != sending:
                    wait = last_change + MIN_SCOPE_CHANGE - time.monotonic()
                    if wait > 0:  # a tab flipping hidden/visible fast gets one resend per MIN_SCOPE_CHANGE
                        asyncio.get_running_loop().call_later(wait, waker.set)
                    else:
                        sending, last_change = now, time.monotonic()
                        window.extend(self._current() if now else self._removals())
                if window:
                    yield window
        finally:
            for task in (pending, woken):
                if task is None:
                    continue
                if not task.done():
                    task.cancel()
                    with contextlib.suppress(BaseException):
                        await task
                elif not task.cancelled():
                    # Closed while it was finishing (the connection ended): read its end, so that asyncio
                    # does not log "Task exception was never retrieved" for a StopAsyncIteration.
                    task.exception()
            await inner.aclose()


class _ScopedBuffer:
    """The face of a broadcast buffer that viser's producer reads: its windows through a scope."""

    def __init__(self, buffer: Any, scope: SceneScope) -> None:
        self._buffer, self._scope = buffer, scope

    @property
    def done(self) -> bool:
        return self._buffer.done

    def window_generator(self, client_id: int, backlog_done_message: Any = None) -> Any:
        inner = self._buffer.window_generator(client_id, backlog_done_message=backlog_done_message)
        return self._scope.windows(client_id, inner)


_SCOPES: dict[int, SceneScope] = {}
_ORIGINAL_PRODUCER: Any = None


def _install_scoped_producer() -> None:
    global _ORIGINAL_PRODUCER
    if _ORIGINAL_PRODUCER is not None:
        return
    original = _infra._message_producer
    _ORIGINAL_PRODUCER = original

    async def scoped_producer(websocket: Any, buffer: Any, client_id: int, *args: Any, **kwargs: Any) -> None:
        scope = _SCOPES.get(id(buffer))
        scoped = _ScopedBuffer(buffer, scope) if scope is not None else buffer
        await original(websocket, scoped, client_id, *args, **kwargs)

    _infra._message_producer = scoped_producer
