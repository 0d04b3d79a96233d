"""Every websocket frame a browser sends is checked before viser acts on it.

viser (1.1.1) applies a GUI update to the element's state and rebroadcasts it to every other browser
*before* any callback runs, checks no value against its element's options or range, lets a client set
any internal attribute of an element, and answers a malformed frame with a traceback and a dropped
connection. On a classroom network that means any student could put a value no control allows on every
screen, open a public share tunnel, or flood the log. So the lab installs one chokepoint in front of
viser's message consumer (:func:`install`): each frame is decoded and judged by the server's
:class:`Policy` first; a frame that does not pass is dropped, with one rate-limited log line and a
rate-limited notification to its sender only. The connection stays open.

The policy checks what viser does not: finite numbers of the right shape, GUI values within their
element's options and range (and only the ``value`` property, and never on a disabled element), file
uploads of bounded size, no share-tunnel requests, nothing but camera reports before a client is
connected; and whatever the lab adds (:attr:`Policy.extra`: who may change the shared world).
"""

from __future__ import annotations

import dataclasses
import functools
import logging
import math
import threading
import time
import types
import typing
import warnings
from collections.abc import Callable
from typing import Any

import viser

from . import _viser
from ._viser import messages

LOG = logging.getLogger("khepera_lab.guard")
MAX_UPLOAD_BYTES = 1_000_000
UPLOAD_PART_BYTES = 512 * 1024
MAX_UPLOADS_PER_CLIENT = 2
"""Uploads one browser may have under way at once."""
MAX_UPLOADS_OPEN = 20
"""Uploads under way at once over all browsers (at most 20 MB held)."""
UPLOAD_SECONDS = 60.0
"""An upload not finished this long after it started is forgotten (its later parts are refused)."""
MAX_TEXT = 10_000
LOG_EVERY = 5.0
"""Seconds between two log lines about dropped frames (the rest are counted)."""

Extra = Callable[[str | int, messages.Message], str | None]
"""A lab-specific check: (client id, message) -> why it is refused, or None."""


PASSED = (messages.GuiButtonHoldMessage, messages.GuiFormDirtyMessage, messages.GuiFormSubmitMessage)
"""Messages passed on as they are (viser checks their element exists)."""


def _finite(value: object) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)


def _vector(value: object, size: int) -> bool:
    return isinstance(value, list | tuple) and len(value) == size and all(_finite(v) for v in value)


MAX_ITEMS = 1_000
"""The most items a variable-length field of a client message may hold."""


def _fits(value: object, kind: Any) -> bool:
    """Whether ``value`` (as msgpack decoded it) has the shape of viser's annotation ``kind``: the
    right types, finite numbers, strings and lists of bounded length. ``Any`` accepts anything here
    (the value-specific checks below look at GUI values)."""
    origin = typing.get_origin(kind)
    if kind is typing.Any:
        return True
    if origin in (typing.Union, types.UnionType):
        return any(_fits(value, option) for option in typing.get_args(kind))
    if kind is type(None):
        return value is None
    if origin is typing.Literal:
        return any(value == option and type(value) is type(option) for option in typing.get_args(kind))
    if kind is bool:
        return isinstance(value, bool)
    if kind is int:
        return isinstance(value, int) and not isinstance(value, bool) and abs(value) < 2**53
    if kind is float:
        return _finite(value)
    if kind is str:
        return isinstance(value, str) and len(value) <= MAX_TEXT
    if kind is bytes:
        return isinstance(value, bytes)
    if origin is tuple:
        args = typing.get_args(kind)
        if not isinstance(value, list | tuple):
            return False
        if len(args) == 2 and args[1] is Ellipsis:
            return len(value) <= MAX_ITEMS and all(_fits(v, args[0]) for v in value)
        return len(value) == len(args) and all(_fits(v, a) for v, a in zip(value, args, strict=True))
    if origin is dict:
        key_kind, value_kind = typing.get_args(kind)
        return (
            isinstance(value, dict)
            and len(value) <= MAX_ITEMS
            and all(_fits(k, key_kind) and _fits(v, value_kind) for k, v in value.items())
        )
    return False  # a field type this guard does not know: refuse rather than guess


@functools.cache
def _field_kinds(message_class: type) -> tuple[tuple[str, Any], ...]:
    hints = typing.get_type_hints(message_class)
    return tuple((field.name, hints[field.name]) for field in dataclasses.fields(message_class))


def _wrong_field(message: messages.Message) -> str | None:
    """The first field of ``message`` whose value does not have its declared type, or None."""
    for name, kind in _field_kinds(type(message)):
        if name == "excluded_self_client":
            continue
        if not _fits(getattr(message, name, None), kind):
            return name
    return None


class Policy:
    """What one server accepts from its browsers; counts what it dropped."""

    def __init__(self, server: viser.ViserServer, *, extra: Extra | None = None) -> None:
        self.server = server
        self.extra = extra
        self.dropped = 0
        self.accepted = 0
        self.notify: Callable[[str | int, str], None] | None = None
        self._last_log = -math.inf
        self._unlogged = 0
        self._lock = threading.Lock()
        self._uploads: dict[object, list] = {}
        """Uploads under way: transfer id -> [client id, declared bytes, part count, bytes so far,
        parts so far, start time]."""

    # ------------------------------------------------------------------------------------ judging
    def refuse(self, client_id: str | int, message: messages.Message) -> str | None:
        """Why ``message`` from ``client_id`` must not reach viser, or None if it may."""
        connected = _viser.is_connected(self.server, client_id)
        wrong = _wrong_field(message)
        if wrong is not None:
            return f"a {type(message).__name__} with a malformed '{wrong}'"
        if isinstance(message, messages.ViewerCameraMessage):
            fields_ok = (
                _vector(message.wxyz, 4)
                and _vector(message.position, 3)
                and _vector(message.look_at, 3)
                and _vector(message.up_direction, 3)
                and all(_finite(v) for v in (message.fov, message.near, message.far))
                and isinstance(message.image_width, int)
                and isinstance(message.image_height, int)
                and 0 < message.image_width <= 20_000
                and 0 < message.image_height <= 20_000
            )
            return None if fields_ok else "a camera report with invalid numbers"
        if not connected:
            return "a message before the client reported its camera"
        if isinstance(message, messages.GuiUpdateMessage):
            reason = self._gui_update(client_id, message)
        elif isinstance(message, messages.TransformControlsUpdateMessage):
            reason = None if _vector(message.wxyz, 4) and _vector(message.position, 3) else "a drag to no place"
        elif isinstance(message, messages.TransformControlsDragStartMessage | messages.TransformControlsDragEndMessage):
            reason = None if isinstance(message.name, str) else "a drag of nothing"
        elif isinstance(message, messages.ScenePointerMessage):
            reason = self._pointer(message)
        elif isinstance(message, messages.FileTransferStartUpload):
            ok = isinstance(message.size_bytes, int) and 0 <= message.size_bytes <= MAX_UPLOAD_BYTES
            ok = ok and message.part_count == -(-message.size_bytes // UPLOAD_PART_BYTES)
            too_big = f"an upload of more than {MAX_UPLOAD_BYTES} bytes"
            reason = self._start_upload(client_id, message) if ok else too_big
        elif isinstance(message, messages.FileTransferPart):
            ok = isinstance(message.content, bytes) and len(message.content) <= UPLOAD_PART_BYTES
            reason = self._upload_part(client_id, message) if ok else "an upload part that is too large"
        elif isinstance(message, messages.ShareUrlRequest | messages.ShareUrlDisconnect):
            reason = "share links are not available in the lab"
        elif isinstance(message, PASSED):
            reason = None
        else:
            reason = f"a {type(message).__name__}, which the lab does not take"
        if reason is None and self.extra is not None:
            reason = self.extra(client_id, message)
        return reason

    def _start_upload(self, client_id: str | int, message: messages.FileTransferStartUpload) -> str | None:
        """Admit an upload if its browser and the lab have room for it (bounded memory)."""
        now = time.monotonic()
        with self._lock:
            expired = [k for k, u in self._uploads.items() if now - u[5] >= UPLOAD_SECONDS]
            for key in expired:
                owner = self._uploads.pop(key)[0]
                _viser.drop_upload(self.server, owner, key)  # viser would hold its parts until the tab closes
            if message.transfer_uuid in self._uploads:
                return "an upload that is already under way"
            mine = sum(1 for u in self._uploads.values() if u[0] == client_id)
            if mine >= MAX_UPLOADS_PER_CLIENT:
                return f"a third upload while {MAX_UPLOADS_PER_CLIENT} are under way; wait for them to finish"
            if len(self._uploads) >= MAX_UPLOADS_OPEN:
                return "an upload while the lab receives as many as it may at once; try again in a minute"
            self._uploads[message.transfer_uuid] = [client_id, message.size_bytes, message.part_count, 0, 0, now]
        return None

    def _upload_part(self, client_id: str | int, message: messages.FileTransferPart) -> str | None:
        """A part of an admitted upload of this browser, within what it declared."""
        with self._lock:
            upload = self._uploads.get(message.transfer_uuid)
            if upload is None or upload[0] != client_id:
                return "a part of no upload under way (it finished, expired or was refused)"
            sent = upload[3] + len(message.content)
            if sent > upload[1] or not isinstance(message.part_index, int) or not 0 <= message.part_index < upload[2]:
                del self._uploads[message.transfer_uuid]
                _viser.drop_upload(self.server, client_id, message.transfer_uuid)
                return f"an upload that sends more than the {upload[1]} bytes it declared"
            upload[3], upload[4] = sent, upload[4] + 1
            if upload[4] >= upload[2]:
                del self._uploads[message.transfer_uuid]
        return None

    def forget_client(self, client_id: str | int) -> None:
        """A browser left: its uploads under way are dropped."""
        with self._lock:
            self._uploads = {k: u for k, u in self._uploads.items() if u[0] != client_id}

    def _pointer(self, message: messages.ScenePointerMessage) -> str | None:
        if not (_vector(message.ray_origin, 3) and _vector(message.ray_direction, 3)):
            return "a click without a ray"
        positions = message.screen_pos
        if not isinstance(positions, list | tuple) or not 1 <= len(positions) <= 2:
            return "a click without a screen position"
        if not all(_vector(p, 2) for p in positions):
            return "a click without a screen position"
        return None

    def _handle(self, client_id: str | int, uuid: object) -> Any:
        if not isinstance(uuid, str):
            return None
        return _viser.gui_input(self.server, client_id, uuid)

    def _gui_update(self, client_id: str | int, message: messages.GuiUpdateMessage) -> str | None:
        updates = message.updates
        if not isinstance(updates, dict) or set(updates) != {"value"}:
            return "a control update that is not a value"
        handle = self._handle(client_id, message.uuid)
        if handle is None:
            return None  # viser ignores elements it does not know
        value = updates["value"]
        label = getattr(handle, "label", "a control")
        if _viser.is_disabled(handle):
            return f"'{label}' cannot be changed here"
        if isinstance(handle, viser.GuiButtonHandle | viser.GuiButtonGroupHandle) and not handle.visible:
            return f"'{label}' is not shown here"  # viser cannot disable button groups: they are hidden
        if isinstance(handle, viser.GuiDropdownHandle | viser.GuiButtonGroupHandle):
            ok = isinstance(value, str) and value in handle.options
        elif isinstance(handle, viser.GuiSliderHandle):
            ok = _finite(value) and handle.min <= value <= handle.max
        elif isinstance(handle, viser.GuiNumberHandle):
            ok = _finite(value) and (handle.min is None or value >= handle.min)
            ok = ok and (handle.max is None or value <= handle.max)
        elif isinstance(handle, viser.GuiCheckboxHandle | viser.GuiButtonHandle):
            ok = isinstance(value, bool)
        elif isinstance(handle, viser.GuiTextHandle):
            ok = isinstance(value, str) and len(value) <= MAX_TEXT
        else:
            return f"'{label}' does not take values from a browser"
        return None if ok else f"'{label}' does not take {_short(value)}"

    # ------------------------------------------------------------------------------ bookkeeping
    def dropped_frame(self, client_id: str | int | None, why: str) -> None:
        """Count a dropped frame; log (rate-limited) and tell its sender (rate-limited by the caller)."""
        with self._lock:
            self.dropped += 1
            now = time.monotonic()
            if now - self._last_log >= LOG_EVERY:
                extra = f" ({self._unlogged} more dropped since the last line)" if self._unlogged else ""
                LOG.warning("dropped a frame from client %s: %s%s", client_id, why, extra)
                self._last_log, self._unlogged = now, 0
            else:
                self._unlogged += 1
        if client_id is not None and self.notify is not None:
            self.notify(client_id, why)


def _short(value: object) -> str:
    text = repr(value)
    return text if len(text) <= 40 else text[:39] + "…"


_POLICIES: dict[int, Policy] = {}
_installed = False
_install_lock = threading.Lock()


def _client_of(websocket: object) -> tuple[Policy | None, str | int | None]:
    for policy in list(_POLICIES.values()):
        client_id = _viser.client_of_connection(policy.server, websocket)
        if client_id is not None:
            return policy, client_id
    return None, None


async def _guarded_consumer(
    websocket: Any, handle_message: Callable[[messages.Message], None], message_class: type[messages.Message]
) -> None:
    """viser's message consumer, with every frame judged before it is handled."""
    policy: Policy | None = None
    client_id: str | int | None = None
    while True:
        raw = await websocket.recv()  # a closed connection ends this as viser expects
        if policy is None:
            policy, client_id = _client_of(websocket)
        if not isinstance(raw, bytes):
            if policy is not None:
                policy.dropped_frame(client_id, "a text frame")
            continue
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # viser warns on fields that do not fit: we judge them
                message = message_class.deserialize(raw)
            reason = policy.refuse(client_id, message) if policy is not None and client_id is not None else None
        except Exception as error:  # any undecodable frame
            reason = f"a frame that cannot be read ({type(error).__name__})"
        if reason is not None:
            if policy is not None:
                policy.dropped_frame(client_id, reason)
            continue
        if policy is not None:
            policy.accepted += 1
        handle_message(message)


def install(server: viser.ViserServer, *, extra: Extra | None = None) -> Policy:
    """Put ``server`` behind a Policy. Call right after creating it, before browsers connect."""
    global _installed
    with _install_lock:
        if not _installed:
            _viser.guard_incoming(_guarded_consumer)
            # One line per dropped frame at most (ours), not a traceback per frame (theirs).
            logging.getLogger("websockets.server").setLevel(logging.CRITICAL)
            _installed = True
        policy = Policy(server, extra=extra)
        _POLICIES[id(server)] = policy
    return policy


def uninstall(server: viser.ViserServer) -> None:
    """Forget ``server`` (when it stops)."""
    with _install_lock:
        _POLICIES.pop(id(server), None)
