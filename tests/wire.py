"""A minimal viser client for tests: it speaks viser's websocket wire format, as a browser would.

Used by the protocol, stress and classroom tests to drive a real lab without a browser, and to forge the
messages a hostile client could send. Like a browser, it knows the controls by what it was sent: their
labels and ids come from its recorded messages (:meth:`WireClient.uuid_of`), not from the server's handles.
"""

from __future__ import annotations

import contextlib
import threading
import time
from collections.abc import Iterator

import msgspec
import viser
import zstandard
from websockets.sync.client import connect as websocket_connect

from app._viser import messages, websocket_subprotocol

DISPLAY_ELEMENTS = ("GuiFolderMessage", "GuiMarkdownMessage", "GuiHtmlMessage", "GuiUplotMessage")
"""GUI elements that show something and take no value from a browser (the rest are controls)."""


class WireClient:
    """A minimal viser client: sends client→server messages, decodes and keeps server→client ones."""

    def __init__(self, port: int) -> None:
        self.socket = websocket_connect(
            f"ws://127.0.0.1:{port}", subprotocols=[websocket_subprotocol()], max_size=None
        )
        self.received: list[dict] = []
        self.shown: dict[str, object] = {}
        """What this client would display per GUI element: the last value it set or was sent."""
        self.labels: dict[str, str] = {}
        """The label of each GUI element this client was sent (by uuid), as last updated; removed ones go."""
        self.controls: set[str] = set()
        """The uuids of the GUI controls (elements that take a value) this client was sent."""
        self._lock = threading.Lock()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()
        # viser counts a client as connected once it reports its camera, as a browser does on load.
        self.send(
            messages.ViewerCameraMessage(
                wxyz=(1.0, 0.0, 0.0, 0.0),
                position=(0.0, -3.0, 3.0),
                fov=1.0,
                near=0.01,
                far=100.0,
                image_height=720,
                image_width=1280,
                look_at=(0.0, 0.0, 0.0),
                up_direction=(0.0, 0.0, 1.0),
            )
        )

    def _read(self) -> None:
        decompressor = zstandard.ZstdDecompressor()
        try:
            for raw in self.socket:
                assert isinstance(raw, bytes)
                size = int.from_bytes(raw[:8], "little")
                compressed = int.from_bytes(raw[8:16], "little")
                payload = decompressor.decompress(raw[16 : 16 + compressed], max_output_size=size)
                batch = msgspec.msgpack.decode(payload)
                with self._lock:
                    self.received.extend(batch["messages"])
                    for message in batch["messages"]:
                        self._note_shown(message)
                        self._note_element(message)
        except Exception:
            return  # closed

    def _note_shown(self, message: dict) -> None:
        uuid = message.get("uuid")
        if not isinstance(uuid, str):
            return
        if message.get("type") == "GuiUpdateMessage" and "value" in message.get("updates", {}):
            self.shown[uuid] = message["updates"]["value"]
        elif isinstance(message.get("props"), dict) and "value" in message["props"]:
            self.shown[uuid] = message["props"]["value"]

    def _note_element(self, message: dict) -> None:
        uuid, kind = message.get("uuid"), message.get("type", "")
        if not isinstance(uuid, str) or not kind.startswith("Gui"):
            return
        props = message.get("props")
        if isinstance(props, dict) and isinstance(props.get("label"), str):  # an element is created
            self.labels[uuid] = props["label"]
            if kind not in DISPLAY_ELEMENTS:
                self.controls.add(uuid)
        elif kind == "GuiUpdateMessage" and isinstance(message.get("updates", {}).get("label"), str):
            self.labels[uuid] = message["updates"]["label"]
        elif kind == "GuiRemoveMessage":
            self.labels.pop(uuid, None)
            self.controls.discard(uuid)

    def uuid_of(self, label: str, timeout: float = 30.0) -> str:
        """The id of the GUI element labelled ``label`` in what this client was sent, once it has been
        sent (AssertionError after ``timeout`` s, or when two elements have that label)."""
        deadline = time.monotonic() + timeout
        while True:
            with self._lock:
                found = [uuid for uuid, shown in self.labels.items() if shown == label]
            if len(found) > 1:
                raise AssertionError(f"{len(found)} GUI elements are labelled {label!r}")
            if found:
                return found[0]
            if time.monotonic() > deadline:
                raise AssertionError(f"timed out after {timeout} s waiting for a GUI element labelled {label!r}")
            time.sleep(0.02)

    def control_uuids(self) -> list[str]:
        """The ids of every GUI control this client has been sent (and not seen removed)."""
        with self._lock:
            return sorted(self.controls)

    def send(self, message: messages.Message) -> None:
        if isinstance(message, messages.GuiUpdateMessage):
            with self._lock:
                self._note_shown({"type": "GuiUpdateMessage", "uuid": message.uuid, "updates": message.updates})
        self.socket.send(msgspec.msgpack.encode(message.as_serializable_dict()))

    def messages(self, type_name: str) -> list[dict]:
        with self._lock:
            return [m for m in self.received if m.get("type") == type_name]

    def notifications(self) -> list[str]:
        return [
            f"{m['props']['title']}: {m['props']['body']}" for m in self.messages("NotificationShowMessage")
        ]

    def close(self) -> None:
        self.socket.close()


def drag(
    client: WireClient, name: str, positions: list[tuple[float, float]], end: bool = True, *, mine: bool = False
) -> None:
    """A gizmo drag as the browser sends it: start, one update per position, end. ``mine``: the gizmo
    is in this client's own scene (a sandbox), which viser's messages name by the client's id."""
    owner = str(client.client_id) if mine else ""
    client.send(messages.TransformControlsDragStartMessage(name=name, owner=owner))
    for x, y in positions:
        client.send(
            messages.TransformControlsUpdateMessage(
                name=name, wxyz=(1.0, 0.0, 0.0, 0.0), position=(x, y, 0.0), owner=owner
            )
        )
    if end:
        client.send(messages.TransformControlsDragEndMessage(name=name, owner=owner))


def gui_set(client: WireClient, control: viser.GuiInputHandle | str, value: object) -> None:
    """Send ``value`` for a control, as a browser does: the control labelled ``control`` (or with the
    label of the handle ``control``) in what ``client`` was sent."""
    label = control if isinstance(control, str) else control.label
    client.send(messages.GuiUpdateMessage(uuid=client.uuid_of(label), updates={"value": value}))


def connect(lab, timeout: float = 30.0) -> WireClient:
    """A WireClient connected to ``lab``, once its session (and panel) exists; ``.session`` is it."""
    from .helpers import wait_for

    known = set(lab.sessions)
    wire = WireClient(lab.port)
    wire.session = wait_for(
        lambda: next((s for cid, s in list(lab.sessions.items()) if cid not in known), None),
        timeout,
        "the client's session",
    )
    wire.client_id = wire.session.client.client_id
    return wire


@contextlib.contextmanager
def connected(lab, *, drawn: bool = False) -> Iterator[WireClient]:
    """A WireClient connected to ``lab`` for a ``with`` block (once its panel is drawn, with ``drawn``)."""
    from .helpers import wait_for

    wire = connect(lab)
    try:
        if drawn:
            wait_for(lambda: wire.session.drawn, what="the panel")
        yield wire
    finally:
        wire.close()
