"""Send only what is seen (issue 21): over the wire, a student inside a sandbox and a hidden tab are sent
nothing of the class world, and on their return they are sent it as it is then.

Each browser is a WireClient (viser's wire format, on 127.0.0.1); what it counts is what it decoded.
"""

from __future__ import annotations

import time
from collections.abc import Iterator

import msgspec
import pytest

from app.classroom import CLASS_ROOT
from app.server import VISIBILITY_FIELD, Lab

from .helpers import free_port, wait_for
from .test_classroom import TOKEN, as_student, as_teacher, open_sandbox
from .wire import WireClient, gui_set

BODIES = f"{CLASS_ROOT}/robots/bodies"
"""The class robots' node: updated at every drawing while the class world runs."""


@pytest.fixture(params=[0, 2], ids=["in-process", "2-world-workers"])
def lab(request: pytest.FixtureRequest) -> Iterator[Lab]:
    """The lab with its worlds stepped in its own process, and in two worker processes (issue 21)."""
    with Lab("formation", port=free_port(), speed=4.0, classroom=True, teacher_token=TOKEN, max_sandboxes=2,
             sandboxes_per_address=3, world_workers=request.param) as running:
        yield running


def under_class(message: dict) -> bool:
    name = message.get("name")
    return isinstance(name, str) and (name == CLASS_ROOT or name.startswith(CLASS_ROOT + "/"))


def received(wire: WireClient) -> list[dict]:
    with wire._lock:
        return list(wire.received)


def class_updates(wire: WireClient, since: int = 0) -> list[dict]:
    """The messages naming a class-world node that ``wire`` was sent after its first ``since``."""
    return [m for m in received(wire)[since:] if under_class(m)]


def class_bytes(messages: list[dict]) -> int:
    return sum(len(msgspec.msgpack.encode(m)) for m in messages)


def class_nodes(wire: WireClient) -> set[str]:
    """The class-world nodes ``wire``'s browser holds, replaying its messages as a browser would."""
    nodes: set[str] = set()
    for message in received(wire):
        if not under_class(message):
            continue
        if message.get("type") == "RemoveSceneNodeMessage":
            nodes.discard(message["name"])
        elif "props" in message:  # a node created (or created again)
            nodes.add(message["name"])
    return nodes


def left_at(wire: WireClient) -> int:
    """Where in ``wire``'s messages its copy of the class world was removed (after the last removal)."""
    messages = received(wire)
    removals = [i for i, m in enumerate(messages) if m.get("type") == "RemoveSceneNodeMessage" and under_class(m)]
    return removals[-1] + 1 if removals else -1


def run_class_for(lab: Lab, seconds: float, projector: WireClient) -> int:
    """Let the class world run ``seconds`` of simulated time; how many class updates ``projector`` got."""
    before, start = len(received(projector)), lab.latest.time
    wait_for(lambda: lab.latest.time > start + seconds, what="the class world to run on")
    wait_for(lambda: len(class_updates(projector, before)) > 5, what="the projector's class updates")
    return len(class_updates(projector, before))


def test_a_student_in_a_sandbox_is_sent_nothing_of_the_class_world(lab: Lab) -> None:
    teacher, student = as_teacher(lab), as_student(lab)
    try:
        wait_for(lambda: BODIES in class_nodes(student), what="the class robots on the student's page")
        sandbox = open_sandbox(lab, student)
        wait_for(lambda: not class_nodes(student), what="the class world removed from the student's page")
        wait_for(lambda: sandbox.latest is not None, what="the sandbox's first frame")
        mark = left_at(student)
        assert mark > 0
        shown_to_teacher = run_class_for(lab, 2.0, teacher)
        sandbox_drawn = len(received(student)) - mark
        withheld = class_updates(student, mark)
        assert withheld == [], f"{len(withheld)} class messages ({class_bytes(withheld)} bytes) reached the sandbox"
        assert sandbox_drawn > 5  # the student's own world is still drawn
        assert lab.class_scope.withheld.get(student.client_id, 0) >= shown_to_teacher // 2
        # Back to the class: the class world as it is now, then its updates again.
        gui_set(student, student.session.panels.sandbox_button, True)
        wait_for(lambda: student.client_id not in lab.sandboxes, what="the sandbox to close")
        wanted = class_nodes(teacher)
        wait_for(lambda: class_nodes(student) >= wanted, what="every class node back on the student's page")
        returned = len(received(student))
        run_class_for(lab, 1.0, teacher)
        assert any(m.get("name") == BODIES for m in class_updates(student, returned))
    finally:
        for wire in (teacher, student):
            wire.close()


def test_a_hidden_tab_is_sent_nothing_of_the_class_world_until_it_shows_again(lab: Lab) -> None:
    teacher, watcher = as_teacher(lab), as_student(lab)
    try:
        wait_for(lambda: BODIES in class_nodes(watcher), what="the class robots on the page")
        gui_set(watcher, VISIBILITY_FIELD, "hidden")
        wait_for(lambda: watcher.session.hidden and not class_nodes(watcher), what="the hidden tab's class removed")
        mark = left_at(watcher)
        run_class_for(lab, 2.0, teacher)
        after = received(watcher)[mark:]
        assert [m for m in after if under_class(m)] == []
        # Its panel is not drawn either: no status, charts or metrics while hidden.
        assert [m for m in after if m.get("type") in ("GuiUpdateMessage", "GuiUplotMessage")] == []
        gui_set(watcher, VISIBILITY_FIELD, "visible")
        wanted = class_nodes(teacher)
        wait_for(lambda: class_nodes(watcher) >= wanted, what="the class world back when the tab shows")
        shown = len(received(watcher))
        run_class_for(lab, 1.0, teacher)
        assert any(m.get("name") == BODIES for m in class_updates(watcher, shown))
        wait_for(
            lambda: any(m.get("type") == "GuiUpdateMessage" for m in received(watcher)[shown:]),
            what="its panel drawn again",
        )
    finally:
        for wire in (teacher, watcher):
            wire.close()


def test_a_browser_that_never_left_gets_every_class_update(lab: Lab) -> None:
    teacher, student = as_teacher(lab), as_student(lab)
    try:
        wait_for(lambda: BODIES in class_nodes(student), what="the class robots on the page")
        start = len(received(student))
        run_class_for(lab, 2.0, teacher)
        assert len([m for m in class_updates(student, start) if m.get("name") == BODIES]) > 5
        assert lab.class_scope.withheld.get(student.client_id, 0) == 0
    finally:
        for wire in (teacher, student):
            wire.close()


def test_a_tab_flipping_hidden_and_visible_gets_the_class_world_resent_at_most_four_times_a_second(lab: Lab) -> None:
    """Each return resends the whole class world: a hostile (or flickering) tab cannot make the lab do
    that for every message it sends."""
    flipper = as_student(lab)
    try:
        wait_for(lambda: BODIES in class_nodes(flipper), what="the class robots on the page")
        start, began = len(received(flipper)), time.monotonic()
        for k in range(60):
            gui_set(flipper, VISIBILITY_FIELD, "hidden" if k % 2 == 0 else "visible")
            wait_for(lambda k=k: flipper.session.hidden is (k % 2 == 0), what="the flip taken")
        wanted = class_nodes(flipper) | {BODIES}
        wait_for(lambda: class_nodes(flipper) >= wanted, what="the class world shown at the end")
        seconds = time.monotonic() - began
        resent = [m for m in received(flipper)[start:] if m.get("name") == BODIES and "props" in m]
        assert len(resent) <= 2 + seconds / 0.25, f"{len(resent)} resends in {seconds:.2f} s"
    finally:
        flipper.close()
