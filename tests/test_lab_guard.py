"""Hostile browsers: forged and malformed websocket frames against a real lab, over viser's wire format.

Each forged frame must be dropped before it touches any state (the simulation, the GUI state other
browsers see, a file on the server), with a notification to its sender only; the lab keeps running and
a well-formed message still works afterwards. The hypothesis fuzz sends ``FUZZ_CASES`` random frames of
every client message type (more with ``make test-all``).
"""

from __future__ import annotations

import logging
import math
import os
import time
from collections.abc import Iterator
from pathlib import Path

import msgspec
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import app.server as server_module
from app._viser import messages
from app.server import VISIBILITY_FIELD, Lab
from khepera_lab.model.scenario import load_scenario, save_scenario

from .helpers import free_port, wait_for
from .wire import WireClient, connect, connected, drag, gui_set

FUZZ_CASES = int(os.environ.get("KHEPERA_FUZZ_CASES", "1000"))
FUZZ_CASES_SLOW = int(os.environ.get("KHEPERA_FUZZ_CASES_SLOW", "3000"))


@pytest.fixture(scope="module")
def lab() -> Iterator[Lab]:
    with Lab("obstacles", port=free_port(), speed=5.0) as running:
        yield running


@pytest.fixture
def client(lab: Lab) -> Iterator[WireClient]:
    with connected(lab, drawn=True) as wire:
        yield wire


def send_raw(client: WireClient, payload: object) -> None:
    client.socket.send(msgspec.msgpack.encode(payload))


def still_alive(lab: Lab, client: WireClient) -> None:
    """The world steps, and a well-formed message from this client still takes effect. (Valid frames
    among random ones may have paused the run or slowed it: an ordinary browser may do that.)"""
    assert lab.error is None and lab.class_world.listener_errors == 0
    lab.class_world.set_speed(5.0)
    lab.class_world.play()
    t = lab.latest.time
    wait_for(lambda: lab.latest.time > t + 0.1, what="the world to step")
    before = lab.latest.cooperative
    gui_set(client, client.session.panels.cooperative, not before)
    wait_for(lambda: lab.latest.cooperative is (not before), what="a good message to work")
    gui_set(client, client.session.panels.cooperative, before)
    wait_for(lambda: lab.latest.cooperative is before, what="and back")


def test_a_scenario_value_outside_the_menu_is_dropped_and_no_file_is_read(
    lab: Lab, client: WireClient, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The old hole: the Scenario dropdown's value was taken as a path on the server."""
    planted = save_scenario(load_scenario("single").model_copy(update={"name": "planted"}), tmp_path / "p.yaml")
    secret = tmp_path / "secret.yaml"
    secret.write_text("password: hunter2\n")
    opened: list[str] = []
    real_load = server_module.load_scenario
    monkeypatch.setattr(
        server_module, "load_scenario", lambda source, *a, **k: opened.append(str(source)) or real_load(source, *a, **k)
    )
    dropdown = client.session.panels.scenario
    before = (dropdown.value, lab.class_world.scenario.name, lab.class_world.resets)
    dropped = lab.policy.dropped
    for value in (str(planted), str(secret), "/etc/passwd", "../../etc/passwd", 42, None):
        gui_set(client, dropdown, value)
    wait_for(lambda: lab.policy.dropped >= dropped + 6, what="six dropped frames")
    still_alive(lab, client)
    assert opened == [] and (dropdown.value, lab.class_world.scenario.name, lab.class_world.resets) == before
    notes = " ".join(client.notifications())
    assert "does not take" in notes and "hunter2" not in notes and "password" not in notes


def test_forged_gui_values_never_reach_the_state_other_browsers_see(lab: Lab, client: WireClient) -> None:
    other = connect(lab)
    try:
        panels = client.session.panels
        forged = [
            (panels.speed, math.inf),
            (panels.speed, 1e308),
            (panels.formation_spacing, -1.36),
            (panels.follower_controller, "42"),
            (panels.speed, "abc"),
            (panels.cooperative, None),
            (panels.formation_spacing, {"x": 1}),
            (panels.avoidance, "yes"),
        ]
        values = {id(handle): handle.value for handle, _ in forged}
        dropped = lab.policy.dropped
        for handle, value in forged:
            gui_set(client, handle, value)
        # Properties other than the value (viser would let a client set any of them) are refused too.
        client.send(messages.GuiUpdateMessage(uuid=client.uuid_of(panels.speed.label), updates={"max": 1e9}))
        wait_for(lambda: lab.policy.dropped >= dropped + len(forged) + 1, what="every forged frame dropped")
        still_alive(lab, client)
        assert all(handle.value == values[id(handle)] for handle, _ in forged)
        world = lab.class_world
        assert world.speed == 5.0 and lab.latest.formation.spacing == world.scenario.formation.spacing
        # The other browser was sent none of the forged values (viser rebroadcasts what it accepts).
        forged_uuids = {client.uuid_of(handle.label) for handle, _ in forged}
        echoed = [m for m in other.messages("GuiUpdateMessage") if m.get("uuid") in forged_uuids]
        assert all(m["updates"].get("value") not in (math.inf, 1e308, -1.36, "42", "abc", "yes") for m in echoed)
        assert other.notifications() == [] or not any("does not take" in n for n in other.notifications())
    finally:
        other.close()


def test_a_drag_to_a_position_of_one_number_is_dropped_and_the_world_steps(lab: Lab, client: WireClient) -> None:
    """The old hole: a one-number position killed the simulation thread."""
    dropped = lab.policy.dropped
    for position in ([0.5], [], [math.nan, 0.0, 0.0], ["a", "b", "c"], None):
        send_raw(
            client,
            {
                "type": "TransformControlsUpdateMessage",
                "name": "/class/target",
                "wxyz": [1, 0, 0, 0],
                "position": position,
                "owner": "",
            },
        )
    wait_for(lambda: lab.policy.dropped >= dropped + 5, what="five dropped drags")
    still_alive(lab, client)
    drag(client, "/class/target", [(0.4, 0.3)])
    wait_for(lambda: lab.latest.goal == (0.4, 0.3), what="a good drag")


def test_garbage_frames_and_share_links_are_dropped_with_a_rate_limited_log(
    lab: Lab, client: WireClient, caplog: pytest.LogCaptureFixture
) -> None:
    dropped = lab.policy.dropped
    with caplog.at_level("WARNING", logger="khepera_lab.guard"):
        for _ in range(50):
            client.socket.send(b"\x00\xffnot msgpack at all")
        client.socket.send("a text frame")
        send_raw(client, {"type": "ShareUrlRequest"})
        send_raw(client, {"type": "NoSuchMessage", "x": 1})
        send_raw(client, [1, 2, 3])
        wait_for(lambda: lab.policy.dropped >= dropped + 54, what="54 dropped frames")
    lines = [r for r in caplog.records if r.name == "khepera_lab.guard"]
    assert len(lines) <= 2, [r.getMessage() for r in lines]  # one line per 5 s at most, not 54 tracebacks
    assert not any(r.exc_info for r in caplog.records)
    still_alive(lab, client)


# ------------------------------------------------------------------------------------------ fuzz
NUMBERS = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.integers(min_value=-(2**63), max_value=2**63 - 1),
    st.sampled_from([math.nan, math.inf, -math.inf, 1e308, 0, -1]),
)
JUNK = st.recursive(
    st.one_of(st.none(), st.booleans(), NUMBERS, st.text(max_size=40), st.binary(max_size=40)),
    lambda inner: st.one_of(st.lists(inner, max_size=5), st.dictionaries(st.text(max_size=8), inner, max_size=4)),
    max_leaves=12,
)
MESSAGE_FIELDS = {
    "ViewerCameraMessage": (
        "wxyz",
        "position",
        "fov",
        "near",
        "far",
        "image_height",
        "image_width",
        "look_at",
        "up_direction",
    ),
    "GuiUpdateMessage": ("uuid", "updates"),
    "TransformControlsUpdateMessage": ("name", "wxyz", "position", "owner"),
    "TransformControlsDragStartMessage": ("name", "owner"),
    "TransformControlsDragEndMessage": ("name", "owner"),
    "ScenePointerMessage": ("event_type", "ray_origin", "ray_direction", "screen_pos", "modifier"),
    "FileTransferStartUpload": (
        "source_component_uuid",
        "transfer_uuid",
        "filename",
        "mime_type",
        "part_count",
        "size_bytes",
    ),
    "FileTransferPart": ("source_component_uuid", "transfer_uuid", "part_index", "content"),
    "GuiButtonHoldMessage": ("uuid", "frequency"),
    "SceneNodeClickMessage": (
        "name",
        "instance_index",
        "ray_origin",
        "ray_direction",
        "screen_pos",
        "modifier",
        "owner",
    ),
    "ShareUrlRequest": (),
}


@st.composite
def hostile_frames(draw: st.DrawFn, uuids: list[str]) -> object:
    kind = draw(st.sampled_from([*MESSAGE_FIELDS, "bytes", "junk"]))
    if kind == "bytes":
        return draw(st.binary(max_size=64))
    if kind == "junk":
        return msgspec.msgpack.encode(draw(JUNK))
    message: dict[str, object] = {"type": kind}
    for field in MESSAGE_FIELDS[kind]:
        if field == "uuid" and uuids and draw(st.booleans()):
            message[field] = draw(st.sampled_from(uuids))
        elif field == "updates" and draw(st.booleans()):
            message[field] = {"value": draw(JUNK)}
        elif field == "name" and draw(st.booleans()):
            message[field] = draw(st.sampled_from(["/class/target", "/class/obstacles/obstacle_1", "/nothing"]))
        elif draw(st.integers(0, 9)) > 0:  # a field sometimes missing
            message[field] = draw(JUNK)
    return msgspec.msgpack.encode(message)


def _fuzz(lab: Lab, client: WireClient, cases: int, caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level("WARNING")
    client.uuid_of(VISIBILITY_FIELD)  # the last control a page is sent: the whole panel has arrived
    uuids = client.control_uuids()  # the controls of its panel, as the client was sent them
    assert len(uuids) > 20, uuids
    sent = {"count": 0}

    @settings(max_examples=cases, deadline=None, database=None, suppress_health_check=list(HealthCheck))
    @given(frame=hostile_frames(uuids))
    def send(frame: bytes) -> None:
        client.socket.send(frame)
        sent["count"] += 1
        assert lab.error is None

    send()
    assert sent["count"] >= min(cases, 100)
    still_alive(lab, client)
    assert all(math.isfinite(v) for v in lab.latest.poses.ravel()) and math.isfinite(lab.class_world.speed)
    # No traceback anywhere: not in viser's handlers, not in asyncio's "exception was never retrieved".
    errors = [r for r in caplog.records if r.levelname in ("ERROR", "CRITICAL") or r.exc_info]
    assert errors == [], [r.getMessage()[:200] for r in errors[:3]]
    print(f"fuzz: {sent['count']} frames sent, {lab.policy.dropped} dropped in all, {lab.policy.accepted} accepted")


def test_random_frames_of_every_message_type_leave_the_lab_running(
    lab: Lab, client: WireClient, caplog: pytest.LogCaptureFixture
) -> None:
    _fuzz(lab, client, FUZZ_CASES, caplog)


@pytest.mark.slow
def test_many_more_random_frames(lab: Lab, client: WireClient, caplog: pytest.LogCaptureFixture) -> None:
    _fuzz(lab, client, FUZZ_CASES_SLOW, caplog)


def test_thirty_hostile_browsers_cause_at_most_a_rate_limited_line_in_the_server_log(
    caplog: pytest.LogCaptureFixture, capfd: pytest.CaptureFixture
) -> None:
    """Every line a client can cause in the server's log is rate-limited: thirty browsers that connect,
    offer a wrong (non-ASCII, over-long) teacher token and a page width that is no number, send garbage and
    a message for an element that does not exist, then leave, leave at most a line per ``LOG_EVERY``
    seconds of it (one or two on an idle machine), no traceback."""
    from app.guard import LOG_EVERY

    with Lab("obstacles", port=free_port(), speed=2.0, classroom=True) as lab:
        capfd.readouterr()
        started = time.monotonic()
        with caplog.at_level("DEBUG"):
            for _ in range(30):
                with connected(lab, drawn=True) as client:
                    gui_set(client, server_module.TOKEN_FIELD, "é" * 500)
                    gui_set(client, server_module.PAGE_WIDTH_FIELD, "1e9; alert(1)")
                    client.socket.send(b"\x00\x01garbage")
                    send_raw(client, {"type": "GuiUpdateMessage", "uuid": "no-such-element", "updates": {"value": 1}})
                    wait_for(lambda c=client: c.session.css_width is None and not c.session.teacher, what="a no-op")
            dropped = lab.policy.dropped
            wait_for(lambda: not lab.sessions, what="every browser gone")
        assert dropped >= 30 and lab.loop.failures == 0 and lab.error is None
        allowed = 1 + math.ceil((time.monotonic() - started) / LOG_EVERY)  # the rate limit, however slow the run
        lines = [r for r in caplog.records if r.levelno >= logging.WARNING]
        assert len(lines) <= allowed, [r.getMessage() for r in lines]
        assert not any(r.exc_info for r in caplog.records)
        printed = capfd.readouterr()
        assert "Traceback" not in printed.err + printed.out
        assert len(printed.err.splitlines()) <= allowed, printed.err[-2000:]
