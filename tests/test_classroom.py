"""The classroom over the wire: a teacher's token, read-only students (forged messages included), private
sandboxes, the teacher's push / reset all / pause all, hidden tabs and disconnects, the sandbox limit.

Each browser is a WireClient speaking viser's wire format; the teacher proves the token the way the
page does (its hidden token field, which the page fills from ``?teacher=``), found by its label in what
the client was sent.
"""

from __future__ import annotations

import os
from collections.abc import Iterator

import numpy as np
import pytest

from app._viser import element_uuid, messages
from app.classroom import SANDBOX_ROOT
from app.server import TOKEN_FIELD, VISIBILITY_FIELD, Lab

from .helpers import free_port, wait_for
from .wire import WireClient, connect, drag, gui_set

RACE_TRIES = int(os.environ.get("KHEPERA_RACE_TRIES", "50"))
"""Each race of issue 19 is run this many times (the issue's bound: 50 tries, nothing changed)."""

TOKEN = "classroom-test-token"


@pytest.fixture(params=[0, 2], ids=["in-process", "2-world-workers"])
def lab(request: pytest.FixtureRequest) -> Iterator[Lab]:
    """The lab with its worlds stepped in its own process, and in two worker processes (issue 21)."""
    with Lab("formation", port=free_port(), speed=4.0, classroom=True, teacher_token=TOKEN, max_sandboxes=2,
             sandboxes_per_address=3, world_workers=request.param) as running:  # every test client is on 127.0.0.1
        yield running


def as_teacher(lab: Lab, token: str = TOKEN) -> WireClient:
    wire = connect(lab)
    gui_set(wire, TOKEN_FIELD, token)
    if token == TOKEN:
        wait_for(lambda: wire.session.teacher, what="the teacher's session")
    return wire


def as_student(lab: Lab) -> WireClient:
    wire = connect(lab)
    wait_for(lambda: wire.session.drawn, what="the student's panel")
    return wire


def open_sandbox(lab: Lab, student: WireClient):
    """Press the student's sandbox button (found by its id: its label says where it leads, and may be
    changing as the student comes back from a sandbox)."""
    button = element_uuid(student.session.panels.sandbox_button)
    student.send(messages.GuiUpdateMessage(uuid=button, updates={"value": True}))
    return wait_for(lambda: lab.sandboxes.get(student.client_id), what="the sandbox")


def test_only_the_token_holder_changes_the_class_world(lab: Lab) -> None:
    student, impostor, teacher = as_student(lab), as_teacher(lab, "wrong-token"), as_teacher(lab)
    try:
        assert not impostor.session.teacher and not student.session.teacher
        panels = student.session.panels
        assert panels.cooperative.disabled and panels.scenario.disabled and panels.play_pause.disabled
        # ... and hidden: a student is shown what a student can use (the teacher's controls are not).
        assert not any(handle.visible for handle in (panels.cooperative, panels.play_pause, panels.step_reset))
        assert not any(folder.visible for folder in panels.control_folders)
        teachers = teacher.session.panels
        # The panel is switched control by control and folder by folder: wait for all of it.
        wait_for(
            lambda: teachers.editable
            and teachers.cooperative.visible
            and all(folder.visible for folder in teachers.control_folders),
            what="the teacher's controls and folders",
        )
        assert not teachers.cooperative.disabled
        world = lab.class_world
        goal, cooperative, dropped, resets = lab.latest.goal, lab.latest.cooperative, lab.policy.dropped, world.resets
        # Forged: the student's own (disabled) controls, the play button, a gizmo drag, a floor click.
        gui_set(student, panels.cooperative, not cooperative)
        gui_set(student, panels.play_pause, True)
        gui_set(student, panels.step_reset, "Reset")
        drag(student, "/class/target", [(1.0, 1.0)])
        wait_for(lambda: lab.policy.dropped >= dropped + 6, what="the student's frames dropped")
        t = lab.latest.time
        wait_for(lambda: lab.latest.time > t + 0.2, what="the class world to run on")
        assert (lab.latest.goal, lab.latest.cooperative, world.paused) == (goal, cooperative, False)
        assert world.resets == resets
        assert any("Read-only" in n or "cannot be changed" in n for n in student.notifications())
        # The teacher's own controls do work.
        gui_set(teacher, teacher.session.panels.cooperative, not cooperative)
        wait_for(lambda: lab.latest.cooperative is (not cooperative), what="the teacher's change")
        drag(teacher, "/class/target", [(0.5, -0.5)])
        wait_for(lambda: lab.latest.goal == (0.5, -0.5), what="the teacher's drag")
    finally:
        for wire in (student, impostor, teacher):
            wire.close()


def test_a_sandbox_is_private_and_starts_from_the_class_state(lab: Lab) -> None:
    teacher, student, projector = as_teacher(lab), as_student(lab), as_student(lab)
    try:
        drag(teacher, "/class/target", [(1.2, 0.6)])
        wait_for(lambda: lab.latest.goal == (1.2, 0.6), what="the teacher's target")
        start = _start_poses(lab.class_world.scenario)
        wait_for(lambda: not np.allclose(lab.latest.poses, start, atol=0.02), what="the class's robots to move")
        gui_set(student, VISIBILITY_FIELD, "hidden")  # a hidden tab's sandbox opens paused: its first frame stays
        wait_for(lambda: student.session.hidden, what="the tab hidden")
        sandbox = open_sandbox(lab, student)
        wait_for(lambda: sandbox.latest is not None, what="the sandbox's first frame")
        # The class's layout as the teacher left it (goal), its robots at their start, not where they are now.
        assert sandbox.latest.goal == (1.2, 0.6) and sandbox.latest.time == 0.0
        assert np.allclose(sandbox.latest.poses, start)
        gui_set(student, VISIBILITY_FIELD, "visible")
        panels = student.session.panels
        # The panel is switched control by control; wait for the last folder, not only the first control.
        wait_for(
            lambda: not panels.cooperative.disabled
            and panels.cooperative.visible
            and all(folder.visible for folder in panels.control_folders),
            what="the sandbox's controls and their folders to be the student's",
        )
        drag(student, f"{SANDBOX_ROOT}/target", [(-1.0, -0.8)], mine=True)
        wait_for(lambda: sandbox.latest.goal == (-1.0, -0.8), what="the student's drag in the sandbox")
        gui_set(student, student.session.panels.cooperative, True)
        wait_for(lambda: sandbox.latest.cooperative is True, what="cooperation in the sandbox")
        assert lab.latest.goal == (1.2, 0.6) and lab.latest.cooperative is False
        # Nobody else was sent anything of the sandbox: not the teacher, not the projector.
        for other in (teacher, projector):
            names = {m.get("name", "") for m in other.received}
            assert not any(str(name).startswith(SANDBOX_ROOT) for name in names)
        # Back to the class: the sandbox is freed.
        gui_set(student, student.session.panels.sandbox_button, True)
        wait_for(lambda: student.client_id not in lab.sandboxes, what="the sandbox to close")
        assert student.session.world is lab.class_world
    finally:
        for wire in (teacher, student, projector):
            wire.close()


def test_push_reset_and_pause_all_reach_every_sandbox(lab: Lab) -> None:
    teacher, first, second = as_teacher(lab), as_student(lab), as_student(lab)
    try:
        sandboxes = [open_sandbox(lab, first), open_sandbox(lab, second)]
        for sandbox, student, goal in zip(sandboxes, (first, second), [(-1.0, 0.5), (0.3, -1.0)], strict=True):
            wait_for(lambda s=sandbox: s.latest is not None, what="a sandbox running")
            drag(student, f"{SANDBOX_ROOT}/target", [goal], mine=True)
            wait_for(lambda s=sandbox, g=goal: s.latest.goal == g, what="a student's own target")
        gui_set(teacher, teacher.session.panels.cooperative, True)
        drag(teacher, "/class/target", [(1.4, 1.0)])
        wait_for(lambda: lab.latest.goal == (1.4, 1.0) and lab.latest.cooperative, what="the teacher's setup")
        buttons = teacher.session.panels.teacher_buttons
        gui_set(teacher, buttons, "Push")
        for sandbox in sandboxes:
            wait_for(
                lambda s=sandbox: s.latest.goal == (1.4, 1.0) and s.latest.cooperative, what="the push in a sandbox"
            )
        gui_set(teacher, buttons, "Pause all")
        wait_for(lambda: all(s.settled for s in sandboxes), what="every sandbox paused")
        gui_set(teacher, buttons, "Reset all")
        wait_for(lambda: all(s.latest.time == 0.0 for s in sandboxes), what="every sandbox reset")
        for student in (first, second):
            wait_for(
                lambda st=student: (
                    any("teacher paused" in n for n in st.notifications())
                    and any("teacher reset" in n for n in st.notifications())
                    and any("pushed" in n for n in st.notifications())
                ),
                what="the students' notifications",
            )
        assert not lab.class_world.paused  # the class world itself was not paused
        # "Push" gives the class's layout with its robots at their start; "Push current" the class as it is.
        start = _start_poses(lab.class_world.scenario)
        wait_for(lambda: not np.allclose(lab.latest.poses, start, atol=0.02), what="the class's robots to move")
        gui_set(teacher, buttons, "Push")
        for sandbox in sandboxes:
            wait_for(lambda s=sandbox: s.latest.time == 0.0 and np.allclose(s.latest.poses, start), what="a push")
        lab.class_world.pause()
        wait_for(lambda: lab.class_world.settled, what="the class paused")
        now = lab.latest.poses.copy()
        assert not np.allclose(now, start, atol=0.02)
        gui_set(teacher, buttons, "Push current")
        for sandbox in sandboxes:
            wait_for(lambda s=sandbox: s.latest.time == 0.0 and np.allclose(s.latest.poses, now), what="the state")
        wait_for(lambda: any("as it is now" in n for n in first.notifications()), what="the push's notice")
        assert any("robots at their start" in n for n in first.notifications())
    finally:
        for wire in (teacher, first, second):
            wire.close()


def _start_poses(scenario) -> np.ndarray:
    return np.array([(robot.x, robot.y, robot.theta) for robot in scenario.robots])


def test_hidden_tabs_pause_sandboxes_disconnects_free_them_and_the_limit_is_told(lab: Lab) -> None:
    students = [as_student(lab) for _ in range(3)]
    try:
        first = open_sandbox(lab, students[0])
        open_sandbox(lab, students[1])
        gui_set(students[2], students[2].session.panels.sandbox_button, True)
        wait_for(lambda: any("No sandbox free" in n for n in students[2].notifications()), what="the limit")
        assert len(lab.sandboxes) == 2 and students[2].client_id not in lab.sandboxes
        gui_set(students[0], VISIBILITY_FIELD, "hidden")
        wait_for(lambda: first.paused, what="the hidden tab's sandbox to pause")
        gui_set(students[0], VISIBILITY_FIELD, "visible")
        wait_for(lambda: not first.paused, what="it to play again")
        students[1].close()
        wait_for(lambda: len(lab.sandboxes) == 1, what="the closed tab's sandbox to be freed")
        open_sandbox(lab, students[2])  # a place is free again
    finally:
        for wire in students:
            wire.close()


def test_the_lesson_s_memory_is_handed_back_after_the_last_sandbox_s_browser_is_gone(lab: Lab) -> None:
    students = [as_student(lab) for _ in range(2)]
    try:
        for student in students:
            open_sandbox(lab, student)
        students[0].close()
        wait_for(lambda: len(lab.sandboxes) == 1, what="the first sandbox freed")
        assert lab.memory_releases == 0  # a sandbox is still open: nothing handed back yet
        students[1].close()
        wait_for(lambda: lab.memory_releases == 1, what="the memory handed back once the last has gone")
        assert not lab.sandboxes
    finally:
        for wire in students:
            wire.close()


def test_a_non_ascii_or_huge_token_is_just_wrong(lab: Lab, capfd: pytest.CaptureFixture) -> None:
    wire = connect(lab)
    try:
        for offered in ("tökén-ünïcödé", "🔑" * 50, "x" * 100_000, TOKEN + "é"):
            gui_set(wire, TOKEN_FIELD, offered)
        gui_set(wire, TOKEN_FIELD, TOKEN)  # handled after the others: they did not break the session
        wait_for(lambda: wire.session.teacher, what="the teacher's session after the bad tokens")
    finally:
        wire.close()
    assert "Traceback" not in capfd.readouterr().err


@pytest.mark.slow
def test_an_upload_whose_student_went_back_to_the_class_while_it_was_read_changes_nothing(
    lab: Lab, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The race of issue 19: the upload was authorised when it arrived, the student pressed 'Back to the
    class' during the parse, and the reset landed on the class world. Here the parse itself waits until
    the student is back in the class, so the race happens every time."""
    import threading

    import app.session as session_module
    from khepera_lab.model.scenario import load_scenario, scenario_text

    student = as_student(lab)
    try:
        session = student.session
        world = lab.class_world
        name, resets = world.scenario.name, world.resets
        real_parse = session_module.scenario_from_text

        def slow_parse(content: bytes, source: str):
            parsed = real_parse(content, source)
            session.toggle_sandbox()  # 'Back to the class', pressed while the file was read
            wait_for(lambda: session.world is world, what="the student back in the class")
            return parsed

        monkeypatch.setattr(session_module, "scenario_from_text", slow_parse)
        upload = scenario_text(load_scenario("obstacles").model_copy(update={"name": "student-world"})).encode()
        for attempt in range(RACE_TRIES):
            open_sandbox(lab, student)
            wait_for(lambda: session.world is session.sandbox, what="the student in the sandbox")
            worker = threading.Thread(target=session.upload_scenario, args=("mine.yaml", upload, session.client))
            worker.start()
            worker.join(timeout=30)
            assert not worker.is_alive()
            handled = threading.Event()  # the loop runs its work in order: the upload's last step came first
            lab.loop.post(handled.set)
            assert handled.wait(30), "viser's loop did not get to the upload"
            assert (world.scenario.name, world.resets) == (name, resets), f"attempt {attempt}"
            # The refusal is told (once: the same notice to the same browser is rate-limited).
            wait_for(lambda: any("left that world" in n for n in student.notifications()), what="the refusal")
    finally:
        student.close()


def _read_only(session) -> bool:
    panels = session.panels
    return (
        panels.play_pause.disabled and panels.cooperative.disabled and not panels.editable
        and "read-only" in panels.where.content
    )


def test_a_student_who_joins_while_the_class_is_paused_gets_the_read_only_panel(lab: Lab) -> None:
    lab.class_world.pause()
    wait_for(lambda: lab.class_world.paused, what="the class paused")
    student = connect(lab)
    try:
        wait_for(lambda: _read_only(student.session), what="the read-only panel while paused")
    finally:
        student.close()
        lab.class_world.play()


def test_back_to_the_class_while_it_is_paused_shows_the_class_read_only(lab: Lab) -> None:
    student = as_student(lab)
    try:
        session = student.session
        open_sandbox(lab, student)
        wait_for(lambda: session.world is session.sandbox and session.drawn, what="the sandbox panel")
        assert session.panels.editable
        lab.class_world.pause()
        wait_for(lambda: lab.class_world.paused, what="the class paused")
        session.toggle_sandbox()
        wait_for(lambda: session.world is lab.class_world, what="the student back in the class")
        wait_for(lambda: _read_only(session), what="the read-only panel while paused")
        assert "Your sandbox" not in session.panels.where.content
    finally:
        student.close()
        lab.class_world.play()


@pytest.mark.slow
def test_view_writes_that_arrive_as_a_student_leaves_the_sandbox_never_change_the_class_view(lab: Lab) -> None:
    """The race of issue 19: 'Back to the class' and View writes in one burst. The window is the time
    between the student's return and the server disabling the controls again; here the controls are left
    enabled through it (as they are in that window) and every View control is written."""
    student = as_student(lab)
    try:
        session = student.session
        view = lab.class_world.view
        before = (view.trails, view.slots, view.links, view.ir_rays, view.surface, view.click_places_target,
                  view.trail_clears, view.surface_robot)
        for attempt in range(RACE_TRIES):
            open_sandbox(lab, student)
            wait_for(lambda: session.world is session.sandbox and session.drawn, what="the sandbox panel")
            session.toggle_sandbox()
            wait_for(lambda: session.world is lab.class_world, what="the student back in the class")
            panels = session.panels
            for handle in (*panels.view_toggles.values(), panels.clear_trails, panels.surface_robot):
                handle.disabled = False  # the window: not yet disabled again
            for field, handle in panels.view_toggles.items():
                gui_set(student, handle, not getattr(view, field))
            gui_set(student, panels.clear_trails, True)
            marker = lab.class_world.draws
            wait_for(lambda marker=marker: lab.class_world.draws > marker + 3, what="the writes to be handled")
            after = (view.trails, view.slots, view.links, view.ir_rays, view.surface, view.click_places_target,
                     view.trail_clears, view.surface_robot)
            assert after == before, f"attempt {attempt}: the class view changed"
    finally:
        student.close()


def test_the_teacher_sees_how_many_students_are_connected_and_in_sandboxes(lab: Lab) -> None:
    teacher, first, second = as_teacher(lab), as_student(lab), as_student(lab)
    try:
        wait_for(lambda: "2 students connected, 0 sandboxes open" in teacher.session.panels.where.content,
                 what="the teacher's count")
        open_sandbox(lab, first)
        wait_for(lambda: "2 students connected, 1 sandbox open" in teacher.session.panels.where.content,
                 what="the count with one sandbox")
    finally:
        for wire in (teacher, first, second):
            wire.close()


def test_one_computer_gets_one_sandbox_however_many_tabs_it_opens() -> None:
    with Lab("formation", port=free_port(), speed=4.0, classroom=True, teacher_token=TOKEN, max_sandboxes=5) as lab:
        tabs = [as_student(lab) for _ in range(3)]
        try:
            open_sandbox(lab, tabs[0])
            for tab in tabs[1:]:
                gui_set(tab, tab.session.panels.sandbox_button, True)
                wait_for(lambda tab=tab: any("This computer already has 1 sandbox open" in n
                                             for n in tab.notifications()), what="the refusal")
            assert len(lab.sandboxes) == 1 and tabs[0].client_id in lab.sandboxes
            assert all(tab.session.sandbox is None for tab in tabs[1:])
        finally:
            for tab in tabs:
                tab.close()


def test_uploads_are_bounded_per_browser_and_one_that_sends_more_than_it_declared_is_answered(lab: Lab) -> None:
    from app._viser import messages

    student = as_student(lab)
    try:
        session = student.session
        open_sandbox(lab, student)
        wait_for(lambda: session.world is session.sandbox and session.drawn, what="the sandbox panel")
        button = student.uuid_of("Load a scenario (YAML)")
        gui = session.client.gui  # the student's own panel holds its uploads
        # Declares 100 bytes, sends 512 kB: refused, answered, nothing kept.
        student.send(messages.FileTransferStartUpload(button, "liar", "a.yaml", "text/yaml", 1, 100))
        student.send(messages.FileTransferPart(button, "liar", 0, b"x" * 512 * 1024))
        wait_for(lambda: any("more than the 100 bytes it declared" in n for n in student.notifications()),
                 what="the answer to the liar")
        wait_for(lambda: "liar" not in gui._current_file_upload_states, what="the liar's parts dropped")
        # Two unfinished uploads at once, then a third: refused and answered.
        for k in range(3):
            student.send(messages.FileTransferStartUpload(button, f"open-{k}", "b.yaml", "text/yaml", 2, 600_000))
        wait_for(lambda: any("third upload while 2 are under way" in n for n in student.notifications()),
                 what="the third refused")
        wait_for(lambda: {"open-0", "open-1"} <= set(gui._current_file_upload_states), what="two under way")
        assert "open-2" not in gui._current_file_upload_states
    finally:
        student.close()
    wait_for(lambda: not any(k.startswith("open-") for k in gui._current_file_upload_states),
             what="the uploads dropped with their browser")


def test_a_sandbox_world_too_costly_to_step_is_refused_in_one_line(lab: Lab) -> None:
    from khepera_lab.model.scenario import Scenario, load_scenario, scenario_text

    student = as_student(lab)
    try:
        session = student.session
        sandbox = open_sandbox(lab, student)
        wait_for(lambda: session.world is sandbox and session.drawn, what="the sandbox panel")
        big = load_scenario("formation").model_dump(mode="json")
        big["name"] = "costly"
        big["control_period"] = 0.001
        big["substeps"] = 20
        resets = sandbox.resets
        session.upload_scenario("costly.yaml", scenario_text(Scenario.model_validate(big)).encode(),
                                session.client)
        wait_for(lambda: any("a sandbox may cost 20,000 robot-pairs a second" in n for n in student.notifications()),
                 what="the refusal")
        assert sandbox.resets == resets and sandbox.scenario.name != "costly"
    finally:
        student.close()
