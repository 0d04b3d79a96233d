"""A minimal viser client for tests: it speaks viser's websocket wire format, as a browser would.

Used by the protocol, stress and classroom tests to drive a real lab without a browser, and to forge the
messages a hostile client could send.
"""

from __future__ import annotations

import contextlib
import threading
from collections.abc import Iterator

import msgspec
import viser
import zstandard
from viser import _messages
from websockets.sync.client import connect as websocket_connect


class WireClient:
    """A minimal viser client: sends client→server messages, decodes and keeps server→client ones."""

    def __init__(self, port: int) -> None:
        self.socket = websocket_connect(
            f"ws://127.0.0.1:{port}", subprotocols=[f"viser-v{viser.__version__}"], max_size=None
        )
        self.received: list[dict] = []
        self.shown: dict[str, object] = {}
        """What this client would display per GUI element: the last value it set or was sent."""
        self._lock = threading.Lock()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()
        # viser counts a client as connected once it reports its camera, as a browser does on load.
        self.send(
            _messages.ViewerCameraMessage(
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

    def send(self, message: _messages.Message) -> None:
        if isinstance(message, _messages.GuiUpdateMessage):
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
    client.send(_messages.TransformControlsDragStartMessage(name=name, owner=owner))
    for x, y in positions:
        client.send(
            _messages.TransformControlsUpdateMessage(
                name=name, wxyz=(1.0, 0.0, 0.0, 0.0), position=(x, y, 0.0), owner=owner
            )
        )
    if end:
        client.send(_messages.TransformControlsDragEndMessage(name=name, owner=owner))


def gui_set(client: WireClient, handle: viser.GuiInputHandle, value: object) -> None:
    client.send(_messages.GuiUpdateMessage(uuid=handle._impl.uuid, updates={"value": value}))


def connect(lab, timeout: float = 15.0) -> WireClient:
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
