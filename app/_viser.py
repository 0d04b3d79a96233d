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
* :func:`websocket_subprotocol`: the subprotocol viser's websocket expects (the tests' wire client).
"""

from __future__ import annotations

from collections.abc import Callable, Coroutine
from typing import Any

import viser
import viser.infra._infra as _infra
from viser import _messages as messages

__all__ = [
    "IncomingConsumer",
    "client_of_connection",
    "element_uuid",
    "guard_incoming",
    "gui_input",
    "is_connected",
    "is_disabled",
    "messages",
    "resend_value",
    "run_javascript",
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


def websocket_subprotocol() -> str:
    """The websocket subprotocol a viser client asks for (the server refuses other versions)."""
    return f"viser-v{viser.__version__}"
