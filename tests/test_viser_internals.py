"""viser's internals that ``app/_viser.py`` relies on are still where it expects them.

``app/_viser.py`` is the lab's only door to viser's private API (written against viser 1.1.1). If an
upgrade of viser moves one of the names it uses, these tests fail naming it and saying what the lab needs
it for, instead of the lab failing somewhere inside the guard or a panel. The first tests look at the
names; the last one runs each helper of ``app._viser`` against a real server and a wire client.
"""

from __future__ import annotations

import dataclasses
import functools
import inspect
from collections.abc import Iterator

import numpy as np
import pytest
import viser
import viser.infra._infra as infra
from viser import _messages

from app import _viser

from .helpers import free_port, wait_for
from .wire import WireClient

WHY = "app/_viser.py needs it"


def need(owner: object, name: str, why: str) -> object:
    """``owner.name``, or a failure that says which internal of viser moved and what for."""
    where = getattr(owner, "__name__", type(owner).__name__)
    assert hasattr(owner, name), (
        f"viser {viser.__version__}: {where}.{name} is gone ({WHY} {why}); the lab was written against viser 1.1.1"
    )
    return getattr(owner, name)


MESSAGE_FIELDS = {
    "Message": (),
    "GuiUpdateMessage": ("uuid", "updates"),
    "RunJavascriptMessage": ("source",),
    "ViewerCameraMessage": (
        "wxyz",
        "position",
        "look_at",
        "up_direction",
        "fov",
        "near",
        "far",
        "image_width",
        "image_height",
    ),
    "TransformControlsUpdateMessage": ("name", "wxyz", "position", "owner"),
    "TransformControlsDragStartMessage": ("name", "owner"),
    "TransformControlsDragEndMessage": ("name", "owner"),
    "ScenePointerMessage": ("event_type", "ray_origin", "ray_direction", "screen_pos", "modifier"),
    "FileTransferStartUpload": ("size_bytes", "part_count"),
    "FileTransferPart": ("content",),
    "ShareUrlRequest": (),
    "ShareUrlDisconnect": (),
    "GuiButtonHoldMessage": (),
    "GuiFormDirtyMessage": (),
    "GuiFormSubmitMessage": (),
}
"""The message classes the guard, the lab and the tests' wire client use, and the fields they read or set."""


def test_the_message_module_has_the_classes_and_fields_the_lab_uses() -> None:
    assert _viser.messages is _messages
    for name, fields in MESSAGE_FIELDS.items():
        message_class = need(_messages, name, "to judge, send or forge this message")
        assert isinstance(message_class, type) and issubclass(message_class, _messages.Message), name
        if name != "Message":
            declared = {field.name for field in dataclasses.fields(message_class)}
            missing = set(fields) - declared
            assert not missing, f"viser's {name} has no field(s) {sorted(missing)} ({WHY} them)"
    need(_messages.Message, "deserialize", "to decode each frame a browser sends before judging it")
    need(_messages.Message, "as_serializable_dict", "for the tests' wire client to encode its messages")


def test_the_message_consumer_can_be_replaced() -> None:
    consumer = need(infra, "_message_consumer", "to judge every frame before viser acts on it")
    assert inspect.iscoroutinefunction(consumer), "viser's _message_consumer is no longer a coroutine function"
    assert list(inspect.signature(consumer).parameters) == ["websocket", "handle_message", "message_class"], (
        f"viser's _message_consumer takes {inspect.signature(consumer)} now (the guard's replacement takes "
        "(websocket, handle_message, message_class))"
    )
    # viser must look the consumer up by its module-level name when a browser connects, or replacing it
    # would change nothing.
    assert "_message_consumer(connection, handle_incoming, message_class)" in inspect.getsource(infra), (
        "viser no longer calls infra._message_consumer by name for each connection: the guard would be bypassed"
    )


def test_the_message_producer_can_be_scoped() -> None:
    producer = need(_viser, "_ORIGINAL_PRODUCER", "") or infra._message_producer
    assert inspect.iscoroutinefunction(producer), "viser's _message_producer is no longer a coroutine function"
    assert list(inspect.signature(producer).parameters)[:3] == ["websocket", "buffer", "client_id"], (
        f"viser's _message_producer takes {inspect.signature(producer)} now (SceneScope's takes "
        "(websocket, buffer, client_id, ...))"
    )
    source = inspect.getsource(producer)
    for used in ("buffer.window_generator(", "buffer.done"):
        assert used in source, f"viser's _message_producer no longer uses {used} (SceneScope's buffer face has it)"
    # Looked up by its module-level name for each connection, with the broadcast buffer.
    assert "_message_producer(" in inspect.getsource(infra) and "self._broadcast_buffer," in inspect.getsource(infra)
    buffer_fields = {f.name for f in dataclasses.fields(need(infra, "AsyncMessageBuffer", "for SceneScope"))}
    missing = {"message_from_id", "buffer_lock", "event_loop", "done"} - buffer_fields
    assert not missing, f"viser's AsyncMessageBuffer has no {sorted(missing)} (SceneScope reads the current state)"
    assert "name" in {f.name for f in dataclasses.fields(_messages.RemoveSceneNodeMessage)}


def test_prop_hints_can_be_shared_per_props_class() -> None:
    import typing

    import viser._assignable_props_api as assignable

    hints = need(assignable.AssignablePropsBase, "_prop_hints", "for share_prop_hints")
    assert isinstance(hints, (property, functools.cached_property)), (
        "viser's AssignablePropsBase._prop_hints is no longer a (cached) property (share_prop_hints replaces it)"
    )
    _viser.share_prop_hints()
    _viser.share_prop_hints()  # idempotent
    running = viser.ViserServer(host="127.0.0.1", port=free_port(), verbose=False)
    try:
        first = running.scene.add_line_segments("/a", np.zeros((1, 2, 3)), (0, 0, 0))
        second = running.scene.add_line_segments("/b", np.zeros((1, 2, 3)), (0, 0, 0))
        assert first._prop_hints is second._prop_hints  # one dict for the class
        assert first._prop_hints == typing.get_type_hints(type(first._impl.props))
        second.points = np.ones((2, 2, 3))  # the setters still cast and compare by the hints
        assert second.points.dtype == np.float32 and second.points.shape == (2, 2, 3)
    finally:
        running.stop()


@pytest.fixture
def server() -> Iterator[viser.ViserServer]:
    running = viser.ViserServer(host="127.0.0.1", port=free_port(), verbose=False)
    yield running
    running.stop()


def test_the_server_client_and_handle_internals_exist(server: viser.ViserServer) -> None:
    websock_server = need(server, "_websock_server", "to find the client of a connection")
    assert isinstance(need(websock_server, "_live_connections", "to find the client of a connection"), dict)
    need(websock_server, "_broadcast_buffer", "for SceneScope: the server scene's messages and current state")
    assert isinstance(need(server, "_connected_clients", "to tell a connected client without a copy"), dict)
    assert isinstance(need(server.gui, "_gui_input_handle_from_uuid", "to look a GUI update's input up"), dict)
    assert isinstance(need(server.gui, "_current_file_upload_states", "to drop a refused upload's parts"), dict)
    handle = server.gui.add_checkbox("probe", initial_value=False)
    impl = need(handle, "_impl", "for an element's uuid, props and GUI")
    assert isinstance(need(impl, "uuid", "for the id a browser knows an element by"), str)
    assert isinstance(getattr(need(impl, "props", "for an input's disabled prop"), "disabled", None), bool)
    interface = need(need(impl, "gui_api", "to send a value again"), "_websock_interface", "to send a value again")
    assert callable(need(interface, "queue_message", "to send a value again"))
    client = WireClient(server.get_port())
    try:
        wait_for(lambda: server.get_clients(), what="the wire client to connect")
        handle_of_client = next(iter(server.get_clients().values()))
        assert isinstance(need(handle_of_client.gui, "_gui_input_handle_from_uuid", "for a client's own GUI"), dict)
        connection = need(handle_of_client, "_websock_connection", "to run the lab's script in one browser")
        assert callable(need(connection, "queue_message", "to run the lab's script in one browser"))
    finally:
        client.close()


def test_each_helper_works_against_a_real_server(server: viser.ViserServer) -> None:
    client = WireClient(server.get_port())  # connected with _viser.websocket_subprotocol()
    try:
        clients = wait_for(lambda: server.get_clients(), what="the wire client to connect")
        client_id, handle = next(iter(clients.items()))
        assert _viser.is_connected(server, client_id) and not _viser.is_connected(server, -1)
        connections = server._websock_server._live_connections
        assert _viser.client_of_connection(server, connections[client_id]) == client_id
        assert _viser.client_of_connection(server, object()) is None

        checkbox = handle.gui.add_checkbox("probe", initial_value=False)
        uuid = _viser.element_uuid(checkbox)
        assert client.uuid_of("probe") == uuid  # the id the browser was sent
        assert _viser.gui_input(server, client_id, uuid) is checkbox
        assert _viser.gui_input(server, client_id, "no such uuid") is None
        assert not _viser.is_disabled(checkbox)
        checkbox.disabled = True
        assert _viser.is_disabled(checkbox)

        _viser.resend_value(checkbox, False)  # the server's copy already holds False: viser would send nothing
        resent = {"uuid": uuid, "updates": {"value": False}, "type": "GuiUpdateMessage"}
        wait_for(lambda: resent in client.messages("GuiUpdateMessage"), what="the value sent again")
        _viser.run_javascript(handle, "window.__probe = 1;")
        wait_for(
            lambda: any(m["source"] == "window.__probe = 1;" for m in client.messages("RunJavascriptMessage")),
            what="the script sent",
        )
    finally:
        client.close()


def test_guard_incoming_refuses_a_viser_without_a_consumer(monkeypatch: pytest.MonkeyPatch) -> None:
    original = infra._message_consumer
    monkeypatch.delattr(infra, "_message_consumer")
    with pytest.raises(RuntimeError, match="no message consumer"):
        _viser.guard_incoming(original)


def test_quiet_dead_writes_silences_only_viser_s_closed_connection_warning(server: viser.ViserServer) -> None:
    """The lab ignores viser's once-per-browser warning that a message was queued for a browser that has
    gone (a leaving student's last drawings): the warning's text must still match, other warnings pass."""
    import re
    import warnings

    def departed_client() -> viser.ClientHandle:
        client = WireClient(server.get_port())
        clients = wait_for(lambda: server.get_clients(), what="the wire client to connect")
        handle = next(iter(clients.values()))
        client.close()
        wait_for(lambda: not server.get_clients(), what="the wire client to leave")
        return handle

    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        departed_client().scene.add_frame("/probe")
        assert any(re.search(_viser.DEAD_WRITE_WARNING, str(w.message)) for w in seen), [
            str(w.message) for w in seen
        ]  # viser warns, in the words the filter expects
        seen.clear()
        _viser.quiet_dead_writes()
        departed_client().scene.add_frame("/probe")
        warnings.warn("another warning", UserWarning, stacklevel=1)
        assert [str(w.message) for w in seen] == ["another warning"]
